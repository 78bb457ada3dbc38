"""RLDS/TFDS episode datasets: exact round trip, TFDS interoperability, splits, summary,
resume, atomic finalisation, clear errors and bounded memory while streaming."""

import json
import os
import sys
import tracemalloc

import numpy as np
import pytest

from sarm_jax.data import rlds
from sarm_jax.data.annotations import temporal_proportions
from sarm_jax.data.episode import Episode
from sarm_jax.data.rlds import DatasetError, DatasetWriter, EpisodeDataset, write_dataset
from test_store_lock import reader_process

SPARSE = ["reach", "grasp", "lift"]


def make_episode(i, t=10, hw=(8, 8), cameras=("top", "left_wrist"), state=3, action=2, annotations=None,
                 mistakes=(), seed=None, tags=None):
    rng = np.random.default_rng(i if seed is None else seed)
    if annotations is None:
        a, b = 2 + i % 3, 6 + i % 2
        annotations = {"sparse": [("reach", 0, a), ("grasp", a + 1, b), ("lift", b + 1, t - 1)]}
    return Episode(
        episode_id=f"ep{i:03d}",
        task="stack" if i % 2 else "fold",
        fps=15.0,
        images={c: rng.integers(0, 256, (t, *hw, 3), dtype=np.uint8) for c in cameras},
        joint_state=rng.normal(size=(t, state)),
        action=rng.normal(size=(t, action)),
        timestamp=np.arange(t, dtype=np.float32) * 0.07 + 0.5,
        annotations=annotations,
        mistakes=list(mistakes),
        tags={"source": "sim", "outcome": "success" if i % 3 else "failure"} if tags is None else tags,
    )


def assert_same(a: Episode, b: Episode):
    assert a.episode_id == b.episode_id and a.task == b.task and a.fps == b.fps
    assert a.cameras == b.cameras
    for c in a.cameras:
        np.testing.assert_array_equal(a.images[c], b.images[c])
    np.testing.assert_array_equal(a.joint_state, b.joint_state)
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.timestamp, b.timestamp)
    assert a.annotations == b.annotations and a.mistakes == b.mistakes and a.tags == b.tags


@pytest.mark.parametrize("image_format", ["raw", "png"])
def test_round_trip_is_exact(tmp_path, image_format):
    eps = [make_episode(i, t=8 + i) for i in range(6)]
    eps[2].annotations["dense"] = [("a", 0, 3), ("b", 4, 9)]
    eps[4] = make_episode(4, annotations={}, mistakes=[(1, 3)], tags={"operator_profile": "novice"})
    path = write_dataset(eps, tmp_path / "ds", name="toy", image_format=image_format,
                         protocols={"sparse": SPARSE, "dense": ["a", "b"]})
    ds = EpisodeDataset.open(path, quiet=True)
    assert len(ds) == 6 and ds.episode_ids == [e.episode_id for e in eps]
    for i, e in enumerate(eps):
        assert_same(ds.episode(i), e)
        m = ds.metadata(i)
        assert m["num_frames"] == e.num_frames and m["annotations"] == e.annotations
        assert m["cameras"] == ("top", "left_wrist") and m["split"] in ("train", "holdout")
    assert ds.protocols == {"sparse": tuple(SPARSE), "dense": ("a", "b")}
    assert ds.index_of("ep003") == 3


def test_is_a_genuine_tfds_dataset_read_without_tensorflow(tmp_path):
    import tensorflow_datasets as tfds

    eps = [make_episode(i) for i in range(10)]
    path = write_dataset(eps, tmp_path / "ds", name="toy", shard_bytes=1)  # one episode per shard
    builder = tfds.builder_from_directory(str(path))
    assert builder.info.name == "toy" and set(builder.info.splits) == {"train", "holdout"}
    assert builder.info.splits["train"].num_examples == 9 and builder.info.splits["holdout"].num_examples == 1
    ds = EpisodeDataset.open(path, quiet=True)
    src = builder.as_data_source(split="holdout")
    record = src[0]  # TFDS's own numpy decoding: steps is a nested data source
    i = int(ds.split("holdout")[0])
    e = eps[i]
    assert record["episode_metadata"]["episode_id"] == e.episode_id.encode()
    assert record["episode_metadata"]["task"] == e.task.encode()
    steps = record["steps"]
    assert len(steps) == e.num_frames
    for t in (0, 4, e.num_frames - 1):
        np.testing.assert_array_equal(steps[t]["observation"]["image_top"], e.images["top"][t])
        np.testing.assert_array_equal(steps[t]["observation"]["joint_state"], e.joint_state[t])
        np.testing.assert_array_equal(steps[t]["action"], e.action[t])
        assert bool(steps[t]["is_first"]) == (t == 0) and bool(steps[t]["is_last"]) == (t == e.num_frames - 1)
    ann = record["episode_metadata"]["annotations"]["sparse"]
    assert [n.decode() for n in ann["names"]] == SPARSE and list(ann["end"]) == [s.end for s in e.annotations["sparse"]]
    assert "tensorflow" not in sys.modules


def test_shards_merge_small_episodes_and_read_back(tmp_path):
    eps = [make_episode(i) for i in range(12)]
    path = write_dataset(eps, tmp_path / "ds", name="toy", shard_bytes=3 * 4500)
    shards = sorted(p.name for p in path.iterdir() if "-train.array_record" in p.name)
    assert 1 < len(shards) < 11  # several episodes per shard
    ds = EpisodeDataset.open(path, quiet=True)
    for i in range(len(eps)):
        assert_same(ds.episode(i), eps[i])


def test_split_is_deterministic_order_free_and_stratified(tmp_path):
    ids = [f"e{i}" for i in range(40)]
    groups = ["sparse"] * 20 + ["dense"] * 20
    a = rlds.assign_splits(ids, groups, 0.1, seed=0)
    assert a.count("holdout") == 4 and a[:20].count("holdout") == 2 and a[20:].count("holdout") == 2
    perm = np.random.default_rng(1).permutation(40)
    b = rlds.assign_splits([ids[i] for i in perm], [groups[i] for i in perm], 0.1, seed=0)
    assert {ids[perm[k]] for k in range(40) if b[k] == "holdout"} == {ids[k] for k in range(40) if a[k] == "holdout"}
    assert rlds.assign_splits(ids, groups, 0.1, seed=1) != a
    assert rlds.holdout_count(5, 0.1) == 1 and rlds.holdout_count(4, 0.1) == 0 and rlds.holdout_count(200, 0.1) == 20
    assert rlds.assign_splits(["x", "y", "z"], ["s"] * 3, 0.1, 0).count("holdout") == 1  # never empty for n >= 2
    assert rlds.assign_splits(["x", "y"], ["s"] * 2, 0.0, 0) == ["train", "train"]

    # Stored in the dataset: the same ids written in another order give the same hold-out.
    eps = [make_episode(i) for i in range(20)]
    p1 = write_dataset(eps, tmp_path / "a", name="toy")
    p2 = write_dataset(eps[::-1], tmp_path / "b", name="toy")
    d1, d2 = EpisodeDataset.open(p1, quiet=True), EpisodeDataset.open(p2, quiet=True)
    h1 = {d1.metadata(i)["episode_id"] for i in d1.split("holdout")}
    h2 = {d2.metadata(i)["episode_id"] for i in d2.split("holdout")}
    assert h1 == h2 and len(h1) == 2
    assert sorted(np.concatenate([d1.split("train"), d1.split("holdout")]).tolist()) == list(range(20))
    index = json.loads((p1 / rlds.INDEX_FILE).read_text())
    assert {m["episode_id"] for m in index["episodes"] if m["split"] == "holdout"} == h1


def test_summary_counts_reasons_and_proportions(tmp_path, capsys):
    eps = [make_episode(i, t=12) for i in range(8)]
    eps[1] = make_episode(1, t=12, annotations={"sparse": [("reach", 0, 3), ("lift", 4, 11)]})  # missing grasp
    eps[2] = make_episode(2, t=12, annotations={"sparse": [("grasp", 0, 3), ("reach", 4, 6), ("lift", 7, 11)]})
    eps[3] = make_episode(3, t=12, mistakes=[(2, 4)])
    eps[4] = make_episode(4, t=12, annotations={"sparse": [("reach", 0, 3), ("grasp", 4, 6), ("lift", 7, 12)]})
    eps[5] = make_episode(5, t=12, annotations={})
    path = write_dataset(eps, tmp_path / "ds", name="toy", protocols={"sparse": SPARSE})
    s = json.loads((path / rlds.SUMMARY_JSON).read_text())
    assert s["episodes"] == 8 and s["frames"] == 96 and s["unannotated"] == 1 and s["with_mistakes"] == 1
    p = s["protocols"]["sparse"]
    assert p["annotated"] == 7 and p["kept"] == 3
    assert p["not_kept"] == {"missing_subtask": 1, "out_of_order": 1, "mistake_segment": 1, "out_of_range": 1}
    assert p["examples"]["missing_subtask"].startswith("ep001:")
    kept = [eps[i] for i in (0, 6, 7)]
    expected = temporal_proportions([e.annotations["sparse"] for e in kept], SPARSE)
    np.testing.assert_allclose(list(p["temporal_proportions"].values()), expected, rtol=1e-12)
    assert list(p["temporal_proportions"]) == SPARSE
    assert s["tags"]["outcome"] == {"success": 5, "failure": 3} or sum(s["tags"]["outcome"].values()) == 8
    assert s["splits"]["train"]["episodes"] + s["splits"]["holdout"]["episodes"] == 8
    text = (path / rlds.SUMMARY_TXT).read_text()
    assert "3/7 annotated episodes kept" in text and "discarded 1: out_of_order (first: ep002" in text
    capsys.readouterr()
    EpisodeDataset.open(path)
    assert "3/7 annotated episodes kept" in capsys.readouterr().out
    EpisodeDataset.open(path, quiet=True)
    assert capsys.readouterr().out == ""


def test_protocols_are_inferred_when_not_given(tmp_path):
    eps = [make_episode(i) for i in range(5)]
    eps[0] = make_episode(0, annotations={"sparse": [("grasp", 0, 3), ("reach", 4, 6), ("lift", 7, 9)]})
    ds = EpisodeDataset.open(write_dataset(eps, tmp_path / "ds", name="toy"), quiet=True)
    assert ds.protocols == {"sparse": tuple(SPARSE)}
    assert ds.summary["protocols"]["sparse"]["not_kept"] == {"out_of_order": 1}


def test_resume_continues_and_matches_an_uninterrupted_write(tmp_path):
    eps = [make_episode(i) for i in range(7)]
    target = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="killed"):
        with DatasetWriter(target, name="toy", resume=True) as w:
            for e in eps[:3]:
                w.add(e)
            raise RuntimeError("killed")
    assert not target.exists()
    staging = tmp_path / ".ds.incomplete"
    assert staging.is_dir()
    with pytest.raises(DatasetError, match="unfinished write exists"):
        EpisodeDataset.open(target)
    with pytest.raises(DatasetError, match="pass resume=True"):
        DatasetWriter(target, name="toy")
    with pytest.raises(DatasetError, match="field 'split_seed' was 0 when the write started but is 3"):
        DatasetWriter(target, name="toy", resume=True, split_seed=3)
    # A process killed mid-episode leaves a torn manifest line and an unreferenced file.
    with open(staging / "manifest.jsonl", "a") as f:
        f.write('{"file": "episodes/00000003.arr')
    (staging / "episodes" / "00000003.array_record.tmp").write_bytes(b"garbage")
    w = DatasetWriter(target, name="toy", resume=True)
    assert len(w) == 3 and "ep002" in w and "ep003" not in w
    assert sorted(os.listdir(staging / "episodes")) == [f"{i:08d}.array_record" for i in range(3)]
    for e in eps:
        if e.episode_id not in w:
            w.add(e)
    w.close()
    assert not staging.exists()
    resumed = EpisodeDataset.open(target, quiet=True)
    straight = EpisodeDataset.open(write_dataset(eps, tmp_path / "straight", name="toy"), quiet=True)
    assert resumed.summary == straight.summary
    for i in range(len(eps)):
        assert_same(resumed.episode(i), eps[i])
        assert resumed.metadata(i) == straight.metadata(i)


def test_failed_or_abandoned_write_leaves_nothing_that_opens(tmp_path):
    with pytest.raises(ValueError, match="boom"):
        with DatasetWriter(tmp_path / "ds", name="toy") as w:
            w.add(make_episode(0))
            raise ValueError("boom")
    assert not (tmp_path / "ds").exists() and not (tmp_path / ".ds.incomplete").exists()
    w = DatasetWriter(tmp_path / "ds2", name="toy")  # never closed: a killed process
    w.add(make_episode(0))
    del w
    assert not (tmp_path / "ds2").exists()
    with pytest.raises(DatasetError, match="no dataset here"):
        EpisodeDataset.open(tmp_path / "ds2")
    # A directory without the index does not open as a dataset either.
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "dataset_info.json").write_text("{}")
    with pytest.raises(DatasetError, match="not a complete sarm_jax.rlds dataset, features.json is missing"):
        EpisodeDataset.open(tmp_path / "half")


def test_overwrite_replaces_a_finished_dataset(tmp_path):
    path = write_dataset([make_episode(i) for i in range(3)], tmp_path / "ds", name="toy")
    with pytest.raises(DatasetError, match="already holds a complete dataset; pass overwrite=True"):
        DatasetWriter(path, name="toy")
    write_dataset([make_episode(i) for i in range(5)], path, name="toy", overwrite=True)
    reader = EpisodeDataset.open(path, quiet=True)
    assert len(reader) == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ds.lock", "ds"]  # the lock file stays
    # Not replaced while another process has it open: refused in one line, the dataset kept.
    proc, go = reader_process(path)
    with pytest.raises(DatasetError, match=rf"^{path}: the dataset is open for reading by another process"):
        write_dataset([make_episode(i) for i in range(2)], path, name="toy", overwrite=True)
    assert reader.episode(4).episode_id == make_episode(4).episode_id
    go.set()
    proc.join(30)
    write_dataset([make_episode(i) for i in range(2)], path, name="toy", overwrite=True)  # this process's reader: its own
    assert len(EpisodeDataset.open(path, quiet=True)) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ds.lock", "ds"]


def test_bad_input_errors_name_episode_and_field(tmp_path):
    w = DatasetWriter(tmp_path / "ds", name="toy", protocols={"sparse": SPARSE})
    w.add(make_episode(0))
    cases = [
        (make_episode(1, cameras=("top",)), r"episode 'ep001', field 'images': has cameras \['top'\], the dataset has \['top', 'left_wrist'\]"),
        (make_episode(1, hw=(8, 6)), r"episode 'ep001', field 'images/top': frames are 8x6, the dataset's are 8x8"),
        (make_episode(1, state=4), r"episode 'ep001', field 'joint_state': has 4 dims, the dataset has 3"),
        (make_episode(1, action=5), r"episode 'ep001', field 'action': has 5 dims, the dataset has 2"),
        (make_episode(0), r"episode 'ep000' was already written"),
        (make_episode(1, annotations={"dense": [("a", 0, 3)]}),
         r"episode 'ep001', field 'annotations': protocol\(s\) \['dense'\] are not among the writer's protocols \['sparse'\]"),
    ]
    for ep, msg in cases:
        with pytest.raises(DatasetError, match=msg):
            w.add(ep)
    bad = make_episode(2)
    bad.action = bad.action[:5]
    with pytest.raises(DatasetError, match=r"episode 'ep002', field 'action': expected \[10, A\]"):
        w.add(bad)
    with pytest.raises(DatasetError, match="expects an Episode, got dict"):
        w.add({"episode_id": "x"})
    w.abort()
    with pytest.raises(DatasetError, match="dataset name 'My-Data'"):
        DatasetWriter(tmp_path / "x", name="My-Data")
    with pytest.raises(DatasetError, match="image_format 'webp'"):
        DatasetWriter(tmp_path / "x", name="toy", image_format="webp")
    with pytest.raises(DatasetError, match=r"no episodes were added"):
        DatasetWriter(tmp_path / "empty", name="toy").close()
    ds = EpisodeDataset.open(write_dataset([make_episode(0), make_episode(1)], tmp_path / "ok", name="toy"), quiet=True)
    with pytest.raises(DatasetError, match=r"episode index 2 out of range \[0, 2\)"):
        ds.episode(2)
    with pytest.raises(DatasetError, match="unknown split 'test'"):
        ds.split("test")


def test_corrupt_record_names_file_and_episode(tmp_path):
    path = write_dataset([make_episode(i) for i in range(3)], tmp_path / "ds", name="toy")
    index = json.loads((path / rlds.INDEX_FILE).read_text())
    index["episodes"][0]["num_frames"] = 11  # index and record disagree
    (path / rlds.INDEX_FILE).write_text(json.dumps(index))
    with pytest.raises(DatasetError, match=r"sarm_index.json: contents differ from those written"):
        EpisodeDataset.open(path, quiet=True)
    # As if the writer itself had recorded the bad index: the record check still catches it.
    manifest = json.loads((path / rlds.FILES_MANIFEST).read_text())
    manifest["files"][rlds.INDEX_FILE] = rlds.digests.file_record(path / rlds.INDEX_FILE)
    (path / rlds.FILES_MANIFEST).write_text(json.dumps(manifest))
    ds = EpisodeDataset.open(path, quiet=True)
    with pytest.raises(DatasetError, match=r"episode 'ep000' \(index 0, \w+ record \d\): camera 'top' has 10 frames, the index says 11"):
        ds.episode(0)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_streaming_memory_does_not_grow_with_episodes_read(tmp_path):
    # 40 episodes of 300 KB of pixels each: holding on to the episodes read would add 12 MB a pass.
    eps = (make_episode(i, t=25, hw=(64, 64)) for i in range(40))
    ds = EpisodeDataset.open(write_dataset(eps, tmp_path / "ds", name="toy", shard_bytes=2**20), quiet=True)

    def one_pass():
        total = 0
        for i in range(len(ds)):
            total += int(ds.episode(i).images["top"][0, 0, 0, 0])
        return total

    one_pass()
    tracemalloc.start()
    base_py, base_rss = tracemalloc.get_traced_memory()[0], _rss_bytes()
    for _ in range(3):
        one_pass()
    grown_py, grown_rss = tracemalloc.get_traced_memory()[0] - base_py, _rss_bytes() - base_rss
    tracemalloc.stop()
    assert grown_py < 256 * 1024, grown_py
    assert grown_rss < 6 * 2**20, grown_rss


def test_damaged_record_contents_name_the_feature(tmp_path):
    """Records that frame correctly but hold the wrong contents: each error names the episode and
    the feature, and says what was expected."""
    from tensorflow_datasets.proto import tf_example_pb2

    path = write_dataset([make_episode(0)], tmp_path / "ds", name="toy")
    ds = EpisodeDataset.open(path, quiet=True)
    m = ds._episodes[0]
    raw = ds._sources[m["split"]][m["split_index"]]
    ep = ds.episode(0)
    assert not ep.images["top"].flags.writeable  # a view into the record
    meta = dict(m, annotations={}, mistakes=[], tags={})
    ex = tf_example_pb2.Example.FromString(raw)
    frames = ex.features.feature["steps/observation/image_top"].bytes_list.value
    frames[1] = frames[1][:-3]  # one short frame
    with pytest.raises(DatasetError, match=r"ep000.*camera 'top' holds \d+ bytes in frames of unequal size, "
                                           r"expected 10 frames of \d+x\d+x3"):
        rlds._deserialize(ex.SerializeToString(), ds.schema, meta, "ep000")
    ex = tf_example_pb2.Example.FromString(raw)
    frames = ex.features.feature["steps/observation/image_top"].bytes_list.value
    for k in range(len(frames)):
        frames[k] = frames[k][:-3]  # every frame short by the same amount
    with pytest.raises(DatasetError, match=r"ep000.*camera 'top' holds \d+ bytes in frames of \d+ bytes, "
                                           r"expected 10 frames of \d+x\d+x3"):
        rlds._deserialize(ex.SerializeToString(), ds.schema, meta, "ep000")
    ex = tf_example_pb2.Example.FromString(raw)
    del ex.features.feature["steps/action"]
    with pytest.raises(DatasetError, match="ep000: the record has no feature 'steps/action'"):
        rlds._deserialize(ex.SerializeToString(), ds.schema, meta, "ep000")
    ex = tf_example_pb2.Example.FromString(raw)
    ex.features.feature["steps/timestamp"].ClearField("float_list")
    ex.features.feature["steps/timestamp"].bytes_list.value.append(b"x")
    with pytest.raises(DatasetError, match="feature 'steps/timestamp' is not a float list"):
        rlds._deserialize(ex.SerializeToString(), ds.schema, meta, "ep000")
    with pytest.raises(DatasetError, match="ep000: the record is not a tf.Example"):
        rlds._deserialize(raw[:-5], ds.schema, meta, "ep000")
