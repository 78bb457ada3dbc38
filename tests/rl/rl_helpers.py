"""Tiny policies, RA-QL settings and in-memory datasets shared by the RL tests (fast on the CPU)."""

import pathlib

import numpy as np

from configs.policy_common import policy_config
from configs.raql import rl_config
from sarm_jax.policy.data import PolicyDataset

OBS_DIM, ACTION_DIM, HORIZON, N_OBS, N_ACT = 3, 2, 8, 2, 4
STATS = {"obs": (-np.ones(OBS_DIM), np.ones(OBS_DIM)), "action": (-np.ones(ACTION_DIM), np.ones(ACTION_DIM))}


def tiny_policy_config():
    """A float32 one-layer transformer policy (it compiles faster than a UNet on the CPU),
    horizon 8, 2 observation steps, 4 executed actions, 20 diffusion steps."""
    c = policy_config()
    c.model.kind = "transformer"
    c.model.dtype = "float32"
    c.model.transformer.update(n_layer=1, n_emb=16, n_head=2, p_drop_attn=0.0)
    c.policy.horizon, c.policy.n_obs_steps, c.policy.n_action_steps = HORIZON, N_OBS, N_ACT
    c.diffusion.num_train_steps = 20
    c.diffusion.num_inference_steps = 4
    c.train.lr_schedule = "constant"
    c.train.learning_rate = 1e-3
    return c


def tiny_rl_config(**kw):
    r = rl_config()
    r.critic_hidden = (32, 32, 32)
    r.num_inference_steps = 2
    r.critic_lr = 1e-3
    r.update(kw)
    return r


def memory_dataset(lengths, success, progress=None, seed=0) -> PolicyDataset:
    """A `PolicyDataset` held in memory: episodes of `lengths` frames with random observations
    and actions in [-1, 1], tagged `success`, with per-frame `progress` [N] if given."""
    rng = np.random.default_rng(seed)
    lengths = np.asarray(lengths, np.int64)
    n = int(lengths.sum())
    ids = [f"ep{i}" for i in range(len(lengths))]
    return PolicyDataset(
        path=pathlib.Path("memory"), episode_ids=ids, dataset_index=np.arange(len(ids)),
        offsets=np.concatenate([[0], np.cumsum(lengths)]),
        obs=rng.uniform(-1, 1, (n, OBS_DIM)).astype(np.float32),
        action=rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32),
        success=np.asarray(success, bool), n_obs_steps=N_OBS, horizon=HORIZON, n_action_steps=N_ACT,
        progress=None if progress is None else np.asarray(progress, np.float32),
        tags=[{"success": "true" if s else "false"} for s in success])


def episodes_dataset(obs, action, lengths, success, progress=None, n_obs=N_OBS, horizon=HORIZON,
                     n_action_steps=N_ACT) -> PolicyDataset:
    """A `PolicyDataset` held in memory of given frames: ``obs`` [N, D] and ``action`` [N, A] of
    episodes of ``lengths`` frames back to back, tagged ``success``, with per-frame ``progress``."""
    lengths = np.asarray(lengths, np.int64)
    ids = [f"ep{i}" for i in range(len(lengths))]
    return PolicyDataset(
        path=pathlib.Path("memory"), episode_ids=ids, dataset_index=np.arange(len(ids)),
        offsets=np.concatenate([[0], np.cumsum(lengths)]),
        obs=np.asarray(obs, np.float32), action=np.asarray(action, np.float32),
        success=np.asarray(success, bool), n_obs_steps=n_obs, horizon=horizon, n_action_steps=n_action_steps,
        progress=None if progress is None else np.asarray(progress, np.float32),
        tags=[{"success": "true" if s else "false"} for s in success])
