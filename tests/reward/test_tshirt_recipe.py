"""The paper's T-shirt recipe config (`:smoke`) trains end to end on data shaped like the paper's."""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from sarm_jax import configlib  # noqa: E402
from sarm_jax.data import rlds  # noqa: E402
from sarm_jax.data.synthetic import synthetic_episodes, synthetic_records  # noqa: E402
from sarm_jax.reward.train import train_and_evaluate  # noqa: E402
from tiny_clip import write_tiny_clip  # noqa: E402

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[2]


def test_tshirt_recipe_smoke_on_tshirt_protocols(tmp_path):
    c = configlib.load_config(str(REPO / "configs/tshirt_sarm.py") + ":smoke")
    for name in ("sparse", "dense"):
        protocol = tuple(c.protocols[name])
        portions = tuple(c.reference_proportions[name])
        records = synthetic_records(10, protocol, portions, protocol_name=name, mean_seconds=3.0,
                                    defect_rate=0.0, seed=len(protocol), id_prefix=f"{name}_")
        rlds.write_dataset(synthetic_episodes(records, image_size=16), tmp_path / name, name=f"tshirt_{name}",
                           protocols={name: list(protocol)})
        c.data.datasets[name].path = str(tmp_path / name)
    clip_dir = tmp_path / "clip"
    clip_dir.mkdir()
    write_tiny_clip(clip_dir)
    c.encoder.checkpoint = str(clip_dir)
    metrics = train_and_evaluate(c, str(tmp_path / "wd"))
    assert metrics["steps"] == 2 and np.isfinite(metrics["demo_mse"])
    assert metrics["holdout_episodes"] == 2  # 10% of each dataset of 10 episodes


def test_own_variant_trains_on_one_dataset_with_its_own_subtasks(tmp_path):
    c = configlib.load_config(str(REPO / "configs/tshirt_sarm.py") + ":own,smoke")
    assert list(c.data.datasets) == ["data"] and not c.protocols
    records = synthetic_records(10, ("reach", "grasp", "lift"), (0.3, 0.3, 0.4), protocol_name="sparse",
                                mean_seconds=3.0, defect_rate=0.0, seed=3, id_prefix="mine_")
    rlds.write_dataset(synthetic_episodes(records, image_size=16), tmp_path / "mine", name="mine",
                       protocols={"sparse": ["reach", "grasp", "lift"]})
    c.data.datasets.data.path = str(tmp_path / "mine")
    clip_dir = tmp_path / "clip"
    clip_dir.mkdir()
    write_tiny_clip(clip_dir)
    c.encoder.checkpoint = str(clip_dir)
    metrics = train_and_evaluate(c, str(tmp_path / "wd"))
    assert metrics["steps"] == 2 and np.isfinite(metrics["demo_mse"]) and metrics["holdout_episodes"] == 1
