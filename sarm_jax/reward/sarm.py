"""SARM's networks (paper Method): a stage model and a stage-conditioned subtask model.

Both run the shared `Backbone` (`sarm_jax.models.transformer`) over an observation window and
read it out through twin MLP heads, one per annotation protocol (sparse, dense); every sample
is routed to its own protocol's head.  Progress is `y = P_{k-1} + alpha_bar_k * tau`.

Encoder kind `env_state` (`EnvStateBackbone`, chosen by `backbone_module`): the per-frame
feature in place of an image's is the simulator's environment state (the datasets'
`environment_state` extra, the env's `privileged` observation: object poses, the goal), embedded
by a small MLP; it needs no rendering, so the same model scores MJX worlds in the loop
(`sarm_jax.rl.inloop_reward`).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sarm_jax.data.annotations import progress_from_stage_tau
from sarm_jax.models.transformer import Backbone, MLPHead

NEG_INF = -1e9
ENV_STATE_ENCODER = "env_state"  # encoder kind, and the model-input key of its per-frame state [B, W, P]


class EnvStateEmbed(nn.Module):
    """Environment state [..., P] -> a per-frame feature [..., hidden]: `layers` GELU layers.

    It ends in a nonlinearity: the backbone's visual projection is the linear map after it."""

    hidden: int
    layers: int = 2
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = x.astype(self.dtype)
        for i in range(self.layers):
            x = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype, name=f"dense{i}")(x))
        return x


class EnvStateBackbone(nn.Module):
    """`Backbone` over windows whose frame feature is the embedded environment state.

    `backbone` holds `Backbone`'s fields (encoder "env_state") plus `env_hidden`, the MLP's
    width.  The embedding takes the place of one camera's frozen image embedding, so the
    transformer is `Backbone`'s feature-vector path unchanged: one frame token and one joint-state
    token per slot.  Its parameters sit under this module, so each model keeps one "backbone"
    subtree (what the fused GPU step stacks)."""

    backbone: dict

    @nn.compact
    def __call__(self, inputs: dict, slot_condition=None, deterministic: bool = True):
        cfg = dict(self.backbone)
        hidden = cfg.pop("env_hidden")
        dtype = cfg.get("dtype", jnp.float32)
        feature = EnvStateEmbed(hidden, dtype=dtype, name="env_embed")(inputs[ENV_STATE_ENCODER])  # [B, W, hidden]
        # Backbone's "clip" path reads per-frame feature vectors [B, W, C, E]; here C = 1.
        frames = {**inputs, "frames": feature[:, :, None]}
        cfg["encoder"] = "clip"
        return Backbone(**cfg, name="transformer")(frames, slot_condition, deterministic)


def backbone_module(backbone: dict, name: str = "backbone") -> nn.Module:
    """The backbone of a model config (`reward.model.backbone_config`): `EnvStateBackbone` for the
    env_state encoder, else `Backbone` itself."""
    if backbone.get("encoder") == ENV_STATE_ENCODER:
        return EnvStateBackbone(dict(backbone), name=name)
    return Backbone(**backbone, name=name)


def env_state_dim(param_tree) -> int | None:
    """The environment-state size a model's parameters read (the first embedding layer's input),
    None for models without the env_state encoder.  `param_tree`: one model's parameters, or
    {"stage": ..., "subtask": ...} of a SARM learner."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(param_tree):
        key = jax.tree_util.keystr(path)
        if "['env_embed']['dense0']['kernel']" in key:
            return int(leaf.shape[-2])
    return None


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
        self.encoder = backbone_module(self.backbone)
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
        d = self.backbone["d_model"]
        self.stage_table = nn.Embed(len(self.num_stages) * k_max, d, name="stage_embed")
        self.encoder = backbone_module(self.backbone)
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
