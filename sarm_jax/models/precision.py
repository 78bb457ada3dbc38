"""The compute dtype that a model config's `model.dtype` names, for reward models and policies."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sarm_jax.configlib import ConfigError


def compute_dtype(name: str):
    """`model.dtype`: "auto" (bfloat16 on GPUs, float32 elsewhere), "float32" or "bfloat16"."""
    if name == "auto":
        return jnp.bfloat16 if jax.default_backend() == "gpu" else jnp.float32
    if name not in ("float32", "bfloat16"):
        raise ConfigError(f"model.dtype must be 'auto', 'float32' or 'bfloat16', got {name!r}")
    return jnp.dtype(name)
