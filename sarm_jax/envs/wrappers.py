"""Batching: `jax.vmap` over B worlds plus auto-reset (mujoco_playground / Brax style).

`AutoReset(env, batch_size)` gives `reset(rng) -> State[B]` and `step(state, action[B, 7])`.
A world whose episode ended is replaced, within the same step, by a fresh episode drawn from
that world's own key chain, so every world is randomised independently and the whole batch
is a deterministic function of the seed.  The returned state keeps the terminal step's
`reward`, `done`, `metrics` and `info["success"]` / `info["truncation"]` (what a learner needs
to bootstrap) while `data` and `obs` already belong to the new episode.  The reset branch runs
under `lax.cond` only when some world is done, so steady stepping pays nothing for it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sarm_jax.envs.base import State


class AutoReset:
    def __init__(self, env, batch_size: int):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.env = env
        self.batch_size = int(batch_size)

    def reset(self, rng: jax.Array) -> State:
        return jax.vmap(self.env.reset)(jax.random.split(rng, self.batch_size))

    def step(self, state: State, action: jax.Array) -> State:
        nxt = jax.vmap(self.env.step)(state, action)

        def with_resets(nxt: State) -> State:
            # A finished world draws its next episode from its own key chain (reset_parts
            # splits the key again, so the new episode's info["rng"] is fresh).
            fresh = jax.vmap(self.env.reset)(nxt.info["rng"])
            done = nxt.done

            def pick(new, old):
                return jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), new, old)

            info = jax.tree.map(pick, fresh.info, nxt.info)
            info["success"], info["truncation"] = nxt.info["success"], nxt.info["truncation"]
            return nxt.replace(
                data=jax.tree.map(pick, fresh.data, nxt.data),
                obs=jax.tree.map(pick, fresh.obs, nxt.obs),
                info=info,
            )

        return jax.lax.cond(jnp.any(nxt.done), with_resets, lambda s: s, nxt)
