"""SARM's networks (paper Method): a stage model and a stage-conditioned subtask model.

Both run the shared `Backbone` (`sarm_jax.models.transformer`) over an observation window and
read it out through twin MLP heads, one per annotation protocol (sparse, dense); every sample
is routed to its own protocol's head.  Progress is `y = P_{k-1} + alpha_bar_k * tau`.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sarm_jax.data.annotations import progress_from_stage_tau
from sarm_jax.models.transformer import Backbone, MLPHead

NEG_INF = -1e9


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
