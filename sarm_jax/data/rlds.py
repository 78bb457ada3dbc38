"""Episode datasets on disk: RLDS episodes in a TFDS `array_record` dataset, written without TF.

Layout of a finished dataset directory (it *is* a TFDS dataset version directory):

    <directory>/
      dataset_info.json, features.json          TFDS metadata (`tfds.builder_from_directory`)
      <name>-train.array_record-00000-of-0000N  one serialized RLDS episode per record
      <name>-holdout.array_record-...           the deterministic 10 % hold-out split
      sarm_index.json                           per-episode metadata (no pixels) + split membership
      summary.json, summary.txt                 dataset-level summary, printed on open
      sarm_files.json                           size and SHA-256 of every file above (checked on open)

Each record follows the RLDS convention: `steps` is a `tfds.features.Dataset` of
`{observation: {image_<camera>, joint_state}, action, timestamp, reward, discount, is_first,
is_last, is_terminal}` and `episode_metadata` holds the task, fps, the annotations under each
protocol, mistake segments and tags.  Any TFDS user can read it with
`tfds.builder_from_directory(path).as_data_source()`; `EpisodeDataset` reads the same records
(through that data source, raw bytes) and decodes whole arrays at once, which is much faster
than TFDS's per-step decoding.

Images are stored raw (uint8 bytes, `image_format="raw"`) by default.  Measured on this machine
(224x224 frames): PNG costs 1-6 ms per frame to encode and 0.5-1.4 ms to decode, raw bytes about
0.05-0.4 ms, and array_record already compresses every record with zstd (level 3), so rendered
simulator frames shrink ~46x (PNG: ~66x) while noisy camera frames barely shrink either way
(raw+zstd 1.04x, PNG 1.4x).  Raw keeps the once-per-frame embedding pass and dataset generation
cheap and is lossless; `"png"` (lossless, smaller for camera data) and `"jpeg"` (lossy, ~10x
smaller, the Open-X choice for large real datasets) are available per dataset.

Writes are staged in a hidden sibling directory (`.<dirname>.incomplete`): one array_record
file per episode plus an append-only manifest, so an interrupted writer opened with
`resume=True` continues after the last complete episode.  `close()` assigns the splits,
groups episodes into TFDS shards (hard links for large episodes, byte copies of records for
small ones), writes metadata and summary, and moves the result into place with one rename: a
failed or unfinished write never leaves anything at `directory` that opens as a dataset.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import hashlib
import io
import json
import math
import os
import pathlib
import re
import shutil
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from sarm_jax.data.annotations import AnnotationError, Subtask, check_protocol, temporal_proportions, validate_trajectories
from sarm_jax.data import digests, example_wire, store_lock
from sarm_jax.data.episode import PROTOCOLS, Episode, EpisodeError
from sarm_jax.fileio import atomic_write_text

FORMAT = "sarm_jax.rlds"
FORMAT_VERSION = 1
SPLITS = ("train", "holdout")
IMAGE_FORMATS = ("raw", "png", "jpeg")
INDEX_FILE = "sarm_index.json"
SUMMARY_JSON = "summary.json"
SUMMARY_TXT = "summary.txt"
_FILE_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
# TFDS's own array_record writer options: one record per chunk (random access); the library
# compresses each chunk with zstd:3 by default.
_WRITER_OPTIONS = "group_size:1"
# A tf.Example is a protobuf message, and protobuf refuses messages of 2 GiB or more.
_MAX_RECORD_BYTES = 2**31 - 2**20
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


class DatasetError(ValueError):
    """A dataset (or an episode written to it) is not what it should be; names file/episode/field."""


# --------------------------------------------------------------------------------------------
# Schema: the per-dataset shapes fixed by the first episode.


@dataclasses.dataclass(frozen=True)
class Schema:
    cameras: tuple[str, ...]
    image_shapes: dict[str, tuple[int, int]]  # camera -> (H, W)
    joint_state_dim: int
    action_dim: int
    image_format: str = "raw"
    jpeg_quality: int = 95
    # name -> per-frame shape of the episodes' float32 extras, stored as
    # `steps/observation/<name>`; empty in datasets written before extras existed.
    extras: dict[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)

    @classmethod
    def of_episode(cls, episode: Episode, image_format: str, jpeg_quality: int) -> "Schema":
        return cls(
            cameras=episode.cameras,
            image_shapes={c: tuple(int(x) for x in episode.images[c].shape[1:3]) for c in episode.cameras},
            joint_state_dim=int(episode.joint_state.shape[1]),
            action_dim=int(episode.action.shape[1]),
            image_format=image_format,
            jpeg_quality=int(jpeg_quality),
            extras={k: tuple(int(x) for x in v.shape[1:]) for k, v in sorted(episode.extras.items())},
        )

    def to_json(self) -> dict:
        return {
            "cameras": list(self.cameras),
            "image_shapes": {c: list(s) for c, s in self.image_shapes.items()},
            "joint_state_dim": self.joint_state_dim,
            "action_dim": self.action_dim,
            "image_format": self.image_format,
            "jpeg_quality": self.jpeg_quality,
            "extras": {k: list(v) for k, v in self.extras.items()},
        }

    @classmethod
    def from_json(cls, d: Mapping) -> "Schema":
        return cls(
            cameras=tuple(d["cameras"]),
            image_shapes={c: tuple(s) for c, s in d["image_shapes"].items()},
            joint_state_dim=int(d["joint_state_dim"]),
            action_dim=int(d["action_dim"]),
            image_format=d["image_format"],
            jpeg_quality=int(d.get("jpeg_quality", 95)),
            extras={k: tuple(int(x) for x in v) for k, v in d.get("extras", {}).items()},
        )

    def check(self, episode: Episode) -> None:
        def fail(field, msg):
            raise DatasetError(f"episode {episode.episode_id!r}, field {field!r}: {msg}")

        if episode.cameras != self.cameras:
            fail("images", f"has cameras {list(episode.cameras)}, the dataset has {list(self.cameras)} "
                 "(every episode of a dataset carries the same cameras)")
        for cam in self.cameras:
            hw = tuple(episode.images[cam].shape[1:3])
            if hw != self.image_shapes[cam]:
                fail(f"images/{cam}", f"frames are {hw[0]}x{hw[1]}, the dataset's are "
                     f"{self.image_shapes[cam][0]}x{self.image_shapes[cam][1]}")
        if episode.joint_state.shape[1] != self.joint_state_dim:
            fail("joint_state", f"has {episode.joint_state.shape[1]} dims, the dataset has {self.joint_state_dim}")
        if episode.action.shape[1] != self.action_dim:
            fail("action", f"has {episode.action.shape[1]} dims, the dataset has {self.action_dim}")
        if sorted(episode.extras) != sorted(self.extras):
            fail("extras", f"has extras {sorted(episode.extras)}, the dataset has {sorted(self.extras)} "
                 "(every episode of a dataset carries the same extras)")
        for name, shape in self.extras.items():
            got = tuple(episode.extras[name].shape[1:])
            if got != shape:
                fail(f"extras/{name}", f"has per-frame shape {list(got)}, the dataset has {list(shape)}")

    def features(self):
        """The TFDS feature spec (RLDS layout) of one episode."""
        import tensorflow_datasets as tfds

        F = tfds.features
        obs = {}
        for cam in self.cameras:
            h, w = self.image_shapes[cam]
            if self.image_format == "raw":
                obs[f"image_{cam}"] = F.Tensor(shape=(h, w, 3), dtype=np.uint8, encoding=F.Encoding.BYTES)
            else:
                obs[f"image_{cam}"] = F.Image(shape=(h, w, 3), encoding_format=self.image_format)
        obs["joint_state"] = F.Tensor(shape=(self.joint_state_dim,), dtype=np.float32)
        for name, shape in self.extras.items():
            obs[name] = F.Tensor(shape=tuple(shape), dtype=np.float32)
        steps = F.Dataset(
            {
                "observation": obs,
                "action": F.Tensor(shape=(self.action_dim,), dtype=np.float32),
                "timestamp": F.Scalar(dtype=np.float32),
                "reward": F.Scalar(dtype=np.float32),
                "discount": F.Scalar(dtype=np.float32),
                "is_first": F.Scalar(dtype=np.bool_),
                "is_last": F.Scalar(dtype=np.bool_),
                "is_terminal": F.Scalar(dtype=np.bool_),
            }
        )
        protocol = lambda: {  # noqa: E731
            "present": F.Scalar(dtype=np.bool_),
            "names": F.Sequence(F.Text()),
            "start": F.Sequence(F.Scalar(dtype=np.int32)),
            "end": F.Sequence(F.Scalar(dtype=np.int32)),
        }
        meta = {
            "episode_id": F.Text(),
            "task": F.Text(),
            "fps": F.Scalar(dtype=np.float32),
            "annotations": {p: protocol() for p in PROTOCOLS},
            "mistakes": F.Tensor(shape=(None, 2), dtype=np.int32),
            "tag_keys": F.Sequence(F.Text()),
            "tag_values": F.Sequence(F.Text()),
        }
        return F.FeaturesDict({"steps": steps, "episode_metadata": meta})


def _encode_image(frame: np.ndarray, fmt: str, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    if fmt == "png":
        # Level 1: nearly the size of level 6 on robot frames, several times faster.
        Image.fromarray(frame).save(buf, format="png", compress_level=1)
    else:
        Image.fromarray(frame).save(buf, format="jpeg", quality=quality)
    return buf.getvalue()


def _serialize(episode: Episode, schema: Schema, features) -> bytes:
    t = episode.num_frames
    obs: dict[str, Any] = {}
    for cam in schema.cameras:
        frames = episode.images[cam]
        if schema.image_format == "raw":
            obs[f"image_{cam}"] = frames
        else:
            obs[f"image_{cam}"] = [_encode_image(f, schema.image_format, schema.jpeg_quality) for f in frames]
    obs["joint_state"] = episode.joint_state
    for name in schema.extras:
        obs[name] = episode.extras[name]
    last = np.arange(t) == t - 1
    steps = {
        "observation": obs,
        "action": episode.action,
        "timestamp": episode.timestamp,
        "reward": np.zeros(t, np.float32),
        "discount": np.ones(t, np.float32),
        "is_first": np.arange(t) == 0,
        "is_last": last,
        # A demonstration ends because its task ended, so its last step is terminal.
        "is_terminal": last,
    }
    annotations = {}
    for p in PROTOCOLS:
        subs = episode.annotations.get(p)
        annotations[p] = {
            "present": subs is not None,
            "names": [s.name for s in subs or ()],
            "start": np.array([s.start for s in subs or ()], np.int32),
            "end": np.array([s.end for s in subs or ()], np.int32),
        }
    keys = sorted(episode.tags)
    meta = {
        "episode_id": episode.episode_id,
        "task": episode.task,
        "fps": np.float32(episode.fps),
        "annotations": annotations,
        "mistakes": np.array(episode.mistakes, np.int32).reshape(-1, 2),
        "tag_keys": keys,
        "tag_values": [episode.tags[k] for k in keys],
    }
    try:
        return features.serialize_example({"steps": steps, "episode_metadata": meta})
    except Exception as e:  # TFDS re-raises with the feature name in the message
        raise DatasetError(f"episode {episode.episode_id!r}: cannot serialize ({e})") from e


_LIST_NAMES = {example_wire.BYTES_LIST: "bytes list", example_wire.FLOAT_LIST: "float list",
               example_wire.INT64_LIST: "int64 list"}


def _deserialize(raw: bytes, schema: Schema, meta: Mapping, where: str) -> Episode:
    """Whole-array decoding of one RLDS record (TFDS's numpy path decodes step by step).

    The record is indexed, not parsed (`example_wire`): raw frames come back as a read-only
    strided view into the record, without a copy and without holding the GIL, so episodes
    decode in parallel threads."""
    try:
        features = example_wire.index_features(raw)
    except example_wire.WireError as e:
        raise DatasetError(f"{where}: the record is not a tf.Example ({e})") from None
    t = int(meta["num_frames"])

    def feature(key, kind):
        got = features.get(key)
        if got is None:
            raise DatasetError(f"{where}: the record has no feature {key!r}")
        if got[0] != kind:
            raise DatasetError(f"{where}: feature {key!r} is not a {_LIST_NAMES[kind]}")
        return got[1], got[2]

    def floats(key, shape):
        v = example_wire.float_values(raw, *feature(key, example_wire.FLOAT_LIST))
        if v.size != math.prod(shape):
            raise DatasetError(f"{where}: feature {key!r} has {v.size} values, expected shape {shape}")
        return v.reshape(shape)

    images = {}
    for cam in schema.cameras:
        h, w = schema.image_shapes[cam]
        values = example_wire.bytes_spans(raw, *feature(f"steps/observation/image_{cam}", example_wire.BYTES_LIST))
        if len(values) != t:
            raise DatasetError(f"{where}: camera {cam!r} has {len(values)} frames, the index says {t}")
        if schema.image_format == "raw":
            frames = example_wire.fixed_size_values(raw, values, h * w * 3)
            if frames is None:
                sizes = {b - a for a, b in values}
                layout = "frames of unequal size" if len(sizes) > 1 else f"frames of {min(sizes)} bytes"
                raise DatasetError(f"{where}: camera {cam!r} holds {sum(b - a for a, b in values)} bytes in"
                                   f" {layout}, expected {t} frames of {h}x{w}x3")
            images[cam] = frames.reshape(t, h, w, 3)
        else:
            from PIL import Image

            out = np.empty((t, h, w, 3), np.uint8)
            for i, (a, b) in enumerate(values):
                with Image.open(io.BytesIO(raw[a:b])) as im:
                    out[i] = np.asarray(im.convert("RGB"))
            images[cam] = out
    return Episode(
        episode_id=meta["episode_id"],
        task=meta["task"],
        fps=float(meta["fps"]),
        images=images,
        joint_state=floats("steps/observation/joint_state", (t, schema.joint_state_dim)),
        action=floats("steps/action", (t, schema.action_dim)),
        timestamp=floats("steps/timestamp", (t,)),
        annotations=_annotations_from_json(meta["annotations"]),
        mistakes=[tuple(m) for m in meta["mistakes"]],
        tags=dict(meta["tags"]),
        extras={name: floats(f"steps/observation/{name}", (t, *shape)) for name, shape in schema.extras.items()},
    )


def _annotations_from_json(d: Mapping) -> dict[str, list[Subtask]]:
    return {p: [Subtask(str(n), int(s), int(e)) for n, s, e in subs] for p, subs in d.items()}


# --------------------------------------------------------------------------------------------
# Splits, protocols and the summary: pure functions of the episode metadata.


def _split_key(seed: int, episode_id: str) -> str:
    return hashlib.sha256(f"{seed}:{episode_id}".encode()).hexdigest()


def holdout_count(n: int, fraction: float) -> int:
    """round(fraction * n), halves rounding up."""
    if n == 0 or fraction <= 0:
        return 0
    return min(n - 1, int(math.floor(fraction * n + 0.5)))


def assign_splits(
    episode_ids: Sequence[str], groups: Sequence[str], holdout_fraction: float, seed: int
) -> list[str]:
    """Deterministic train/hold-out assignment.

    Within each group (episodes annotated under the same protocols, so a dataset mixing sparse
    and dense episodes holds out 10 % of each, as in the paper) the `holdout_count` episodes
    with the smallest sha256(seed:episode_id) are held out.  If that holds out nothing in a
    dataset of at least two episodes, the one episode with the smallest key is held out, so a
    small dataset still has something to validate on.  The result depends on the set of
    episode ids only, not on the order in which they were written.
    """
    out = ["train"] * len(episode_ids)
    by_group: dict[str, list[int]] = collections.defaultdict(list)
    for i, g in enumerate(groups):
        by_group[g].append(i)
    for members in by_group.values():
        k = holdout_count(len(members), holdout_fraction)
        ranked = sorted(members, key=lambda i: _split_key(seed, episode_ids[i]))
        for i in ranked[:k]:
            out[i] = "holdout"
    if holdout_fraction > 0 and len(out) >= 2 and "holdout" not in out:
        out[min(range(len(out)), key=lambda i: _split_key(seed, episode_ids[i]))] = "holdout"
    return out


def infer_protocols(metas: Sequence[Mapping]) -> dict[str, tuple[str, ...]]:
    """Per protocol, the most common subtask-name sequence (ordered by start frame).

    Ties go to the sequence seen first.  Pass `protocols=` to the writer to fix them instead.
    """
    out = {}
    for p in PROTOCOLS:
        counts: collections.Counter = collections.Counter()
        first_seen: dict[tuple, int] = {}
        for i, m in enumerate(metas):
            subs = m["annotations"].get(p)
            if not subs:
                continue
            seq = tuple(n for n, s, e in sorted(subs, key=lambda x: (x[1], x[2])))
            if len(set(seq)) != len(seq):
                continue  # a repeated subtask cannot define a protocol
            counts[seq] += 1
            first_seen.setdefault(seq, i)
        if counts:
            out[p] = max(counts, key=lambda s: (counts[s], -first_seen[s]))
    return out


def _group_of(meta: Mapping) -> str:
    return "+".join(p for p in PROTOCOLS if p in meta["annotations"]) or "none"


def build_summary(
    name: str,
    metas: Sequence[Mapping],
    splits: Sequence[str],
    protocols: Mapping[str, Sequence[str]],
    schema: Schema,
    holdout_fraction: float,
    split_seed: int,
    extra: Mapping | None = None,
) -> dict:
    summary: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": name,
        "episodes": len(metas),
        "frames": int(sum(m["num_frames"] for m in metas)),
        "cameras": list(schema.cameras),
        "image_shapes": {c: list(s) for c, s in schema.image_shapes.items()},
        "image_format": schema.image_format,
        "joint_state_dim": schema.joint_state_dim,
        "action_dim": schema.action_dim,
        "fps": sorted({float(m["fps"]) for m in metas}),
        "holdout_fraction": holdout_fraction,
        "split_seed": split_seed,
        "splits": {
            s: {
                "episodes": sum(1 for x in splits if x == s),
                "frames": int(sum(m["num_frames"] for m, x in zip(metas, splits) if x == s)),
            }
            for s in SPLITS
        },
        "tasks": dict(collections.Counter(m["task"] for m in metas).most_common()),
        "unannotated": sum(1 for m in metas if not m["annotations"]),
        "with_mistakes": sum(1 for m in metas if m["mistakes"]),
        "protocols": {},
        "tags": {},
    }
    for p, names in protocols.items():
        idx = [i for i, m in enumerate(metas) if p in m["annotations"]]
        anns = [metas[i]["annotations"][p] for i in idx]
        nframes = [metas[i]["num_frames"] for i in idx]
        mistakes = [metas[i]["mistakes"] for i in idx]
        ids = [metas[i]["episode_id"] for i in idx]
        entry: dict[str, Any] = {"subtasks": list(names), "annotated": len(idx)}
        if idx:
            verdicts, label_summary = validate_trajectories(anns, names, nframes, mistakes, ids)
            entry.update(kept=label_summary.kept, not_kept=label_summary.not_kept, examples=label_summary.examples)
            entry["kept_by_split"] = {
                s: sum(1 for i, v in zip(idx, verdicts) if v.kept and splits[i] == s) for s in SPLITS
            }
            try:
                props = temporal_proportions(anns, names, nframes, mistakes)
                entry["temporal_proportions"] = {n: float(v) for n, v in zip(names, props)}
            except AnnotationError:
                entry["temporal_proportions"] = None
        else:
            entry.update(kept=0, not_kept={}, examples={}, kept_by_split={s: 0 for s in SPLITS},
                         temporal_proportions=None)
        summary["protocols"][p] = entry
    tag_values: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for m in metas:
        for k, v in m["tags"].items():
            tag_values[k][v] += 1
    for k, c in sorted(tag_values.items()):
        # Free-text tags (one value per episode) are not worth counting.
        summary["tags"][k] = dict(c.most_common()) if len(c) <= 50 else {"distinct_values": len(c)}
    if extra:
        summary["extra"] = dict(extra)
    return summary


def format_summary(summary: Mapping) -> str:
    s = summary
    lines = [
        f"dataset {s['name']!r}: {s['episodes']} episodes, {s['frames']} frames, fps {s['fps']}, "
        f"cameras {s['cameras']} ({s['image_format']}), joint_state {s['joint_state_dim']}, action {s['action_dim']}",
        "  splits: " + ", ".join(f"{k} {v['episodes']} episodes / {v['frames']} frames" for k, v in s["splits"].items())
        + f" (hold-out fraction {s['holdout_fraction']}, seed {s['split_seed']})",
        f"  tasks: {len(s['tasks'])} distinct; unannotated episodes: {s['unannotated']}; "
        f"with mistake segments: {s['with_mistakes']}",
    ]
    for p, e in s["protocols"].items():
        lines.append(f"  protocol {p} {e['subtasks']}: {e['kept']}/{e['annotated']} annotated episodes kept")
        for reason, count in e["not_kept"].items():
            verb = "excluded" if reason == "mistake_segment" else "discarded"
            lines.append(f"    {verb} {count}: {reason} (first: {e['examples'][reason]})")
        if e["temporal_proportions"]:
            props = ", ".join(f"{n} {v:.3f}" for n, v in e["temporal_proportions"].items())
            lines.append(f"    temporal proportions: {props}")
        else:
            lines.append("    temporal proportions: none (no kept episode)")
    for k, c in s["tags"].items():
        lines.append(f"  tag {k}: {c}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Writing.


def _staging_dir(directory: pathlib.Path) -> pathlib.Path:
    return directory.parent / f".{directory.name}.incomplete"


# Every other file of a finished dataset with its size and digest, written last (`digests`).
FILES_MANIFEST = "sarm_files.json"


def files_problem(directory: pathlib.Path, contents: bool = False) -> str | None:
    """Why the files at `directory` are not those its writer finished, or None.  Sizes of every
    file and digests of the metadata are always checked; the shards' digests only with
    `contents` (reading them takes a pass over the dataset, while array_record already checks a
    hash of every chunk as it reads it, so a damaged record fails to read instead of decoding)."""
    path = directory / FILES_MANIFEST
    if not path.is_file():
        return f"{path}: missing (a dataset written by an older sarm_jax, without file digests)"
    try:
        files = json.loads(path.read_text())["files"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        return f"{path}: unreadable ({e})"
    problem = digests.first_mismatch(directory, files, contents=False)
    if problem or contents:
        return problem or digests.first_mismatch(directory, files)
    return digests.first_mismatch(directory, {n: r for n, r in files.items() if ".array_record-" not in n})


def is_complete(directory: pathlib.Path, contents: bool = False) -> bool:
    """Whether a finished dataset is at `directory` (what a resumable generator skips).

    Raises DatasetError naming the file when one is there but its files are not those written
    (a size, or a metadata digest, differs; with `contents` also a shard's digest), or it was
    written without digests: such a dataset is neither skipped nor silently replaced."""
    directory = pathlib.Path(directory)
    if not ((directory / INDEX_FILE).is_file() and (directory / "dataset_info.json").is_file()):
        return False
    problem = files_problem(directory, contents)
    if problem:
        raise DatasetError(f"{problem}; delete {directory} (or write it with overwrite=True) to rebuild it")
    return True


class DatasetWriter:
    """Writes `Episode`s into an RLDS/TFDS array_record dataset at `directory`.

    Use as a context manager; `close()` (or leaving the block without an exception) finalises.
    If the block raises, the staged episodes are kept when `resume=True` (so a rerun with
    `resume=True` continues from them) and deleted otherwise.  `episode_id in writer` tells a
    resumable generator which episodes are already written.

    `protocols` fixes the ordered subtask names per protocol ('sparse', 'dense'); when None
    they are inferred from the annotations at close (`infer_protocols`).  `summary_extra`
    (JSON-serialisable) is stored in the summary under "extra", e.g. the source dataset's own
    temporal proportions.

    A writer holds the dataset's build lock (`store_lock`) from construction to close, so a
    second writer of the same directory waits for it; a generator that checks `is_complete`
    first takes the same lock around both.  Replacing a dataset that a process has open
    (`EpisodeDataset.open`) is refused in one line.
    """

    def __init__(
        self,
        directory,
        *,
        name: str,
        protocols: Mapping[str, Sequence[str]] | None = None,
        holdout_fraction: float = 0.1,
        split_seed: int = 0,
        resume: bool = False,
        overwrite: bool = False,
        image_format: str = "raw",
        jpeg_quality: int = 95,
        shard_bytes: int = 256 * 2**20,
        summary_extra: Mapping | None = None,
    ):
        self.directory = pathlib.Path(directory).absolute()
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise DatasetError(f"dataset name {name!r}: expected lower-case letters, digits and '_' "
                               "starting with a letter (it is part of the TFDS file names)")
        if image_format not in IMAGE_FORMATS:
            raise DatasetError(f"image_format {image_format!r}: expected one of {IMAGE_FORMATS}")
        if not (0.0 <= holdout_fraction < 1.0):
            raise DatasetError(f"holdout_fraction must be in [0, 1), got {holdout_fraction}")
        if protocols is not None:
            bad = [p for p in protocols if p not in PROTOCOLS]
            if bad:
                raise DatasetError(f"protocols: unknown protocol(s) {bad}; expected a subset of {PROTOCOLS}")
            protocols = {p: check_protocol(v) for p, v in protocols.items()}
        self.name = name
        self._settings = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": name,
            "protocols": None if protocols is None else {p: list(v) for p, v in protocols.items()},
            "holdout_fraction": float(holdout_fraction),
            "split_seed": int(split_seed),
            "image_format": image_format,
            "jpeg_quality": int(jpeg_quality),
        }
        self._resume = resume
        self._overwrite = overwrite
        self._shard_bytes = int(shard_bytes)
        self._summary_extra = dict(summary_extra or {})
        self._staging = _staging_dir(self.directory)
        self._closed = False
        self._schema: Schema | None = None
        self._features = None
        self._entries: list[dict] = []  # manifest entries in write order
        self._ids: set[str] = set()
        # Held until close/abort: one writer per dataset (its staging directory is shared).
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(store_lock.exclusive(self.directory, "the dataset"))
        try:
            self._start()
        except BaseException:
            self._lock.close()
            raise

    def _start(self) -> None:
        """Continues the staged write (resuming) or starts a new one."""
        resume, overwrite = self._resume, self._overwrite
        if self.directory.exists() and not overwrite:
            what = "a complete dataset" if is_complete(self.directory) else "something"
            raise DatasetError(f"{self.directory} already holds {what}; pass overwrite=True to replace it")
        if self._staging.exists():
            if resume:
                self._load_staging()
                return
            if not overwrite:
                raise DatasetError(
                    f"an unfinished write of {self.directory} exists at {self._staging}; pass resume=True "
                    "to continue it or overwrite=True to discard it"
                )
            shutil.rmtree(self._staging)
        (self._staging / "episodes").mkdir(parents=True)
        self._write_settings()

    # -- staging ---------------------------------------------------------------------------

    @property
    def _manifest(self) -> pathlib.Path:
        return self._staging / "manifest.jsonl"

    def _write_settings(self) -> None:
        d = dict(self._settings, schema=None if self._schema is None else self._schema.to_json())
        atomic_write_text(self._staging / "writer.json", json.dumps(d, indent=1))

    def _load_staging(self) -> None:
        settings_path = self._staging / "writer.json"
        try:
            saved = json.loads(settings_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(f"{settings_path}: cannot resume, the writer settings are unreadable ({e}); "
                               "pass overwrite=True to start over") from None
        for key, value in self._settings.items():
            if saved.get(key) != value:
                raise DatasetError(
                    f"{settings_path}: cannot resume, field {key!r} was {saved.get(key)!r} when the write "
                    f"started but is {value!r} now"
                )
        if saved.get("schema") is not None:
            self._schema = Schema.from_json(saved["schema"])
        lines = self._manifest.read_text().split("\n") if self._manifest.exists() else []
        if lines and lines[-1] == "":
            lines.pop()
        for n, line in enumerate(lines):
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                if n == len(lines) - 1:
                    break  # the process died while appending this line: that episode is not done
                raise DatasetError(f"{self._manifest}, line {n + 1}: not valid JSON") from None
            path = self._staging / entry["file"]
            if not path.is_file():
                raise DatasetError(f"{self._manifest}, line {n + 1}: episode {entry['meta']['episode_id']!r} "
                                   f"is recorded but its file {path} is missing")
            self._entries.append(entry)
            self._ids.add(entry["meta"]["episode_id"])
        # Rewrite the manifest without a torn last line, and drop files of unfinished episodes.
        atomic_write_text(self._manifest, "".join(json.dumps(e) + "\n" for e in self._entries))
        known = {e["file"] for e in self._entries}
        for f in (self._staging / "episodes").iterdir():
            if f"episodes/{f.name}" not in known:
                f.unlink()
        shutil.rmtree(self._staging / "build", ignore_errors=True)

    # -- public API ------------------------------------------------------------------------

    def __contains__(self, episode_id: str) -> bool:
        return episode_id in self._ids

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def episode_ids(self) -> list[str]:
        return [e["meta"]["episode_id"] for e in self._entries]

    def add(self, episode: Episode) -> None:
        from array_record.python import array_record_module

        if self._closed:
            raise DatasetError(f"writer for {self.directory} is closed")
        if not isinstance(episode, Episode):
            raise DatasetError(f"add() expects an Episode, got {type(episode).__name__}")
        try:
            # A shallow copy re-runs Episode's normalisation (fields may have been edited after
            # construction) and validation, without touching the caller's object.
            episode = dataclasses.replace(episode)
        except (EpisodeError, AnnotationError) as e:
            raise DatasetError(str(e)) from None
        if episode.episode_id in self._ids:
            raise DatasetError(f"episode {episode.episode_id!r} was already written to {self.directory}")
        given = self._settings["protocols"]
        if given is not None:
            extra = [p for p in episode.annotations if p not in given]
            if extra:
                raise DatasetError(
                    f"episode {episode.episode_id!r}, field 'annotations': protocol(s) {extra} are not among "
                    f"the writer's protocols {sorted(given)}"
                )
        if self._schema is None:
            self._schema = Schema.of_episode(episode, self._settings["image_format"], self._settings["jpeg_quality"])
            self._write_settings()
        self._schema.check(episode)
        if self._features is None:
            self._features = self._schema.features()
        record = _serialize(episode, self._schema, self._features)
        if len(record) >= _MAX_RECORD_BYTES:
            raise DatasetError(
                f"episode {episode.episode_id!r}: its record is {len(record) / 2**30:.2f} GiB, over the 2 GiB "
                "protobuf limit; use image_format='jpeg' or 'png', or smaller images"
            )
        seq = len(self._entries)
        rel = f"episodes/{seq:08d}.array_record"
        final = self._staging / rel
        # ArrayRecord writes to a path of its own, so the rename is done here rather than by fileio.
        tmp = final.with_name(final.name + ".tmp")
        writer = array_record_module.ArrayRecordWriter(os.fspath(tmp), _WRITER_OPTIONS)
        writer.write(record)
        writer.close()
        os.replace(tmp, final)
        entry = {"file": rel, "bytes": len(record), "meta": dict(episode.metadata())}
        entry["meta"]["annotations"] = {p: [list(s) for s in v] for p, v in entry["meta"]["annotations"].items()}
        with open(self._manifest, "a") as f:
            f.write(json.dumps(entry) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self._entries.append(entry)
        self._ids.add(episode.episode_id)

    def close(self) -> pathlib.Path:
        if self._closed:
            return self.directory
        if not self._entries:
            raise DatasetError(f"no episodes were added to {self.directory}; nothing to write")
        try:
            self._finalise()
        except BaseException:
            self.abort()  # keeps the staged episodes for a retry only when resuming
            raise
        return self.directory

    def _finalise(self) -> None:
        metas = [e["meta"] for e in self._entries]
        given = self._settings["protocols"]
        protocols = infer_protocols(metas) if given is None else {p: tuple(v) for p, v in given.items()}
        splits = assign_splits(
            [m["episode_id"] for m in metas],
            [_group_of(m) for m in metas],
            self._settings["holdout_fraction"],
            self._settings["split_seed"],
        )
        build = self._staging / "build"
        shutil.rmtree(build, ignore_errors=True)
        build.mkdir()
        positions = self._write_shards(build, splits)
        self._write_tfds_metadata(build)
        summary = build_summary(
            self.name, metas, splits, protocols, self._schema,
            self._settings["holdout_fraction"], self._settings["split_seed"], self._summary_extra,
        )
        index = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "schema": self._schema.to_json(),
            "protocols": {p: list(v) for p, v in protocols.items()},
            "episodes": [dict(m, split=s, split_index=j) for m, s, j in zip(metas, splits, positions)],
        }
        atomic_write_text(build / INDEX_FILE, json.dumps(index))
        atomic_write_text(build / SUMMARY_JSON, json.dumps(summary, indent=1))
        atomic_write_text(build / SUMMARY_TXT, format_summary(summary) + "\n")
        # The manifest goes last: a build without it never counts as finished.
        files = dict(self._shard_files)
        files.update(digests.record_files(build, sorted(set(os.listdir(build)) - set(files))))
        atomic_write_text(build / FILES_MANIFEST, json.dumps({"algorithm": digests.ALGORITHM, "files": files}, indent=1))
        # Only now does anything appear at `directory`, in one rename.
        if self.directory.exists() and not self._overwrite:
            raise DatasetError(f"{self.directory} appeared while writing; pass overwrite=True to replace it")
        try:
            with store_lock.replacing(self.directory, "the dataset"):
                if self.directory.exists():
                    os.replace(self.directory, self._staging / "old")
                os.replace(build, self.directory)
        except store_lock.StoreInUseError as e:
            raise DatasetError(str(e)) from None
        shutil.rmtree(self._staging)
        self._closed = True
        self._lock.close()

    def abort(self) -> None:
        """Stops without finalising; keeps the staged episodes only when resuming is enabled."""
        self._closed = True
        if not self._resume:
            shutil.rmtree(self._staging, ignore_errors=True)
        self._lock.close()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- finalisation helpers --------------------------------------------------------------

    def _write_shards(self, build: pathlib.Path, splits: Sequence[str]) -> list[int]:
        from array_record.python import array_record_module

        positions = [0] * len(splits)
        self._shard_lengths: dict[str, list[int]] = {}
        self._split_bytes: dict[str, int] = {}
        self._shard_files: dict[str, dict] = {}  # file name -> size and digest, as written
        for split in SPLITS:
            members = [i for i, s in enumerate(splits) if s == split]
            for j, i in enumerate(members):
                positions[i] = j
            shards: list[list[int]] = []
            size = self._shard_bytes
            for i in members:
                if size >= self._shard_bytes:
                    shards.append([])
                    size = 0
                shards[-1].append(i)
                size += self._entries[i]["bytes"]
            if not shards:
                continue
            self._shard_lengths[split] = [len(s) for s in shards]
            total = 0
            for k, shard in enumerate(shards):
                path = build / f"{self.name}-{split}.array_record-{k:05d}-of-{len(shards):05d}"
                sources = [self._staging / self._entries[i]["file"] for i in shard]
                if len(sources) == 1:
                    # A large episode is a shard of its own: link instead of copying.  A link
                    # (not a move) keeps the staged file for a resume if finalising fails.
                    try:
                        os.link(sources[0], path)
                    except OSError:
                        shutil.copyfile(sources[0], path)
                else:
                    writer = array_record_module.ArrayRecordWriter(os.fspath(path), _WRITER_OPTIONS)
                    for src in sources:
                        reader = array_record_module.ArrayRecordReader(os.fspath(src))
                        writer.write(reader.read([0])[0])
                        reader.close()
                    writer.close()
                self._shard_files[path.name] = digests.file_record(path)  # just written: read from the page cache
                total += self._shard_files[path.name]["bytes"]
            self._split_bytes[split] = total
        return positions

    def _write_tfds_metadata(self, build: pathlib.Path) -> None:
        import tensorflow_datasets as tfds

        split_infos = [
            tfds.core.SplitInfo(name=s, shard_lengths=lengths, num_bytes=self._split_bytes[s], filename_template=None)
            for s, lengths in self._shard_lengths.items()
        ]
        tfds.folder_dataset.write_metadata(
            data_dir=os.fspath(build),
            features=self._features,
            split_infos=split_infos,
            filename_template=_FILE_TEMPLATE,
            check_data=False,
            description=(
                f"SARM episodes in RLDS layout ({FORMAT} v{FORMAT_VERSION}); per-episode metadata "
                f"in {INDEX_FILE}, dataset summary in {SUMMARY_JSON}."
            ),
            disable_shuffling=True,
        )


def write_dataset(episodes: Iterable[Episode], directory, **writer_kwargs) -> pathlib.Path:
    """Writes all `episodes` (skipping ids already staged when resuming) and finalises."""
    with DatasetWriter(directory, **writer_kwargs) as writer:
        for ep in episodes:
            if ep.episode_id in writer:
                continue
            writer.add(ep)
    return writer.directory


# --------------------------------------------------------------------------------------------
# Reading.


def decode_record(readers: dict, path: str, position: int, schema_json: dict, meta: Mapping,
                  where: str) -> Episode:
    """One episode record read and decoded, frames contiguous: the work of a decode worker
    process (`EpisodeDataset.decode_task` gives the arguments after `readers`).

    `readers` (file -> open reader, filled as needed) belongs to one thread: `seek` + `read()`
    took about half the time of TFDS's `read([i])` on a 2-core CPU (60 vs 135 ms for a 45 MB
    record, half the page faults), but it holds the GIL and moves the reader's position."""
    from array_record.python import array_record_module

    try:
        reader = readers.get(path)
        if reader is None:
            reader = readers[path] = array_record_module.ArrayRecordReader(
                path, options="readahead_buffer_size:0", file_reader_buffer_size=1 << 20)
        reader.seek(position)
        raw = reader.read()
    except Exception as e:
        raise DatasetError(f"{where}: cannot read the record ({e})") from None
    return _deserialize(raw, Schema.from_json(schema_json), meta, where).make_frames_contiguous()


class EpisodeDataset:
    """Random access to a finished dataset; pixels are read only by `episode(i)`.

    The per-episode metadata (a few hundred bytes each) is held in memory; episode records are
    read one at a time through TFDS's array_record data source and not cached, so memory does
    not grow with the number of episodes read.
    """

    def __init__(self, path: pathlib.Path, index: dict, summary: dict, sources: dict,
                 shards: dict[str, list[tuple[str, int]]] | None = None):
        self.path = path
        self._shards = shards or {}  # split -> [(array_record file, records in it)], in order
        self._index = index
        self.summary = summary
        self._sources = sources
        self.schema = Schema.from_json(index["schema"])
        self._episodes = index["episodes"]
        self._by_id = {m["episode_id"]: i for i, m in enumerate(self._episodes)}
        self._splits = {
            s: np.array([i for i, m in enumerate(self._episodes) if m["split"] == s], np.int64) for s in SPLITS
        }

    @classmethod
    def open(cls, path, *, quiet: bool = False, contents: bool = False) -> "EpisodeDataset":
        """The finished dataset at `path`, after checking its files against the sizes and
        digests written with it (`is_complete`; `contents=True` also hashes the shards).
        `content_digest` identifies those files (stores derived from the dataset key on it)."""
        import tensorflow_datasets as tfds
        from tensorflow_datasets.core import decode

        path = pathlib.Path(path).absolute()
        lease = store_lock.lease(path)  # a writer does not replace the dataset while it is open
        if not path.is_dir():
            hint = ""
            if _staging_dir(path).exists():
                hint = f" (an unfinished write exists at {_staging_dir(path)}; resume it with resume=True)"
            raise DatasetError(f"{path}: no dataset here{hint}")
        for required in ("dataset_info.json", "features.json", INDEX_FILE, SUMMARY_JSON):
            if not (path / required).is_file():
                raise DatasetError(f"{path}: not a complete {FORMAT} dataset, {required} is missing")
        problem = files_problem(path, contents)
        if problem:
            raise DatasetError(f"{problem}; re-import or regenerate the dataset")
        try:
            index = json.loads((path / INDEX_FILE).read_text())
            summary = json.loads((path / SUMMARY_JSON).read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: {INDEX_FILE} or {SUMMARY_JSON} is not valid JSON ({e})") from None
        if index.get("format") != FORMAT or index.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{path / INDEX_FILE}: expected format {FORMAT} v{FORMAT_VERSION}, "
                               f"got {index.get('format')} v{index.get('format_version')}")
        builder = tfds.builder_from_directory(os.fspath(path))
        counts = collections.Counter(m["split"] for m in index["episodes"])
        sources, shards = {}, {}
        for split in SPLITS:
            in_tfds = builder.info.splits[split].num_examples if split in builder.info.splits else 0
            if in_tfds != counts.get(split, 0):
                raise DatasetError(f"{path}: split {split!r} has {in_tfds} records in dataset_info.json but "
                                   f"{counts.get(split, 0)} episodes in {INDEX_FILE}")
            if in_tfds:
                sources[split] = builder.as_data_source(
                    split=split, deserialize_method=decode.DeserializeMethod.RAW_BYTES
                )
                info = builder.info.splits[split]
                shards[split] = [(os.fspath(f), int(n)) for f, n in zip(info.filepaths, info.shard_lengths)]
        ds = cls(path, index, summary, sources, shards)
        ds._lease = lease
        ds.content_digest = hashlib.sha256((path / FILES_MANIFEST).read_bytes()).hexdigest()[:16]
        if not quiet:
            print(format_summary(summary))
        return ds

    def __len__(self) -> int:
        return len(self._episodes)

    @property
    def protocols(self) -> dict[str, tuple[str, ...]]:
        return {p: tuple(v) for p, v in self._index["protocols"].items()}

    @property
    def episode_ids(self) -> list[str]:
        return [m["episode_id"] for m in self._episodes]

    def index_of(self, episode_id: str) -> int:
        try:
            return self._by_id[episode_id]
        except KeyError:
            raise DatasetError(f"{self.path}: no episode {episode_id!r}") from None

    def _check(self, i) -> int:
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
            raise DatasetError(f"{self.path}: episode index must be an integer, got {i!r}")
        if not 0 <= i < len(self._episodes):
            raise DatasetError(f"{self.path}: episode index {i} out of range [0, {len(self._episodes)})")
        return int(i)

    def metadata(self, i: int) -> dict:
        m = self._episodes[self._check(i)]
        return {
            "index": int(i),
            "episode_id": m["episode_id"],
            "task": m["task"],
            "fps": float(m["fps"]),
            "num_frames": int(m["num_frames"]),
            "cameras": tuple(m["cameras"]),
            "annotations": _annotations_from_json(m["annotations"]),
            "mistakes": [tuple(x) for x in m["mistakes"]],
            "tags": dict(m["tags"]),
            "split": m["split"],
        }

    def _where(self, i: int) -> str:
        m = self._episodes[i]
        return f"{self.path}, episode {m['episode_id']!r} (index {i}, {m['split']} record {m['split_index']})"

    def decode_task(self, i: int) -> tuple:
        """The arguments of `decode_record` for episode i, which decodes it without this object
        (in a worker process): (array_record file, position in it, schema json, index entry,
        where)."""
        i = self._check(i)
        m = self._episodes[i]
        pos = int(m["split_index"])
        for path, n in self._shards.get(m["split"], []):
            if pos < n:
                return path, pos, self._index["schema"], m, self._where(i)
            pos -= n
        raise DatasetError(f"{self._where(i)}: no array_record shard of split {m['split']!r} holds this record")

    def episode(self, i: int) -> Episode:
        i = self._check(i)
        m = self._episodes[i]
        where = self._where(i)
        try:
            raw = self._sources[m["split"]][m["split_index"]]
        except Exception as e:
            raise DatasetError(f"{where}: cannot read the record ({e})") from None
        return _deserialize(raw, self.schema, m, where)

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self.episode(i)

    def split(self, name: str) -> np.ndarray:
        if name not in self._splits:
            raise DatasetError(f"{self.path}: unknown split {name!r}; expected one of {SPLITS}")
        return self._splits[name].copy()

    def data_source(self, split: str):
        """TFDS's own decoded data source for `split` (per-step decoding; for interoperability)."""
        import tensorflow_datasets as tfds

        return tfds.builder_from_directory(os.fspath(self.path)).as_data_source(split=split)

    def __repr__(self) -> str:
        return f"EpisodeDataset({os.fspath(self.path)!r}, {len(self)} episodes)"
