"""Per-frame arrays of a dataset as flat memory-mapped files, for fast window gathering.

Reading a window from the RLDS records would decode whole episodes per sample; training and
labelling instead gather rows of flat arrays addressed by `offset[episode] + frame`:

    <store>/index.json        episode ids, offsets, lengths, source fingerprint, settings, and
                              the size and SHA-256 of each file below (`digests`)
    <store>/joint_state.npy   float32 [N, S]
    <store>/pixels_<cam>.npy  uint8 [N, H, W, 3] (only when built with pixels, for the `conv` encoder)

The store is built in one streaming pass over the dataset (memory independent of its size),
by one process at a time, into a new version that replaces the old one atomically, while the
old one stays for the processes still reading it (`store_lock`).  A store whose fingerprint
(dataset index and, for an RLDS dataset, its files' digests; cameras; image size) no longer
matches is rebuilt.  Training keys the store's name by its cameras and image size
(`keyed_name`), so stores of other settings sit side by side.  Opening a store checks every
file's size and digest; `build` reports a damaged store (or one an older version wrote
without digests) in one line and rebuilds it.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image

from sarm_jax.data import digests, store_lock
from sarm_jax.data.allocator import retained_heap
from sarm_jax.fileio import atomic_write_json

INDEX = "index.json"
FORMAT_VERSION = 2  # v2: index.json records file sizes and digests (older stores are rebuilt)


class FrameStoreError(ValueError):
    pass


def dataset_fingerprint(dataset) -> str:
    """Hash of the episode ids and lengths, and of the dataset's files where it records their
    digests (`EpisodeDataset.content_digest`): a store of other pixels under the same ids is stale."""
    meta = [dataset.metadata(i) for i in range(len(dataset))]
    blob = json.dumps([[(m["episode_id"], m["num_frames"]) for m in meta],
                       getattr(dataset, "content_digest", None)]).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _resize(frames: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in frames])


def _read_index(root: Path) -> dict:
    try:
        return json.loads((root / INDEX).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FrameStoreError(f"{root / INDEX}: unreadable ({e})") from None


def keyed_name(name: str, cameras: Sequence[str], image_size: int | None) -> str:
    """`name` with the settings a store depends on besides the dataset, so stores of other
    cameras or image sizes sit beside it: frame_store_x_state, frame_store_x_top_64px, ..."""
    if not cameras:
        return f"{name}_state"
    return f"{name}_{'-'.join(cameras)}_{f'{image_size}px' if image_size else 'native'}"


class FrameStore:
    def __init__(self, root: Path, verify: bool = True, lease: store_lock.Lease | None = None):
        """The store at `root` (held for reading: no rebuild removes its files while this object
        lives), after checking every file's size and (unless `verify=False`, for files this
        process has just written and hashed) digest against its index.  `root` is the
        version directory `lease` holds, when given."""
        self._lease = lease or store_lock.lease(root)
        self.root = self._lease.path if self._lease is not None else Path(root)
        index = _read_index(self.root)
        if index.get("format_version") != FORMAT_VERSION:
            raise FrameStoreError(f"{self.root / INDEX}: format v{index.get('format_version')}, expected"
                                  f" v{FORMAT_VERSION} (older stores have no file digests)")
        names = ["joint_state.npy"] + [f"pixels_{c}.npy" for c in index["pixel_cameras"]]
        files = index.get("files", {})
        unrecorded = [n for n in names if n not in files]
        if unrecorded:
            raise FrameStoreError(f"{self.root / INDEX}: no size and digest recorded for {unrecorded[0]}")
        problem = digests.first_mismatch(self.root, {n: files[n] for n in names}, contents=verify)
        if problem:
            raise FrameStoreError(problem)
        self.index = index
        self.episode_ids: list[str] = index["episode_ids"]
        self.offsets = np.asarray(index["offsets"], np.int64)
        self.lengths = np.asarray(index["lengths"], np.int64)
        self._position = {e: i for i, e in enumerate(self.episode_ids)}
        self.joint_state = np.load(self.root / "joint_state.npy", mmap_mode="r")
        self.pixels = {c: np.load(self.root / f"pixels_{c}.npy", mmap_mode="r") for c in index["pixel_cameras"]}

    @classmethod
    def build(cls, dataset, directory: str | os.PathLike, *, cameras: Sequence[str] = (),
              image_size: int | None = None, progress: bool = False, keyed: bool = False) -> "FrameStore":
        """Opens the store at `directory`, (re)building it from `dataset` when missing or stale.

        `keyed`: the store goes to `keyed_name(directory)` instead.  However many processes ask
        for one store at a time, one builds it and the others wait and open what it built
        (`store_lock.build_once`); a rebuild leaves the files of the stores open elsewhere."""
        directory = Path(directory).absolute()
        if keyed:
            directory = directory.with_name(keyed_name(directory.name, cameras, image_size))
        settings = {"format_version": FORMAT_VERSION, "fingerprint": dataset_fingerprint(dataset),
                    "pixel_cameras": list(cameras), "image_size": image_size}
        return store_lock.build_once(
            directory, "the frame store", lambda report: cls._current(directory, settings, report),
            lambda tmp: _write(dataset, tmp, directory.name, settings, progress),
            lambda version: cls(version, verify=False))  # hashed as it was finished

    @classmethod
    def _current(cls, directory: Path, settings: dict, report: bool) -> "FrameStore | None":
        """The store at `directory` if it was built with `settings` and is intact, else None."""
        lease = store_lock.lease(directory)
        if lease is None or not (lease.path / INDEX).exists():
            return None
        try:
            index = _read_index(lease.path)
            if index.get("format_version") != FORMAT_VERSION:
                raise FrameStoreError(f"{lease.path / INDEX}: written without file digests (format"
                                      f" v{index.get('format_version')}, expected v{FORMAT_VERSION})")
            if all(index.get(k) == v for k, v in settings.items()):
                return cls(lease.path, lease=lease)
        except FrameStoreError as e:
            if report:
                digests.report(f"{e}; rebuilding the frame store")
        return None

    @property
    def num_rows(self) -> int:
        return int(self.lengths.sum())

    def flat_index(self, episode_ids: Sequence[str], frames: np.ndarray) -> np.ndarray:
        """Rows for frames [B, W] of episodes [B] (ids); frames must lie inside each episode."""
        try:
            pos = np.array([self._position[e] for e in episode_ids], np.int64)
        except KeyError as e:
            raise FrameStoreError(f"episode {e.args[0]!r} is not in the frame store {self.root}") from None
        frames = np.asarray(frames, np.int64)
        if frames.min(initial=0) < 0 or (frames >= self.lengths[pos].reshape((-1,) + (1,) * (frames.ndim - 1))).any():
            raise FrameStoreError("frame index outside its episode")
        return self.offsets[pos].reshape((-1,) + (1,) * (frames.ndim - 1)) + frames

    def gather(self, rows: np.ndarray, cameras: Sequence[str] = ()) -> dict[str, np.ndarray]:
        """Joint state [..., S] and, per camera, pixels stacked as frames [..., C, H, W, 3]."""
        out = {"state": np.asarray(self.joint_state[rows.reshape(-1)]).reshape(rows.shape + (-1,))}
        if cameras:
            out["frames"] = np.stack(
                [np.asarray(self.pixels[c][rows.reshape(-1)]).reshape(rows.shape + self.pixels[c].shape[1:])
                 for c in cameras], axis=len(rows.shape))
        return out


def _write(dataset, tmp: Path, name: str, settings: dict, progress: bool) -> None:
    """Writes the store of `dataset` with `settings` into the empty directory `tmp`, in one
    streaming pass over the dataset."""
    cameras, image_size = settings["pixel_cameras"], settings["image_size"]
    missing = [c for c in cameras if c not in dataset.schema.cameras]
    if missing:
        raise FrameStoreError(f"dataset {dataset.path} has cameras {list(dataset.schema.cameras)}; asked for {missing}")
    metas = [dataset.metadata(i) for i in range(len(dataset))]
    lengths = np.array([m["num_frames"] for m in metas], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    total = int(lengths.sum())
    state = np.lib.format.open_memmap(tmp / "joint_state.npy", "w+", np.float32, (total, dataset.schema.joint_state_dim))
    pix = {}
    for c in cameras:
        h, w = (image_size, image_size) if image_size else dataset.schema.image_shapes[c]
        pix[c] = np.lib.format.open_memmap(tmp / f"pixels_{c}.npy", "w+", np.uint8, (total, h, w, 3))
    iterator = range(len(dataset))
    if progress:
        from tqdm import tqdm
        iterator = tqdm(iterator, desc=f"frame store {name}", unit="episode")
    with retained_heap():  # one record's decode buffers are reused by the next (allocator.py)
        for i in iterator:
            ep = dataset.episode(i)
            a, n = offsets[i], lengths[i]
            state[a : a + n] = ep.joint_state
            for c in cameras:
                pix[c][a : a + n] = _resize(ep.images[c], image_size)
    state.flush()
    for p in pix.values():
        p.flush()
    del state, pix
    names = ["joint_state.npy"] + [f"pixels_{c}.npy" for c in cameras]
    atomic_write_json(tmp / INDEX, {
        **settings, "episode_ids": [m["episode_id"] for m in metas],
        "offsets": offsets.tolist(), "lengths": lengths.tolist(), "files": digests.record_files(tmp, names),
    })
