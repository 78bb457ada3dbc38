"""Progress-label files: the per-frame progress a trained reward model gave every frame of a
dataset (`sarm_jax.reward.labelling.label_dataset` writes them; RA-BC's policy data and the
LeRobot export read them).

    <name>.npz   episode_ids, offsets [E+1], progress_<protocol> [N] float32 (or `progress`
                 for a one-head model; `..._smoothed` beside each when smoothing was on)
    <name>.json  what the writer was given (the model, protocols, settings), the npz's size and
                 SHA-256 and the fingerprint of the dataset it labels (written last)

`read_progress` refuses, in one line naming the file, labels whose npz differs from what was
written or that belong to another version of the dataset.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from sarm_jax.data import digests, store_lock
from sarm_jax.data.frame_store import dataset_fingerprint
from sarm_jax.data.rlds import DatasetError
from sarm_jax.fileio import atomic_write_bytes, atomic_write_json


class LabelFileError(DatasetError):
    """A progress-label file is missing, damaged, or not of the dataset it is read for."""


def write_progress(path, arrays, dataset, info) -> Path:
    """Writes label arrays to `path` (<name>.npz), then <name>.json: `info` plus the npz's size
    and digest and the fingerprint of `dataset` (what `read_progress` checks).  The json goes
    last, so labels whose write was interrupted never match it."""
    path = Path(path)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    with store_lock.exclusive(path, "the progress labels"):  # the pair is replaced as one
        atomic_write_bytes(path, data)
        atomic_write_json(path.with_suffix(".json"), {
            **info, "files": {path.name: digests.bytes_record(data)}, "dataset": str(dataset.path),
            "dataset_fingerprint": dataset_fingerprint(dataset)})
    return path


def read_progress(path, dataset=None) -> dict[str, np.ndarray]:
    """The arrays of a label file written by `write_progress` (<name>.npz), after checking its
    size and digest against <name>.json and, with `dataset`, that it labels this dataset as it
    is now.  Labels cannot be rebuilt without the model, so a mismatch raises `LabelFileError`."""
    path = Path(path)
    meta_path = path.with_suffix(".json")
    fix = "; label the dataset again (configs/label_progress.py)"
    # Both files of one write: a labelling run replacing them waits, or is waited for.
    with store_lock.shared(path, "the progress labels"):
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise LabelFileError(f"{meta_path}: unreadable ({e}), so the labels in {path.name} cannot be"
                                 f" checked{fix}") from None
        record = meta.get("files", {}).get(path.name)
        if record is None:
            raise LabelFileError(f"{meta_path}: no size and digest recorded for {path.name} (written by an older"
                                 f" sarm_jax or for another file){fix}")
        try:
            data = path.read_bytes()  # checked and parsed from the same bytes
        except OSError as e:
            raise LabelFileError(f"{path}: unreadable ({e}){fix}") from None
    if digests.bytes_record(data) != {k: record.get(k) for k in ("bytes", digests.ALGORITHM)}:
        what = f"{len(data)} bytes, but {record.get('bytes')} were written" if len(data) != record.get("bytes") else \
            f"contents differ from those written (the {digests.ALGORITHM} digest does not match)"
        raise LabelFileError(f"{path}: {what}{fix}")
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    if dataset is not None and meta.get("dataset_fingerprint") != dataset_fingerprint(dataset):
        raise LabelFileError(f"{path}: labels of another version of {dataset.path} (its episodes or files"
                             f" changed since labelling){fix}")
    return arrays
