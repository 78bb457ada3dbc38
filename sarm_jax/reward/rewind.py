"""ReWiND baseline: frame-index progress labels (t / T) and one regression head.

The backbone matches SARM's (same `Backbone`, same size), trained on the same windows with
rewind augmentation and language perturbation, so the comparison isolates the labels and the
stage decomposition.  Progress is regressed directly, through a sigmoid, with a masked MSE.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import flax.struct as struct
import jax
import jax.numpy as jnp
import optax

from sarm_jax.models.param_storage import PackedLayout, param_tree, store
from sarm_jax.models.transformer import MLPHead
from sarm_jax.reward.sarm import backbone_module
from sarm_jax.reward.sarm_learner import INPUT_KEYS, gradient_step, inference_params, initial_ema, masked_mean


class ReWiNDModel(nn.Module):
    backbone: dict
    head_dim: int = 512
    head_layers: int = 2

    @nn.compact
    def __call__(self, inputs, deterministic: bool = True):
        fused = backbone_module(self.backbone)(inputs, None, deterministic)
        return jax.nn.sigmoid(MLPHead(self.head_dim, self.head_layers, 1, name="head")(fused)[..., 0])


class ReWiNDLearner(struct.PyTreeNode):
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array
    model: ReWiNDModel = struct.field(pytree_node=False)
    tx: optax.GradientTransformation = struct.field(pytree_node=False)
    layout: PackedLayout | None = struct.field(pytree_node=False, default=None)
    ema_params: Any = None  # as SARMLearner's
    ema_decay: float = struct.field(pytree_node=False, default=0.0)
    random_shift: int = struct.field(pytree_node=False, default=0)

    @classmethod
    def create(cls, rng, example_inputs, backbone: dict, tx, head_dim: int = 512, head_layers: int = 2,
               packed: bool = False, ema_decay: float = 0.0, random_shift: int = 0):
        """`packed`: the small tensors in one vector (`PackedLayout`; the GPU path); `ema_decay`
        and `random_shift` as `SARMLearner.create`'s."""
        model = ReWiNDModel(dict(backbone), head_dim, head_layers)
        r_init, rng = jax.random.split(rng)
        inputs = {k: jnp.asarray(v) for k, v in example_inputs.items() if k in INPUT_KEYS}
        params = model.init(r_init, inputs)["params"]
        layout = None
        if packed:
            params, layout = store(params)
        return cls(jnp.zeros((), jnp.int32), params, tx.init(params), rng, model, tx, layout,
                   initial_ema(params, ema_decay), float(ema_decay), int(random_shift))

    def param_tree(self, params=None):
        """The parameter pytree of `params` (default: the ones inference uses)."""
        return param_tree(inference_params(self) if params is None else params, self.layout)

    def loss(self, params, batch, rng, deterministic: bool = False):
        inputs = {k: batch[k] for k in INPUT_KEYS if k in batch}
        y = self.model.apply({"params": self.param_tree(params)}, inputs, deterministic, rngs={"dropout": rng})
        mse = masked_mean((y - batch["progress"]) ** 2, batch["mask"])
        return mse, {"loss": mse, "progress_mse": mse}

    def update(self, batch):
        return gradient_step(self, batch)

    def predict(self, inputs) -> dict:
        inputs = {k: inputs[k] for k in INPUT_KEYS if k in inputs}
        return {"progress": self.model.apply({"params": self.param_tree()}, inputs, True)}

    def predict_heads(self, inputs) -> jax.Array:
        """Progress per slot of the one head, [1, B, W] (the SARMLearner.predict_heads shape)."""
        return self.predict(inputs)["progress"][None]

    def evaluate(self, batch) -> dict:
        _, info = self.loss(inference_params(self), batch, jax.random.PRNGKey(0), deterministic=True)
        info["progress_mse_inference"] = info["progress_mse"]
        return info
