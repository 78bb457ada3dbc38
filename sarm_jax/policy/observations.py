"""The policy's low-dimensional observation and its action-chunk timing (Chi et al.).

Observation vector per frame: the joint state (what the reward model sees too) followed by the
environment state (object poses and the task's goal; the env's `privileged` observation, stored
in datasets as the `environment_state` extra).  The same function serves datasets and the MJX
evaluation, so a policy sees identical inputs in training and in the simulator.

Chunk timing for a sample at frame t with `n_obs` observation steps and a horizon of H actions:
observations are frames t-n_obs+1 .. t (clamped to the episode start), the predicted actions are
a_{t-n_obs+1} .. a_{t-n_obs+H} (clamped to the episode end), and the executed ones are
a_t .. a_{t+n_action_steps-1}, i.e. chunk indices n_obs-1 .. n_obs-2+n_action_steps.
"""

from __future__ import annotations

import numpy as np

from sarm_jax.data.episode import ENV_STATE_EXTRA


def low_dim(obs: dict):
    """[..., D] policy observation from an env observation dict (jax or numpy arrays)."""
    import jax.numpy as jnp

    return jnp.concatenate([obs["joint_state"], obs["privileged"]], axis=-1)


def low_dim_episode(joint_state: np.ndarray, extras: dict) -> np.ndarray:
    """[T, D] policy observation of a stored episode (joint state + environment state)."""
    if ENV_STATE_EXTRA not in extras:
        raise KeyError(f"episode has no {ENV_STATE_EXTRA!r} extra (got {sorted(extras)}); "
                       "low-dimensional policies need it")
    return np.concatenate([np.asarray(joint_state, np.float32), np.asarray(extras[ENV_STATE_EXTRA], np.float32)],
                          axis=-1)


def executed_slice(n_obs: int, n_action_steps: int) -> slice:
    """Which entries of a predicted chunk are executed."""
    return slice(n_obs - 1, n_obs - 1 + n_action_steps)
