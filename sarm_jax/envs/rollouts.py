"""Scripted rollouts over a batch of worlds, their annotations and their ground-truth labels.

Two drivers produce the same `Rollouts` record:
* `rollout_mjx`: one jitted `lax.scan` of the vmapped MJX task and demonstrator (GPU path);
* `rollout_host`: MuJoCo's C engine for the physics (`host.HostBatch`) with the same jitted
  demonstrator and task logic (fast path on CPU machines).

Frame t of an episode is the observation before action t; an episode's frames run up to and
including the one whose action ended it (success or truncation), or, for a demonstrator that
gave up (injected failure), `idle_tail` frames after it started hovering.

Annotations come from the demonstrator's per-frame stage (`stage_annotations`): subtask k
starts the frame after the last frame spent in an earlier stage, so retries and regrasps are
attributed to the subtask that was being redone and subtasks tile a successful episode
exactly.  Evaluation labels are ground truth from the simulator (`outcome_class`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax.data.annotations import Subtask
from sarm_jax.data.episode import ENV_STATE_EXTRA
from sarm_jax.envs import demonstrator as demo_lib
from sarm_jax.envs.host import HostBatch

SE, PSE, FE = "SE", "PSE", "FE"


@dataclasses.dataclass
class Rollouts:
    """Per-world arrays [B, H, ...] over the horizon, plus per-world lengths and outcomes."""

    joint_state: np.ndarray  # [B, H, 14]
    action: np.ndarray  # [B, H, 7]
    qpos: np.ndarray  # [B, H, nq] (for rendering)
    stage: np.ndarray  # [B, H] int
    mistake: np.ndarray  # [B, H] bool
    reward: np.ndarray  # [B, H]
    length: np.ndarray  # [B] frames in each episode
    success: np.ndarray  # [B] bool
    ever_lifted: np.ndarray  # [B] bool: a cube was held clearly off the table
    n_placed: np.ndarray  # [B] int: cubes in place at the end (cube-lift: 1 on success)
    gave_up: np.ndarray  # [B] bool: the demonstrator stopped trying (injected failure)
    qvel: np.ndarray | None = None  # [B, H, nv]
    environment_state: np.ndarray | None = None  # [B, H, P]: the env's `privileged` observation

    # Per-frame arrays stored with a dataset episode as its extras (simulator state for
    # low-dimensional policies and replays), each under its field's name: `episode` reads
    # them with getattr, so the field `environment_state` is named as `ENV_STATE_EXTRA`.
    EXTRAS = ("qpos", "qvel", ENV_STATE_EXTRA)

    def episode(self, i: int) -> dict[str, np.ndarray]:
        n = int(self.length[i])
        keys = ("joint_state", "action", *self.EXTRAS, "stage", "mistake", "reward")
        return {k: getattr(self, k)[i, :n] for k in keys if getattr(self, k) is not None}


def world_keys(rng, n: int) -> jax.Array:
    """[n] keys: `rng` itself when it already is n keys, else split from one key."""
    if rng.ndim == 1:
        if rng.shape[0] != n:
            raise ValueError(f"got {rng.shape[0]} keys for {n} episodes")
        return rng
    return jax.random.split(rng, n)


def stack_knobs(env, rng, profiles: Sequence[str], failures: Sequence[str] | None = None) -> demo_lib.Knobs:
    failures = ["none"] * len(profiles) if failures is None else list(failures)
    if len(failures) != len(profiles):
        raise ValueError(f"got {len(profiles)} profiles but {len(failures)} failure modes")
    keys = world_keys(rng, len(profiles))
    knobs = [demo_lib.sample_knobs(k, p, f) for k, p, f in zip(keys, profiles, failures)]
    return jax.tree.map(lambda *x: jnp.stack(x), *knobs)


def _finish(env, rec: dict, horizon: int, idle_tail: int) -> Rollouts:
    done = rec["done"]  # [B, H]
    b = done.shape[0]
    first_done = np.where(done.any(1), done.argmax(1) + 1, horizon)
    failed = rec["failed"]
    first_fail = np.where(failed.any(1), failed.argmax(1), horizon)
    length = np.minimum(first_done, np.minimum(first_fail + idle_tail, horizon))
    idx = np.clip(length - 1, 0, horizon - 1)
    take = lambda k: rec[k][np.arange(b), idx]
    return Rollouts(
        joint_state=rec["joint_state"], action=rec["action"], qpos=rec["qpos"], stage=rec["stage"],
        mistake=rec["mistake"], reward=rec["reward"], length=length.astype(np.int64),
        success=take("success").astype(bool), ever_lifted=take("ever_lifted").astype(bool),
        n_placed=take("n_placed").astype(np.int64), gave_up=failed.any(1) & (first_fail < length),
        qvel=rec["qvel"], environment_state=rec["environment_state"],
    )


def _step_record(state, action, stage, mistake, nxt, ds):
    # Frame t is the state before action t: its simulator state and observation, both backends
    # (the host backend keeps `data` as a {qpos, qvel} dict, MJX as an mjx.Data).
    host = isinstance(state.data, dict)
    return {
        "joint_state": state.obs["joint_state"], "action": action,
        "qpos": state.data["qpos"] if host else state.data.qpos,
        "qvel": state.data["qvel"] if host else state.data.qvel,
        "environment_state": state.obs["privileged"],
        "stage": stage, "mistake": mistake, "reward": nxt.reward, "done": nxt.done,
        "success": nxt.info["success"], "ever_lifted": nxt.info["ever_lifted"],
        "n_placed": nxt.info.get("n_placed", nxt.info["success"].astype(jnp.int32)),
        "failed": ds.failed,
    }


def _split3(keys):
    k = jax.vmap(lambda x: jax.random.split(x, 3))(keys)
    return k[:, 0], k[:, 1], k[:, 2]


@functools.lru_cache(maxsize=8)
def _demo_fns(env):
    """Jitted, vmapped demonstrator `init` and `act` for `env`, built once per env so repeated
    rollouts of the same batch size reuse the compilations."""
    demo = demo_lib.Demonstrator(env)
    return jax.jit(jax.vmap(demo.init)), jax.jit(jax.vmap(demo.act))


def rollout_host(env, rng, profiles: Sequence[str], failures=None, horizon: int | None = None,
                 idle_tail: int = 45, nthread: int = 2) -> Rollouts:
    """Runs len(profiles) scripted episodes in parallel on the host backend.

    `rng` is one key, or one key per episode: then episode i depends on keys[i] alone, so a
    resumed generator reproduces an episode whatever batch it lands in.
    """
    horizon = int(env.config.max_steps if horizon is None else horizon)
    b = len(profiles)
    k_env, k_knob, k_demo = _split3(world_keys(rng, b))
    hb = HostBatch(env, b, nthread=nthread)
    init, act = _demo_fns(env)
    state = hb.reset_worlds(k_env)
    knobs = stack_knobs(env, k_knob, profiles, failures)
    ds = init(k_demo, state.obs, knobs)
    recs = []
    ended = np.zeros(b, bool)
    idle = np.zeros(b, np.int64)
    for _ in range(horizon):
        ds, action, stage, mistake = act(ds, state.obs)
        nxt = hb.step(state, action)
        rec = jax.device_get(_step_record(state, action, stage, mistake, nxt, ds))
        recs.append(rec)
        ended |= rec["done"]
        idle += rec["failed"]
        state = nxt
        if np.all(ended | (idle >= idle_tail)):
            break
    stacked = {k: np.stack([r[k] for r in recs], axis=1) for k in recs[0]}
    # Pad to the horizon so the arrays have the documented shape.
    n = stacked["done"].shape[1]
    if n < horizon:
        stacked = {k: np.concatenate([v, np.repeat(v[:, -1:], horizon - n, axis=1)], axis=1) for k, v in stacked.items()}
    return _finish(env, stacked, horizon, idle_tail)


def make_rollout_mjx(env, horizon: int):
    """A jittable `fn(rng, knobs) -> record dict [B, H, ...]` over the MJX task (B from knobs)."""
    demo = demo_lib.Demonstrator(env)

    def one(rng, knobs):
        k_env, _, k_demo = jax.random.split(rng, 3)
        state = env.reset(k_env)
        ds = demo.init(k_demo, state.obs, knobs)

        def body(carry, _):
            state, ds = carry
            ds, action, stage, mistake = demo.act(ds, state.obs)
            nxt = env.step(state, action)
            rec = _step_record(state, action, stage, mistake, nxt, ds)
            return (nxt, ds), rec

        _, rec = jax.lax.scan(body, (state, ds), None, length=horizon)
        return rec

    return jax.vmap(one)


def rollout_mjx(env, rng, profiles: Sequence[str], failures=None, horizon: int | None = None,
                idle_tail: int = 45, fn=None) -> Rollouts:
    """The MJX twin of `rollout_host` (same keys give the same episode set-up and knobs)."""
    horizon = int(env.config.max_steps if horizon is None else horizon)
    keys = world_keys(rng, len(profiles))
    _, k_knob, _ = _split3(keys)
    knobs = stack_knobs(env, k_knob, profiles, failures)
    fn = jax.jit(make_rollout_mjx(env, horizon)) if fn is None else fn
    rec = jax.device_get(fn(keys, knobs))
    return _finish(env, rec, horizon, idle_tail)


# ---- labels ------------------------------------------------------------------------------
def stage_annotations(stages: np.ndarray, names: Sequence[str], stage_map: Sequence[int] | None = None,
                      finished: bool = True) -> list[Subtask]:
    """Subtasks from a per-frame stage sequence (which may fall back on retries).

    `stage_map[s]` maps a demonstrator stage to the protocol's subtask index (identity for the
    dense protocol).  Subtask k spans from the frame after the last frame whose subtask index
    is below k to the frame before subtask k+1 starts.  Only subtasks up to the one reached at
    the end are emitted, and for an episode that did not complete the task (`finished=False`)
    the last, unaccomplished one is left out too: its annotation is then incomplete and the
    label pipeline discards it (a failed attempt must not be labelled as reaching progress 1).
    """
    stages = np.asarray(stages, np.int64)
    if stages.ndim != 1 or len(stages) == 0:
        raise ValueError(f"stages must be a non-empty 1-D sequence, got shape {stages.shape}")
    mapped = stages if stage_map is None else np.asarray(stage_map, np.int64)[stages]
    if mapped.max() >= len(names) or mapped.min() < 0:
        raise ValueError(f"stage index out of range for {len(names)} subtask names")
    final = int(mapped[-1])
    starts = [0]
    for k in range(1, final + 1):
        below = np.nonzero(mapped < k)[0]
        starts.append(int(below[-1]) + 1 if len(below) else 0)
    ends = [s - 1 for s in starts[1:]] + [len(mapped) - 1]
    subs = [Subtask(names[k], starts[k], ends[k]) for k in range(final + 1)]
    return subs if finished else subs[:-1]


def mistake_segments(flags: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) runs of True."""
    flags = np.asarray(flags, bool)
    out, start = [], None
    for t, f in enumerate(flags):
        if f and start is None:
            start = t
        if not f and start is not None:
            out.append((start, t - 1))
            start = None
    if start is not None:
        out.append((start, len(flags) - 1))
    return out


def outcome_class(success: bool, lifted: bool, n_placed: int) -> str:
    """Simulator ground truth from the state at the episode's end: SE the task is done; PSE
    progress still in view (`lifted`: a cube held off the table in the last frame, or
    `n_placed` > 0 cubes in place); FE none.  `outcome_of` reads both off a rollout."""
    if success:
        return SE
    if lifted or n_placed > 0:
        return PSE
    return FE


# Which injected failure yields which class (used for the evaluation sets).
INTENDED = {"none": SE, "hold_outside": PSE, "stop_after_one": PSE, "miss_giveup": FE, "push_away": FE}


# ---- ground truth read off the simulator state -------------------------------------------
LIFT_CLEARANCE = 0.03  # a held cube's centre this far above its resting height counts as lifted


@functools.lru_cache(maxsize=8)
def _observe_fn(env):
    return jax.jit(lambda qpos: env.observe(qpos, jnp.zeros(env.mj_model.nv, jnp.float32)))


def lifted_at_end(env, r: Rollouts, i: int) -> bool:
    """Whether episode i's last frame shows a cube held clearly off the table (the env's own
    `ever_lifted` test, applied to that frame alone)."""
    from sarm_jax.envs import scene

    q = jnp.asarray(r.qpos[i, int(r.length[i]) - 1], jnp.float32)
    obs = _observe_fn(env)(q)
    up = np.asarray(obs["cube_pos"])[:, 2] > scene.CUBE_HALF + LIFT_CLEARANCE
    return bool(np.any(up & np.asarray(obs["grasped"])))


def outcome_of(env, r: Rollouts, i: int) -> str:
    """Episode i's SE / PSE / FE class from its final state (`outcome_class`)."""
    return outcome_class(bool(r.success[i]), lifted_at_end(env, r, i), int(r.n_placed[i]))


def oracle_progress(stages: np.ndarray, names: Sequence[str], proportions, finished: bool,
                    stage_map: Sequence[int] | None = None) -> np.ndarray:
    """Ground-truth progress [T] of a scripted episode from the demonstrator's per-frame stage.

    A finished episode gets exactly its label targets: Eq. 2 over `stage_annotations` with the
    protocol's priors `proportions` (alpha_bar, summing to 1).  An unfinished one keeps the
    subtasks accomplished and not undone by its end (`stage_annotations(..., finished=False)`):
    they interpolate as in a demonstration, and every later frame holds their cumulative prior
    P_n, where the work stopped; with none left the curve is 0.  A perfect reward model's
    curve, so the classes it yields are what an oracle can reach.
    """
    stages = np.asarray(stages)
    return annotated_oracle(stage_annotations(stages, names, stage_map, finished=finished), names, proportions,
                            len(stages))


def annotated_oracle(subtasks: Sequence[Subtask], names: Sequence[str], proportions, num_frames: int) -> np.ndarray:
    """`oracle_progress` from the accomplished subtasks themselves (as a rollout dataset stores
    them, `stage_annotations(..., finished=success)`): Eq. 2 over the prefix with its priors
    renormalised, scaled back by P_n, so that subtask k reads P_{k-1} + alpha_bar_k tau and every
    frame after the prefix exactly P_n; 0 throughout when none was accomplished."""
    from sarm_jax.data.annotations import frame_targets

    p = np.asarray(proportions, np.float64)
    if p.shape != (len(names),):
        raise ValueError(f"oracle_progress: expected {len(names)} proportions, got shape {p.shape}")
    n = len(subtasks)
    if n == 0:
        return np.zeros(num_frames, np.float32)
    reached = float(p[:n].sum())
    if reached <= 0:
        raise ValueError("oracle_progress: the accomplished subtasks have zero prior mass")
    y = frame_targets(subtasks, p[:n] / reached, num_frames, tuple(names[:n])).progress
    return (reached * y.astype(np.float64)).astype(np.float32)


def oracle_curves(env, r: Rollouts, proportions, protocol: str = "dense") -> list[np.ndarray]:
    """`oracle_progress` of every episode of `r` under one of the env's protocols."""
    stage_map = None if protocol == "dense" else env.sparse_stage_map
    names = env.protocols[protocol]
    return [oracle_progress(r.stage[i, : int(r.length[i])], names, proportions, bool(r.success[i]), stage_map)
            for i in range(len(r.length))]
