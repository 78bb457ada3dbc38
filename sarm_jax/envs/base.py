"""What the manipulation tasks share: the `State`, the `Env` interface, physics stepping,
actions and observations.

mujoco_playground style: a task has `default_config()`, pure `reset(rng) -> State` and
`step(state, action) -> State`; `State` is a `flax.struct.dataclass`, so both functions jit and
vmap.  `Env` is the abstract interface learners and wrappers program against;
`ManipulationEnv` implements it for the arm-and-cubes scene and leaves each task two hooks,
`sample_qpos` (episode set-up) and `transition` (reward, termination, metrics).  Control runs at 30 Hz (`scene.CONTROL_HZ`); each control step runs `n_substeps`
physics steps with the actuator targets held.

Action (float32 [7]): absolute joint-position targets for the six arm joints (radians) and the
gripper opening target (metres, the gap between the pads, 0 = closed), as a teleoperator's
joint commands.  Values outside the joint ranges are clipped, never rejected, because
policies and noisy scripted operators produce them.
"""

from __future__ import annotations

import abc
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from sarm_jax.envs import versions

versions.check_mujoco_versions()  # before importing mjx: a mismatched pair fails obscurely later
mjx = versions.import_mjx()

from sarm_jax.envs import ik, scene  # noqa: E402

ACTION_SIZE = 7
JOINT_STATE_SIZE = 14  # 7 positions (6 arm joints + gripper opening) and their 7 velocities


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


class Env(abc.ABC):
    """The interface of every task: pure, jittable `reset` and `step` plus the spaces' sizes."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """A fresh episode drawn from `rng`."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """One control step of `action` [action_size] from `state`."""

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """Length of the action vector."""

    @property
    @abc.abstractmethod
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        """Shape of each entry of `State.obs`."""


class ManipulationEnv(Env):
    """The arm-and-cubes tasks: builds the scene for `n_cubes`, steps physics, maps actions and
    observations; a task implements `sample_qpos` and `transition`."""

    # Set by each task (class or instance attributes): what annotations and labels need.
    task: str  # the instruction text
    protocols: dict[str, tuple[str, ...]]  # protocol name -> ordered subtask names
    sparse_stage_map: Any  # [demonstrator stages] -> sparse subtask index

    def __init__(self, config, scene_config: scene.SceneConfig):
        self.config = config
        self.scene_config = scene_config
        self.mj_model = scene.build_model(scene_config)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.index = scene.scene_index(self.mj_model)
        self.n_cubes = scene_config.n_cubes
        self.n_substeps = int(round(1.0 / (scene.CONTROL_HZ * scene_config.timestep)))
        if abs(self.n_substeps * scene_config.timestep * scene.CONTROL_HZ - 1.0) > 1e-6:
            raise ValueError(
                f"timestep {scene_config.timestep} does not divide the {scene.CONTROL_HZ} Hz control period"
            )
        self._template = mjx.make_data(self.mjx_model)
        self.chain = ik.arm_chain(self.mj_model)
        m = self.mj_model
        self._ctrl_lo = jnp.asarray(m.actuator_ctrlrange[:, 0], jnp.float32)
        self._ctrl_hi = jnp.asarray(m.actuator_ctrlrange[:, 1], jnp.float32)

    # ---- sizes and constants -------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @functools.cached_property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qvel = jnp.zeros(self.mj_model.nv, jnp.float32)
        return {k: tuple(v.shape) for k, v in jax.eval_shape(self.observe, qpos, qvel).items()}

    @property
    def dt(self) -> float:
        return 1.0 / scene.CONTROL_HZ

    @property
    def physics_dt(self) -> float:
        return self.scene_config.timestep

    @property
    def home_action(self) -> jax.Array:
        return jnp.asarray((*scene.HOME_QPOS, scene.MAX_OPENING), jnp.float32)

    # ---- actions -------------------------------------------------------------------------
    def action_to_ctrl(self, action: jax.Array) -> jax.Array:
        slide = 0.5 * action[6] + scene.PAD_RADIUS
        ctrl = jnp.concatenate([action[:6], jnp.stack([slide, slide])])
        return jnp.clip(ctrl, self._ctrl_lo, self._ctrl_hi)

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        data = data.replace(ctrl=self.action_to_ctrl(action.astype(jnp.float32)))

        def body(d, _):
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(body, data, None, length=self.n_substeps)
        return data

    # ---- observations: pure functions of (qpos, qvel), shared by the MJX and host backends --
    def observe(self, qpos: jax.Array, qvel: jax.Array) -> dict[str, jax.Array]:
        """Joint state, gripper opening, grasp-site pose (by FK) and the cubes' state."""
        ix = self.index
        arm_q = qpos[ix.arm_qpos]
        slide = qpos[ix.finger_qpos]
        opening = jnp.maximum(slide.sum() - 2 * scene.PAD_RADIUS, 0.0)
        pos = jnp.concatenate([arm_q, opening[None]])
        vel = jnp.concatenate([qvel[ix.arm_dof], qvel[ix.finger_dof].sum()[None]])
        grasp_pos, grasp_rot = ik.fk(self.chain, arm_q)
        cube_pos = jnp.stack([qpos[a : a + 3] for a in ix.cube_qpos])
        cube_quat = jnp.stack([qpos[a + 3 : a + 7] for a in ix.cube_qpos])
        cube_vel = jnp.stack([qvel[a : a + 6] for a in ix.cube_dof])
        near = jnp.linalg.norm(cube_pos - grasp_pos, axis=-1) < 0.02
        closed_on_cube = (opening > 2 * scene.CUBE_HALF - 0.008) & (opening < 2 * scene.CUBE_HALF + 0.004)
        return {
            "joint_pos": pos,  # [7] arm joints + gripper opening
            "joint_vel": vel,  # [7]
            "joint_state": jnp.concatenate([pos, vel]),  # [14] what the reward model / policy see
            "gripper_opening": opening[None],
            "grasp_pos": grasp_pos,
            "grasp_rot": grasp_rot,
            "cube_pos": cube_pos,  # [n_cubes, 3]
            "cube_quat": cube_quat,  # [n_cubes, 4]
            "cube_vel": cube_vel,  # [n_cubes, 6]
            "grasped": near & closed_on_cube,  # [n_cubes] held between the pads
        }

    # ---- reset helpers -------------------------------------------------------------------
    def initial_qpos(self, rng, cube_xy: jax.Array, cube_yaw: jax.Array) -> jax.Array:
        """Arm at home (plus noise), gripper open, cubes flat on the table at `cube_xy`."""
        noise = self.config.arm_noise * jax.random.uniform(rng, (6,), minval=-1.0, maxval=1.0)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        arm = jnp.asarray(scene.HOME_QPOS, jnp.float32) + noise
        qpos = qpos.at[self.index.arm_qpos].set(arm)
        qpos = qpos.at[self.index.finger_qpos].set(0.5 * scene.MAX_OPENING + scene.PAD_RADIUS)
        for i, a in enumerate(self.index.cube_qpos):
            half = 0.5 * cube_yaw[i]
            qpos = qpos.at[a : a + 3].set(jnp.stack([cube_xy[i, 0], cube_xy[i, 1], jnp.float32(scene.CUBE_HALF)]))
            qpos = qpos.at[a + 3 : a + 7].set(jnp.stack([jnp.cos(half), 0.0 * half, 0.0 * half, jnp.sin(half)]))
        return qpos

    def make_data(self, qpos: jax.Array) -> mjx.Data:
        """MJX data at rest at `qpos`, actuators holding the arm there with the jaw open."""
        ctrl = self.action_to_ctrl(jnp.concatenate([qpos[self.index.arm_qpos], jnp.array([scene.MAX_OPENING], jnp.float32)]))
        data = self._template.replace(qpos=qpos, qvel=jnp.zeros_like(self._template.qvel), ctrl=ctrl)
        return mjx.forward(self.mjx_model, data)

    # ---- the task hooks ------------------------------------------------------------------
    @abc.abstractmethod
    def sample_qpos(self, rng) -> tuple[jax.Array, dict]:
        """(qpos, task-specific info) of a fresh episode."""

    @abc.abstractmethod
    def transition(self, info: dict, obs: dict) -> tuple[jax.Array, jax.Array, dict, dict]:
        """(reward, done, metrics, info) after a control step that produced `obs`."""

    def reset_parts(self, rng) -> tuple[jax.Array, dict, dict, dict]:
        """(qpos, obs, metrics, info) of a fresh episode: what both backends start from."""
        rng, key = jax.random.split(rng)
        qpos, info = self.sample_qpos(key)
        info = {"rng": rng, "step": jnp.zeros((), jnp.int32), "success": jnp.zeros((), bool),
                "truncation": jnp.zeros((), bool), **info}
        obs = self.observe(qpos, jnp.zeros(self.mj_model.nv, jnp.float32))
        _, _, metrics, _ = self.transition(info, obs)
        return qpos, obs, metrics, info

    def reset(self, rng: jax.Array) -> State:
        qpos, obs, metrics, info = self.reset_parts(rng)
        data = self.make_data(qpos)
        return State(data, obs, jnp.zeros((), jnp.float32), jnp.zeros((), bool), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        data = self.physics_step(state.data, action)
        obs = self.observe(data.qpos, data.qvel)
        reward, done, metrics, info = self.transition(state.info, obs)
        return state.replace(data=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    def _finish(self, info: dict, obs: dict, success: jax.Array) -> tuple[jax.Array, dict]:
        """Shared termination: success, 1000-step truncation, or a diverged simulation."""
        step = info["step"] + 1
        # A diverged simulation ends the episode rather than poisoning a batch with NaNs.
        bad = ~jnp.all(jnp.isfinite(obs["joint_state"])) | ~jnp.all(jnp.isfinite(obs["cube_pos"]))
        truncation = ((step >= self.config.max_steps) & ~success) | bad
        info = dict(info, step=step, success=success, truncation=truncation)
        return success | truncation, info


def discounted_returns(rewards: jax.Array, gamma: float = 0.995, done: jax.Array | None = None) -> jax.Array:
    """G_t = sum_k gamma^k r_{t+k} along the last axis (paper, RL appendix; gamma = 0.995).

    `done` [.., T] marks terminal steps: the return does not flow back across them, so a batch
    of auto-reset rollouts gives per-episode returns.  `discounted_returns(r)[..., 0]` is G_0.
    """
    rewards = jnp.asarray(rewards, jnp.float32)
    done = jnp.zeros_like(rewards, bool) if done is None else jnp.asarray(done, bool)

    def body(g, x):
        r, d = x
        g = r + gamma * jnp.where(d, 0.0, g)
        return g, g

    xs = (jnp.moveaxis(rewards, -1, 0)[::-1], jnp.moveaxis(done, -1, 0)[::-1])
    _, out = jax.lax.scan(body, jnp.zeros(rewards.shape[:-1], jnp.float32), xs)
    return jnp.moveaxis(out[::-1], 0, -1)
