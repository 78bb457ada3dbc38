"""Closed-loop rollouts of an action-chunking policy in B MJX worlds, and their summary.

`make_policy_rollout(env, act_fn, ...)` builds a jittable `run(reset_keys, ...)` that steps B
worlds for `max_steps` control steps in one `lax.scan`.  Per world it keeps:

* an observation history of `n_obs` frames of `obs_fn(state.obs)` (default: the policy's
  `low_dim` vector), filled with the episode's first frame at reset;
* an action queue of `n_action_steps` raw actions, taken from the policy's chunk at
  `executed_slice(n_obs, n_action_steps)` (Chi et al.'s timing: a chunk predicted at frame t
  starts at a_{t-n_obs+1}, so its entry n_obs-1 is a_t).

Query schedule: the policy is called for the whole batch, under `lax.cond`, at a step where
some live world's queue is empty; only those worlds take the new chunk (the others keep their
queues, and their part of the answer is discarded).  Without resets every world empties its
queue at the same steps, so the policy runs exactly once per `n_action_steps` steps; with
`auto_reset` a world that resets mid-chunk flushes its queue (and refills its history and
resets its policy state) and forces a query at the new episode's first step, so
desynchronised worlds make queries more frequent: `n_queries` in the output counts them.

Policy forms (jittable functions):
* stateless `act_fn(obs_hist [B, n_obs, D], rng [B]) -> chunk [B, H, A]`;
* stateful (`stateful=True`) `act_fn(pstate, obs_hist, rng) -> (pstate, chunk)`, where every
  leaf of `pstate` has a leading axis of B.  A world keeps the returned state only when it takes
  the chunk, and a world that resets gets its slice of `pstate0` back.  This serves recurrent
  or open-loop policies (e.g. replaying recorded actions).
* with `with_params=True` either form takes the traced `params` pytree first:
  `act_fn(params, [pstate,] obs_hist, rng)`.
`rng` holds one key per world, `fold_in(fold_in(reset_key, POLICY_TAG), query_index)`: a
world's samples depend on its own key and query count only, so world i of a batch behaves
exactly as it does alone.  A policy that draws noise should draw it per world (vmap over rng;
`per_world_sampler` wraps a sampler that takes one key, such as a policy learner's `act`).

Statistics are per world over its *first* episode: `success` (latched), `success_step` (control
steps until the step that ended the episode with success, -1 if none), `length` (steps until
the first episode ended, or all steps run if it did not), `truncated`, and `ret` (the discounted
return sum_t gamma^t r_t of the simulator reward up to the end of that episode; success ends
the episode, as the env does).  Without `auto_reset` a world whose episode ended is frozen
(its state and recorded qpos hold the last frame, its outcomes read 0).  With `auto_reset`
worlds keep running, a finished world drawing its next episode as `envs.wrappers.AutoReset`
does (from its own key chain, keeping the terminal step's flags), and `n_episodes` /
`n_successes` count every finished episode: this is the collection mode for online RL, whose
per-step transitions come from `record` and which continues across calls through `carry`.

Evaluation seeds: `eval_keys(seed, n)` derives reset keys from `fold_in(key(seed), EVAL_TAG)`,
apart from the `split(key(seed))` stream that training draws from; world i's key does not
depend on n, so the first 12 worlds of any run are the same 12 episodes.

`summarize(results, ...)` turns the per-world arrays into the paper's numbers: success rate
with a Wilson 95% interval, success within step limits (the paper's 1/3/5-minute criteria,
scaled: by default 1/5, 3/5 and all of the episode limit), time to success, mean discounted
return with a 95% t interval, and the 12-trial format (successes among the first 12 worlds).
`write_frame_strip` (PNG) and `write_video` (MP4) render a few recorded rollouts on the CPU
from their "qpos" trace (`sarm_jax.envs.render`, MUJOCO_GL=egl).
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax.policy.observations import executed_slice, low_dim
from sarm_jax.stats import wilson_interval

EVAL_TAG = 0x5EA1  # fold_in tag of the evaluation key stream
POLICY_TAG = 0xAC7  # fold_in tag of a world's policy-noise keys
GAMMA = 0.995
RECORDABLE = ("obs", "action", "reward", "done", "success", "truncation", "new_chunk", "qpos")


class PolicyRolloutError(ValueError):
    pass


def eval_keys(seed: int, n: int) -> jax.Array:
    """[n] evaluation reset keys: world i's key is fold_in(fold_in(key(seed), EVAL_TAG), i)."""
    if n < 1:
        raise PolicyRolloutError(f"eval_keys: need n >= 1 worlds, got {n}")
    base = jax.random.fold_in(jax.random.key(seed), EVAL_TAG)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def per_world_sampler(sample_fn: Callable) -> Callable:
    """`act_fn(obs_hist [B, ...], rng [B])` from a batch sampler `sample_fn(obs [N, ...], key) -> [N, H, A]`
    that draws its noise from one key (e.g. a learner's `act`): each world is sampled as a batch
    of one with its own key, so its chunk does not depend on the other worlds."""
    def act_fn(obs_hist, rng):
        return jax.vmap(lambda o, k: sample_fn(o[None], k)[0])(obs_hist, rng)

    return act_fn


def _where(mask, new, old):
    """Per-world select of two pytrees whose leaves lead with the batch axis."""
    def pick(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (b.ndim - 1)), a, b)

    return jax.tree.map(pick, new, old)


def _executed_slice_checked(n_obs: int, n_act: int, max_steps: int, horizon: int | None,
                            record: Sequence[str]) -> slice:
    """The chunk's executed slice, once the rollout's sizes and recorded fields are checked."""
    if n_obs < 1 or n_act < 1 or max_steps < 1:
        raise PolicyRolloutError(
            f"need n_obs, n_action_steps, max_steps >= 1, got {n_obs}, {n_act}, {max_steps}")
    sl = executed_slice(n_obs, n_act)
    if horizon is not None and sl.stop > horizon:
        raise PolicyRolloutError(
            f"a chunk of horizon {horizon} cannot hold {n_act} executed steps after {n_obs} observation steps "
            f"(needs horizon >= {sl.stop})")
    unknown = [r for r in record if r not in RECORDABLE]
    if unknown:
        raise PolicyRolloutError(f"cannot record {unknown}; recordable fields: {list(RECORDABLE)}")
    return sl


def _reset_where(env, nxt, mask):
    """AutoReset's rule: a finished world draws its next episode from its own key chain and
    keeps the terminal step's reward, done and success/truncation flags."""
    fresh = jax.vmap(env.reset)(nxt.info["rng"])
    info = _where(mask, fresh.info, nxt.info)
    info["success"], info["truncation"] = nxt.info["success"], nxt.info["truncation"]
    return nxt.replace(data=_where(mask, fresh.data, nxt.data), obs=_where(mask, fresh.obs, nxt.obs), info=info)


def _check_policy(env, query: Callable, obs_fn: Callable, *, stateful: bool, n_obs: int, n_act: int, sl: slice,
                  horizon: int | None, reset_keys, pstate0, params) -> None:
    """Checks the chunks `query` returns, by shapes only (tracing, no computation), so a wrong
    policy fails before any simulation."""
    b, a_size = reset_keys.shape[0], env.action_size
    if stateful and pstate0 is None:
        raise PolicyRolloutError("a stateful act_fn needs pstate0 (leaves with a leading axis of B)")
    obs = jax.eval_shape(lambda k: obs_fn(jax.vmap(env.reset)(k).obs), reset_keys)
    hist = jax.ShapeDtypeStruct((b, n_obs) + obs.shape[1:], obs.dtype)
    chunk = jax.eval_shape(lambda p, q, h, k: query(p, q, h, k)[1], params, pstate0, hist, reset_keys)
    if chunk.shape[:1] != (b,) or len(chunk.shape) != 3 or chunk.shape[2] != a_size:
        raise PolicyRolloutError(f"act_fn must return a chunk [B={b}, H, A={a_size}], got {chunk.shape}")
    if chunk.shape[1] < sl.stop or (horizon is not None and chunk.shape[1] != horizon):
        raise PolicyRolloutError(
            f"act_fn returned chunks of horizon {chunk.shape[1]}; need "
            f"{horizon if horizon is not None else f'>= {sl.stop}'} for n_obs={n_obs}, n_action_steps={n_act}")


def _initial_carry(env, obs_fn: Callable, n_obs: int, n_act: int, reset_keys: jax.Array,
                   pstate0: Any = None) -> dict:
    """The rollout state before step 0: fresh episodes from `reset_keys`, empty queues."""
    b = reset_keys.shape[0]
    state = jax.vmap(env.reset)(reset_keys)
    hist = jnp.repeat(obs_fn(state.obs)[:, None], n_obs, axis=1)
    zf, zi, zb = jnp.zeros(b, jnp.float32), jnp.zeros(b, jnp.int32), jnp.zeros(b, bool)
    return dict(
        state=state, hist=hist, pstate=pstate0, pstate0=pstate0,
        pkeys=jax.vmap(lambda k: jax.random.fold_in(k, POLICY_TAG))(reset_keys),
        queue=jnp.zeros((b, n_act, env.action_size), jnp.float32), pos=jnp.full(b, n_act, jnp.int32),
        n_query=zi, finished=zb, success=zb, truncated=zb, success_step=zi - 1, length=zi, ret=zf,
        n_episodes=zi, n_successes=zi, n_queries=jnp.zeros((), jnp.int32), t=jnp.zeros((), jnp.int32),
    )


def _take_chunks(query: Callable, sl: slice, stateful: bool, params, c: dict, need) -> dict:
    """Queries the policy for the whole batch; the worlds in `need` take the new chunk (and state)."""
    rng = jax.vmap(jax.random.fold_in)(c["pkeys"], c["n_query"])
    pstate, chunk = query(params, c["pstate"], c["hist"], rng)
    exe = chunk[:, sl].astype(jnp.float32)
    out = dict(c, queue=_where(need, exe, c["queue"]), pos=jnp.where(need, 0, c["pos"]),
               n_query=c["n_query"] + need, n_queries=c["n_queries"] + 1)
    if stateful:
        out["pstate"] = _where(need, pstate, c["pstate"])
    return out


def _advance(c: dict, t, state, nxt, done, succ, resets, auto, *, gamma: float, obs_fn: Callable, n_obs: int,
             n_act: int, stateful: bool) -> dict:
    """The rollout state after step `t` from `state` to `nxt`: history, queue position, return and
    first-episode statistics."""
    first_end = done & ~c["finished"]
    disc = jnp.float32(gamma) ** t.astype(jnp.float32)
    new_state = _where(c["finished"] & ~auto, state, nxt)  # a stopped world holds its last state
    fresh = obs_fn(new_state.obs)
    hist = jnp.concatenate([c["hist"][:, 1:], fresh[:, None]], axis=1)
    out = dict(
        c, state=new_state, t=t + 1,
        hist=jnp.where(resets[:, None, None], jnp.repeat(fresh[:, None], n_obs, axis=1), hist),
        pos=jnp.where(resets, n_act, c["pos"] + 1),  # a reset flushes the queue
        ret=c["ret"] + jnp.where(c["finished"], 0.0, disc * nxt.reward),
        finished=c["finished"] | done,
        success=c["success"] | (first_end & succ),
        truncated=c["truncated"] | (first_end & ~succ),
        success_step=jnp.where(first_end & succ, t + 1, c["success_step"]),
        length=jnp.where(c["finished"], c["length"], t + 1),
        n_episodes=c["n_episodes"] + done, n_successes=c["n_successes"] + (done & succ),
    )
    if stateful:
        out["pstate"] = _where(resets, c["pstate0"], c["pstate"])
    return out


def _recorded(record: Sequence[str], kw: int, c: dict, state, nxt, action, done, succ, live) -> dict:
    """The step's fields of `record`, of the first `kw` worlds."""
    rec = {}
    for name in record:
        if name == "obs":
            v = c["hist"][:, -1]
        elif name == "action":
            v = action
        elif name == "qpos":
            v = state.data.qpos
        elif name == "new_chunk":
            v = c["pos"] == 0
        else:
            v = {"reward": nxt.reward, "done": done, "success": succ,
                 "truncation": nxt.info["truncation"]}[name]
            v = jnp.where(live, v, jnp.zeros_like(v))
        rec[name] = v[:kw]
    return rec


def make_policy_rollout(env, act_fn: Callable, *, n_obs: int, n_action_steps: int, max_steps: int,
                        horizon: int | None = None, stateful: bool = False, with_params: bool = False,
                        gamma: float = GAMMA, obs_fn: Callable = low_dim, record: Sequence[str] = (),
                        record_worlds: int | None = None) -> Callable:
    """A jittable `run(reset_keys [B], pstate0=None, auto_reset=False, params=None, carry=None)
    -> (results, trace, carry)`.

    `auto_reset` is traced (a bool or a jnp bool array), so one compilation serves evaluation
    (False) and collection (True) when it is passed as an array.  `with_params=True` passes
    `params` (any pytree, traced) to the policy as its first argument, so new weights (an online
    learner's actor) need no recompilation.  `carry` (the last output of a previous call, or
    `run.init(reset_keys, pstate0)`) continues a rollout where it stopped: worlds, queues, policy
    state, step count and statistics go on, so collection can alternate with updates; the
    results then cover every step since `init`.

    `horizon` (optional) is the chunk length the policy must return, checked at trace time.
    `record` names per-step fields of `RECORDABLE` to return in `trace` as [B', max_steps, ...]
    (B' = `record_worlds` first worlds, default all): "obs" is the policy observation before
    the step's action, "action" the executed raw action, "reward"/"done"/"success"/"truncation"
    the step's outcome, "new_chunk" whether the world took a fresh chunk at that step, "qpos"
    the simulator state before the action (for rendering).
    """
    n_obs, n_act, max_steps = int(n_obs), int(n_action_steps), int(max_steps)
    sl = _executed_slice_checked(n_obs, n_act, max_steps, horizon, record)
    record = tuple(record)

    def query(params, pstate, hist, rng):
        args = ((params,) if with_params else ()) + ((pstate,) if stateful else ()) + (hist, rng)
        out = act_fn(*args)
        return out if stateful else (pstate, out)

    init = functools.partial(_initial_carry, env, obs_fn, n_obs, n_act)

    def run(reset_keys: jax.Array, pstate0: Any = None, auto_reset: Any = False, params: Any = None,
            carry: dict | None = None):
        _check_policy(env, query, obs_fn, stateful=stateful, n_obs=n_obs, n_act=n_act, sl=sl, horizon=horizon,
                      reset_keys=reset_keys, pstate0=pstate0 if carry is None else carry["pstate0"], params=params)
        c0 = init(reset_keys, pstate0) if carry is None else carry
        b = reset_keys.shape[0]
        kw = b if record_worlds is None else min(int(record_worlds), b)
        auto = jnp.asarray(auto_reset, bool)
        take_chunks = functools.partial(_take_chunks, query, sl, stateful, params)
        reset_where = functools.partial(_reset_where, env)

        def body(c, _):
            t = c["t"]
            live = auto | ~c["finished"]  # without auto-reset a world stops after its first episode
            need = (c["pos"] >= n_act) & live
            c = jax.lax.cond(jnp.any(need), take_chunks, lambda c, _: c, c, need)
            pos = jnp.minimum(c["pos"], n_act - 1)
            action = jnp.take_along_axis(c["queue"], pos[:, None, None], axis=1)[:, 0]
            state = c["state"]
            nxt = jax.vmap(env.step)(state, action)
            done, succ = nxt.done & live, nxt.info["success"]
            resets = done & auto
            nxt = jax.lax.cond(jnp.any(resets), reset_where, lambda n, _: n, nxt, resets)
            out = _advance(c, t, state, nxt, done, succ, resets, auto, gamma=gamma, obs_fn=obs_fn, n_obs=n_obs,
                           n_act=n_act, stateful=stateful)
            return out, _recorded(record, kw, c, state, nxt, action, done, succ, live)

        c, trace = jax.lax.scan(body, c0, None, length=max_steps)
        trace = {k: jnp.swapaxes(v, 0, 1) for k, v in trace.items()}
        keys = ("finished", "success", "success_step", "length", "truncated", "ret", "n_episodes", "n_successes",
                "n_queries")
        results = {k: c[k] for k in keys}
        if stateful:
            results["pstate"] = c["pstate"]
        return results, trace, c

    run.init = init
    return run


# ---- summary ------------------------------------------------------------------------------
def default_step_limits(max_steps: int) -> tuple[int, ...]:
    """The paper's 1/3/5-minute criteria scaled so that the last one is the episode limit."""
    return tuple(sorted({max(1, max_steps // 5), max(1, (3 * max_steps) // 5), int(max_steps)}))


def mean_interval(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, lo, hi): Student-t interval of the mean; (mean, mean, mean) for one value."""
    from scipy import stats

    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0:
        raise PolicyRolloutError("mean_interval needs at least one value")
    m = float(v.mean())
    if v.size == 1:
        return m, m, m
    half = float(stats.t.ppf(0.5 + confidence / 2, v.size - 1)) * float(v.std(ddof=1)) / math.sqrt(v.size)
    return m, m - half, m + half


def summarize(results: dict, *, max_steps: int, step_limits: Sequence[int] | None = None,
              n_trials: int = 12, dt: float | None = None) -> dict:
    """Flat metrics of per-world results (as `run` returns them, device or numpy arrays).

    `max_steps` is the episode limit the rollouts ran under; success counts only within it.
    `step_limits` (default `default_step_limits(max_steps)`) give `success@<k>` rates with
    Wilson intervals; `dt` (seconds per control step) adds the time to success in seconds.
    The trial format uses the first `n_trials` worlds (all of them if fewer).
    """
    r = {k: np.asarray(v) for k, v in results.items() if k in ("success", "success_step", "ret", "length")}
    missing = [k for k in ("success", "success_step", "ret") if k not in r]
    if missing:
        raise PolicyRolloutError(f"summarize: results lack {missing} (got {sorted(results)})")
    success = r["success"].astype(bool) & (r["success_step"] >= 1) & (r["success_step"] <= max_steps)
    steps = r["success_step"]
    n = int(success.size)
    if n < 1:
        raise PolicyRolloutError("summarize: no worlds in the results")
    k = int(success.sum())
    lo, hi = wilson_interval(k, n)
    out = {"n_worlds": n, "successes": k, "success_rate": k / n, "success_rate_lo": lo, "success_rate_hi": hi}
    for lim in (default_step_limits(max_steps) if step_limits is None else step_limits):
        lim = int(lim)
        if lim < 1 or lim > max_steps:
            raise PolicyRolloutError(f"summarize: step limit {lim} outside [1, max_steps={max_steps}]")
        kl = int((success & (steps <= lim)).sum())
        lo, hi = wilson_interval(kl, n)
        out.update({f"success@{lim}": kl / n, f"success@{lim}_lo": lo, f"success@{lim}_hi": hi})
    if k:
        s = steps[success].astype(np.float64)
        out.update(steps_to_success_mean=float(s.mean()), steps_to_success_median=float(np.median(s)))
        if dt is not None:
            out.update(seconds_to_success_mean=float(s.mean()) * dt, seconds_to_success_median=float(np.median(s)) * dt)
    else:
        out.update(steps_to_success_mean=float("nan"), steps_to_success_median=float("nan"))
    m, lo, hi = mean_interval(r["ret"])
    out.update(return_mean=m, return_lo=lo, return_hi=hi)
    nt = min(int(n_trials), n)
    kt = int(success[:nt].sum())
    lo, hi = wilson_interval(kt, nt)
    out.update({"trials": nt, "trial_successes": kt, "trial_format": f"{kt}/{nt}",
                "trial_rate_lo": lo, "trial_rate_hi": hi})
    return out


# ---- rendering ----------------------------------------------------------------------------
def _grid_frames(env, qpos: np.ndarray, lengths, frame_idx: np.ndarray, size: int, camera: str) -> np.ndarray:
    """uint8 [k, F, size, size, 3]: k worlds at steps `frame_idx`, each clamped to its last frame."""
    from sarm_jax.envs import render

    k, t = qpos.shape[:2]
    lengths = np.full(k, t) if lengths is None else np.minimum(np.asarray(lengths), t)
    idx = np.minimum(frame_idx[None, :], np.maximum(lengths[:, None] - 1, 0))  # [k, F]
    flat = qpos[np.arange(k)[:, None], idx].reshape(-1, qpos.shape[-1])
    frames = render.render_qpos(env, flat, cameras=(camera,), size=size)[camera]
    return frames.reshape(k, len(frame_idx), size, size, 3)


def _check_qpos(env, qpos) -> np.ndarray:
    qpos = np.asarray(qpos)
    if qpos.ndim != 3 or qpos.shape[-1] != env.mj_model.nq:
        raise PolicyRolloutError(f"qpos must be [worlds, steps, {env.mj_model.nq}], got shape {qpos.shape}")
    return qpos


def write_frame_strip(path, env, qpos, lengths=None, *, n_frames: int = 8, size: int = 96,
                      camera: str = "top") -> np.ndarray:
    """A PNG with one row per world and `n_frames` columns evenly spaced over its episode.

    `qpos` [k, T, nq] is a rollout's recorded "qpos" trace, `lengths` [k] the episodes'
    lengths (frames past the end show the last one).  Returns the image array written.
    """
    from PIL import Image

    from sarm_jax.fileio import atomic_write_bytes

    qpos = _check_qpos(env, qpos)
    k, t = qpos.shape[:2]
    span = t if lengths is None else max(int(np.max(lengths)), 1)
    idx = np.unique(np.linspace(0, span - 1, n_frames).round().astype(int))
    frames = _grid_frames(env, qpos, lengths, idx, size, camera)  # [k, F, s, s, 3]
    image = frames.transpose(0, 2, 1, 3, 4).reshape(k * size, len(idx) * size, 3)
    import io

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())
    return image


def write_video(path, env, qpos, lengths=None, *, size: int = 128, stride: int = 1, camera: str = "top",
                fps: float | None = None) -> int:
    """An MP4 of k rollouts side by side (every `stride`-th step, real time by default).

    Returns the number of frames written.
    """
    from sarm_jax.data.video import VideoWriter

    qpos = _check_qpos(env, qpos)
    k, t = qpos.shape[:2]
    span = t if lengths is None else max(int(np.max(lengths)), 1)
    idx = np.arange(0, span, max(int(stride), 1))
    frames = _grid_frames(env, qpos, lengths, idx, size, camera)  # [k, F, s, s, 3]
    tiled = frames.transpose(1, 2, 0, 3, 4).reshape(len(idx), size, k * size, 3)
    fps = float(1.0 / env.dt / max(int(stride), 1)) if fps is None else float(fps)
    with VideoWriter(path, fps, k * size, size) as w:
        w.write(tiled)
    return len(idx)
