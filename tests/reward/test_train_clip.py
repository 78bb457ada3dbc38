"""Training and labelling through the frozen CLIP encoder and its embedding cache."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from sarm_jax import configlib  # noqa: E402
from sarm_jax.reward.data import WindowInputs, load_reward_data  # noqa: E402
from sarm_jax.reward.train import prepare_datasets  # noqa: E402
from sarm_jax.reward.model import RewardModel  # noqa: E402
from sarm_jax.reward.train import train_and_evaluate  # noqa: E402
from tiny_clip import write_tiny_clip  # noqa: E402

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[2]


def test_clip_encoder_path_end_to_end(tmp_path):
    clip_dir = tmp_path / "clip"
    clip_dir.mkdir()
    write_tiny_clip(clip_dir)
    c = configlib.load_config(str(REPO / "configs/synthetic_sarm.py") + ":smoke")
    for name in ("sparse", "dense"):
        c.data.datasets[name].path = str(tmp_path / "data" / name)
    c.encoder = {"kind": "clip", "checkpoint": str(clip_dir), "name": "tiny-clip", "image_size": 16}
    c.data.cache_dir = str(tmp_path / "cache")
    c.train.max_steps, c.train.checkpoint_every_steps = 3, 3
    c = prepare_datasets(c, tmp_path)
    metrics = train_and_evaluate(c, str(tmp_path / "wd"))
    assert metrics["steps"] == 3 and np.isfinite(metrics["demo_mse"])
    assert (tmp_path / "cache/embeddings_sparse").is_dir()
    # Batches carry cached frame embeddings and the task's text embedding, never pixels.
    data = load_reward_data(c)
    model, learner = RewardModel.from_checkpoint(tmp_path / "wd")
    inputs = WindowInputs(data, data.train, model.texts, "clip")
    from sarm_jax.data.sampling import WindowSampler

    sampler = WindowSampler(data.train, model.spec, seed=0, protocols=model.protocols)
    sampled = sampler.sample(0, 4)
    batch = inputs(sampled)
    assert batch["frames"].dtype == np.float16 and batch["frames"].shape == (4, 13, 1, 16)
    assert batch["text"].shape == (4, 16)
    # Row for row, the batch holds the cache's embedding of the frame each slot shows.
    ep = data.train[sampled["episode"][0]]
    dataset, local = ep.episode_id.split("/", 1)
    cached = data.stores[dataset].cache.episode_frames(local, "top")
    for slot in np.flatnonzero(sampled["mask"][0]):
        np.testing.assert_array_equal(batch["frames"][0, slot, 0], cached[sampled["indices"][0, slot]])
    from sarm_jax.reward.labelling import label_dataset

    z = np.load(label_dataset(model, learner, tmp_path / "data/sparse", output=tmp_path / "labels", batch_size=64))
    assert z["progress_sparse"].shape == (z["offsets"][-1],)
    meta = json.loads((tmp_path / "labels/sarm.json").read_text())
    assert meta["frames_during_build"] == 0  # the training cache of this dataset was reused
    # A fresh cache: full batches of finished episodes are labelled while later ones encode, and
    # the labels are those of the finished cache.
    model.config.data.cache_dir = str(tmp_path / "cache_fresh")
    fresh = np.load(label_dataset(model, learner, tmp_path / "data/sparse", output=tmp_path / "fresh", batch_size=64))
    meta = json.loads((tmp_path / "fresh/sarm.json").read_text())
    assert 0 < meta["frames_during_build"] < meta["frames"] and meta["frames_during_build"] % 64 == 0
    for head in ("sparse", "dense"):
        np.testing.assert_array_equal(fresh[f"progress_{head}"], z[f"progress_{head}"])
    model.config.data.cache_dir = str(tmp_path / "cache")
    # One labelling run over both datasets: one model, one loaded encoder, labels per dataset.
    from sarm_jax.jobs import label_progress

    job = configlib.load_config(str(REPO / "configs/label_progress.py"))
    job.checkpoint, job.batch_size = str(tmp_path / "wd"), 64
    job.dataset = f"{tmp_path / 'data/sparse'}, {tmp_path / 'data/dense'}"
    job.output = str(tmp_path / "both")
    metrics = label_progress.run(job, str(tmp_path / "label_wd"))
    again = np.load(tmp_path / "both/sparse/sarm.npz")
    np.testing.assert_array_equal(again["progress_sparse"], z["progress_sparse"])
    dense = np.load(tmp_path / "both/dense/sarm.npz")
    assert metrics["dense/frames"] == dense["offsets"][-1] and metrics["sparse/frames"] == z["offsets"][-1]
    assert np.isclose(metrics["sparse/mean_progress_dense"], z["progress_dense"].mean())
    job.dataset = f"{tmp_path / 'data/sparse'},{tmp_path / 'x/sparse'}"
    with pytest.raises(configlib.ConfigError, match="share directory names"):
        label_progress.run(job, str(tmp_path / "label_wd"))
