"""The in-memory episode: the one schema every data source produces and every writer consumes.

Simulated generators, the LeRobot importer and the RLDS/TFDS writer all exchange `Episode`
objects, so a dataset looks the same wherever it came from.  Frame indices in annotations are
inclusive and 0-based (see `sarm_jax.data.annotations`).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Mapping

import numpy as np

from sarm_jax.data.annotations import Subtask, as_subtasks

CAMERAS = ("top", "left_wrist", "right_wrist")
REQUIRED_CAMERA = "top"
PROTOCOLS = ("sparse", "dense")
# Extra per-frame arrays: lower-case names (they become RLDS observation feature names), not
# one of the fixed observation fields.
EXTRA_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
RESERVED_EXTRA_NAMES = ("joint_state", "action", "timestamp")
# The extra holding each frame's environment state (object poses and the task's goal: the env's
# `privileged` observation), which low-dimensional policies and state reward encoders read.
ENV_STATE_EXTRA = "environment_state"


class EpisodeError(ValueError):
    """An episode does not follow the schema; the message names the episode and the field."""


@dataclasses.dataclass
class Episode:
    """One demonstration or rollout.

    Per-step arrays share the leading length T.  `images` maps a camera name from `CAMERAS`
    to uint8 [T, H, W, 3]; the top camera is required.  `annotations` maps a protocol name
    ("sparse" or "dense") to that protocol's subtasks as `(name, start, end)`; an episode
    usually carries one protocol.  `mistakes` are inclusive `(start, end)` frame ranges of
    serious mistakes.  `tags` holds free strings such as source, operator_profile, outcome.
    `extras` maps a name to a finite float32 per-frame array [T, ...] (simulator state such as
    `qpos`, `qvel`, `environment_state`); floating inputs are cast to float32, others rejected.
    """

    episode_id: str
    task: str
    fps: float
    images: dict[str, np.ndarray]
    joint_state: np.ndarray  # float32 [T, S]
    action: np.ndarray  # float32 [T, A]
    timestamp: np.ndarray | None = None  # float32 [T]; defaults to t / fps
    annotations: dict[str, list[Subtask]] = dataclasses.field(default_factory=dict)
    mistakes: list[tuple[int, int]] = dataclasses.field(default_factory=list)
    tags: dict[str, str] = dataclasses.field(default_factory=dict)
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.joint_state = np.asarray(self.joint_state, np.float32)
        self.action = np.asarray(self.action, np.float32)
        if self.timestamp is None:
            self.timestamp = np.arange(len(self.joint_state), dtype=np.float32) / np.float32(self.fps)
        self.timestamp = np.asarray(self.timestamp, np.float32)
        self.annotations = {
            p: as_subtasks(s, trajectory=self.episode_id) for p, s in dict(self.annotations).items()
        }
        self.mistakes = [(int(a), int(b)) for a, b in self.mistakes]
        self.tags = {str(k): str(v) for k, v in dict(self.tags).items()}
        extras = {}
        for name, value in dict(self.extras).items():
            arr = np.asarray(value)
            if not np.issubdtype(arr.dtype, np.floating):
                raise EpisodeError(f"episode {self.episode_id!r}, field 'extras/{name}': expected a float array, "
                                   f"got dtype {arr.dtype}")
            extras[name] = arr.astype(np.float32, copy=False)
        self.extras = extras
        self.validate()

    @property
    def num_frames(self) -> int:
        return int(self.joint_state.shape[0])

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(c for c in CAMERAS if c in self.images)

    def validate(self) -> None:
        def fail(field, msg):
            raise EpisodeError(f"episode {self.episode_id!r}, field {field!r}: {msg}")

        if not self.task:
            fail("task", "task text is empty")
        if not (self.fps > 0):
            fail("fps", f"expected a positive frame rate, got {self.fps}")
        if self.joint_state.ndim != 2:
            fail("joint_state", f"expected [T, S], got shape {self.joint_state.shape}")
        t = self.num_frames
        if t < 1:
            fail("joint_state", "episode has no frames")
        if self.action.ndim != 2 or self.action.shape[0] != t:
            fail("action", f"expected [{t}, A], got shape {self.action.shape}")
        if self.timestamp.shape != (t,):
            fail("timestamp", f"expected [{t}], got shape {self.timestamp.shape}")
        if REQUIRED_CAMERA not in self.images:
            fail("images", f"the {REQUIRED_CAMERA!r} camera is required, got {sorted(self.images)}")
        for cam, frames in self.images.items():
            if cam not in CAMERAS:
                fail("images", f"unknown camera {cam!r}; expected one of {CAMERAS}")
            if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
                fail(f"images/{cam}", f"expected uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
            if frames.shape[0] != t:
                fail(f"images/{cam}", f"has {frames.shape[0]} frames but joint_state has {t}")
        for proto in self.annotations:
            if proto not in PROTOCOLS:
                fail("annotations", f"unknown protocol {proto!r}; expected one of {PROTOCOLS}")
        for a, b in self.mistakes:
            if not (0 <= a <= b < t):
                fail("mistakes", f"segment ({a}, {b}) is not inside [0, {t - 1}]")
        for name, arr in self.extras.items():
            if not isinstance(name, str) or not EXTRA_NAME_RE.match(name) or name in RESERVED_EXTRA_NAMES \
                    or name.startswith("image_"):
                fail("extras", f"bad extra name {name!r}: expected lower-case letters, digits and '_' starting "
                     f"with a letter, not one of {RESERVED_EXTRA_NAMES} nor image_*")
            if arr.ndim < 1 or arr.shape[0] != t:
                fail(f"extras/{name}", f"expected [{t}, ...] (one row per frame), got shape {arr.shape}")
            if arr.dtype != np.float32:
                fail(f"extras/{name}", f"expected float32, got {arr.dtype}")
            if not np.all(np.isfinite(arr)):
                bad = int(np.argwhere(~np.isfinite(arr))[0][0])
                fail(f"extras/{name}", f"has a non-finite value at frame {bad}")

    def make_frames_contiguous(self) -> "Episode":
        """Replace strided frame views (into a dataset record, say) by contiguous copies, in the
        thread or process that decoded the episode rather than in its consumer; returns self."""
        self.images = {c: np.ascontiguousarray(v) for c, v in self.images.items()}
        return self

    def metadata(self) -> Mapping[str, object]:
        """Everything but the per-step arrays (what a dataset index stores)."""
        return {
            "episode_id": self.episode_id,
            "task": self.task,
            "fps": float(self.fps),
            "num_frames": self.num_frames,
            "cameras": list(self.cameras),
            "annotations": {p: [tuple(s) for s in subs] for p, subs in self.annotations.items()},
            "mistakes": [list(m) for m in self.mistakes],
            "tags": dict(self.tags),
        }
