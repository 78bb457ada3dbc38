"""Simulated datasets for every table: demonstrations, mixed-quality sets and SE/PSE/FE rollouts.

    python launch.py --config=configs/make_sim_dataset.py:cube_lift --workdir=/tmp/sim
    python launch.py --config=configs/make_sim_dataset.py:unload --workdir=/tmp/sim
    python launch.py --config=configs/make_sim_dataset.py:cube_lift,smoke --workdir=/tmp/x
    python launch.py --config=configs/make_sim_dataset.py:rabc --workdir=/tmp/sim
    python launch.py --config=configs/make_sim_dataset.py:rabc,unload --workdir=/tmp/sim

Produces one RLDS/TFDS dataset directory per set under the workdir (sarm_jax.data.rlds format,
opened with `EpisodeDataset.open`), resumable (rerun the same command after an interruption):
* cube_lift: `lift_rl_demos` (300 expert demonstrations, the first 100 annotated under both
  protocols: the paper's RA-QL data), `lift_sparse` (500 mixed-quality, sparse annotations),
  `lift_dense` (200 other mixed-quality episodes, dense annotations), `lift_eval` (100 SE, 100 PSE,
  100 FE rollouts labelled by simulator ground truth);
* unload: `unload_sparse` (500), `unload_dense` (200), `unload_eval` (100/100/100);
* `large_eval` adds a `<task>_eval_large` set of 300 rollouts per class;
* `smoke`: a handful of episodes at 32x32 for tests.
* `rabc` (RA-BC, paper Table 3 analogue): one all-data set per task, mixed so that duration alone
  does not separate good from bad data (`RABC_MIX`: 10% expert, 15% hesitant, 15% careless, 30%
  average, 30% poor; sarm_jax.envs.demonstrator.PROFILES), annotated under both protocols:
  `lift_rabc` (1,000 episodes); with `unload`, `unload2_rabc` and `unload3_rabc` (600 each, the
  cube count set by the set's env override `n_cubes`).  Its duration-filtered subset (the
  paper's D_2min analogue: the fastest 10% of the successful episodes) is a selection of the
  same episodes, not another dataset: `PolicyDataset.open(<workdir>/<set>,
  subset=<set>.filtered_subset)` (sarm_jax.policy.data), chosen from the index's lengths and
  success tags.  `rabc,smoke`: the same sets with a handful of episodes at 32x32.
Frames: top and wrist camera at `resolution` (default 128: rendering dominates the run time;
use resolution=224 for CLIP-sized frames), 30 fps.  Every episode also stores the simulator state
per frame as extras (`qpos`, `qvel`, and the env's `privileged` observation as
`environment_state`), what low-dimensional policies train from.  Metrics returned: per-set episode, frame
and SE/PSE/FE counts and the time spent simulating and rendering.
"""

from __future__ import annotations

import ml_collections

from sarm_jax.configlib import ConfigError, parse_arg

MIXED = {"expert": 0.4, "average": 0.4, "poor": 0.2}
RABC_MIX = {"expert": 0.10, "hesitant": 0.15, "careless": 0.15, "average": 0.30, "poor": 0.30}
RABC_FILTER = "fastest_successful:0.1"  # sarm_jax.policy.data: the duration-filtered subset


def _rabc_sets(task: str, smoke: bool) -> list:
    """The all-data sets of the RA-BC experiment: per task (cube count) one set."""
    both = ("sparse", "dense")
    if task == "cube_lift":
        specs = [("lift_rabc", 10 if smoke else 1000, {})]
    else:
        specs = [(f"unload{n}_rabc", 5 if smoke else 600, {"n_cubes": n}) for n in (2, 3)]
    sets = []
    for name, n, env in specs:
        spec = _set(f"{name}_smoke" if smoke else name, task, n, RABC_MIX, both, env=env)
        spec.filtered_subset = RABC_FILTER
        sets.append(spec)
    return sets


def _set(name, task, episodes, profiles, protocols, annotate=None, failures=None, env=None):
    return ml_collections.ConfigDict(dict(
        name=name, task=task, episodes=episodes, profiles=dict(profiles), protocols=tuple(protocols),
        annotate=episodes if annotate is None else annotate, failures=dict(failures or {}), env=dict(env or {}),
    ))


def _eval_failures(task: str, per_class: int) -> dict:
    """per_class PSE and per_class FE rollouts, each ending in a state that shows its class
    (sarm_jax.envs.demonstrator): PSE a cube held up outside the goal, or cubes placed; FE never
    grasped.  The remaining per_class episodes of a set carry no failure (SE)."""
    half = per_class // 2
    pse = {"hold_outside": per_class} if task == "cube_lift" else {"stop_after_one": per_class - half, "hold_outside": half}
    return {**pse, "miss_giveup": half, "push_away": per_class - half}


def get_config(arg=None):
    a = parse_arg(arg, cube_lift=False, unload=False, smoke=False, large_eval=False, rabc=False, resolution=128, seed=0)
    if a.cube_lift and a.unload:
        raise ConfigError("choose one task variant: cube_lift or unload")
    task = "unload" if a.unload else "cube_lift"
    short = "lift" if task == "cube_lift" else "unload"
    both = ("sparse", "dense")
    if a.rabc:
        sets = _rabc_sets(task, a.smoke)
    elif a.smoke:
        env = {"n_cubes": 2} if task == "unload" else {}
        sets = [
            _set(f"{short}_smoke_demos", task, 3, {"expert": 2, "average": 1}, both, env=env),
            _set(f"{short}_smoke_eval", task, 3, {"expert": 1}, both,
                 failures={"hold_outside": 1, "miss_giveup": 1}, env=env),
        ]
    else:
        sets = []
        if task == "cube_lift":
            sets.append(_set("lift_rl_demos", task, 300, {"expert": 1}, both, annotate=100))
        sets += [
            _set(f"{short}_sparse", task, 500, MIXED, ("sparse",)),
            _set(f"{short}_dense", task, 200, MIXED, ("dense",)),
            _set(f"{short}_eval", task, 300, {"expert": 1}, both, failures=_eval_failures(task, 100)),
        ]
        if a.large_eval:
            sets.append(_set(f"{short}_eval_large", task, 900, {"expert": 1}, both, failures=_eval_failures(task, 300)))
    return ml_collections.ConfigDict(dict(
        job="sarm_jax.jobs.make_sim_dataset:run",
        task=task,
        seed=a.seed,
        resolution=32 if a.smoke else a.resolution,
        cameras=("top", "left_wrist"),
        image_format="raw",
        batch_size=64,  # episodes simulated together (host backend, vectorised demonstrator)
        sim_threads=0,  # 0: one per core
        render_processes=1 if a.smoke else 0,
        sets=tuple(sets),
    ))
