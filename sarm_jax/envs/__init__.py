"""MJX manipulation environments: cube-lift (the paper's RL task) and unload, scripted
demonstrators with automatic annotations, rendering and the simulated-dataset generator."""

from __future__ import annotations


def make_env(task: str, **overrides):
    """`make_env("cube_lift")` / `make_env("unload", n_cubes=2)`: the task with config overrides."""
    from sarm_jax.envs import cube_lift, unload

    tasks = {"cube_lift": cube_lift, "unload": unload}
    if task not in tasks:
        raise ValueError(f"unknown task {task!r}; expected one of {sorted(tasks)}")
    module = tasks[task]
    config = module.default_config()
    for key, value in overrides.items():
        if key not in config:
            raise ValueError(f"task {task!r} has no config field {key!r} (fields: {sorted(config.keys())})")
        config[key] = value
    return module.CubeLift(config) if task == "cube_lift" else module.Unload(config)
