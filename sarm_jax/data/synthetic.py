"""Synthetic annotated episodes (metadata only, no pixels) for demos and tests of the label path.

Durations vary the way teleoperated demonstrations do: episode length is log-normal, each
subtask's share is a noisy version of a reference portion, and idle gaps occur before the first
subtask, between subtasks and after the last one.  A chosen fraction of episodes gets one
annotation defect (recorded in `tags["defect"]`) so validation has something to catch.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sarm_jax.data import annotations as ann

DEFECTS = (ann.MISSING, ann.REPEATED, ann.OUT_OF_ORDER, ann.OVERLAPPING, ann.OUT_OF_RANGE, ann.UNKNOWN, ann.MISTAKE)


def _tile(rng, total: int, portions: np.ndarray) -> list[int]:
    shares = rng.dirichlet(portions * 40.0)
    lengths = np.maximum(1, np.round(shares * total)).astype(int)
    lengths[-1] = max(1, total - lengths[:-1].sum())
    return lengths.tolist()


def synthetic_records(
    num_episodes: int,
    protocol: Sequence[str],
    portions: Sequence[float],
    *,
    protocol_name: str = "sparse",
    task: str = "fold the T-shirt",
    fps: float = 30.0,
    mean_seconds: float = 60.0,
    defect_rate: float = 0.1,
    seed: int = 0,
    id_prefix: str = "",
) -> list[dict]:
    protocol = ann.check_protocol(protocol)
    portions = ann.check_proportions(portions, len(protocol))
    rng = np.random.default_rng(seed)
    records = []
    for i in range(num_episodes):
        num_frames = int(max(4 * len(protocol), round(mean_seconds * fps * rng.lognormal(0.0, 0.3))))
        lead = int(rng.integers(0, max(1, num_frames // 50)))
        tail = int(rng.integers(0, max(1, num_frames // 50)))
        lengths = _tile(rng, num_frames - lead - tail, portions)
        subtasks, t = [], lead
        for name, length in zip(protocol, lengths):
            subtasks.append([name, t, t + length - 1])
            t += length
        # An idle gap between two subtasks, as when an operator pauses.
        if len(subtasks) > 1 and rng.random() < 0.3:
            k = int(rng.integers(0, len(subtasks) - 1))
            if subtasks[k][2] - subtasks[k][1] >= 4:
                subtasks[k][2] -= 2
        defect = str(rng.choice(DEFECTS)) if rng.random() < defect_rate else ""
        mistakes = []
        if defect == ann.MISSING:
            del subtasks[int(rng.integers(len(subtasks)))]
        elif defect == ann.REPEATED:
            subtasks.append(list(subtasks[0]))
        elif defect == ann.OUT_OF_ORDER and len(subtasks) > 1:
            subtasks[0][0], subtasks[1][0] = subtasks[1][0], subtasks[0][0]
        elif defect == ann.OVERLAPPING and len(subtasks) > 1:
            subtasks[1][1] = max(subtasks[0][1], subtasks[0][2] - 1)
        elif defect == ann.OUT_OF_RANGE:
            subtasks[-1][2] = num_frames + 5
        elif defect == ann.UNKNOWN:
            subtasks[-1][0] = "wave at the camera"
        elif defect == ann.MISTAKE:
            a = int(rng.integers(0, num_frames - 2))
            mistakes.append((a, min(num_frames - 1, a + int(fps))))
        elif defect:  # a defect that needs two subtasks, on a one-subtask protocol
            defect = ""
        records.append({
            "episode_id": f"{id_prefix}{protocol_name}_{i:04d}",
            "task": task,
            "num_frames": num_frames,
            "annotations": {protocol_name: [tuple(s) for s in subtasks]},
            "mistakes": mistakes,
            "tags": {"source": "synthetic", "defect": defect},
        })
    return records


_STAGE_COLORS = np.array([[230, 60, 60], [60, 200, 60], [60, 90, 230], [230, 200, 40], [200, 60, 220],
                          [40, 210, 210], [240, 140, 40], [150, 150, 150]], np.uint8)


def render_progress_frames(stage: np.ndarray, tau: np.ndarray, size: int, rng) -> np.ndarray:
    """Frames whose content shows the task state: a square coloured by stage, moving with tau."""
    t = stage.shape[0]
    frames = np.full((t, size, size, 3), 30, np.uint8)
    side = max(2, size // 4)
    xs = np.round(tau * (size - side)).astype(int)
    ys = (size - side) // 2 + rng.integers(-1, 2, t)
    for i in range(t):
        y = int(np.clip(ys[i], 0, size - side))
        frames[i, y : y + side, xs[i] : xs[i] + side] = _STAGE_COLORS[stage[i] % len(_STAGE_COLORS)]
    noise = rng.integers(0, 12, frames.shape, dtype=np.uint8)
    return frames + noise


def synthetic_episodes(records: Sequence[dict], *, image_size: int = 16, fps: float = 30.0, seed: int = 0):
    """Episodes with pixels and joint state for `synthetic_records` metadata.

    The picture and the joint state show the true task state (stage colour, position within the
    stage), while durations vary between episodes, so progress is visible but not a function of
    the frame index.  Episodes whose annotation is defective still render their nominal state.
    """
    from sarm_jax.data.episode import Episode

    rng = np.random.default_rng(seed)
    for rec in records:
        (protocol_name, subtasks), = rec["annotations"].items()
        t = rec["num_frames"]
        stage = np.zeros(t, np.int64)
        tau = np.zeros(t)
        for k, (_, s, e) in enumerate(sorted(subtasks, key=lambda x: x[1])):
            s, e = max(0, s), min(t - 1, e)
            if e < s:
                continue
            stage[s:] = k
            span = np.arange(s, t)
            tau[s:] = np.clip((span - s) / max(1, e - s), 0, 1)
        frames = render_progress_frames(stage, tau, image_size, rng)
        joint = np.stack([stage.astype(np.float32), tau.astype(np.float32),
                          rng.normal(0, 0.01, t).astype(np.float32)], -1)
        annotations = {protocol_name: subtasks} if rec["tags"].get("defect") != ann.OUT_OF_RANGE else {}
        yield Episode(
            episode_id=rec["episode_id"], task=rec["task"], fps=fps, images={"top": frames},
            joint_state=joint, action=np.diff(joint, axis=0, prepend=joint[:1]),
            annotations=annotations, mistakes=rec.get("mistakes", []),
            tags={k: v for k, v in rec["tags"].items() if v},
        )


ROLLOUT_CLASSES = ("SE", "PSE", "FE")


def _rollout_state(kind: str, num_stages: int, num_frames: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Stage and within-stage position over a rollout of one outcome class.

    SE: completes every stage (at a varying pace) and holds at the end.  PSE: real partial
    progress, part of the stages done, then stalls or falls back (a dropped object).  FE: never
    leaves the first stage's early part, wandering back and forth.
    """
    t = np.arange(num_frames)
    if kind == "SE":
        reach = num_stages
    elif kind == "PSE":
        reach = 1 + rng.random() * (num_stages - 1.5)  # ends somewhere in the middle stages
    else:
        reach = 0.25 * rng.random()
    peak = int(num_frames * rng.uniform(0.55, 0.85))
    phase = np.minimum(t / max(1, peak), 1.0) * reach
    if kind == "PSE" and rng.random() < 0.5:  # drop: part of the progress is lost at the end
        fall = t > peak
        phase = np.where(fall, phase - (t - peak) / max(1, num_frames - peak) * 0.5 * reach, phase)
    if kind == "FE":
        phase = np.abs(phase * np.sin(t / max(4, num_frames / 6)))
    phase = np.clip(phase, 0, num_stages - 1e-6)
    return np.floor(phase).astype(np.int64), phase - np.floor(phase)


def synthetic_rollouts(per_class: int, num_stages: int, *, task: str, image_size: int = 16, fps: float = 30.0,
                       mean_seconds: float = 12.0, seed: int = 0, id_prefix: str = "rollout_"):
    """Unannotated evaluation rollouts tagged `outcome` SE / PSE / FE by their true progress."""
    from sarm_jax.data.episode import Episode

    rng = np.random.default_rng(seed)
    for kind in ROLLOUT_CLASSES:
        for i in range(per_class):
            t = int(max(30, round(mean_seconds * fps * rng.lognormal(0.0, 0.2))))
            stage, tau = _rollout_state(kind, num_stages, t, rng)
            frames = render_progress_frames(stage, tau, image_size, rng)
            joint = np.stack([stage.astype(np.float32), tau.astype(np.float32),
                              rng.normal(0, 0.01, t).astype(np.float32)], -1)
            yield Episode(
                episode_id=f"{id_prefix}{kind}_{i:03d}", task=task, fps=fps, images={"top": frames},
                joint_state=joint, action=np.diff(joint, axis=0, prepend=joint[:1]),
                tags={"source": "synthetic", "outcome": kind},
            )
