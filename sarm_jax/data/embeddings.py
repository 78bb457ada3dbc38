"""Frozen-embedding cache: every frame of every camera encoded once, stored as float16 memmaps.

Reward-model training and labelling read embeddings from here and never run the frozen encoder
again (the public implementations re-encode every frame of every sample at every step,
DESIGN.md section 5).  Layout, beside the dataset (`<dataset>.embeddings/` by default):

    <root>/<key>/                      key = encoder fingerprint (+ "-l2" when normalised)
      index.json                       format, fingerprint, cameras, per-episode rows and keys, texts
      frames_<camera>.npy              float16 [total_frames, D], episodes back to back
      joint_state.npy                  float32 [total_frames, S] (served with the embeddings)
      texts.npy                        float16 [num_texts, D]: tasks + wrong-instruction pool

An episode's rows are valid while its key (a hash of its metadata: id, task, frames, cameras,
annotations, ...) matches the dataset; with `check_pixels=True` its pixel + joint-state digest
(stored by the last build that ran with `check_pixels=True`) must match too.  A build reuses every valid episode of the previous cache (row copies) and
encodes only the missing or stale ones.  It runs in a hidden staging directory with an
append-only progress log, committed every few batches, so an interrupted build resumes where it
stopped; the finished build replaces the old cache with two renames, so readers never see a
half-written cache.  Frames of consecutive episodes are packed into fixed-size jitted batches
(one compile per camera image shape) and the next batch is decoded while the device encodes.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from sarm_jax.data.allocator import retained_heap
from sarm_jax.data.decode_pool import DECODE_MODES, ProcessDecoder, default_decode_workers, resolve_decode
from sarm_jax.data.sampling import DEFAULT_WRONG_INSTRUCTIONS
from sarm_jax.fileio import atomic_write_bytes, atomic_write_json

FORMAT = "sarm_jax.embeddings"
FORMAT_VERSION = 1
INDEX_FILE = "index.json"
PROGRESS_FILE = "progress.jsonl"
LAYOUT_FILE = "layout.json"
TEXTS_FILE = "texts.npy"
JOINT_FILE = "joint_state.npy"
_F16_MAX = float(np.finfo(np.float16).max)
ASSEMBLE_MODES = ("auto", "host", "device")


class EmbeddingCacheError(ValueError):
    """A cache is missing, stale, malformed, or asked for something it does not hold."""


class FrameEncoder(Protocol):
    """What the cache needs of a frozen encoder (`sarm_jax.models.clip.CLIPEncoder` is one)."""

    embedding_dim: int

    def fingerprint(self) -> str: ...

    def encode_images(self, images: np.ndarray, normalize: bool = False) -> Any: ...  # uint8 [B,H,W,3] -> [B, D]

    def encode_texts(self, texts: Sequence[str], normalize: bool = False) -> Any: ...  # -> [n, D]


def default_cache_root(dataset_path: str | os.PathLike) -> Path:
    p = Path(dataset_path).absolute()
    return p.with_name(p.name + ".embeddings")


def cache_key(encoder: FrameEncoder, normalize: bool = False) -> str:
    return encoder.fingerprint() + ("-l2" if normalize else "")


def episode_key(meta: Mapping[str, Any]) -> str:
    """Hash of an episode's metadata, without its position in the dataset (index, split)."""
    m = {k: v for k, v in meta.items() if k not in ("index", "split", "split_index")}
    payload = json.dumps(m, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else list(o))
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def pixel_digest(episode) -> str:
    h = hashlib.blake2b(digest_size=16)
    for cam in sorted(episode.images):
        a = np.ascontiguousarray(episode.images[cam])
        h.update(f"{cam}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    h.update(np.ascontiguousarray(episode.joint_state, np.float32).tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# Reading


class EmbeddingCache:
    """A finished cache, memory-mapped read-only; RAM use does not depend on its size."""

    def __init__(self, directory: Path, index: dict):
        self.directory = directory
        self.index = index
        self.fingerprint: str = index["fingerprint"]
        self.dim: int = int(index["dim"])
        self.cameras: tuple[str, ...] = tuple(index["cameras"])
        self.normalize: bool = bool(index["normalize"])
        self.build_stats: dict[str, float] = dict(index.get("build_stats", {}))
        self._episodes = index["episodes"]
        self._by_id = {e["episode_id"]: i for i, e in enumerate(self._episodes)}
        self.offsets = np.array([e["offset"] for e in self._episodes], np.int64)
        self.lengths = np.array([e["num_frames"] for e in self._episodes], np.int64)
        self.frames = {c: np.load(directory / f"frames_{c}.npy", mmap_mode="r") for c in self.cameras}
        self.joint_state = np.load(directory / JOINT_FILE, mmap_mode="r")
        self.texts: tuple[str, ...] = tuple(index["texts"])
        self._text_rows = {t: i for i, t in enumerate(self.texts)}
        self._text_emb = np.load(directory / TEXTS_FILE) if self.texts else np.zeros((0, self.dim), np.float16)

    @classmethod
    def open(cls, directory: str | os.PathLike) -> "EmbeddingCache":
        directory = Path(directory)
        f = directory / INDEX_FILE
        if not f.is_file():
            raise EmbeddingCacheError(f"{directory}: no finished embedding cache here ({INDEX_FILE} is missing)")
        try:
            index = json.loads(f.read_text())
        except json.JSONDecodeError as e:
            raise EmbeddingCacheError(f"{f}: not valid JSON ({e})") from None
        if index.get("format") != FORMAT or index.get("format_version") != FORMAT_VERSION:
            raise EmbeddingCacheError(
                f"{f}: expected format {FORMAT} v{FORMAT_VERSION}, got {index.get('format')} v{index.get('format_version')}"
            )
        for name in [f"frames_{c}.npy" for c in index["cameras"]] + [JOINT_FILE]:
            if not (directory / name).is_file():
                raise EmbeddingCacheError(f"{directory}: {name} is missing")
        return cls(directory, index)

    @classmethod
    def open_for(cls, dataset, encoder: FrameEncoder, root: str | os.PathLike | None = None,
                 normalize: bool = False) -> "EmbeddingCache":
        """The cache of `encoder` for `dataset`; fails if it is missing or stale (run build_cache)."""
        root = Path(root) if root is not None else default_cache_root(dataset.path)
        cache = cls.open(root / cache_key(encoder, normalize))
        stale = cache.stale_episodes(dataset)
        if stale:
            raise EmbeddingCacheError(
                f"{cache.directory}: {len(stale)} episode(s) of {dataset.path} are missing or stale"
                f" (e.g. {stale[0]!r}); run build_cache to update it"
            )
        return cache

    def stale_episodes(self, dataset) -> list[str]:
        out = []
        for i in range(len(dataset)):
            m = dataset.metadata(i)
            j = self._by_id.get(m["episode_id"])
            if j is None or self._episodes[j]["key"] != episode_key(m):
                out.append(m["episode_id"])
        return out

    def __len__(self) -> int:
        return len(self._episodes)

    @property
    def episode_ids(self) -> list[str]:
        return [e["episode_id"] for e in self._episodes]

    def row_of(self, episode_id: str) -> int:
        try:
            return self._by_id[episode_id]
        except KeyError:
            raise EmbeddingCacheError(f"{self.directory}: no episode {episode_id!r} in the cache") from None

    def episode_frames(self, episode_id: str, camera: str) -> np.ndarray:
        """float16 [T, D] memmap view of one episode's camera."""
        if camera not in self.frames:
            raise EmbeddingCacheError(f"{self.directory}: no camera {camera!r}; cached: {self.cameras}")
        j = self.row_of(episode_id)
        return self.frames[camera][self.offsets[j]:self.offsets[j] + self.lengths[j]]

    def episode_joint_state(self, episode_id: str) -> np.ndarray:
        j = self.row_of(episode_id)
        return self.joint_state[self.offsets[j]:self.offsets[j] + self.lengths[j]]

    def has_camera(self, episode_id: str, camera: str) -> bool:
        return camera in self._episodes[self.row_of(episode_id)]["cameras"]

    def text_embeddings(self, texts: Sequence[str]) -> np.ndarray:
        """float16 [len(texts), D]; every text must have been cached."""
        missing = [t for t in texts if t not in self._text_rows]
        if missing:
            raise EmbeddingCacheError(
                f"{self.directory}: {len(missing)} text(s) are not cached, e.g. {missing[0]!r};"
                " rebuild with build_cache(..., texts=[...]) including them"
            )
        rows = np.array([self._text_rows[t] for t in texts], np.int64)
        return self._text_emb[rows] if len(rows) else np.zeros((0, self.dim), np.float16)

    def gather(self, flat_rows: np.ndarray, cameras: Sequence[str] | None = None) -> np.ndarray:
        """float16 [..., C, D] embeddings of flat frame rows (episode offset + frame index)."""
        cameras = self.cameras if cameras is None else tuple(cameras)
        for c in cameras:
            if c not in self.frames:
                raise EmbeddingCacheError(f"{self.directory}: no camera {c!r}; cached: {self.cameras}")
        flat = np.asarray(flat_rows, np.int64)
        out = np.empty(flat.shape + (len(cameras), self.dim), np.float16)
        idx = flat.reshape(-1)
        for k, c in enumerate(cameras):
            out[..., k, :] = self.frames[c][idx].reshape(flat.shape + (self.dim,))
        return out


class CachedWindowBatches:
    """A `WindowSampler`'s batches with cached embeddings, joint state and text embeddings.

    `sample(step, batch_size)` returns the sampler's dict plus
      frame_embeddings float16 [B, W, C, D] (cameras in `self.cameras` order),
      camera_mask bool [B, C] (False where an episode has no such camera; rows are zeros),
      joint_state float32 [B, W, S], text_embedding float16 [B, D].
    Shapes are fixed for a given batch size; memory is one batch.
    """

    def __init__(self, cache: EmbeddingCache, sampler, cameras: Sequence[str] | None = None):
        self.cache, self.sampler = cache, sampler
        self.cameras = cache.cameras if cameras is None else tuple(cameras)
        rows, cam_mask = [], []
        for ep in sampler.episodes:
            j = cache.row_of(ep.episode_id)
            if cache.lengths[j] != ep.num_frames:
                raise EmbeddingCacheError(
                    f"{cache.directory}: episode {ep.episode_id!r} has {cache.lengths[j]} cached frames,"
                    f" its labels have {ep.num_frames}"
                )
            rows.append(cache.offsets[j])
            cam_mask.append([cache.has_camera(ep.episode_id, c) for c in self.cameras])
        self._offsets = np.array(rows, np.int64)
        self._camera_mask = np.array(cam_mask, bool).reshape(len(rows), len(self.cameras))
        self.text_table = cache.text_embeddings(sampler.texts)

    def _attach(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        flat = self._offsets[batch["episode"]][:, None] + batch["indices"]
        batch["frame_embeddings"] = self.cache.gather(flat, self.cameras)
        batch["camera_mask"] = self._camera_mask[batch["episode"]]
        batch["joint_state"] = np.asarray(self.cache.joint_state[flat.reshape(-1)]).reshape(flat.shape + (-1,))
        batch["text_embedding"] = self.text_table[batch["text_id"]]
        return batch

    def sample(self, step: int, batch_size: int, offset: int = 0) -> dict[str, np.ndarray]:
        return self._attach(self.sampler.sample(step, batch_size, offset))

    def episode_windows(self, episode: int, frames=None) -> dict[str, np.ndarray]:
        return self._attach(self.sampler.episode_windows(episode, frames))


# --------------------------------------------------------------------------------------------
# Building


@dataclasses.dataclass
class _Pending:
    """Frames of one camera waiting for a full batch: (frames, first destination row) chunks."""

    chunks: list = dataclasses.field(default_factory=list)
    count: int = 0


def _recover(final: Path, staging: Path, trash: Path) -> None:
    """Finish a swap that a crash interrupted (staging complete, final moved away)."""
    if not final.exists() and (staging / INDEX_FILE).is_file():
        os.rename(staging, final)
    if trash.exists():
        shutil.rmtree(trash)


def _ordered_texts(metas: Sequence[Mapping], wrong: Sequence[str], extra: Sequence[str]) -> list[str]:
    tasks = sorted({m["task"] for m in metas})
    return list(dict.fromkeys([*tasks, *wrong, *extra]))


def build_cache(
    dataset,
    encoder: FrameEncoder,
    *,
    root: str | os.PathLike | None = None,
    texts: Sequence[str] = (),
    wrong_instructions: Sequence[str] = DEFAULT_WRONG_INSTRUCTIONS,
    batch_size: int = 512,
    normalize: bool = False,
    check_pixels: bool = False,
    commit_every: int = 16,
    text_batch_size: int = 64,
    progress: bool = True,
    prefetch: int | None = None,
    decode: str = "auto",
    assemble: str = "auto",
    on_episode: Callable[[EmbeddingCache, int], None] | None = None,
) -> EmbeddingCache:
    """Encode what is missing or stale and return the up-to-date cache.

    `dataset`: `EpisodeDataset`-like (`path`, `len`, `metadata(i)`, `episode(i)`).  Texts cached:
    the dataset's tasks, `wrong_instructions` (the sampler's perturbation pool) and `texts`.
    `commit_every`: encoder batches between progress commits (what an interruption can lose);
    `prefetch`: episodes decoded ahead, each in its own background thread (array_record reads
    release the GIL and records are indexed, not parsed, so threads decode in parallel; one
    thread decodes about 3,000 raw 224x224 frames/s on a 2-core CPU, slower than the GPU
    encodes); default `decode_pool.default_decode_workers`: a thread per core but one (2-16),
    a worker process per two cores (2-8).  `decode`: "threads", "processes"
    (`decode_pool.ProcessDecoder`: `prefetch` worker processes, for hosts whose decode threads
    stop scaling; RLDS `EpisodeDataset`s only), or "auto" (processes on hosts of 8 cores or
    more, `decode_pool.resolve_decode`; `build_stats["decode"]` says which ran).  `assemble`:
    where encoder batches that join episodes (or are padded) are put together: "host" copies
    the chunks into a reused staging buffer on the main thread; "device" sends each chunk as it
    lies and joins them on the device (`_DeviceBatches`); "auto" (default): "device" on GPUs,
    "host" on the CPU (`resolve_assemble`; `build_stats["assemble"]`).  `check_pixels` also
    hashes every decoded episode's pixels and joint state (about 1 GB/s per core) and stores
    the digests; under it an episode cached without a matching digest is re-encoded.
    `on_episode(view, i)`, called on the caller's thread as soon as episode i's rows are
    written (encoded, reused or resumed): work that overlaps the build, such as labelling
    finished episodes while later ones encode (`label_progress`).  `view` is a read-only
    `EmbeddingCache` of the files being built, with every episode's rows and every text; it
    reads correctly the rows of the episodes it was called for.
    The returned cache's `build_stats` holds encoded/reused frame counts, frames/s, and where
    the main thread's time went: `decode_wait_s` (waiting for decoded episodes: the decode
    threads are the limit) and `encode_s` (encoder calls and writing their results).
    """
    if decode not in DECODE_MODES:
        raise EmbeddingCacheError(f"decode={decode!r}: expected one of {DECODE_MODES}")
    if assemble not in ASSEMBLE_MODES:
        raise EmbeddingCacheError(f"assemble={assemble!r}: expected one of {ASSEMBLE_MODES}")
    if min(batch_size, commit_every, 1 if prefetch is None else prefetch) < 1:
        raise EmbeddingCacheError(
            f"batch_size, commit_every and prefetch must be >= 1, got {batch_size}, {commit_every}, {prefetch}"
        )
    t_start = time.perf_counter()
    root = Path(root) if root is not None else default_cache_root(dataset.path)
    key = cache_key(encoder, normalize)
    final, staging, trash = root / key, root / f".{key}.incomplete", root / f".{key}.old"
    root.mkdir(parents=True, exist_ok=True)
    _recover(final, staging, trash)

    metas = [dataset.metadata(i) for i in range(len(dataset))]
    if not metas:
        raise EmbeddingCacheError(f"{dataset.path}: the dataset has no episodes")
    ids = [m["episode_id"] for m in metas]
    if len(set(ids)) != len(ids):
        raise EmbeddingCacheError(f"{dataset.path}: duplicate episode ids")
    keys = [episode_key(m) for m in metas]
    cameras = sorted({c for m in metas for c in m["cameras"]}, key=_camera_order)
    all_texts = _ordered_texts(metas, wrong_instructions, texts)
    old = EmbeddingCache.open(final) if (final / INDEX_FILE).is_file() else None
    if old is not None and (old.cameras != tuple(cameras) or old.dim != encoder.embedding_dim):
        old = None  # a different camera set changes every file; rebuild from scratch

    # Nothing to encode: the old cache holds every episode with the same key at the same rows.
    if (old is not None and not check_pixels and old.episode_ids == ids
            and [e["key"] for e in old.index["episodes"]] == keys):
        missing = [t for t in all_texts if t not in old._text_rows]
        return _add_texts(old, missing, encoder, normalize, text_batch_size) if missing else old

    lengths = np.array([int(m["num_frames"]) for m in metas], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    total = int(lengths.sum())
    layout = {"key": key, "episodes": [[i, k, int(n)] for i, k, n in zip(ids, keys, lengths)],
              "cameras": cameras, "dim": int(encoder.embedding_dim), "check_pixels": bool(check_pixels)}
    layout_hash = hashlib.sha256(json.dumps(layout, sort_keys=True).encode()).hexdigest()

    # Resume a staging directory of the same layout, else start it afresh.
    done: dict[int, dict] = {}
    if staging.exists():
        try:
            same = json.loads((staging / LAYOUT_FILE).read_text())["hash"] == layout_hash
        except (OSError, json.JSONDecodeError, KeyError):
            same = False
        same = same and all((staging / f"frames_{c}.npy").is_file() for c in cameras)
        if same and (staging / PROGRESS_FILE).is_file():
            for line in (staging / PROGRESS_FILE).read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    break  # a torn last line: everything after it is recomputed
                done[int(rec["episode"])] = rec
        else:
            shutil.rmtree(staging)
    fresh = not staging.exists()
    staging.mkdir(parents=True, exist_ok=True)
    if fresh:
        atomic_write_json(staging / LAYOUT_FILE, {"hash": layout_hash, "layout": layout})

    dim = int(encoder.embedding_dim)
    mode = "w+" if fresh else "r+"
    frames = {c: np.lib.format.open_memmap(staging / f"frames_{c}.npy", mode=mode, dtype=np.float16,
                                           shape=(total, dim)) if fresh else
              np.load(staging / f"frames_{c}.npy", mmap_mode="r+") for c in cameras}
    joint: list[np.ndarray | None] = [None]
    if not fresh and (staging / JOINT_FILE).is_file():
        joint[0] = np.load(staging / JOINT_FILE, mmap_mode="r+")

    def joint_file(dim_s: int) -> np.ndarray:
        if joint[0] is None:
            joint[0] = np.lib.format.open_memmap(staging / JOINT_FILE, mode="w+", dtype=np.float32,
                                                 shape=(total, dim_s))
        if joint[0].shape[1] != dim_s:
            raise EmbeddingCacheError(f"{dataset.path}: joint_state has {dim_s} dims in one episode and"
                                      f" {joint[0].shape[1]} in another")
        return joint[0]

    progress_log = open(staging / PROGRESS_FILE, "a")
    committed: list[dict] = []

    def commit() -> None:
        if not committed:
            return
        for arr in [*frames.values(), joint[0]]:
            if arr is not None:
                arr.flush()
        for rec in committed:
            progress_log.write(json.dumps(rec) + "\n")
            done[rec["episode"]] = rec
        progress_log.flush()
        os.fsync(progress_log.fileno())
        committed.clear()

    stats = {"encoded_frames": 0, "reused_frames": 0, "resumed_frames": 0, "encoded_episodes": 0,
             "reused_episodes": 0, "decode_wait_s": 0.0, "encode_s": 0.0}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total * len(cameras), unit="frame", desc=f"embedding cache {key}", smoothing=0.1)
        bar.update(int(sum(lengths[i] for i in done)) * len(cameras))

    pending: dict[tuple, _Pending] = {}
    stats["assemble"] = assemble = resolve_assemble(assemble)
    on_device = _DeviceBatches(batch_size) if assemble == "device" else None
    staging_buffers: dict[tuple, list[np.ndarray]] = {}
    remaining: dict[int, int] = {}  # episode -> frames (over cameras) not yet written
    episode_recs: dict[int, dict] = {}
    in_flight: list[tuple[Any, str, list]] = []
    batches = [0]

    def retire(item) -> None:
        out, cam, parts = item
        emb = np.asarray(out, np.float32)
        if not np.isfinite(emb).all() or np.abs(emb).max(initial=0.0) > _F16_MAX:
            raise EmbeddingCacheError(f"encoder {key}: non-finite or float16-overflowing embeddings (camera {cam})")
        pos = 0
        for ep, dst, n in parts:
            frames[cam][dst:dst + n] = emb[pos:pos + n]
            pos += n
            remaining[ep] -= n
            if bar is not None:
                bar.update(n)
            if remaining[ep] == 0:
                committed.append(episode_recs.pop(ep))
                del remaining[ep]
                ready(ep)

    def flush_batch(shape_key: tuple, force: bool) -> None:
        p = pending[shape_key]
        while p.count >= batch_size or (force and p.count > 0):
            take, parts, chunks_out = 0, [], []
            while take < batch_size and p.chunks:
                ep, arr, dst = p.chunks[0]
                n = min(batch_size - take, len(arr))
                chunks_out.append(arr[:n])
                parts.append((ep, dst, n))
                if n == len(arr):
                    p.chunks.pop(0)
                else:
                    p.chunks[0] = (ep, arr[n:], dst + n)
                take += n
            p.count -= take
            if len(chunks_out) == 1 and take == batch_size:
                batch = chunks_out[0]  # inside one episode: no copy
            elif on_device is not None:
                batch = on_device(chunks_out)
            else:
                # Two reused staging buffers per image shape: a fresh 100+ MB array per batch
                # costs more in page faults than the copy.  A buffer is refilled only after the
                # batch that read it was retired (at most one batch stays in flight).
                bufs = staging_buffers.setdefault(
                    shape_key, [np.empty((batch_size,) + shape_key[1:], np.uint8) for _ in range(2)])
                batch = bufs[batches[0] % 2]
                pos = 0
                for chunk in chunks_out:
                    batch[pos:pos + len(chunk)] = chunk
                    pos += len(chunk)
                batch[pos:] = 0  # padding: one compiled shape per camera
            t_enc = time.perf_counter()
            out = encoder.encode_images(batch, normalize=normalize)
            in_flight.append((out[:take], shape_key[0], parts))
            # keep one batch in flight: decode/hash the next while the device works
            while len(in_flight) > 1:
                retire(in_flight.pop(0))
            stats["encode_s"] += time.perf_counter() - t_enc
            batches[0] += 1
            if batches[0] % commit_every == 0:
                commit()

    def copy_from_old(i: int, j: int) -> None:
        n = int(lengths[i])
        src = slice(int(old.offsets[j]), int(old.offsets[j]) + n)
        dst = slice(int(offsets[i]), int(offsets[i]) + n)
        for c in cameras:
            frames[c][dst] = old.frames[c][src]
        joint_file(old.joint_state.shape[1])[dst] = old.joint_state[src]
        rec = old.index["episodes"][j]
        committed.append({"episode": i, "cameras": rec["cameras"], "pixel_digest": rec.get("pixel_digest")})
        stats["reused_frames"] += n
        stats["reused_episodes"] += 1
        if bar is not None:
            bar.update(n * len(cameras))
        ready(i)

    def encode_episode(i: int, episode, digest: str | None) -> None:
        n, dst0 = int(lengths[i]), int(offsets[i])
        joint_file(episode.joint_state.shape[1])[dst0:dst0 + n] = episode.joint_state
        episode_recs[i] = {"episode": i, "cameras": list(episode.cameras), "pixel_digest": digest}
        remaining[i] = n * len(cameras)
        for c in cameras:
            if c in episode.images:
                imgs = np.asarray(episode.images[c])
                shape_key = (c,) + tuple(imgs.shape[1:])
                p = pending.setdefault(shape_key, _Pending())
                p.chunks.append((i, imgs, dst0))
                p.count += n
                flush_batch(shape_key, force=False)
            else:  # an optional camera this episode lacks: zero rows, flagged in the index
                frames[c][dst0:dst0 + n] = 0
                remaining[i] -= n
                if bar is not None:
                    bar.update(n)
        if remaining.get(i) == 0:
            committed.append(episode_recs.pop(i))
            del remaining[i]
            ready(i)
        stats["encoded_frames"] += n
        stats["encoded_episodes"] += 1

    # Texts first (small; reused from the old cache when it has them): an `on_episode` view
    # holds them from the first finished episode on.
    have = {t: e for t, e in zip(old.texts, old._text_emb)} if old is not None else {}
    todo = [t for t in all_texts if t not in have]
    have.update(zip(todo, _encode_texts(encoder, todo, normalize, text_batch_size)))
    text_arr = np.stack([have[t] for t in all_texts]) if all_texts else np.zeros((0, dim), np.float16)
    atomic_write_bytes(staging / TEXTS_FILE, _npy_bytes(text_arr.astype(np.float16)))
    view: list[EmbeddingCache | None] = [None]

    def ready(i: int) -> None:
        if on_episode is None:
            return
        if view[0] is None:  # opened once the joint-state file exists (the first episode made it)
            view[0] = EmbeddingCache(staging, {
                "fingerprint": key, "dim": dim, "cameras": cameras, "normalize": bool(normalize), "texts": all_texts,
                "episodes": [{"episode_id": ids[j], "num_frames": int(lengths[j]), "offset": int(offsets[j]),
                              "cameras": list(metas[j]["cameras"])} for j in range(len(metas))]})
        on_episode(view[0], i)

    try:
        # Plan: episodes committed by an interrupted build are done; those the old cache holds
        # under the same key are copied (after a pixel check if asked); the rest are decoded.
        reuse: dict[int, int] = {}
        for i, m in enumerate(metas):
            if i in done:
                stats["resumed_frames"] += int(lengths[i])
                continue
            j = old._by_id.get(m["episode_id"]) if old is not None else None
            if j is not None and old.index["episodes"][j]["key"] == keys[i] and int(old.lengths[j]) == lengths[i]:
                reuse[i] = j
        to_decode = [i for i in range(len(metas)) if i not in done and (i not in reuse or check_pixels)]
        for i in sorted(done):
            ready(i)
        for i, j in reuse.items():
            if not check_pixels:
                copy_from_old(i, j)
        # retained_heap: the decode buffers of one record are reused by the next (allocator.py).
        # Nothing to decode (a resumed or pixel-checked-only build): no worker processes to spawn.
        workers = prefetch or default_decode_workers("processes")
        mode = resolve_decode(decode, dataset, len(to_decode), workers) if to_decode else "threads"
        prefetch = prefetch or default_decode_workers(mode)
        stats.update(decode=mode, prefetch=prefetch)
        with retained_heap(), _decoder(dataset, mode, prefetch) as submit:
            # Decoding (array_record read + zstd) of the next episodes overlaps with encoding.
            futures = collections.deque(submit(i) for i in to_decode[:prefetch])
            for pos, i in enumerate(to_decode):
                t_wait = time.perf_counter()
                episode = futures.popleft().result()
                stats["decode_wait_s"] += time.perf_counter() - t_wait
                if pos + prefetch < len(to_decode):
                    futures.append(submit(to_decode[pos + prefetch]))
                m, n = metas[i], int(lengths[i])
                if episode.episode_id != m["episode_id"] or episode.num_frames != n:
                    raise EmbeddingCacheError(
                        f"{dataset.path}, episode {i}: record holds {episode.episode_id!r} with {episode.num_frames}"
                        f" frames, the index says {m['episode_id']!r} with {n}"
                    )
                digest = pixel_digest(episode) if check_pixels else None
                if i in reuse and digest == old.index["episodes"][reuse[i]].get("pixel_digest"):
                    copy_from_old(i, reuse[i])
                    continue
                encode_episode(i, episode, digest)
        for shape_key in list(pending):
            flush_batch(shape_key, force=True)
        while in_flight:
            retire(in_flight.pop(0))
        commit()
    finally:
        if not progress_log.closed:
            progress_log.close()
        if bar is not None:
            bar.close()

    if joint[0] is None:
        raise EmbeddingCacheError(f"{dataset.path}: no joint state was written")
    joint_dim = int(joint[0].shape[1])

    for arr in [*frames.values(), joint[0]]:
        arr.flush()
    del frames, joint
    seconds = time.perf_counter() - t_start
    stats.update(seconds=seconds, frames_per_s=stats["encoded_frames"] * len(cameras) / max(seconds, 1e-9))
    index = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "fingerprint": encoder.fingerprint(), "key": key,
        "normalize": bool(normalize), "dim": dim, "dtype": "float16", "joint_state_dim": joint_dim,
        "dataset": str(Path(dataset.path).absolute()), "cameras": cameras, "total_frames": total,
        "episodes": [
            {"episode_id": ids[i], "key": keys[i], "num_frames": int(lengths[i]), "offset": int(offsets[i]),
             "cameras": done[i]["cameras"], "pixel_digest": done[i].get("pixel_digest")}
            for i in range(len(metas))
        ],
        "texts": all_texts, "build_stats": stats,
    }
    atomic_write_json(staging / INDEX_FILE, index)
    (staging / PROGRESS_FILE).unlink()
    (staging / LAYOUT_FILE).unlink()
    if final.exists():
        os.rename(final, trash)
    os.rename(staging, final)
    if trash.exists():
        shutil.rmtree(trash)
    return EmbeddingCache.open(final)


def resolve_assemble(mode: str) -> str:
    """"auto": "device" on an accelerator backend (on an H100 host the labelling call including
    CLIP ran 8,208 frames/s steady with it against 3,901 with "host"), "host" on the CPU."""
    if mode != "auto":
        return mode
    import jax

    return "host" if jax.default_backend() == "cpu" else "device"


@contextlib.contextmanager
def _decoder(dataset, mode: str, workers: int):
    """submit(i) -> future of episode i with contiguous frames, decoded by `workers` threads or
    worker processes."""
    if mode == "processes":
        with ProcessDecoder(dataset, workers) as pool:
            yield pool.submit
    else:
        with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
            yield lambda i: pool.submit(_decode_contiguous, dataset, i)


class _DeviceBatches:
    """Encoder batches assembled on the device.  Each chunk of frames is sent as it lies in host
    memory (for process decoding, the mapped frame file: no staging copy on the main thread), in
    pieces of power-of-two lengths, each written into a zeroed batch (the padding) by one jitted
    in-place update: at most log2(batch_size) + 1 compiles, not one per split."""

    def __init__(self, batch_size: int):
        import jax

        self._batch_size, self._put, self._zeros = batch_size, jax.device_put, jax.numpy.zeros
        self._write = jax.jit(
            lambda batch, piece, at: jax.lax.dynamic_update_slice(batch, piece, (at,) + (0,) * (piece.ndim - 1)),
            donate_argnums=0)

    def __call__(self, chunks: list[np.ndarray]):
        batch = self._zeros((self._batch_size,) + chunks[0].shape[1:], chunks[0].dtype)
        at = 0
        for chunk in chunks:
            start = 0
            while start < len(chunk):
                k = 1 << ((len(chunk) - start).bit_length() - 1)
                batch = self._write(batch, self._put(chunk[start:start + k]), np.int32(at + start))
                start += k
            at += len(chunk)
        return batch


def _decode_contiguous(dataset, i: int):
    """Episode i with contiguous frames.  Datasets may return frames as strided views into their
    records; the copy an encoder's input conversion would then make on the main thread is made
    here, in the decode thread (numpy releases the GIL for it)."""
    return dataset.episode(i).make_frames_contiguous()


def _encode_texts(encoder: FrameEncoder, texts: Sequence[str], normalize: bool, batch: int) -> np.ndarray:
    out = []
    for s in range(0, len(texts), batch):
        chunk = list(texts[s:s + batch])
        padded = chunk + [""] * (batch - len(chunk))  # one compiled text shape
        emb = np.asarray(encoder.encode_texts(padded, normalize=normalize), np.float32)[:len(chunk)]
        if not np.isfinite(emb).all() or np.abs(emb).max(initial=0.0) > _F16_MAX:
            raise EmbeddingCacheError("the encoder returned non-finite or float16-overflowing text embeddings")
        out.append(emb.astype(np.float16))
    return np.concatenate(out) if out else np.zeros((0, int(encoder.embedding_dim)), np.float16)


def _add_texts(cache: EmbeddingCache, texts: Sequence[str], encoder: FrameEncoder, normalize: bool,
               batch: int) -> EmbeddingCache:
    """Append text embeddings to a finished cache.  texts.npy is replaced before index.json and
    only grows, so a crash between the two leaves a valid cache (the old index reads a prefix)."""
    emb = np.concatenate([cache._text_emb, _encode_texts(encoder, texts, normalize, batch)])
    atomic_write_bytes(cache.directory / TEXTS_FILE, _npy_bytes(emb.astype(np.float16)))
    index = dict(cache.index, texts=[*cache.texts, *texts])
    atomic_write_json(cache.directory / INDEX_FILE, index)
    return EmbeddingCache.open(cache.directory)


def _npy_bytes(arr: np.ndarray) -> bytes:
    import io

    b = io.BytesIO()
    np.save(b, arr)
    return b.getvalue()


def _camera_order(c: str) -> tuple[int, str]:
    from sarm_jax.data.episode import CAMERAS

    return (CAMERAS.index(c) if c in CAMERAS else len(CAMERAS), c)
