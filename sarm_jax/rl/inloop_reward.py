"""SARM's progress in the loop: per-world window buffers on the device, scored as the worlds step.

Online RA-QL collects experience in B MJX worlds and rewards it with SARM's progress, with no
rendering: the reward model reads simulator state (encoder kind "env_state": the joint state and
the env's privileged state; or "state": the joint state alone), taken from the policy's
low-dimensional observation (`sarm_jax.policy.observations.low_dim`: joint state, then the
privileged state; `joint_dim` splits the two).

    reward_init, reward_step = make_inloop_reward((model, learner), joint_dim=14, gap=1)
    rstate = reward_init(n_worlds)
    rstate, progress = reward_step(rstate, frame, first)     # f32[B, D], bool[B] -> f32[B]

Per world the state keeps the episode's first frame, a ring of its last (N - 1) * gap + 1
frames (N observation steps) and the index t of the newest frame in its episode.  `reward_step`
appends a frame (a world whose `first` is set starts a new episode with it; so does a world's
first frame after `reward_init`) and returns the progress at the current slot of the window the
offline labelling builds for frame t (`sarm_jax.reward.predict.predict_frames`): the episode's
first frame, then frames t - (N-1)*gap, ..., t, indices before the episode start clamped and
masked as `sarm_jax.data.sampling.full_window` does, no rewind slots, the task text fixed.
Given the same model and frames the two agree to float rounding.

The state also carries the reward model's inference parameters (the learner without its
optimizer state, per tensor), so a jitted collector takes them as arguments: closed over, they
would be compiled into the program as constants.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax.configlib import ConfigError
from sarm_jax.data.sampling import full_window
from sarm_jax.models.param_storage import as_tree_layout
from sarm_jax.reward.compat import model_inputs
from sarm_jax.reward.model import RewardModel
from sarm_jax.reward.sarm import ENV_STATE_ENCODER, env_state_dim

# Encoder kinds that need no rendered frames.
STATE_KINDS = (ENV_STATE_ENCODER, "state")


@struct.dataclass
class InloopRewardState:
    learner: Any  # the reward model's learner for inference: per tensor, no optimizer state
    first_frame: jax.Array  # [B, F] each world's episode start
    ring: jax.Array  # [B, L, F] frame i of a world's episode at row i % L
    t: jax.Array  # [B] int32: the newest frame's index in its episode; -1 before any frame


def window_table(spec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The windows of frames t = 0 .. L-1 (L = horizon + 1) by `full_window`: indices and mask
    [L, W], and which slots move with t ([W] bool: all but slot 0, the episode start).  A window
    of t >= L-1 is the one of L-1 with its moving slots shifted by t - (L-1), all valid."""
    length = spec.horizon + 1
    idx, mask = full_window(np.arange(length), np.zeros(length, np.int64), spec)
    moving = np.arange(spec.length) > 0
    return idx, mask, moving


def _inference_learner(learner):
    """The learner per tensor (the GPU layouts unpacked once, not at every step), without the
    optimizer state, which inference never reads."""
    tree = as_tree_layout(learner)
    return tree.replace(opt_state=None)


def _head_index(model: RewardModel, head: str) -> int:
    if model.kind != "sarm":
        return 0  # ReWiND: one head
    if head not in model.protocols:
        raise ConfigError(f"the reward model has heads {list(model.protocols)}; asked for {head!r}")
    return model.protocols.index(head)


def make_inloop_reward(reward_model, *, joint_dim: int, gap: int, task: str | None = None,
                       head: str = "sparse"):
    """(reward_init, reward_step) of a trained reward model on per-world window buffers.

    Args:
      reward_model: (RewardModel, learner), as `RewardModel.from_checkpoint` restores it; its
        encoder must read state ("env_state" or "state").
      joint_dim: the joint-state size at the start of each frame vector; the rest of the frame
        is the environment state (the env_state encoder reads exactly that many values).
      gap: frames between window slots, in the frames given to `reward_step`: the model's
        `spec.frame_gap` when frames come at the rate of its training data.
      task: the task text (default: the model's first text, its task when it trained on one).
      head: the progress head, "sparse" (what `label_dataset` writes as progress_sparse) or
        "dense"; unused for a one-head (ReWiND) model.

    `reward_init(n_worlds)` -> state; `reward_step(state, frame f32[B, D], first bool[B])` ->
    (state, progress f32[B]).  Both are jittable; `reward_step`'s shapes are fixed by B and D.
    """
    model, learner = reward_model
    kind = model.config.encoder.kind
    if kind not in STATE_KINDS:
        raise ConfigError(f"the reward model's encoder is {kind!r}, which reads rendered frames; in-loop rewards "
                          f"need one that reads simulator state ({' or '.join(map(repr, STATE_KINDS))})")
    spec = dataclasses.replace(model.spec, frame_gap=gap, max_rewind=0)  # validates gap
    idx_table, mask_table, moving = window_table(spec)
    length, current = spec.horizon + 1, spec.observation_steps  # ring rows; the current frame's slot
    trained_joint = model_inputs(model, learner)["joint_state_dim"]
    if trained_joint is not None and trained_joint != joint_dim:
        raise ConfigError(f"joint_dim {joint_dim}, but the reward model reads {trained_joint} joint-state values")
    env_dim = env_state_dim(learner.param_tree()) if kind == ENV_STATE_ENCODER else 0
    frame_dim = joint_dim + env_dim  # what the buffer keeps of each frame
    text = model.texts[0] if task is None else task
    if text not in model.texts:
        raise ConfigError(f"task {text!r} is not in the reward model's text table ({len(model.texts)} texts, "
                          f"first {model.texts[0]!r})")
    text_id, protocol = model.texts.index(text), _head_index(model, head)
    inference = _inference_learner(learner)

    def reward_init(n_worlds: int) -> InloopRewardState:
        return InloopRewardState(
            learner=inference,
            first_frame=jnp.zeros((n_worlds, frame_dim), jnp.float32),
            ring=jnp.zeros((n_worlds, length, frame_dim), jnp.float32),
            t=jnp.full((n_worlds,), -1, jnp.int32),
        )

    def reward_step(rstate: InloopRewardState, frame, first):
        frame = jnp.asarray(frame, jnp.float32)
        b, d = frame.shape
        if (kind == ENV_STATE_ENCODER and d != frame_dim) or d < joint_dim:
            need = f"{joint_dim} joint + {env_dim} environment-state values" if kind == ENV_STATE_ENCODER else \
                f"at least {joint_dim} joint-state values"
            raise ValueError(f"frames of {d} values, but the reward model reads {need}")
        kept = frame[:, :frame_dim]
        start = jnp.asarray(first, bool) | (rstate.t < 0)
        t = jnp.where(start, 0, rstate.t + 1)
        first_frame = jnp.where(start[:, None], kept, rstate.first_frame)
        ring = rstate.ring.at[jnp.arange(b), t % length].set(kept)
        k = jnp.minimum(t, length - 1)
        idx = jnp.asarray(idx_table)[k] + (t - k)[:, None] * jnp.asarray(moving, jnp.int32)
        # Every moving slot's frame lies in the last L frames: t - horizon <= idx <= t.
        window = jnp.take_along_axis(ring, (idx % length)[:, :, None], axis=1)
        window = jnp.where(jnp.asarray(moving)[None, :, None], window, first_frame[:, None])
        inputs = {"state": window[..., :joint_dim], "mask": jnp.asarray(mask_table)[k],
                  "text_id": jnp.full((b,), text_id, jnp.int32), "protocol": jnp.full((b,), protocol, jnp.int32)}
        if kind == ENV_STATE_ENCODER:
            inputs[ENV_STATE_ENCODER] = window[..., joint_dim:]
        progress = rstate.learner.predict(inputs)["progress"][:, current]
        return rstate.replace(first_frame=first_frame, ring=ring, t=t), progress.astype(jnp.float32)

    return reward_init, reward_step


def load_inloop_reward(workdir, *, joint_dim: int, gap: int | None = None, task: str | None = None,
                       head: str = "sparse", step: int | None = None):
    """`make_inloop_reward` of the reward model trained in `workdir` (a training workdir or its
    checkpoints/ directory; the latest checkpoint unless `step`); `gap` defaults to the model's
    own frame gap."""
    model, learner = RewardModel.from_checkpoint(workdir, step)
    return make_inloop_reward((model, learner), joint_dim=joint_dim, gap=model.spec.frame_gap if gap is None else gap,
                              task=task, head=head)
