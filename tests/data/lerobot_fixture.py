"""Builds small LeRobot v3.0 datasets on disk for the tests, with pyarrow and PyAV only.

Deliberately independent of `sarm_jax.data.lerobot` (which also writes this format), so the
importer is tested against the layout as LeRobot documents it, not against our own exporter:
episodes share parquet and mp4 files (`episodes_per_file`), videos are H.264 (libx264, present
in PyAV's bundled FFmpeg) or AV1 (libsvtav1), and subtask annotations use LeRobot's SARM
columns with shared boundaries (end of one subtask == start of the next).
"""

from __future__ import annotations

import dataclasses
import fractions
import json
import pathlib

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

SPARSE = ("reach", "grasp", "lift")
DENSE = ("approach", "close", "raise", "hold")


@dataclasses.dataclass
class FixtureEpisode:
    index: int
    length: int
    task: str
    frames: dict[str, np.ndarray]  # LeRobot key -> uint8 [T, H, W, 3] as encoded
    state: np.ndarray
    action: np.ndarray
    columns: dict  # the annotation columns as written (LeRobot convention)


def make_frames(length: int, episode: int, camera: int, size: tuple[int, int]) -> np.ndarray:
    """Smooth frames whose brightness steps by 9 levels per frame: far above H.264 error, so a
    frame decoded at the wrong index is obvious."""
    h, w = size
    yy, xx = np.mgrid[:h, :w]
    base = (xx * 40 // w + yy * 30 // h)[None, :, :, None]
    t = np.arange(length)[:, None, None, None]
    level = (t * 9 + episode * 23 + camera * 50) % 160
    color = np.array([0, 25, 50])
    return (base + level + color).clip(0, 255).astype(np.uint8)


def _png(frame: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="png")
    return buf.getvalue()


def _annotation_columns(length: int, index: int, protocol: str) -> dict:
    """Shared-boundary SARM columns; the last subtask ends on the last frame (T - 1)."""
    names = SPARSE if protocol == "sparse" else DENSE
    k = len(names)
    cuts = [0] + [round(length * (j + 1) / (k + 0.5 + 0.3 * (index % 3))) for j in range(k - 1)] + [length - 1]
    starts = cuts[:-1]
    ends = cuts[1:]
    return {
        f"{protocol}_subtask_names": list(names),
        f"{protocol}_subtask_start_frames": [int(s) for s in starts],
        f"{protocol}_subtask_end_frames": [int(e) for e in ends],
    }


def build(
    root,
    *,
    lengths=(12, 9, 15, 10),
    fps: int = 10,
    size=(32, 32),
    video_keys=("observation.images.top", "observation.images.left_wrist"),
    codec: str = "libx264",
    episodes_per_file: int = 2,
    state_dim: int = 4,
    action_dim: int = 3,
    dense_episodes=(1, 3),
    proportions: bool = True,
    truncate_video: dict | None = None,
    image_keys=(),
    seed: int = 0,
    annotated: bool = True,
) -> list[FixtureEpisode]:
    """Writes the dataset under `root`; returns what was written, per episode.

    Every episode gets sparse annotations, those in `dense_episodes` also dense ones; with
    `annotated=False` none does (no SARM columns, no temporal proportions).
    `truncate_video={episode: k}` drops the last k frames of that episode from every video
    (the parquet keeps them), for the "video shorter than its parquet" error.  `image_keys` are
    stored as LeRobot `image` features: PNG bytes in the data parquet.
    """
    root = pathlib.Path(root)
    rng = np.random.default_rng(seed)
    tasks = ["fold the towel", "stack the cubes"]
    truncate_video = truncate_video or {}
    episodes = []
    for i, n in enumerate(lengths):
        columns = _annotation_columns(n, i, "sparse") if annotated else {}
        if i in dense_episodes and annotated:
            columns.update(_annotation_columns(n, i, "dense"))
        episodes.append(
            FixtureEpisode(
                index=i,
                length=n,
                task=tasks[i % 2],
                frames={k: make_frames(n, i, c, size) for c, k in enumerate(tuple(video_keys) + tuple(image_keys))},
                state=rng.normal(size=(n, state_dim)).astype(np.float32),
                action=rng.normal(size=(n, action_dim)).astype(np.float32),
                columns=columns,
            )
        )
    groups = [episodes[i : i + episodes_per_file] for i in range(0, len(episodes), episodes_per_file)]
    ep_rows = []
    global_index = 0
    for file_index, group in enumerate(groups):
        data = {"observation.state": [], "action": [], "timestamp": [], "frame_index": [], "episode_index": [],
                "index": [], "task_index": [], **{k: [] for k in image_keys}}
        for ep in group:
            n = ep.length
            data["observation.state"] += list(ep.state)
            data["action"] += list(ep.action)
            data["timestamp"] += list((np.arange(n) / fps).astype(np.float32))
            data["frame_index"] += list(range(n))
            data["episode_index"] += [ep.index] * n
            data["index"] += list(range(global_index, global_index + n))
            data["task_index"] += [tasks.index(ep.task)] * n
            for k in image_keys:
                data[k] += [{"bytes": _png(f), "path": None} for f in ep.frames[k]]
            ep_rows.append({
                "episode_index": ep.index, "tasks": [ep.task], "length": n,
                "data/chunk_index": 0, "data/file_index": file_index,
                "dataset_from_index": global_index, "dataset_to_index": global_index + n,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                **ep.columns,
            })
            global_index += n
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.table({
            "observation.state": pa.array([list(map(float, r)) for r in data["observation.state"]],
                                          pa.list_(pa.float32(), state_dim)),
            "action": pa.array([list(map(float, r)) for r in data["action"]], pa.list_(pa.float32(), action_dim)),
            "timestamp": pa.array(data["timestamp"], pa.float32()),
            "frame_index": pa.array(data["frame_index"], pa.int64()),
            "episode_index": pa.array(data["episode_index"], pa.int64()),
            "index": pa.array(data["index"], pa.int64()),
            "task_index": pa.array(data["task_index"], pa.int64()),
            **{k: pa.array(data[k], pa.struct([("bytes", pa.binary()), ("path", pa.string())])) for k in image_keys},
        })
        pq.write_table(table, path)
        for key in video_keys:
            vpath = root / f"videos/{key}/chunk-000/file-{file_index:03d}.mp4"
            vpath.parent.mkdir(parents=True, exist_ok=True)
            with av.open(str(vpath), "w") as container:
                stream = container.add_stream(codec, rate=fractions.Fraction(fps))
                stream.width, stream.height = size[1], size[0]
                stream.pix_fmt = "yuv420p"
                stream.time_base = fractions.Fraction(1, fps)
                pts = 0
                for ep in group:
                    row = next(r for r in ep_rows if r["episode_index"] == ep.index)
                    row[f"videos/{key}/chunk_index"] = 0
                    row[f"videos/{key}/file_index"] = file_index
                    row[f"videos/{key}/from_timestamp"] = pts / fps
                    keep = ep.length - truncate_video.get(ep.index, 0)
                    for frame in ep.frames[key][:keep]:
                        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
                        vf.pts = pts
                        pts += 1
                        for packet in stream.encode(vf):
                            container.mux(packet)
                    row[f"videos/{key}/to_timestamp"] = pts / fps
                for packet in stream.encode():
                    container.mux(packet)
    cols = sorted({k for r in ep_rows for k in r})
    ep_table = pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in ep_rows])
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(ep_table, path)
    pq.write_table(pa.table({"task_index": pa.array([0, 1], pa.int64()), "task": tasks}), root / "meta/tasks.parquet")
    features = {
        key: {"dtype": "video", "shape": [size[0], size[1], 3], "names": ["height", "width", "channels"],
              "info": {"video.codec": "h264" if codec == "libx264" else "av1", "video.fps": fps}}
        for key in video_keys
    }
    features.update({k: {"dtype": "image", "shape": [size[0], size[1], 3], "names": ["height", "width", "channels"]}
                     for k in image_keys})
    features.update({
        "observation.state": {"dtype": "float32", "shape": [state_dim], "names": None},
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    })
    info = {
        "codebase_version": "v3.0", "robot_type": "test_arm", "total_episodes": len(episodes),
        "total_frames": global_index, "total_tasks": len(tasks), "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    if proportions and annotated:
        # Key order is the protocol order (LeRobot's SARM reads the subtask list from it).
        (root / "meta/temporal_proportions_sparse.json").write_text(json.dumps({"reach": 0.3, "grasp": 0.3, "lift": 0.4}))
        (root / "meta/temporal_proportions_dense.json").write_text(
            json.dumps({"approach": 0.25, "close": 0.25, "raise": 0.25, "hold": 0.25}))
    return episodes


def to_inclusive(columns: dict, protocol: str, length: int) -> list[tuple[str, int, int]]:
    """The fixture's shared-boundary columns in our inclusive convention."""
    names = columns[f"{protocol}_subtask_names"]
    starts = columns[f"{protocol}_subtask_start_frames"]
    ends = list(columns[f"{protocol}_subtask_end_frames"])
    for k in range(len(names) - 1):
        if ends[k] == starts[k + 1]:
            ends[k] = starts[k + 1] - 1
    if ends[-1] == length:
        ends[-1] = length - 1
    return list(zip(names, starts, ends))


def rewrite_parquet(path, **changes) -> None:
    """Replaces columns of a parquet file (a list per column) to break a fixture on purpose."""
    path = pathlib.Path(path)
    table = pq.read_table(path)
    for name, values in changes.items():
        idx = table.column_names.index(name)
        table = table.set_column(idx, name, pa.array(values, table.schema.field(name).type))
    pq.write_table(table, path)
