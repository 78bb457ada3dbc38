"""The closed-loop policy rollout driver, its summary and its renderings.

MJX compiles slowly on CPU, so the module compiles the scripted expert's `rollout_mjx`, the
driver's `init` and one rollout driver (B=3 worlds; evaluation, auto-reset and continued runs
share it because `auto_reset` is traced and every call passes a carry).  The driver's policy is
a stateful table policy: it replays a per-world action table (the recorded expert's actions)
and adds per-world Gaussian noise drawn from the driver's per-world keys (world 2: the home
pose plus noise, a random policy).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sarm_jax.envs import make_env, rollouts
from sarm_jax.envs.base import discounted_returns
from sarm_jax.policy import rollouts as pr
from sarm_jax.policy.observations import low_dim
from sarm_jax.stats import wilson_interval

H = 135  # episode limit and rollout length: these two experts lift within 126 steps
N_OBS, N_ACT, HOR = 2, 8, 16
RECORD = ("obs", "action", "qpos", "new_chunk", "reward", "done", "success")


def table_policy(params, p, hist, rng):
    """Chunk = table[t - n_obs + 1 .. t - n_obs + H] (+ noise); t advances by the executed steps."""
    t = p["t"]
    idx = jnp.clip(t[:, None] - (N_OBS - 1) + jnp.arange(HOR)[None], 0, params["table"].shape[1] - 1)
    chunk = jnp.take_along_axis(params["table"], idx[..., None], axis=1)
    noise = jax.vmap(lambda k: jax.random.normal(k, (HOR, 7)))(rng) * jnp.array([1, 1, 1, 1, 1, 1, 0.1])
    chunk = chunk + params["noise"][:, None, None] * noise
    # Log what the first query of the episode saw (its history should be the first frame twice).
    hist0 = jnp.where((p["q"] == 0)[:, None, None], hist, p["hist0"])
    return dict(p, t=t + N_ACT, q=p["q"] + 1, hist0=hist0), chunk


@pytest.fixture(scope="module")
def env():
    return make_env("cube_lift", max_steps=H)


@pytest.fixture(scope="module")
def expert(env):
    keys = jax.random.split(jax.random.key(21), 2)
    r = rollouts.rollout_mjx(env, keys, ["expert"] * 2, horizon=H)
    assert r.success.all() and (r.length < H).all()
    env_keys = jax.vmap(lambda k: jax.random.split(k, 3)[0])(keys)  # rollout_mjx's reset keys
    return r, env_keys


@pytest.fixture(scope="module")
def setup(env, expert):
    r, env_keys = expert
    raw = pr.make_policy_rollout(env, table_policy, n_obs=N_OBS, n_action_steps=N_ACT, max_steps=H,
                                 horizon=HOR, stateful=True, with_params=True, record=RECORD)
    # Every call passes a carry (fresh ones from `init`), so `run` compiles once.
    init = jax.jit(raw.init)
    jrun = jax.jit(raw)

    def run(keys, p0, auto, params, carry=None):
        return jrun(keys, p0, jnp.asarray(auto), params, init(keys, p0) if carry is None else carry)

    keys = jnp.concatenate([env_keys, pr.eval_keys(3, 1)])
    table = np.concatenate([r.action, np.broadcast_to(np.asarray(env.home_action), (1, H, 7))])
    d = low_dim(env.observe(jnp.asarray(env.mj_model.qpos0, jnp.float32), jnp.zeros(env.mj_model.nv))).shape[-1]
    params = {"table": jnp.asarray(table), "noise": jnp.array([0.0, 0.0, 0.3])}
    p0 = {"t": jnp.zeros(3, jnp.int32), "q": jnp.zeros(3, jnp.int32), "hist0": jnp.zeros((3, N_OBS, d))}
    out = {}
    for auto in (False, True):
        res, tr, carry = run(keys, p0, auto, params)
        out[auto] = jax.device_get((res, tr))
    return dict(run=run, keys=keys, p0=p0, params=params, expert=r, eval=out[False], auto=out[True], carry=carry)


def test_expert_demonstrator_on_mjx_physics(env, expert):
    """The scripted expert succeeds on MJX physics with exact annotations, from the same initial
    state as the host backend for the same keys."""
    r, _ = expert
    for i in range(2):
        subs = rollouts.stage_annotations(r.stage[i, : r.length[i]], env.protocols["dense"])
        assert [s.name for s in subs] == list(env.protocols["dense"])
        assert subs[-1].end == r.length[i] - 1
    h = rollouts.rollout_host(env, jax.random.split(jax.random.key(21), 2), ["expert"] * 2, horizon=H)
    np.testing.assert_allclose(h.qpos[:, 0], r.qpos[:, 0], atol=1e-6)
    assert np.all(np.abs(h.length - r.length) < 30)


def test_replayed_expert_reproduces_recorded_success(setup):
    r = setup["expert"]
    res, tr = setup["eval"]
    np.testing.assert_array_equal(res["success"][:2], r.success)
    np.testing.assert_array_equal(res["success_step"][:2], r.length)
    np.testing.assert_array_equal(res["length"][:2], r.length)
    assert not res["truncated"][:2].any()
    for i in range(2):
        n = int(r.length[i])
        np.testing.assert_allclose(tr["action"][i, :n], r.action[i, :n], atol=1e-6)
        np.testing.assert_allclose(tr["qpos"][i, :n], r.qpos[i, :n], atol=1e-5)
        np.testing.assert_allclose(res["ret"][i], discounted_returns(r.reward[i, :n], 0.995)[0], rtol=1e-5)
        assert res["ret"][i] > 0 and tr["reward"][i, :n].sum() == r.reward[i, :n].sum()
        # After its episode a world holds its terminal state and reports nothing.
        assert np.all(tr["qpos"][i, n:] == tr["qpos"][i, n])
        assert not tr["reward"][i, n:].any() and not tr["done"][i, n:].any()
        assert tr["done"][i, n - 1] and tr["success"][i, n - 1]


def test_random_policy_does_not_succeed(setup):
    res, tr = setup["eval"]
    assert not res["success"][2] and res["success_step"][2] == -1
    assert res["truncated"][2] and res["length"][2] == H and res["ret"][2] == 0.0
    assert np.std(tr["action"][2, :, 0]) > 0.2  # it really moved at random


def test_evaluation_queries_once_per_chunk(setup):
    res, tr = setup["eval"]
    # Worlds stay in step: every chunk boundary of the still-running random world, nothing else.
    assert res["n_queries"] == -(-H // N_ACT)
    for i in range(3):
        n = int(res["length"][i])
        np.testing.assert_array_equal(np.nonzero(tr["new_chunk"][i, :n])[0], np.arange(0, n, N_ACT))
    assert (res["n_episodes"] == 1).all() and (res["n_successes"] == [1, 1, 0]).all()


def test_reset_flushes_queue_history_and_policy_state(setup, env):
    ev, _ = setup["eval"]
    res, tr = setup["auto"]
    for k in ("success", "success_step", "length", "truncated"):
        np.testing.assert_array_equal(res[k], ev[k])  # first-episode statistics do not depend on the mode
    np.testing.assert_allclose(res["ret"], ev["ret"], rtol=1e-6)
    table = np.asarray(setup["params"]["table"])
    schedule = set()
    for i in range(2):
        n = int(res["length"][i])
        assert n % N_ACT != 0  # the reset falls mid-chunk: without a flush the old chunk would go on
        steps = np.nonzero(tr["new_chunk"][i])[0]
        expected = np.concatenate([np.arange(0, n, N_ACT), np.arange(n, H, N_ACT)])
        np.testing.assert_array_equal(steps, expected)
        schedule |= set(expected.tolist())
        # The new episode's first action is the replay restarted from the table's start
        # (policy state back to pstate0), not the next entry of the old chunk.
        np.testing.assert_allclose(tr["action"][i, n], table[i, 0], atol=1e-6)
        assert not np.allclose(tr["action"][i, n], table[i, n])
        # The history was refilled with the new episode's first frame.
        hist0 = res["pstate"]["hist0"][i]
        np.testing.assert_allclose(hist0[0], hist0[1])
        np.testing.assert_allclose(hist0[1], tr["obs"][i, n], atol=1e-6)
        assert np.abs(tr["obs"][i, n] - tr["obs"][i, n - 1]).max() > 0.05  # a different episode
        assert res["pstate"]["q"][i] == len(np.arange(n, H, N_ACT))
    schedule |= set(range(0, H, N_ACT))
    assert res["n_queries"] == len(schedule)
    assert (res["n_episodes"] == 1).all() and (res["n_successes"] == [1, 1, 0]).all()


def test_world_in_batch_equals_world_elsewhere(setup):
    """World i's outcome depends on its own key only: reordered batches give the same worlds."""
    perm = np.array([2, 0, 1])
    p0, params = jax.tree.map(lambda x: x[perm], (setup["p0"], setup["params"]))
    res, tr, _ = jax.device_get(setup["run"](setup["keys"][perm], p0, True, params))
    ref, ref_tr = setup["auto"]
    for j, i in enumerate(perm):
        for k in ("success", "success_step", "length", "n_episodes"):
            assert res[k][j] == ref[k][i], k
        np.testing.assert_allclose(res["ret"][j], ref["ret"][i], rtol=1e-6)
        np.testing.assert_allclose(tr["action"][j], ref_tr["action"][i], atol=1e-6)
        np.testing.assert_allclose(tr["qpos"][j], ref_tr["qpos"][i], atol=1e-5)


def test_collection_continues_from_its_carry(setup):
    """A second call from the first one's carry goes on with the same worlds (online collection)."""
    c1 = setup["carry"]
    res, tr, c2 = jax.device_get(setup["run"](setup["keys"], setup["p0"], True, setup["params"], c1))
    ref, _ = setup["auto"]
    assert int(c2["t"]) == 2 * H
    np.testing.assert_allclose(tr["qpos"][:, 0], np.asarray(c1["state"].data.qpos), atol=1e-6)
    for k in ("success", "success_step", "length"):
        np.testing.assert_array_equal(res[k], ref[k])  # still the first episodes' figures
    # World 2 (random) truncated at step H and again at 2H; the experts' second episodes ended too.
    assert res["n_episodes"][2] == 2 and res["n_successes"][2] == 0 and (res["n_episodes"][:2] >= 2).all()
    assert tr["done"][2].sum() == 1 and tr["done"][2, -1]


def test_bad_policy_outputs_and_options_are_rejected(env):
    keys = pr.eval_keys(0, 2)
    bad = pr.make_policy_rollout(env, lambda h, r: jnp.zeros((2, HOR, 6)), n_obs=N_OBS, n_action_steps=N_ACT, max_steps=4)
    with pytest.raises(pr.PolicyRolloutError, match=r"chunk \[B=2, H, A=7\], got \(2, 16, 6\)"):
        bad(keys)
    short = pr.make_policy_rollout(env, lambda h, r: jnp.zeros((2, 8, 7)), n_obs=N_OBS, n_action_steps=N_ACT, max_steps=4)
    with pytest.raises(pr.PolicyRolloutError, match="horizon 8; need >= 9"):
        short(keys)
    with pytest.raises(pr.PolicyRolloutError, match="needs horizon >= 9"):
        pr.make_policy_rollout(env, None, n_obs=N_OBS, n_action_steps=N_ACT, max_steps=4, horizon=8)
    with pytest.raises(pr.PolicyRolloutError, match="cannot record \\['image'\\]"):
        pr.make_policy_rollout(env, None, n_obs=N_OBS, n_action_steps=N_ACT, max_steps=4, record=("image",))
    stateful = pr.make_policy_rollout(env, table_policy, n_obs=N_OBS, n_action_steps=N_ACT, max_steps=4, stateful=True,
                                      with_params=True)
    with pytest.raises(pr.PolicyRolloutError, match="needs pstate0"):
        stateful(keys)


def test_eval_keys_are_a_separate_stream_independent_of_n():
    a, b = pr.eval_keys(7, 3), pr.eval_keys(7, 12)
    np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(b[:3]))
    train = jax.random.key_data(jax.random.split(jax.random.key(7), 12))
    assert not (jax.random.key_data(b)[:, None] == train[None]).all(-1).any()
    assert len({tuple(k) for k in jax.random.key_data(b).tolist()}) == 12
    with pytest.raises(pr.PolicyRolloutError, match="n >= 1"):
        pr.eval_keys(0, 0)


# ---- summary (no simulation) ---------------------------------------------------------------
def test_wilson_interval_known_values():
    np.testing.assert_allclose(wilson_interval(0, 10), (0.0, 0.277533), atol=1e-6)
    np.testing.assert_allclose(wilson_interval(5, 10), (0.236593, 0.763407), atol=1e-6)
    np.testing.assert_allclose(wilson_interval(10, 10), (0.722467, 1.0), atol=1e-6)


def test_summary_values_and_trial_format():
    # 20 worlds, episode limit 100: successes at the listed steps, the last one beyond the limit.
    n = 20
    success = np.zeros(n, bool)
    steps = np.full(n, -1)
    for i, s in {0: 10, 3: 50, 5: 90, 11: 100, 15: 30, 19: 120}.items():
        success[i], steps[i] = True, s
    ret = np.arange(n, dtype=np.float32)
    s = pr.summarize({"success": success, "success_step": steps, "ret": ret}, max_steps=100,
                     step_limits=(20, 60, 100), dt=0.5)
    assert s["n_worlds"] == 20 and s["successes"] == 5 and s["success_rate"] == 0.25
    assert (s["success_rate_lo"], s["success_rate_hi"]) == pytest.approx(wilson_interval(5, 20))
    assert s["success@20"] == 1 / 20 and s["success@60"] == 3 / 20 and s["success@100"] == 5 / 20
    assert (s["success@60_lo"], s["success@60_hi"]) == pytest.approx(wilson_interval(3, 20))
    assert s["steps_to_success_mean"] == pytest.approx(56.0) and s["steps_to_success_median"] == 50.0
    assert s["seconds_to_success_mean"] == pytest.approx(28.0)
    # Student t: mean 9.5, sample std 5.91608, t(0.975, 19) = 2.093024
    assert s["return_mean"] == pytest.approx(9.5)
    assert (s["return_lo"], s["return_hi"]) == pytest.approx((9.5 - 2.768814, 9.5 + 2.768814), abs=1e-5)
    assert s["trials"] == 12 and s["trial_successes"] == 4 and s["trial_format"] == "4/12"
    assert (s["trial_rate_lo"], s["trial_rate_hi"]) == pytest.approx(wilson_interval(4, 12))
    d = pr.summarize({"success": success, "success_step": steps, "ret": ret}, max_steps=100)
    assert [k for k in d if k.startswith("success@") and k.count("_") == 0] == ["success@20", "success@60", "success@100"]
    none = pr.summarize({"success": np.zeros(3, bool), "success_step": -np.ones(3, int), "ret": np.zeros(3)}, max_steps=10)
    assert none["success_rate"] == 0 and np.isnan(none["steps_to_success_mean"]) and none["trial_format"] == "0/3"
    with pytest.raises(pr.PolicyRolloutError, match=r"results lack \['ret'\]"):
        pr.summarize({"success": success, "success_step": steps}, max_steps=100)
    with pytest.raises(pr.PolicyRolloutError, match="step limit 200 outside"):
        pr.summarize({"success": success, "success_step": steps, "ret": ret}, max_steps=100, step_limits=(200,))


def test_summary_of_the_rollouts(setup, env):
    res, _ = setup["eval"]
    s = pr.summarize(res, max_steps=H, dt=env.dt)
    assert s["successes"] == 2 and s["trial_format"] == "2/3"
    assert s["steps_to_success_mean"] == pytest.approx(np.mean(setup["expert"].length))
    first, _, last = pr.default_step_limits(H)
    assert (first, last) == (H // 5, H)
    assert s[f"success@{first}"] == 0 and s[f"success@{H}"] == pytest.approx(2 / 3)


# ---- rendering ------------------------------------------------------------------------------
def test_frame_strip_and_video(setup, env, tmp_path):
    from PIL import Image

    from sarm_jax.data.video import probe

    res, tr = setup["eval"]
    qpos, lengths = tr["qpos"][:2], res["length"][:2]
    img = pr.write_frame_strip(tmp_path / "strip.png", env, qpos, lengths, n_frames=4, size=32)
    assert img.shape == (64, 128, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "strip.png")), img)
    assert np.abs(img[:32, :32].astype(int) - img[:32, -32:]).max() > 0  # the arm moved
    n = pr.write_video(tmp_path / "roll.mp4", env, qpos, lengths, size=32, stride=10)
    assert n == len(range(0, int(lengths.max()), 10))
    info = probe(tmp_path / "roll.mp4")
    assert (info["width"], info["height"]) == (64, 32)
    with pytest.raises(pr.PolicyRolloutError, match="qpos must be \\[worlds, steps, "):
        pr.write_frame_strip(tmp_path / "x.png", env, qpos[0], None)


def test_per_world_sampler_gives_each_world_its_own_noise():
    def sample(obs, key):  # one key for the whole batch, like a learner's `act`
        return jax.random.normal(key, (obs.shape[0], 4, 7)) + obs.sum(axis=(1, 2))[:, None, None]

    act = pr.per_world_sampler(sample)
    obs = jnp.arange(3 * 2 * 5, dtype=jnp.float32).reshape(3, 2, 5)
    keys = jax.random.split(jax.random.key(0), 3)
    out = act(obs, keys)
    assert out.shape == (3, 4, 7)
    for i in range(3):
        np.testing.assert_allclose(out[i], sample(obs[i : i + 1], keys[i])[0], rtol=1e-6)
    np.testing.assert_allclose(act(obs[::-1], keys[::-1]), out[::-1], rtol=1e-6)
