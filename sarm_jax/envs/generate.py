"""The simulated-dataset generator: scripted episodes -> rendered `Episode`s -> RLDS datasets.

`generate(config, workdir)` (the job of `configs/make_sim_dataset.py`) writes one dataset per
entry of `config.sets` under `workdir/<set name>`.  A set fixes the task, how many episodes,
the operator-profile mix, the injected failures (evaluation rollouts), which protocols get
annotations and for how many episodes.  Episode i of a set is a pure function of
(config.seed, set name, i): physics run on the host backend (MuJoCo C engine, jitted JAX
demonstrator and task logic, on the CPU backend), frames are rendered on the CPU in
`config.render_processes` processes (0: one per core; `config.sim_threads` likewise) while
the next batch is simulated, and the dataset writer (`sarm_jax.data.rlds.DatasetWriter`)
stages every episode, so an interrupted run resumes where it stopped (`resume=True`) and a
finished set is skipped.

Tags on every episode: source=sim, task, operator_profile, failure (injected mode),
outcome (SE / PSE / FE from simulator ground truth), success, seed.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402

from sarm_jax.data.episode import Episode  # noqa: E402
from sarm_jax.envs import make_env, render, rollouts  # noqa: E402


class GeneratorError(ValueError):
    """A dataset-generation config is inconsistent; the message names the set and field."""


def _set_seed(seed: int, name: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}/{name}".encode()).digest()[:4], "little")


@functools.lru_cache(maxsize=4)
def _shared_env(task: str, overrides: tuple):
    return make_env(task, **dict(overrides))


def _task_env(spec):
    """The set's env, one object per (task, overrides): the sets of a run share it, and with it
    the rollouts' compiled functions (compiling them costs more than simulating a small set)."""
    overrides = tuple(sorted(dict(spec.env).items()))
    try:
        return _shared_env(spec.task, overrides)
    except TypeError:  # an unhashable override value (a list): build the env unshared
        return make_env(spec.task, **dict(overrides))


def episode_plan(spec) -> list[tuple[str, str]]:
    """(profile, failure) per episode of a set, deterministic and interleaved.

    Profiles are given as fractions (`spec.profiles`, e.g. {"expert": 0.4, ...}) and failures as
    counts per mode (`spec.failures`); the rest of the episodes carry no injected failure.
    """
    n = int(spec.episodes)
    failures = dict(spec.failures)
    for mode in failures:
        if mode not in rollouts.INTENDED:
            raise GeneratorError(f"set {spec.name!r}: unknown failure mode {mode!r}; expected one of {sorted(rollouts.INTENDED)}")
    n_fail = sum(int(v) for v in failures.values())
    if n_fail > n:
        raise GeneratorError(f"set {spec.name!r}: {n_fail} injected failures but only {n} episodes")
    profiles = dict(spec.profiles)
    total = sum(profiles.values())
    if total <= 0:
        raise GeneratorError(f"set {spec.name!r}: profile fractions must sum to a positive number")
    # Largest-remainder apportionment, then a fixed interleaving so any prefix is mixed.
    raw = {p: n * f / total for p, f in profiles.items()}
    counts = {p: int(np.floor(v)) for p, v in raw.items()}
    for p in sorted(raw, key=lambda p: raw[p] - counts[p], reverse=True)[: n - sum(counts.values())]:
        counts[p] += 1
    order = sorted(((k + 0.5) / counts[p], p) for p in counts for k in range(counts[p]))
    profs = [p for _, p in order]
    fails = ["none"] * n
    i = 0
    for mode, count in failures.items():
        for _ in range(int(count)):
            fails[i] = mode
            i += 1
    return list(zip(profs, fails))


def _episode(env, spec, i: int, ep: dict, images: dict, profile: str, failure: str, outcome: str,
             success: bool, seed: int) -> Episode:
    protos = {}
    annotated = i < int(spec.annotate)
    names = env.protocols
    stage_maps = {"dense": None, "sparse": env.sparse_stage_map}
    if annotated:
        for p in spec.protocols:
            protos[p] = rollouts.stage_annotations(ep["stage"], names[p], stage_maps[p], finished=success)
    return Episode(
        episode_id=f"{spec.name}_{i:05d}",
        task=env.task,
        fps=30.0,
        images=images,
        joint_state=ep["joint_state"],
        action=ep["action"],
        annotations=protos,
        mistakes=rollouts.mistake_segments(ep["mistake"]),
        tags={"source": "sim", "task": spec.task, "operator_profile": profile, "failure": failure,
              "outcome": outcome, "success": str(bool(success)).lower(), "seed": str(seed)},
        # Simulator state per frame, for low-dimensional policies trained on the same dataset.
        extras={k: ep[k] for k in rollouts.Rollouts.EXTRAS if k in ep},
    )


def generate_set(config, spec, root: pathlib.Path, progress=None) -> dict[str, float]:
    """Writes the set `spec` to root/<name> unless it is there; one process at a time (others
    wait for it, then skip the finished set).  An optional `spec.horizon` cuts episodes short of
    the env's episode limit."""
    from sarm_jax.data import store_lock

    with store_lock.exclusive(root / spec.name, "the dataset"):
        return _generate_set(config, spec, root, progress)


def _generate_set(config, spec, root: pathlib.Path, progress) -> dict[str, float]:
    from sarm_jax.data.rlds import DatasetWriter, is_complete

    directory = root / spec.name
    if is_complete(directory):
        return {f"{spec.name}/skipped": 1.0}
    env = _task_env(spec)
    unknown = [p for p in spec.protocols if p not in env.protocols]
    if unknown:
        raise GeneratorError(f"set {spec.name!r}: unknown protocols {unknown}; expected some of {sorted(env.protocols)}")
    plan = episode_plan(spec)
    seed = _set_seed(config.seed, spec.name)
    cpu = jax.local_devices(backend="cpu")[0]
    with jax.default_device(cpu):
        keys = jax.random.split(jax.random.key(seed), len(plan))
    protocols = {p: list(env.protocols[p]) for p in spec.protocols} if int(spec.annotate) > 0 else None
    counts = {"SE": 0, "PSE": 0, "FE": 0}
    frames = 0
    t_sim = t_render = 0.0
    cores = os.cpu_count() or 1
    with DatasetWriter(directory, name=spec.name, protocols=protocols, resume=True,
                       image_format=config.image_format) as writer, \
            render.RenderPool(env, tuple(config.cameras), int(config.resolution),
                              int(config.render_processes) or cores) as pool:
        todo = [i for i in range(len(plan)) if f"{spec.name}_{i:05d}" not in writer]
        if progress is not None:
            progress.update(len(plan) - len(todo))  # staged by an earlier, interrupted run

        def write(idx, r, eps, frames_of):
            nonlocal frames, t_render
            t0 = time.perf_counter()
            imgs = frames_of()
            t_render += time.perf_counter() - t0
            offset = 0
            for j, i in enumerate(idx):
                n = len(eps[j]["stage"])
                images = {c: imgs[c][offset : offset + n] for c in config.cameras}
                offset += n
                outcome = rollouts.outcome_of(env, r, j)
                counts[outcome] += 1
                frames += n
                writer.add(_episode(env, spec, i, eps[j], images, plan[i][0], plan[i][1], outcome,
                                    bool(r.success[j]), seed))
                if progress is not None:
                    progress.update(1)

        # Each batch renders in the pool's processes while the next one is simulated; the
        # scripted physics and demonstrator run on the CPU backend whatever the default device
        # (small per-step computations; on a GPU each step would wait on dispatches), so an
        # episode is the same on every machine.
        pending = None
        for start in range(0, len(todo), int(config.batch_size)):
            idx = todo[start : start + int(config.batch_size)]
            t0 = time.perf_counter()
            with jax.default_device(cpu):
                r = rollouts.rollout_host(env, keys[np.array(idx)], [plan[i][0] for i in idx],
                                          [plan[i][1] for i in idx], horizon=spec.get("horizon"),
                                          nthread=int(config.sim_threads) or cores)
            eps = [r.episode(j) for j in range(len(idx))]
            t_sim += time.perf_counter() - t0
            job = pool.submit(np.concatenate([e["qpos"] for e in eps]))
            if pending is not None:
                write(*pending)
            pending = (idx, r, eps, job)
        if pending is not None:
            write(*pending)
    out = {f"{spec.name}/episodes_written": float(len(todo)), f"{spec.name}/frames": float(frames),
           f"{spec.name}/sim_s": t_sim, f"{spec.name}/render_s": t_render}
    out.update({f"{spec.name}/{k}": float(v) for k, v in counts.items()})
    return out
