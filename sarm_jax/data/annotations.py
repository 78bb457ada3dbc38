"""Subtask annotations -> dataset priors and frame-wise progress targets (paper Eq. 1-2).

Conventions (pinned by tests/test_annotations.py and tests/test_labels.py):

* A subtask is `(name, start, end)` with **inclusive** 0-based frame indices, length
  `end - start + 1`.  A trajectory is annotated under one protocol: an ordered list of K names.
* `alpha_bar_k = mean_i(L_ik / sum_j L_ij)` over kept trajectories (Eq. 1; equal to `L_ik / T_i`
  when the subtasks tile the trajectory).  `P_k = sum_{j<=k} alpha_bar_j`, `P_0 = 0`.
* Inside subtask k: `tau = (t - s_k) / (e_k - s_k)` (1 for a one-frame subtask),
  `y = P_{k-1} + alpha_bar_k * tau`, stage `k - 1` (0-based).  Before the first subtask:
  stage 0, tau 0, y 0.  In a gap after subtask k: stage k-1, tau 1, y P_k.  After the last
  subtask: stage K-1, tau 1, y 1.
* A trajectory whose annotation is incomplete or inconsistent is *discarded* with a reason; one
  with a serious-mistake segment is *excluded* from reward-model training.  Malformed input
  (wrong types, negative frames, end < start, an empty protocol) is a caller bug and raises
  `AnnotationError`.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Iterable, Mapping, NamedTuple, Sequence

import numpy as np


class AnnotationError(ValueError):
    """Malformed annotation input; the message names the trajectory and the subtask."""


class Subtask(NamedTuple):
    name: str
    start: int  # inclusive
    end: int  # inclusive

    @property
    def length(self) -> int:
        return self.end - self.start + 1


# Why a trajectory was not kept, in the order the checks run.
UNKNOWN = "unknown_subtask"
REPEATED = "repeated_subtask"
MISSING = "missing_subtask"
OUT_OF_ORDER = "out_of_order"
OVERLAPPING = "overlapping"
OUT_OF_RANGE = "out_of_range"
MISTAKE = "mistake_segment"
REASONS = (UNKNOWN, REPEATED, MISSING, OUT_OF_ORDER, OVERLAPPING, OUT_OF_RANGE, MISTAKE)


def _where(trajectory) -> str:
    return "" if trajectory is None else f"trajectory {trajectory!r}: "


def _frame(value, what: str, trajectory, name) -> int:
    # bool is an int subclass, and a float frame index is always a caller bug.
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise AnnotationError(
            f"{_where(trajectory)}subtask {name!r}: {what} frame must be an integer, got {value!r}"
        )
    if value < 0:
        raise AnnotationError(
            f"{_where(trajectory)}subtask {name!r}: {what} frame must be >= 0, got {value}"
        )
    return int(value)


def as_subtask(item, trajectory=None) -> Subtask:
    """Accepts a `Subtask`, a `(name, start, end)` tuple/list or a mapping with those keys."""
    if isinstance(item, Mapping):
        try:
            item = (item["name"], item["start"], item["end"])
        except KeyError as e:
            raise AnnotationError(
                f"{_where(trajectory)}subtask {item!r} lacks the key {e.args[0]!r} "
                "(expected name, start, end)"
            ) from None
    try:
        name, start, end = item
    except (TypeError, ValueError):
        raise AnnotationError(
            f"{_where(trajectory)}expected a (name, start, end) subtask, got {item!r}"
        ) from None
    if not isinstance(name, str) or not name:
        raise AnnotationError(f"{_where(trajectory)}subtask name must be a non-empty string, got {name!r}")
    start = _frame(start, "start", trajectory, name)
    end = _frame(end, "end", trajectory, name)
    if end < start:
        raise AnnotationError(
            f"{_where(trajectory)}subtask {name!r}: end frame {end} is before start frame {start}"
        )
    return Subtask(name, start, end)


def as_subtasks(subtasks: Iterable, trajectory=None) -> list[Subtask]:
    if isinstance(subtasks, (str, bytes)):
        raise AnnotationError(f"{_where(trajectory)}expected a list of subtasks, got {subtasks!r}")
    return [as_subtask(s, trajectory) for s in subtasks]


def check_num_frames(value, trajectory=None) -> int:
    """A trajectory's frame count: an integer >= 1."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        raise AnnotationError(f"{_where(trajectory)}field 'num_frames' must be an integer >= 1, got {value!r}")
    return int(value)


def as_mistakes(mistakes, num_frames: int | None = None, trajectory=None) -> list[tuple[int, int]]:
    """Serious-mistake segments as `(start, end)` pairs of inclusive frames, checked completely.

    Each segment must be a pair of integers with `0 <= start <= end`, and `end < num_frames`
    when `num_frames` is given.  A malformed segment would otherwise exclude the trajectory as if
    it held a real mistake, so it raises instead.
    """
    if mistakes is None:
        return []
    where = f"{_where(trajectory)}field 'mistakes'"
    if isinstance(mistakes, np.ndarray):
        mistakes = mistakes.tolist()
    if isinstance(mistakes, (str, bytes, Mapping)) or not isinstance(mistakes, Iterable):
        raise AnnotationError(f"{where} must be a list of [start, end] frame pairs, got {mistakes!r}")
    out = []
    for i, seg in enumerate(mistakes):
        pair = None if isinstance(seg, (str, bytes, Mapping)) or not isinstance(seg, Iterable) else list(seg)
        if pair is None or len(pair) != 2 or any(
            isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) for v in pair
        ):
            raise AnnotationError(f"{where}: segment {i} must be a pair [start, end] of integer frames, got {seg!r}")
        start, end = int(pair[0]), int(pair[1])
        last = "num_frames" if num_frames is None else f"num_frames ({num_frames})"
        if start < 0 or end < start or (num_frames is not None and end >= num_frames):
            raise AnnotationError(
                f"{where}: segment {i} [{start}, {end}] must satisfy 0 <= start <= end < {last}"
            )
        out.append((start, end))
    return out


def check_protocol(protocol: Sequence[str]) -> tuple[str, ...]:
    if isinstance(protocol, str):
        raise AnnotationError(f"protocol must be a list of subtask names, got the string {protocol!r}")
    protocol = tuple(protocol)
    if not protocol:
        raise AnnotationError("protocol is empty: it must name at least one subtask")
    for name in protocol:
        if not isinstance(name, str) or not name:
            raise AnnotationError(f"protocol subtask names must be non-empty strings, got {name!r}")
    dups = sorted({n for n in protocol if protocol.count(n) > 1})
    if dups:
        raise AnnotationError(f"protocol names subtasks more than once: {dups}")
    return protocol


class Verdict(NamedTuple):
    """Outcome of validating one trajectory: `reason` is None when it is kept."""

    reason: str | None
    detail: str = ""

    @property
    def kept(self) -> bool:
        return self.reason is None


def check_trajectory(
    subtasks: Iterable,
    protocol: Sequence[str],
    num_frames: int | None = None,
    mistakes: Iterable[tuple[int, int]] = (),
    trajectory=None,
) -> Verdict:
    """Whether a trajectory is usable for reward-model training, and if not, why.

    `num_frames` enables the range check; `mistakes` are the labelled serious-mistake segments.
    A malformed `num_frames` or mistake segment raises `AnnotationError` (see `as_mistakes`).
    """
    protocol = check_protocol(protocol)
    subs = as_subtasks(subtasks, trajectory)
    if num_frames is not None:
        num_frames = check_num_frames(num_frames, trajectory)
    mistakes = as_mistakes(mistakes, num_frames, trajectory)
    names = [s.name for s in subs]
    unknown = [n for n in names if n not in protocol]
    if unknown:
        return Verdict(UNKNOWN, f"subtasks {unknown} are not in the protocol {list(protocol)}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        return Verdict(REPEATED, f"subtasks {repeated} are annotated more than once")
    missing = [n for n in protocol if n not in names]
    if missing:
        return Verdict(MISSING, f"subtasks {missing} of the protocol are not annotated")
    by_start = sorted(subs, key=lambda s: (s.start, s.end))
    if [s.name for s in by_start] != list(protocol):
        return Verdict(
            OUT_OF_ORDER,
            f"subtasks occur as {[s.name for s in by_start]}, the protocol orders them {list(protocol)}",
        )
    for a, b in zip(by_start, by_start[1:]):
        if b.start <= a.end:
            return Verdict(OVERLAPPING, f"{a.name!r} [{a.start}, {a.end}] overlaps {b.name!r} [{b.start}, {b.end}]")
    if num_frames is not None:
        last = by_start[-1]
        if last.end > num_frames - 1:
            return Verdict(
                OUT_OF_RANGE, f"{last.name!r} ends at frame {last.end}, the trajectory has {num_frames} frames"
            )
    if mistakes:
        return Verdict(MISTAKE, f"{len(mistakes)} labelled mistake segment(s), e.g. {tuple(mistakes[0])}")
    return Verdict(None)


def ordered(subtasks: Iterable, protocol: Sequence[str], trajectory=None) -> list[Subtask]:
    """The subtasks of a valid trajectory in protocol order; raises with the reason otherwise."""
    protocol = check_protocol(protocol)
    subs = as_subtasks(subtasks, trajectory)
    verdict = check_trajectory(subs, protocol, trajectory=trajectory)
    if not verdict.kept:
        raise AnnotationError(f"{_where(trajectory)}annotation is not usable ({verdict.reason}): {verdict.detail}")
    by_name = {s.name: s for s in subs}
    return [by_name[n] for n in protocol]


@dataclasses.dataclass
class LabelSummary:
    """How many trajectories a protocol kept, and why the others were not."""

    protocol: tuple[str, ...]
    total: int
    kept: int
    not_kept: dict[str, int]  # reason -> count, reasons from REASONS
    examples: dict[str, str]  # reason -> "trajectory: detail" of the first occurrence

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __str__(self) -> str:
        lines = [f"{self.kept}/{self.total} trajectories kept for protocol {list(self.protocol)}"]
        for reason in REASONS:
            if self.not_kept.get(reason):
                verb = "excluded" if reason == MISTAKE else "discarded"
                lines.append(f"  {verb} {self.not_kept[reason]}: {reason} (first: {self.examples[reason]})")
        return "\n".join(lines)


def validate_trajectories(
    annotations: Sequence[Iterable],
    protocol: Sequence[str],
    num_frames: Sequence[int] | None = None,
    mistakes: Sequence[Iterable] | None = None,
    ids: Sequence | None = None,
) -> tuple[list[Verdict], LabelSummary]:
    """Validates every trajectory; `ids` name them in messages (defaults to their index)."""
    protocol = check_protocol(protocol)
    n = len(annotations)
    for field, seq in (("num_frames", num_frames), ("mistakes", mistakes), ("ids", ids)):
        if seq is not None and len(seq) != n:
            raise AnnotationError(f"{field} has {len(seq)} entries but there are {n} trajectories")
    ids = list(range(n)) if ids is None else list(ids)
    verdicts = []
    counts: collections.Counter = collections.Counter()
    examples: dict[str, str] = {}
    for i, subs in enumerate(annotations):
        v = check_trajectory(
            subs,
            protocol,
            None if num_frames is None else num_frames[i],
            () if mistakes is None else mistakes[i],
            trajectory=ids[i],
        )
        verdicts.append(v)
        if not v.kept:
            counts[v.reason] += 1
            examples.setdefault(v.reason, f"{ids[i]}: {v.detail}")
    kept = sum(v.kept for v in verdicts)
    return verdicts, LabelSummary(protocol, n, kept, dict(counts), examples)


def temporal_proportions(
    annotations: Sequence[Iterable],
    protocol: Sequence[str],
    num_frames: Sequence[int] | None = None,
    mistakes: Sequence[Iterable] | None = None,
) -> np.ndarray:
    """Eq. 1: the dataset-level prior `alpha_bar` (shape K, sums to 1) over kept trajectories.

    `annotations` holds one list of `(name, start, end)` per trajectory.  Trajectories that fail
    validation (including those with mistake segments, when `mistakes` is given) do not count.
    """
    protocol = check_protocol(protocol)
    verdicts, summary = validate_trajectories(annotations, protocol, num_frames, mistakes)
    fractions = []
    for i, (subs, v) in enumerate(zip(annotations, verdicts)):
        if v.kept:
            lengths = np.array([s.length for s in ordered(subs, protocol, trajectory=i)], np.float64)
            fractions.append(lengths / lengths.sum())
    if not fractions:
        raise AnnotationError(f"no trajectory is usable to estimate temporal proportions:\n{summary}")
    return np.mean(fractions, axis=0)


def check_proportions(proportions, num_stages: int | None = None) -> np.ndarray:
    p = np.asarray(proportions, np.float64)
    if p.ndim != 1 or p.size == 0:
        raise AnnotationError(f"temporal proportions must be a non-empty vector, got shape {p.shape}")
    if num_stages is not None and p.size != num_stages:
        raise AnnotationError(f"temporal proportions have {p.size} entries, the protocol has {num_stages} subtasks")
    if np.any(p < 0) or not np.isclose(p.sum(), 1.0, atol=1e-5):
        raise AnnotationError(f"temporal proportions must be >= 0 and sum to 1, got {p.tolist()}")
    return p


class FrameTargets(NamedTuple):
    stage: np.ndarray  # int32 [T], 0-based
    tau: np.ndarray  # float32 [T], within-stage progress
    progress: np.ndarray  # float32 [T], y = P_{k-1} + alpha_bar_k * tau


def frame_targets(subtasks: Iterable, proportions, num_frames: int, protocol: Sequence[str], trajectory=None) -> FrameTargets:
    """Eq. 2 with the before/gap/after rules, for every frame of one trajectory."""
    protocol = check_protocol(protocol)
    p = check_proportions(proportions, len(protocol))
    if isinstance(num_frames, bool) or not isinstance(num_frames, (int, np.integer)) or num_frames < 1:
        raise AnnotationError(f"{_where(trajectory)}num_frames must be a positive integer, got {num_frames!r}")
    subs = ordered(subtasks, protocol, trajectory)
    if subs[-1].end > num_frames - 1:
        raise AnnotationError(
            f"{_where(trajectory)}subtask {subs[-1].name!r} ends at frame {subs[-1].end}, "
            f"but the trajectory has {num_frames} frames"
        )
    cum = np.concatenate([[0.0], np.cumsum(p)])  # cum[k] = P_k
    t = np.arange(num_frames)
    stage = np.zeros(num_frames, np.int64)
    tau = np.zeros(num_frames, np.float64)
    progress = np.zeros(num_frames, np.float64)
    for k, s in enumerate(subs):  # k is 0-based: this is subtask k+1 of the paper
        # Frames from this subtask's start onwards belong to it until the next one starts:
        # inside it they interpolate, in the gap after it they hold tau = 1, y = P_{k+1}.
        after = t >= s.start
        inside = after & (t <= s.end)
        span = s.end - s.start
        local = np.ones(num_frames) if span == 0 else np.clip((t - s.start) / span, 0.0, 1.0)
        stage = np.where(after, k, stage)
        tau = np.where(after, np.where(inside, local, 1.0), tau)
        progress = np.where(after, cum[k] + p[k] * np.where(inside, local, 1.0), progress)
    progress = np.where(t > subs[-1].end, 1.0, progress)
    return FrameTargets(stage.astype(np.int32), tau.astype(np.float32), progress.astype(np.float32))


def progress_from_stage_tau(stage, tau, proportions):
    """Model-side progress `y = P_{k-1} + alpha_bar_k * tau` for a 0-based stage index.

    Vectorised and jit-safe.  `proportions` is [K] (one prior for everything) or [..., K]
    broadcastable against `stage` (per-sample priors, e.g. routed by annotation protocol).
    """
    # Imported here: the data modules stay importable without JAX (decode worker processes
    # start in a fraction of the time).
    import jax.numpy as jnp

    p = jnp.asarray(proportions, jnp.float32)
    stage = jnp.asarray(stage, jnp.int32)
    tau = jnp.asarray(tau, jnp.float32)
    prev = jnp.cumsum(p, axis=-1) - p  # P_{k-1} at index k
    if p.ndim == 1:
        return prev[stage] + p[stage] * tau
    shape = jnp.broadcast_shapes(stage.shape, p.shape[:-1])
    stage_b = jnp.broadcast_to(stage, shape)[..., None]
    prev_b = jnp.broadcast_to(prev, shape + p.shape[-1:])
    p_b = jnp.broadcast_to(p, shape + p.shape[-1:])
    return (
        jnp.take_along_axis(prev_b, stage_b, axis=-1)[..., 0]
        + jnp.take_along_axis(p_b, stage_b, axis=-1)[..., 0] * tau
    )
