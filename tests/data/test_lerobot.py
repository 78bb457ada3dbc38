"""LeRobot v3.0 import/export: a dataset built here with pyarrow + PyAV (H.264 via libx264,
AV1 via SVT-AV1; both in PyAV's bundled FFmpeg) round-trips LeRobot -> RLDS -> LeRobot; bad
input fails with the file and episode named and leaves nothing behind."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import lerobot_fixture as fx
from sarm_jax import configlib
from sarm_jax.configlib import MissingDataError
from sarm_jax.data import lerobot, rlds
from sarm_jax.data.annotations import Subtask
from sarm_jax.data.lerobot import LeRobotError
from sarm_jax.data.video import VideoError

REPO = Path(__file__).resolve().parents[2]
KEYS = {"observation.images.top": "top", "observation.images.left_wrist": "left_wrist"}


def check_frames(decoded, source, max_mean_abs=3.0):
    """Within codec tolerance, and every frame is nearest to its own source frame (no shift)."""
    assert decoded.shape == source.shape and decoded.dtype == np.uint8
    diff = np.abs(decoded.astype(np.int16) - source.astype(np.int16))
    assert diff.mean() < max_mean_abs, diff.mean()
    per_frame = np.abs(decoded[:, None].astype(np.int16) - source[None].astype(np.int16)).mean(axis=(2, 3, 4))
    np.testing.assert_array_equal(per_frame.argmin(axis=1), np.arange(len(source)))


def nothing_left(tmp_path, name):
    return not (tmp_path / name).exists() and not (tmp_path / f".{name}.incomplete").exists()


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot") / "towels_v3"
    return root, fx.build(root)


@pytest.fixture(scope="module")
def imported(source, tmp_path_factory):
    root, _ = source
    out = tmp_path_factory.mktemp("rlds") / "towels"
    return lerobot.import_lerobot(root, out, progress=False)


def test_import_reads_frames_states_actions_and_annotations(source, imported):
    _, episodes = source
    ds = rlds.EpisodeDataset.open(imported, quiet=True)
    assert len(ds) == 4 and ds.schema.cameras == ("top", "left_wrist")
    assert ds.protocols == {"sparse": fx.SPARSE, "dense": fx.DENSE}  # order from temporal_proportions_*.json
    for i, src in enumerate(episodes):
        e = ds.episode(i)
        assert e.episode_id == f"episode_{i:06d}" and e.task == src.task and e.fps == 10.0
        for key, cam in KEYS.items():
            check_frames(e.images[cam], src.frames[key])
        np.testing.assert_array_equal(e.joint_state, src.state)
        np.testing.assert_array_equal(e.action, src.action)
        np.testing.assert_array_equal(e.timestamp, (np.arange(src.length) / 10).astype(np.float32))
        assert e.annotations["sparse"] == fx.to_inclusive(src.columns, "sparse", src.length)
        assert ("dense" in e.annotations) == (i in (1, 3))
        assert e.tags == {"source": "lerobot:towels_v3", "lerobot_episode_index": str(i)}
    # Shared boundaries become inclusive, non-overlapping subtasks: all episodes are kept.
    s = ds.summary
    assert s["protocols"]["sparse"]["kept"] == 4 and s["protocols"]["dense"]["kept"] == 2
    assert s["extra"]["source_temporal_proportions"]["sparse"] == {"reach": 0.3, "grasp": 0.3, "lift": 0.4}
    assert s["extra"]["source"]["camera_map"] == KEYS


def test_annotation_conventions():
    lr = lerobot.annotations_from_lerobot(["a", "b", "c"], [0, 4, 7], [4, 7, 10], 10, "lerobot", "x")
    assert lr == [Subtask("a", 0, 3), Subtask("b", 4, 6), Subtask("c", 7, 9)]
    assert lerobot.annotations_to_lerobot(lr, "lerobot") == (["a", "b", "c"], [0, 4, 7], [4, 7, 9])
    gap = [Subtask("a", 0, 2), Subtask("b", 5, 9)]
    assert lerobot.annotations_to_lerobot(gap, "lerobot") == (["a", "b"], [0, 5], [2, 9])
    assert lerobot.annotations_from_lerobot(["a", "b"], [0, 5], [2, 9], 10, "lerobot", "x") == gap
    inc = lerobot.annotations_from_lerobot(["a", "b"], [0, 4], [4, 9], 10, "inclusive", "x")
    assert inc == [Subtask("a", 0, 4), Subtask("b", 4, 9)]
    with pytest.raises(LeRobotError, match=r"x: subtask 'b' spans frames \[4, 10\], outside the episode's \[0, 9\]"):
        lerobot.annotations_from_lerobot(["a", "b"], [0, 4], [4, 10], 10, "inclusive", "x")


def test_round_trip_lerobot_rlds_lerobot(source, imported, tmp_path):
    _, episodes = source
    out = lerobot.export_lerobot(imported, tmp_path / "exported", progress=False)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["fps"] == 10
    assert info["total_frames"] == sum(e.length for e in episodes)
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "h264"
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for row, src in zip(rows, episodes):
        for col, value in src.columns.items():  # LeRobot's own columns survive exactly
            assert row[col] == value, col
        assert row["tasks"] == [src.task] and row["length"] == src.length
        for key in KEYS:
            assert row[f"videos/{key}/to_timestamp"] - row[f"videos/{key}/from_timestamp"] == pytest.approx(src.length / 10)
    assert rows[1]["dense_subtask_start_times"] == [s / 10 for s in rows[1]["dense_subtask_start_frames"]]
    assert rows[0].get("dense_subtask_names") is None
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(info["total_frames"]))
    props = json.loads((out / "meta/temporal_proportions_sparse.json").read_text())
    assert list(props) == list(fx.SPARSE) and sum(props.values()) == pytest.approx(1.0)
    stats = json.loads((out / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)
    np.testing.assert_allclose(stats["action"]["mean"], np.concatenate([e.action for e in episodes]).mean(0), rtol=1e-5)

    back = rlds.EpisodeDataset.open(lerobot.import_lerobot(out, tmp_path / "again", progress=False), quiet=True)
    first = rlds.EpisodeDataset.open(imported, quiet=True)
    for i, src in enumerate(episodes):
        a, b = first.episode(i), back.episode(i)
        assert (b.episode_id, b.task, b.tags, b.annotations, b.mistakes) == (a.episode_id, a.task, a.tags, a.annotations, a.mistakes)
        np.testing.assert_array_equal(b.joint_state, src.state)
        np.testing.assert_array_equal(b.action, src.action)
        for key, cam in KEYS.items():
            check_frames(b.images[cam], src.frames[key], max_mean_abs=4.0)  # two encodes
    assert back.summary["splits"] == first.summary["splits"]
    assert [back.metadata(i)["split"] for i in range(4)] == [first.metadata(i)["split"] for i in range(4)]


def test_export_keeps_mistakes_tags_and_ids(tmp_path):
    from test_rlds import make_episode

    eps = [make_episode(i, hw=(16, 16)) for i in range(3)]
    eps[1] = make_episode(1, hw=(16, 16), mistakes=[(2, 5)], tags={"operator_profile": "expert", "outcome": "failure"})
    for e in eps:
        e.timestamp = np.arange(10, dtype=np.float32) / 15  # LeRobot needs a constant frame rate
    ds_path = rlds.write_dataset(eps, tmp_path / "ours", name="ours")
    out = lerobot.export_lerobot(ds_path, tmp_path / "lr", codec="libx264", pix_fmt="yuv444p", crf=0, progress=False)
    back = rlds.EpisodeDataset.open(lerobot.import_lerobot(out, tmp_path / "back", progress=False), quiet=True)
    for i, e in enumerate(eps):
        b = back.episode(i)
        assert (b.episode_id, b.tags, b.mistakes, b.annotations) == (e.episode_id, e.tags, e.mistakes, e.annotations)
        # Near-lossless settings: only the RGB <-> YUV conversion error remains.
        assert np.abs(b.images["top"].astype(int) - e.images["top"].astype(int)).max() <= 3
    bad = tmp_path / "bad_ts"
    eps[2].timestamp = np.arange(10, dtype=np.float32) / 5
    with pytest.raises(LeRobotError, match="timestamps are not at a constant 15.0 fps"):
        lerobot.export_lerobot(rlds.write_dataset(eps, tmp_path / "ours2", name="ours"), bad, progress=False)
    assert nothing_left(tmp_path, "bad_ts")


def test_av1_videos_import(tmp_path):
    root = tmp_path / "av1"
    episodes = fx.build(root, lengths=(8, 6), codec="libsvtav1", video_keys=("observation.images.cam",),
                        dense_episodes=(), proportions=False)
    ds = rlds.EpisodeDataset.open(lerobot.import_lerobot(root, tmp_path / "out", progress=False), quiet=True)
    assert ds.schema.cameras == ("top",)  # a single video key is the top camera
    assert ds.protocols == {"sparse": fx.SPARSE}  # inferred from the annotations
    for i, src in enumerate(episodes):
        check_frames(ds.episode(i).images["top"], src.frames["observation.images.cam"])


def test_image_features_stored_in_parquet_import_exactly(tmp_path):
    root = tmp_path / "img"
    episodes = fx.build(root, lengths=(7, 5), video_keys=("observation.images.top",),
                        image_keys=("observation.images.wrist",))
    out = lerobot.import_lerobot(root, tmp_path / "out", progress=False,
                                 camera_map={"observation.images.top": "top", "observation.images.wrist": "right_wrist"})
    ds = rlds.EpisodeDataset.open(out, quiet=True)
    assert ds.schema.cameras == ("top", "right_wrist")
    for i, src in enumerate(episodes):
        e = ds.episode(i)
        np.testing.assert_array_equal(e.images["right_wrist"], src.frames["observation.images.wrist"])  # PNG: lossless
        check_frames(e.images["top"], src.frames["observation.images.top"])


@pytest.fixture()
def fresh(tmp_path):
    root = tmp_path / "src"
    fx.build(root, lengths=(12, 9, 15), episodes_per_file=2)
    return root


def _import(root, tmp_path, **kw):
    return lerobot.import_lerobot(root, tmp_path / "out", progress=False, **kw)


def test_missing_files(fresh, tmp_path):
    (fresh / "videos/observation.images.top/chunk-000/file-001.mp4").unlink()
    with pytest.raises(LeRobotError, match=r"episodes/chunk-000/file-000.parquet: episode 2 refers to missing file "
                       r".*videos/observation.images.top/chunk-000/file-001.mp4"):
        _import(fresh, tmp_path)
    assert nothing_left(tmp_path, "out")
    (fresh / "meta/info.json").unlink()
    with pytest.raises(LeRobotError, match=r"src/meta/info.json: the LeRobot dataset info is missing"):
        _import(fresh, tmp_path)


def test_video_shorter_than_parquet_fails_midway_and_leaves_nothing(tmp_path):
    root = tmp_path / "src"
    fx.build(root, lengths=(12, 9, 15), episodes_per_file=2, truncate_video={2: 3})
    with pytest.raises(VideoError, match=r"videos/observation.images.top/chunk-000/file-001.mp4: episode 2, camera "
                       r"key 'observation.images.top': no video frame within 0.0250s of t=1.2000s \(frame 12 of 15\)"
                       r".*shorter than its parquet"):
        _import(root, tmp_path)
    assert nothing_left(tmp_path, "out")  # episodes 0 and 1 had been written before the failure


def test_inconsistent_episode_indices(fresh, tmp_path):
    ep_file = fresh / "meta/episodes/chunk-000/file-000.parquet"
    original = pq.read_table(ep_file)
    fx.rewrite_parquet(ep_file, episode_index=[0, 1, 1])
    with pytest.raises(LeRobotError, match=r"file-000.parquet: episode_index 1 appears twice"):
        _import(fresh, tmp_path)
    pq.write_table(original, ep_file)
    fx.rewrite_parquet(ep_file, length=[12, 10, 15], dataset_to_index=[12, 22, 37])
    with pytest.raises(LeRobotError, match=r"data/chunk-000/file-000.parquet: episode 1: the data file holds 9 rows "
                       r"of this episode but .*file-000.parquet says its length is 10"):
        _import(fresh, tmp_path)
    assert nothing_left(tmp_path, "out")
    pq.write_table(original, ep_file)
    info = json.loads((fresh / "meta/info.json").read_text())
    (fresh / "meta/info.json").write_text(json.dumps(dict(info, total_episodes=5)))
    with pytest.raises(LeRobotError, match=r"info.json: total_episodes is 5 but .* lists 3 episodes"):
        _import(fresh, tmp_path)


def test_annotation_frames_out_of_range(fresh, tmp_path):
    ep_file = fresh / "meta/episodes/chunk-000/file-000.parquet"
    ends = pq.read_table(ep_file).column("sparse_subtask_end_frames").to_pylist()
    ends[1] = ends[1][:-1] + [11]  # episode 1 has 9 frames
    fx.rewrite_parquet(ep_file, sparse_subtask_end_frames=ends)
    with pytest.raises(LeRobotError, match=r"file-000.parquet: episode 1, columns sparse_subtask_names/"
                       r"sparse_subtask_start_frames/sparse_subtask_end_frames: subtask 'lift' spans frames "
                       r"\[5, 11\], outside the episode's \[0, 8\]"):
        _import(fresh, tmp_path)
    assert nothing_left(tmp_path, "out")


def test_camera_and_feature_errors(fresh, tmp_path):
    with pytest.raises(LeRobotError, match=r"no image key maps to the required 'top' camera"):
        _import(fresh, tmp_path, camera_map={"observation.images.left_wrist": "left_wrist"})
    with pytest.raises(LeRobotError, match=r"camera_map names 'observation.images.front', which is not a video/image feature"):
        _import(fresh, tmp_path, camera_map={"observation.images.front": "top"})
    with pytest.raises(LeRobotError, match=r"state_key 'observation.joints' is not a feature"):
        _import(fresh, tmp_path, state_key="observation.joints")
    # Only the mapped cameras are imported.
    ds = rlds.EpisodeDataset.open(_import(fresh, tmp_path, camera_map={"observation.images.left_wrist": "top"}), quiet=True)
    assert ds.schema.cameras == ("top",)
    check_frames(ds.episode(0).images["top"], fx.make_frames(12, 0, 1, (32, 32)))


def test_import_job_smoke_config(fresh, tmp_path):
    config = configlib.load_config(str(REPO / "configs/import_lerobot.py") + ":smoke")
    assert config.job == "sarm_jax.jobs.import_lerobot:run"
    config.source = str(fresh)
    config.resize = "16x16"
    metrics = lerobot.import_lerobot_job(config, str(tmp_path / "wd"))
    assert metrics == {"episodes": 2.0, "frames": 21.0, "train_episodes": 1.0, "holdout_episodes": 1.0,
                       "sparse_kept": 2.0, "sparse_annotated": 2.0, "dense_kept": 1.0, "dense_annotated": 1.0}
    ds = rlds.EpisodeDataset.open(tmp_path / "wd" / "rlds", quiet=True)
    assert ds.schema.image_shapes == {"top": (16, 16), "left_wrist": (16, 16)}
    config.source = str(tmp_path / "nowhere")
    with pytest.raises(MissingDataError, match="does not exist"):
        lerobot.import_lerobot_job(config, str(tmp_path / "wd2"))


def test_resumed_import_continues_after_the_episodes_already_imported(tmp_path, monkeypatch):
    root = tmp_path / "src"
    fx.build(root, lengths=(12, 9, 15), truncate_video={2: 3})
    with pytest.raises(VideoError, match="episode 2"):
        _import(root, tmp_path, resume=True)
    assert not (tmp_path / "out").exists() and (tmp_path / ".out.incomplete").is_dir()  # kept for the resume
    fx.build(root, lengths=(12, 9, 15))  # the source is repaired
    decoded = []
    real = lerobot.video.decode_at
    monkeypatch.setattr(lerobot.video, "decode_at", lambda *a, **k: decoded.append(k["what"]) or real(*a, **k))
    ds = rlds.EpisodeDataset.open(_import(root, tmp_path, resume=True), quiet=True)
    assert decoded == ["episode 2, camera key 'observation.images.top'", "episode 2, camera key 'observation.images.left_wrist'"]
    assert len(ds) == 3 and ds.episode_ids == [f"episode_{i:06d}" for i in range(3)]
    assert not (tmp_path / ".out.incomplete").exists()
