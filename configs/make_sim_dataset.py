"""Simulated datasets for every table: demonstrations, mixed-quality sets and SE/PSE/FE rollouts.

    python launch.py --config=configs/make_sim_dataset.py:cube_lift --workdir=/tmp/sim
    python launch.py --config=configs/make_sim_dataset.py:unload --workdir=/tmp/sim
    python launch.py --config=configs/make_sim_dataset.py:cube_lift,smoke --workdir=/tmp/x

Produces one RLDS/TFDS dataset directory per set under the workdir (sarm_jax.data.rlds format,
opened with `EpisodeDataset.open`), resumable (rerun the same command after an interruption):
* cube_lift: `lift_rl_demos` (300 expert demonstrations, the first 100 annotated under both
  protocols: the paper's RA-QL data), `lift_sparse` (500 mixed-quality, sparse annotations),
  `lift_dense` (200 other mixed-quality episodes, dense annotations), `lift_eval` (12 SE, 12 PSE,
  12 FE rollouts labelled by simulator ground truth);
* unload: `unload_sparse` (500), `unload_dense` (200), `unload_eval` (12/12/12);
* `large_eval` adds a `<task>_eval_large` set of 100 rollouts per class;
* `smoke`: a handful of episodes at 32x32 for tests.
Frames: top and wrist camera at `resolution` (default 128: rendering dominates the run time;
use resolution=224 for CLIP-sized frames), 30 fps.  Metrics returned: per-set episode, frame
and SE/PSE/FE counts and the time spent simulating and rendering.
"""

from __future__ import annotations

import ml_collections

from sarm_jax.configlib import ConfigError, parse_arg

MIXED = {"expert": 0.4, "average": 0.4, "poor": 0.2}


def _set(name, task, episodes, profiles, protocols, annotate=None, failures=None, env=None):
    return ml_collections.ConfigDict(dict(
        name=name, task=task, episodes=episodes, profiles=dict(profiles), protocols=tuple(protocols),
        annotate=episodes if annotate is None else annotate, failures=dict(failures or {}), env=dict(env or {}),
    ))


def _eval_failures(task: str, per_class: int) -> dict:
    half = per_class // 2
    pse = {"drop_giveup": per_class} if task == "cube_lift" else {"stop_after_one": half, "drop_giveup": per_class - half}
    return {**pse, "miss_giveup": half, "push_away": per_class - half}


def get_config(arg=None):
    a = parse_arg(arg, cube_lift=False, unload=False, smoke=False, large_eval=False, resolution=128, seed=0)
    if a.cube_lift and a.unload:
        raise ConfigError("choose one task variant: cube_lift or unload")
    task = "unload" if a.unload else "cube_lift"
    short = "lift" if task == "cube_lift" else "unload"
    both = ("sparse", "dense")
    if a.smoke:
        env = {"n_cubes": 2} if task == "unload" else {}
        sets = [
            _set(f"{short}_smoke_demos", task, 3, {"expert": 2, "average": 1}, both, env=env),
            _set(f"{short}_smoke_eval", task, 3, {"expert": 1}, both,
                 failures={"drop_giveup": 1, "miss_giveup": 1}, env=env),
        ]
    else:
        sets = []
        if task == "cube_lift":
            sets.append(_set("lift_rl_demos", task, 300, {"expert": 1}, both, annotate=100))
        sets += [
            _set(f"{short}_sparse", task, 500, MIXED, ("sparse",)),
            _set(f"{short}_dense", task, 200, MIXED, ("dense",)),
            _set(f"{short}_eval", task, 36, {"expert": 1}, both, failures=_eval_failures(task, 12)),
        ]
        if a.large_eval:
            sets.append(_set(f"{short}_eval_large", task, 300, {"expert": 1}, both, failures=_eval_failures(task, 100)))
    return ml_collections.ConfigDict(dict(
        job="sarm_jax.jobs.make_sim_dataset:run",
        task=task,
        seed=a.seed,
        resolution=32 if a.smoke else a.resolution,
        cameras=("top", "left_wrist"),
        image_format="raw",
        batch_size=64,  # episodes simulated together (host backend, vectorised demonstrator)
        sim_threads=2,
        render_processes=1 if a.smoke else 2,
        sets=tuple(sets),
    ))
