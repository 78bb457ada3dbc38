"""Frozen-embedding cache: built once, reused, resumed after an interruption, decoded and batched
by the path each machine takes.

The encoder is a tiny random CLIP (32x32 images) so every cached value can be checked against a
direct encode.  Most tests use an in-memory dataset with EpisodeDataset's reading API; one runs
on a real RLDS dataset written by `sarm_jax.data.rlds`.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import transformers

from sarm_jax.data import embeddings as E
from sarm_jax.data import store_lock
from sarm_jax.data.episode import Episode
from sarm_jax.models import clip as C

pytestmark = pytest.mark.compile_bound

S = 32  # image side (the tiny tower's input size: no resize)


@pytest.fixture(scope="module")
def encoder():
    cfg = transformers.CLIPConfig(
        text_config=dict(vocab_size=99, hidden_size=16, intermediate_size=24, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=12, eos_token_id=1),
        vision_config=dict(hidden_size=16, intermediate_size=24, num_hidden_layers=1, num_attention_heads=2,
                           image_size=S, patch_size=16),
        projection_dim=8,
    )
    enc = C.CLIPEncoder.random(cfg, seed=0)
    enc.tokenizer = _CharTokenizer()
    return enc


class _CharTokenizer:
    """Enough of a transformers tokenizer for the cache tests: ids = bos, chars, eos, pad."""

    def __call__(self, texts, padding, truncation, max_length, return_tensors):
        ids = np.ones((len(texts), max_length), np.int64)
        for r, t in enumerate(texts):
            row = [0] + [2 + (ord(ch) % 90) for ch in t][: max_length - 2] + [1]
            ids[r, : len(row)] = row
        return {"input_ids": ids}


def _episode(eid: str, t: int, seed: int, task="lift the cube", wrist=True) -> Episode:
    rng = np.random.default_rng(seed)
    images = {"top": rng.integers(0, 256, (t, S, S, 3), dtype=np.uint8)}
    if wrist:
        images["left_wrist"] = rng.integers(0, 256, (t, S, S, 3), dtype=np.uint8)
    return Episode(episode_id=eid, task=task, fps=10.0, images=images,
                   joint_state=rng.normal(size=(t, 3)).astype(np.float32), action=np.zeros((t, 2), np.float32),
                   annotations={"sparse": [("lift", 0, t - 1)]})


class _Dataset:
    """In-memory stand-in with EpisodeDataset's reading API; counts decodes."""

    def __init__(self, path: Path, episodes: list[Episode]):
        self.path, self.episodes, self.decoded = path, episodes, []

    def __len__(self):
        return len(self.episodes)

    def metadata(self, i):
        return {"index": i, **self.episodes[i].metadata(), "split": "train"}

    def episode(self, i):
        self.decoded.append(self.episodes[i].episode_id)
        return self.episodes[i]


def _eps():
    return [_episode("a", 5, 1), _episode("b", 7, 2, wrist=False), _episode("c", 3, 3, task="open the drawer")]


def _check_values(cache, ds, encoder):
    for ep in ds.episodes:
        for cam in cache.cameras:
            got = np.asarray(cache.episode_frames(ep.episode_id, cam), np.float32)
            if cam in ep.images:
                want = np.asarray(encoder.encode_images(ep.images[cam]), np.float32)
                np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3)  # float16 storage
                assert cache.has_camera(ep.episode_id, cam)
            else:
                assert (got == 0).all() and not cache.has_camera(ep.episode_id, cam)
        np.testing.assert_array_equal(cache.episode_joint_state(ep.episode_id), ep.joint_state)


def test_build_values_texts_and_noop_rebuild(tmp_path, encoder):
    ds = _Dataset(tmp_path / "ds", _eps())
    cache = E.build_cache(ds, encoder, batch_size=4, progress=False)  # batches span episodes
    assert cache.directory == (tmp_path / "ds.embeddings" / encoder.fingerprint()).resolve()
    assert cache.cameras == ("top", "left_wrist") and cache.dim == 8
    assert cache.frames["top"].dtype == np.float16 and cache.frames["top"].shape == (15, 8)
    assert isinstance(cache.frames["top"], np.memmap)
    _check_values(cache, ds, encoder)
    assert cache.texts[:2] == ("lift the cube", "open the drawer")
    assert len(cache.texts) == 2 + len(E.DEFAULT_WRONG_INSTRUCTIONS)
    want = np.asarray(encoder.encode_texts(["open the drawer", "turn on the faucet"]), np.float32)
    got = cache.text_embeddings(["open the drawer", "turn on the faucet"]).astype(np.float32)
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3)
    assert cache.build_stats["encoded_frames"] == 15 and cache.build_stats["frames_per_s"] > 0
    assert not list((tmp_path / "ds.embeddings").glob(".*.incomplete"))  # no staging left behind
    assert os.listdir(store_lock.versions_dir(tmp_path / "ds.embeddings" / encoder.fingerprint())) == [
        cache.directory.name]

    ds.decoded.clear()
    again = E.build_cache(ds, encoder, batch_size=4, progress=False)
    assert ds.decoded == [] and again.directory == cache.directory
    more = E.build_cache(ds, encoder, batch_size=4, progress=False, texts=["fold the shirt"])
    assert ds.decoded == [] and more.texts[-1] == "fold the shirt"
    np.testing.assert_array_equal(more.text_embeddings(["open the drawer"]), cache.text_embeddings(["open the drawer"]))
    with pytest.raises(E.EmbeddingCacheError, match="1 text\\(s\\) are not cached, e.g. 'wave'"):
        more.text_embeddings(["wave"])


def test_rebuild_encodes_only_missing_or_stale(tmp_path, encoder):
    eps = _eps()
    ds = _Dataset(tmp_path / "ds", eps)
    first = E.build_cache(ds, encoder, batch_size=4, progress=False)
    before_a = np.array(first.episode_frames("a", "top"))
    eps[1] = dataclasses.replace(eps[1], task="lift the red cube")  # metadata change: stale
    eps.append(_episode("d", 4, 4))  # new episode: missing
    ds.decoded.clear()
    with pytest.raises(E.EmbeddingCacheError, match=r"2 episode\(s\) .* are missing or stale \(e\.g\. 'b'\)"):
        E.EmbeddingCache.open_for(ds, encoder)
    cache = E.build_cache(ds, encoder, batch_size=4, progress=False)
    assert sorted(ds.decoded) == ["b", "d"]
    assert cache.build_stats["reused_episodes"] == 2 and cache.build_stats["encoded_frames"] == 11
    _check_values(cache, ds, encoder)
    np.testing.assert_array_equal(cache.episode_frames("a", "top"), before_a)
    assert "lift the red cube" in cache.texts
    assert E.EmbeddingCache.open_for(ds, encoder).directory == cache.directory

    # Same metadata, different pixels: only check_pixels notices, against the digests that an
    # earlier check_pixels build stored (without digests every episode counts as stale).
    ds.decoded.clear()
    digests = E.build_cache(ds, encoder, batch_size=4, progress=False, check_pixels=True)
    assert sorted(ds.decoded) == ["a", "b", "c", "d"] and digests.build_stats["encoded_episodes"] == 4
    rng = np.random.default_rng(9)
    eps[0].images["top"][:] = rng.integers(0, 256, eps[0].images["top"].shape, dtype=np.uint8)
    ds.decoded.clear()
    assert E.build_cache(ds, encoder, batch_size=4, progress=False).build_stats == digests.build_stats
    assert ds.decoded == []
    checked = E.build_cache(ds, encoder, batch_size=4, progress=False, check_pixels=True)
    assert sorted(ds.decoded) == ["a", "b", "c", "d"] and checked.build_stats["encoded_episodes"] == 1
    assert checked.build_stats["reused_episodes"] == 3
    _check_values(checked, ds, encoder)


class _Failing:
    """Wraps an encoder; raises on the n-th image batch (an interrupted build)."""

    def __init__(self, inner, fail_at):
        self.inner, self.fail_at, self.calls = inner, fail_at, 0
        self.embedding_dim = inner.embedding_dim

    def fingerprint(self):
        return self.inner.fingerprint()

    def encode_images(self, images, normalize=False):
        self.calls += 1
        if self.calls == self.fail_at:
            raise KeyboardInterrupt("interrupted")
        return self.inner.encode_images(images, normalize=normalize)

    def encode_texts(self, texts, normalize=False):
        return self.inner.encode_texts(texts, normalize=normalize)


def test_interrupted_build_resumes(tmp_path, encoder):
    eps = [_episode(f"e{i}", 4, 10 + i) for i in range(6)]
    ds = _Dataset(tmp_path / "ds", eps)
    with pytest.raises(KeyboardInterrupt):
        E.build_cache(ds, _Failing(encoder, fail_at=7), batch_size=4, commit_every=2, progress=False)
    root = tmp_path / "ds.embeddings"
    assert not (root / encoder.fingerprint()).exists()  # nothing half-built where readers look
    with pytest.raises(E.EmbeddingCacheError, match="no finished embedding cache here"):
        E.EmbeddingCache.open(root / encoder.fingerprint())
    ds.decoded.clear()
    cache = E.build_cache(ds, encoder, batch_size=4, progress=False)
    # 6 batches (3 episodes, 2 cameras) were committed before the 7th failed: those are skipped.
    assert ds.decoded == ["e2", "e3", "e4", "e5"] and cache.build_stats["resumed_frames"] == 8
    _check_values(cache, ds, encoder)


def test_real_rlds_dataset(tmp_path, encoder):
    rlds = pytest.importorskip("sarm_jax.data.rlds")
    eps = [_episode("x0", 6, 20), _episode("x1", 5, 21, task="open the drawer")]
    path = rlds.write_dataset(eps, tmp_path / "sim", name="sim")
    ds = rlds.EpisodeDataset.open(path, quiet=True)
    cache = E.build_cache(ds, encoder, batch_size=4, progress=False)
    assert cache.directory == (Path(str(path) + ".embeddings") / cache.index["key"]).resolve()
    for ep in eps:
        want = np.asarray(encoder.encode_images(ep.images["left_wrist"]), np.float32)
        got = np.asarray(cache.episode_frames(ep.episode_id, "left_wrist"), np.float32)
        np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3)
    assert E.EmbeddingCache.open_for(ds, encoder).fingerprint == encoder.fingerprint()


def test_decode_plan_picks_processes_on_many_core_hosts(tmp_path, monkeypatch):
    """Worker processes on hosts of 8 cores or more (a process per two cores, 2-8) for RLDS
    datasets of 4 episodes or more when /dev/shm has room; threads otherwise (a thread per core
    but one, 2-16)."""
    rlds = pytest.importorskip("sarm_jax.data.rlds")
    from sarm_jax.data import decode_pool

    eps = [_episode("x0", 6, 20), _episode("x1", 5, 21), _episode("x2", 4, 22)]
    ds = rlds.EpisodeDataset.open(rlds.write_dataset(eps, tmp_path / "sim", name="sim"), quiet=True)
    assert [decode_pool.decode_plan(ds, 12, cpus=c) for c in (2, 7, 8, 16, 64)] == [
        ("threads", 2), ("threads", 6), ("processes", 4), ("processes", 8), ("processes", 8)]
    assert decode_pool.decode_plan(ds, 3, cpus=16) == ("threads", 15)  # too few episodes to repay a pool
    assert decode_pool.decode_plan(_Dataset(tmp_path, eps), 12, cpus=64) == ("threads", 16)  # no decode_task
    need = decode_pool._scratch_bytes(ds, 8)
    assert need == 20 * 6 * sum(3 * h * w for h, w in ds.schema.image_shapes.values())  # longest episode: 6
    monkeypatch.setattr(decode_pool, "_SHM", str(tmp_path / "no_shm"))  # a host without room on /dev/shm
    assert decode_pool.decode_plan(ds, 12, cpus=16) == ("threads", 15)


def test_process_decoding_builds_the_same_cache_and_leaves_nothing(tmp_path, encoder, monkeypatch):
    """Process decoding (workers forked from a fork server, frames passed through RAM-backed
    files), the path of many-core hosts, gives the thread-decoded cache bit for bit, removes its
    scratch files, and passes a worker's error on."""
    rlds = pytest.importorskip("sarm_jax.data.rlds")
    from sarm_jax.data import decode_pool
    from sarm_jax.data.decode_pool import ProcessDecoder

    eps = [_episode("x0", 6, 20), _episode("x1", 5, 21, task="open the drawer"), _episode("x2", 4, 22)]
    ds = rlds.EpisodeDataset.open(rlds.write_dataset(eps, tmp_path / "sim", name="sim"), quiet=True)
    built = {}
    for mode in ("threads", "processes"):
        monkeypatch.setattr(E, "decode_plan", lambda dataset, episodes, mode=mode: (mode, 2))
        built[mode] = E.build_cache(ds, encoder, root=tmp_path / mode, batch_size=4, progress=False)
        assert (built[mode].build_stats["decode"], built[mode].build_stats["prefetch"]) == (mode, 2)
    by_threads, by_processes = built["threads"], built["processes"]
    for cam in by_threads.cameras:
        np.testing.assert_array_equal(np.asarray(by_processes.frames[cam]), np.asarray(by_threads.frames[cam]))
    np.testing.assert_array_equal(np.asarray(by_processes.joint_state), np.asarray(by_threads.joint_state))
    assert by_processes.index["episodes"] == by_threads.index["episodes"]
    with ProcessDecoder(ds, 1) as pool:
        scratch = Path(pool.directory)
        got = pool.submit(2).result()
        assert got.episode_id == "x2" and set(got.images) == {"top", "left_wrist"}
        for cam in got.images:
            assert not got.images[cam].flags.writeable and got.images[cam].flags.c_contiguous
            np.testing.assert_array_equal(got.images[cam], eps[2].images[cam])
        np.testing.assert_array_equal(got.joint_state, eps[2].joint_state)
        assert list(scratch.iterdir()) == []  # the frame file is unlinked once mapped
        # A record the worker cannot read: its error, naming the episode, reaches the caller.
        path, _, schema, meta, where = ds.decode_task(0)
        bad = decode_pool._Mapped(pool._pool.submit(decode_pool._decode_to_file, path, 99, schema, meta, where,
                                                    pool.directory), pool._attacher)
        with pytest.raises(rlds.DatasetError, match="episode 'x0'.*cannot read the record"):
            bad.result()
    assert not scratch.exists()


def test_batches_joined_on_host_or_device_give_the_same_cache(tmp_path, encoder, monkeypatch):
    # batch_size 2 over 5 + 7 + 3 frames: 8 top-camera batches, most spanning two episodes or
    # padded, so the two host staging buffers are refilled while the other batch is in flight.
    ds = _Dataset(tmp_path / "ds", _eps())
    two = E.build_cache(ds, encoder, root=tmp_path / "two", batch_size=2, progress=False)
    _check_values(two, ds, encoder)
    four = E.build_cache(ds, encoder, root=tmp_path / "four", batch_size=4, progress=False)
    for cam in two.cameras:
        np.testing.assert_allclose(np.asarray(two.frames[cam], np.float32), np.asarray(four.frames[cam], np.float32),
                                   rtol=2e-3, atol=2e-3)
    # On the CPU batches are joined in the host buffer; an in-memory dataset (no decode_task)
    # decodes in threads.
    assert E._assemble_on_device() is False
    assert (two.build_stats["assemble"], two.build_stats["decode"]) == ("host", "threads")
    # The accelerators' path: the same batches joined on the device (power-of-two pieces written
    # into a zeroed batch).
    monkeypatch.setattr(E, "_assemble_on_device", lambda: True)
    for host in (two, four):
        b = 2 if host is two else 4
        dev = E.build_cache(ds, encoder, root=tmp_path / f"device{b}", batch_size=b, progress=False)
        assert dev.build_stats["assemble"] == "device"
        for cam in host.cameras:
            np.testing.assert_array_equal(np.asarray(dev.frames[cam]), np.asarray(host.frames[cam]))


def test_device_batches_join_chunks_with_few_compiles():
    join = E._DeviceBatches(8)
    rng = np.random.default_rng(0)
    chunks = [rng.integers(0, 255, (n, 2, 2, 3), np.uint8) for n in (3, 2, 1)]  # 6 of 8 rows, then padding
    got = np.asarray(join(chunks))
    want = np.zeros((8, 2, 2, 3), np.uint8)
    want[:6] = np.concatenate(chunks)
    np.testing.assert_array_equal(got, want)
    pair = [chunks[0][:1], chunks[1]]
    np.testing.assert_array_equal(np.asarray(join(pair))[:3], np.concatenate(pair))
    assert join._write._cache_size() == 2  # piece lengths 1 and 2 so far: one compile each
