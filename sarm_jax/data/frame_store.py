"""Per-frame arrays of a dataset as flat memory-mapped files, for fast window gathering.

Reading a window from the RLDS records would decode whole episodes per sample; training and
labelling instead gather rows of flat arrays addressed by `offset[episode] + frame`:

    <store>/index.json        episode ids, offsets, lengths, source fingerprint, settings, and
                              the size and SHA-256 of each file below (`digests`)
    <store>/joint_state.npy   float32 [N, S]
    <store>/pixels_<cam>.npy  uint8 [N, H, W, 3] (only when built with pixels, for the `conv` encoder)

The store is built in one streaming pass over the dataset (memory independent of its size),
into a temporary directory that is renamed into place; a store whose fingerprint (dataset
index and, for an RLDS dataset, its files' digests; cameras; image size) no longer matches is
rebuilt.  Opening a store checks every file's size and digest; `build` reports a damaged store
(or one an older version wrote without digests) in one line and rebuilds it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image

from sarm_jax.data import digests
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


class FrameStore:
    def __init__(self, root: Path, verify: bool = True):
        """The store at `root`, after checking every file's size and (unless `verify=False`, for
        files this process has just written and hashed) digest against its index."""
        self.root = Path(root)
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
              image_size: int | None = None, progress: bool = False) -> "FrameStore":
        """Opens the store at `directory`, (re)building it from `dataset` when missing or stale."""
        directory = Path(directory)
        settings = {"format_version": FORMAT_VERSION, "fingerprint": dataset_fingerprint(dataset),
                    "pixel_cameras": list(cameras), "image_size": image_size}
        if (directory / INDEX).exists():
            try:
                index = _read_index(directory)
                if index.get("format_version") != FORMAT_VERSION:
                    raise FrameStoreError(f"{directory / INDEX}: written without file digests (format"
                                          f" v{index.get('format_version')}, expected v{FORMAT_VERSION})")
                if all(index.get(k) == v for k, v in settings.items()):
                    return cls(directory)
            except FrameStoreError as e:
                digests.report(f"{e}; rebuilding the frame store")
        missing = [c for c in cameras if c not in dataset.schema.cameras]
        if missing:
            raise FrameStoreError(
                f"dataset {dataset.path} has cameras {list(dataset.schema.cameras)}; asked for {missing}"
            )
        metas = [dataset.metadata(i) for i in range(len(dataset))]
        lengths = np.array([m["num_frames"] for m in metas], np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        total = int(lengths.sum())
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
        try:
            state = np.lib.format.open_memmap(tmp / "joint_state.npy", "w+", np.float32,
                                              (total, dataset.schema.joint_state_dim))
            pix = {}
            for c in cameras:
                h, w = (image_size, image_size) if image_size else dataset.schema.image_shapes[c]
                pix[c] = np.lib.format.open_memmap(tmp / f"pixels_{c}.npy", "w+", np.uint8, (total, h, w, 3))
            iterator = range(len(dataset))
            if progress:
                from tqdm import tqdm
                iterator = tqdm(iterator, desc=f"frame store {directory.name}", unit="episode")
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
            if directory.exists():
                shutil.rmtree(directory)
            os.replace(tmp, directory)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls(directory, verify=False)  # hashed as it was finished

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
