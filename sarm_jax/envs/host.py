"""A host (CPU) backend: B worlds stepped by MuJoCo's C engine, observed by the same JAX code.

MJX is the backend for GPUs; on the 2-core CPU machines XLA runs vmapped MJX at about 1,000
physics steps/s, while MuJoCo's C engine (`mujoco.rollout`, multi-threaded) runs the same model
some 50x faster.  This backend keeps everything but the physics identical to the MJX task:
observations, rewards, termination and info come from the task's own pure `observe` and
`transition`, jitted and vmapped over the batch.  The physics differ only in floating-point
detail (same model, same solver settings), so a scripted demonstrator behaves alike on both.

`State.data` is `{"qpos": [B, nq], "qvel": [B, nv]}` here instead of an `mjx.Data`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np

from sarm_jax.envs import scene
from sarm_jax.envs.base import ManipulationEnv, State


@functools.lru_cache(maxsize=8)
def _task_fns(env: ManipulationEnv):
    """Jitted, vmapped `reset_parts` and observe-then-transition of `env`.

    Built once per env: jit caches compilations per function object, so every HostBatch of
    the same env and batch size (a generator's successive batches, repeated rollouts) reuses
    them instead of compiling again.
    """

    def after(info, qpos, qvel):
        obs = env.observe(qpos, qvel)
        reward, done, metrics, info = env.transition(info, obs)
        return obs, reward, done, metrics, info

    return jax.jit(jax.vmap(env.reset_parts)), jax.jit(jax.vmap(after))


class HostBatch:
    """`reset(rng)` / `step(state, action[B, 7])` over `batch_size` worlds, no auto-reset."""

    def __init__(self, env: ManipulationEnv, batch_size: int, nthread: int = 2):
        self.env = env
        self.batch_size = int(batch_size)
        m = env.mj_model
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(m, self._spec)
        if self._nstate != 1 + m.nq + m.nv:
            raise ValueError(f"unexpected physics state layout (size {self._nstate}, nq {m.nq}, nv {m.nv})")
        self._datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
        self._lo = m.actuator_ctrlrange[:, 0].copy()
        self._hi = m.actuator_ctrlrange[:, 1].copy()
        self._reset, self._after = _task_fns(env)

    def reset(self, rng: jax.Array) -> State:
        return self.reset_worlds(jax.random.split(rng, self.batch_size))

    def reset_worlds(self, keys: jax.Array) -> State:
        """Resets world i from keys[i] (so an episode does not depend on its batch-mates)."""
        if keys.shape != (self.batch_size,):
            raise ValueError(f"expected {self.batch_size} keys, got shape {keys.shape}")
        qpos, obs, metrics, info = self._reset(keys)
        data = {"qpos": qpos, "qvel": jnp.zeros((self.batch_size, self.env.mj_model.nv), jnp.float32)}
        zeros = jnp.zeros(self.batch_size)
        return State(data, obs, zeros, zeros.astype(bool), metrics, info)

    def physics(self, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Runs one control step (n_substeps physics steps) for every world."""
        m = self.env.mj_model
        b = qpos.shape[0]
        state = np.concatenate([np.zeros((b, 1)), qpos, qvel], axis=1).astype(np.float64)
        slide = 0.5 * action[:, 6:7] + scene.PAD_RADIUS
        ctrl = np.clip(np.concatenate([action[:, :6], slide, slide], axis=1), self._lo, self._hi)
        out, _ = mujoco.rollout.rollout(
            m, self._datas, state, ctrl[:, None, :].astype(np.float64), nstep=self.env.n_substeps
        )
        last = out[:, -1]
        return last[:, 1 : 1 + m.nq], last[:, 1 + m.nq :]

    def step(self, state: State, action) -> State:
        action = np.asarray(action, np.float64)
        if action.shape != (self.batch_size, self.env.action_size):
            raise ValueError(f"action must be [{self.batch_size}, {self.env.action_size}], got {action.shape}")
        qpos, qvel = self.physics(np.asarray(state.data["qpos"]), np.asarray(state.data["qvel"]), action)
        qpos = jnp.asarray(qpos, jnp.float32)
        qvel = jnp.asarray(qvel, jnp.float32)
        obs, reward, done, metrics, info = self._after(state.info, qpos, qvel)
        return State({"qpos": qpos, "qvel": qvel}, obs, reward, done, metrics, info)
