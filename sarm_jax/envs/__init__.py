"""MJX manipulation environments: cube-lift (the paper's RL task) and unload, scripted
demonstrators with automatic annotations, rendering and the simulated-dataset generator.

Tasks are built by name through `registry.load`; `make_env` is its keyword-argument form.
"""

from __future__ import annotations


def make_env(task: str, **overrides):
    """`make_env("cube_lift")` / `make_env("unload", n_cubes=2)`: `registry.load(task, config_overrides=overrides)`."""
    from sarm_jax.envs import registry

    return registry.load(task, config_overrides=overrides)
