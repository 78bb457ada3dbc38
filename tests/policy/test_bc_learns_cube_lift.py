"""A small diffusion policy BC-trained on a few scripted expert demonstrations lifts the cube in
closed loop, where a random policy never does (a policy that learns).

Demonstrations and evaluation run on the host physics backend (MuJoCo's C engine with the
task's own JAX observation and termination code), which on this CPU machine is some 50x faster
than MJX and needs no MJX compile; the MJX evaluation path is pinned by
tests/policy/test_policy_rollouts.py with a replayed expert.  The closed loop here is the
driver's: observation history t-1, t (the first frame twice after a reset), one DDIM chunk per
8 executed steps from `executed_slice`.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs.policy_common import policy_config
from sarm_jax.envs import make_env, rollouts
from sarm_jax.envs.host import HostBatch
from sarm_jax.policy.data import PolicyDataset
from sarm_jax.policy.learner import PolicyLearner
from sarm_jax.policy.observations import executed_slice, low_dim, low_dim_episode

LIMIT = 150  # control steps per evaluation episode; the expert succeeds in about 80-110
N_DEMOS, N_WORLDS, STEPS = 16, 32, 2500


def demo_dataset(env) -> PolicyDataset:
    r = rollouts.rollout_host(env, jax.random.key(0), ["expert"] * N_DEMOS, horizon=LIMIT)
    assert r.success.all()
    n = r.length
    obs = [low_dim_episode(r.joint_state[i, :n[i]], {"environment_state": r.environment_state[i, :n[i]]})
           for i in range(N_DEMOS)]
    return PolicyDataset(path=None, episode_ids=[f"demo{i}" for i in range(N_DEMOS)],
                         dataset_index=np.arange(N_DEMOS), offsets=np.concatenate([[0], np.cumsum(n)]),
                         obs=np.concatenate(obs), action=np.concatenate([r.action[i, :n[i]] for i in range(N_DEMOS)]),
                         success=np.ones(N_DEMOS, bool))


def closed_loop(env, chunk_fn, key) -> dict:
    """Runs N_WORLDS fresh episodes of LIMIT steps; `chunk_fn(hist [B, 2, D], q) -> [B, H, A]`."""
    hb = HostBatch(env, N_WORLDS)
    state = hb.reset_worlds(jax.random.split(key, N_WORLDS))
    hist = np.repeat(np.asarray(low_dim(state.obs))[:, None], 2, axis=1)
    done = np.zeros(N_WORLDS, bool)
    success = np.zeros(N_WORLDS, bool)
    sl = executed_slice(2, 8)
    for q in range(-(-LIMIT // 8)):
        chunk = np.asarray(chunk_fn(hist, q))[:, sl]
        for j in range(chunk.shape[1]):
            state = hb.step(state, chunk[:, j])
            d = np.asarray(state.done)
            success |= d & ~done & np.asarray(state.info["success"])
            done |= d
            o = np.asarray(low_dim(state.obs))
            hist = np.concatenate([hist[:, 1:], o[:, None]], axis=1)
    return {"success": success}


@pytest.fixture(scope="module")
def trained():
    env = make_env("cube_lift", max_steps=LIMIT)
    data = demo_dataset(env)
    c = policy_config()
    c.model.unet.down_dims = (32, 64, 128)
    c.model.unet.diffusion_step_embed_dim = 32
    c.train.update(batch_size=64, num_steps=STEPS, warmup_steps=50, learning_rate=3e-3)
    learner = PolicyLearner.create(jax.random.key(1), c, data.obs_dim, data.action_dim, data.stats())
    losses = []
    for step in range(STEPS):
        batch = data.sample(np.random.default_rng([0, step]), 64)
        learner, info = learner.update({k: batch[k] for k in ("obs", "action")})
        if step % 100 == 0 or step == STEPS - 1:
            losses.append(float(info["loss"]))
    key = jax.random.key(7)  # the same fresh worlds (not the demonstrations' ones) for both policies
    bc = closed_loop(env, lambda h, q: learner.act(jnp.asarray(h), jax.random.key(100 + q)), key)
    lo, hi = data.action.min(0), data.action.max(0)
    rng = np.random.default_rng(3)
    rand = closed_loop(env, lambda h, q: rng.uniform(lo, hi, (N_WORLDS, 16, data.action_dim)), key)
    return {"losses": losses, "bc": bc, "random": rand}


def test_bc_loss_falls_an_order_of_magnitude(trained):
    losses = trained["losses"]
    assert np.isfinite(losses).all()
    assert np.mean(losses[-3:]) < 0.05 * losses[0], losses


def test_bc_policy_lifts_the_cube_where_random_actions_never_do(trained):
    bc, rand = trained["bc"], trained["random"]
    # Measured here: 3 of 16 and 4 of 32 fresh worlds succeed (the cube held in the goal);
    # uniformly random actions in the demonstrations' range succeed in none (they may fling the
    # cube up, so height alone is no success).
    assert bc["success"].sum() >= 2, bc
    assert not rand["success"].any(), rand
