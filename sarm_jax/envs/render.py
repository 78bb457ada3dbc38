"""RGB frames of the scene's cameras with MuJoCo's `Renderer` (OpenGL through EGL, on the CPU).

MJX states carry everything a frame needs in `qpos`, so a batch of states (or a recorded
rollout) is rendered by copying each `qpos` into an `MjData`, running forward kinematics and
rendering the named cameras.  `processes > 1` spreads the frames over worker processes (spawned,
each with its own GL context), which is what scales on the multi-core CPU machines.

Headless machines, the GPU hosts among them, often lack EGL: `make system-deps` installs Mesa's
(libegl1, libgl1-mesa-dri).  Set `MUJOCO_GL=egl` before MuJoCo is first imported (this module
does so if it is unset).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
from typing import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

CAMERA_NAMES = {"top": "top", "left_wrist": "wrist"}  # Episode camera key -> MJCF camera


class RenderError(RuntimeError):
    """The renderer could not be created (no GL driver, wrong MUJOCO_GL)."""


_WORKER: dict = {}


def _make(xml: str, size: int):
    model = mujoco.MjModel.from_xml_string(xml)
    try:
        renderer = mujoco.Renderer(model, height=size, width=size)
    except Exception as e:  # mujoco raises several types for a missing GL context
        raise RenderError(
            f"cannot create a {size}x{size} MuJoCo renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {e}"
        ) from e
    return model, mujoco.MjData(model), renderer


def _render_chunk(model, data, renderer, qpos: np.ndarray, cameras: Sequence[str]) -> dict[str, np.ndarray]:
    out = {c: np.empty((len(qpos), renderer.height, renderer.width, 3), np.uint8) for c in cameras}
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        data.qvel[:] = 0
        mujoco.mj_forward(model, data)
        for c in cameras:
            renderer.update_scene(data, camera=CAMERA_NAMES.get(c, c))
            out[c][i] = renderer.render()
    return out


def _init_worker(xml: str, size: int):
    # Ctrl-C reaches the whole process group: left to the parent, it ends the pool (Pool's
    # context exit terminates the workers) without one traceback per worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER["ctx"] = _make(xml, size)


def _work(args):
    qpos, cameras = args
    model, data, renderer = _WORKER["ctx"]
    return _render_chunk(model, data, renderer, qpos, cameras)


def render_qpos(env, qpos: np.ndarray, cameras: Sequence[str] = ("top",), size: int = 224,
                processes: int = 1, chunk: int = 64) -> dict[str, np.ndarray]:
    """uint8 [N, size, size, 3] per camera for qpos [N, nq] of `env`'s scene."""
    from sarm_jax.envs import scene

    qpos = np.asarray(qpos, np.float64)
    nq = env.mj_model.nq
    if qpos.ndim != 2 or qpos.shape[1] != nq:
        raise ValueError(f"qpos must be [N, {nq}] for this scene, got shape {qpos.shape}")
    unknown = [c for c in cameras if CAMERA_NAMES.get(c, c) not in ("top", "wrist")]
    if unknown:
        raise ValueError(f"unknown cameras {unknown}; expected some of {sorted(CAMERA_NAMES)}")
    xml = scene.scene_xml(dataclasses.replace(env.scene_config, offscreen_size=max(size, 64)))
    if processes <= 1 or len(qpos) <= chunk:
        model, data, renderer = _make(xml, size)
        try:
            return _render_chunk(model, data, renderer, qpos, cameras)
        finally:
            renderer.close()
    pieces = [qpos[i : i + chunk] for i in range(0, len(qpos), chunk)]
    ctx = mp.get_context("spawn")
    with ctx.Pool(processes, initializer=_init_worker, initargs=(xml, size)) as pool:
        parts = pool.map(_work, [(p, tuple(cameras)) for p in pieces])
    return {c: np.concatenate([p[c] for p in parts]) for c in cameras}
