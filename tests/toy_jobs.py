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
