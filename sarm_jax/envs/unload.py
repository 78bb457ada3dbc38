"""Unload: a long-horizon, multi-stage task in the spirit of the paper's dish unloading.

N cubes (default 3) start in the source area (orange) and each must be placed in the target
area (green), in any order.  A cube counts as placed when it rests flat in the target area
and is not held; the episode ends with success once all cubes have been placed for
`hold_steps` consecutive steps, or with truncation at `max_steps`.  The step reward is the
fraction of cubes placed (a shaped signal; SARM supplies the learned one).

Subtasks are named by ordinal ("the first cube", ...), not by colour, so an annotation is
valid whichever order the operator picks the cubes in.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sarm_jax.envs import scene
from sarm_jax.envs.base import ManipulationEnv

ORDINALS = ("first", "second", "third", "fourth")
TASK = "move all the cubes from the source area to the target area"
PHASE_NAMES = (
    "reach the {o} cube",
    "align the gripper with the {o} cube",
    "grasp the {o} cube",
    "lift the {o} cube",
    "carry the {o} cube to the target area",
    "lower the {o} cube",
    "release the {o} cube",
)


def protocols(n_cubes: int) -> dict[str, tuple[str, ...]]:
    sparse, dense = [], []
    for i in range(n_cubes):
        o = ORDINALS[i]
        sparse += [f"pick up the {o} cube", f"place the {o} cube in the target area"]
        dense += [p.format(o=o) for p in PHASE_NAMES]
    return {"sparse": tuple(sparse), "dense": tuple(dense)}


def sparse_stage_map(n_cubes: int) -> np.ndarray:
    """Demonstrator stage (7 per cube) -> sparse subtask (2 per cube: pick, place)."""
    per_cube = np.array([0, 0, 0, 0, 1, 1, 1])
    return np.concatenate([per_cube + 2 * i for i in range(n_cubes)])


def _slots(center) -> np.ndarray:
    cx, cy = center
    d = 0.065
    return np.array([[cx - d, cy - d], [cx - d, cy + d], [cx + d, cy - d], [cx + d, cy + d]], np.float32)


def default_config() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            n_cubes=3,
            max_steps=2400,  # 80 s: a poor operator needs up to about a minute
            hold_steps=5,
            arm_noise=0.03,
            slot_jitter=0.01,  # uniform +- m around each source slot
            cube_yaw=float(np.pi / 4),
            timestep=1.0 / 300.0,
            iterations=4,
            ls_iterations=6,
        )
    )


class Unload(ManipulationEnv):
    task = TASK
    is_unload = True

    def __init__(self, config: ml_collections.ConfigDict | None = None):
        config = default_config() if config is None else config
        if not 1 <= config.n_cubes <= len(ORDINALS):
            raise ValueError(f"unload supports 1 to {len(ORDINALS)} cubes, got n_cubes={config.n_cubes}")
        super().__init__(
            config,
            scene.SceneConfig(
                n_cubes=config.n_cubes, goal_region=False, areas=True, timestep=config.timestep,
                iterations=config.iterations, ls_iterations=config.ls_iterations,
            ),
        )
        self.protocols = protocols(config.n_cubes)
        self.sparse_stage_map = sparse_stage_map(config.n_cubes)
        self.source_slots = jnp.asarray(_slots(scene.SOURCE_CENTER))
        self.target_slots = jnp.asarray(_slots(scene.TARGET_CENTER)[: config.n_cubes])
        self.target_center = jnp.asarray(scene.TARGET_CENTER, jnp.float32)
        self.area_half = jnp.asarray(scene.AREA_HALF, jnp.float32)

    def placed(self, obs) -> jax.Array:
        c = obs["cube_pos"]
        inside = jnp.all(jnp.abs(c[:, :2] - self.target_center) <= self.area_half, axis=-1)
        resting = c[:, 2] < scene.CUBE_HALF + 0.01
        return inside & resting & ~obs["grasped"]

    def observe(self, qpos, qvel):
        obs = super().observe(qpos, qvel)
        obs["placed"] = self.placed(obs)
        obs["target_pos"] = self.target_center
        obs["privileged"] = jnp.concatenate(
            [obs["cube_pos"].ravel(), obs["cube_quat"].ravel(), obs["cube_vel"].ravel(),
             obs["placed"].astype(jnp.float32), obs["grasp_pos"]]
        )
        return obs

    def sample_qpos(self, rng):
        k_arm, k_perm, k_jit, k_yaw = jax.random.split(rng, 4)
        n = self.n_cubes
        slots = jax.random.permutation(k_perm, self.source_slots.shape[0])[:n]
        j = self.config.slot_jitter
        xy = self.source_slots[slots] + jax.random.uniform(k_jit, (n, 2), minval=-j, maxval=j)
        yaw = jax.random.uniform(k_yaw, (n,), minval=-self.config.cube_yaw, maxval=self.config.cube_yaw)
        info = {
            "all_placed_steps": jnp.zeros((), jnp.int32),
            "n_placed": jnp.zeros((), jnp.int32),
            "ever_grasped": jnp.zeros((), bool),
            "ever_lifted": jnp.zeros((), bool),
            "cube_init": jnp.concatenate([xy, yaw[:, None]], axis=1),
        }
        return self.initial_qpos(k_arm, xy, yaw), info

    def transition(self, info, obs):
        placed = obs["placed"]
        n_placed = placed.sum().astype(jnp.int32)
        all_steps = jnp.where(n_placed == self.n_cubes, info["all_placed_steps"] + 1, 0)
        done, info = self._finish(info, obs, all_steps >= self.config.hold_steps)
        grasped = obs["grasped"]
        lifted = grasped & (obs["cube_pos"][:, 2] > scene.CUBE_HALF + 0.03)
        info.update(
            all_placed_steps=all_steps,
            n_placed=n_placed,
            ever_grasped=info["ever_grasped"] | grasped.any(),
            ever_lifted=info["ever_lifted"] | lifted.any(),
        )
        reward = n_placed.astype(jnp.float32) / self.n_cubes
        metrics = {
            "reward/placed_fraction": reward,
            "n_placed": n_placed.astype(jnp.float32),
            "grasped": grasped.any().astype(jnp.float32),
        }
        return reward, done, metrics, info
