"""Training state and the jitted update of SARM (jaxrl_m style: `create`, then `update`).

Loss (paper Appendix): cross-entropy of the stage model plus MSE of the subtask model's tau,
both averaged over valid slots only, so padding and absent rewind slots change nothing.  The
subtask model is conditioned on the ground-truth stage with probability `gt_stage_prob`,
otherwise on the stage model's (stop-gradient) prediction, as at inference: exactly
round((1 - gt_stage_prob) * B) samples of each batch, drawn per step, see the prediction.

A `fused` learner (the GPU path) runs the two backbones of a training step as one batched
(vmapped) computation: the same arithmetic in half as many, twice as large kernels, which is
what a small-batch step on a GPU is bound by.  The conditioning prediction then needs a stage
forward pass before the fused one, run in inference mode on the drawn samples only.  It stores
both backbones stacked and the small tensors packed (`PairedLayout`), and differentiates at its
large matrices in the compute dtype, whose cast it keeps between steps (`compute_copy`).  An
unfused learner (the CPU path) keeps the ordinary per-tensor tree; `param_tree()` gives the
{"stage": ..., "subtask": ...} pytree of either.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from sarm_jax.models.param_storage import PairedLayout, compute_copy, large_in, param_tree, store
from sarm_jax.reward.augment import random_shift
from sarm_jax.reward.sarm import ENV_STATE_ENCODER, StageModel, SubtaskModel, predict_progress

INPUT_KEYS = ("frames", ENV_STATE_ENCODER, "text", "text_id", "state", "mask", "protocol")
TARGET_KEYS = ("stage", "tau", "progress")


def make_optimizer(learning_rate: float, weight_decay: float, total_steps: int,
                   warmup_steps: int, grad_clip_norm: float, mu_dtype=None) -> optax.GradientTransformation:
    """AdamW with linear warmup, cosine decay and global-norm clipping.

    `mu_dtype` (bfloat16 where the model computes in bfloat16) stores the first moment at lower
    precision: less optimizer memory traffic per step.
    """
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, learning_rate, max(1, warmup_steps), max(warmup_steps + 1, total_steps), end_value=learning_rate * 0.01
    )
    tx = optax.adamw(schedule, weight_decay=weight_decay, mu_dtype=mu_dtype)
    if grad_clip_norm > 0:  # 0: no clipping
        tx = optax.chain(optax.clip_by_global_norm(grad_clip_norm), tx)
    return tx


def masked_mean(x, mask):
    mask = mask.astype(jnp.float32)
    return (x * mask).sum() / jnp.maximum(mask.sum(), 1.0)


class SARMLearner(struct.PyTreeNode):
    step: jax.Array
    params: Any  # the pytree {"stage": ..., "subtask": ...}, or stored in `layout` (fused)
    opt_state: Any
    rng: jax.Array
    priors: jax.Array  # [P, k_max] alpha_bar per protocol, zero-padded
    stage_model: StageModel = struct.field(pytree_node=False)
    subtask_model: SubtaskModel = struct.field(pytree_node=False)
    tx: optax.GradientTransformation = struct.field(pytree_node=False)
    gt_stage_prob: float = struct.field(pytree_node=False, default=0.75)
    layout: PairedLayout | None = struct.field(pytree_node=False, default=None)  # set: fused
    grad_dtype: Any = struct.field(pytree_node=False, default=None)  # of the large matrices' gradients
    compute_copy: Any = None  # the packed matrices in grad_dtype, kept between steps
    ema_params: Any = None  # an exponential moving average of `params` (same layout), when kept
    ema_decay: float = struct.field(pytree_node=False, default=0.0)
    random_shift: int = struct.field(pytree_node=False, default=0)  # pixels, training windows only

    @classmethod
    def create(cls, rng, example_inputs: dict, num_stages: Sequence[int], priors, backbone: dict,
               tx: optax.GradientTransformation, head_dim: int = 512, head_layers: int = 2,
               gt_stage_prob: float = 0.75, fused: bool = False, ema_decay: float = 0.0,
               random_shift: int = 0) -> "SARMLearner":
        """`fused`: the GPU step (see the module docstring); the gradients of its large matrices
        come in the backbone's compute dtype when that is not float32 (the same values).
        `ema_decay` > 0 keeps an EMA of the parameters that inference and evaluation use
        (`update_ema`); `random_shift` shifts training frames (`augment.random_shift`)."""
        num_stages = tuple(int(k) for k in num_stages)
        stage_model = StageModel(num_stages, dict(backbone), head_dim, head_layers)
        subtask_model = SubtaskModel(num_stages, dict(backbone), head_dim, head_layers)
        r_stage, r_sub, rng = jax.random.split(rng, 3)
        inputs = {k: jnp.asarray(v) for k, v in example_inputs.items() if k in INPUT_KEYS}
        stage0 = jnp.zeros(inputs["mask"].shape, jnp.int32)
        params = {
            "stage": stage_model.init(r_stage, inputs)["params"],
            "subtask": subtask_model.init(r_sub, inputs, stage0)["params"],
        }
        layout, grad_dtype = None, None
        if fused:
            params, layout = store(params, (("stage", "subtask"), "backbone"))
            dtype = jnp.dtype(backbone.get("dtype", jnp.float32))
            grad_dtype = None if dtype == jnp.float32 else dtype
        copy = compute_copy(params, layout, grad_dtype) if layout is not None else None
        return cls(jnp.zeros((), jnp.int32), params, tx.init(params), rng, jnp.asarray(priors, jnp.float32),
                   stage_model, subtask_model, tx, gt_stage_prob, layout, grad_dtype, copy,
                   initial_ema(params, ema_decay), float(ema_decay), int(random_shift))

    @property
    def fused(self) -> bool:
        return self.layout is not None

    def param_tree(self, params=None):
        """The parameter pytree {"stage": ..., "subtask": ...} of `params` (default: the ones
        inference uses, `inference_params`)."""
        return param_tree(inference_params(self) if params is None else params, self.layout)

    def _forward(self, params, inputs, targets, rng, deterministic: bool):
        """(stage logits, tau) of the per-model parameter tree, the two models in sequence."""
        r_drop1, r_drop2, r_cond = jax.random.split(rng, 3)
        logits = self.stage_model.apply({"params": params["stage"]}, inputs, deterministic,
                                        rngs={"dropout": r_drop1})
        cond = self._conditioning_stage(logits, targets, r_cond)
        tau = self.subtask_model.apply({"params": params["subtask"]}, inputs, cond, deterministic,
                                       rngs={"dropout": r_drop2})
        return logits, tau

    def _conditioning_stage(self, logits, targets, r_cond):
        """The stage the subtask model sees: the stage model's stop-gradient prediction (always at
        inference), in training the truth for the samples `_uses_prediction` does not draw."""
        predicted = jax.lax.stop_gradient(jnp.argmax(logits, -1))
        if targets is None:
            return predicted
        return jnp.where(self._uses_prediction(logits.shape[0], r_cond)[:, None], predicted, targets["stage"])

    def _prediction_rows(self, b: int, r_cond):
        """The rows conditioned on the predicted stage: exactly round((1 - gt_stage_prob) * b) of
        them, a random choice per step."""
        n = int(round((1.0 - self.gt_stage_prob) * b))
        return jax.random.permutation(r_cond, b)[:n]

    def _uses_prediction(self, b: int, r_cond) -> jax.Array:
        """[b] bool: which samples the subtask model sees the predicted stage for (in training)."""
        return jnp.zeros((b,), bool).at[self._prediction_rows(b, r_cond)].set(True)

    def _fused_views(self, params):
        """(per-model parameters without the backbones, both backbones stacked [2, ...] in the
        compute dtype) of stored `params`."""
        dt = jnp.dtype(self.stage_model.backbone.get("dtype", jnp.float32))
        rest, pair = self.layout.unravel_pair(params)
        # The cast is the one the layers would do anyway (flax promotes parameters to the compute
        # dtype); done once here, on the stacked tensors.
        return rest, jax.tree.map(lambda x: x.astype(dt), pair)

    def _fused_forward(self, params, inputs, targets, rng, deterministic: bool):
        """The training forward of stored `params` with both backbones in one vmapped computation.

        The stage prediction that conditions the subtask model needs a stage forward pass before
        it: in inference mode, over only the rows that use it (see `_prediction_rows`)."""
        r_drop1, r_drop2, r_cond = jax.random.split(rng, 3)
        rest, backbones = self._fused_views(params)
        stage_params = {**rest["stage"], "backbone": jax.tree.map(lambda x: x[0], backbones)}
        protocol = inputs["protocol"]
        cond = jnp.asarray(targets["stage"])
        rows = self._prediction_rows(protocol.shape[0], r_cond)
        if rows.shape[0]:
            sub = jax.tree.map(lambda x: x[rows], inputs)
            predicted = jnp.argmax(self.stage_model.apply({"params": stage_params}, sub, True), -1)
            cond = cond.at[rows].set(jax.lax.stop_gradient(predicted))
        cond_embed = self.subtask_model.apply({"params": rest["subtask"]}, protocol, cond,
                                              method=SubtaskModel.condition)

        def encode(p, slot_condition, key):
            return self.stage_model.apply({"params": {"backbone": p}}, inputs, slot_condition, deterministic,
                                          rngs={"dropout": key}, method=StageModel.encode)

        # The stage model's slot condition is zero: adding it changes nothing.
        fused = jax.vmap(encode)(backbones, jnp.stack([jnp.zeros_like(cond_embed), cond_embed]),
                                 jnp.stack([r_drop1, r_drop2]))
        logits = self.stage_model.apply({"params": rest["stage"]}, fused[0], protocol, method=StageModel.readout)
        tau = self.subtask_model.apply({"params": rest["subtask"]}, fused[1], protocol,
                                       method=SubtaskModel.readout)
        return logits, tau

    def loss(self, params, batch, rng, deterministic: bool = False):
        """Loss of stored `params` (in the learner's layout)."""
        inputs = {k: batch[k] for k in INPUT_KEYS if k in batch}
        if self.fused:
            logits, tau = self._fused_forward(params, inputs, batch, rng, deterministic)
        else:
            logits, tau = self._forward(self.param_tree(params), inputs, batch, rng, deterministic)
        mask = batch["mask"]
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, batch["stage"])
        se = (tau - batch["tau"]) ** 2
        stage_loss, tau_loss = masked_mean(ce, mask), masked_mean(se, mask)
        stage, progress = predict_progress(logits, tau, self.priors, batch["protocol"])
        info = {
            "loss": stage_loss + tau_loss,
            "stage_loss": stage_loss,
            "tau_loss": tau_loss,
            "stage_accuracy": masked_mean(stage == batch["stage"], mask),
            "progress_mse": masked_mean((progress - batch["progress"]) ** 2, mask),
        }
        return stage_loss + tau_loss, info

    def update(self, batch) -> tuple["SARMLearner", dict]:
        return gradient_step(self, batch)

    def predict(self, inputs) -> dict:
        """Stage, tau and progress per slot, conditioned on the predicted stage (inference)."""
        inputs = {k: inputs[k] for k in INPUT_KEYS if k in inputs}
        logits, tau = self._forward(self.param_tree(), inputs, None, jax.random.PRNGKey(0), True)
        stage, progress = predict_progress(logits, tau, self.priors, inputs["protocol"])
        probs = jax.nn.softmax(logits, -1)
        return {"stage": stage, "stage_probs": probs, "tau": tau, "progress": progress}

    def predict_heads(self, inputs) -> jax.Array:
        """Progress per slot under every protocol head, [P, B, W] (`inputs["protocol"]` is ignored).

        The stage backbone does not depend on the protocol (only its readout does), so it runs
        once; the subtask model, conditioned on a protocol's stage embedding, runs once per head
        as one batch of P x B windows.  Equal to `predict` with each protocol in turn."""
        inputs = {k: inputs[k] for k in INPUT_KEYS if k in inputs and k != "protocol"}
        params = self.param_tree()
        b = inputs["mask"].shape[0]
        heads = self.priors.shape[0]
        protocol = jnp.repeat(jnp.arange(heads, dtype=jnp.int32), b)
        fused = self.stage_model.apply({"params": params["stage"]}, inputs, None, True, method=StageModel.encode)
        logits = self.stage_model.apply({"params": params["stage"]}, jnp.tile(fused, (heads, 1, 1)), protocol,
                                        method=StageModel.readout)
        tiled = jax.tree.map(lambda x: jnp.tile(x, (heads,) + (1,) * (x.ndim - 1)), inputs)
        tiled["protocol"] = protocol
        stage = jnp.argmax(logits, -1)
        tau = self.subtask_model.apply({"params": params["subtask"]}, tiled, stage, True)
        _, progress = predict_progress(logits, tau, self.priors, protocol)
        return progress.reshape((heads, b) + progress.shape[1:])

    def evaluate(self, batch) -> dict:
        _, info = self.loss(inference_params(self), batch, jax.random.PRNGKey(0), deterministic=True)
        pred = self.predict(batch)
        info["progress_mse_inference"] = masked_mean((pred["progress"] - batch["progress"]) ** 2, batch["mask"])
        return info


def initial_ema(params, decay: float):
    """The EMA a learner starts with: a copy of its parameters, or None when `decay` is 0."""
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"model.ema_decay must be in [0, 1), got {decay}")
    return jax.tree.map(jnp.array, params) if decay > 0 else None


def inference_params(learner):
    """The stored parameters inference and evaluation use: the EMA where the learner keeps one."""
    return learner.params if learner.ema_params is None else learner.ema_params


def update_ema(ema, params, decay: float, step):
    """One EMA step towards `params`, after optimizer step `step` (0-based).  The decay is
    warmed up as min(decay, (1 + step) / (10 + step)), so the random initialisation's weight in
    the average fades within the first hundred steps instead of ~1 / (1 - decay)."""
    d = jnp.minimum(decay, (1.0 + step) / (10.0 + step)).astype(jnp.float32)
    return jax.tree.map(lambda e, p: (d * e + (1.0 - d) * p).astype(e.dtype), ema, params)


# Folded into a step's key for the augmentation's draws, so that the dropout and conditioning
# draws of the loss stay what they are without augmentation.
_AUGMENT_STREAM = 0x5A17


def gradient_step(learner, batch):
    """One optimizer step of a learner with `loss(params, batch, rng)`; dropout keys from (rng, step).

    Works on the stored parameters as they are (packed: the small tensors' gradient, moments and
    update are single vectors).  A learner's `grad_dtype` differentiates at its large matrices
    cast to that dtype (its kept `compute_copy`); the optimizer still updates the float32
    parameters.  A `random_shift` shifts the batch's frames first, and a kept EMA follows the
    updated parameters."""
    rng = jax.random.fold_in(learner.rng, learner.step)
    if learner.random_shift > 0 and "frames" in batch and batch["frames"].dtype == jnp.uint8:
        shifted = random_shift(batch["frames"], jax.random.fold_in(rng, _AUGMENT_STREAM), learner.random_shift)
        batch = {**batch, "frames": shifted}
    dtype, copy = getattr(learner, "grad_dtype", None), getattr(learner, "compute_copy", None)
    view = large_in(learner.params, learner.layout, dtype, copy)
    grads, info = jax.grad(learner.loss, has_aux=True)(view, batch, rng)
    if view is not learner.params:
        # Back to the parameters' dtype, so clipping's norm and AdamW see the float32 path's exact
        # values; XLA fuses the upcast into its consumers, nothing float32 is written.
        grads = jax.tree.map(lambda g, p: g.astype(p.dtype), grads, learner.params)
    updates, opt_state = learner.tx.update(grads, learner.opt_state, learner.params)
    info["grad_norm"] = optax.tree_utils.tree_norm(grads)
    params = optax.apply_updates(learner.params, updates)
    kept = {} if copy is None else {"compute_copy": compute_copy(params, learner.layout, dtype)}
    if learner.ema_params is not None:
        kept["ema_params"] = update_ema(learner.ema_params, params, learner.ema_decay, learner.step)
    return learner.replace(step=learner.step + 1, params=params, opt_state=opt_state, **kept), info


def pad_priors(proportions: Sequence[np.ndarray]) -> np.ndarray:
    k_max = max(len(p) for p in proportions)
    out = np.zeros((len(proportions), k_max), np.float32)
    for i, p in enumerate(proportions):
        out[i, : len(p)] = p
    return out


def count_params(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


