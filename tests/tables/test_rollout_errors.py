"""Rollout errors against the oracle (experiments.tables.rollout_errors): the oracle curves a
rollout set's stored subtasks give, the per-group counts and offsets pooled over seeds, and the
lines that name a bad set or run."""

import numpy as np
import pytest

from sarm_jax.data.annotations import Subtask
from sarm_jax.data.episode import Episode
from sarm_jax.data.rlds import write_dataset
from experiments.tables import rollout_errors
from sarm_jax.reward.evaluators.rollouts import EvaluationError

NAMES, PRIORS = ["reach", "lift"], [0.4, 0.6]
# id: (outcome, operator, failure, frames, accomplished sparse subtasks)
SET = {
    "se": ("SE", "expert", "none", 10, [("reach", 0, 3), ("lift", 4, 9)]),
    "pse": ("PSE", "poor", "hold_outside", 12, [("reach", 0, 3)]),
    "pse1": ("PSE", "average", "hold_outside", 9, [("reach", 0, 2)]),
    "fe0": ("FE", "expert", "push_away", 8, []),
    "fe1": ("FE", "expert", "push_away", 6, []),
}


def _episode(eid, outcome, profile, failure, t, subs, tags=True):
    rng = np.random.default_rng(t)
    return Episode(episode_id=eid, task="lift", fps=30.0, images={"top": np.zeros((t, 4, 4, 3), np.uint8)},
                   joint_state=rng.normal(size=(t, 2)), action=rng.normal(size=(t, 2)),
                   annotations={"sparse": [Subtask(*s) for s in subs]} if subs else {},
                   tags={"outcome": outcome, "operator_profile": profile, "failure": failure} if tags else {})


def _set(tmp_path, tags=True):
    path = tmp_path / "rollouts"
    write_dataset([_episode(k, *v, tags=tags) for k, v in SET.items()], path, name="rollouts", holdout_fraction=0.0)
    return path


def _run(labels, means):
    ids = list(SET)
    return {"rollouts": {"episodes": [f"rollouts/{i}" for i in ids], "labels": labels,
                         "truth": [SET[i][0] for i in ids], "mean_progress": means}}


def test_oracle_curves_keep_what_each_rollout_accomplished(tmp_path):
    g = rollout_errors.rollout_groups(_set(tmp_path), NAMES, PRIORS, "sparse")
    assert sorted(g) == sorted(SET)
    assert g["se"]["group"] == ("SE", "expert", "none") and g["se"]["length"] == 10
    assert g["se"]["oracle"][-1] == pytest.approx(1.0) and g["se"]["oracle"][0] == pytest.approx(0.0)
    assert np.all(np.diff(g["se"]["oracle"]) >= 0)
    pse = g["pse"]["oracle"]  # reach kept: it climbs to P_1 = 0.4 and holds it after frame 3
    assert pse.shape == (12,) and np.allclose(pse[3:], 0.4) and pse[0] == pytest.approx(0.0)
    assert np.all(g["fe0"]["oracle"] == 0) and g["fe1"]["oracle"].shape == (6,)


def test_breakdown_pools_seeds_by_group(tmp_path):
    g = rollout_errors.rollout_groups(_set(tmp_path), NAMES, PRIORS, "sparse")
    om = {k: float(v["oracle"].mean()) for k, v in g.items()}
    runs = {"SARM": {0: _run(["SE", "FE", "PSE", "PSE", "FE"], [0.5, 0.2, 0.4, 0.3, 0.1]),
                     1: _run(["SE", "PSE", "PSE", "FE", "FE"], [0.5, 0.35, 0.4, 0.1, 0.05])},
            "ReWiND": {0: _run(["SE", "PSE", "PSE", "FE", "PSE"], [0.6, 0.4, 0.4, 0.2, 0.45])}}
    out = rollout_errors.breakdown(g, runs, ["SARM", "ReWiND"])
    assert out["n"] == 5 and out["oracle_rho"] == 1.0  # the PSE holds at 0.4 beat the FE zeros
    rows = {(r["outcome"], r["operator_profile"], r["failure"]): r for r in out["rows"]}
    assert list(rows) == [("SE", "expert", "none"), ("PSE", "average", "hold_outside"), ("PSE", "poor", "hold_outside"),
                          ("FE", "expert", "push_away")]
    assert rows["PSE", "average", "hold_outside"]["SARM_wrong"] == 0
    pse, fe = rows["PSE", "poor", "hold_outside"], rows["FE", "expert", "push_away"]
    assert (pse["n"], pse["mean_length"], pse["SARM_wrong"], pse["SARM_scored"], pse["SARM_wrong_as"]) == (1, 12, 1, 2, "FE:1")
    assert pse["SARM_offset_right"] == pytest.approx(0.35 - om["pse"])
    assert pse["SARM_offset_wrong"] == pytest.approx(0.2 - om["pse"])
    assert (fe["n"], fe["mean_length"], fe["SARM_wrong"], fe["SARM_scored"], fe["SARM_wrong_as"]) == (2, 7, 1, 4, "PSE:1")
    assert fe["SARM_offset_wrong"] == pytest.approx(0.3) and fe["SARM_offset_right"] == pytest.approx((0.1 + 0.1 + 0.05) / 3)
    assert (fe["ReWiND_wrong"], fe["ReWiND_scored"], fe["ReWiND_wrong_as"]) == (1, 2, "PSE:1")
    assert np.isnan(rows["SE", "expert", "none"]["ReWiND_offset_wrong"])
    rollout_errors.write(out, ["SARM", "ReWiND"], tmp_path / "t", ["# t"])
    md = (tmp_path / "t.md").read_text()
    assert "oracle rho on the set: 1.000 (5 rollouts)" in md
    assert "| FE | expert | push_away | 2 | 7 | 0.000 ± 0.000 | 0 | 1/4 (PSE:1) | +0.083 / +0.300 |" in md
    assert (tmp_path / "t.csv").read_text().splitlines()[0].startswith("outcome,operator_profile,failure,n,oracle_wrong")


def test_bad_sets_and_runs_are_named(tmp_path):
    with pytest.raises(EvaluationError, match=r"episode \w+ has no tag 'outcome' \(expected a simulated rollout set"):
        rollout_errors.rollout_groups(_set(tmp_path / "a", tags=False), NAMES, PRIORS, "sparse")
    g = rollout_errors.rollout_groups(_set(tmp_path / "b"), NAMES, PRIORS, "sparse")
    with pytest.raises(EvaluationError, match=r"no finished runs of variant 'ReWiND' \(have \['SARM'\]\)"):
        rollout_errors.breakdown(g, {"SARM": {0: _run(["SE"] * 5, [1.0] * 5)}}, ["SARM", "ReWiND"])
    bad = _run(["SE"] * 5, [1.0] * 5)
    bad["rollouts"]["truth"][1] = "FE"
    with pytest.raises(EvaluationError, match=r"SARM seed 0: rollout 'rollouts/pse' is FE there but PSE in the set"):
        rollout_errors.breakdown(g, {"SARM": {0: bad}}, ["SARM"])
    with pytest.raises(EvaluationError, match=r"no checkpoints/ and no eval.checkpoint in config.json"):
        rollout_errors.priors(tmp_path, "sparse")


def test_priors_follow_a_relative_eval_checkpoint_from_the_run(tmp_path):
    import json
    run = tmp_path / "SARM_VB"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"eval": {"checkpoint": "../SARM"}}))
    assert rollout_errors._checkpoint(run) == run / "../SARM" / "checkpoints"
