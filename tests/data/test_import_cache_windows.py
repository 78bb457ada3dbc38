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
    cache = EmbeddingCache.open(next(p for p in default_cache_root(out).iterdir() if not p.name.startswith(".")))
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


def _job_config(tmp_path, clip_dir, **fields):
    from sarm_jax import configlib

    c = configlib.load_config(str(REPO / "configs/import_lerobot.py"))
    c.source, c.output, c.encoder_checkpoint = str(tmp_path / "lerobot"), str(tmp_path / "rlds"), str(clip_dir)
    c.progress, c.encode_batch_size = False, 4
    c.window.frame_gap, c.window.observation_steps = 3, 4
    for k, v in fields.items():
        c[k] = v
    return c


def test_rerun_after_a_kill_continues_the_cache_and_a_finished_rerun_is_a_noop(tmp_path, monkeypatch, capsys):
    """Issue 24: killed during the cache build, the same job resumes it (the finished import is
    not repeated); rerun once finished, it changes nothing and says so; other settings are
    refused, and a damaged dataset is imported again."""
    from functools import partial

    from sarm_jax.data import embeddings as E
    from sarm_jax.data import lerobot, rlds
    from sarm_jax.jobs import import_lerobot as job
    from sarm_jax.models import clip
    from test_embeddings import _Failing

    fx.build(tmp_path / "lerobot")
    clip_dir = tmp_path / "clip"
    clip_dir.mkdir()
    write_tiny_clip(clip_dir)
    out, wd = tmp_path / "rlds", str(tmp_path / "wd")
    real_load, real_build = clip.load_encoder, E.build_cache
    monkeypatch.setattr(E, "build_cache", partial(real_build, commit_every=1))  # every batch committed
    monkeypatch.setattr(clip, "load_encoder", lambda *a, **k: _Failing(real_load(*a, **k), fail_at=9))
    with pytest.raises(KeyboardInterrupt):  # the kill, mid-cache
        job.run(_job_config(tmp_path, clip_dir), wd)
    assert rlds.is_complete(out) and not list(default_cache_root(out).glob("*/index.json"))  # import done, cache not
    index_mtime = (out / rlds.INDEX_FILE).stat().st_mtime_ns
    monkeypatch.setattr(clip, "load_encoder", real_load)
    capsys.readouterr()

    resumed = job.run(_job_config(tmp_path, clip_dir), wd)
    said = capsys.readouterr().out
    assert f"{out}: already holds this import" in said and "nothing to do" in said
    assert (out / rlds.INDEX_FILE).stat().st_mtime_ns == index_mtime  # not imported again
    assert 0 < resumed["cache_resumed_frames"] < 46 and resumed["cache_encoded_frames"] == 46 - resumed["cache_resumed_frames"]
    ds = rlds.EpisodeDataset.open(out, quiet=True)
    (key,) = [p.name for p in default_cache_root(out).iterdir() if not p.name.startswith(".")]
    cache = E.EmbeddingCache.open(default_cache_root(out) / key)
    clean = real_build(ds, real_load(clip_dir, require_tokenizer=True), root=tmp_path / "clean", batch_size=4,
                       progress=False)
    for cam in clean.cameras:  # the resumed cache holds exactly the uninterrupted build's values
        np.testing.assert_array_equal(np.asarray(cache.frames[cam]), np.asarray(clean.frames[cam]))
    np.testing.assert_array_equal(np.asarray(cache.joint_state), np.asarray(clean.joint_state))
    batch = (Path(wd) / "sample_batch.npz").read_bytes()
    cache_mtime = (cache.directory / E.INDEX_FILE).stat().st_mtime_ns

    again = job.run(_job_config(tmp_path, clip_dir), wd)
    said = capsys.readouterr().out
    assert "nothing to do" in said and f"embedding cache {cache.directory}: up to date" in said
    assert again["cache_encoded_frames"] == 0 and again["cache_reused_frames"] == 46 and again["episodes"] == 4
    assert (Path(wd) / "sample_batch.npz").read_bytes() == batch
    assert (cache.directory / E.INDEX_FILE).stat().st_mtime_ns == cache_mtime
    assert (out / rlds.INDEX_FILE).stat().st_mtime_ns == index_mtime

    with pytest.raises(lerobot.LeRobotError, match=rf"{out} already holds a complete dataset imported differently"
                       r" \(field 'split_seed' was 0, now 1\); pass overwrite=True"):
        job.run(_job_config(tmp_path, clip_dir, split_seed=1), wd)

    want = [ds.episode(i).images["top"] for i in range(len(ds))]
    shard = next(out.glob("*-train.array_record-*"))
    os.truncate(shard, shard.stat().st_size - 10)
    capsys.readouterr()
    job.run(_job_config(tmp_path, clip_dir), wd)
    err = capsys.readouterr().err
    assert f"{shard}: " in err and f"importing {tmp_path / 'lerobot'} again" in err
    fresh = rlds.EpisodeDataset.open(out, quiet=True, contents=True)
    assert fresh.episode_ids == ds.episode_ids
    for i in range(len(ds)):
        np.testing.assert_array_equal(fresh.episode(i).images["top"], want[i])
    assert (Path(wd) / "sample_batch.npz").read_bytes() == batch
