"""Table 1 over seeds (experiments.tables.reward_table) from hand-written evaluation files:
means, Student-t intervals, pooled counts, seed-paired differences and McNemar per seed."""

import csv
import json

import numpy as np
import pytest

from experiments.tables import reward_table

EPISODES = [f"r{i}" for i in range(6)]


def _write(workdir, name, mse, rho, correct, seed=None, per_episode=(0.01, 0.03), labels=None):
    d = workdir / name
    d.mkdir(parents=True)
    holdout = {"demo_mse": mse, "demo_mse_lo": mse - 0.001, "demo_mse_hi": mse + 0.001, "linear_demo_mse": 0.03,
               "const_demo_mse": 0.09, "episodes": ["h0", "h1"], "per_episode_mse": list(per_episode),
               "mode": "sparse"}
    rollouts = {"rho": rho, "rho_lo": rho - 0.1, "rho_hi": rho + 0.1, "episodes": EPISODES, "correct": correct,
                "SE_correct": sum(correct[:2]), "SE_total": 2, "PSE_correct": sum(correct[2:4]), "PSE_total": 2,
                "FE_correct": sum(correct[4:]), "FE_total": 2}
    if labels is not None:
        rollouts.update(labels=labels, truth=["SE", "SE", "PSE", "PSE", "FE", "FE"])
    (d / "holdout_eval.json").write_text(json.dumps(holdout))
    (d / "rollout_eval.json").write_text(json.dumps(rollouts))
    if seed is not None:
        (d / "config.json").write_text(json.dumps({"seed": seed}))


def test_table_over_seeds_pairs_each_seed_with_sarm(tmp_path):
    ok = [True] * 6
    _write(tmp_path, "SARM_seed0", 0.010, 0.9, ok)
    _write(tmp_path, "SARM_seed1", 0.012, 0.8, ok)
    _write(tmp_path, "SARM_seed2", 0.014, 1.0, ok)
    _write(tmp_path, "ReWiND_seed0", 0.02, 0.5, [True, True, False, False, True, True])
    _write(tmp_path, "ReWiND_seed1", 0.02, 0.4, [True, True, False, False, False, True])
    _write(tmp_path, "ReWiND_seed2", 0.02, 0.6, [True, True, False, True, True, True])
    (tmp_path / "Dense_seed0").mkdir()  # unfinished: no evaluation files, left out
    rows = reward_table.table(reward_table.collect(tmp_path))
    assert [r["variant"] for r in rows] == ["SARM", "ReWiND"]
    sarm, rewind = rows
    assert sarm["seeds"] == 3 and sarm["seed_list"] == "0 1 2" and sarm["interval"] == "t over seeds"
    assert sarm["demo_mse"] == pytest.approx(0.012)
    half = 4.302653 * 0.002 / np.sqrt(3)  # t_{0.975, 2} s / sqrt(n), s = 0.002
    assert sarm["demo_mse_hi"] - 0.012 == pytest.approx(half, rel=1e-5)
    assert sarm["rho"] == pytest.approx(0.9) and sarm["SE"] == "6/6" and sarm["rollouts_per_class"] == "2/2/2"
    assert sarm["demo_mse_per_episode"] == pytest.approx(0.02) and "mcnemar_vs_SARM" not in sarm
    assert rewind["PSE"] == "1/6" and rewind["FE"] == "5/6"
    assert rewind["rho_SARM_minus"] == pytest.approx(0.4)  # differences 0.4, 0.4, 0.4: no spread
    assert rewind["rho_SARM_minus_lo"] == pytest.approx(0.4) and rewind["rho_SARM_minus_hi"] == pytest.approx(0.4)
    assert rewind["mcnemar_vs_SARM"].split("; ")[1] == "b=3 c=0 p=0.25"
    reward_table.write(rows, tmp_path / "out" / "table1", ["# Table 1"])
    md = (tmp_path / "out" / "table1.md").read_text().splitlines()
    assert md[0] == "# Table 1" and md[2].startswith("| variant | seeds | Demo MSE [95%]")
    assert "| ReWiND | 3 | 0.0200 [0.0200, 0.0200] |" in md[5] and "0.400 [0.400, 0.400]" in md[5]
    assert "| SARM | 3 | 0.0120 [0.0070, 0.0170] |" in md[4] and "0.900 [0.652, 1.000]" in md[4]  # rho <= 1
    with open(tmp_path / "out" / "table1.csv") as f:
        assert [r["variant"] for r in csv.DictReader(f)] == ["SARM", "ReWiND"]


def test_one_seed_keeps_its_bootstrap_interval_and_unseeded_dirs_read_their_config(tmp_path):
    _write(tmp_path, "SARM", 0.01, 0.5, [True] * 6, seed=4)
    _write(tmp_path, "ReWiND", 0.01, 0.5, [True, True, False, True, True, False], seed=4,
           labels=["SE", "SE", "SE", "PSE", "FE", "PSE"])
    rows = reward_table.table(reward_table.collect(tmp_path))
    assert rows[1]["confusion"] == "SE->2/0/0 PSE->1/1/0 FE->0/1/1" and rows[0]["confusion"] == ""
    assert rows[0]["seed_list"] == "4" and rows[0]["interval"] == "bootstrap"
    assert (rows[0]["rho_lo"], rows[0]["rho_hi"]) == pytest.approx((0.4, 0.6))


def test_a_seed_twice_and_an_empty_table_are_named(tmp_path):
    _write(tmp_path, "SARM", 0.01, 0.5, [True] * 6, seed=0)
    _write(tmp_path, "SARM_seed0", 0.01, 0.5, [True] * 6)
    with pytest.raises(reward_table.EvaluationError, match="variant 'SARM' seed 0 appears twice"):
        reward_table.collect(tmp_path)
    with pytest.raises(reward_table.EvaluationError, match="no finished variant to tabulate"):
        reward_table.write([], tmp_path / "t")


def test_an_ablation_table_compares_with_its_reference_in_numeric_order(tmp_path, capsys):
    for name, rho in (("layers12", 0.5), ("layers4", 0.6), ("layers8", 0.8)):
        _write(tmp_path / "w", f"{name}_seed0", 0.01, rho, [True] * 6)
    out = tmp_path / "out" / "layers"
    reward_table.main([str(tmp_path / "w"), str(out), "--reference=layers8", "--device=cpu"])
    md = out.with_suffix(".md").read_text()
    assert "| layers8 - variant rho [95%] | McNemar vs layers8 per seed |" in md
    with open(out.with_suffix(".csv")) as f:
        rows = list(csv.DictReader(f))
    assert [r["variant"] for r in rows] == ["layers4", "layers8", "layers12"]
    assert float(rows[2]["rho_layers8_minus"]) == pytest.approx(0.3) and rows[1].get("rho_layers8_minus") == ""
    with pytest.raises(SystemExit, match="no finished run of the reference variant 'SARM'; variants: layers12, "):
        reward_table.main([str(tmp_path / "w"), str(out)])
    with pytest.raises(reward_table.EvaluationError, match=r"missing: no such sweep workdir \(run the table1 sweep"):
        reward_table.collect(tmp_path / "missing")


def test_ablation_notebook_tabulates_each_sweep_against_its_base(tmp_path, monkeypatch):
    from scripts import run_notebook

    ok, two_wrong = [True] * 6, [True, True, False, True, False, True]
    for k in (0, 1):
        _write(tmp_path / "gap", f"gap1_seed{k}", 0.010, 1.0, ok)
        _write(tmp_path / "gap", f"gap2_seed{k}", 0.012, 1 / 3, two_wrong)
        _write(tmp_path / "lay", f"layers2_seed{k}", 0.010, 1.0, ok)
    _write(tmp_path / "lay", "layers12_seed0", 0.02, 1.0, ok)
    _write(tmp_path / "lay", "layers4_seed0", 0.02, 1 / 3, two_wrong)
    monkeypatch.setenv("ABLATIONS", f"frame_gap={tmp_path}/gap:gap1,layers={tmp_path}/lay:layers2,missing={tmp_path}/x:a")
    monkeypatch.setenv("ABLATION_RESULTS", str(tmp_path / "out"))
    ns = run_notebook("notebooks/05_ablations.ipynb")
    assert sorted(ns["tables"]) == ["frame_gap", "layers"]
    base, rows = ns["tables"]["frame_gap"]
    assert base == "gap1" and [r["variant"] for r in rows] == ["gap1", "gap2"]
    assert rows[1]["rho_gap1_minus"] == pytest.approx(2 / 3) and rows[1]["PSE"] == "2/4"
    assert rows[1]["mcnemar_vs_gap1"] == "b=2 c=0 p=0.5; b=2 c=0 p=0.5"  # base right, gap2 wrong
    assert [r["variant"] for r in ns["tables"]["layers"][1]] == ["layers2", "layers4", "layers12"]
    assert (tmp_path / "out/layers.md").read_text().startswith(f"# layers ablation ({tmp_path}/lay)")
    monkeypatch.setenv("ABLATIONS", f"frame_gap={tmp_path}/gap:gap8")
    with pytest.raises(ValueError, match=r"frame_gap: base variant 'gap8' has no finished run under .*\(have \['gap1', 'gap2'\]\)"):
        run_notebook("notebooks/05_ablations.ipynb")


def _report(truth, labels, means, rho):
    return {"episodes": [f"r{i}" for i in range(len(truth))], "truth": truth, "labels": labels,
            "mean_progress": means, "rho": rho}


def test_rho_difference_pairs_the_rollouts_and_recomputes_xi():
    from sarm_jax.reward.evaluators.rollouts import rho_difference

    truth = ["SE"] * 4 + ["PSE"] * 4 + ["FE"] * 4
    right = _report(truth, truth, [0.9] * 4 + [0.5] * 4 + [0.1] * 4, 1.0)
    assert rho_difference(right, right) == (0.0, 0.0, 0.0)
    # Two PSE rollouts read as low as the FE ones: xi moves and both become FE (and two FE PSE).
    swapped = _report(truth, ["SE"] * 4 + ["PSE", "PSE", "FE", "FE", "PSE", "PSE", "FE", "FE"],
                      [0.9] * 4 + [0.5, 0.5, 0.1, 0.1] + [0.5, 0.5, 0.1, 0.1], 1 / 3)
    d, lo, hi = rho_difference(right, swapped, n_resamples=500)
    assert d == pytest.approx(2 / 3) and 0 < lo <= d <= hi <= 1.5
    with pytest.raises(reward_table.EvaluationError, match="differ in 'episodes'"):
        rho_difference(right, {**swapped, "episodes": list("abcdefghijkl")})


def test_short_table_has_eight_columns_and_says_what_the_size_decides(tmp_path):
    truth = ["SE", "SE", "PSE", "PSE", "FE", "FE"]
    _write(tmp_path, "SARM", 0.01, 1.0, [True] * 6, seed=0, labels=truth)
    _write(tmp_path, "ReWiND", 0.02, 1 / 3, [True, True, True, False, True, False], seed=0,
           labels=["SE", "SE", "PSE", "FE", "FE", "PSE"])
    for name, means in (("SARM", [0.9, 0.9, 0.5, 0.5, 0.1, 0.1]), ("ReWiND", [0.9, 0.9, 0.5, 0.1, 0.1, 0.5])):
        path = tmp_path / name / "rollout_eval.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "mean_progress": means}))
    rows = reward_table.table(reward_table.collect(tmp_path))
    lines = reward_table.short_table(rows, "workdirs/demo")
    assert lines[0] == "| method | Demo MSE [95%] | t/(T-1) | rho [95%] | SE | PSE | FE | SARM - method rho [95%] |"
    assert lines[2] == "| SARM | 0.0100 [0.0090, 0.0110] | 0.0300 | 1.000 [0.900, 1.100] | 2/2 | 2/2 | 2/2 |  |"
    assert lines[3].startswith("| ReWiND | 0.0200 [0.0190, 0.0210] | 0.0300 | 0.333 [0.233, 0.433] | 2/2 | 1/2 | 1/2 | 0.667 [")
    assert all(line.count("|") == 9 for line in lines[:4])
    assert lines[-1].startswith("At this size (2 rollouts per class, 1 training seed, a small model trained for "
                                "minutes) the table shows") and "cannot decide whether SARM is better than ReWiND" in lines[-1]
