"""The diffusion policy's training state and jitted update, for BC and RA-BC (jaxrl_m style).

`PolicyLearner.create` builds the denoiser (`unet.ConditionalUnet1D` or
`transformer.TransformerDenoiser`), its AdamW optimizer, the EMA copy, the [-1, 1] normaliser
of the dataset's statistics and the RA-BC statistics; `update(batch)` takes one optimizer step;
`act(obs, rng)` samples action chunks by DDIM from the EMA weights.

A batch is ``{"obs": [B, n_obs, D], "action": [B, H, A]}`` in raw units (normalised inside),
plus ``"progress_delta": [B]`` (paper Eq. 4, the reward model's progress gain over the executed
chunk) in RA-BC mode. Every step computes the per-item diffusion loss [B]
(`diffusion.per_item_loss`) and the normalised weighted objective
``sum(w l) / (sum(w) + eps)`` (`rabc.weighted_loss`, Eq. 5) with

- ``mode="bc"``: ``w = 1`` for every item, the behaviour-cloning loss;
- ``mode="rabc"``: ``w = rabc_weights(r, mu, sigma, kappa)`` (Eq. 6-7), where (mu, sigma) are
  the Welford statistics of every delta seen so far, this batch's included
  (``statistics="online"``, the paper's choice; the mean is clamped at 0), or fixed statistics
  of all the dataset's deltas computed once at `create` (``statistics="global"``, LeRobot's).

Both modes run the same code, so RA-BC with every weight 1 is BC exactly. Under `jax.jit` with
a batch sharded over a `parallel.make_mesh()` mesh the step is the global-batch step: the
Welford update, weights, loss and gradient all reduce over the whole batch.

The EMA follows Chi et al.'s warm-up decay (`ema.decay_for_update`); the normaliser, EMA
weights and Welford statistics are pytree fields, so they are checkpointed with the learner.
"""

from __future__ import annotations

import functools
from functools import partial
from typing import Any, Mapping

import flax.linen as nn
import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from sarm_jax.models.precision import compute_dtype
from sarm_jax.policy import diffusion, ema, rabc
from sarm_jax.policy.normalize import MinMaxNormalizer
from sarm_jax.policy.transformer import TransformerDenoiser
from sarm_jax.policy.unet import ConditionalUnet1D

MODES = ("bc", "rabc")
STATISTICS = ("online", "global")


def make_denoiser(model_config, action_dim: int, dtype) -> nn.Module:
    """The denoiser of ``config.model`` (kind "unet" or "transformer") computing in ``dtype``."""
    kind = model_config.kind
    if kind == "unet":
        u = model_config.unet
        return ConditionalUnet1D(action_dim, tuple(u.down_dims), u.kernel_size, u.n_groups,
                                 u.diffusion_step_embed_dim, dtype)
    if kind == "transformer":
        t = model_config.transformer
        return TransformerDenoiser(action_dim, t.n_layer, t.n_head, t.n_emb, t.p_drop_emb, t.p_drop_attn,
                                   t.causal_attn, t.n_cond_layers, dtype)
    raise ValueError(f"model.kind must be 'unet' or 'transformer', got {kind!r}")


def make_optimizer(train_config) -> tuple[optax.GradientTransformation, Any]:
    """(AdamW, its learning-rate schedule): linear warm-up from 0 then cosine decay to 0 over
    ``num_steps`` (diffusers' "cosine" schedule, as Chi uses it), or a constant rate; optional
    global-norm clipping.

    Equal settings return the same objects, so learners created twice with one config have
    equal static fields and share their compiled update."""
    t = train_config
    b1, b2 = t.betas
    return _optimizer(str(t.lr_schedule), float(t.learning_rate), int(t.warmup_steps), int(t.num_steps),
                      float(b1), float(b2), float(t.adam_eps), float(t.weight_decay), float(t.grad_clip_norm or 0))


@functools.lru_cache(maxsize=None)
def _optimizer(kind, lr, warmup_steps, num_steps, b1, b2, eps, weight_decay, clip):
    if kind == "cosine":
        warm = max(1, warmup_steps)
        schedule = optax.warmup_cosine_decay_schedule(0.0, lr, warm, max(warm + 1, num_steps), 0.0)
    elif kind == "constant":
        schedule = optax.constant_schedule(lr)
    else:
        raise ValueError(f"train.lr_schedule must be 'cosine' or 'constant', got {kind!r}")
    tx = optax.adamw(schedule, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay)
    if clip > 0:
        tx = optax.chain(optax.clip_by_global_norm(clip), tx)
    return tx, schedule


# Initialisation runs once per learner; XLA's CPU backend spends most of a small model's compile
# time optimising code that is then run a single time, so it is compiled unoptimised.
@partial(jax.jit, static_argnums=0, compiler_options={"xla_backend_optimization_level": 0})
def _init_params(model, key, *example):
    return model.init(key, *example)["params"]


@partial(jax.jit, static_argnums=0)
def _init_opt_state(tx, params):
    return tx.init(params)


def _f32_state(state) -> rabc.WelfordState:
    return rabc.WelfordState(*(jnp.asarray(x, jnp.float32) for x in state))


class PolicyLearner(struct.PyTreeNode):
    step: jax.Array
    params: Any
    ema_params: Any
    opt_state: Any
    rng: jax.Array
    normalizer: MinMaxNormalizer
    welford: rabc.WelfordState  # RA-BC delta statistics: running ("online") or fixed ("global")
    # True for "global" statistics. A traced flag, not a static field: the online and global
    # learners share one compiled update.
    frozen_stats: jax.Array
    kappa: jax.Array  # RA-BC's threshold for weight 1 (unused in "bc" mode)
    schedule: diffusion.NoiseSchedule
    model: nn.Module = struct.field(pytree_node=False)
    tx: optax.GradientTransformation = struct.field(pytree_node=False)
    lr_schedule: Any = struct.field(pytree_node=False)
    mode: str = struct.field(pytree_node=False, default="bc")
    horizon: int = struct.field(pytree_node=False, default=16)
    n_obs_steps: int = struct.field(pytree_node=False, default=2)
    n_action_steps: int = struct.field(pytree_node=False, default=8)
    num_inference_steps: int = struct.field(pytree_node=False, default=10)
    eta: float = struct.field(pytree_node=False, default=0.0)
    clip_sample: float = struct.field(pytree_node=False, default=1.0)
    rabc_eps: float = struct.field(pytree_node=False, default=1e-6)
    ema_config: tuple = struct.field(pytree_node=False, default=(0.75, 0.9999, 0.0, 1.0, 0))
    evaluate_ema: bool = struct.field(pytree_node=False, default=True)

    @classmethod
    def create(cls, rng, config, obs_dim: int, action_dim: int, stats: Mapping, kappa: float | None = None,
               global_deltas=None, dtype=None) -> "PolicyLearner":
        """A fresh learner for ``config`` (`configs/policy_common.policy_config()` or a task's).

        Args:
          rng: PRNG key; parameter initialisation and every training draw derive from it.
          obs_dim, action_dim: D and A of the raw observation and action vectors.
          stats: dataset statistics ``{"obs": (min, max), "action": (min, max)}`` ([D], [A]).
          kappa: RA-BC's threshold (a positive float, e.g. from `rabc.auto_kappa`); required in
            "rabc" mode, ignored in "bc" mode.
          global_deltas: every training frame's progress delta, required when
            ``rabc.statistics == "global"``.
          dtype: compute dtype; default from ``config.model.dtype`` ("auto": bfloat16 on GPUs).

        Raises:
          ValueError: on an unknown mode, statistics or model kind, a missing or non-positive
            kappa in "rabc" mode, missing global deltas, or stats whose sizes differ from
            ``obs_dim`` / ``action_dim``.
        """
        mode = config.mode
        if mode not in MODES:
            raise ValueError(f"policy mode must be one of {MODES}, got {mode!r}")
        statistics = config.rabc.statistics
        if statistics not in STATISTICS:
            raise ValueError(f"rabc.statistics must be one of {STATISTICS}, got {statistics!r}")
        kappa_value = 1.0
        if mode == "rabc":
            if kappa is None or isinstance(kappa, str) or not float(kappa) > 0:
                raise ValueError(f"RA-BC needs a positive float kappa at create (resolve 'auto' with "
                                 f"rabc.auto_kappa first), got {kappa!r}")
            kappa_value = float(kappa)
        welford = _f32_state(rabc.welford_init())
        if mode == "rabc" and statistics == "global":
            if global_deltas is None:
                raise ValueError("rabc.statistics='global' needs global_deltas (every training frame's progress delta)")
            welford = _f32_state(rabc.global_stats(np.asarray(global_deltas, np.float64)))

        normalizer = MinMaxNormalizer.from_stats(stats)
        for field, want in (("obs", obs_dim), ("action", action_dim)):
            if normalizer.dim(field) != want:
                raise ValueError(f"normaliser stats[{field!r}] have {normalizer.dim(field)} dimensions, expected {want}")

        p = config.policy
        d = config.diffusion
        if d.prediction != "epsilon":
            raise ValueError(f"diffusion.prediction must be 'epsilon', got {d.prediction!r}")
        schedule = diffusion.NoiseSchedule.create(d.beta_schedule, d.num_train_steps)
        diffusion.ddim_timesteps(d.num_train_steps, d.num_inference_steps)  # fails early on a bad count
        dt = compute_dtype(config.model.dtype) if dtype is None else jnp.dtype(dtype)
        model = make_denoiser(config.model, action_dim, dt)
        r_init, rng = jax.random.split(rng)
        example = (jnp.zeros((1, p.horizon, action_dim)), jnp.zeros((1,), jnp.int32),
                   jnp.zeros((1, p.n_obs_steps, obs_dim)))
        params = _init_params(model, r_init, *example)
        tx, lr_schedule = make_optimizer(config.train)
        e = config.ema
        return cls(
            step=jnp.zeros((), jnp.int32), params=params,
            # Own buffers: an update that donates the learner must not see one buffer twice.
            ema_params=jax.tree.map(lambda x: jnp.array(x, copy=True), params),
            opt_state=_init_opt_state(tx, params), rng=rng, normalizer=normalizer, welford=welford,
            frozen_stats=jnp.asarray(mode == "rabc" and statistics == "global"),
            kappa=jnp.asarray(kappa_value, jnp.float32), schedule=schedule,
            model=model, tx=tx, lr_schedule=lr_schedule, mode=mode, horizon=int(p.horizon),
            n_obs_steps=int(p.n_obs_steps), n_action_steps=int(p.n_action_steps),
            num_inference_steps=int(d.num_inference_steps), eta=float(d.eta), clip_sample=float(d.clip_sample),
            rabc_eps=float(config.rabc.eps),
            ema_config=(float(e.power), float(e.max_value), float(e.min_value), float(e.inv_gamma),
                        int(e.update_after_step)),
            evaluate_ema=bool(e.evaluate_ema),
        )

    # ----------------------------------------------------------------------------------------

    def _check(self, name: str, x, shape: tuple) -> None:
        got = tuple(np.shape(x))
        if len(got) != len(shape) or any(w is not None and g != w for g, w in zip(got, shape)):
            want = tuple("B" if w is None else w for w in shape)
            raise ValueError(f"policy batch field {name!r} has shape {got}, expected {want}")

    def check_batch(self, batch: Mapping) -> None:
        """Raises ValueError naming the field when a batch does not fit this learner."""
        for k in ("obs", "action"):
            if k not in batch:
                raise ValueError(f"policy batch has no {k!r} field (got {sorted(batch)})")
        self._check("obs", batch["obs"], (None, self.n_obs_steps, self.normalizer.dim("obs")))
        self._check("action", batch["action"], (None, self.horizon, self.normalizer.dim("action")))
        if self.mode == "rabc":
            if "progress_delta" not in batch:
                raise ValueError("RA-BC batch has no 'progress_delta' field: every item needs its chunk's progress delta")
            self._check("progress_delta", batch["progress_delta"], (np.shape(batch["obs"])[0],))

    def denoiser(self, params, obs_normalized, train: bool = False, dropout_key=None):
        """``denoise(noisy, timesteps)`` of ``params`` conditioned on normalised observations."""
        rngs = {"dropout": dropout_key} if dropout_key is not None else {}

        def denoise(x, t):
            return self.model.apply({"params": params}, x, t, obs_normalized, train, rngs=rngs)

        return denoise

    def per_item_loss(self, params, batch, rng, train: bool = True):
        """[B] diffusion loss of each item (mean over horizon and action dims), draws from ``rng``."""
        obs = self.normalizer.normalize("obs", batch["obs"])
        x0 = self.normalizer.normalize("action", batch["action"])
        k_noise, k_drop = jax.random.split(rng)
        t, noise = diffusion.draw_training_noise(k_noise, x0.shape, self.schedule.num_train_steps)
        denoise = self.denoiser(params, obs, train, k_drop if train else None)
        return diffusion.per_item_loss(denoise, x0, self.schedule, t, noise)

    def loss(self, params, batch, rng, weights):
        """(``sum(w l) / (sum(w) + eps)``, per-item losses) for given weights [B]."""
        losses = self.per_item_loss(params, batch, rng)
        return rabc.weighted_loss(losses, weights, self.rabc_eps), losses

    def weights(self, batch):
        """(weights [B], the Welford state after this batch): ones in "bc" mode; Eq. 6-7 with
        the online statistics updated by this batch's deltas, or the fixed global ones."""
        b = jnp.shape(batch["obs"])[0]
        if self.mode == "bc":
            return jnp.ones((b,), jnp.float32), self.welford
        r = jnp.asarray(batch["progress_delta"], jnp.float32)
        updated = rabc.welford_update(self.welford, r)
        state = jax.tree.map(lambda old, new: jnp.where(self.frozen_stats, old, new), self.welford, updated)
        w = rabc.rabc_weights(r, rabc.welford_mean(state), rabc.welford_std(state), self.kappa, self.rabc_eps)
        return w, state

    @jax.jit
    def update(self, batch) -> tuple["PolicyLearner", dict]:
        """One AdamW step on ``batch``, then the EMA update; returns (learner, info)."""
        return train_step(self, batch)

    @partial(jax.jit, static_argnames=("use_ema", "num_inference_steps"))
    def act(self, obs, rng, use_ema: bool | None = None, num_inference_steps: int | None = None):
        """Raw action chunks [B, H, A] for raw observation histories ``obs`` [B, n_obs, D] by DDIM.

        The EMA weights by default (config ``ema.evaluate_ema``); ``use_ema=False`` samples from
        the raw parameters. The caller executes `observations.executed_slice` of each chunk.
        """
        self._check("obs", obs, (None, self.n_obs_steps, self.normalizer.dim("obs")))
        use_ema = self.evaluate_ema if use_ema is None else use_ema
        params = self.ema_params if use_ema else self.params
        n = self.num_inference_steps if num_inference_steps is None else num_inference_steps
        obs_n = self.normalizer.normalize("obs", obs)
        shape = (obs.shape[0], self.horizon, self.normalizer.dim("action"))
        x = diffusion.ddim_sample(self.denoiser(params, obs_n), rng, shape, self.schedule, n, self.eta,
                                  self.clip_sample)
        return self.normalizer.unnormalize("action", x)


def train_step(learner: PolicyLearner, batch) -> tuple[PolicyLearner, dict]:
    """The body of `PolicyLearner.update`, unjitted (jit it with donation where that helps).

    Draws (diffusion steps, noise, dropout) come from ``fold_in(rng, step)``: a run is
    reproducible from its seed and resumes with the same draws."""
    learner.check_batch(batch)
    rng = jax.random.fold_in(learner.rng, learner.step)
    w, welford = learner.weights(batch)
    (loss, losses), grads = jax.value_and_grad(learner.loss, has_aux=True)(learner.params, batch, rng, w)
    updates, opt_state = learner.tx.update(grads, learner.opt_state, learner.params)
    params = optax.apply_updates(learner.params, updates)
    power, max_value, min_value, inv_gamma, after = learner.ema_config
    decay = ema.decay_for_update(learner.step, after, power=power, max_value=max_value, min_value=min_value,
                                 inv_gamma=inv_gamma)
    ema_params = ema.ema_update(learner.ema_params, params, decay)
    info = {
        "loss": loss,
        "bc_loss": losses.mean(),
        **rabc.weight_stats(w),
        "rabc_mu": rabc.welford_mean(welford),
        "rabc_sigma": rabc.welford_std(welford),
        "rabc_count": welford.n,
        "grad_norm": optax.tree_utils.tree_norm(grads),
        "learning_rate": learner.lr_schedule(learner.step),
        "ema_decay": decay,
    }
    new = learner.replace(step=learner.step + 1, params=params, ema_params=ema_params, opt_state=opt_state,
                          welford=welford)
    return new, info
