"""Online collection for RA-QL: B MJX worlds run the current EMA actor with auto-reset, their
recorded steps are scored by an in-loop progress reward and cut into chunk transitions exactly
as `sarm_jax.rl.transitions` cuts a dataset.

`make_collector(env, act_fn, ...)` wraps one closed-loop driver
(`policy.rollouts.make_policy_rollout` with ``auto_reset`` and ``with_params``) into
a jittable ``collect(state, params) -> (state, batch, mask, info)``: one call runs ``steps``
control steps in every world with the policy weights ``params`` (a `DiffQLLearner`, sampled by
`learner_policy`), continues the worlds, the reward state and the transition tail of the last
call, and returns candidate transitions [M, ...] with a mask of those that are complete and new
(`replay.insert` takes both).

The recorded steps of a world are frames as in a dataset (`envs.rollouts`): frame j is the
policy observation before action j, and an episode's frames run up to and including the one
whose action ended it (its terminal observation is not recorded, as in the datasets, so the
step that ended an episode belongs to no transition, offline and online alike). Per frame
the reward pair (`RewardFns`, the contract of `sarm_jax.rl.inloop_reward`)

    reward_init(n_worlds) -> rstate
    reward_step(rstate, frame f32[B, D], first bool[B]) -> (rstate, progress f32[B])

gives the progress phi (``first``: the frame starts an episode), and per environment step j
(frame j -> j+1) the reward is (``kind``):

- ``"delta"`` (default): ``phi[j+1] - phi[j]``;
- ``"progress"``: ``phi[j+1]``, success absorbing (a chunk ending in success adds
  ``gamma^steps * phi[last] / (1 - gamma)``);
- ``"sim"``: the simulator's reward of step j (no reward pair is run).

A transition starts at every frame t of an episode but its last (``starts="all"``, as offline;
``"query"``: only at frames where the world took a fresh chunk): the obs history at t (clamped to
the episode start), the action chunk a_{t-n_obs+1} .. a_{t-n_obs+H} from the recorded action
stream (clamped to the episode's first and last frame, the dataset's clamping), ``steps =
min(k, last - t)``, next_obs the history at t + steps, ``R = sum_i gamma^i r_{t+i}`` over the
executed steps, discount ``gamma^steps`` and ``not_done = 0`` only where the chunk reaches the
last frame of an episode that ended in success (a truncation bootstraps).

A start is emitted once everything it reads is recorded: the frames up to ``t + lookahead``
(``lookahead = max(k, H - n_obs)``), or the end of its episode if that comes first. Starts
that the end of a call cuts short carry over: the collector keeps each world's last ``window =
lookahead + n_obs - 1`` recorded steps (with their progress) and emits those starts in the next
call, so consecutive calls emit every start of the recorded stream exactly once, and a start
still pending when collection stops is never emitted. `segment_transitions` is this cut, a pure
function of the tail and the new steps.

`height_reward(env)` is a small built-in reward pair with the same contract (cube-lift: the
cube's height above the table as a fraction of the lift height, clipped to [0, 1]), for tests
and runs without a reward model; `label_episodes` scores stored episodes with any pair, and
`sim_rewards` recomputes the simulator's per-step reward from stored observations.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax.envs.base import JOINT_STATE_SIZE
from sarm_jax.policy.rollouts import make_policy_rollout, per_world_sampler
from sarm_jax.rl import diffql

KINDS = ("delta", "progress", "sim")
STARTS = ("all", "query")
RECORD = ("obs", "action", "reward", "done", "success", "new_chunk")
TAIL_FIELDS = ("obs", "action", "phi", "reward", "done", "success", "new_chunk", "valid")
COLLECT_TAG = 0xC011  # fold_in tag of the collection worlds' reset keys
# The policy's low-dimensional frame (`policy.observations.low_dim`) is the joint state, then the
# privileged state, which starts with the cube's position: the cube's height is this entry.
CUBE_Z = JOINT_STATE_SIZE + 2


class RewardFns(NamedTuple):
    """An in-loop progress reward: ``init(n_worlds) -> rstate`` and ``step(rstate, frame [B, D],
    first [B]) -> (rstate, progress [B])``."""

    init: Callable[[int], Any]
    step: Callable[[Any, jax.Array, jax.Array], tuple[Any, jax.Array]]


def _lift_heights(env) -> tuple[float, float]:
    from sarm_jax.envs import scene

    lift = env.config.get("lift_height") if hasattr(env, "config") else None
    if lift is None:
        raise ValueError(f"{type(env).__name__} has no config.lift_height: the cube-height reward is cube-lift's")
    return float(scene.CUBE_HALF), float(lift)


def height_reward(env) -> RewardFns:
    """Progress ``clip((z - rest) / (lift - rest), 0, 1)`` of the cube's height z in a frame
    (rest: the cube on the table, lift: the task's lift height); stateless (``rstate = ()``)."""
    rest, lift = _lift_heights(env)

    def init(n_worlds: int):
        return ()

    def step(rstate, frame, first):
        z = jnp.asarray(frame, jnp.float32)[:, CUBE_Z]
        return rstate, jnp.clip((z - rest) / (lift - rest), 0.0, 1.0)

    return RewardFns(init, step)


def sim_rewards(env, obs: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """[N] per-frame simulator rewards of stored episodes (frames ``obs`` [N, D], episode e at
    rows offsets[e]:offsets[e+1]): cube-lift pays 1 for a step that leaves the cube at or above
    the lift height, read from the next frame; the last frame of an episode gets 0 (its step's
    outcome is not stored, and no transition uses it)."""
    _, lift = _lift_heights(env)
    obs = np.asarray(obs)
    r = np.zeros(len(obs), np.float32)
    r[:-1] = obs[1:, CUBE_Z] >= lift
    r[np.asarray(offsets)[1:] - 1] = 0.0
    return r


def label_episodes(reward: RewardFns, obs: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """[N] progress of stored episodes by ``reward``, one world per episode, frames fed in order
    with ``first`` at each episode's frame 0 (what the collector feeds it)."""
    obs, offsets = np.asarray(obs, np.float32), np.asarray(offsets, np.int64)
    lengths = np.diff(offsets)
    e, t = len(lengths), int(lengths.max())
    frames = np.zeros((t, e, obs.shape[1]), np.float32)
    for i, (a, b) in enumerate(zip(offsets[:-1], offsets[1:])):
        frames[: b - a, i] = obs[a:b]
    first = np.zeros((t, e), bool)
    first[0] = True

    @jax.jit
    def scan(rstate, frames, first):
        return jax.lax.scan(lambda r, x: reward.step(r, *x), rstate, (frames, first))[1]

    phi = np.asarray(scan(reward.init(e), frames, first))
    return np.concatenate([phi[: n, i] for i, n in enumerate(lengths)]).astype(np.float32)


def learner_policy(selection: str = "ema", n_candidates: int = 50) -> Callable:
    """``act_fn(learner, obs_hist [B, n_obs, D], rng [B]) -> chunks [B, H, A]`` of a
    `DiffQLLearner` passed as the driver's ``params``: `DiffQLLearner.act` with ``selection``
    (the EMA actor's sample by default), each world sampled alone with its own key."""
    def act_fn(learner, obs_hist, rng):
        def sample(obs, key):
            return learner.act(obs, key, selection=selection, n_candidates=n_candidates)

        return per_world_sampler(sample)(obs_hist, rng)

    return act_fn


def collect_keys(seed: int, n: int) -> jax.Array:
    """[n] reset keys of the collection worlds, ``fold_in(fold_in(key(seed), COLLECT_TAG), i)``:
    a stream apart from training draws and from `policy.rollouts.eval_keys`."""
    base = jax.random.fold_in(jax.random.key(int(seed)), COLLECT_TAG)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(int(n)))


def lookahead(n_obs: int, n_action_steps: int, horizon: int) -> int:
    """Steps after a start that its transition reads: next_obs at k, actions up to H - n_obs."""
    return max(int(n_action_steps), int(horizon) - int(n_obs))


def window(n_obs: int, n_action_steps: int, horizon: int) -> int:
    """Recorded steps kept per world between calls: a pending start and its obs history."""
    return lookahead(n_obs, n_action_steps, horizon) + int(n_obs) - 1


def empty_tail(n_worlds: int, n_obs: int, n_action_steps: int, horizon: int, obs_dim: int,
               action_dim: int) -> dict:
    """The tail before the first call: `window` steps per world, none valid."""
    b, w = int(n_worlds), window(n_obs, n_action_steps, horizon)
    zf, zb = jnp.zeros((b, w), jnp.float32), jnp.zeros((b, w), bool)
    return {"obs": jnp.zeros((b, w, obs_dim), jnp.float32), "action": jnp.zeros((b, w, action_dim), jnp.float32),
            "phi": zf, "reward": zf, "done": zb, "success": zb, "new_chunk": zb, "valid": zb}


def _gather(x, idx):
    """Per world: x [B, S, ...] at indices idx [B, ...] -> [B, ..., ...]."""
    return jax.vmap(lambda xb, ib: xb[ib])(x, idx)


def segment_transitions(tail: dict, seg: dict, *, n_obs: int, n_action_steps: int, horizon: int,
                        gamma: float, kind: str = "delta", starts: str = "all"):
    """The chunk transitions that the steps ``seg`` complete after ``tail`` (module docstring).

    Args:
      tail: the last `window` steps of the previous call, [B, W, ...] per field of TAIL_FIELDS
        (`empty_tail` before the first).
      seg: the new steps [B, K, ...]: "obs" (frame before the step), "action", "phi" (the
        frame's progress), "reward" (the simulator's), "done", "success", "new_chunk".

    Returns:
      (batch, mask, where, tail): ``batch`` the `learner.BATCH_FIELDS` of M = B * (lookahead + K)
      candidate starts ([M, ...], per world in order), ``mask`` [M] the ones to insert, ``where``
      {"world", "pos"} [M] (a start's world and its position in the concatenated steps,
      position W being the first new step), and the next tail.
    """
    if kind not in KINDS:
        raise ValueError(f"reward kind must be one of {KINDS}, got {kind!r}")
    if starts not in STARTS:
        raise ValueError(f"starts must be one of {STARTS}, got {starts!r}")
    k, h, look = int(n_action_steps), int(horizon), lookahead(n_obs, n_action_steps, horizon)
    w = window(n_obs, n_action_steps, horizon)
    if tail["done"].shape[1] != w:
        raise ValueError(f"tail holds {tail['done'].shape[1]} steps, expected window {w}")
    seg = dict(seg, valid=jnp.ones_like(seg["done"], bool))
    s = {f: jnp.concatenate([tail[f], jnp.asarray(seg[f]).astype(tail[f].dtype)], axis=1) for f in TAIL_FIELDS}
    b, n = s["done"].shape
    pos = jnp.arange(n)
    valid, done = s["valid"], s["done"]
    # A frame after a done (or after unrecorded steps) starts an episode; position 0 counts as one:
    # it only lowers clamps that no candidate's indices reach below.
    first = jnp.concatenate([jnp.ones((b, 1), bool), (done | ~valid)[:, :-1]], axis=1)
    ep_start = jax.lax.cummax(jnp.where(first, pos, 0), axis=1)
    big = n + look + h
    next_done = jax.lax.cummin(jnp.where(done, pos, big), axis=1, reverse=True)  # the episode's last frame

    cand = jnp.arange(n_obs - 1, n)  # earlier positions only serve as history
    m = cand.shape[0]
    last, start = next_done[:, cand], ep_start[:, cand]
    complete = (last < n) | (cand + look <= n - 1)
    seen = (cand < w) & (last <= w - 1)  # complete within the tail: emitted by the previous call
    mask = valid[:, cand] & ~done[:, cand] & complete & ~seen
    if starts == "query":
        mask = mask & s["new_chunk"][:, cand]
    steps = jnp.minimum(k, last - cand)
    nxt = cand + steps
    hi = jnp.minimum(last, n - 1)
    clip = lambda i: jnp.clip(i, 0, n - 1)  # noqa: E731  (rows not emitted may point past the end)
    hist = jnp.arange(n_obs) - (n_obs - 1)
    obs_idx = clip(jnp.maximum(cand[:, None] + hist, start[..., None]))
    next_idx = clip(jnp.maximum(nxt[..., None] + hist, start[..., None]))
    act_idx = clip(jnp.clip(cand[:, None] + hist[0] + jnp.arange(h), start[..., None], hi[..., None]))

    at = cand[:, None] + jnp.arange(k)  # [M, k] the chunk's steps
    at = jnp.broadcast_to(at, (b, m, k))
    if kind == "sim":
        r = _gather(s["reward"], clip(at))
    else:
        phi_next = _gather(s["phi"], clip(at + 1))
        r = phi_next - _gather(s["phi"], clip(at)) if kind == "delta" else phi_next
    r = jnp.where(jnp.arange(k) < steps[..., None], r, 0.0)
    reward = diffql.chunk_reward(r, gamma)
    discount = diffql.chunk_discount(steps, gamma)
    success_end = (nxt == last) & _gather(s["success"], hi)
    if kind == "progress":
        reward = reward + jnp.where(success_end, discount * _gather(s["phi"], hi) / (1.0 - gamma), 0.0)

    flat = lambda x: x.reshape((b * m,) + x.shape[2:])  # noqa: E731
    batch = {"obs": _gather(s["obs"], obs_idx), "next_obs": _gather(s["obs"], next_idx),
             "action": _gather(s["action"], act_idx), "reward": reward, "discount": discount,
             "not_done": (~success_end).astype(jnp.float32)}
    batch = {key: flat(v) for key, v in batch.items()}
    where = {"world": flat(jnp.broadcast_to(jnp.arange(b)[:, None], (b, m))),
             "pos": flat(jnp.broadcast_to(cand, (b, m)))}
    return batch, flat(mask), where, {f: s[f][:, n - w:] for f in TAIL_FIELDS}


class CollectorState(struct.PyTreeNode):
    keys: jax.Array  # [B] the worlds' reset keys
    carry: dict  # the driver's rollout state
    rstate: Any  # the reward pair's state (() for "sim")
    tail: dict  # the last `window` recorded steps per world (`segment_transitions`)


def make_collector(env, act_fn: Callable, *, n_obs: int, n_action_steps: int, horizon: int, steps: int,
                   reward: RewardFns | None = None, kind: str = "delta", gamma: float = 0.995,
                   starts: str = "all") -> Callable:
    """A jittable ``collect(state, params) -> (state, batch, mask, info)`` (module docstring).

    ``act_fn(params, obs_hist, rng)`` is the policy (`learner_policy`); ``steps`` the control
    steps per call; ``reward`` the progress pair (required unless ``kind == "sim"``); ``gamma``,
    ``kind`` and ``starts`` as in `segment_transitions`. `collect.init(reset_keys)` gives the
    state before the first call (not jittable as a whole: it calls ``reward.init`` eagerly, so
    that a reward model's weights in its state stay arguments of the jitted ``collect``).

    ``info``: "episodes" and "successes" (episodes ended in this call), "transitions"
    (masked-in rows), "progress_mean" (of the recorded frames), "sim_reward_mean",
    "world" and "step" [M] (a candidate's world and its step counted from `init`), and "trace"
    (the recorded steps [B, steps, ...] of RECORD, with "phi").
    """
    if kind not in KINDS:
        raise ValueError(f"reward kind must be one of {KINDS}, got {kind!r}")
    if starts not in STARTS:
        raise ValueError(f"starts must be one of {STARTS}, got {starts!r}")
    if kind != "sim" and reward is None:
        raise ValueError(f"reward kind {kind!r} needs a reward pair (RewardFns)")
    if kind == "progress" and not gamma < 1:
        raise ValueError(f"reward kind 'progress' makes success absorbing and needs gamma < 1, got {gamma!r}")
    run = make_policy_rollout(env, act_fn, n_obs=n_obs, n_action_steps=n_action_steps, max_steps=steps,
                              horizon=horizon, with_params=True, gamma=gamma, record=RECORD)
    init_carry = jax.jit(run.init)
    cut = dict(n_obs=int(n_obs), n_action_steps=int(n_action_steps), horizon=int(horizon), gamma=float(gamma),
               kind=kind, starts=starts)

    def init(reset_keys) -> CollectorState:
        carry = init_carry(reset_keys)
        b = reset_keys.shape[0]
        obs_dim = carry["hist"].shape[-1]
        rstate = () if kind == "sim" else reward.init(b)
        tail = empty_tail(b, n_obs, n_action_steps, horizon, obs_dim, env.action_size)
        return CollectorState(keys=reset_keys, carry=carry, rstate=rstate, tail=tail)

    def collect(state: CollectorState, params):
        _, trace, carry = run(state.keys, None, True, params, state.carry)
        done = trace["done"]
        tail = state.tail
        first = jnp.concatenate([(tail["done"] | ~tail["valid"])[:, -1:], done[:, :-1]], axis=1)
        if kind == "sim":
            rstate, phi = state.rstate, jnp.zeros(done.shape, jnp.float32)
        else:
            def body(r, x):
                return reward.step(r, *x)

            rstate, phi = jax.lax.scan(body, state.rstate, (jnp.swapaxes(trace["obs"], 0, 1), first.T))
            phi = jnp.swapaxes(phi, 0, 1).astype(jnp.float32)
        seg = {f: trace[f] for f in RECORD} | {"phi": phi}
        batch, mask, where, tail = segment_transitions(tail, seg, **cut)
        w = tail["done"].shape[1]
        info = {"episodes": done.sum(), "successes": (done & trace["success"]).sum(),
                "transitions": mask.sum(), "progress_mean": phi.mean(), "sim_reward_mean": trace["reward"].mean(),
                "world": where["world"], "step": carry["t"] - done.shape[1] - w + where["pos"],
                "trace": seg}
        return state.replace(carry=carry, rstate=rstate, tail=tail), batch, mask, info

    collect.init = init
    collect.window = window(n_obs, n_action_steps, horizon)
    collect.lookahead = lookahead(n_obs, n_action_steps, horizon)
    return collect
