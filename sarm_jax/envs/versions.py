"""The MuJoCo / MJX version check that `sarm_jax.envs.base` runs before it imports `mujoco.mjx`.

`mujoco` and `mujoco-mjx` are separate distributions whose releases move together: MJX reads
fields of the compiled `mujoco.MjModel`, so a pair with different minor versions may import
fine and then fail deep inside `mjx.put_model` (mujoco 4.1 with mujoco-mjx 3.17 raises
`AttributeError: ... 'geom_solmix'`).  Checking the installed distributions up front turns
that into one ImportError that names both versions and the fix.
"""

from __future__ import annotations

from importlib import metadata


def installed_version(dist: str) -> str | None:
    """The installed version of distribution `dist`, or None when it is not installed."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        if dist == "mujoco":  # a source build may lack distribution metadata
            try:
                import mujoco

                return getattr(mujoco, "__version__", None)
            except ImportError:
                return None
        return None


def _major_minor(version: str) -> tuple[str, ...]:
    return tuple(version.split(".")[:2])


def check_mujoco_versions() -> str:
    """Returns the shared version; raises ImportError unless mujoco and mujoco-mjx agree in major.minor."""
    mj, mjx = installed_version("mujoco"), installed_version("mujoco-mjx")
    if mj is not None and mjx is not None and _major_minor(mj) == _major_minor(mjx):
        return mj
    pin = mjx or mj or "X"
    raise ImportError(
        f"mujoco {mj or '(not installed)'} and mujoco-mjx {mjx or '(not installed)'} are installed, but MJX "
        "needs both at the same major.minor version (a mismatched pair fails in mjx.put_model); "
        f"install matching versions, e.g. `pip install -r requirements.lock` or "
        f"`pip install mujoco=={pin} mujoco-mjx=={pin}`"
    )
