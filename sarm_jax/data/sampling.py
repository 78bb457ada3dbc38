"""Observation windows and the training batch sampler (paper Appendix, "Implementation Details").

A window for frame t of an episode has `W = 1 + N + R` slots:

* slot 0: the episode's first frame (the only slot the model gives a positional embedding);
* slots 1..N: frames `t-(N-1)G, ..., t-G, t`; indices before the episode start clamp to 0 and
  are masked out (a clamped copy is padding, not an observation);
* slots N+1..N+R: rewind frames `t-G, t-2G, ..., t-kG` (time running backwards), present for a
  sample with probability `rewind_prob`, `k ~ U{1..R}`; slots past k, or before the episode
  start, are masked out.

Targets (stage, tau, progress) are looked up at exactly the frame index of each slot, so a
rewind slot's target is the progress of the frame it shows.  With probability `perturb_prob`
a sample's task text is replaced by a wrong instruction and all its targets become 0.

Every random decision is per sample and a pure function of (seed, step, sample index), so a
batch is reproducible, independent of how many samples other batches drew, and each host of a
multi-host run can draw its own slice of the global batch.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import numpy as np

from sarm_jax.data.labels import EpisodeLabels

# Instructions unrelated to any task of this project; language perturbation draws from these
# and from the other tasks of the dataset.
DEFAULT_WRONG_INSTRUCTIONS = (
    "open the top drawer",
    "pour water into the glass",
    "wipe the whiteboard clean",
    "stack the blue blocks into a tower",
    "put the banana in the bowl",
    "close the laptop lid",
    "hang the towel on the rack",
    "turn on the faucet",
    "insert the plug into the socket",
    "sweep the crumbs into the dustpan",
    "water the plant on the windowsill",
    "push the chair under the table",
)


class SamplerError(ValueError):
    """Bad window settings or episode set."""


@dataclasses.dataclass(frozen=True)
class WindowSpec:
    observation_steps: int = 8  # N
    frame_gap: int = 30  # G, in frames
    max_rewind: int = 4  # R
    rewind_prob: float = 0.8
    perturb_prob: float = 0.2

    def __post_init__(self):
        for name in ("observation_steps", "frame_gap"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise SamplerError(f"window {name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.max_rewind, (int, np.integer)) or self.max_rewind < 0:
            raise SamplerError(f"window max_rewind must be an integer >= 0, got {self.max_rewind!r}")
        for name in ("rewind_prob", "perturb_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise SamplerError(f"window {name} must be a probability in [0, 1], got {value!r}")

    @property
    def length(self) -> int:
        """W: episode start + N observation steps + R rewind slots."""
        return 1 + self.observation_steps + self.max_rewind

    @property
    def horizon(self) -> int:
        """Frames spanned by the observation steps: (N - 1) * G."""
        return (self.observation_steps - 1) * self.frame_gap

    @classmethod
    def from_config(cls, cfg: Mapping) -> "WindowSpec":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(cfg.keys()) - fields
        if unknown:
            raise SamplerError(f"unknown window settings {sorted(unknown)}; expected {sorted(fields)}")
        return cls(**{k: cfg[k] for k in cfg.keys()})


def window_indices(t, spec: WindowSpec) -> tuple[np.ndarray, np.ndarray]:
    """Start frame plus N observation frames ending at t: indices and validity, [..., 1 + N]."""
    t = np.asarray(t, np.int64)
    offsets = spec.frame_gap * np.arange(spec.observation_steps - 1, -1, -1)
    raw = t[..., None] - offsets
    idx = np.concatenate([np.zeros(t.shape + (1,), np.int64), np.maximum(raw, 0)], axis=-1)
    valid = np.concatenate([np.ones(t.shape + (1,), bool), raw >= 0], axis=-1)
    return idx.astype(np.int32), valid


def rewind_indices(t, count, spec: WindowSpec) -> tuple[np.ndarray, np.ndarray]:
    """Rewind slots t-G, t-2G, ..., t-RG: indices and validity (slot j valid iff j <= count, frame >= 0)."""
    t = np.asarray(t, np.int64)
    count = np.asarray(count, np.int64)
    j = np.arange(1, spec.max_rewind + 1)
    raw = t[..., None] - spec.frame_gap * j
    valid = (j <= count[..., None]) & (raw >= 0)
    return np.maximum(raw, 0).astype(np.int32), valid


def full_window(t, rewind_count, spec: WindowSpec) -> tuple[np.ndarray, np.ndarray]:
    """All W slots of the windows for frames t: (indices int32 [..., W], mask bool [..., W])."""
    obs_idx, obs_valid = window_indices(t, spec)
    rew_idx, rew_valid = rewind_indices(t, rewind_count, spec)
    return np.concatenate([obs_idx, rew_idx], -1), np.concatenate([obs_valid, rew_valid], -1)


_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    x = (x + np.uint64(0x9E3779B97F4A7C15)) & _MASK64
    x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
    x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
    return x ^ (x >> np.uint64(31))


def uniform(seed: int, step: int, sample: np.ndarray, stream: int) -> np.ndarray:
    """Counter-based U[0, 1) for each sample id: a pure function of (seed, step, sample, stream)."""
    with np.errstate(over="ignore"):
        key = _splitmix64(np.asarray([seed & 0xFFFFFFFFFFFFFFFF], np.uint64))
        key = _splitmix64(key ^ np.uint64(step & 0xFFFFFFFFFFFFFFFF))
        key = _splitmix64(key ^ np.uint64(stream))
        bits = _splitmix64(key ^ np.asarray(sample, np.uint64))
    return (bits >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


# Independent random streams of one sample.
_FRAME, _REWIND, _REWIND_K, _PERTURB, _WRONG_TEXT = range(5)


class WindowSampler:
    """Draws training windows uniformly over all frames of a set of labelled episodes.

    `sample(step, batch_size)` returns numpy arrays of fixed shapes:
      episode [B] int32 (index into `episodes`), frame [B] int32 (t), indices [B, W] int32
      (frame index of each slot inside its episode), mask [B, W] bool, rewind_count [B] int32,
      stage [B, W] int32, tau [B, W] float32, progress [B, W] float32, text_id [B] int32
      (index into `texts`), perturbed [B] bool, protocol [B] int32 (index into `protocols`).
    """

    def __init__(
        self,
        episodes: Sequence[EpisodeLabels],
        spec: WindowSpec = WindowSpec(),
        *,
        seed: int = 0,
        protocols: Sequence[str] = ("sparse", "dense"),
        wrong_instructions: Sequence[str] = DEFAULT_WRONG_INSTRUCTIONS,
    ):
        if not episodes:
            raise SamplerError("the sampler needs at least one labelled episode")
        self.episodes = list(episodes)
        self.spec = spec
        self.seed = int(seed)
        self.protocols = tuple(protocols)
        for ep in self.episodes:
            if ep.protocol not in self.protocols:
                raise SamplerError(
                    f"episode {ep.episode_id!r} is labelled under protocol {ep.protocol!r}, "
                    f"not one of {self.protocols}"
                )
        tasks = sorted({ep.task for ep in self.episodes})
        # Tasks first, then the wrong-instruction pool: a wrong text for a sample is any text
        # but its own task, including the other tasks of a multi-task dataset.
        self.texts = tuple(tasks) + tuple(t for t in dict.fromkeys(wrong_instructions) if t not in tasks)
        if len(self.texts) < 2 and spec.perturb_prob > 0:
            raise SamplerError("language perturbation needs at least one wrong instruction")
        text_index = {t: i for i, t in enumerate(self.texts)}
        self._task_id = np.array([text_index[ep.task] for ep in self.episodes], np.int32)
        self._protocol_id = np.array([self.protocols.index(ep.protocol) for ep in self.episodes], np.int32)
        lengths = np.array([ep.num_frames for ep in self.episodes], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(lengths)])
        # All targets in one flat array, addressed by episode start + frame index.
        self._stage = np.concatenate([ep.stage for ep in self.episodes]).astype(np.int32)
        self._tau = np.concatenate([ep.tau for ep in self.episodes]).astype(np.float32)
        self._progress = np.concatenate([ep.progress for ep in self.episodes]).astype(np.float32)

    @property
    def num_frames(self) -> int:
        return int(self._starts[-1])

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, -(-self.num_frames // batch_size))

    def sample(self, step: int, batch_size: int, offset: int = 0) -> dict[str, np.ndarray]:
        """The global batch `step`; `offset`/`batch_size` select a slice of it (per-host loading)."""
        spec = self.spec
        ids = np.arange(offset, offset + batch_size, dtype=np.uint64)
        u = lambda stream: uniform(self.seed, step, ids, stream)  # noqa: E731
        flat = np.minimum((u(_FRAME) * self.num_frames).astype(np.int64), self.num_frames - 1)
        episode = np.searchsorted(self._starts, flat, side="right") - 1
        t = flat - self._starts[episode]

        do_rewind = u(_REWIND) < spec.rewind_prob
        k = 1 + np.minimum((u(_REWIND_K) * max(spec.max_rewind, 1)).astype(np.int64), spec.max_rewind - 1)
        k = np.where(do_rewind & (spec.max_rewind > 0), k, 0)
        indices, mask = full_window(t, k, spec)
        rewind_count = mask[:, 1 + spec.observation_steps :].sum(-1).astype(np.int32)

        flat_idx = self._starts[episode][:, None] + indices
        stage, tau, progress = self._stage[flat_idx], self._tau[flat_idx], self._progress[flat_idx]

        perturbed = u(_PERTURB) < spec.perturb_prob
        own = self._task_id[episode]
        wrong = np.minimum((u(_WRONG_TEXT) * (len(self.texts) - 1)).astype(np.int64), len(self.texts) - 2)
        wrong = wrong + (wrong >= own)  # skip the sample's own task
        text_id = np.where(perturbed, wrong, own).astype(np.int32)
        keep = ~perturbed[:, None]
        return {
            "episode": episode.astype(np.int32),
            "frame": t.astype(np.int32),
            "indices": indices,
            "mask": mask,
            "rewind_count": rewind_count,
            "stage": np.where(keep, stage, 0).astype(np.int32),
            "tau": np.where(keep, tau, 0.0).astype(np.float32),
            "progress": np.where(keep, progress, 0.0).astype(np.float32),
            "text_id": text_id,
            "perturbed": perturbed,
            "protocol": self._protocol_id[episode],
        }

    def episode_windows(self, episode: int, frames=None) -> dict[str, np.ndarray]:
        """Un-augmented windows (no rewind, true task text) for evaluation and labelling."""
        ep = self.episodes[episode]
        t = np.arange(ep.num_frames) if frames is None else np.asarray(frames, np.int64)
        if t.size and (t.min() < 0 or t.max() >= ep.num_frames):
            raise SamplerError(f"episode {ep.episode_id!r} has {ep.num_frames} frames; asked for frames outside it")
        indices, mask = full_window(t, np.zeros_like(t), self.spec)
        n = t.shape[0]
        return {
            "episode": np.full(n, episode, np.int32),
            "frame": t.astype(np.int32),
            "indices": indices,
            "mask": mask,
            "rewind_count": np.zeros(n, np.int32),
            "stage": ep.stage[indices],
            "tau": ep.tau[indices],
            "progress": ep.progress[indices],
            "text_id": np.full(n, self._task_id[episode], np.int32),
            "perturbed": np.zeros(n, bool),
            "protocol": np.full(n, self._protocol_id[episode], np.int32),
        }
