"""The MuJoCo / MJX version check that `sarm_jax.envs.base` runs before it imports `mujoco.mjx`,
and that import itself (`import_mjx`), without the notes mujoco-mjx prints about its optional
NVIDIA Warp backend.

`mujoco` and `mujoco-mjx` are separate distributions whose releases move together: MJX reads
fields of the compiled `mujoco.MjModel`, so a pair with different minor versions may import
fine and then fail deep inside `mjx.put_model` (mujoco 4.1 with mujoco-mjx 3.17 raises
`AttributeError: ... 'geom_solmix'`).  Checking the installed distributions up front turns
that into one ImportError that names both versions and the fix.
"""

from __future__ import annotations

import contextlib
import io
import sys
from importlib import metadata

# mujoco-mjx prints these on import when NVIDIA Warp is not installed.  This project runs MJX's
# JAX backend only, so a missing Warp changes nothing and the lines only alarm users.
_WARP_NOTES = ("Failed to import warp:", "Failed to import mujoco_warp:")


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


def import_mjx():
    """`mujoco.mjx`, imported with its Warp notes dropped; anything else it prints is kept."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        from mujoco import mjx
    kept = [line for line in out.getvalue().splitlines(keepends=True) if not line.startswith(_WARP_NOTES)]
    sys.stdout.write("".join(kept))
    return mjx
