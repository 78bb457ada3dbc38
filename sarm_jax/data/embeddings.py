"""Frozen-embedding cache: every frame of every camera encoded once, stored as float16 memmaps.

Reward-model training and labelling read embeddings from here and never run the frozen encoder
again (the public implementations re-encode every frame of every sample at every step).  Layout, beside the dataset (`<dataset>.embeddings/` by default):

    <root>/<key>/                      key = encoder fingerprint (+ "-l2" when normalised)
      index.json                       format, fingerprint, cameras, per-episode rows and keys, texts,
                                       every other file's size and SHA-256 (`digests`)
      frames_<camera>.npy              float16 [total_frames, D], episodes back to back
      joint_state.npy                  float32 [total_frames, S] (served with the embeddings)
      texts.npy                        float16 [num_texts, D]: tasks + wrong-instruction pool
                                       (texts_<n>.npy once texts were added to a finished cache)

An episode's rows are valid while its key (a hash of its metadata: id, task, frames, cameras,
annotations, ...) matches the dataset; with `check_pixels=True` its pixel + joint-state digest
(stored by the last build that ran with `check_pixels=True`) must match too.  A build reuses every valid episode of the previous cache (row copies) and
encodes only the missing or stale ones.  It runs in a hidden staging directory with an
append-only progress log, committed every few batches, so an interrupted build resumes where it
stopped.  One process at a time builds a cache; one that wants it meanwhile waits, then uses
what was built.  A finished build is published as a new version of `<root>/<key>` (a link),
so readers never see a half-written cache, and a process reading the old version keeps it
until it closes it (`store_lock`).

Nothing is served unchecked: opening a cache compares every file's size and SHA-256 with those
recorded when it was written (one pass over the files, `digests`), and a build that finds its
previous cache damaged, or written by an older version without digests, says so in one line
and rebuilds it.  An interrupted build logs a digest of each committed episode's rows; resuming
re-encodes the episodes whose rows no longer match, and restarts if a staging file lost its
shape.

Frames of consecutive episodes are packed into fixed-size jitted batches (one compile per
camera image shape) and the next episodes are decoded while the device encodes:
in worker processes on hosts of many cores, in threads otherwise (`decode_pool.decode_plan`).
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

from sarm_jax.data import digests, store_lock
from sarm_jax.data.allocator import retained_heap
from sarm_jax.data.decode_pool import ProcessDecoder, decode_plan
from sarm_jax.data.sampling import DEFAULT_WRONG_INSTRUCTIONS
from sarm_jax.fileio import atomic_write_bytes, atomic_write_json

FORMAT = "sarm_jax.embeddings"
FORMAT_VERSION = 2  # v2: index.json records file sizes and digests (v1 caches are rebuilt)
INDEX_FILE = "index.json"
PROGRESS_FILE = "progress.jsonl"
LAYOUT_FILE = "layout.json"
TEXTS_FILE = "texts.npy"
JOINT_FILE = "joint_state.npy"
_F16_MAX = float(np.finfo(np.float16).max)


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
        self.build_stats: dict[str, float] = dict(index.get("build_stats", {}))  # of the build that wrote it
        self.unchanged = False  # set by a `build_cache` call that found it up to date and wrote nothing
        self._lease: store_lock.Lease | None = None
        self._episodes = index["episodes"]
        self._by_id = {e["episode_id"]: i for i, e in enumerate(self._episodes)}
        self.offsets = np.array([e["offset"] for e in self._episodes], np.int64)
        self.lengths = np.array([e["num_frames"] for e in self._episodes], np.int64)
        self.frames = {c: np.load(directory / f"frames_{c}.npy", mmap_mode="r") for c in self.cameras}
        self.joint_state = np.load(directory / JOINT_FILE, mmap_mode="r")
        self.texts: tuple[str, ...] = tuple(index["texts"])
        self.texts_file: str = index.get("texts_file", TEXTS_FILE)
        self._text_rows = {t: i for i, t in enumerate(self.texts)}
        self._text_emb = np.load(directory / self.texts_file) if self.texts else np.zeros((0, self.dim), np.float16)

    def release(self) -> None:
        """Lets a rebuild remove this cache's version once no other reader holds it (the arrays
        mapped here stay readable; files not yet opened may go)."""
        if self._lease is not None:
            self._lease.release()

    @classmethod
    def open(cls, directory: str | os.PathLike, verify: bool = True) -> "EmbeddingCache":
        """The finished cache at `directory`, after checking every file's size and (unless
        `verify=False`, for files this process has just written and hashed) content digest
        against the index; a mismatch raises one line naming the file."""
        lease = store_lock.lease(directory)
        directory = lease.path if lease is not None else Path(directory)
        f = directory / INDEX_FILE
        if not f.is_file():
            raise EmbeddingCacheError(f"{directory}: no finished embedding cache here ({INDEX_FILE} is missing)")
        try:
            index = json.loads(f.read_text())
        except json.JSONDecodeError as e:
            raise EmbeddingCacheError(f"{f}: not valid JSON ({e})") from None
        if index.get("format") != FORMAT or index.get("format_version") != FORMAT_VERSION:
            older = " (written by an older sarm_jax, without file digests)" if index.get("format_version") == 1 else ""
            raise EmbeddingCacheError(
                f"{f}: expected format {FORMAT} v{FORMAT_VERSION}, got {index.get('format')}"
                f" v{index.get('format_version')}{older}"
            )
        files = index.get("files", {})
        names = [f"frames_{c}.npy" for c in index["cameras"]] + [JOINT_FILE, index.get("texts_file", TEXTS_FILE)]
        unrecorded = [n for n in names if n not in files]
        if unrecorded:
            raise EmbeddingCacheError(f"{f}: no size and digest recorded for {unrecorded[0]}")
        problem = digests.first_mismatch(directory, {n: files[n] for n in names}, contents=verify)
        if problem:
            raise EmbeddingCacheError(problem)
        cache = cls(directory, index)
        cache._lease = lease  # no rebuild removes the version while this cache is open
        return cache

    @classmethod
    def open_for(cls, dataset, encoder: FrameEncoder, root: str | os.PathLike | None = None,
                 normalize: bool = False) -> "EmbeddingCache":
        """The cache of `encoder` for `dataset`; fails if it is missing or stale (run build_cache)."""
        root = Path(root) if root is not None else default_cache_root(dataset.path)
        try:
            cache = cls.open(root / cache_key(encoder, normalize))
        except EmbeddingCacheError as e:
            raise EmbeddingCacheError(f"{e}; run build_cache to rebuild it") from None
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


# --------------------------------------------------------------------------------------------
# Building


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
    on_episode: Callable[[EmbeddingCache, int], None] | None = None,
) -> EmbeddingCache:
    """Encode what is missing or stale and return the up-to-date cache.

    `dataset`: `EpisodeDataset`-like (`path`, `len`, `metadata(i)`, `episode(i)`).  Texts cached:
    the dataset's tasks, `wrong_instructions` (the sampler's perturbation pool) and `texts`.
    `commit_every`: encoder batches between progress commits (what an interruption can lose).
    Episodes are decoded ahead of the encoder, in worker processes on hosts of many cores and in
    threads otherwise (`decode_pool.decode_plan`: decode threads of one process stop scaling
    well below a GPU host's core count); encoder batches that join episodes (or are padded) are
    put together on the device on accelerators and in a reused host buffer on the CPU
    (`_assemble_on_device`).  `build_stats` records which ran ("decode", "prefetch": workers,
    "assemble").  `check_pixels` also hashes every decoded episode's pixels and joint state and
    stores the digests; under it an episode cached without a matching digest is re-encoded.
    `on_episode(view, i)`, called on the caller's thread as soon as episode i's rows are
    written (encoded, reused or resumed): work that overlaps the build, such as labelling
    finished episodes while later ones encode (`label_progress`).  `view` is a read-only
    `EmbeddingCache` of the files being built, with every episode's rows and every text; it
    reads correctly the rows of the episodes it was called for.
    A cache that is already up to date is returned as it is, with `unchanged` set.
    The returned cache's `build_stats` holds encoded/reused frame counts, frames/s, and where
    the main thread's time went: `decode_wait_s` (waiting for decoded episodes: decoding is the
    limit) and `encode_s` (encoder calls and writing their results).
    """
    if min(batch_size, commit_every) < 1:
        raise EmbeddingCacheError(f"batch_size and commit_every must be >= 1, got {batch_size}, {commit_every}")
    args = (dataset, encoder, root, texts, wrong_instructions, normalize, check_pixels)
    plan = _plan_build(*args, report=False)
    if _holds_everything(plan) and all(t in plan.old._text_rows for t in plan.texts):
        plan.old.unchanged = True
        return plan.old
    if plan.old is not None:
        plan.old.release()
    with store_lock.exclusive(plan.final, "the embedding cache"):
        t_start = time.perf_counter()
        _recover(plan.final, plan.staging)
        plan = _plan_build(*args, report=True)  # another process may have built it meanwhile
        return _build_locked(dataset, encoder, plan, t_start, batch_size, normalize, check_pixels, commit_every,
                             text_batch_size, progress, on_episode)


def _holds_everything(plan: "_Plan") -> bool:
    """Nothing to encode: the old cache holds every episode with the same key at the same rows."""
    old = plan.old
    return (old is not None and not plan.check_pixels and old.episode_ids == plan.ids
            and [e["key"] for e in old.index["episodes"]] == plan.keys)


def _build_locked(dataset, encoder: FrameEncoder, plan: "_Plan", t_start: float, batch_size: int, normalize: bool,
                  check_pixels: bool, commit_every: int, text_batch_size: int, progress: bool,
                  on_episode) -> EmbeddingCache:
    """`build_cache` under the cache's build lock."""
    old = plan.old
    if _holds_everything(plan):
        missing = [t for t in plan.texts if t not in old._text_rows]
        if missing:
            return _add_texts(old, plan.final, missing, encoder, normalize, text_batch_size)
        old.unchanged = True
        return old

    stats = {"encoded_frames": 0, "reused_frames": 0, "resumed_frames": 0, "encoded_episodes": 0,
             "reused_episodes": 0, "decode_wait_s": 0.0, "encode_s": 0.0,
             "assemble": "device" if _assemble_on_device() else "host"}
    bar = _progress_bar(progress, plan)
    staging = _Staging(plan, stats, bar, on_episode)
    try:
        bar.update(int(sum(plan.lengths[i] for i in staging.done)) * len(plan.cameras))
        # Texts first (small; reused from the old cache when it has them): an `on_episode` view
        # holds them from the first finished episode on.
        staging.write_texts(encoder, text_batch_size)
        batches = _BatchEncoder(encoder, normalize, batch_size, commit_every, staging, stats, bar)
        reuse, to_decode = _plan_work(plan, staging.done, stats)
        _fill(dataset, plan, staging, batches, reuse, to_decode, stats)
        batches.finish()
        staging.commit()
    finally:
        staging.close()
        bar.close()
    seconds = time.perf_counter() - t_start
    stats.update(seconds=seconds, frames_per_s=stats["encoded_frames"] * len(plan.cameras) / max(seconds, 1e-9))
    return staging.finalise(stats, encoder.fingerprint())


@dataclasses.dataclass
class _Plan:
    """What a build writes: the dataset's episodes in row order, their keys and rows, the
    cameras and texts, the cache it may reuse rows from, and the directories it works in."""

    dataset: Path
    final: Path
    staging: Path
    key: str
    dim: int
    normalize: bool
    check_pixels: bool
    metas: list
    ids: list
    keys: list
    cameras: list
    texts: list
    old: EmbeddingCache | None
    lengths: np.ndarray
    offsets: np.ndarray
    total: int
    layout: dict
    layout_hash: str


def _plan_build(dataset, encoder: FrameEncoder, root, texts, wrong_instructions, normalize: bool,
                check_pixels: bool, report: bool) -> _Plan:
    """Reads the dataset's metadata and the previous cache (if its cameras and dimension still
    fit; `report`: say in one line why a damaged one is not reused)."""
    root = Path(root).absolute() if root is not None else default_cache_root(dataset.path)
    key = cache_key(encoder, normalize)
    final, staging = root / key, root / f".{key}.incomplete"
    root.mkdir(parents=True, exist_ok=True)
    metas = [dataset.metadata(i) for i in range(len(dataset))]
    if not metas:
        raise EmbeddingCacheError(f"{dataset.path}: the dataset has no episodes")
    ids = [m["episode_id"] for m in metas]
    if len(set(ids)) != len(ids):
        raise EmbeddingCacheError(f"{dataset.path}: duplicate episode ids")
    keys = [episode_key(m) for m in metas]
    cameras = sorted({c for m in metas for c in m["cameras"]}, key=_camera_order)
    dim = int(encoder.embedding_dim)
    old = None
    if (final / INDEX_FILE).is_file():
        try:
            old = EmbeddingCache.open(final)
        except EmbeddingCacheError as e:  # damaged or of an older format: nothing of it is reused
            if report:
                digests.report(f"{e}; rebuilding the embedding cache")
    if old is not None and (old.cameras != tuple(cameras) or old.dim != dim):
        old = None  # a different camera set changes every file; rebuild from scratch
    lengths = np.array([int(m["num_frames"]) for m in metas], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    layout = {"key": key, "episodes": [[i, k, int(n)] for i, k, n in zip(ids, keys, lengths)],
              "cameras": cameras, "dim": dim, "check_pixels": bool(check_pixels)}
    return _Plan(dataset=Path(dataset.path), final=final, staging=staging, key=key, dim=dim, normalize=bool(normalize),
                 check_pixels=bool(check_pixels), metas=metas, ids=ids, keys=keys, cameras=cameras,
                 texts=_ordered_texts(metas, wrong_instructions, texts), old=old, lengths=lengths,
                 offsets=offsets, total=int(lengths.sum()), layout=layout,
                 layout_hash=hashlib.sha256(json.dumps(layout, sort_keys=True).encode()).hexdigest())


def _recover(final: Path, staging: Path) -> None:
    """Under the build lock: publishes a build that a crash interrupted once it was complete
    (its index written), and removes the old cache that caches of earlier versions of this
    module set aside before deleting it."""
    if (staging / INDEX_FILE).is_file():
        store_lock.publish(staging, final)
    shutil.rmtree(final.parent / f".{final.name}.old", ignore_errors=True)


def _ordered_texts(metas: Sequence[Mapping], wrong: Sequence[str], extra: Sequence[str]) -> list[str]:
    tasks = sorted({m["task"] for m in metas})
    return list(dict.fromkeys([*tasks, *wrong, *extra]))


def _plan_work(plan: _Plan, done: Mapping[int, dict], stats: dict) -> tuple[dict[int, int], list[int]]:
    """(reuse, to_decode): episodes committed by an interrupted build are done; those the old
    cache holds under the same key are copied, reuse[i] = their old row (after a pixel check if
    asked); the rest are decoded and encoded."""
    old, reuse = plan.old, {}
    for i, m in enumerate(plan.metas):
        if i in done:
            stats["resumed_frames"] += int(plan.lengths[i])
            continue
        j = old._by_id.get(m["episode_id"]) if old is not None else None
        if j is not None and old.index["episodes"][j]["key"] == plan.keys[i] and int(old.lengths[j]) == plan.lengths[i]:
            reuse[i] = j
    to_decode = [i for i in range(len(plan.metas)) if i not in done and (i not in reuse or plan.check_pixels)]
    return reuse, to_decode


def _fill(dataset, plan: _Plan, staging: "_Staging", batches: "_BatchEncoder", reuse: Mapping[int, int],
          to_decode: Sequence[int], stats: dict) -> None:
    """Writes every episode's rows: resumed ones are announced, reusable ones copied from the
    old cache, and the rest decoded and handed to the encoder batches."""
    for i in sorted(staging.done):
        staging.ready(i)
    if not plan.check_pixels:
        for i, j in reuse.items():
            staging.copy_from_old(i, j)
    with _decoded_episodes(dataset, plan, to_decode, stats) as episodes:
        for i, episode in episodes:
            digest = pixel_digest(episode) if plan.check_pixels else None
            if i in reuse and digest == plan.old.index["episodes"][reuse[i]].get("pixel_digest"):
                staging.copy_from_old(i, reuse[i])
                continue
            batches.add(i, episode, digest)


# --------------------------------------------------------------------------------------------
# Building: decoding


@contextlib.contextmanager
def _decoded_episodes(dataset, plan: _Plan, order: Sequence[int], stats: dict):
    """Yields an iterator of (i, episode) over `order`, each episode decoded ahead by the
    workers `decode_plan` picks (the next episodes decode while the caller encodes), and
    checked against the index."""
    mode, workers = decode_plan(dataset, len(order))
    stats.update(decode=mode, prefetch=workers)
    # retained_heap: the decode buffers of one record are reused by the next (allocator.py).
    with retained_heap(), _decoder(dataset, mode, workers) as submit:
        yield _prefetched(dataset, plan, order, submit, workers, stats)


def _prefetched(dataset, plan: _Plan, order: Sequence[int], submit, ahead: int, stats: dict):
    futures = collections.deque(submit(i) for i in order[:ahead])
    for pos, i in enumerate(order):
        t_wait = time.perf_counter()
        episode = futures.popleft().result()
        stats["decode_wait_s"] += time.perf_counter() - t_wait
        if pos + ahead < len(order):
            futures.append(submit(order[pos + ahead]))
        m, n = plan.metas[i], int(plan.lengths[i])
        if episode.episode_id != m["episode_id"] or episode.num_frames != n:
            raise EmbeddingCacheError(
                f"{dataset.path}, episode {i}: record holds {episode.episode_id!r} with {episode.num_frames}"
                f" frames, the index says {m['episode_id']!r} with {n}"
            )
        yield i, episode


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


def _decode_contiguous(dataset, i: int):
    """Episode i with contiguous frames.  Datasets may return frames as strided views into their
    records; the copy an encoder's input conversion would then make on the main thread is made
    here, in the decode thread (numpy releases the GIL for it)."""
    return dataset.episode(i).make_frames_contiguous()


# --------------------------------------------------------------------------------------------
# Building: encoding


@dataclasses.dataclass
class _Pending:
    """Frames of one camera waiting for a full batch: (episode, frames, first destination row) chunks."""

    chunks: list = dataclasses.field(default_factory=list)
    count: int = 0


class _BatchEncoder:
    """Packs the frames of consecutive episodes into fixed-size encoder batches, one queue per
    camera and image shape (one compile each), keeps one batch in flight while the next episode
    is decoded and packed, and writes each batch's embeddings to the staging rows of the
    episodes it holds."""

    def __init__(self, encoder: FrameEncoder, normalize: bool, batch_size: int, commit_every: int,
                 staging: "_Staging", stats: dict, bar):
        self._encoder, self._normalize, self._batch_size = encoder, normalize, batch_size
        self._commit_every, self._staging, self._stats, self._bar = commit_every, staging, stats, bar
        self._on_device = _DeviceBatches(batch_size) if stats["assemble"] == "device" else None
        self._pending: dict[tuple, _Pending] = {}
        self._host_buffers: dict[tuple, list[np.ndarray]] = {}
        self._remaining: dict[int, int] = {}  # episode -> frames (over cameras) not yet written
        self._records: dict[int, dict] = {}
        self._in_flight: list[tuple[Any, str, list]] = []
        self._batches = 0

    def add(self, i: int, episode, digest: str | None) -> None:
        """Queues episode i's frames (its joint state is written at once)."""
        staging, cameras = self._staging, self._staging.plan.cameras
        n, dst0 = int(staging.plan.lengths[i]), int(staging.plan.offsets[i])
        staging.joint_file(episode.joint_state.shape[1])[dst0:dst0 + n] = episode.joint_state
        self._records[i] = {"episode": i, "cameras": list(episode.cameras), "pixel_digest": digest}
        self._remaining[i] = n * len(cameras)
        for c in cameras:
            if c in episode.images:
                imgs = np.asarray(episode.images[c])
                shape_key = (c,) + tuple(imgs.shape[1:])
                p = self._pending.setdefault(shape_key, _Pending())
                p.chunks.append((i, imgs, dst0))
                p.count += n
                self._flush(shape_key, force=False)
            else:  # an optional camera this episode lacks: zero rows, flagged in the index
                staging.frames[c][dst0:dst0 + n] = 0
                self._remaining[i] -= n
                self._bar.update(n)
        if self._remaining.get(i) == 0:
            self._episode_written(i)
        self._stats["encoded_frames"] += n
        self._stats["encoded_episodes"] += 1

    def finish(self) -> None:
        """Encodes the partial batches (padded) and writes every batch still in flight."""
        for shape_key in list(self._pending):
            self._flush(shape_key, force=True)
        while self._in_flight:
            self._retire(self._in_flight.pop(0))

    def _flush(self, shape_key: tuple, force: bool) -> None:
        p = self._pending[shape_key]
        while p.count >= self._batch_size or (force and p.count > 0):
            chunks, parts = self._take(p)
            take = sum(n for _, _, n in parts)
            t_enc = time.perf_counter()
            out = self._encoder.encode_images(self._assemble(shape_key, chunks, take), normalize=self._normalize)
            self._in_flight.append((out[:take], shape_key[0], parts))
            # keep one batch in flight: decode/hash the next while the device works
            while len(self._in_flight) > 1:
                self._retire(self._in_flight.pop(0))
            self._stats["encode_s"] += time.perf_counter() - t_enc
            self._batches += 1
            if self._batches % self._commit_every == 0:
                self._staging.commit()

    def _take(self, p: _Pending) -> tuple[list[np.ndarray], list[tuple[int, int, int]]]:
        """Up to one batch of frames off the front of `p`: the chunks and their (episode, first
        destination row, frames)."""
        take, parts, chunks = 0, [], []
        while take < self._batch_size and p.chunks:
            ep, arr, dst = p.chunks[0]
            n = min(self._batch_size - take, len(arr))
            chunks.append(arr[:n])
            parts.append((ep, dst, n))
            if n == len(arr):
                p.chunks.pop(0)
            else:
                p.chunks[0] = (ep, arr[n:], dst + n)
            take += n
        p.count -= take
        return chunks, parts

    def _assemble(self, shape_key: tuple, chunks: list[np.ndarray], take: int):
        """One encoder batch of `batch_size` frames, zero-padded: one compiled shape per camera."""
        if len(chunks) == 1 and take == self._batch_size:
            return chunks[0]  # inside one episode: no copy
        if self._on_device is not None:
            return self._on_device(chunks)
        # Two reused staging buffers per image shape: a fresh batch-sized array per batch costs
        # more in page faults than the copy.  A buffer is refilled only after the batch that
        # read it was retired (at most one batch stays in flight).
        bufs = self._host_buffers.setdefault(
            shape_key, [np.empty((self._batch_size,) + shape_key[1:], np.uint8) for _ in range(2)])
        batch = bufs[self._batches % 2]
        pos = 0
        for chunk in chunks:
            batch[pos:pos + len(chunk)] = chunk
            pos += len(chunk)
        batch[pos:] = 0
        return batch

    def _retire(self, item) -> None:
        out, cam, parts = item
        emb = np.asarray(out, np.float32)
        if not np.isfinite(emb).all() or np.abs(emb).max(initial=0.0) > _F16_MAX:
            raise EmbeddingCacheError(
                f"encoder {self._staging.plan.key}: non-finite or float16-overflowing embeddings (camera {cam})")
        pos = 0
        for ep, dst, n in parts:
            self._staging.frames[cam][dst:dst + n] = emb[pos:pos + n]
            pos += n
            self._remaining[ep] -= n
            self._bar.update(n)
            if self._remaining[ep] == 0:
                self._episode_written(ep)

    def _episode_written(self, i: int) -> None:
        del self._remaining[i]
        self._staging.episode_done(self._records.pop(i))


def _assemble_on_device() -> bool:
    """Encoder batches that join episodes are put together on the device on accelerators (the
    chunks go to the device as they lie: no copy on the main thread, which would otherwise limit
    the build), and in a host buffer on the CPU, where the device is the host."""
    import jax

    return jax.default_backend() != "cpu"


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


# --------------------------------------------------------------------------------------------
# Building: writing


class _Staging:
    """The hidden directory a build writes: float16 frame and float32 joint-state memmaps, the
    append-only progress log (`done`: the episodes committed, which a resumed build skips), and
    the final index, after which the directory replaces the old cache by two renames."""

    def __init__(self, plan: _Plan, stats: dict, bar, on_episode):
        self.plan, self._stats, self._bar, self._on_episode, self._view = plan, stats, bar, on_episode, None
        self.done = _resume_or_reset(plan)
        fresh = not plan.staging.exists()
        plan.staging.mkdir(parents=True, exist_ok=True)
        if fresh:
            atomic_write_json(plan.staging / LAYOUT_FILE, {"hash": plan.layout_hash, "layout": plan.layout})
        self.frames = {c: np.lib.format.open_memmap(plan.staging / f"frames_{c}.npy", mode="w+", dtype=np.float16,
                                                    shape=(plan.total, plan.dim)) if fresh else
                       np.load(plan.staging / f"frames_{c}.npy", mmap_mode="r+") for c in plan.cameras}
        self.joint = None
        if not fresh and (plan.staging / JOINT_FILE).is_file():
            self.joint = np.load(plan.staging / JOINT_FILE, mmap_mode="r+")
        self._log = open(plan.staging / PROGRESS_FILE, "a")
        self._committed: list[dict] = []

    def joint_file(self, dim_s: int) -> np.ndarray:
        """The joint-state memmap, created by the first episode written (it sets the width)."""
        if self.joint is None:
            self.joint = np.lib.format.open_memmap(self.plan.staging / JOINT_FILE, mode="w+", dtype=np.float32,
                                                   shape=(self.plan.total, dim_s))
        if self.joint.shape[1] != dim_s:
            raise EmbeddingCacheError(f"{self.plan.dataset}: joint_state has {dim_s} dims in one episode and"
                                      f" {self.joint.shape[1]} in another")
        return self.joint

    def write_texts(self, encoder: FrameEncoder, batch: int) -> None:
        """Every text's embedding, reused from the old cache where it has them."""
        p = self.plan
        have = {t: e for t, e in zip(p.old.texts, p.old._text_emb)} if p.old is not None else {}
        todo = [t for t in p.texts if t not in have]
        have.update(zip(todo, _encode_texts(encoder, todo, p.normalize, batch)))
        arr = np.stack([have[t] for t in p.texts]) if p.texts else np.zeros((0, p.dim), np.float16)
        atomic_write_bytes(p.staging / TEXTS_FILE, _npy_bytes(arr.astype(np.float16)))

    def copy_from_old(self, i: int, j: int) -> None:
        """Episode i's rows from row j of the old cache."""
        old, n = self.plan.old, int(self.plan.lengths[i])
        src = slice(int(old.offsets[j]), int(old.offsets[j]) + n)
        dst = slice(int(self.plan.offsets[i]), int(self.plan.offsets[i]) + n)
        for c in self.plan.cameras:
            self.frames[c][dst] = old.frames[c][src]
        self.joint_file(old.joint_state.shape[1])[dst] = old.joint_state[src]
        rec = old.index["episodes"][j]
        self._stats["reused_frames"] += n
        self._stats["reused_episodes"] += 1
        self._bar.update(n * len(self.plan.cameras))
        self.episode_done({"episode": i, "cameras": rec["cameras"], "pixel_digest": rec.get("pixel_digest")})

    def episode_done(self, rec: dict) -> None:
        """Every row of episode rec["episode"] is written: log it at the next commit, announce it."""
        self._committed.append(rec)
        self.ready(rec["episode"])

    def ready(self, i: int) -> None:
        if self._on_episode is None:
            return
        if self._view is None:  # opened once the joint-state file exists (the first episode made it)
            p = self.plan
            self._view = EmbeddingCache(p.staging, {
                "fingerprint": p.key, "dim": p.dim, "cameras": p.cameras, "normalize": p.normalize, "texts": p.texts,
                "episodes": [{"episode_id": p.ids[j], "num_frames": int(p.lengths[j]), "offset": int(p.offsets[j]),
                              "cameras": list(p.metas[j]["cameras"])} for j in range(len(p.metas))]})
        self._on_episode(self._view, i)

    def commit(self) -> None:
        """Flushes the memmaps, then logs the finished episodes (durably: fsync)."""
        if not self._committed:
            return
        for arr in [*self.frames.values(), self.joint]:
            if arr is not None:
                arr.flush()
        for rec in self._committed:
            rec["rows"] = _rows_digest(self.plan, self.frames, self.joint, rec["episode"])
            self._log.write(json.dumps(rec) + "\n")
            self.done[rec["episode"]] = rec
        self._log.flush()
        os.fsync(self._log.fileno())
        self._committed.clear()

    def close(self) -> None:
        if not self._log.closed:
            self._log.close()

    def finalise(self, stats: dict, fingerprint: str) -> EmbeddingCache:
        """Writes the index of a complete build and puts the directory where readers look."""
        p = self.plan
        if self.joint is None:
            raise EmbeddingCacheError(f"{p.dataset}: no joint state was written")
        joint_dim = int(self.joint.shape[1])
        for arr in [*self.frames.values(), self.joint]:
            arr.flush()
        self.frames, self.joint = {}, None
        files = digests.record_files(p.staging, [f"frames_{c}.npy" for c in p.cameras] + [JOINT_FILE, TEXTS_FILE])
        index = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "fingerprint": fingerprint, "key": p.key,
            "normalize": p.normalize, "dim": p.dim, "dtype": "float16", "joint_state_dim": joint_dim,
            "dataset": str(p.dataset.absolute()), "cameras": p.cameras, "total_frames": p.total,
            "episodes": [
                {"episode_id": p.ids[i], "key": p.keys[i], "num_frames": int(p.lengths[i]),
                 "offset": int(p.offsets[i]), "cameras": self.done[i]["cameras"],
                 "pixel_digest": self.done[i].get("pixel_digest")}
                for i in range(len(p.metas))
            ],
            "texts": p.texts, "texts_file": TEXTS_FILE, "files": files, "build_stats": stats,
        }
        atomic_write_json(p.staging / INDEX_FILE, index)
        (p.staging / PROGRESS_FILE).unlink()
        (p.staging / LAYOUT_FILE).unlink()
        if p.old is not None:
            p.old.release()  # its rows are copied: only other readers keep it now
        store_lock.publish(p.staging, p.final)
        return EmbeddingCache.open(p.final, verify=False)  # hashed just above


def _resume_or_reset(plan: _Plan) -> dict[int, dict]:
    """The episodes an interrupted build of the same layout committed whose rows still match
    the digests logged with them (its staging directory is kept; the others are re-encoded);
    any other staging directory, or one whose files lost their shape, is removed."""
    done: dict[int, dict] = {}
    staging = plan.staging
    if not staging.exists():
        return done
    try:
        same = json.loads((staging / LAYOUT_FILE).read_text())["hash"] == plan.layout_hash
    except (OSError, json.JSONDecodeError, KeyError):
        same = False
    problem = _staging_problem(plan) if same else None
    if problem:
        digests.report(f"{problem}; restarting the interrupted embedding cache build")
    if same and not problem and (staging / PROGRESS_FILE).is_file():
        for line in (staging / PROGRESS_FILE).read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break  # a torn last line: everything after it is recomputed
            done[int(rec["episode"])] = rec
        _drop_damaged(plan, done)
    else:
        shutil.rmtree(staging)
    return done


def _staging_problem(plan: _Plan) -> str | None:
    """Why the staging files cannot hold this build's rows (missing, truncated, other shape)."""
    want = {f"frames_{c}.npy": (np.float16, (plan.total, plan.dim)) for c in plan.cameras}
    if (plan.staging / JOINT_FILE).exists():
        want[JOINT_FILE] = (np.float32, None)
    for name, (dtype, shape) in want.items():
        path = plan.staging / name
        try:
            arr = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as e:  # ValueError: a file shorter than its header says
            return f"{path}: unreadable ({e})"
        if arr.dtype != dtype or (shape or (plan.total, arr.shape[-1])) != arr.shape:
            return f"{path}: {arr.dtype} {arr.shape}, expected {np.dtype(dtype)} {shape or (plan.total, 'S')}"
    return None


def _drop_damaged(plan: _Plan, done: dict[int, dict]) -> None:
    """Removes from `done` the episodes whose staged rows differ from the digest logged when
    they were committed (or that were logged without one), so they are encoded again."""
    if not done:
        return
    frames = {c: np.load(plan.staging / f"frames_{c}.npy", mmap_mode="r") for c in plan.cameras}
    joint = np.load(plan.staging / JOINT_FILE, mmap_mode="r") if (plan.staging / JOINT_FILE).exists() else None
    bad = [i for i, rec in done.items()
           if joint is None or rec.get("rows") != _rows_digest(plan, frames, joint, i)]
    if bad:
        digests.report(f"{plan.staging}: the staged rows of {len(bad)} episode(s) (e.g. {plan.ids[bad[0]]!r}) differ"
                       " from those logged when they were written; encoding them again")
    for i in bad:
        del done[i]


def _rows_digest(plan: _Plan, frames: Mapping[str, np.ndarray], joint: np.ndarray, i: int) -> str:
    """Digest of episode i's staged rows: every camera's embeddings and the joint state."""
    a, n = int(plan.offsets[i]), int(plan.lengths[i])
    h = hashlib.new(digests.ALGORITHM)
    for c in plan.cameras:
        h.update(np.ascontiguousarray(frames[c][a:a + n]).data)
    h.update(np.ascontiguousarray(joint[a:a + n]).data)
    return h.hexdigest()


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(progress: bool, plan: _Plan):
    if not progress:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=plan.total * len(plan.cameras), unit="frame", desc=f"embedding cache {plan.key}",
                smoothing=0.1)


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


def _add_texts(cache: EmbeddingCache, final: Path, texts: Sequence[str], encoder: FrameEncoder, normalize: bool,
               batch: int) -> EmbeddingCache:
    """Under the build lock: publishes `cache` with text embeddings appended as a new version
    of `final`.  Its other files are hard links to the cache's (no copy; no file of a published
    version is written again); the texts go to texts_<count>.npy, named by the new index."""
    emb = np.concatenate([cache._text_emb, _encode_texts(encoder, texts, normalize, batch)]).astype(np.float16)
    name = f"texts_{len(emb)}.npy"
    data = _npy_bytes(emb)
    staging = store_lock.new_staging(final)
    try:
        files = {k: v for k, v in cache.index["files"].items() if k != cache.texts_file}
        for k in files:
            os.link(cache.directory / k, staging / k)
        atomic_write_bytes(staging / name, data)
        files[name] = digests.bytes_record(data)
        index = dict(cache.index, texts=[*cache.texts, *texts], texts_file=name, files=files)
        atomic_write_json(staging / INDEX_FILE, index)
        cache.release()
        store_lock.publish(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return EmbeddingCache.open(final, verify=False)  # the other files were checked by the caller's open


def _npy_bytes(arr: np.ndarray) -> bytes:
    import io

    b = io.BytesIO()
    np.save(b, arr)
    return b.getvalue()


def _camera_order(c: str) -> tuple[int, str]:
    from sarm_jax.data.episode import CAMERAS

    return (CAMERAS.index(c) if c in CAMERAS else len(CAMERAS), c)
