"""The README main job's pipeline at smoke size: MJX-task data -> SARM -> evaluation -> labels."""

import json
from pathlib import Path

import numpy as np
import pytest

from sarm_jax import configlib
from sarm_jax.reward.labelling import label_dataset
from sarm_jax.reward.train import train_and_evaluate
from sarm_jax.reward.model import RewardModel

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[2]


def test_sim_pipeline_smoke(tmp_path):
    c = configlib.load_config(str(REPO / "configs/sim_sarm.py") + ":smoke")
    metrics = train_and_evaluate(c, str(tmp_path))
    assert metrics["steps"] == 4 and np.isfinite(metrics["demo_mse"])
    ev = json.loads((tmp_path / "rollout_eval.json").read_text())
    assert sorted(ev["truth"]) == ["FE", "PSE", "SE"]  # one rollout of each class, by simulator truth
    assert len(ev["labels"]) == 3 and -1 <= ev["rho"] <= 1
    for key in ("SE", "PSE", "FE"):
        assert metrics[key].endswith("/1")
    # The paced set: hesitant and careless operators' demonstrations, scored like the hold-out.
    paced = json.loads((tmp_path / "paced_eval.json").read_text())
    assert paced["episodes"] == ["paced/paced_00000", "paced/paced_00001"] and paced["mode"] == "sparse"
    assert metrics["paced_episodes"] == 2 and metrics["paced_demo_mse"] == paced["demo_mse"]
    assert 0 <= paced["linear_demo_mse"] < paced["const_demo_mse"]
    from sarm_jax.data.rlds import EpisodeDataset
    tags = {EpisodeDataset.open(tmp_path / "data/paced", quiet=True).episode(i).tags["operator_profile"] for i in (0, 1)}
    assert tags <= {"hesitant", "careless"}
    model, learner = RewardModel.from_checkpoint(tmp_path)
    assert model.protocol_names["sparse"] == ("reach the cube", "grasp and lift the cube into the goal region")
    z = np.load(label_dataset(model, learner, tmp_path / "data/sparse", batch_size=64))
    assert z["progress_sparse"].shape == z["progress_dense"].shape == (int(z["offsets"][-1]),)
    assert (tmp_path / "loss_curves.png").exists() and list((tmp_path / "rollout_progress").glob("*.png"))
