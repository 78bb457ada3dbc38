"""One command runs the paper's Table-1 comparison (smoke size) and tabulates it."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scripts import run_notebook

from sarm_jax.data.perturb import brightness_deltas, perturb_brightness
from sarm_jax.data.rlds import EpisodeDataset

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[2]


def test_table1_smoke(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "launch.py"), "--config=experiments/sweeps.py:table1,base_arg=smoke",
                        f"--workdir={tmp_path}"], cwd=REPO, capture_output=True, text=True, timeout=900,
                       env=dict(os.environ))
    assert r.returncode == 0, r.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "summary.csv").open()))
    assert [row["variant"] for row in rows] == ["SARM", "ReWiND", "Dense", "Sparse", "wo_rewind", "SARM_VB"]
    header = (tmp_path / "summary.md").read_text().splitlines()[0]
    assert header.startswith("| variant | status | demo_mse | rollout_rho | SE | PSE | FE |")
    for row in rows:
        assert row["status"] == "ok" and np.isfinite(float(row["demo_mse"]))
        assert row["SE"].endswith("/2") and row["FE"].endswith("/2")
        assert -1.0 <= float(row["rollout_rho"]) <= 1.0
    # Cross-validation: dense-only is evaluated on the sparse hold-out and vice versa.
    import json

    dense_eval = json.loads((tmp_path / "Dense/holdout_eval.json").read_text())
    assert all(e.startswith("sparse/") for e in dense_eval["episodes"])
    sparse_eval = json.loads((tmp_path / "Sparse/holdout_eval.json").read_text())
    assert all(e.startswith("dense/") for e in sparse_eval["episodes"])
    # VB evaluates the SARM checkpoint (no training of its own) on perturbed copies.
    vb = json.loads((tmp_path / "SARM_VB/holdout_eval.json").read_text())
    assert vb["brightness"] == 0.3 and all(e.startswith("vb_") for e in vb["episodes"])
    assert not (tmp_path / "SARM_VB/checkpoints/0").exists()
    src = EpisodeDataset.open(tmp_path / "data/rollouts", quiet=True)
    copy = EpisodeDataset.open(tmp_path / "SARM_VB/vb_data/vb_rollouts", quiet=True)
    a, b = src.episode(0), copy.episode(copy.index_of(src.episode_ids[0]))
    d = brightness_deltas(0, a.episode_id, a.num_frames, 0.3)
    np.testing.assert_array_equal(b.images["top"], perturb_brightness(a.images["top"], d))
    np.testing.assert_array_equal(b.joint_state, a.joint_state)
    _run_table1_notebook(tmp_path)


def _run_table1_notebook(workdir):
    """notebooks/02_table1.ipynb rebuilds the table, with intervals and McNemar, from the sweep."""
    old = os.environ.get("TABLE1_WORKDIR")
    os.environ["TABLE1_WORKDIR"] = str(workdir)
    try:
        namespace = run_notebook("notebooks/02_table1.ipynb")
    finally:
        if old is None:
            del os.environ["TABLE1_WORKDIR"]
        else:
            os.environ["TABLE1_WORKDIR"] = old
    rows = {r["variant"]: r for r in namespace["rows"]}
    assert list(rows) == ["SARM", "ReWiND", "Dense", "Sparse", "wo_rewind", "SARM_VB"]
    for r in rows.values():
        assert r["demo_mse_lo"] <= r["demo_mse"] <= r["demo_mse_hi"] and -1 <= r["rho_lo"] <= r["rho_hi"] <= 1
        assert ("mcnemar_vs_SARM" in r) == (r["variant"] not in ("SARM", "SARM_VB"))


def test_brightness_perturbation_bounds():
    d = brightness_deltas(1, "ep", 1000, 0.3)
    assert np.abs(d).max() <= 0.3 and d.std() > 0.1
    np.testing.assert_array_equal(d, brightness_deltas(1, "ep", 1000, 0.3))
    frames = np.full((2, 2, 2, 3), 100, np.uint8)
    out = perturb_brightness(frames, np.array([0.2, -0.5], np.float32))
    assert (out[0] == round((100 / 255 + 0.2) * 255)).all() and (out[1] == 0).all()
