"""The cadence of a training loop, in the manner of big_vision's `u.itstime` and `u.chrono`: when
to log, evaluate, checkpoint and halt, the throughput between logs, and the logged history of
each member of a pack (the models or runs trained together, one workdir each).

The reward, policy and RL trainers (`reward.train`, `policy.train`, `rl.train`) all step
`for step in range(start, last_step(...))` and ask `itstime` after each step `done = step + 1`.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable, Collection, Sequence

import jax

from sarm_jax.fileio import atomic_write_json

HISTORY_FILE = "train_history.json"


def itstime(step: int, every: int, total: int = 0, at: Collection[int] = ()) -> bool:
    """Whether an action runs after step `step`: every `every` steps and after the last step
    `total` (`every` 0: neither), and after each step of `at`."""
    return bool(every and (step % every == 0 or step == total)) or step in at


def last_step(total: int, halt_after: int = -1) -> int:
    """Where the loop stops: `total`, or earlier at `halt_after` (> 0; the run resumes later)."""
    return min(total, halt_after) if halt_after > 0 else total


class Chrono:
    """Steps per second between logs.  The interval starts once the first dispatched step has
    run (so none includes compilation) and restarts after each log (with its evaluation and
    save), so the rate is of training alone."""

    def __init__(self):
        self.mark: tuple[int, float] | None = None

    def started(self, done: int, info) -> None:
        """Called after every step; on the first, waits for it and starts the clock."""
        if self.mark is None:
            jax.block_until_ready(info)
            self.mark = (done, time.time())

    def steps_per_s(self, done: int) -> float | None:
        """The rate since the mark, or None at the mark itself (the first step run)."""
        if done <= self.mark[0]:
            return None
        return (done - self.mark[0]) / max(1e-9, time.time() - self.mark[1])

    def restart(self, done: int) -> None:
        self.mark = (done, time.time())


def history_until(path: Path, step: int) -> list[dict]:
    """The logged history of an earlier run of this workdir, up to the step it resumes from."""
    history = json.loads(path.read_text()) if path.exists() and step else []
    return [h for h in history if h["step"] <= step]


class PackLog:
    """Each member's logged history: tensorboard scalars, and `train_history.json` (written at
    each checkpoint and at the end), continued from an earlier run up to step `start`."""

    def __init__(self, workdirs: Sequence[Path], start: int):
        from tensorboardX import SummaryWriter

        self.paths = [Path(w) / HISTORY_FILE for w in workdirs]
        self.histories = [history_until(p, start) for p in self.paths]
        self.writers = [SummaryWriter(str(Path(w) / "tensorboard")) for w in workdirs]

    def record(self, done: int, per_member: dict, extra: Callable[[int], dict],
               error: Callable[[int, dict], Exception]) -> None:
        """Logs step `done`: member k's scalars (`per_member[key][k]`, host arrays), then
        `extra(k)`.  Non-finite scalars close the writers and raise `error(k, scalars)`."""
        for k, (writer, history) in enumerate(zip(self.writers, self.histories)):
            scalars = {key: float(v[k]) for key, v in per_member.items()}
            if not all(math.isfinite(v) for v in scalars.values()):
                self.close()
                raise error(k, scalars)
            entry = {"step": done, **scalars, **extra(k)}
            for key, v in entry.items():
                if key != "step":
                    writer.add_scalar(key, v, done)
            history.append(entry)

    def save(self, k: int) -> None:
        atomic_write_json(self.paths[k], self.histories[k])

    def close(self) -> None:
        for writer in self.writers:
            writer.close()
