"""The transformer backbone shared by the reward models: observation window -> per-slot features.

Per window slot, each modality (one visual token per camera, one joint-state token) is projected
to d_model; the task text is one more token; only slot 0 (the episode start) gets a learned
positional embedding, so the model cannot read absolute time off the slot order.  A pre-LN
transformer encoder processes the sequence under a slot-causal mask: every token of slot s
attends to the text token and to all tokens of the valid slots at or before s; invalid (masked)
slots are never keys.  The outputs of each slot's tokens are concatenated into a per-slot fused
representation for the heads (`sarm_jax.reward`).

Order comes from the mask.  With bidirectional attention and no positional embedding past slot
0 the encoder is permutation-equivariant over slots: a rewind slot (the window's slots after
the observation slots, showing earlier frames in reverse) would get exactly the output of the
observation slot showing the same frame, and reversing the window's time order would not change
the current frame's output, so a regression after progress could not be seen.  Under the mask a
slot's output is a function of the ordered history up to it, and a rewind slot sees the whole
forward history before it.  Slot indices stay invisible: moving masked slots elsewhere, the valid
ones keeping their order, changes no output.

Tokens are laid out slot-major (`[text, s0c0, s0c1, ..., s0state, s1c0, ...]`) and reshaped
back with the same layout, so timesteps and modalities never mix (the opensarm fault).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class EncoderBlock(nn.Module):
    """Pre-LN self-attention + MLP block.

    Only the query projection carries a bias: a key bias adds q.b_k to every score of a query,
    a constant the softmax removes (its gradient is exactly zero), and a value bias adds b_v to
    every attention output (the weights sum to 1 and the text token is always a valid key),
    which the output projection's bias absorbs.  So this spans the same functions as biases on
    all three, with a third of the bias gradients."""

    d_model: int
    num_heads: int
    mlp_dim: int
    dropout: float = 0.0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, attn_mask, deterministic: bool):
        """`attn_mask`: bool [B, 1, T, T] (query, key), the same for every head."""
        head_dim = self.d_model // self.num_heads
        h = nn.LayerNorm(dtype=self.dtype, name="ln_attn")(x)
        qkv = nn.DenseGeneral((3, self.num_heads, head_dim), use_bias=False, dtype=self.dtype, name="qkv")(h)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        q = q + self.param("q_bias", nn.initializers.zeros, (self.num_heads, head_dim)).astype(self.dtype)
        # XLA's attention, named: left to choose, jax may take cuDNN's, slower at these lengths.
        attn = jax.nn.dot_product_attention(q, k, v, mask=attn_mask, implementation="xla")
        attn = nn.DenseGeneral(self.d_model, axis=(-2, -1), dtype=self.dtype, name="out")(attn)
        x = x + nn.Dropout(self.dropout)(attn, deterministic=deterministic)
        h = nn.LayerNorm(dtype=self.dtype, name="ln_mlp")(x)
        h = nn.Dense(self.mlp_dim, dtype=self.dtype, name="mlp_in")(h)
        h = nn.Dense(self.d_model, dtype=self.dtype, name="mlp_out")(nn.gelu(h))
        return x + nn.Dropout(self.dropout)(h, deterministic=deterministic)


class PatchConv(nn.Module):
    """`nn.Conv(features, (k, k), strides=(s, s))` with 'SAME' padding, the same parameters
    (kernel [k, k, C, F], bias [F]) and initialisation, computed as one matrix product of the
    image's k x k patches with the flattened kernel.

    Why: the reward models run several conv encoders with their own weights as one vmapped
    computation (a SARM's two backbones, seeds trained together).  A vmapped convolution
    becomes a grouped one, which cuDNN runs through channel-slicing kernels at a fraction of
    a plain convolution's speed; a vmapped matrix product is a batched GEMM."""

    features: int
    kernel: int = 3
    stride: int = 2
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):  # [N, H, W, C] -> [N, ceil(H / s), ceil(W / s), F]
        k, s, c = self.kernel, self.stride, x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, c, self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        out = [-(-n // s) for n in x.shape[1:3]]
        # 'SAME': the total padding of each axis, its odd pixel on the high side (as XLA's).
        pads = [max((o - 1) * s + k - n, 0) for o, n in zip(out, x.shape[1:3])]
        x = jnp.pad(x.astype(self.dtype), [(0, 0)] + [(p // 2, p - p // 2) for p in pads] + [(0, 0)])
        patches = jnp.concatenate(
            [x[:, dy:dy + (out[0] - 1) * s + 1:s, dx:dx + (out[1] - 1) * s + 1:s] for dy in range(k) for dx in range(k)],
            axis=-1)  # [N, H', W', k * k * C], in the kernel's (row, column, channel) order
        return patches @ kernel.reshape(k * k * c, self.features).astype(self.dtype) + bias.astype(self.dtype)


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
            x = PatchConv(f, dtype=self.dtype, name=f"conv{i}")(x)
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


def slot_causal_mask(slot_mask, tokens_per_slot: int):
    """The attention mask [B, 1, T, T] (query, key) of the sequence `[text, slot 0 tokens, ...,
    slot W-1 tokens]`, T = 1 + W * tokens_per_slot, from the slot validity `slot_mask` [B, W].

    A query of slot s sees the keys of slots 0..s that are valid, and the text token.  The text
    token counts as slot 0: it is a key of every query, and as a query it sees only itself and
    slot 0.  Were it to read later slots it would carry their content back into every earlier
    slot from the second layer on, breaking causality; slot 0 (the episode start, always valid)
    is history to every slot, so reading it leaks nothing.  (The public SARM implementations
    repeat the text token per timestep in a modality-major layout, where a token-level causal
    mask lets text and state tokens read later frames' camera tokens.)"""
    b, w = slot_mask.shape
    slot_of = np.concatenate([[0], np.repeat(np.arange(w), tokens_per_slot)])  # static [T]
    causal = jnp.asarray(slot_of[None, :] <= slot_of[:, None])  # [T, T] (query, key)
    key_valid = jnp.concatenate([jnp.ones((b, 1), bool), jnp.repeat(slot_mask, tokens_per_slot, axis=1)], axis=1)
    return causal[None, None] & key_valid[:, None, None, :]


class Backbone(nn.Module):
    """Window -> per-slot fused representation [B, W, fused].

    Attention is slot-causal (`slot_causal_mask`): slot s's output depends on the text, the
    episode start and the valid slots 1..s in their order, never on later slots.  Observation
    slots run forward in time and rewind slots follow them, so a rewind slot reads the full
    forward history and then the frames already rewound: it differs from the observation slot
    that shows the same frame, which is what makes a regression after progress visible.  The
    mask is built once per forward and shared by all layers and heads."""

    d_model: int = 768
    num_layers: int = 8
    num_heads: int = 12
    mlp_dim: int = 3072
    dropout: float = 0.1
    encoder: str = "clip"  # clip: inputs are frozen embeddings; conv: pixels; state: no images
    use_joint_state: bool = True
    text_vocab: int = 0  # > 0: the task text is an id into a learned table (no frozen text encoder)
    dtype: jnp.dtype = jnp.float32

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
        attn_mask = slot_causal_mask(mask, m)
        x = seq
        for i in range(self.num_layers):
            x = EncoderBlock(self.d_model, self.num_heads, self.mlp_dim, self.dropout, self.dtype,
                             name=f"block{i}")(x, attn_mask, deterministic)
        x = nn.LayerNorm(dtype=self.dtype, name="ln_final")(x)
        return x[:, 1:].reshape(b, w, m * self.d_model)
