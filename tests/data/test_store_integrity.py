"""Derived stores never serve wrong data: each store is damaged as a user's disk or
an interrupted run would damage it (same-size garbage, a NaN row, zeroed or truncated files,
an older format, a kill mid-build), then opened or rebuilt.  Every case must name the file in
one line and either refuse or rebuild to exactly the values of a clean build."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from sarm_jax.data import digests, rlds, store_lock
from sarm_jax.data import embeddings as E
from sarm_jax.data.frame_store import FrameStore, FrameStoreError
from test_embeddings import _Dataset, _episode, _eps, _Failing, encoder  # noqa: F401  (module fixture)

pytestmark = pytest.mark.compile_bound


def _lines(err: str, needle: str) -> list[str]:
    return [line for line in err.splitlines() if needle in line]


def _arrays(cache: E.EmbeddingCache) -> dict[str, np.ndarray]:
    out = {f"frames_{c}": np.array(cache.frames[c]) for c in cache.cameras}
    out["joint_state"] = np.array(cache.joint_state)
    out["texts"] = cache.text_embeddings(cache.texts)
    return out


def _assert_same(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


# --------------------------------------------------------------------------------------------
# Embedding cache


def _garbage(path: Path) -> None:  # same size, every byte of the last 40 changed
    raw = bytearray(path.read_bytes())
    raw[-40:] = bytes(b ^ 0x5A for b in raw[-40:])
    path.write_bytes(bytes(raw))


def _nan_row(path: Path) -> None:
    a = np.load(path, mmap_mode="r+")
    a[3] = np.nan
    a.flush()


def _zero_rows(path: Path) -> None:  # header kept: still a valid .npy of the same shape
    a = np.load(path, mmap_mode="r+")
    a[:] = 0
    a.flush()


def _truncate(path: Path) -> None:
    os.truncate(path, path.stat().st_size - 100)


DAMAGE = {"garbage": ("frames_top.npy", _garbage), "nan_row": ("frames_left_wrist.npy", _nan_row),
          "zeroed": ("joint_state.npy", _zero_rows), "truncated": ("frames_top.npy", _truncate),
          "texts": ("texts.npy", _garbage)}


@pytest.fixture(scope="module")
def clean_cache(encoder, tmp_path_factory):  # noqa: F811
    root = tmp_path_factory.mktemp("clean")
    ds = _Dataset(root / "ds", _eps())
    return E.build_cache(ds, encoder, batch_size=4, progress=False)


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_cache_is_named_refused_and_rebuilt(damage, clean_cache, encoder, tmp_path, capsys):  # noqa: F811
    want = _arrays(clean_cache)
    ds = _Dataset(tmp_path / "ds", _eps())
    directory = E.default_cache_root(ds.path) / clean_cache.index["key"]
    shutil.copytree(clean_cache.directory, directory)
    name, hurt = DAMAGE[damage]
    hurt(directory / name)
    with pytest.raises(E.EmbeddingCacheError, match=rf"^{directory / name}: "):
        E.EmbeddingCache.open(directory)
    with pytest.raises(E.EmbeddingCacheError, match=rf"{name}: .*; run build_cache to rebuild it$"):
        E.EmbeddingCache.open_for(ds, encoder)
    capsys.readouterr()
    cache = E.build_cache(ds, encoder, batch_size=4, progress=False)
    (line,) = _lines(capsys.readouterr().err, str(directory))
    assert line.startswith(f"{directory / name}: ") and line.endswith("; rebuilding the embedding cache")
    assert sorted(ds.decoded) == ["a", "b", "c"]  # nothing of the damaged cache was reused
    _assert_same(_arrays(E.EmbeddingCache.open(directory)), want)
    _assert_same(_arrays(cache), want)


def test_cache_of_the_older_format_is_rebuilt(clean_cache, encoder, tmp_path, capsys):  # noqa: F811
    ds = _Dataset(tmp_path / "ds", _eps())
    directory = E.default_cache_root(ds.path) / clean_cache.index["key"]
    shutil.copytree(clean_cache.directory, directory)
    index = json.loads((directory / E.INDEX_FILE).read_text())
    index["format_version"] = 1
    del index["files"]
    (directory / E.INDEX_FILE).write_text(json.dumps(index))
    capsys.readouterr()
    cache = E.build_cache(ds, encoder, batch_size=4, progress=False)
    (line,) = _lines(capsys.readouterr().err, str(directory))
    assert "got sarm_jax.embeddings v1 (written by an older sarm_jax, without file digests)" in line
    assert sorted(ds.decoded) == ["a", "b", "c"]
    _assert_same(_arrays(cache), _arrays(clean_cache))


def test_texts_added_later_keep_the_cache_checkable(clean_cache, encoder, tmp_path, monkeypatch):  # noqa: F811
    ds = _Dataset(tmp_path / "ds", _eps())
    directory = E.default_cache_root(ds.path) / clean_cache.index["key"]
    shutil.copytree(clean_cache.directory, directory)
    # A crash after the new texts file but before the index: the old index and file still match.
    real = E.atomic_write_json
    monkeypatch.setattr(E, "atomic_write_json", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        E.build_cache(ds, encoder, batch_size=4, progress=False, texts=["fold the shirt"])
    monkeypatch.setattr(E, "atomic_write_json", real)
    assert E.EmbeddingCache.open(directory).texts == clean_cache.texts
    more = E.build_cache(ds, encoder, batch_size=4, progress=False, texts=["fold the shirt"])
    assert ds.decoded == [] and more.texts[-1] == "fold the shirt"
    n = len(clean_cache.texts) + 1
    assert more.texts_file == f"texts_{n}.npy" and not (directory / E.TEXTS_FILE).exists()
    reopened = E.EmbeddingCache.open(directory)  # every file, the new texts one included, checks out
    np.testing.assert_array_equal(reopened.text_embeddings(clean_cache.texts), clean_cache.text_embeddings(clean_cache.texts))
    assert E.build_cache(ds, encoder, batch_size=4, progress=False, texts=["fold the shirt"]).unchanged


@pytest.mark.parametrize("damage", ["rows", "truncated"])
def test_interrupted_build_resumes_only_what_still_matches(damage, clean_cache, encoder, tmp_path, capsys):  # noqa: F811
    eps = [_episode(f"e{i}", 4, 10 + i) for i in range(6)]
    clean = E.build_cache(_Dataset(tmp_path / "clean", eps), encoder, batch_size=4, progress=False)
    ds = _Dataset(tmp_path / "ds", eps)
    with pytest.raises(KeyboardInterrupt):  # killed mid-build: e0..e2 committed
        E.build_cache(ds, _Failing(encoder, fail_at=7), batch_size=4, commit_every=2, progress=False)
    staging = E.default_cache_root(ds.path) / f".{encoder.fingerprint()}.incomplete"
    if damage == "rows":
        a = np.load(staging / "frames_top.npy", mmap_mode="r+")
        a[1] = np.nan  # a row of e0
        a.flush()
        expect, decoded = f"{staging}: the staged rows of 1 episode(s) (e.g. 'e0') differ", ["e0", "e2", "e3", "e4", "e5"]
    else:
        _truncate(staging / "frames_top.npy")
        expect, decoded = f"{staging / 'frames_top.npy'}: unreadable", [f"e{i}" for i in range(6)]
    capsys.readouterr()
    ds.decoded.clear()
    cache = E.build_cache(ds, encoder, batch_size=4, progress=False)
    (line,) = _lines(capsys.readouterr().err, str(staging))
    assert line.startswith(expect)
    assert ds.decoded == decoded
    _assert_same(_arrays(cache), _arrays(clean))


# --------------------------------------------------------------------------------------------
# Frame stores (what labelling and training read for state and pixel encoders)


def _rlds(tmp_path: Path, name: str = "ds", seed: int = 0) -> rlds.EpisodeDataset:
    eps = [_episode(f"x{i}", 5 + i, seed + i, wrist=False) for i in range(3)]
    return rlds.EpisodeDataset.open(rlds.write_dataset(eps, tmp_path / name, name="toy", overwrite=True), quiet=True)


def _store_values(store: FrameStore) -> dict[str, np.ndarray]:
    rows = store.flat_index(store.episode_ids, np.zeros((3, 1), np.int64) + [[0]])
    out = {"state_all": np.array(store.joint_state), **{c: np.array(p) for c, p in store.pixels.items()}}
    out["gathered"] = store.gather(rows, tuple(store.pixels))["state"]
    return out


def _open_store_for_labelling(ds):
    """The frame store labelling opens for a model with a pixel encoder (`reward.data.open_store`)."""
    import ml_collections

    from sarm_jax.reward.data import open_store

    cfg = ml_collections.ConfigDict({"encoder": {"kind": "conv", "image_size": None},
                                     "data": {"cameras": ["top"], "cache_dir": ""}})
    return open_store(cfg, ds, "label_ds")


@pytest.mark.parametrize("damage", ["zeroed", "truncated", "garbage", "older"])
def test_damaged_frame_store_is_named_and_rebuilt(damage, tmp_path, capsys):
    ds = _rlds(tmp_path)
    clean = _store_values(FrameStore.build(ds, tmp_path / "clean", cameras=("top",)))
    store = _open_store_for_labelling(ds)
    root, link = store.root, ds.path / "frame_store_label_ds_top_native"
    assert link.resolve() == root and root.parent == store_lock.versions_dir(link)
    name = {"zeroed": "joint_state.npy", "truncated": "pixels_top.npy", "garbage": "pixels_top.npy",
            "older": "index.json"}[damage]
    if damage == "zeroed":
        _zero_rows(root / name)
    elif damage == "truncated":
        _truncate(root / name)
    elif damage == "garbage":
        _garbage(root / name)
    else:
        index = json.loads((root / name).read_text())
        del index["format_version"], index["files"]
        (root / name).write_text(json.dumps(index))
    with pytest.raises(FrameStoreError, match=rf"^{root / name}: "):
        FrameStore(root)
    capsys.readouterr()
    rebuilt = _open_store_for_labelling(ds)
    (line,) = _lines(capsys.readouterr().err, str(root))
    assert line.startswith(f"{root / name}: ") and line.endswith("; rebuilding the frame store")
    if damage == "older":
        assert "written without file digests" in line
    _assert_same(_store_values(rebuilt), clean)
    _assert_same(_store_values(FrameStore(link)), clean)
    assert rebuilt.root != root and root.is_dir()  # a new version; the old one kept for `store`


def test_frame_store_of_a_regenerated_dataset_is_rebuilt(tmp_path, capsys):
    store = FrameStore.build(_rlds(tmp_path), tmp_path / "store")
    ds = _rlds(tmp_path, seed=50)  # same ids and lengths, other joint states
    rebuilt = FrameStore.build(ds, tmp_path / "store")
    np.testing.assert_array_equal(np.array(rebuilt.joint_state), np.concatenate([ds.episode(i).joint_state for i in range(3)]))
    assert not np.array_equal(np.array(rebuilt.joint_state), np.array(store.joint_state))


# --------------------------------------------------------------------------------------------
# RLDS datasets


def _shard(path: Path) -> Path:
    return next(p for p in sorted(path.iterdir()) if "-train.array_record-" in p.name)


def test_damaged_dataset_is_named_and_no_record_is_served_wrong(tmp_path):
    ds = _rlds(tmp_path)
    path = ds.path
    files = json.loads((path / rlds.FILES_MANIFEST).read_text())["files"]
    assert set(files) == {p.name for p in path.iterdir()} - {rlds.FILES_MANIFEST}
    assert all(files[p.name] == digests.file_record(p) for p in path.iterdir() if p.name in files)
    assert rlds.is_complete(path) and rlds.is_complete(path, contents=True)
    want = [ds.episode(i) for i in range(len(ds))]

    shard = _shard(path)
    raw = bytearray(shard.read_bytes())
    at = len(raw) // 10  # inside the first record (the file's tail is block padding)
    raw[at:at + 64] = bytes(b ^ 0xFF for b in raw[at:at + 64])  # same size
    shard.write_bytes(bytes(raw))
    with pytest.raises(rlds.DatasetError, match=rf"^{shard}: contents differ .*; re-import or regenerate the dataset$"):
        rlds.EpisodeDataset.open(path, quiet=True, contents=True)
    with pytest.raises(rlds.DatasetError, match=rf"^{shard}: contents differ .*; delete {path} \(or write it with overwrite=True\)"):
        rlds.is_complete(path, contents=True)
    # Without hashing the shards, array_record's own chunk hashes stop every damaged record.
    lazy = rlds.EpisodeDataset.open(path, quiet=True)
    served = 0
    for i in range(len(lazy)):
        try:
            ep = lazy.episode(i)
        except rlds.DatasetError as e:
            assert "cannot read the record" in str(e) and f"episode {want[i].episode_id!r}" in str(e)
            continue
        np.testing.assert_array_equal(ep.joint_state, want[i].joint_state)
        np.testing.assert_array_equal(ep.images["top"], want[i].images["top"])
        served += 1
    assert served < len(lazy)

    os.truncate(shard, shard.stat().st_size - 10)
    with pytest.raises(rlds.DatasetError, match=rf"^{shard}: \d+ bytes, but \d+ were written"):
        rlds.EpisodeDataset.open(path, quiet=True)
    (path / rlds.FILES_MANIFEST).unlink()
    with pytest.raises(rlds.DatasetError, match=r"sarm_files.json: missing \(a dataset written by an older sarm_jax"):
        rlds.EpisodeDataset.open(path, quiet=True)
    # A resumable generator neither skips such a dataset nor silently replaces it.
    with pytest.raises(rlds.DatasetError, match=r"sarm_files.json: missing .*; delete .* to rebuild it$"):
        rlds.DatasetWriter(path, name="toy", resume=True)


def test_dataset_metadata_edits_are_caught_at_open(tmp_path):
    path = _rlds(tmp_path).path
    summary = path / rlds.SUMMARY_JSON
    text = summary.read_text()
    assert '"episodes": 3' in text
    summary.write_text(text.replace('"episodes": 3', '"episodes": 7'))  # same size
    with pytest.raises(rlds.DatasetError, match=rf"^{summary}: contents differ"):
        rlds.EpisodeDataset.open(path, quiet=True)


# --------------------------------------------------------------------------------------------
# Progress labels (whole-dataset labelling's output, read back by RA-BC and label_progress)


def test_label_files_are_checked_when_read(tmp_path):
    from sarm_jax.data.progress import LabelFileError, read_progress, write_progress

    ds = _rlds(tmp_path)
    rng = np.random.default_rng(0)
    arrays = {"episode_ids": np.array(ds.episode_ids), "offsets": np.array([0, 5, 11, 18]),
              "progress_sparse": rng.random(18).astype(np.float32)}
    path = write_progress(tmp_path / "labels" / "sarm.npz", arrays, ds, {"model": "sarm"})
    got = read_progress(path, ds)
    _assert_same(got, arrays)
    assert issubclass(LabelFileError, rlds.DatasetError)  # launch.py prints it as one line

    fix = r"; label the dataset again \(configs/label_progress.py\)$"
    good = path.read_bytes()
    path.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))  # same size
    with pytest.raises(LabelFileError, match=rf"^{path}: contents differ from those written .*{fix}"):
        read_progress(path)
    path.write_bytes(good[:-7])
    with pytest.raises(LabelFileError, match=rf"^{path}: {len(good) - 7} bytes, but {len(good)} were written{fix}"):
        read_progress(path)
    # A relabelling killed between the npz and its json: the new npz never matches the old json.
    from sarm_jax.fileio import atomic_write_bytes
    import io

    buf = io.BytesIO()
    np.savez(buf, **dict(arrays, progress_sparse=np.zeros(18, np.float32)))
    atomic_write_bytes(path, buf.getvalue())
    with pytest.raises(LabelFileError, match=rf"^{path}: "):
        read_progress(path)
    path.write_bytes(good)
    _assert_same(read_progress(path, ds), arrays)

    other = _rlds(tmp_path, name="ds", seed=40)  # the dataset was regenerated since labelling
    with pytest.raises(LabelFileError, match=rf"^{path}: labels of another version of {other.path}"):
        read_progress(path, other)
    meta = path.with_suffix(".json")
    info = json.loads(meta.read_text())
    del info["files"]
    meta.write_text(json.dumps(info))
    with pytest.raises(LabelFileError, match=rf"^{meta}: no size and digest recorded for sarm.npz"):
        read_progress(path)
    meta.unlink()
    with pytest.raises(LabelFileError, match=rf"^{meta}: unreadable"):
        read_progress(path)
