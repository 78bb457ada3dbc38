"""SARM: a stage model and a stage-conditioned subtask model over observation windows (paper Method).

Both models share one backbone design (`Backbone`): per window slot, each modality (one visual
token per camera, one joint-state token) is projected to d_model; the task text is one more
token; only slot 0 (the episode start) gets a learned positional embedding, so the model cannot
read absolute time off the slot order.  A pre-LN transformer encoder processes the sequence
with invalid (masked) slots removed from attention as keys; the outputs of each slot's tokens
are concatenated into a per-slot fused representation that feeds twin MLP heads, one per
annotation protocol.  Every sample is routed to its own protocol's head.

Tokens are laid out slot-major (`[text, s0c0, s0c1, ..., s0state, s1c0, ...]`) and reshaped
back with the same layout, so timesteps and modalities never mix (the opensarm fault).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sarm_jax.data.annotations import progress_from_stage_tau

NEG_INF = -1e9


ATTENTION = ("xla", "cudnn")
ATTENTION_KEYS = ("mask", "lengths")
# Which of the query/key/value projections carry a bias.  A key bias adds q.b_k to every score of
# a query, a constant that the softmax removes (its gradient is exactly zero); a value bias adds
# b_v to every attention output (the weights sum to 1, and the text token is always a valid key),
# which the output projection's bias absorbs.  So "q" spans the same functions as "qkv", with
# two thirds fewer bias gradients to reduce per layer.
ATTENTION_BIASES = ("qkv", "qv", "q")


def batched_like(x, ref):
    """`x` carrying the vmap batching of `ref` (unchanged values; a no-op outside vmap).

    jax's batching rule for cuDNN attention folds the vmapped axis (the fused backbone pair) into
    the batch of the queries and reshapes the mask and lengths to that batch, which an operand
    without the vmapped axis (the window's mask is the same for both backbones) does not have."""
    return jnp.where(True, x, ref.reshape(-1)[0].astype(x.dtype))


class EncoderBlock(nn.Module):
    d_model: int
    num_heads: int
    mlp_dim: int
    dropout: float = 0.0
    dtype: jnp.dtype = jnp.float32
    # jax.nn.dot_product_attention's "xla" or "cudnn" (GPU, bf16).
    attention: str = "xla"
    attention_biases: str = "qkv"  # one of ATTENTION_BIASES

    @nn.compact
    def __call__(self, x, key_mask, deterministic: bool, key_lengths=None):
        """`key_lengths` [B] (optional): the valid keys are each sample's first key_lengths[b], and
        the attention takes the lengths instead of a mask (`key_mask` is then not read)."""
        head_dim = self.d_model // self.num_heads
        h = nn.LayerNorm(dtype=self.dtype, name="ln_attn")(x)
        if self.attention not in ATTENTION:
            raise ValueError(f"unknown attention {self.attention!r}; expected one of {ATTENTION}")
        if self.attention_biases not in ATTENTION_BIASES:
            raise ValueError(f"unknown attention_biases {self.attention_biases!r}; expected one of {ATTENTION_BIASES}")
        qkv = nn.DenseGeneral((3, self.num_heads, head_dim), use_bias=self.attention_biases == "qkv", dtype=self.dtype,
                              name="qkv")(h)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        if self.attention_biases != "qkv":
            q = q + self.param("q_bias", nn.initializers.zeros, (self.num_heads, head_dim)).astype(self.dtype)
        if self.attention_biases == "qv":
            v = v + self.param("v_bias", nn.initializers.zeros, (self.num_heads, head_dim)).astype(self.dtype)
        attn = self._dot_product_attention(q, k, v, key_mask, key_lengths)
        attn = nn.DenseGeneral(self.d_model, axis=(-2, -1), dtype=self.dtype, name="out")(attn)
        x = x + nn.Dropout(self.dropout)(attn, deterministic=deterministic)
        h = nn.LayerNorm(dtype=self.dtype, name="ln_mlp")(x)
        h = nn.Dense(self.mlp_dim, dtype=self.dtype, name="mlp_in")(h)
        h = nn.Dense(self.d_model, dtype=self.dtype, name="mlp_out")(nn.gelu(h))
        return x + nn.Dropout(self.dropout)(h, deterministic=deterministic)

    def _dot_product_attention(self, q, k, v, key_mask, key_lengths):
        t = q.shape[1]
        tp = t + t % 2 if self.attention == "cudnn" else t
        if tp != t:
            # cuDNN's fused training kernels take even sequence lengths (jax checks it for every
            # training call, with or without a bias): pad queries, keys (masked, or past the key
            # lengths) and values by one token, drop the padded query row.
            q, k, v = (jnp.pad(a, ((0, 0), (0, tp - t), (0, 0), (0, 0))) for a in (q, k, v))
            key_mask = jnp.pad(key_mask, ((0, 0), (0, tp - t)))
        if key_lengths is not None:
            # Both lengths given (queries: all), batched like the queries: see `batched_like`.
            return jax.nn.dot_product_attention(
                q, k, v, query_seq_lengths=batched_like(jnp.full_like(key_lengths, tp), q),
                key_value_seq_lengths=batched_like(key_lengths, q), implementation=self.attention)[:, :t]
        if self.attention == "cudnn":
            # A bias in the full [heads, T, T] shape: its vmap rule (fused backbones) needs the heads.
            mask = batched_like(jnp.broadcast_to(key_mask[:, None, None, :], (q.shape[0], self.num_heads, tp, tp)), q)
        else:
            mask = key_mask[:, None, None, :]
        return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=self.attention)[:, :t]


class ConvFrameEncoder(nn.Module):
    """A small image encoder trained jointly, for data without a pretrained frozen encoder."""

    features: Sequence[int] = (32, 64, 128, 256)
    embed_dim: int = 512
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, images):  # uint8 [..., H, W, 3] -> [..., embed_dim]
        lead = images.shape[:-3]
        x = images.reshape((-1,) + images.shape[-3:]).astype(self.dtype) / 127.5 - 1.0
        for i, f in enumerate(self.features):
            x = nn.Conv(f, (3, 3), strides=(2, 2), dtype=self.dtype, name=f"conv{i}")(x)
            x = nn.gelu(nn.GroupNorm(num_groups=8, dtype=self.dtype, name=f"norm{i}")(x))
        x = x.mean(axis=(1, 2))
        return nn.Dense(self.embed_dim, dtype=self.dtype, name="proj")(x).reshape(lead + (self.embed_dim,))


class MLPHead(nn.Module):
    hidden: int
    layers: int
    out: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        for i in range(self.layers - 1):
            x = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype, name=f"hidden{i}")(x))
        return nn.Dense(self.out, dtype=jnp.float32, name="out")(x)


class Backbone(nn.Module):
    """Window -> per-slot fused representation [B, W, fused]."""

    d_model: int = 768
    num_layers: int = 8
    num_heads: int = 12
    mlp_dim: int = 3072
    dropout: float = 0.1
    encoder: str = "clip"  # clip: inputs are frozen embeddings; conv: pixels; state: no images
    use_joint_state: bool = True
    text_vocab: int = 0  # > 0: the task text is an id into a learned table (no frozen text encoder)
    dtype: jnp.dtype = jnp.float32
    attention: str = "xla"
    # "mask": invalid tokens are masked out as keys in place.  "lengths": the valid tokens are
    # moved to the front of the sequence first (stable order), so the attention takes per-sample
    # key lengths instead of a mask: cuDNN then needs no bias, and with it none of a bias's
    # constraints (even lengths, the full [heads, T, T] shape).  The encoder is permutation-
    # equivariant (positions are carried by token content only), so the outputs, put back in
    # order, are the same.
    attention_keys: str = "mask"
    attention_biases: str = "qkv"  # see ATTENTION_BIASES

    @nn.compact
    def __call__(self, inputs: dict, slot_condition=None, deterministic: bool = True):
        mask = inputs["mask"]
        b, w = mask.shape
        per_slot = []
        if self.encoder in ("clip", "conv"):
            frames = inputs["frames"] if self.encoder == "clip" else ConvFrameEncoder(dtype=self.dtype)(inputs["frames"])
            cams = frames.shape[2]  # [B, W, C, E]
            vis = nn.Dense(self.d_model, dtype=self.dtype, name="visual_proj")(frames.astype(self.dtype))
            cam_embed = self.param("camera_embed", nn.initializers.normal(0.02), (cams, self.d_model))
            per_slot.append(vis + cam_embed.astype(self.dtype))
        elif self.encoder != "state":
            raise ValueError(f"unknown encoder kind {self.encoder!r}; expected 'clip', 'conv' or 'state'")
        if self.use_joint_state or self.encoder == "state":
            st = nn.Dense(self.d_model, dtype=self.dtype, name="state_proj")(inputs["state"].astype(self.dtype))
            st_embed = self.param("state_embed", nn.initializers.normal(0.02), (self.d_model,))
            per_slot.append((st + st_embed.astype(self.dtype))[:, :, None])
        tokens = jnp.concatenate(per_slot, axis=2)  # [B, W, M, d]
        m = tokens.shape[2]
        # Only the episode-start slot carries a positional embedding (no absolute-time leakage).
        start_embed = self.param("start_pos_embed", nn.initializers.normal(0.02), (self.d_model,))
        tokens = tokens.at[:, 0].add(start_embed.astype(self.dtype))
        if slot_condition is not None:
            tokens = tokens + slot_condition[:, :, None].astype(self.dtype)
        if self.text_vocab:
            text = nn.Embed(self.text_vocab, self.d_model, dtype=self.dtype, name="text_embed")(inputs["text_id"])
        else:
            text = nn.Dense(self.d_model, dtype=self.dtype, name="text_proj")(inputs["text"].astype(self.dtype))
        seq = jnp.concatenate([text[:, None], tokens.reshape(b, w * m, self.d_model)], axis=1)
        key_mask = jnp.concatenate([jnp.ones((b, 1), bool), jnp.repeat(mask, m, axis=1)], axis=1)
        if self.attention_keys not in ATTENTION_KEYS:
            raise ValueError(f"unknown attention_keys {self.attention_keys!r}; expected one of {ATTENTION_KEYS}")
        x, key_lengths, order = seq, None, None
        if self.attention_keys == "lengths":
            order = jnp.argsort(~key_mask, axis=1, stable=True)
            x = jnp.take_along_axis(seq, order[..., None], axis=1)
            key_lengths = key_mask.sum(axis=1, dtype=jnp.int32)
        for i in range(self.num_layers):
            x = EncoderBlock(self.d_model, self.num_heads, self.mlp_dim, self.dropout, self.dtype, self.attention,
                             self.attention_biases, name=f"block{i}")(
                x, key_mask, deterministic, key_lengths
            )
        x = nn.LayerNorm(dtype=self.dtype, name="ln_final")(x)
        if order is not None:
            x = jnp.take_along_axis(x, jnp.argsort(order, axis=1)[..., None], axis=1)
        return x[:, 1:].reshape(b, w, m * self.d_model)


class TwinHeads(nn.Module):
    """One MLP head per protocol; returns the routed head's output for every sample."""

    num_outputs: Sequence[int]  # per protocol; outputs are padded to the max
    hidden: int = 512
    layers: int = 2
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, fused, protocol):
        k_max = max(self.num_outputs)
        outs = []
        for p, k in enumerate(self.num_outputs):
            y = MLPHead(self.hidden, self.layers, k, self.dtype, name=f"head{p}")(fused)
            outs.append(jnp.pad(y, [(0, 0)] * (y.ndim - 1) + [(0, k_max - k)], constant_values=NEG_INF))
        outs = jnp.stack(outs, axis=0)  # [P, B, W, k_max]
        return jnp.take_along_axis(outs, protocol[None, :, None, None], axis=0)[0]


class StageModel(nn.Module):
    """Stage logits per slot.  `encode` and `readout` are the two halves of `__call__`, so a
    training step can run the backbones of both models as one batched computation."""

    num_stages: Sequence[int]  # K per protocol
    backbone: dict
    head_dim: int = 512
    head_layers: int = 2

    def setup(self):
        self.encoder = Backbone(**self.backbone, name="backbone")
        self.heads = TwinHeads(self.num_stages, self.head_dim, self.head_layers, name="heads")

    def encode(self, inputs, slot_condition=None, deterministic: bool = True):
        return self.encoder(inputs, slot_condition, deterministic)

    def readout(self, fused, protocol):
        return self.heads(fused, protocol)

    def __call__(self, inputs, deterministic: bool = True):
        return self.readout(self.encode(inputs, None, deterministic), inputs["protocol"])


class SubtaskModel(nn.Module):
    """Within-stage progress tau in [0, 1] per slot, conditioned on a stage per slot."""

    num_stages: Sequence[int]
    backbone: dict
    head_dim: int = 512
    head_layers: int = 2

    def setup(self):
        k_max = max(self.num_stages)
        d = self.backbone.get("d_model", 768)
        self.stage_table = nn.Embed(len(self.num_stages) * k_max, d, name="stage_embed")
        self.encoder = Backbone(**self.backbone, name="backbone")
        self.heads = TwinHeads([1] * len(self.num_stages), self.head_dim, self.head_layers, name="heads")

    def condition(self, protocol, stage):
        """The per-slot stage embedding [B, W, d] added to the slot's tokens."""
        return self.stage_table(protocol[:, None] * max(self.num_stages) + stage)

    def encode(self, inputs, slot_condition, deterministic: bool = True):
        return self.encoder(inputs, slot_condition, deterministic)

    def readout(self, fused, protocol):
        return jax.nn.sigmoid(self.heads(fused, protocol)[..., 0])

    def __call__(self, inputs, stage, deterministic: bool = True):
        cond = self.condition(inputs["protocol"], stage)
        return self.readout(self.encode(inputs, cond, deterministic), inputs["protocol"])


def predict_progress(stage_logits, tau, priors, protocol):
    """Inference-side progress: argmax stage, then y = P_{k-1} + alpha_bar_k * tau.

    `priors` is [P, k_max] (each protocol's alpha_bar, zero-padded); returns (stage, y).
    """
    stage = jnp.argmax(stage_logits, axis=-1)
    per_sample = jnp.asarray(priors)[protocol][:, None, :]  # [B, 1, k_max]
    return stage, progress_from_stage_tau(stage, tau, per_sample)
