"""Issue 3's end-to-end path: one launch command imports a LeRobot dataset, caches, serves windows."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import lerobot_fixture as fx  # noqa: E402
from sarm_jax.data.embeddings import EmbeddingCache, default_cache_root  # noqa: E402
from tiny_clip import write_tiny_clip  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def test_one_command_imports_caches_and_serves_windows(tmp_path):
    fx.build(tmp_path / "lerobot")
    clip_dir = tmp_path / "clip"
    clip_dir.mkdir()
    write_tiny_clip(clip_dir)
    out = tmp_path / "rlds"
    r = subprocess.run(
        [sys.executable, str(REPO / "launch.py"), "--config=configs/import_lerobot.py", f"--workdir={tmp_path / 'wd'}",
         f"--config.source={tmp_path / 'lerobot'}", f"--config.output={out}", f"--config.encoder_checkpoint={clip_dir}",
         "--config.window.frame_gap=3", "--config.window.observation_steps=4", "--config.progress=False"],
        cwd=REPO, capture_output=True, text=True, timeout=600, env=dict(os.environ),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads((tmp_path / "wd/metrics.json").read_text())
    assert metrics["episodes"] == 4 and metrics["cached_frames"] == 46 and metrics["cached_cameras"] == 2
    assert metrics["embedding_dim"] == 16 and metrics["window_slots"] == 1 + 4 + 4
    batch = np.load(tmp_path / "wd/sample_batch.npz")
    assert batch["frame_embeddings"].shape == (8, 9, 2, 16) and batch["frame_embeddings"].dtype == np.float16
    assert batch["joint_state"].shape == (8, 9, 4) and batch["text_embedding"].shape == (8, 16)
    # The served embeddings are the cache's rows of exactly the frames the window shows.
    cache = EmbeddingCache.open(next(default_cache_root(out).iterdir()))
    from sarm_jax.data.rlds import EpisodeDataset

    ds = EpisodeDataset.open(out, quiet=True)
    from sarm_jax.data.labels import build_labels

    labels = build_labels([ds.metadata(int(i)) for i in ds.split("train")], ds.protocols)
    for b in range(8):
        ep = labels.episodes[int(batch["episode"][b])].episode_id
        for slot in np.flatnonzero(batch["mask"][b]):
            for c, cam in enumerate(("top", "left_wrist")):
                np.testing.assert_array_equal(batch["frame_embeddings"][b, slot, c],
                                              cache.episode_frames(ep, cam)[batch["indices"][b, slot]])
