"""Derived stores shared by concurrent runs (issue 37): built once under a lock, published by
an atomic link replacement, kept for their readers.  Each case runs real processes (spawn) on
a small in-memory dataset whose episodes take a moment to read, so builds overlap."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import signal
import time
import types
from pathlib import Path

import numpy as np
import pytest

from sarm_jax.data import store_lock
from sarm_jax.data.frame_store import FrameStore, keyed_name

CTX = mp.get_context("spawn")
WAIT_LINE = "another process is building the frame store; waiting for it to finish"


class SlowDataset:
    """Enough of `EpisodeDataset` for a frame store: 4 episodes of 16x16 frames from `seed`.
    Reading an episode sleeps `delay` s and appends a line to `log` (the builds that ran);
    with `hang_at`, reading that episode touches `<log>.hung` and sleeps for a minute."""

    def __init__(self, path, log, seed=0, delay=0.0, hang_at=None):
        self.path, self.log, self.seed, self.delay, self.hang_at = Path(path), Path(log), seed, delay, hang_at
        self.schema = types.SimpleNamespace(cameras=("top",), joint_state_dim=3, image_shapes={"top": (16, 16)})
        self.content_digest = f"seed{seed}"

    def __len__(self):
        return 4

    def metadata(self, i):
        return {"episode_id": f"e{i}", "num_frames": 3 + i}

    def episode(self, i):
        if i == 0:
            with open(self.log, "a") as f:
                f.write(f"{os.getpid()}\n")
        if i == self.hang_at:
            Path(f"{self.log}.hung").touch()
            time.sleep(60)
        time.sleep(self.delay)
        rng = np.random.default_rng(self.seed * 100 + i)
        n = 3 + i
        return types.SimpleNamespace(joint_state=rng.normal(size=(n, 3)).astype(np.float32),
                                     images={"top": rng.integers(0, 256, (n, 16, 16, 3), np.uint8)})


def _digest(store: FrameStore) -> str:
    h = hashlib.sha256(np.ascontiguousarray(store.joint_state).tobytes())
    for c in sorted(store.pixels):
        h.update(np.ascontiguousarray(store.pixels[c]).tobytes())
    return h.hexdigest()


def _build(ds: SlowDataset, directory: Path, size=None, keyed=False) -> FrameStore:
    return FrameStore.build(ds, directory, cameras=("top",), image_size=size, keyed=keyed)


def _builds(log: Path) -> list[str]:
    return log.read_text().split() if log.exists() else []


def _open_and_hash(ds, directory, barrier, results):
    barrier.wait()
    store = _build(ds, directory)
    results.put((os.getpid(), _digest(store), os.fspath(store.root)))


def test_four_processes_build_one_store_once_and_read_the_same_bytes(tmp_path, capfd):
    ds = SlowDataset(tmp_path / "ds", tmp_path / "builds.log", delay=0.25)
    directory = tmp_path / "ds" / "frame_store_x"
    barrier, results = CTX.Barrier(4), CTX.Queue()
    procs = [CTX.Process(target=_open_and_hash, args=(ds, directory, barrier, results)) for _ in range(4)]
    for p in procs:
        p.start()
    got = [results.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    assert len(_builds(ds.log)) == 1  # exactly one process read the dataset
    assert len({d for _, d, _ in got}) == 1 and len({r for _, _, r in got}) == 1
    assert got[0][1] == _digest(FrameStore(directory))
    waits = [line for line in capfd.readouterr().err.splitlines() if "waiting" in line]
    assert waits and len(waits) <= 3  # at most one line from each process that did not build
    assert set(waits) == {f"{directory}: {WAIT_LINE}"}
    assert directory.is_symlink() and os.listdir(store_lock.versions_dir(directory)) == [Path(got[0][2]).name]


def test_two_image_sizes_coexist(tmp_path):
    ds = SlowDataset(tmp_path / "ds", tmp_path / "builds.log")
    base = tmp_path / "ds" / "frame_store_x"
    small = _build(ds, base, size=8, keyed=True)
    large = _build(ds, base, size=12, keyed=True)
    assert keyed_name("frame_store_x", ("top",), 8) == "frame_store_x_top_8px"
    assert sorted(p.name for p in base.parent.iterdir() if not p.name.startswith(".")) == [
        "frame_store_x_top_12px", "frame_store_x_top_8px"]
    again_small, again_large = _build(ds, base, size=8, keyed=True), _build(ds, base, size=12, keyed=True)
    assert len(_builds(ds.log)) == 2  # the second round reused both
    assert again_small.pixels["top"].shape == (18, 8, 8, 3) and again_large.pixels["top"].shape == (18, 12, 12, 3)
    assert _digest(again_small) == _digest(small) and _digest(again_large) == _digest(large)


def _build_in_child(ds, directory):
    _build(ds, directory)


def test_a_builder_killed_mid_build_is_rebuilt_by_the_next_run(tmp_path, capfd):
    ds = SlowDataset(tmp_path / "ds", tmp_path / "builds.log", hang_at=2)
    directory = tmp_path / "ds" / "frame_store_x"
    child = CTX.Process(target=_build_in_child, args=(ds, directory))
    child.start()
    deadline = time.monotonic() + 60
    while not Path(f"{ds.log}.hung").exists():
        assert time.monotonic() < deadline and child.is_alive()
        time.sleep(0.05)
    assert store_lock.is_building(directory)
    os.kill(child.pid, signal.SIGKILL)
    child.join(30)
    assert child.exitcode == -signal.SIGKILL
    assert not directory.exists()  # nothing was published
    [staged] = os.listdir(store_lock.versions_dir(directory))  # what the killed build left
    assert staged.startswith(store_lock.STAGING_PREFIX)
    assert not store_lock.is_building(directory)  # the OS released the dead builder's lock
    ds.hang_at = None
    rebuilt = _build(ds, directory)
    clean = _build(ds, tmp_path / "clean")
    assert _digest(rebuilt) == _digest(clean)
    np.testing.assert_array_equal(rebuilt.joint_state, clean.joint_state)
    assert os.listdir(store_lock.versions_dir(directory)) == [rebuilt.root.name]  # the leftover is gone
    assert "waiting" not in capfd.readouterr().err


def _hold_store(directory, opened, go, results):
    store = FrameStore(directory)
    opened.put((_digest(store), os.fspath(store.root)))
    go.wait(60)
    # Reads the mapped arrays, then opens the version again by path, checking every digest.
    results.put((_digest(store), _digest(FrameStore(store.root))))


def test_a_reader_keeps_its_store_while_it_is_rebuilt(tmp_path):
    directory = tmp_path / "ds" / "frame_store_x"
    old = _build(SlowDataset(tmp_path / "ds", tmp_path / "builds.log", seed=0), directory)
    want, old_root = _digest(old), old.root
    del old
    opened, results, go = CTX.Queue(), CTX.Queue(), CTX.Event()
    reader = CTX.Process(target=_hold_store, args=(directory, opened, go, results))
    reader.start()
    assert opened.get(timeout=60) == (want, os.fspath(old_root))
    # The dataset changed (other settings of the same store): it is rebuilt under the reader.
    new = _build(SlowDataset(tmp_path / "ds", tmp_path / "builds.log", seed=1), directory)
    assert _digest(new) != want and new.root != old_root
    assert old_root.is_dir()  # kept: the reader holds it
    assert _digest(FrameStore(directory)) == _digest(new)
    go.set()
    assert results.get(timeout=60) == (want, want)
    reader.join(30)
    assert reader.exitcode == 0
    with store_lock.exclusive(directory, "the frame store"):
        assert store_lock.collect(directory) == []
    assert not old_root.exists() and os.listdir(store_lock.versions_dir(directory)) == [new.root.name]


def test_a_version_in_use_is_kept_by_collect_and_removed_once_released(tmp_path):
    directory = tmp_path / "frame_store_x"
    first = _build(SlowDataset(tmp_path, tmp_path / "log", seed=0), directory)
    second = _build(SlowDataset(tmp_path, tmp_path / "log", seed=1), directory)
    assert first.root.is_dir() and store_lock.current_version(directory) == second.root
    with store_lock.exclusive(directory, "the frame store"):
        assert store_lock.collect(directory) == [first.root]
        del first  # its lease goes with it
        assert store_lock.collect(directory) == []
    assert os.listdir(store_lock.versions_dir(directory)) == [second.root.name]


def test_the_build_lock_is_re_entrant_in_its_process_and_exclusive_across_processes(tmp_path):
    target = tmp_path / "store"
    with store_lock.exclusive(target, "x"):
        with store_lock.exclusive(target, "x"):  # a nested builder of the same store
            assert store_lock.is_building(target)
        assert store_lock.is_building(target)
    assert not store_lock.is_building(target)
    assert store_lock.lock_file(target) == tmp_path / ".store.lock"


def lease_in_child(path, ready, go):
    """A reader in another process: leases `path`, sets `ready`, and holds it until `go`."""
    held = store_lock.lease(path)
    ready.set()
    go.wait(60)
    held.release()


def reader_process(path):
    """(process, go): a child holding a lease on `path` until `go` is set."""
    ready, go = CTX.Event(), CTX.Event()
    proc = CTX.Process(target=lease_in_child, args=(path, ready, go))
    proc.start()
    assert ready.wait(60)
    return proc, go


def test_replacing_is_refused_while_another_process_reads_in_one_line(tmp_path):
    d = tmp_path / "dataset"
    d.mkdir()
    own = store_lock.lease(d)  # this process's reader does not stop it
    assert own.path == d and store_lock.lease(d).path == d
    with store_lock.replacing(d, "the dataset"):
        pass
    proc, go = reader_process(d)
    with pytest.raises(store_lock.StoreInUseError, match=rf"^{d}: the dataset is open for reading by another process"):
        with store_lock.replacing(d, "the dataset"):
            pass
    go.set()
    proc.join(30)
    with store_lock.replacing(d, "the dataset"):
        pass
    assert store_lock.lease(tmp_path / "missing") is None


def test_listing_shows_each_store_its_size_and_the_versions_kept(tmp_path, capsys):
    from sarm_jax.data import stores

    ds_dir = tmp_path / "ds"
    ds = SlowDataset(ds_dir, tmp_path / "log")
    small = _build(ds, ds_dir / "frame_store_x", size=8, keyed=True)
    _build(ds, ds_dir / "frame_store_x", size=12, keyed=True)
    held = _build(ds, ds_dir / "frame_store_y")
    _build(SlowDataset(ds_dir, tmp_path / "log", seed=1), ds_dir / "frame_store_y")  # `held` stays as an old version
    (ds_dir / "progress").mkdir()
    (ds_dir / "progress" / "sarm.npz").write_bytes(b"0" * 100)
    (tmp_path / "ds.embeddings" / "clip-abc").mkdir(parents=True)
    (tmp_path / "ds.embeddings" / "clip-abc" / "frames_top.npy").write_bytes(b"0" * 300)
    entries = {Path(e["path"]).name: e for e in stores.list_stores(ds_dir)}
    assert list(entries) == ["frame_store_x_top_12px", "frame_store_x_top_8px", "frame_store_y", "clip-abc", "sarm.npz"]
    pixels = lambda side: 18 * side * side * 3 + 128  # noqa: E731  (rows, plus the .npy header)
    state = 18 * 3 * 4 + 128
    index = (small.root / "index.json").stat().st_size
    assert entries["frame_store_x_top_8px"]["bytes"] == pixels(8) + state + index
    assert entries["frame_store_y"]["old_versions"] == 1 and entries["frame_store_y"]["old_bytes"] == _size_of(held.root)
    assert [entries[k]["kind"] for k in ("clip-abc", "sarm.npz")] == ["embedding cache", "progress labels"]
    assert entries["clip-abc"]["bytes"] == 300 and entries["sarm.npz"]["bytes"] == 100
    assert not any(e["building"] for e in entries.values())
    assert stores.main([os.fspath(ds_dir)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 6 and out[-1].startswith("total")
    assert any(line.startswith("frame store") and line.endswith("frame_store_y, 1 old version(s) kept for readers"
                                                                  f" ({_size_of(held.root) / 1024:.1f} KiB)")
               for line in out)
    assert stores.main([os.fspath(tmp_path / "nothing")]) == 1
    assert capsys.readouterr().err.strip() == f"{tmp_path / 'nothing'}: no dataset directory here"


def _size_of(directory: Path) -> int:
    return sum(f.stat().st_size for f in directory.iterdir())
