"""The Table 3 pipeline at smoke size, end to end on real data paths: the all-data set, SARM and
ReWiND trained and labelling it, four policies trained and evaluated in MJX, the table, a rerun
that does nothing, and the notebook that rebuilds the table from the workdir."""

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest
from scripts import run_notebook

from configs import table3
from sarm_jax.configlib import apply_overrides
from sarm_jax.fileio import under
from sarm_jax.launcher import run_job

METHODS = ["BC_all", "BC_filtered", "RABC_ReWiND", "RABC_SARM"]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("table3")
    config = table3.get_config("smoke")
    metrics = run_job(config, workdir)
    return config, workdir, metrics


def test_every_stage_ran_on_the_shared_data(smoke):
    _, workdir, _ = smoke
    task = workdir / "cube_lift"
    data = task / "data" / "lift_rabc_smoke"
    for kind, key in (("sarm", "progress_sparse"), ("rewind", "progress")):
        assert (task / f"reward_{kind}" / "metrics.json").exists()
        with np.load(data / "progress" / f"{kind}.npz") as z:
            assert key in z.files
            progress = z[key]
            assert progress.shape == (int(z["offsets"][-1]),) and np.isfinite(progress).all()
    for method in METHODS:
        cfg = json.loads((task / method / "seed0" / "config.json").read_text())
        assert under(task / method / "seed0", cfg["data"]["path"]) == data  # every method reads the same all-data set
        assert cfg["mode"] == ("rabc" if method.startswith("RABC") else "bc")
    filtered = json.loads((task / "BC_filtered" / "seed0" / "config.json").read_text())["data"]
    assert filtered["subset"] == "fastest_successful:0.1"
    labels = json.loads((task / "RABC_SARM" / "seed0" / "config.json").read_text())["data"]
    assert labels["labels"].endswith("sarm.npz") and labels["label_key"] == "progress_sparse"


def test_table_rows_and_intervals(smoke):
    _, workdir, metrics = smoke
    with open(workdir / "table3.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == [m for m in METHODS for _ in (3, 6)]
    assert [int(r["step"]) for r in rows] == [3, 6] * 4
    for r in rows:
        lo, p, hi = float(r["success_lo"]), float(r["success"]), float(r["success_hi"])
        assert 0 <= lo <= p <= hi <= 1 and int(r["worlds"]) == 4 and int(r["seeds"]) == 1
        assert len(r["trials_12"].split("/")) == 2
        if r["method"].startswith("RABC"):
            assert float(r["kappa"]) > 0 and 0 <= float(r["weight_mean"]) <= 1
        else:
            assert float(r["weight_mean"]) == 1.0
    assert set(metrics) == {f"cube_lift/{r['method']}/success@{r['step']}" for r in rows}
    assert (workdir / "table3.md").read_text().count("\n") == 2 + len(rows)
    assert (workdir / "table3_curves.png").stat().st_size > 0


def test_rerun_is_a_no_op(smoke):
    config, workdir, metrics = smoke
    stamps = {p: p.stat().st_mtime_ns for p in workdir.glob("cube_lift/*/seed0/metrics.json")}
    assert run_job(config, workdir) == metrics
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_notebook_rebuilds_the_table(smoke, monkeypatch, capsys):
    _, workdir, _ = smoke
    monkeypatch.setenv("TABLE3_WORKDIR", str(workdir))
    namespace = run_notebook("notebooks/03_table3.ipynb")
    out = capsys.readouterr().out
    assert "4 policy runs under" in out
    assert out.count("RABC_") >= 2 + 4  # table rows and the weight lines
    assert [r["method"] for r in namespace["lines"]] == [m for m in METHODS for _ in (3, 6)]


def test_a_changed_policy_is_refused_before_anything_is_written(smoke):
    from sarm_jax.configlib import ConfigError

    config, workdir, _ = smoke
    run_dir = workdir / "cube_lift" / "BC_all" / "seed0"
    c = json.loads((run_dir / "config.json").read_text())
    policy = apply_overrides(config.stages.cube_lift.BC_all.seed0, {"model.unet.down_dims": (8, 16)})
    before = (run_dir / "config.json").read_text()
    with pytest.raises(ConfigError, match=r"other settings \(model\).*resume=False"):
        run_job(policy, run_dir)
    assert (run_dir / "config.json").read_text() == before and json.loads(before) == c


def test_rabc_without_labels_names_the_field(smoke, tmp_path):
    from sarm_jax.configlib import ConfigError

    config, workdir, _ = smoke
    policy = apply_overrides(config.stages.cube_lift.RABC_SARM.seed0, {"data.labels": ""})
    with pytest.raises(ConfigError, match="mode='rabc' needs data.labels"):
        run_job(policy, tmp_path / "run")


def test_reward_stages_share_their_evaluation_sets_and_give_them_the_task_cubes():
    for task, cubes in (("cube_lift", None), ("unload_2", 2)):
        c = table3.reward_stage(task, "sarm", smoke=False)
        assert c.evals == ("demo_mse", "paced_demo_mse", "rollouts")
        for name, entry in (("rollouts", c.eval.rollouts), ("paced", c.eval.paced)):
            assert entry.path == f"../data/reward_{name}"
            assert dict(entry.generate.env).get("n_cubes") == cubes
