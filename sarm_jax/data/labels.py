"""Per-episode progress labels for a set of annotated episodes (the input of every sampler).

`build_labels` takes episode metadata records — the dicts `EpisodeDataset.metadata(i)` returns,
or any mapping with the same keys — validates every episode under each protocol, estimates the
protocol's temporal prior over the kept ones (Eq. 1), and returns frame-wise targets (Eq. 2) for
the kept episodes together with the kept/discarded summary.
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from sarm_jax.data import annotations as ann
from sarm_jax.fileio import atomic_write_bytes, atomic_write_text


@dataclasses.dataclass(frozen=True)
class EpisodeLabels:
    """Frame-wise targets of one episode under one protocol."""

    episode_id: str
    task: str
    protocol: str  # protocol name, e.g. "sparse"
    stage: np.ndarray  # int32 [T]
    tau: np.ndarray  # float32 [T]
    progress: np.ndarray  # float32 [T]

    @property
    def num_frames(self) -> int:
        return int(self.progress.shape[0])

    @classmethod
    def from_annotation(
        cls, episode_id: str, task: str, protocol_name: str, subtasks: Iterable,
        num_frames: int, protocol: Sequence[str], proportions,
    ) -> "EpisodeLabels":
        targets = ann.frame_targets(subtasks, proportions, num_frames, protocol, trajectory=episode_id)
        return cls(episode_id, task, protocol_name, targets.stage, targets.tau, targets.progress)


@dataclasses.dataclass
class LabelSet:
    episodes: list[EpisodeLabels]
    protocols: dict[str, tuple[str, ...]]  # protocol name -> ordered subtask names
    proportions: dict[str, np.ndarray]  # protocol name -> alpha_bar
    summaries: dict[str, ann.LabelSummary]

    def report(self) -> str:
        lines = []
        for name, summary in self.summaries.items():
            if name in self.proportions:
                props = ", ".join(f"{s}={p:.3f}" for s, p in zip(self.protocols[name], self.proportions[name]))
            else:
                props = "none (no trajectory kept)"
            lines.append(f"[{name}] {summary}\n  temporal proportions: {props}")
        return "\n".join(lines)


def _field(record: Mapping, key: str, where: str):
    if key not in record:
        raise ann.AnnotationError(f"{where}: metadata record lacks the field {key!r}")
    return record[key]


def build_labels(records: Sequence[Mapping], protocols: Mapping[str, Sequence[str]]) -> LabelSet:
    """Labels every (episode, protocol) pair whose annotation passes validation.

    Each record needs `episode_id`, `task`, `num_frames` and `annotations` ({protocol name:
    subtasks}); `mistakes` is optional.  Episodes without an annotation for a protocol are
    simply not part of that protocol; those with one that fails validation are counted in
    the protocol's summary with their reason.
    """
    if not protocols:
        raise ann.AnnotationError("no annotation protocol given: expected e.g. {'sparse': [...names]}")
    known = {name: ann.check_protocol(names) for name, names in protocols.items()}
    for i, rec in enumerate(records):
        where = f"episode {rec.get('episode_id', i)!r}"
        for name in _field(rec, "annotations", where):
            if name not in known:
                raise ann.AnnotationError(
                    f"{where}: annotation protocol {name!r} is not declared (declared: {sorted(known)})"
                )
    episodes: list[EpisodeLabels] = []
    proportions, summaries = {}, {}
    for name, protocol in known.items():
        members = [r for r in records if name in r["annotations"]]
        ids = [str(_field(r, "episode_id", "metadata record")) for r in members]
        subs = [r["annotations"][name] for r in members]
        lengths = [ann.check_num_frames(_field(r, "num_frames", f"episode {i!r}"), i) for r, i in zip(members, ids)]
        mistakes = [r.get("mistakes") for r in members]
        verdicts, summary = ann.validate_trajectories(subs, protocol, lengths, mistakes, ids)
        summaries[name] = summary
        if not summary.kept:
            continue
        kept = [i for i, v in enumerate(verdicts) if v.kept]
        p = ann.temporal_proportions([subs[i] for i in kept], protocol, [lengths[i] for i in kept])
        proportions[name] = p
        for i in kept:
            episodes.append(
                EpisodeLabels.from_annotation(
                    ids[i], str(_field(members[i], "task", ids[i])), name, subs[i], lengths[i], protocol, p
                )
            )
    if not episodes:
        report = "\n".join(str(s) for s in summaries.values())
        raise ann.AnnotationError(f"no episode has a usable annotation:\n{report}")
    return LabelSet(episodes, dict(known), proportions, summaries)


def read_annotation_records(path) -> list[dict]:
    """Reads a JSON Lines annotation file: one episode per line.

    Each line: {"episode_id": str, "task": str, "num_frames": int,
    "annotations": {protocol: [[name, start, end], ...]}, "mistakes": [[start, end], ...]}
    (frames inclusive, 0-based).  Errors name the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise ann.AnnotationError(f"annotation file {str(path)!r} does not exist")
    records, seen = [], {}
    with path.open() as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ann.AnnotationError(f"{where}: not valid JSON ({e.msg})") from None
            if not isinstance(rec, dict):
                raise ann.AnnotationError(f"{where}: expected a JSON object per line")
            for key, kind in (("episode_id", str), ("task", str), ("num_frames", int), ("annotations", dict)):
                if not isinstance(rec.get(key), kind) or isinstance(rec.get(key), bool):
                    raise ann.AnnotationError(
                        f"{where}: field {key!r} must be a {kind.__name__}, got {rec.get(key)!r}"
                    )
            if rec["episode_id"] in seen:
                raise ann.AnnotationError(
                    f"{where}: episode {rec['episode_id']!r} already appears on line {seen[rec['episode_id']]}"
                )
            seen[rec["episode_id"]] = lineno
            try:
                ann.check_num_frames(rec["num_frames"], rec["episode_id"])
                rec["annotations"] = {
                    p: ann.as_subtasks(s, trajectory=rec["episode_id"]) for p, s in rec["annotations"].items()
                }
                rec["mistakes"] = ann.as_mistakes(rec.get("mistakes"), rec["num_frames"], rec["episode_id"])
            except ann.AnnotationError as e:
                raise ann.AnnotationError(f"{where}: {e}") from None
            records.append(rec)
    return records


def write_annotation_records(path, records: Sequence[Mapping]) -> Path:
    lines = []
    for rec in records:
        out = {
            "episode_id": str(rec["episode_id"]),
            "task": str(rec["task"]),
            "num_frames": int(rec["num_frames"]),
            "annotations": {p: [list(s) for s in subs] for p, subs in rec["annotations"].items()},
            "mistakes": [list(m) for m in rec.get("mistakes") or []],
        }
        lines.append(json.dumps(out))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def save_labels(path, labels: LabelSet) -> Path:
    """All episodes' targets in one .npz: flat arrays plus per-episode offsets."""
    eps = labels.episodes
    offsets = np.concatenate([[0], np.cumsum([e.num_frames for e in eps])]).astype(np.int64)
    buf = io.BytesIO()
    np.savez(
        buf,
        episode_id=np.array([e.episode_id for e in eps]),
        protocol=np.array([e.protocol for e in eps]),
        offsets=offsets,
        stage=np.concatenate([e.stage for e in eps]),
        tau=np.concatenate([e.tau for e in eps]),
        progress=np.concatenate([e.progress for e in eps]),
    )
    return atomic_write_bytes(path, buf.getvalue())
