"""Jobs for testing launch.py's dispatch and sweeps (imported by name from configs in tmp dirs)."""

import json
from pathlib import Path


def quadratic(config, workdir):
    if config.x < 0:
        raise ValueError("x must be >= 0")
    Path(workdir, "calls.txt").open("a").write("called\n")
    return {"loss": float((config.x - 3) ** 2), "x": config.x, "tag": config.opt.tag}


def read_own_config(config, workdir):
    return {"seen": json.loads(Path(workdir, "config.json").read_text())["x"]}


def diverged(config, workdir):
    return {"loss": float("nan"), "steps": 3}


def interruptible(config, workdir):
    """Saves 'checkpoints' at steps 2 and 5 (the bare step directories Orbax writes, and an
    unfinished save), says so in ready.txt, then waits for the test's Ctrl-C."""
    import time

    for name in ("2", "5", "6.orbax-checkpoint-tmp-1"):
        Path(workdir, "checkpoints", name).mkdir(parents=True)
    Path(workdir, "ready.txt").write_text("ready\n")
    # Short sleeps: a process-directed SIGINT may land on the process's other thread, and then
    # Python raises KeyboardInterrupt only when the main thread next runs, not inside one long sleep.
    end = time.monotonic() + 120
    while time.monotonic() < end:
        time.sleep(0.05)
