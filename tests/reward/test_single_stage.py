"""`data.single_stage`, LeRobot's annotation-free SARM mode: one stage "task" covering each
episode, targets t / (T - 1), trained through launch.py, on unannotated data, and labelling."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sarm_jax.configlib import ConfigError
from sarm_jax.data import lerobot
from sarm_jax.data.rlds import EpisodeDataset
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.reward.data import hold_out_targets, load_reward_data
from sarm_jax.reward.train import train_and_evaluate

from test_train import data_dir, tiny_config  # noqa: F401  (module-scoped data fixture)

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests/data"))
import lerobot_fixture as fx  # noqa: E402  (the LeRobot v3.0 dataset builder of tests/data)


def _single(c):
    c.data.single_stage = True
    return c


def _linear(n: int) -> np.ndarray:
    return (np.arange(n) / max(1, n - 1)).astype(np.float32)


def test_targets_are_one_stage_with_linear_progress_over_every_training_episode(data_dir):  # noqa: F811
    data = load_reward_data(_single(tiny_config(data_dir)))
    assert data.protocols == {"sparse": ("task",)}
    np.testing.assert_array_equal(data.proportions["sparse"], [1.0])
    # Every episode of the training splits, also the two whose annotations the annotated run
    # discards (an unknown subtask, a mistake segment): annotations are not read.
    split = sum(len(EpisodeDataset.open(data_dir / n, quiet=True).split("train")) for n in ("sparse", "dense"))
    assert len(data.train) == split == 18
    assert len(load_reward_data(tiny_config(data_dir)).train) == 16
    for e in data.train:
        assert e.protocol == "sparse" and e.stage.dtype == np.int32 and e.stage.shape == (e.num_frames,)
        np.testing.assert_array_equal(e.stage, 0)
        np.testing.assert_allclose(e.progress, _linear(e.num_frames), atol=1e-7)
        np.testing.assert_array_equal(e.tau, e.progress)

    spec = WindowSpec.from_config(tiny_config(data_dir).window)
    sampler = WindowSampler(data.train, spec, seed=0, protocols=data.protocol_names)
    b = sampler.sample(0, 64)
    assert spec.length == 13  # the first frame, 8 observation frames, 4 rewind slots
    for key in ("indices", "mask", "stage", "tau", "progress"):
        assert b[key].shape == (64, 13), key
    np.testing.assert_array_equal(b["protocol"], 0)
    np.testing.assert_array_equal(b["stage"], 0)
    lengths = np.array([data.train[i].num_frames for i in b["episode"]])
    live = b["mask"] & ~b["perturbed"][:, None]
    assert live.sum() > 64 and b["rewind_count"].sum() > 0  # rewound frames are scored too
    expect = b["indices"] / np.maximum(1, lengths - 1)[:, None]
    np.testing.assert_allclose(b["progress"][live], expect[live], atol=1e-6)
    np.testing.assert_array_equal(b["progress"][b["perturbed"]], 0.0)  # a wrong instruction: no progress

    # The hold-out truth stays the annotations' (5 dense stages here); the periodic loss reads
    # the single-stage targets the model trains on.
    assert {e.protocol for e in data.holdout} == {"sparse", "dense"} and max(e.stage.max() for e in data.holdout) > 0
    assert data.summaries["labels"].endswith("hold-out truth: 2 episodes by their annotations (sparse, dense), "
                                             "0 by t / (T - 1)")
    for e in hold_out_targets(_single(tiny_config(data_dir)), data):
        np.testing.assert_array_equal(e.stage, 0)
        np.testing.assert_allclose(e.progress, _linear(e.num_frames), atol=1e-7)


@pytest.fixture(scope="module")
def unannotated(tmp_path_factory):
    """A LeRobot v3.0 dataset without SARM columns or proportions, imported (1 of 4 held out)."""
    d = tmp_path_factory.mktemp("plain")
    fx.build(d / "lerobot", annotated=False, lengths=(40, 36, 44, 38))
    return lerobot.import_lerobot(d / "lerobot", d / "rlds", holdout_fraction=0.25, progress=False)


def _own(path, variant="smoke,state"):
    c = tiny_config(Path("unused"), variant)
    c.data.datasets = {"data": {"path": str(path), "protocol": ""}}
    c.protocols = {}
    c.evals, c.eval.rollouts.generator = ("demo_mse",), ""
    return c


def test_unannotated_lerobot_import_trains_only_in_single_stage_mode(unannotated, tmp_path):
    assert EpisodeDataset.open(unannotated, quiet=True).protocols == {}
    with pytest.raises(ConfigError) as e:
        load_reward_data(_own(unannotated))
    assert str(e.value) == ("no training episode carries an annotation under the configured protocols; "
                            "--config.data.single_stage=True trains without annotations")
    c = _single(_own(unannotated))
    assert load_reward_data(c).summaries["labels"] == (
        "[single stage] annotations not read: 3 training episodes, each one stage 'task' with progress t / (T - 1); "
        "hold-out truth: 0 episodes, 1 by t / (T - 1)")
    c.train.max_steps = 2
    metrics = train_and_evaluate(c, str(tmp_path / "wd"))
    assert metrics["steps"] == 2 and metrics["holdout_episodes"] == 1
    report = json.loads((tmp_path / "wd/holdout_eval.json").read_text())
    # No annotation anywhere: the hold-out truth is the single-stage target itself.
    assert report["linear_demo_mse"] < 1e-12 and np.isfinite(report["demo_mse"])
    meta = json.loads((tmp_path / "wd/checkpoints/model_metadata.json").read_text())
    assert meta["protocols"] == {"sparse": ["task"]} and meta["proportions"] == {"sparse": [1.0]}


def test_launch_trains_the_synthetic_smoke_config_single_stage_and_labels_annotated_data(data_dir, tmp_path):  # noqa: F811
    wd = tmp_path / "wd"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = subprocess.run([sys.executable, str(REPO / "launch.py"), "--config=configs/synthetic_sarm.py:smoke,state",
                          f"--workdir={wd}", "--config.data.single_stage=True", "--config.train.progress=False"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "[single stage] annotations not read: 18 training episodes" in run.stdout
    metrics = json.loads((wd / "metrics.json").read_text())
    assert metrics["steps"] == 6 and metrics["stage_loss"] == 0.0 and metrics["stage_accuracy"] == 1.0
    assert np.isfinite(metrics["demo_mse"]) and -1 <= metrics["rollout_rho"] <= 1
    history = json.loads((wd / "train_history.json").read_text())
    assert history[-1]["eval_stage_loss"] == 0.0  # the periodic loss reads single-stage targets

    from sarm_jax.data.progress import read_progress
    from sarm_jax.reward.labelling import label_dataset
    from sarm_jax.reward.model import RewardModel

    model, learner = RewardModel.from_checkpoint(wd)
    assert model.protocol_names == {"sparse": ("task",)} and model.num_stages == [1]
    # Annotated under 5 dense subtasks: an annotated model of 3 sparse ones would be refused.
    z = read_progress(label_dataset(model, learner, data_dir / "dense", output=tmp_path / "labels", batch_size=64))
    assert [k for k in z if k.startswith("progress")] == ["progress_sparse"]
    assert z["progress_sparse"].shape == (int(z["offsets"][-1]),) and np.isfinite(z["progress_sparse"]).all()
