"""Cube-lift, the paper's RL task (appendix "Reinforcement Learning Example").

The arm must reach the cube on the table, then grasp and lift it into the goal region, a
fixed box-shaped space above the table (`scene.GOAL_CENTER`, `scene.GOAL_HALF`).  Reward is 1
for each step the cube is at or above the target height, else 0.  The episode ends with
`success` once the cube has stayed inside the goal region for `hold_steps` consecutive steps,
or with `fail` (truncation) at `max_steps` = 1000.  Returns use gamma = 0.995
(`base.discounted_returns`).

    env = CubeLift()
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, env.home_action)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sarm_jax.envs import scene
from sarm_jax.envs.base import ManipulationEnv

TASK = "pick up the cube and lift it into the goal region"
SPARSE = ("reach the cube", "grasp and lift the cube into the goal region")
DENSE = (
    "reach above the cube",
    "align the gripper with the cube",
    "grasp the cube",
    "lift the cube",
    "carry the cube to the goal region",
    "hold the cube in the goal region",
)


def default_config() -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        dict(
            max_steps=1000,
            hold_steps=10,  # consecutive in-goal steps that count as success (1/3 s)
            lift_height=float(scene.GOAL_CENTER[2] - scene.GOAL_HALF[2]),  # target height of the cube centre
            arm_noise=0.03,  # uniform +- rad added to the home pose at reset
            cube_x=list(scene.LIFT_START[0]),
            cube_y=list(scene.LIFT_START[1]),
            cube_yaw=float(np.pi / 4),  # uniform +- rad (a cube repeats every pi/2)
            timestep=1.0 / 300.0,
            iterations=4,
            ls_iterations=6,
        )
    )


# Demonstrator stage (one per dense subtask) -> sparse subtask: reach + align are "reach".
SPARSE_STAGE_MAP = np.array([0, 0, 1, 1, 1, 1])


class CubeLift(ManipulationEnv):
    task = TASK
    protocols = {"sparse": SPARSE, "dense": DENSE}
    sparse_stage_map = SPARSE_STAGE_MAP

    def __init__(self, config: ml_collections.ConfigDict | None = None):
        config = default_config() if config is None else config
        super().__init__(
            config,
            scene.SceneConfig(
                n_cubes=1,
                goal_region=True,
                timestep=config.timestep,
                iterations=config.iterations,
                ls_iterations=config.ls_iterations,
            ),
        )
        self.goal_center = jnp.asarray(scene.GOAL_CENTER, jnp.float32)
        self.goal_half = jnp.asarray(scene.GOAL_HALF, jnp.float32)

    def in_goal(self, cube_pos: jax.Array) -> jax.Array:
        return jnp.all(jnp.abs(cube_pos - self.goal_center) <= self.goal_half, axis=-1)

    def sample_qpos(self, rng) -> tuple[jax.Array, dict]:
        k_arm, k_x, k_y, k_yaw = jax.random.split(rng, 4)
        c = self.config
        xy = jnp.stack(
            [jax.random.uniform(k_x, (), minval=c.cube_x[0], maxval=c.cube_x[1]),
             jax.random.uniform(k_y, (), minval=c.cube_y[0], maxval=c.cube_y[1])]
        )[None]
        yaw = jax.random.uniform(k_yaw, (1,), minval=-c.cube_yaw, maxval=c.cube_yaw)
        info = {
            "in_goal_steps": jnp.zeros((), jnp.int32),
            "ever_grasped": jnp.zeros((), bool),
            "ever_lifted": jnp.zeros((), bool),
            "cube_init": jnp.concatenate([xy[0], yaw]),
        }
        return self.initial_qpos(k_arm, xy, yaw), info

    def transition(self, info: dict, obs: dict) -> tuple[jax.Array, jax.Array, dict, dict]:
        cube = obs["cube_pos"][0]
        in_goal = self.in_goal(cube)
        in_goal_steps = jnp.where(in_goal, info["in_goal_steps"] + 1, 0)
        grasped = obs["grasped"][0]
        lifted = cube[2] >= self.config.lift_height
        done, info = self._finish(info, obs, in_goal_steps >= self.config.hold_steps)
        info.update(
            in_goal_steps=in_goal_steps,
            ever_grasped=info["ever_grasped"] | grasped,
            # "Real progress" for rollout labels: the cube held clearly off the table.
            ever_lifted=info["ever_lifted"] | (grasped & (cube[2] > scene.CUBE_HALF + 0.03)),
        )
        reward = lifted.astype(jnp.float32)
        metrics = {
            "reward/lifted": reward,
            "cube_height": cube[2],
            "in_goal": in_goal.astype(jnp.float32),
            "grasped": grasped.astype(jnp.float32),
            "goal_distance": jnp.linalg.norm(cube - self.goal_center),
        }
        return reward, done, metrics, info

    def observe(self, qpos: jax.Array, qvel: jax.Array) -> dict[str, jax.Array]:
        obs = super().observe(qpos, qvel)
        obs.update(goal_pos=self.goal_center, goal_half=self.goal_half, in_goal=self.in_goal(obs["cube_pos"][0]))
        # Privileged state for critics and scripted experts (not the reward model's input).
        obs["privileged"] = jnp.concatenate(
            [obs["cube_pos"][0], obs["cube_quat"][0], obs["cube_vel"][0], self.goal_center, self.goal_half, obs["grasp_pos"]]
        )
        return obs
