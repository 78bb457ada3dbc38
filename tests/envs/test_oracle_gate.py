"""The oracle gate of the SE/PSE/FE rollout benchmark, and windows on the tasks' time scale.

A small evaluation set per task (host backend, the configs' own failure mix) must be separable
by a perfect reward model: the simulator's ground-truth progress (`rollouts.oracle_progress`:
each protocol's label targets from the demonstrator's stages, with the priors of the set's
own successful episodes through the label code) classified by the paper's rule gives rho >=
0.9, under the dense and the sparse protocol, on expert rollouts and (cube-lift) on rollouts by
the training mix of operators (pauses, misgrasps, drops, table hits).  Classes come from the
final state, and the default window of each task is full on at least 90% of the evaluation
frames.  Unload runs with 2 cubes here (the demo's variant) to
fit the CPU budget; its episodes are shorter than the default 3-cube ones, so its window
check is the stricter one.
"""

import dataclasses

import jax
import numpy as np
import pytest

from configs import make_sim_dataset, sim_sarm
from sarm_jax.data.annotations import check_trajectory
from sarm_jax.data.labels import build_labels
from sarm_jax.data.sampling import WindowSpec
from sarm_jax.envs import demonstrator as dl
from sarm_jax.envs import make_env, rollouts, scene
from sarm_jax.reward.evaluators.rollouts import class_success, classify_rollouts, rollout_score

pytestmark = pytest.mark.compile_bound

PER_CLASS = 6
# An operator whose every carry slips: the failed attempts of a demonstration.
SLIPPY = dataclasses.replace(dl.PROFILES["expert"], drop=1.0)
N_SLIPPY = 2


def full_window_fraction(lengths, spec: WindowSpec) -> float:
    """Fraction of all frames whose N observation slots all lie inside the episode."""
    lengths = np.asarray(lengths, np.int64)
    return float(np.maximum(lengths - spec.horizon, 0).sum() / lengths.sum())


@pytest.fixture(scope="module", params=["cube_lift", "unload", "cube_lift_mixed"])
def eval_set(request):
    task = request.param.removesuffix("_mixed")
    env = make_env(task, **({"n_cubes": 2} if task == "unload" else {}))
    fails = make_sim_dataset._eval_failures(task, PER_CLASS)
    failures = ["none"] * PER_CLASS + [f for f, n in fails.items() for _ in range(n)]
    profiles = ["expert"] * len(failures)
    if request.param.endswith("_mixed"):  # sim_sarm's mixed_rollouts: the training mix of operators
        cycle = [p for p, f in sim_sarm.MIXED.items() for _ in range(round(5 * f))]  # 2:2:1
        profiles = [cycle[i % len(cycle)] for i in range(len(failures))]
    elif task == "cube_lift":  # one compilation for the gate and the slipping operator
        failures += ["none"] * N_SLIPPY
        profiles += [SLIPPY] * N_SLIPPY
    # the slipping operator never finishes: the horizon bounds its episodes (and the batch)
    horizon = 600 if task == "unload" else 900 if request.param.endswith("_mixed") else 360
    r = rollouts.rollout_host(env, jax.random.key(21), profiles, failures, horizon=horizon)
    return task, env, r, failures[: 3 * PER_CLASS]


def _priors(env, r, n, protocol):
    """alpha_bar of `protocol` over the set's successful episodes, through the label code."""
    stage_map = None if protocol == "dense" else env.sparse_stage_map
    recs = []
    for i in range(n):
        if r.success[i]:
            t = int(r.length[i])
            subs = rollouts.stage_annotations(r.stage[i, :t], env.protocols[protocol], stage_map)
            recs.append({"episode_id": f"e{i}", "task": env.task, "num_frames": t, "annotations": {protocol: subs},
                         "mistakes": rollouts.mistake_segments(r.mistake[i, :t])})
    labels = build_labels(recs, {protocol: env.protocols[protocol]})
    return labels.proportions[protocol]


def test_classes_follow_from_the_final_state(eval_set):
    task, env, r, failures = eval_set
    got = [rollouts.outcome_of(env, r, i) for i in range(len(failures))]
    assert got == [rollouts.INTENDED[f] for f in failures]
    for i, f in enumerate(failures):
        last = r.qpos[i, int(r.length[i]) - 1]
        cube_z = last[env.index.cube_qpos + 2]
        opening = r.joint_state[i, int(r.length[i]) - 1, 6]
        if f == "hold_outside":  # a cube still held up, outside the goal/target area, at the end
            # (unload: after one cube is placed)
            assert cube_z.max() > scene.CUBE_HALF + 0.03 and not r.success[i]
            assert r.n_placed[i] == (1 if task == "unload" else 0)
            assert opening < 2 * scene.CUBE_HALF + 0.004
        if f == "stop_after_one":
            assert r.n_placed[i] == 1 and np.all(cube_z < scene.CUBE_HALF + 0.01)
        if f in ("miss_giveup", "push_away"):  # never lifted; ends open, high above the table
            assert not r.ever_lifted[i] and np.all(cube_z < scene.CUBE_HALF + 0.01)
            assert opening > 0.06
            assert r.stage[i, int(r.length[i]) - 1] == 0  # the state shows no subtask done
        if f != "none":
            assert r.gave_up[i]


@pytest.mark.parametrize("protocol", ["dense", "sparse"])
def test_oracle_progress_passes_the_gate(eval_set, protocol):
    task, env, r, failures = eval_set
    p = _priors(env, r, len(failures), protocol)
    n = len(failures)
    sub = dataclasses.replace(r, **{f.name: getattr(r, f.name)[:n] for f in dataclasses.fields(r)
                                    if getattr(r, f.name) is not None})
    curves = rollouts.oracle_curves(env, sub, p, protocol)
    truth = [rollouts.outcome_of(env, r, i) for i in range(len(failures))]
    labels = classify_rollouts(curves)
    rho = rollout_score(labels, truth)
    assert rho >= 0.9, (task, protocol, class_success(labels, truth))
    # the PSE curves keep progress to the end, the FE ones none
    for c, t in zip(curves, truth):
        if t == "PSE":
            assert 0.05 < c[-1] < 0.8
        if t == "FE":
            assert c[-1] == 0.0
        if t == "SE":
            assert c[-1] == pytest.approx(1.0)


def test_oracle_progress_values():
    names = ("a", "b", "c")
    p = np.array([0.2, 0.3, 0.5])
    stages = np.array([0, 0, 1, 1, 1, 2, 2])
    # finished: exactly the label targets, 0 .. 1
    done = rollouts.oracle_progress(stages, names, p, finished=True)
    np.testing.assert_allclose(done, [0, 0.2, 0.2, 0.35, 0.5, 0.5, 1.0], atol=1e-6)
    # unfinished in stage c: a and b accomplished, the frames of c hold P_2 = 0.5
    part = rollouts.oracle_progress(stages, names, p, finished=False)
    np.testing.assert_allclose(part, [0, 0.2, 0.2, 0.35, 0.5, 0.5, 0.5], atol=1e-6)
    # fell back to the first stage at the end: nothing accomplished
    back = rollouts.oracle_progress(np.array([0, 1, 1, 0, 0]), names, p, finished=False)
    np.testing.assert_array_equal(back, np.zeros(5))
    with pytest.raises(ValueError, match="expected 3 proportions"):
        rollouts.oracle_progress(stages, names, p[:2], finished=True)


def test_slipped_attempts_are_mistake_segments(eval_set):
    task, env, r, failures = eval_set
    if len(r.length) < len(failures) + N_SLIPPY:
        pytest.skip("the slipping operator runs in the cube-lift expert batch")
    for i in range(len(failures), len(failures) + N_SLIPPY):
        t = int(r.length[i])
        st, segs = r.stage[i, :t], rollouts.mistake_segments(r.mistake[i, :t])
        assert segs, "a slip must be labelled"
        for a, b in segs:
            # the attempt had reached the carry; the segment runs until the cube is held and
            # lifted again (the frame after it is in the lift stage), or to the episode's end
            assert st[:a].max() >= dl.CARRY
            assert b == t - 1 or st[b + 1] == dl.LIFT
        ann = rollouts.stage_annotations(st, env.protocols["dense"], finished=bool(r.success[i]))
        assert check_trajectory(ann, env.protocols["dense"], num_frames=t, mistakes=segs).reason in (
            "mistake_segment", "missing_subtask")


def test_default_windows_fit_the_task(eval_set):
    task, _, r, failures = eval_set
    cfg = sim_sarm.get_config("unload" if task == "unload" else None)
    spec = WindowSpec(cfg.window.observation_steps, cfg.window.frame_gap)
    assert full_window_fraction(r.length[: len(failures)], spec) >= 0.9
    # the paper's window (8 frames, gap 30) does not fit these episodes
    assert full_window_fraction(r.length[: len(failures)], WindowSpec(8, 30)) < 0.5
