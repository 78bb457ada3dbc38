"""Online collection: the cut of recorded steps into chunk transitions equals the offline cut of
the same episodes written as a dataset (`rl.transitions`), whatever the call length; hand
values at an episode end (success is terminal, truncation bootstraps, the action chunk clamps);
and one MJX collector (3 worlds, the tiny EMA actor of the RL tests) fills the buffer with
exactly the expected number of transitions, equal to the offline cut of its recorded episodes.

MJX compiles slowly on the CPU, so the module compiles ONE collector (`collected`) and reuses
it; the env is cube-lift with short episodes, wrapped so that some episodes end in success at
a step drawn at reset (a tiny random policy never lifts the cube).
"""

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from rl_helpers import episodes_dataset, tiny_policy_config, tiny_rl_config

from sarm_jax.envs import make_env
from sarm_jax.policy.rollouts import per_world_sampler
from sarm_jax.policy.learner import PolicyLearner
from sarm_jax.rl import online, replay
from sarm_jax.rl.learner import DiffQLLearner
from sarm_jax.rl.transitions import chunk_transitions

N_OBS, N_ACT, HOR = 2, 4, 8  # the tiny policy's timing: lookahead 6, window 7
CUT = dict(n_obs=N_OBS, n_action_steps=N_ACT, horizon=HOR)
FIELDS = ("obs", "next_obs", "action", "reward", "discount", "not_done")
# One jitted cut for every test: equal shapes and settings share a compilation.
SEGMENT = jax.jit(online.segment_transitions, static_argnames=("n_obs", "n_action_steps", "horizon", "gamma", "kind",
                                                               "starts"))


# ---- the cut, on synthetic streams (no simulation) ------------------------------------------
def make_streams(episodes, d=3, a=2, seed=0):
    """Per-world streams [B, T] from per-world episode lists of (frames, "success" | "trunc" |
    "open"); the last episode of a world may be open (still running)."""
    rng = np.random.default_rng(seed)
    t = sum(n for n, _ in episodes[0])
    out = {"obs": rng.normal(size=(len(episodes), t, d)).astype(np.float32),
           "action": rng.normal(size=(len(episodes), t, a)).astype(np.float32),
           "phi": rng.uniform(size=(len(episodes), t)).astype(np.float32),
           "reward": rng.uniform(size=(len(episodes), t)).astype(np.float32)}
    for k in ("done", "success", "new_chunk"):
        out[k] = np.zeros((len(episodes), t), bool)
    for w, eps in enumerate(episodes):
        assert sum(n for n, _ in eps) == t
        at = 0
        for n, outcome in eps:
            out["new_chunk"][w, at + np.arange(0, n, N_ACT)] = True
            if outcome != "open":
                out["done"][w, at + n - 1] = True
                out["success"][w, at + n - 1] = outcome == "success"
            at += n
    return out


def feed(streams, k, kind="delta", starts="all", gamma=0.9):
    """Runs `segment_transitions` over consecutive k-step segments as the collector does;
    returns (emitted rows, their (world, step), per-call counts)."""
    b, t = streams["done"].shape
    tail = online.empty_tail(b, N_OBS, N_ACT, HOR, streams["obs"].shape[-1], streams["action"].shape[-1])
    w = online.window(N_OBS, N_ACT, HOR)
    cut = partial(SEGMENT, gamma=gamma, kind=kind, starts=starts, **CUT)
    got, where, counts = {f: [] for f in FIELDS}, [], []
    for s0 in range(0, t, k):
        seg = {f: v[:, s0:s0 + k] for f, v in streams.items()}
        batch, mask, wh, tail = jax.device_get(cut(tail, seg))
        for f in FIELDS:
            got[f].append(batch[f][mask])
        where.append(np.stack([wh["world"][mask], s0 - w + wh["pos"][mask]], 1))
        counts.append(int(mask.sum()))
    return {f: np.concatenate(v) for f, v in got.items()}, np.concatenate(where), counts


def offline_cut(streams, episodes, kind="delta", gamma=0.9):
    """`chunk_transitions` of the streams written as a dataset (world after world, episodes in
    order), restricted to the starts the collector can emit; rows keyed by (world, step)."""
    b, t = streams["done"].shape
    lengths = [n for eps in episodes for n, _ in eps]
    success = [o == "success" for eps in episodes for _, o in eps]
    flat = {f: v.reshape((b * t,) + v.shape[2:]) for f, v in streams.items()}
    data = episodes_dataset(flat["obs"], flat["action"], lengths, success, flat["phi"], N_OBS, HOR, N_ACT)
    tr = chunk_transitions(data, gamma, "given" if kind == "sim" else kind,
                           flat["reward"] if kind == "sim" else None)
    look = online.lookahead(N_OBS, N_ACT, HOR)
    open_end = np.zeros(b * t, bool)  # frames of a still-running episode within `look` of the end
    for w, (n, outcome) in enumerate(eps[-1] for eps in episodes):
        if outcome == "open":
            open_end[w * t + t - min(n, look): (w + 1) * t] = True
    keep = ~open_end[tr.frames]
    rows = tr.batch_at(np.flatnonzero(keep))
    return {f: rows[f] for f in FIELDS}, np.stack([tr.frames[keep] // t, tr.frames[keep] % t], 1)


EPISODES = [[(10, "success"), (7, "trunc"), (9, "open")], [(5, "trunc"), (13, "success"), (8, "open")],
            [(3, "success"), (2, "trunc"), (6, "success"), (15, "open")]]


@pytest.mark.parametrize("kind, lengths", [("delta", (26, 13, 5, 2)), ("progress", (5, 2)), ("sim", (5, 2))])
def test_cut_equals_the_offline_cut_for_any_call_length(kind, lengths):
    streams = make_streams(EPISODES)
    want, want_at = offline_cut(streams, EPISODES, kind)
    order = np.lexsort(want_at.T[::-1])
    for k in lengths:  # 5 does not divide 26: the last call is short
        got, at, counts = feed(streams, k, kind)
        # Every start is emitted once, in no particular call.
        assert len({tuple(x) for x in at}) == len(at) == len(want_at), k
        mine = np.lexsort(at.T[::-1])
        np.testing.assert_array_equal(at[mine], want_at[order])
        for f in FIELDS:
            np.testing.assert_allclose(got[f][mine], want[f][order], rtol=1e-5, atol=1e-6, err_msg=f"{f}, k={k}")
    # Starts completed by a later call carry over: with 2-step calls most rows come late.
    assert sum(counts) == len(want_at) and counts[0] == 0


def test_query_starts_are_the_fresh_chunk_frames():
    streams = make_streams(EPISODES)
    every, at_all, _ = feed(streams, 13)
    got, at, _ = feed(streams, 13, starts="query")
    fresh = streams["new_chunk"][at_all[:, 0], at_all[:, 1]]
    np.testing.assert_array_equal(at, at_all[fresh])
    np.testing.assert_array_equal(got["reward"], every["reward"][fresh])
    # World 0's first episode (10 frames, success): starts 0 and 4; frame 8 is a fresh chunk too.
    assert [tuple(x) for x in at[:3]] == [(0, 0), (0, 4), (0, 8)]


def test_hand_values_at_an_episode_end():
    """One world: a 6-frame success, a 5-frame truncation, then an open episode; obs[j] = j,
    action[j] = 10 + j, phi[j] = j^2 / 100, sim reward[j] = j; gamma 0.5."""
    t = 16
    j = np.arange(t, dtype=np.float32)
    streams = {"obs": j[None, :, None], "action": 10 + j[None, :, None], "phi": (j ** 2 / 100)[None],
               "reward": j[None], "done": np.isin(j, [5, 10])[None], "success": (j == 5)[None],
               "new_chunk": np.zeros((1, t), bool)}
    got, at, _ = feed(streams, 8, gamma=0.5)
    row = {tuple(x): i for i, x in enumerate(at)}
    assert sorted(row) == [(0, s) for s in (0, 1, 2, 3, 4, 6, 7, 8, 9)]  # 11 + 6 = 17 > 15: frame 11 pending
    i = row[(0, 3)]  # success episode, frame 3: 2 steps to the last frame 5
    np.testing.assert_array_equal(got["obs"][i, :, 0], [2, 3])
    np.testing.assert_array_equal(got["next_obs"][i, :, 0], [4, 5])
    np.testing.assert_array_equal(got["action"][i, :, 0], [12, 13, 14, 15, 15, 15, 15, 15])
    assert got["reward"][i] == pytest.approx((0.16 - 0.09) + 0.5 * (0.25 - 0.16), rel=1e-6)
    assert got["discount"][i] == 0.25 and got["not_done"][i] == 0.0  # success: no bootstrap
    i = row[(0, 0)]  # the episode's first frame: history and chunk clamp to the start
    np.testing.assert_array_equal(got["obs"][i, :, 0], [0, 0])
    np.testing.assert_array_equal(got["action"][i, :, 0], [10, 10, 11, 12, 13, 14, 15, 15])
    assert got["not_done"][i] == 1.0 and got["discount"][i] == 0.5 ** 4  # 4 steps to frame 4, not the end
    i = row[(0, 9)]  # truncated episode (frames 6..10), frame 9: one step to its last frame
    np.testing.assert_array_equal(got["obs"][i, :, 0], [8, 9])
    np.testing.assert_array_equal(got["next_obs"][i, :, 0], [9, 10])
    assert got["reward"][i] == pytest.approx(1.0 - 0.81, rel=1e-5)
    assert got["discount"][i] == 0.5 and got["not_done"][i] == 1.0  # truncation bootstraps
    i = row[(0, 6)]
    np.testing.assert_array_equal(got["obs"][i, :, 0], [6, 6])  # not frame 5 of the previous episode
    # Progress rewards: the success chunk adds the absorbing value 0.5^2 * phi[5] / (1 - 0.5).
    prog, at_p, _ = feed(streams, 8, kind="progress", gamma=0.5)
    i = {tuple(x): i for i, x in enumerate(at_p)}[(0, 3)]
    assert prog["reward"][i] == pytest.approx(0.16 + 0.5 * 0.25 + 0.25 * 0.25 / 0.5, rel=1e-6)
    sim, at_s, _ = feed(streams, 8, kind="sim", gamma=0.5)
    i = {tuple(x): i for i, x in enumerate(at_s)}[(0, 3)]
    assert sim["reward"][i] == pytest.approx(3 + 0.5 * 4)


def test_built_in_rewards():
    env = make_env("cube_lift")
    rest, lift = 0.025, env.config.lift_height
    frames = np.zeros((4, online.CUBE_Z + 3), np.float32)
    frames[:, online.CUBE_Z] = [0.0, rest, 0.5 * (rest + lift), lift + 1]
    pair = online.height_reward(env)
    rstate, phi = pair.step(pair.init(4), frames, np.ones(4, bool))
    np.testing.assert_allclose(phi, [0, 0, 0.5, 1], atol=1e-6)
    np.testing.assert_allclose(online.label_episodes(pair, frames, np.array([0, 1, 4])), [0, 0, 0.5, 1], atol=1e-6)
    # The simulator's reward of step j reads frame j+1 (cube at or above the lift height).
    np.testing.assert_array_equal(online.sim_rewards(env, frames[[0, 3, 3, 0, 3]], np.array([0, 3, 5])),
                                  [1, 1, 0, 1, 0])


def test_refusals():
    tail = online.empty_tail(1, N_OBS, N_ACT, HOR, 3, 2)
    seg = {k: v[:, :2] for k, v in make_streams([[(26, "open")]]).items()}
    with pytest.raises(ValueError, match="reward kind must be one of"):
        online.segment_transitions(tail, seg, gamma=0.9, kind="sparse", **CUT)
    with pytest.raises(ValueError, match="starts must be one of"):
        online.segment_transitions(tail, seg, gamma=0.9, starts="some", **CUT)
    with pytest.raises(ValueError, match="tail holds 3 steps, expected window 7"):
        online.segment_transitions({k: v[:, :3] for k, v in tail.items()}, seg, gamma=0.9, **CUT)
    with pytest.raises(ValueError, match="needs a reward pair"):
        online.make_collector(None, None, steps=4, **CUT)
    with pytest.raises(ValueError, match="needs gamma < 1"):
        online.make_collector(None, None, steps=4, reward=online.RewardFns(None, None), kind="progress", gamma=1.0,
                              **CUT)


# ---- one MJX collector ----------------------------------------------------------------------
LIMIT, K, WORLDS = 9, 10, 3  # episode limit, steps per call, worlds
OBS_DIM, ACTION_DIM = 36, 7  # cube-lift's low-dim frame and action


class SucceedAt:
    """Cube-lift whose episodes also succeed at a step drawn at reset from 4..11 (a draw at or
    past the limit of 9 ends the episode in truncation), so both endings occur."""

    def __init__(self, env):
        self.env = env
        self.action_size = env.action_size

    def reset(self, rng):
        s = self.env.reset(rng)
        return s.replace(info=dict(s.info, success_at=jax.random.randint(jax.random.fold_in(rng, 7), (), 4, 12)))

    def step(self, state, action):
        nxt = self.env.step(state, action)
        succ = nxt.info["success"] | (nxt.info["step"] >= nxt.info["success_at"])
        info = dict(nxt.info, success=succ, truncation=nxt.info["truncation"] & ~succ)
        return nxt.replace(done=nxt.done | succ, info=info)


def counting_reward():
    """A stateful test pair: 0.05 per frame since the episode began plus 0.1 tanh(frame[0])."""
    def init(n):
        return jnp.zeros((n,), jnp.int32)

    def step(count, frame, first):
        count = jnp.where(first, 0, count + 1)
        return count, 0.05 * count + 0.1 * jnp.tanh(frame[:, 0])

    return online.RewardFns(init, step)


@pytest.fixture(scope="module")
def collected():
    t0 = time.perf_counter()
    env = SucceedAt(make_env("cube_lift", max_steps=LIMIT))
    stats = {"obs": (-np.ones(OBS_DIM), np.ones(OBS_DIM)), "action": (-np.ones(ACTION_DIM), np.ones(ACTION_DIM))}
    actor = PolicyLearner.create(jax.random.PRNGKey(0), tiny_policy_config(), OBS_DIM, ACTION_DIM, stats)
    learner = DiffQLLearner.create(jax.random.PRNGKey(1), tiny_rl_config(), actor)
    collect = online.make_collector(env, online.learner_policy(), steps=K, reward=counting_reward(), gamma=0.9, **CUT)
    jcollect = jax.jit(collect)
    state = collect.init(online.collect_keys(0, WORLDS))
    insert = jax.jit(replay.insert)
    buf, calls = None, []
    for i in range(2):
        # New weights each call (an online learner's EMA actor moves): the driver is not recompiled.
        moved = learner.replace(actor=learner.actor.replace(
            ema_params=jax.tree.map(lambda x: x + 0.01 * i, learner.actor.ema_params)))
        state, batch, mask, info = jcollect(state, moved)
        buf = replay.ReplayBuffer.create(1000, batch) if buf is None else buf
        buf = insert(buf, batch, mask)
        calls.append(jax.device_get((batch, mask, info)))
    print(f"MJX collector: compile and 2 calls in {time.perf_counter() - t0:.1f} s")
    return dict(env=env, learner=learner, calls=calls, buf=jax.device_get(buf), state=state,
                n_compiles=jcollect._cache_size(), collect=collect)


def recorded_streams(calls):
    trace = {f: np.concatenate([c[2]["trace"][f] for c in calls], axis=1) for f in online.RECORD + ("phi",)}
    episodes = []
    for w in range(WORLDS):
        ends = np.flatnonzero(trace["done"][w])
        starts = np.concatenate([[0], ends + 1])
        eps = [(int(e - s + 1), "success" if trace["success"][w, e] else "trunc") for s, e in zip(starts, ends)]
        if starts[-1] < trace["done"].shape[1]:
            eps.append((int(trace["done"].shape[1] - starts[-1]), "open"))
        episodes.append(eps)
    return trace, episodes


def test_collection_fills_the_buffer_with_the_expected_number_of_chunk_transitions(collected):
    trace, episodes = recorded_streams(collected["calls"])
    outcomes = [o for eps in episodes for _, o in eps]
    assert "success" in outcomes and "trunc" in outcomes  # both endings were recorded
    look = online.lookahead(N_OBS, N_ACT, HOR)
    # Every frame of a finished episode but its last, and the open episode's frames with `look`
    # steps recorded after them.
    expected = sum(n - 1 if o != "open" else max(0, n - look) for eps in episodes for n, o in eps)
    buf = collected["buf"]
    assert int(buf.size) == int(buf.inserted) == expected
    assert sum(int(c[1].sum()) for c in collected["calls"]) == expected
    assert [int(c[2]["transitions"]) for c in collected["calls"]] == [int(c[1].sum()) for c in collected["calls"]]
    assert sum(int(c[2]["episodes"]) for c in collected["calls"]) == sum(o != "open" for o in outcomes)
    assert collected["n_compiles"] == 1
    assert int(collected["state"].carry["t"]) == 2 * K


def test_collected_transitions_equal_the_offline_cut_of_the_recorded_episodes(collected):
    trace, episodes = recorded_streams(collected["calls"])
    lengths = [n for eps in episodes for n, _ in eps]
    flat_obs = trace["obs"].reshape(-1, OBS_DIM)
    # The progress the collector fed forward across calls is what labelling the episodes gives.
    phi = online.label_episodes(counting_reward(), flat_obs, np.concatenate([[0], np.cumsum(lengths)]))
    np.testing.assert_allclose(trace["phi"].reshape(-1), phi, rtol=1e-6, atol=1e-7)
    streams = {f: trace[f] for f in ("obs", "action", "reward", "done", "success", "new_chunk")}
    streams["phi"] = phi.reshape(WORLDS, -1)
    want, want_at = offline_cut(streams, episodes, "delta")
    got = {f: np.concatenate([c[0][f][c[1]] for c in collected["calls"]]) for f in FIELDS}
    at = np.concatenate([np.stack([c[2]["world"][c[1]], c[2]["step"][c[1]]], 1) for c in collected["calls"]])
    mine, order = np.lexsort(at.T[::-1]), np.lexsort(want_at.T[::-1])
    np.testing.assert_array_equal(at[mine], want_at[order])
    for f in FIELDS:
        np.testing.assert_allclose(got[f][mine], want[f][order], rtol=1e-5, atol=1e-6, err_msg=f)
    assert (got["not_done"] == 0).any() and (got["not_done"] == 1).any()
    # The buffer holds the same rows, in the order they were inserted.
    n = len(at)
    np.testing.assert_array_equal(collected["buf"].data["reward"][:n], got["reward"])
    np.testing.assert_array_equal(collected["buf"].data["obs"][:n], got["obs"])


def test_collection_acts_with_the_ema_actor(collected):
    """The recorded actions of a world's first chunk are the EMA actor's sample for its history."""
    from sarm_jax.policy.rollouts import POLICY_TAG

    learner, call = collected["learner"], collected["calls"][0]
    obs = call[2]["trace"]["obs"][:, 0]
    keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, POLICY_TAG), 0))(online.collect_keys(0, WORLDS))
    hist = np.repeat(obs[:, None], N_OBS, axis=1)
    chunk = per_world_sampler(lambda o, k: learner.act(o, k))(hist, keys)
    np.testing.assert_allclose(call[2]["trace"]["action"][:, :N_ACT], np.asarray(chunk)[:, N_OBS - 1:N_OBS - 1 + N_ACT],
                               rtol=1e-5, atol=1e-6)
