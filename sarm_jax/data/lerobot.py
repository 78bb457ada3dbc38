"""LeRobot v3.0 datasets <-> our RLDS datasets (`sarm_jax.data.rlds`).

LeRobot v3.0 layout (several episodes share one parquet / mp4 file):

    meta/info.json                    codebase_version "v3.0", fps, features, data_path, video_path
    meta/tasks.parquet                task (pandas index) -> task_index
    meta/episodes/chunk-*/file-*.parquet
        episode_index, tasks, length, dataset_from_index, dataset_to_index,
        data/chunk_index, data/file_index,
        videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp},
        {sparse,dense}_subtask_{names,start_frames,end_frames}   (LeRobot's SARM annotation tool)
    meta/temporal_proportions_{sparse,dense}.json                 (same tool; name -> proportion)
    data/chunk-*/file-*.parquet       observation.state, action, timestamp, frame_index, episode_index, index, task_index
    videos/<key>/chunk-*/file-*.mp4   AV1 or H.264; episode = [from_timestamp, to_timestamp) of the file

Annotation frames.  LeRobot's SARM annotation tool writes *shared* boundaries: a subtask's end
frame equals the next one's start frame, and the last end frame may be the episode length T
(`int(seconds * fps)`).  Our convention is inclusive and non-overlapping (`sarm_jax.data.annotations`).
With `annotation_frames="lerobot"` (default) the importer maps a shared boundary
`end_k == start_{k+1}` to `end_k = start_{k+1} - 1` and a final `end == T` to `T - 1`; the
exporter writes contiguous subtasks back as shared boundaries, so ours -> LeRobot -> ours is
exact.  `annotation_frames="inclusive"` passes frames through unchanged both ways.

Columns we add on export (and read back on import, so a round trip keeps them):
`sarm_episode_id`, `sarm_tags` (JSON), `sarm_mistake_start_frames`, `sarm_mistake_end_frames`.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import pathlib
import re
import shutil
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from sarm_jax.data import digests, rlds, store_lock, video
from sarm_jax.data.annotations import Subtask
from sarm_jax.data.episode import CAMERAS, ENV_STATE_EXTRA, PROTOCOLS, REQUIRED_CAMERA, Episode, EpisodeError

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_GLOB = "meta/episodes/chunk-*/file-*.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
ANNOTATION_CONVENTIONS = ("lerobot", "inclusive")
# `observation.state` is the joint state; `observation.environment_state` (where a dataset has
# it) becomes the episode's `ENV_STATE_EXTRA` extra (`sarm_jax.data.episode`).
ENV_STATE_KEY = "observation.environment_state"
_ANN_FIELDS = ("names", "start_frames", "end_frames")


class LeRobotError(ValueError):
    """A LeRobot dataset is malformed or does not match the request; names file and episode."""


def _cols(protocol: str) -> tuple[str, str, str]:
    return tuple(f"{protocol}_subtask_{f}" for f in _ANN_FIELDS)


# --------------------------------------------------------------------------------------------
# Annotation frame conventions.


def annotations_from_lerobot(names, starts, ends, num_frames: int, convention: str, where: str) -> list[Subtask]:
    if convention not in ANNOTATION_CONVENTIONS:
        raise LeRobotError(f"annotation_frames {convention!r}: expected one of {ANNOTATION_CONVENTIONS}")
    names, starts, ends = list(names), [int(s) for s in starts], [int(e) for e in ends]
    if not (len(names) == len(starts) == len(ends)):
        raise LeRobotError(f"{where}: {len(names)} subtask names but {len(starts)} start and {len(ends)} end frames")
    order = sorted(range(len(names)), key=lambda k: (starts[k], ends[k]))
    if convention == "lerobot":
        for a, b in zip(order, order[1:]):
            if ends[a] == starts[b] and starts[b] - 1 >= starts[a]:
                ends[a] = starts[b] - 1
        if order and ends[order[-1]] == num_frames:
            ends[order[-1]] = num_frames - 1
    for n, s, e in zip(names, starts, ends):
        if not (0 <= s <= e <= num_frames - 1):
            raise LeRobotError(
                f"{where}: subtask {n!r} spans frames [{s}, {e}], outside the episode's [0, {num_frames - 1}]"
            )
    return [Subtask(str(n), s, e) for n, s, e in zip(names, starts, ends)]


def annotations_to_lerobot(subtasks: Sequence[Subtask], convention: str) -> tuple[list[str], list[int], list[int]]:
    names = [s.name for s in subtasks]
    starts = [int(s.start) for s in subtasks]
    ends = [int(s.end) for s in subtasks]
    if convention == "lerobot":
        order = sorted(range(len(names)), key=lambda k: (starts[k], ends[k]))
        for a, b in zip(order, order[1:]):
            if ends[a] + 1 == starts[b]:
                ends[a] = starts[b]
    return names, starts, ends


# --------------------------------------------------------------------------------------------
# Reading a LeRobot v3.0 dataset.


def _read_json(path: pathlib.Path, what: str):
    if not path.is_file():
        raise LeRobotError(f"{path}: {what} is missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise LeRobotError(f"{path}: {what} is not valid JSON ({e})") from None


def _read_parquet(path: pathlib.Path, columns=None):
    import pyarrow.parquet as pq

    if not path.is_file():
        raise LeRobotError(f"{path}: file is missing")
    try:
        if columns is not None:
            names = set(pq.read_schema(path).names)
            columns = [c for c in columns if c in names]
        return pq.read_table(path, columns=columns)
    except LeRobotError:
        raise
    except Exception as e:  # pyarrow raises several types for corrupt files
        raise LeRobotError(f"{path}: cannot read parquet ({e})") from None


def _list_column(table, key: str, where: str, rows: int) -> np.ndarray:
    """A list<float> column as float32 [rows, D]."""
    import pyarrow as pa

    col = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        lengths = np.asarray(col.value_lengths()) if not pa.types.is_fixed_size_list(col.type) else None
        if lengths is not None and (lengths.size and (lengths != lengths[0]).any()):
            raise LeRobotError(f"{where}: column {key!r} has rows of different lengths {sorted(set(lengths.tolist()))}")
        flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32)
        return flat.reshape(rows, -1) if rows else flat.reshape(0, 0)
    values = np.asarray(col.to_numpy(zero_copy_only=False), np.float32)
    return values.reshape(rows, -1)


@dataclasses.dataclass
class LeRobotMeta:
    """The validated metadata of a LeRobot v3.0 dataset (no frames)."""

    root: pathlib.Path
    info: dict
    fps: float
    tasks: dict[int, str]
    episodes: list[dict]  # rows of meta/episodes, sorted by episode_index, plus "_file"
    video_keys: list[str]
    image_keys: list[str]
    camera_map: dict[str, str]  # LeRobot key -> our camera
    state_key: str
    action_key: str
    temporal_proportions: dict[str, dict[str, float]]

    def data_file(self, ep: Mapping) -> pathlib.Path:
        tpl = self.info.get("data_path") or DEFAULT_DATA_PATH
        return self.root / tpl.format(chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]))

    def video_file(self, ep: Mapping, key: str) -> pathlib.Path:
        tpl = self.info.get("video_path") or DEFAULT_VIDEO_PATH
        return self.root / tpl.format(
            video_key=key,
            chunk_index=int(ep[f"videos/{key}/chunk_index"]),
            file_index=int(ep[f"videos/{key}/file_index"]),
        )


def _default_camera_map(keys: Sequence[str]) -> dict[str, str]:
    out = {}
    for k in keys:
        leaf = k.split(".")[-1]
        if leaf in CAMERAS and leaf not in out.values():
            out[k] = leaf
    if REQUIRED_CAMERA not in out.values() and len(keys) == 1:
        out = {keys[0]: REQUIRED_CAMERA}
    return out


def _read_info(root: pathlib.Path) -> tuple[dict, float, dict]:
    """meta/info.json, checked: (info, fps, features)."""
    info_path = root / INFO_PATH
    info = _read_json(info_path, "the LeRobot dataset info")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise LeRobotError(f"{info_path}: codebase_version is {version!r}; only LeRobot v3.x datasets are supported "
                           "(convert v2.x datasets with LeRobot's v2.1 -> v3.0 converter first)")
    try:
        fps = float(info["fps"])
        features = dict(info["features"])
    except (KeyError, TypeError, ValueError):
        raise LeRobotError(f"{info_path}: needs 'fps' and 'features'") from None
    return info, fps, features


def _checked_camera_map(info_path: pathlib.Path, camera_map: Mapping[str, str] | None,
                        visual: Sequence[str]) -> dict[str, str]:
    """`camera_map` (default: from the key names) checked against the video/image features `visual`."""
    if camera_map is None:
        camera_map = _default_camera_map(visual)
    camera_map = dict(camera_map)
    for key, cam in camera_map.items():
        if key not in visual:
            raise LeRobotError(f"{info_path}: camera_map names {key!r}, which is not a video/image feature "
                               f"(features: {visual})")
        if cam not in CAMERAS:
            raise LeRobotError(f"camera_map maps {key!r} to {cam!r}; expected one of {CAMERAS}")
    if sorted(camera_map.values()) != sorted(set(camera_map.values())):
        raise LeRobotError(f"camera_map maps several keys to one camera: {camera_map}")
    if REQUIRED_CAMERA not in camera_map.values():
        raise LeRobotError(
            f"{info_path}: no image key maps to the required {REQUIRED_CAMERA!r} camera; pass camera_map, e.g. "
            f"{{{visual[0] if visual else 'observation.images.top'!r}: 'top'}} (image features: {visual})"
        )
    return camera_map


def _read_tasks(root: pathlib.Path) -> dict[int, str]:
    """meta/tasks.parquet: task_index -> task."""
    tasks_path = root / TASKS_PATH
    tasks_table = _read_parquet(tasks_path)
    names = tasks_table.column_names
    task_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
    if task_col is None or "task_index" not in names:
        raise LeRobotError(f"{tasks_path}: expected columns 'task' (or a pandas index) and 'task_index', got {names}")
    return {int(i): str(t) for i, t in zip(tasks_table.column("task_index").to_pylist(), tasks_table.column(task_col).to_pylist())}


def _read_episode_rows(root: pathlib.Path, info: Mapping, camera_map: Mapping[str, str],
                       video_keys: Sequence[str]) -> list[dict]:
    """The rows of meta/episodes with the columns an import reads, each with its "_file", sorted by
    episode_index; checked for required columns, duplicates and the info's total_episodes."""
    ep_files = sorted(glob.glob(os.fspath(root / EPISODES_GLOB)))
    if not ep_files:
        raise LeRobotError(f"{root}: no episode metadata files ({EPISODES_GLOB})")
    wanted = ["episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index",
              "data/chunk_index", "data/file_index",
              "sarm_episode_id", "sarm_tags", "sarm_mistake_start_frames", "sarm_mistake_end_frames",
              "subtask_names", "subtask_start_frames", "subtask_end_frames"]
    for p in PROTOCOLS:
        wanted += list(_cols(p))
    for k in camera_map:
        if k in video_keys:
            wanted += [f"videos/{k}/{f}" for f in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    episodes: list[dict] = []
    for f in ep_files:
        table = _read_parquet(pathlib.Path(f), wanted)
        for row in table.to_pylist():
            row["_file"] = f
            episodes.append(row)
    seen: dict[int, str] = {}
    for row in episodes:
        f = row["_file"]
        for col in ("episode_index", "length", "data/chunk_index", "data/file_index"):
            if row.get(col) is None:
                raise LeRobotError(f"{f}: episode row {row.get('episode_index')} lacks column {col!r}")
        ep = int(row["episode_index"])
        if ep in seen:
            raise LeRobotError(f"{f}: episode_index {ep} appears twice (also in {seen[ep]})")
        seen[ep] = f
        for k in camera_map:
            if k in video_keys and row.get(f"videos/{k}/from_timestamp") is None:
                raise LeRobotError(f"{f}: episode {ep} lacks the video columns of {k!r}")
    episodes.sort(key=lambda r: int(r["episode_index"]))
    total = info.get("total_episodes")
    if total is not None and int(total) != len(episodes):
        raise LeRobotError(f"{root / INFO_PATH}: total_episodes is {total} but {root / 'meta/episodes'} lists "
                           f"{len(episodes)} episodes")
    return episodes


def _read_temporal_proportions(root: pathlib.Path) -> dict[str, dict[str, float]]:
    """meta/temporal_proportions_{protocol}.json where present: protocol -> subtask -> proportion."""
    out = {}
    for p in PROTOCOLS:
        path = root / "meta" / f"temporal_proportions_{p}.json"
        if path.exists():
            props = _read_json(path, f"the {p} temporal proportions")
            if not isinstance(props, dict) or not all(isinstance(v, (int, float)) for v in props.values()):
                raise LeRobotError(f"{path}: expected an object mapping subtask name -> proportion")
            out[p] = {str(k): float(v) for k, v in props.items()}
    return out


def read_lerobot_meta(
    root,
    *,
    camera_map: Mapping[str, str] | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    annotation_frames: str = "lerobot",
) -> LeRobotMeta:
    """Reads and checks everything but frames: files present, indices consistent, annotations in range."""
    root = pathlib.Path(root).absolute()
    if not root.is_dir():
        raise LeRobotError(f"{root}: LeRobot dataset directory does not exist")
    info, fps, features = _read_info(root)
    video_keys = [k for k, f in features.items() if f.get("dtype") == "video"]
    image_keys = [k for k, f in features.items() if f.get("dtype") == "image"]
    camera_map = _checked_camera_map(root / INFO_PATH, camera_map, video_keys + image_keys)
    for key, what in ((state_key, "state_key"), (action_key, "action_key")):
        if key not in features:
            raise LeRobotError(f"{root / INFO_PATH}: {what} {key!r} is not a feature (features: {sorted(features)})")
    tasks = _read_tasks(root)
    episodes = _read_episode_rows(root, info, camera_map, video_keys)
    meta = LeRobotMeta(root, info, fps, tasks, episodes, video_keys, image_keys, camera_map, state_key,
                       action_key, {})
    # Annotations: shape and range errors surface now, before any video is decoded.
    for row in episodes:
        row["_annotations"] = _episode_annotations(row, annotation_frames)
        if len(row.get("sarm_mistake_start_frames") or []) != len(row.get("sarm_mistake_end_frames") or []):
            raise LeRobotError(f"{row['_file']}: episode {row['episode_index']}: mistake start/end lists differ in length")
        missing = [p for p in [meta.data_file(row)] + [meta.video_file(row, k) for k in camera_map if k in video_keys]
                   if not p.is_file()]
        if missing:
            raise LeRobotError(f"{row['_file']}: episode {row['episode_index']} refers to missing file {missing[0]}")
    meta.temporal_proportions.update(_read_temporal_proportions(root))
    return meta


def episode_id_of(row: Mapping) -> str:
    """Our episode id of a meta/episodes row: its `sarm_episode_id` (a dataset we exported) or
    `episode_<episode_index:06d>`."""
    return row.get("sarm_episode_id") or f"episode_{int(row['episode_index']):06d}"


def _episode_annotations(row: Mapping, convention: str) -> dict[str, list[Subtask]]:
    out = {}
    n = int(row["length"])
    for p in PROTOCOLS:
        cols = _cols(p)
        if p == "sparse" and row.get(cols[0]) is None and row.get("subtask_names") is not None:
            cols = tuple(f"subtask_{f}" for f in _ANN_FIELDS)  # LeRobot's legacy (= sparse) columns
        names = row.get(cols[0])
        if names is None or len(names) == 0:
            continue
        starts, ends = row.get(cols[1]), row.get(cols[2])
        where = f"{row['_file']}: episode {row['episode_index']}, columns {cols[0]}/{cols[1]}/{cols[2]}"
        if starts is None or ends is None:
            raise LeRobotError(f"{where}: subtask names are set but start/end frames are missing")
        out[p] = annotations_from_lerobot(names, starts, ends, n, convention, where)
    return out


def _data_rows(meta: LeRobotMeta, row: Mapping, table) -> dict[str, Any]:
    import pyarrow.compute as pc

    ep = int(row["episode_index"])
    path = meta.data_file(row)
    where = f"{path}: episode {ep}"
    for col in ("episode_index", "timestamp", meta.state_key, meta.action_key):
        if col not in table.column_names:
            raise LeRobotError(f"{path}: column {col!r} is missing")
    sub = table.filter(pc.equal(table.column("episode_index"), ep))
    n = int(row["length"])
    if sub.num_rows != n:
        raise LeRobotError(f"{where}: the data file holds {sub.num_rows} rows of this episode but "
                           f"{row['_file']} says its length is {n}")
    if "frame_index" in sub.column_names:
        frame_index = np.asarray(sub.column("frame_index").to_numpy(), np.int64)
        order = np.argsort(frame_index, kind="stable")
        if not np.array_equal(frame_index[order], np.arange(n)):
            raise LeRobotError(f"{where}: frame_index is not 0..{n - 1}")
        sub = sub.take(order)
    if "index" in sub.column_names and row.get("dataset_from_index") is not None:
        index = np.asarray(sub.column("index").to_numpy(), np.int64)
        lo, hi = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        if hi - lo != n or not np.array_equal(index, np.arange(lo, hi)):
            raise LeRobotError(f"{where}: global 'index' runs {index[:1].tolist()}..{index[-1:].tolist()} but "
                               f"{row['_file']} says dataset_from_index={lo}, dataset_to_index={hi}")
    out = {
        "timestamp": np.asarray(sub.column("timestamp").to_numpy(), np.float32),
        "joint_state": _list_column(sub, meta.state_key, where, n),
        "action": _list_column(sub, meta.action_key, where, n),
        "task_index": np.asarray(sub.column("task_index").to_numpy(), np.int64) if "task_index" in sub.column_names else None,
        "table": sub,
        # LeRobot's object/environment state (e.g. object poses), for low-dimensional policies.
        "extras": ({ENV_STATE_EXTRA: _list_column(sub, ENV_STATE_KEY, where, n)}
                   if ENV_STATE_KEY in sub.column_names else {}),
    }
    return out


def _resize(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or tuple(frames.shape[1:3]) == tuple(size):
        return frames
    from PIL import Image

    h, w = size
    return np.stack([np.asarray(Image.fromarray(f).resize((w, h), Image.BILINEAR)) for f in frames])


def _image_column(table, key: str, where: str) -> np.ndarray:
    import io

    from PIL import Image

    frames = []
    for i, cell in enumerate(table.column(key).to_pylist()):
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if not data:
            raise LeRobotError(f"{where}: image column {key!r} row {i} has no embedded bytes")
        with Image.open(io.BytesIO(data)) as im:
            frames.append(np.asarray(im.convert("RGB")))
    return np.stack(frames)


def iter_lerobot_episodes(
    meta: LeRobotMeta,
    *,
    resize: tuple[int, int] | None = None,
    tolerance_s: float | None = None,
    episodes: Sequence[int] | None = None,
    skip_ids: set[str] | frozenset = frozenset(),
) -> Iterator[Episode]:
    """Decodes the episodes (all, or those with the given episode_index) one at a time."""
    tol = 0.25 / meta.fps if tolerance_s is None else float(tolerance_s)
    rows = meta.episodes
    if episodes is not None:
        wanted = set(int(e) for e in episodes)
        unknown = wanted - {int(r["episode_index"]) for r in rows}
        if unknown:
            raise LeRobotError(f"{meta.root}: no episodes {sorted(unknown)}")
        rows = [r for r in rows if int(r["episode_index"]) in wanted]
    cached_path, cached_table = None, None
    columns = ["episode_index", "frame_index", "index", "timestamp", "task_index", meta.state_key, meta.action_key]
    columns += [k for k in meta.camera_map if k in meta.image_keys]
    if ENV_STATE_KEY in meta.info.get("features", {}):
        columns.append(ENV_STATE_KEY)
    for row in rows:
        ep = int(row["episode_index"])
        eid = episode_id_of(row)
        if eid in skip_ids:
            continue
        path = meta.data_file(row)
        if path != cached_path:  # episodes are sorted, so each data file is read once
            cached_path, cached_table = path, _read_parquet(path, columns)
        data = _data_rows(meta, row, cached_table)
        n = int(row["length"])
        images = {}
        for key, cam in meta.camera_map.items():
            what = f"episode {ep}, camera key {key!r}"
            if key in meta.video_keys:
                vpath = meta.video_file(row, key)
                start = float(row[f"videos/{key}/from_timestamp"])
                frames = video.decode_at(vpath, start + data["timestamp"].astype(np.float64), tol, what=what)
            else:
                frames = _image_column(data["table"], key, f"{path}: {what}")
            if len(frames) != n:
                raise LeRobotError(f"{path}: {what}: decoded {len(frames)} frames, expected {n}")
            images[cam] = _resize(frames, resize)
        task_names = row.get("tasks") or []
        if task_names:
            task = str(task_names[0])
        elif data["task_index"] is not None and int(data["task_index"][0]) in meta.tasks:
            task = meta.tasks[int(data["task_index"][0])]
        else:
            raise LeRobotError(f"{row['_file']}: episode {ep} has no task")
        if row.get("sarm_tags"):
            try:
                tags = json.loads(row["sarm_tags"])
            except json.JSONDecodeError:
                raise LeRobotError(f"{row['_file']}: episode {ep}: column 'sarm_tags' is not JSON") from None
        else:
            tags = {"source": f"lerobot:{meta.root.name}", "lerobot_episode_index": str(ep)}
            if len(task_names) > 1:
                tags["lerobot_tasks"] = json.dumps([str(t) for t in task_names])
        mistakes = list(zip(row.get("sarm_mistake_start_frames") or [], row.get("sarm_mistake_end_frames") or []))
        try:
            yield Episode(
                episode_id=eid,
                task=task,
                fps=meta.fps,
                images=images,
                joint_state=data["joint_state"],
                action=data["action"],
                timestamp=data["timestamp"],
                annotations=row["_annotations"],
                mistakes=mistakes,
                tags=tags,
                extras=data["extras"],
            )
        except EpisodeError as e:
            raise LeRobotError(f"{row['_file']}: episode {ep}: {e}") from None


def _protocols_for(meta: LeRobotMeta) -> dict[str, tuple[str, ...]]:
    metas = [{"annotations": {p: [list(s) for s in v] for p, v in r["_annotations"].items()}} for r in meta.episodes]
    inferred = rlds.infer_protocols(metas)
    out = {}
    for p in PROTOCOLS:
        if p in meta.temporal_proportions and meta.temporal_proportions[p]:
            out[p] = tuple(meta.temporal_proportions[p])
        elif p in inferred:
            out[p] = inferred[p]
    return out


def _safe_name(text: str) -> str:
    name = re.sub(r"[^a-z0-9_]+", "_", text.lower()).strip("_")
    return name if name and name[0].isalpha() else f"ds_{name}" if name else "lerobot"


def _source_fingerprint(root: pathlib.Path) -> str:
    """Hash of a LeRobot dataset as an import reads it: the contents of meta/ (episodes, tasks,
    annotations, info) and the size of every other file (parquet data, videos)."""
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        rel = p.relative_to(root).as_posix()
        h.update(f"{rel}\0{p.stat().st_size}\0".encode())
        if rel.startswith("meta/"):
            h.update(digests.file_digest(p).encode())
    return h.hexdigest()[:16]


def _previous_import(output: pathlib.Path, settings: Mapping) -> str | None:
    """What a finished dataset at `output` is to an import with `settings`: "done" (the same
    import, intact), "damaged" (the same import, a file differs from what was written: import it
    again), or None (nothing finished there).  A dataset of another source or other settings,
    or one that does not record them, raises: replacing it takes `overwrite=True`."""
    if not ((output / rlds.INDEX_FILE).is_file() and (output / "dataset_info.json").is_file()):
        return None
    problem = rlds.files_problem(output)
    try:
        saved = json.loads((output / rlds.SUMMARY_JSON).read_text())["extra"]["import"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        saved = None
    if saved is None:
        why = f" ({problem})" if problem else ""
        raise LeRobotError(f"{output} already holds a complete dataset that does not record how it was imported"
                           f"{why}; pass overwrite=True to import it again")
    if saved != settings:
        field = next(k for k in sorted(set(saved) | set(settings)) if saved.get(k) != settings.get(k))
        what = "the source's files changed since" if field == "source_files" else \
            f"field {field!r} was {saved.get(field)!r}, now {settings.get(field)!r}"
        raise LeRobotError(f"{output} already holds a complete dataset imported differently ({what}); pass"
                           " overwrite=True to replace it, or choose another output")
    if problem:
        digests.report(f"{problem}; importing {settings['source']} again")
        return "damaged"
    return "done"


def import_lerobot(
    source,
    output,
    *,
    name: str | None = None,
    camera_map: Mapping[str, str] | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    annotation_frames: str = "lerobot",
    resize: tuple[int, int] | None = None,
    tolerance_s: float | None = None,
    episodes: Sequence[int] | None = None,
    image_format: str = "raw",
    holdout_fraction: float = 0.1,
    split_seed: int = 0,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> pathlib.Path:
    """Imports a LeRobot v3.0 dataset directory into an RLDS dataset at `output`.

    All metadata is checked before any video is decoded; any error (also one found while
    decoding) leaves nothing at `output`, and with `resume=False` no staging files either.
    With `resume=True` a rerun continues after the episodes already imported.  A rerun of a
    finished import (same source files and arguments; summary.json records them) is a no-op that
    says so; if a file of that dataset differs from what was written, it is imported again.
    """
    # Every argument that shapes the dataset (all but where it goes and how the run behaves),
    # taken from locals() so that an argument added later is recorded too.
    arguments = dict(locals())
    settings = {k: v for k, v in arguments.items() if k not in ("output", "resume", "overwrite", "progress")}
    meta = read_lerobot_meta(source, camera_map=camera_map, state_key=state_key, action_key=action_key,
                             annotation_frames=annotation_frames)
    settings.update(source=os.path.abspath(meta.root), source_files=_source_fingerprint(pathlib.Path(meta.root)),
                    episodes=None if episodes is None else sorted({int(e) for e in episodes}))
    settings = json.loads(json.dumps(settings, sort_keys=True, default=repr))
    output = pathlib.Path(output).absolute()
    # Checked and written under one lock: a second import of the same output waits for the
    # first, then finds it done.
    with store_lock.exclusive(output, "the dataset"):
        return _import(meta, output, settings, name=name, protocols=_protocols_for(meta), resize=resize,
                       tolerance_s=tolerance_s, episodes=episodes, image_format=image_format,
                       holdout_fraction=holdout_fraction, split_seed=split_seed, resume=resume,
                       overwrite=overwrite, progress=progress, annotation_frames=annotation_frames)


def _import(meta: LeRobotMeta, output: pathlib.Path, settings: dict, *, name, protocols, resize, tolerance_s,
            episodes, image_format, holdout_fraction, split_seed, resume, overwrite, progress,
            annotation_frames) -> pathlib.Path:
    """`import_lerobot` under the output's build lock."""
    previous = None if overwrite else _previous_import(output, settings)
    if previous == "done":
        print(f"{output}: already holds this import of {settings['source']} (same source files and"
              " settings); nothing to do")
        return output
    extra = {
        "source": {"format": f"lerobot {meta.info.get('codebase_version')}", "path": os.fspath(meta.root),
                   "camera_map": meta.camera_map, "annotation_frames": annotation_frames},
        "source_temporal_proportions": meta.temporal_proportions,
        "import": settings,
    }
    with rlds.DatasetWriter(
        output,
        name=name or _safe_name(meta.root.name),
        protocols=protocols,
        holdout_fraction=holdout_fraction,
        split_seed=split_seed,
        resume=resume,
        overwrite=overwrite or previous == "damaged",
        image_format=image_format,
        summary_extra=extra,
    ) as writer:
        selected = None if episodes is None else {int(e) for e in episodes}
        todo = [r for r in meta.episodes if selected is None or int(r["episode_index"]) in selected]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=f"import {meta.root.name}", unit="episode", initial=len(writer))
        for ep in iter_lerobot_episodes(meta, resize=resize, tolerance_s=tolerance_s, episodes=episodes,
                                        skip_ids=set(writer.episode_ids)):
            writer.add(ep)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    return writer.directory


# --------------------------------------------------------------------------------------------
# Writing a LeRobot v3.0 dataset.


def _write_parquet(path: pathlib.Path, columns: Mapping[str, Any], schema=None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table(dict(columns), schema=schema)
    pq.write_table(table, path, compression="snappy")


def _tasks_table(tasks: Sequence[str]):
    """meta/tasks.parquet as pandas would write a DataFrame indexed by 'task' (LeRobot's layout)."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": list(range(len(tasks))), "task": list(tasks)}, schema=schema)


class _Stats:
    """Running min/max/mean/std per feature dimension (Chan's parallel update)."""

    def __init__(self):
        self.n, self.mean, self.m2, self.min, self.max = 0, None, None, None, None

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        n, mean, m2 = len(x), x.mean(0), ((x - x.mean(0)) ** 2).sum(0)
        if self.n == 0:
            self.n, self.mean, self.m2, self.min, self.max = n, mean, m2, x.min(0), x.max(0)
            return
        tot = self.n + n
        delta = mean - self.mean
        self.mean = self.mean + delta * n / tot
        self.m2 = self.m2 + m2 + delta**2 * self.n * n / tot
        self.n = tot
        self.min, self.max = np.minimum(self.min, x.min(0)), np.maximum(self.max, x.max(0))

    def to_json(self, shape=None) -> dict:
        f = (lambda a: np.asarray(a).reshape(shape).tolist()) if shape else (lambda a: np.asarray(a).tolist())
        return {"min": f(self.min), "max": f(self.max), "mean": f(self.mean),
                "std": f(np.sqrt(self.m2 / max(self.n, 1))), "count": [int(self.n)]}


def _pixel_sample(frames: np.ndarray) -> np.ndarray:
    """About 100 frames at about 64x64 of an episode, as [pixels, 3], for image statistics."""
    t, h, w, _ = frames.shape
    return frames[:: max(1, t // 100), :: max(1, h // 64), :: max(1, w // 64)].reshape(-1, 3)


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    file += 1
    return (chunk + 1, 0) if file >= chunks_size else (chunk, file)


class _DataFiles:
    """The data parquet files: episodes' frames are buffered and written out once the current
    file reaches its size limit (LeRobot's rule), in chunks of `chunks_size` files."""

    def __init__(self, tmp: pathlib.Path, chunks_size: int, size_in_mb: float):
        self.tmp, self.chunks_size, self.limit = tmp, chunks_size, size_in_mb * 2**20
        self.loc, self.buf, self.bytes = (0, 0), [], 0

    def add(self, episode_index: int, ep: Episode, timestamp: np.ndarray, first: int, task_index: int) -> tuple[int, int]:
        """Buffers an episode's frames, numbered from the global index `first`; returns the
        (chunk, file) they go to."""
        if self.bytes and self.bytes >= self.limit:
            self.flush()
            self.loc = _next_file(*self.loc, self.chunks_size)
        n = ep.num_frames
        self.buf.append({
            "observation.state": ep.joint_state,
            "action": ep.action,
            "timestamp": timestamp.astype(np.float32),
            "frame_index": np.arange(n),
            "episode_index": np.full(n, episode_index),
            "index": np.arange(first, first + n),
            "task_index": np.full(n, task_index),
        })
        self.bytes += n * 4 * (ep.joint_state.shape[1] + ep.action.shape[1] + 10)
        return self.loc

    def flush(self) -> None:
        import pyarrow as pa

        if not self.buf:
            return
        cols = {k: np.concatenate([b[k] for b in self.buf]) for k in self.buf[0]}
        s, a = cols.pop("observation.state"), cols.pop("action")
        path = self.tmp / DEFAULT_DATA_PATH.format(chunk_index=self.loc[0], file_index=self.loc[1])
        _write_parquet(path, {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(s.reshape(-1), pa.float32()), s.shape[1]),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), pa.float32()), a.shape[1]),
            "timestamp": pa.array(cols["timestamp"], pa.float32()),
            "frame_index": pa.array(cols["frame_index"], pa.int64()),
            "episode_index": pa.array(cols["episode_index"], pa.int64()),
            "index": pa.array(cols["index"], pa.int64()),
            "task_index": pa.array(cols["task_index"], pa.int64()),
        })
        self.buf, self.bytes = [], 0


class _VideoFiles:
    """Per camera, the mp4 files its episodes are appended to; a new file starts once the current
    one reaches its size limit (LeRobot's rule), in chunks of `chunks_size` files."""

    def __init__(self, tmp: pathlib.Path, keys: Mapping[str, str], image_shapes: Mapping[str, tuple[int, int]],
                 fps: float, *, codec: str, pix_fmt: str, crf: int | None, chunks_size: int, size_in_mb: float):
        self.tmp, self.keys, self.image_shapes, self.fps = tmp, keys, image_shapes, fps
        self.codec, self.pix_fmt, self.crf = codec, pix_fmt, crf
        self.chunks_size, self.limit = chunks_size, size_in_mb * 2**20
        self.loc = {c: (0, 0) for c in keys}
        self.frames = {c: 0 for c in keys}
        self.writers: dict[str, video.VideoWriter] = {}

    def add(self, cam: str, frames: np.ndarray) -> dict[str, Any]:
        """Appends an episode's frames of `cam`; returns its `videos/<key>/*` episode columns."""
        key = self.keys[cam]
        w = self.writers.get(cam)
        if w is not None and os.path.exists(w.path) and os.path.getsize(w.path) >= self.limit:
            w.close()
            del self.writers[cam]
            self.loc[cam] = _next_file(*self.loc[cam], self.chunks_size)
            self.frames[cam] = 0
        if cam not in self.writers:
            vpath = self.tmp / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=self.loc[cam][0],
                                                         file_index=self.loc[cam][1])
            vpath.parent.mkdir(parents=True, exist_ok=True)
            h, w_ = self.image_shapes[cam]
            self.writers[cam] = video.VideoWriter(vpath, self.fps, w_, h, codec=self.codec, pix_fmt=self.pix_fmt,
                                                  crf=self.crf)
        start, n = self.frames[cam], len(frames)
        self.writers[cam].write(frames)
        self.frames[cam] += n
        return {f"videos/{key}/chunk_index": self.loc[cam][0], f"videos/{key}/file_index": self.loc[cam][1],
                f"videos/{key}/from_timestamp": start / self.fps, f"videos/{key}/to_timestamp": (start + n) / self.fps}

    def close(self) -> None:
        for w in self.writers.values():
            w.close()


def _constant_fps_timestamps(ds: rlds.EpisodeDataset, ep: Episode, fps: float) -> np.ndarray:
    """The episode's timestamps at exactly `fps`, which LeRobot v3 requires its own to be close to."""
    expected = np.arange(ep.num_frames) / fps
    if np.max(np.abs(ep.timestamp - ep.timestamp[0] - expected)) > 0.25 / fps:
        raise LeRobotError(f"{ds.path}: episode {ep.episode_id!r}: timestamps are not at a constant "
                           f"{fps} fps, which LeRobot v3 requires")
    return expected


def _episode_columns(ep: Episode, protocols: Mapping, annotation_frames: str, fps: float) -> dict[str, Any]:
    """An episode's meta/episodes columns of its subtask annotations and of what we add (ids,
    tags, mistakes)."""
    row: dict[str, Any] = {}
    for p in protocols:
        subs = ep.annotations.get(p)
        cols = _cols(p)
        if subs is None:
            row[cols[0]] = row[cols[1]] = row[cols[2]] = None
            row[f"{p}_subtask_start_times"] = row[f"{p}_subtask_end_times"] = None
            continue
        names, starts, ends = annotations_to_lerobot(subs, annotation_frames)
        row[cols[0]], row[cols[1]], row[cols[2]] = names, starts, ends
        row[f"{p}_subtask_start_times"] = [s / fps for s in starts]
        row[f"{p}_subtask_end_times"] = [e / fps for e in ends]
    row["sarm_episode_id"] = ep.episode_id
    row["sarm_tags"] = json.dumps(ep.tags, sort_keys=True)
    row["sarm_mistake_start_frames"] = [int(a) for a, b in ep.mistakes]
    row["sarm_mistake_end_frames"] = [int(b) for a, b in ep.mistakes]
    row["meta/episodes/chunk_index"] = 0
    row["meta/episodes/file_index"] = 0
    return row


def _write_episodes(ds: rlds.EpisodeDataset, tmp: pathlib.Path, keys: Mapping[str, str], fps: float, *,
                    annotation_frames: str, chunks_size: int, data_files_size_in_mb: float,
                    video_files_size_in_mb: float, progress: bool, **video_options):
    """Writes every episode's frames to the data and video files under `tmp`; returns the
    meta/episodes rows, the tasks (task -> index), the feature statistics and the frame count."""
    schema = ds.schema
    tasks: dict[str, int] = {}
    ep_rows: list[dict] = []
    stats = {"observation.state": _Stats(), "action": _Stats(), **{keys[c]: _Stats() for c in schema.cameras}}
    data = _DataFiles(tmp, chunks_size, data_files_size_in_mb)
    videos = _VideoFiles(tmp, keys, schema.image_shapes, fps, chunks_size=chunks_size,
                         size_in_mb=video_files_size_in_mb, **video_options)
    global_index = 0
    it = range(len(ds))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"export {ds.path.name}", unit="episode")
    for i in it:
        ep = ds.episode(i)
        n = ep.num_frames
        expected = _constant_fps_timestamps(ds, ep, fps)
        task_index = tasks.setdefault(ep.task, len(tasks))
        chunk, file = data.add(i, ep, expected, global_index, task_index)
        row: dict[str, Any] = {
            "episode_index": i, "tasks": [ep.task], "length": n, "data/chunk_index": chunk, "data/file_index": file,
            "dataset_from_index": global_index, "dataset_to_index": global_index + n,
        }
        global_index += n
        for cam in schema.cameras:
            row.update(videos.add(cam, ep.images[cam]))
            # Per-channel image statistics in [0, 1], LeRobot's (3, 1, 1) layout.
            stats[keys[cam]].update(_pixel_sample(ep.images[cam]) / 255.0)
        stats["observation.state"].update(ep.joint_state)
        stats["action"].update(ep.action)
        row.update(_episode_columns(ep, ds.protocols, annotation_frames, fps))
        ep_rows.append(row)
    data.flush()
    videos.close()
    return ep_rows, tasks, stats, global_index


def _episodes_schema(keys: Mapping[str, str], cameras: Sequence[str], protocols: Mapping):
    """The pyarrow schema of meta/episodes."""
    import pyarrow as pa

    ep_schema = [
        ("episode_index", pa.int64()), ("tasks", pa.list_(pa.string())), ("length", pa.int64()),
        ("data/chunk_index", pa.int64()), ("data/file_index", pa.int64()),
        ("dataset_from_index", pa.int64()), ("dataset_to_index", pa.int64()),
    ]
    for cam in cameras:
        k = keys[cam]
        ep_schema += [(f"videos/{k}/chunk_index", pa.int64()), (f"videos/{k}/file_index", pa.int64()),
                      (f"videos/{k}/from_timestamp", pa.float64()), (f"videos/{k}/to_timestamp", pa.float64())]
    for p in protocols:
        names_c, start_c, end_c = _cols(p)
        ep_schema += [(names_c, pa.list_(pa.string())), (start_c, pa.list_(pa.int64())), (end_c, pa.list_(pa.int64())),
                      (f"{p}_subtask_start_times", pa.list_(pa.float64())),
                      (f"{p}_subtask_end_times", pa.list_(pa.float64()))]
    ep_schema += [("sarm_episode_id", pa.string()), ("sarm_tags", pa.string()),
                  ("sarm_mistake_start_frames", pa.list_(pa.int64())), ("sarm_mistake_end_frames", pa.list_(pa.int64())),
                  ("meta/episodes/chunk_index", pa.int64()), ("meta/episodes/file_index", pa.int64())]
    return pa.schema(ep_schema)


def _features(tmp: pathlib.Path, schema, keys: Mapping[str, str], fps: float, pix_fmt: str) -> dict[str, Any]:
    """info.json's features; a video's codec is read from its first file under `tmp`."""
    features: dict[str, Any] = {}
    for cam in schema.cameras:
        h, w_ = schema.image_shapes[cam]
        features[keys[cam]] = {
            "dtype": "video", "shape": [h, w_, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w_, "video.codec": video.probe(
                tmp / DEFAULT_VIDEO_PATH.format(video_key=keys[cam], chunk_index=0, file_index=0))["codec"],
                "video.pix_fmt": pix_fmt, "video.is_depth_map": False, "video.fps": fps, "video.channels": 3,
                "has_audio": False},
        }
    features["observation.state"] = {"dtype": "float32", "shape": [schema.joint_state_dim], "names": None}
    features["action"] = {"dtype": "float32", "shape": [schema.action_dim], "names": None}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                  ("index", "int64"), ("task_index", "int64")):
        features[k] = {"dtype": dt, "shape": [1], "names": None}
    return features


def _write_meta(tmp: pathlib.Path, ds: rlds.EpisodeDataset, keys: Mapping[str, str], fps: float, ep_rows: list[dict],
                tasks: Mapping[str, int], stats: Mapping[str, _Stats], total_frames: int, *, robot_type: str | None,
                chunks_size: int, data_files_size_in_mb: float, video_files_size_in_mb: float, pix_fmt: str) -> None:
    """Writes meta/: episodes, tasks, info.json, stats.json and the temporal proportions."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    ep_schema = _episodes_schema(keys, ds.schema.cameras, ds.protocols)
    pq.write_table(pa.Table.from_pylist(ep_rows, schema=ep_schema), path, compression="snappy")
    pq.write_table(_tasks_table(sorted(tasks, key=tasks.get)), tmp / TASKS_PATH)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(ep_rows),
        "total_frames": total_frames,
        "total_tasks": len(tasks),
        "chunks_size": chunks_size,
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": video_files_size_in_mb,
        "fps": int(fps) if float(fps).is_integer() else fps,
        "splits": {"train": f"0:{len(ep_rows)}"},
        "data_path": DEFAULT_DATA_PATH,
        "video_path": DEFAULT_VIDEO_PATH,
        "features": _features(tmp, ds.schema, keys, fps, pix_fmt),
    }
    (tmp / INFO_PATH).write_text(json.dumps(info, indent=4))
    stats_json = {k: s.to_json((3, 1, 1) if k in keys.values() else None) for k, s in stats.items()}
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats_json, indent=1))
    for p in ds.protocols:
        props = ds.summary["protocols"].get(p, {}).get("temporal_proportions")
        if props:
            (tmp / "meta" / f"temporal_proportions_{p}.json").write_text(json.dumps(props, indent=2))


def export_lerobot(
    dataset,
    output,
    *,
    camera_map: Mapping[str, str] | None = None,
    codec: str = "libx264",
    pix_fmt: str = "yuv420p",
    crf: int | None = None,
    annotation_frames: str = "lerobot",
    robot_type: str | None = None,
    chunks_size: int = 1000,
    data_files_size_in_mb: float = 100,
    video_files_size_in_mb: float = 200,
    overwrite: bool = False,
    progress: bool = True,
) -> pathlib.Path:
    """Writes an RLDS dataset of ours (path or `EpisodeDataset`) as a LeRobot v3.0 dataset.

    `camera_map` maps our camera to a LeRobot key (default `observation.images.<camera>`).
    Episodes keep their order; subtask annotations go to the `{protocol}_subtask_*` columns and
    `meta/temporal_proportions_{protocol}.json` (Eq. 1 over the kept episodes).
    """
    ds = dataset if isinstance(dataset, rlds.EpisodeDataset) else rlds.EpisodeDataset.open(dataset, quiet=True)
    if annotation_frames not in ANNOTATION_CONVENTIONS:
        raise LeRobotError(f"annotation_frames {annotation_frames!r}: expected one of {ANNOTATION_CONVENTIONS}")
    output = pathlib.Path(output).absolute()
    if output.exists() and not overwrite:
        raise LeRobotError(f"{output} already exists; pass overwrite=True to replace it")
    keys = {cam: (camera_map or {}).get(cam, f"observation.images.{cam}") for cam in ds.schema.cameras}
    fps_values = {ds.metadata(i)["fps"] for i in range(len(ds))}
    if len(fps_values) != 1:
        raise LeRobotError(f"{ds.path}: LeRobot datasets have one fps, this one has {sorted(fps_values)}")
    fps = fps_values.pop()
    sizes = dict(chunks_size=chunks_size, data_files_size_in_mb=data_files_size_in_mb,
                 video_files_size_in_mb=video_files_size_in_mb)
    tmp = output.parent / f".{output.name}.incomplete"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        ep_rows, tasks, stats, total_frames = _write_episodes(
            ds, tmp, keys, fps, annotation_frames=annotation_frames, progress=progress, codec=codec,
            pix_fmt=pix_fmt, crf=crf, **sizes)
        _write_meta(tmp, ds, keys, fps, ep_rows, tasks, stats, total_frames, robot_type=robot_type, pix_fmt=pix_fmt,
                    **sizes)
        old = output.parent / f".{output.name}.old"
        if output.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(output, old)
        os.replace(tmp, output)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return output


# --------------------------------------------------------------------------------------------
# Job (configs/import_lerobot.py).


def parse_camera_map(text: str) -> dict[str, str] | None:
    """'observation.images.top=top,observation.images.wrist=left_wrist' -> dict ('' -> None: automatic)."""
    if not text.strip():
        return None
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, eq, cam = part.partition("=")
        if not eq or not key.strip() or not cam.strip():
            raise LeRobotError(f"camera map entry {part!r}: expected '<lerobot key>=<camera>'")
        out[key.strip()] = cam.strip()
    return out


def _parse_size(text: str) -> tuple[int, int] | None:
    if not text.strip():
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise LeRobotError(f"resize {text!r}: expected 'HxW', e.g. '224x224'")
    return int(m.group(1)), int(m.group(2))


def import_lerobot_job(config, workdir: str) -> dict[str, float]:
    """Imports `config.source` (a LeRobot v3.0 directory) into `config.output` (default <workdir>/rlds).

    Returns the dataset's episode/frame counts, split sizes and per-protocol kept counts.
    """
    from sarm_jax.configlib import MissingDataError

    if not config.source or not os.path.isdir(config.source):
        raise MissingDataError(
            f"configs/import_lerobot.py needs a LeRobot v3.0 dataset directory: config.source="
            f"{config.source!r} does not exist (pass --config.source=/path/to/lerobot_dataset)"
        )
    output = config.output or os.path.join(workdir, "rlds")
    camera_map = parse_camera_map(config.cameras)
    episodes = None
    if config.max_episodes > 0:
        meta = read_lerobot_meta(config.source, camera_map=camera_map, state_key=config.state_key,
                                 action_key=config.action_key, annotation_frames=config.annotation_frames)
        episodes = [int(r["episode_index"]) for r in meta.episodes[: config.max_episodes]]
    path = import_lerobot(
        config.source,
        output,
        name=config.name or None,
        camera_map=camera_map,
        state_key=config.state_key,
        action_key=config.action_key,
        annotation_frames=config.annotation_frames,
        resize=_parse_size(config.resize),
        tolerance_s=config.tolerance_s if config.tolerance_s > 0 else None,
        episodes=episodes,
        image_format=config.image_format,
        holdout_fraction=config.holdout_fraction,
        split_seed=config.split_seed,
        resume=config.resume,
        overwrite=config.overwrite,
        progress=config.progress,
    )
    ds = rlds.EpisodeDataset.open(path)
    s = ds.summary
    metrics = {
        "episodes": float(s["episodes"]),
        "frames": float(s["frames"]),
        "train_episodes": float(s["splits"]["train"]["episodes"]),
        "holdout_episodes": float(s["splits"]["holdout"]["episodes"]),
    }
    for p, e in s["protocols"].items():
        metrics[f"{p}_kept"] = float(e["kept"])
        metrics[f"{p}_annotated"] = float(e["annotated"])
    return metrics
