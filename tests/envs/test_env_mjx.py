"""The MJX cube-lift env: API, determinism, batched == per-world, auto-reset, no NaNs (the
scripted expert on MJX physics is tested with the policy driver,
tests/policy/test_policy_rollouts.py).

MJX compiles slowly on CPU, so the module jits two functions once and reuses them.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.envs import make_env, rollouts
from sarm_jax.envs.base import ACTION_SIZE, JOINT_STATE_SIZE, State
from sarm_jax.envs.wrappers import AutoReset

B = 3
MAX_STEPS = 40  # short episodes so random rollouts cross several auto-resets


@pytest.fixture(scope="module")
def env():
    return make_env("cube_lift", max_steps=MAX_STEPS)


@pytest.fixture(scope="module")
def fns(env):
    batch = AutoReset(env, B)
    return {"breset": jax.jit(batch.reset), "bstep": jax.jit(batch.step)}


def _actions(env, key, n):
    noise = 0.5 * jax.random.normal(key, (n, B, ACTION_SIZE)) * jnp.array([1, 1, 1, 1, 1, 1, 0.1])
    return env.home_action + noise


def test_reset_and_observation(env, fns):
    # Worlds of the batched reset, each `env.reset` of its own key: an unbatched reset would
    # compile MJX once more.
    worlds = fns["breset"](jax.random.key(0))
    s, other = (jax.tree.map(lambda x: x[i], worlds) for i in (0, 1))
    assert isinstance(s, State)
    assert s.obs["joint_state"].shape == (JOINT_STATE_SIZE,)
    assert s.obs["gripper_opening"].shape == (1,)
    assert s.obs["cube_pos"].shape == (1, 3) and s.obs["privileged"].shape == (22,)
    c = np.asarray(s.obs["cube_pos"][0])
    cfg = env.config
    assert cfg.cube_x[0] <= c[0] <= cfg.cube_x[1] and cfg.cube_y[0] <= c[1] <= cfg.cube_y[1]
    assert abs(c[2] - 0.025) < 1e-6
    np.testing.assert_allclose(s.obs["grasp_pos"], s.data.site_xpos[env.index.grasp_site], atol=1e-5)
    assert not bool(s.done) and float(s.reward) == 0.0
    assert set(s.metrics) == {"reward/lifted", "cube_height", "in_goal", "grasped", "goal_distance"}
    assert not np.allclose(other.obs["cube_pos"], s.obs["cube_pos"])


def test_determinism_and_worlds_independent_of_batch_order(env, fns):
    acts = _actions(env, jax.random.key(5), 6)

    def run():
        s = fns["breset"](jax.random.key(3))
        for a in acts:
            s = fns["bstep"](s, a)
        return s

    s1, s2 = run(), run()
    for a, b in zip(jax.tree.leaves(s1.data), jax.tree.leaves(s2.data)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # same seed, same bits
    # World i depends on its own state and actions only: the batch reordered gives the same
    # worlds reordered (one compiled batched step; an unbatched one would compile MJX again).
    perm = np.array([B - 1 - i for i in range(B)])
    s = jax.tree.map(lambda x: x[perm], fns["breset"](jax.random.key(3)))
    for a in acts:
        s = fns["bstep"](s, a[perm])
    np.testing.assert_allclose(s.data.qpos, s1.data.qpos[perm], atol=2e-4)
    np.testing.assert_allclose(s.obs["joint_state"], s1.obs["joint_state"][perm], atol=2e-3)
    assert (np.asarray(s.info["step"]) == len(acts)).all()


def test_long_random_rollout_auto_resets_without_nans(env, fns):
    s = fns["breset"](jax.random.key(11))
    firsts = [np.asarray(s.info["cube_init"])]
    n_done = 0
    for a in _actions(env, jax.random.key(12), 2 * MAX_STEPS + 5):
        s = fns["bstep"](s, a)
        assert np.all(np.isfinite(np.asarray(s.data.qpos))) and np.all(np.isfinite(np.asarray(s.data.qvel)))
        assert np.all(np.isfinite(np.asarray(s.obs["joint_state"])))
        if np.any(s.done):
            d = np.asarray(s.done)
            assert np.all(np.asarray(s.info["step"])[d] == 0)  # a fresh episode
            assert np.all(np.asarray(s.info["truncation"])[d])  # random arms never succeed
            firsts.append(np.asarray(s.info["cube_init"]))
            n_done += int(d.sum())
    assert n_done == 2 * B
    inits = np.concatenate(firsts)  # [episodes, 3]: every world, every episode re-randomised
    assert len(np.unique(inits[:, 0])) == len(inits)
