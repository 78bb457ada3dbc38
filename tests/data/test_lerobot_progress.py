"""LeRobot interop for RA-BC: environment state on import, our labels as sarm_progress.parquet and
as the named scores of `lerobot-score` (checked against the schema LeRobot's score store and RA-BC
reader expect, `sarm_jax.data.lerobot_progress`; LeRobot itself is not installed here)."""

import io
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import lerobot_fixture as fx
from sarm_jax.configlib import ConfigError
from sarm_jax.data import digests, lerobot, rlds
from sarm_jax.data.lerobot_progress import (PROGRESS_FILE, ProgressExportError, source_root, write_lerobot_scores,
                                            write_sarm_progress)

LENGTHS = (6, 4, 5)
ENV_DIM = 2


def add_environment_state(root):
    """Adds LeRobot's `observation.environment_state` to every data file (values name the frame)."""
    for path in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        table = pq.read_table(path)
        index = np.asarray(table.column("index").to_numpy(), np.float32)
        values = np.stack([index, -index], 1)
        col = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()), ENV_DIM)
        pq.write_table(table.append_column("observation.environment_state", col), path)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.environment_state"] = {"dtype": "float32", "shape": [ENV_DIM], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lerobot_progress")
    root = tmp / "src"
    episodes = fx.build(root, lengths=LENGTHS, video_keys=(), image_keys=("observation.images.top",))
    add_environment_state(root)
    out = lerobot.import_lerobot(root, tmp / "imported", progress=False)
    return root, episodes, out


def write_labels(ds_path, ids, values):
    """A label file as `labelling.label_dataset` writes it (npz + json naming its digest)."""
    lengths = [len(values["progress_sparse"][e]) for e in ids]
    arrays = {k: np.concatenate([v[e] for e in ids]).astype(np.float32) for k, v in values.items()}
    buf = io.BytesIO()
    np.savez(buf, episode_ids=np.array(ids), offsets=np.concatenate([[0], np.cumsum(lengths)]), **arrays)
    out = ds_path / "progress"
    out.mkdir(exist_ok=True)
    (out / "sarm.npz").write_bytes(buf.getvalue())
    (out / "sarm.json").write_text(json.dumps({"files": {"sarm.npz": digests.bytes_record(buf.getvalue())}}))
    return out / "sarm.npz"


def test_import_maps_state_and_environment_state(imported):
    root, episodes, out = imported
    ds = rlds.EpisodeDataset.open(out, quiet=True)
    assert ds.schema.extras == {"environment_state": (ENV_DIM,)}
    start = 0
    for i, src in enumerate(episodes):
        e = ds.episode(ds.index_of(f"episode_{i:06d}"))
        np.testing.assert_array_equal(e.joint_state, src.state)  # observation.state is the joint state
        g = np.arange(start, start + src.length, dtype=np.float32)
        np.testing.assert_array_equal(e.extras["environment_state"], np.stack([g, -g], 1))
        start += src.length


def test_sarm_progress_parquet_round_trip(imported):
    root, episodes, out = imported
    rng = np.random.default_rng(0)
    ids = [f"episode_{i:06d}" for i in (2, 0, 1)]  # label order differs from LeRobot's
    values = {k: {f"episode_{i:06d}": rng.uniform(size=n).astype(np.float32) for i, n in enumerate(LENGTHS)}
              for k in ("progress_sparse", "progress_dense")}
    labels = write_labels(out, ids, values)
    assert source_root(out) == root
    path = write_sarm_progress(labels, source_root(out), reward_model_path="workdirs/sarm")
    assert path == root / PROGRESS_FILE
    table = pq.read_table(path)
    assert table.column_names == ["index", "episode_index", "frame_index", "progress_sparse", "progress_dense"]
    assert [str(t) for t in table.schema.types] == ["int64", "int64", "int64", "float", "float"]
    assert table.schema.metadata[b"reward_model_path"] == b"workdirs/sarm"
    n = sum(LENGTHS)
    assert table.num_rows == n
    col = {k: table.column(k).to_numpy() for k in table.column_names}
    np.testing.assert_array_equal(col["index"], np.arange(n))  # LeRobot's global index, sorted
    np.testing.assert_array_equal(col["episode_index"], np.repeat(np.arange(3), LENGTHS))
    np.testing.assert_array_equal(col["frame_index"], np.concatenate([np.arange(t) for t in LENGTHS]))
    # each row holds the label of that LeRobot frame (its data file's `index`)
    data = pq.read_table(root / "data/chunk-000/file-000.parquet", columns=["index", "episode_index", "frame_index"])
    first = {k: data.column(k).to_numpy() for k in data.column_names}
    np.testing.assert_array_equal(col["episode_index"][first["index"]], first["episode_index"])
    np.testing.assert_array_equal(col["frame_index"][first["index"]], first["frame_index"])
    for k in ("progress_sparse", "progress_dense"):
        for i in range(3):
            rows = col["episode_index"] == i
            np.testing.assert_array_equal(col[k][rows], values[k][f"episode_{i:06d}"])


def test_lerobot_scores_file_has_the_score_store_schema(imported):
    root, _, out = imported
    rng = np.random.default_rng(1)
    ids = [f"episode_{i:06d}" for i in (1, 2, 0)]
    values = {k: {f"episode_{i:06d}": rng.uniform(size=n).astype(np.float32) for i, n in enumerate(LENGTHS)}
              for k in ("progress_sparse", "progress_dense")}
    labels = write_labels(out, ids, values)
    path = write_lerobot_scores(labels, root, reward_model_path="workdirs/sarm")
    assert path == root / "scores/sarm.parquet"
    table = pq.read_table(path)
    assert table.column_names == ["index", "episode_index", "frame_index", "sarm.dense_progress", "sarm.sparse_progress"]
    assert [str(t) for t in table.schema.types] == ["int64", "int64", "int64", "float", "float"]
    assert pq.ParquetFile(path).metadata.num_row_groups == len(LENGTHS)  # one per episode
    col = {k: table.column(k).to_numpy() for k in table.column_names}
    np.testing.assert_array_equal(col["index"], np.arange(sum(LENGTHS)))
    np.testing.assert_array_equal(col["episode_index"], np.repeat(np.arange(3), LENGTHS))
    np.testing.assert_array_equal(col["index"] - col["frame_index"], np.repeat(np.cumsum([0, *LENGTHS[:-1]]), LENGTHS))
    for head in ("sparse", "dense"):
        np.testing.assert_array_equal(col[f"sarm.{head}_progress"],
                                      np.concatenate([values[f"progress_{head}"][f"episode_{i:06d}"] for i in range(3)]))
    meta = table.schema.metadata
    assert meta[b"lerobot.scores.format"] == b"lerobot.scores" and meta[b"lerobot.scores.schema_version"] == b"1"
    dataset = json.loads(meta[b"lerobot.scores.dataset"])
    assert dataset == {"lerobot_version": None, "repo_id": None, "revision": None, "total_episodes": 3,
                       "total_frames": sum(LENGTHS)}
    info = json.loads(meta[b"lerobot.scores.info"])
    assert meta[b"lerobot.scores.info"] == json.dumps(info, sort_keys=True, separators=(",", ":")).encode()
    assert info["provenance"]["model"] == {"type": "sarm", "id": "workdirs/sarm", "revision": None}
    assert sorted(info["signals"]) == ["sarm.dense_progress", "sarm.sparse_progress"]
    for descriptor in info["signals"].values():  # the fields of LeRobot's SignalDescriptor
        assert sorted(descriptor) == ["allow_nan", "bounds", "description", "greater_is_better", "labels", "unit"]
        assert descriptor["greater_is_better"] is True and descriptor["bounds"] == [0.0, 1.0]
    with pytest.raises(ProgressExportError, match=r"score name '\.hidden' must be a file name"):
        write_lerobot_scores(labels, root, name=".hidden")


def test_every_lerobot_episode_needs_labels(imported, tmp_path):
    root, _, out = imported
    values = {"progress_sparse": {f"episode_{i:06d}": np.zeros(n, np.float32) for i, n in enumerate(LENGTHS)}}
    labels = write_labels(out, ["episode_000000", "episode_000002"], values)
    with pytest.raises(ProgressExportError, match=r"LeRobot episode 1 \('episode_000001'\) has no labels"):
        write_sarm_progress(labels, root, output=tmp_path / "p.parquet")
    values["progress_sparse"]["episode_000001"] = np.zeros(3, np.float32)
    labels = write_labels(out, ["episode_000000", "episode_000001", "episode_000002"], values)
    with pytest.raises(ProgressExportError, match=r"LeRobot episode 1 \('episode_000001'\) has 3 labelled frames but length 4"):
        write_sarm_progress(labels, root, output=tmp_path / "p.parquet")
    assert not (tmp_path / "p.parquet").exists()


def test_label_job_writes_the_lerobot_file_beside_the_import_source(imported, monkeypatch):
    import types

    from configs import label_progress as label_config
    from sarm_jax.jobs import label_progress as job

    root, _, out = imported
    ids = [f"episode_{i:06d}" for i in range(3)]
    values = {"progress_sparse": {e: np.full(n, 0.25, np.float32) for e, n in zip(ids, LENGTHS)},
              "progress_dense": {e: np.full(n, 0.5, np.float32) for e, n in zip(ids, LENGTHS)}}
    labels = write_labels(out, ids, values)
    # The model and the labelling are stand-ins: this checks the job's wiring of lerobot_root.
    model = types.SimpleNamespace(config=types.SimpleNamespace(encoder=types.SimpleNamespace(kind="conv")))
    monkeypatch.setattr(job.RewardModel, "from_checkpoint", staticmethod(lambda path: (model, None)))
    monkeypatch.setattr(job, "label_dataset", lambda *a, **k: labels)
    (root / PROGRESS_FILE).unlink(missing_ok=True)
    cfg = label_config.get_config()
    assert cfg.lerobot_root == ""
    cfg.checkpoint, cfg.dataset, cfg.lerobot_root = "ckpt", str(out), "auto"
    metrics = job.run(cfg, "unused")
    assert metrics["mean_progress_sparse"] == 0.25 and metrics["frames"] == sum(LENGTHS)
    table = pq.read_table(root / PROGRESS_FILE)
    np.testing.assert_array_equal(table.column("progress_dense").to_numpy(), 0.5)
    np.testing.assert_array_equal(pq.read_table(root / "scores/sarm.parquet").column("sarm.sparse_progress"), 0.25)
    assert table.schema.metadata[b"reward_model_path"] == b"ckpt"
    cfg.dataset, cfg.lerobot_root = f"{out},{out}", str(root)
    with pytest.raises(ConfigError, match="lerobot_root names one LeRobot dataset but several"):
        job.run(cfg, "unused")
