"""Task registry (mujoco_playground style): task name -> (env class, default config).

    from sarm_jax.envs import registry
    registry.ALL_ENVS                                  # ("cube_lift", "unload")
    cfg = registry.get_default_config("unload")        # a fresh ConfigDict to edit
    env = registry.load("unload", config_overrides={"n_cubes": 2})

`load` rejects an unknown task or config field with a ValueError that lists the valid ones, so
a typo in a sweep or a dataset spec fails at construction instead of being silently ignored.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import ml_collections

from sarm_jax.envs import cube_lift, unload
from sarm_jax.envs.base import ManipulationEnv

_ENVS: dict[str, tuple[type[ManipulationEnv], Callable[[], ml_collections.ConfigDict]]] = {
    "cube_lift": (cube_lift.CubeLift, cube_lift.default_config),
    "unload": (unload.Unload, unload.default_config),
}
ALL_ENVS: tuple[str, ...] = tuple(_ENVS)


def _entry(name: str):
    if name not in _ENVS:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(_ENVS)}")
    return _ENVS[name]


def get_default_config(name: str) -> ml_collections.ConfigDict:
    """A fresh copy of task `name`'s default config."""
    return _entry(name)[1]()


def load(name: str, config: ml_collections.ConfigDict | None = None,
         config_overrides: Mapping[str, Any] | None = None) -> ManipulationEnv:
    """Task `name` built from `config` (default: its default config) with `config_overrides` applied."""
    cls, default = _entry(name)
    config = default() if config is None else config.copy_and_resolve_references()
    for key, value in (config_overrides or {}).items():
        if key not in config:
            raise ValueError(f"task {name!r} has no config field {key!r} (fields: {sorted(config.keys())})")
        config[key] = value
    return cls(config)
