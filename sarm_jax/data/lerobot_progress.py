"""Our whole-dataset progress labels in LeRobot's two RA-BC formats: the older progress file
`sarm_progress.parquet`, and the named scores `scores/<name>.parquet` of `lerobot-score`.

LeRobot's RA-BC (`lerobot/policies/sarm/rabc.py`, now `lerobot/rewards/sarm/rabc.py`,
`RABCWeights`) reads a parquet file, by default `<dataset root>/sarm_progress.parquet`, written
by its `compute_rabc_weights.py` with one row per frame, sorted by `index`:

    index          int64    the frame's global index in the LeRobot dataset (its `index` column)
    episode_index  int64
    frame_index    int64    the frame within its episode
    progress_sparse float32 (when the sparse head was labelled)
    progress_dense  float32 (when the dense head was labelled)

and schema metadata `reward_model_path` (utf-8).  It looks frames up by `index`, takes the
column `progress_<head_mode>`, and gives a frame whose progress is NaN a fallback weight of 1.
`write_sarm_progress` writes that file from a label file of ours (`<dataset>/progress/<name>.npz`,
`sarm_jax.data.progress`) over a dataset imported from that LeRobot dataset
(`sarm_jax.data.lerobot.import_lerobot`), matching episodes by id (`lerobot.episode_id_of`).
Every LeRobot episode must be labelled with one value per frame: a missing label would become
LeRobot's silent weight 1, so it is an error here instead.

Named scores (`lerobot.datasets.scores` and `lerobot.rewards.scoring` on LeRobot's main branch,
which RA-BC reads with `--sample_weighting.type=rabc --sample_weighting.score_name=<name>
--sample_weighting.signal_name=<name>.sparse_progress`): `<dataset root>/scores/<name>.parquet`,
the same three int64 identity columns (`index` increasing; frames grouped by episode, one row
group per episode) and one float32 column per signal, `<name>.sparse_progress` /
`<name>.dense_progress`; schema metadata `lerobot.scores.format` = "lerobot.scores",
`lerobot.scores.schema_version` = "1", and two canonical JSON blocks (sorted keys, no spaces):
`lerobot.scores.dataset` (lerobot_version, repo_id, revision, total_episodes, total_frames) and
`lerobot.scores.info` = {"provenance": {"model": {type, id, revision}, "scorer": {...}},
"signals": {signal: {description, greater_is_better, bounds, unit, allow_nan, labels}}}. RA-BC
refuses a signal whose `greater_is_better` is not true. `write_lerobot_scores` writes it.
"""

from __future__ import annotations

import glob
import io
import json
import os
import pathlib

import numpy as np

from sarm_jax.data import lerobot
from sarm_jax.fileio import atomic_write_bytes

PROGRESS_FILE = "sarm_progress.parquet"
HEADS = ("sparse", "dense")
SCORES_DIR = "scores"
SCORES_FORMAT = "lerobot.scores"
SCORES_SCHEMA_VERSION = 1


class ProgressExportError(ValueError):
    """Labels and a LeRobot dataset do not fit together; the message names the file and episode."""


def lerobot_episodes(root) -> list[dict]:
    """Rows of a LeRobot v3 dataset's meta/episodes (episode_index, length, dataset_from_index,
    our episode id), sorted by episode_index; global indices filled in where the files lack them
    (LeRobot numbers frames contiguously in episode order)."""
    root = pathlib.Path(root).expanduser().absolute()
    files = sorted(glob.glob(os.fspath(root / lerobot.EPISODES_GLOB)))
    if not files:
        raise ProgressExportError(f"{root}: not a LeRobot v3 dataset (no {lerobot.EPISODES_GLOB})")
    rows = []
    for f in files:
        table = lerobot._read_parquet(pathlib.Path(f), ["episode_index", "length", "dataset_from_index",
                                                        "sarm_episode_id"])
        for row in table.to_pylist():
            if row.get("episode_index") is None or row.get("length") is None:
                raise ProgressExportError(f"{f}: episode rows need 'episode_index' and 'length'")
            rows.append({"episode_index": int(row["episode_index"]), "length": int(row["length"]),
                         "from": row.get("dataset_from_index"), "episode_id": lerobot.episode_id_of(row), "file": f})
    rows.sort(key=lambda r: r["episode_index"])
    start = 0
    for r in rows:
        r["from"] = start if r["from"] is None else int(r["from"])
        start = r["from"] + r["length"]
    return rows


def source_root(dataset_dir) -> pathlib.Path:
    """The LeRobot dataset an RLDS dataset of ours was imported from (its summary's source path)."""
    path = pathlib.Path(dataset_dir).expanduser() / "summary.json"
    try:
        src = json.loads(path.read_text())["extra"]["source"]
        if not str(src["format"]).startswith("lerobot"):
            raise KeyError
        return pathlib.Path(src["path"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        raise ProgressExportError(f"{path}: the dataset does not record a LeRobot source (was it imported with "
                                  "sarm_jax.data.lerobot.import_lerobot?); pass the LeRobot root explicitly") from None


def progress_table(labels, lerobot_root, reward_model_path: str = ""):
    """The pyarrow table of `sarm_progress.parquet` for the label file `labels` (.npz) and the
    LeRobot dataset at `lerobot_root`."""
    import pyarrow as pa

    from sarm_jax.data.progress import read_progress

    labels = pathlib.Path(labels).expanduser()
    if not labels.is_file():
        raise ProgressExportError(f"{labels}: label file is missing")
    z = read_progress(labels)  # checked against its sidecar json
    heads = [h for h in HEADS if f"progress_{h}" in z]
    if not heads:
        raise ProgressExportError(f"{labels}: no progress_sparse or progress_dense array (has {sorted(z)});"
                                  " LeRobot's RA-BC reads progress_<head> columns of a SARM model")
    ids = [str(x) for x in z["episode_ids"]]
    offsets = np.asarray(z["offsets"], np.int64)
    values = {h: np.asarray(z[f"progress_{h}"], np.float32) for h in heads}
    n = int(offsets[-1]) if len(offsets) else -1
    if offsets.shape != (len(ids) + 1,) or offsets[0] != 0 or any(len(v) != n for v in values.values()):
        raise ProgressExportError(f"{labels}: offsets {offsets.shape} do not split the progress arrays into "
                                  f"{len(ids)} episodes")
    by_id = {e: (int(a), int(b)) for e, a, b in zip(ids, offsets[:-1], offsets[1:])}
    rows = lerobot_episodes(lerobot_root)
    known = {r["episode_id"] for r in rows}
    extra = [e for e in ids if e not in known]
    if extra:
        raise ProgressExportError(f"{labels}: episode {extra[0]!r} ({len(extra)} in all) is not in the LeRobot "
                                  f"dataset {lerobot_root}: labels of another dataset?")
    cols = {"index": [], "episode_index": [], "frame_index": [], **{h: [] for h in heads}}
    for r in rows:
        span = by_id.get(r["episode_id"])
        where = f"{labels}: LeRobot episode {r['episode_index']} ({r['episode_id']!r})"
        if span is None:
            raise ProgressExportError(f"{where} has no labels; LeRobot would weight its frames 1 silently")
        a, b = span
        if b - a != r["length"]:
            raise ProgressExportError(f"{where} has {b - a} labelled frames but length {r['length']}")
        for h in heads:
            if np.isnan(values[h][a:b]).any():
                raise ProgressExportError(f"{where}: progress_{h} is NaN at frame "
                                          f"{int(np.flatnonzero(np.isnan(values[h][a:b]))[0])}")
            cols[h].append(values[h][a:b])
        cols["index"].append(r["from"] + np.arange(r["length"], dtype=np.int64))
        cols["episode_index"].append(np.full(r["length"], r["episode_index"], np.int64))
        cols["frame_index"].append(np.arange(r["length"], dtype=np.int64))
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.argsort(arrays["index"], kind="stable")
    table = pa.table({
        "index": pa.array(arrays["index"][order], pa.int64()),
        "episode_index": pa.array(arrays["episode_index"][order], pa.int64()),
        "frame_index": pa.array(arrays["frame_index"][order], pa.int64()),
        **{f"progress_{h}": pa.array(arrays[h][order], pa.float32()) for h in heads},
    })
    meta = {b"reward_model_path": str(reward_model_path).encode(), b"sarm_jax_labels": os.fspath(labels).encode()}
    return table.replace_schema_metadata(meta)


def write_sarm_progress(labels, lerobot_root, *, output=None, reward_model_path: str = "") -> pathlib.Path:
    """Writes `sarm_progress.parquet` (default: in `lerobot_root`, where LeRobot looks for it)
    from the label file `labels`; returns its path."""
    import pyarrow.parquet as pq

    table = progress_table(labels, lerobot_root, reward_model_path)
    out = pathlib.Path(output) if output else pathlib.Path(lerobot_root).expanduser() / PROGRESS_FILE
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return atomic_write_bytes(out, buf.getvalue())


def _canonical_json(value) -> bytes:
    # LeRobot's store compares these blocks byte for byte when it resumes or merges scores.
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def scores_table(labels, lerobot_root, name: str = "sarm", reward_model_path: str = ""):
    """The pyarrow table of LeRobot's named scores `scores/<name>.parquet` for the label file
    `labels` over the LeRobot dataset at `lerobot_root` (the module docstring has the schema)."""
    import pyarrow as pa

    if not name.strip() or name.startswith(".") or "/" in name or "\\" in name:
        raise ProgressExportError(f"score name {name!r} must be a file name without a leading dot")
    progress = progress_table(labels, lerobot_root, reward_model_path)
    heads = [h for h in HEADS if f"progress_{h}" in progress.column_names]
    signals = {f"{name}.{h}_progress": progress.column(f"progress_{h}") for h in heads}
    table = pa.table({k: progress.column(k) for k in ("index", "episode_index", "frame_index")}
                     | dict(sorted(signals.items())))
    info_json = pathlib.Path(lerobot_root).expanduser() / "meta" / "info.json"
    info = json.loads(info_json.read_text()) if info_json.is_file() else {}
    dataset = {"lerobot_version": None, "repo_id": None, "revision": None,
               "total_episodes": int(info.get("total_episodes", len(set(progress.column("episode_index").to_pylist())))),
               "total_frames": int(info.get("total_frames", progress.num_rows))}
    described = {
        f"{name}.{h}_progress": {
            "description": f"SARM task progress from its {h} head (sarm_jax whole-dataset labelling: the "
                           "prediction at the current frame of a window ending there).",
            "greater_is_better": True, "bounds": [0.0, 1.0], "unit": None, "allow_nan": False, "labels": None}
        for h in heads}
    provenance = {"model": {"type": "sarm", "id": str(reward_model_path) or None, "revision": None},
                  "scorer": {"sarm_jax_labels": os.fspath(pathlib.Path(labels).expanduser())}}
    return table.replace_schema_metadata({
        b"lerobot.scores.format": SCORES_FORMAT.encode(),
        b"lerobot.scores.schema_version": str(SCORES_SCHEMA_VERSION).encode(),
        b"lerobot.scores.dataset": _canonical_json(dataset),
        b"lerobot.scores.info": _canonical_json({"provenance": provenance, "signals": described}),
    })


def write_lerobot_scores(labels, lerobot_root, *, name: str = "sarm", reward_model_path: str = "") -> pathlib.Path:
    """Writes `<lerobot_root>/scores/<name>.parquet`, LeRobot's named scores, from the label file
    `labels` (one row group per episode, as LeRobot's own writer does); returns its path."""
    import pyarrow.parquet as pq

    table = scores_table(labels, lerobot_root, name, reward_model_path)
    episodes = table.column("episode_index").to_numpy()
    starts = np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1]])
    buf = io.BytesIO()
    with pq.ParquetWriter(buf, table.schema, compression="snappy") as writer:
        for a, b in zip(starts, [*starts[1:], len(episodes)]):
            writer.write_table(table.slice(a, b - a), row_group_size=b - a)
    return atomic_write_bytes(pathlib.Path(lerobot_root).expanduser() / SCORES_DIR / f"{name}.parquet", buf.getvalue())
