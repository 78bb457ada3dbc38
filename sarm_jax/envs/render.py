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


def _check(env, qpos: np.ndarray, cameras: Sequence[str]) -> np.ndarray:
    qpos = np.asarray(qpos, np.float64)
    nq = env.mj_model.nq
    if qpos.ndim != 2 or qpos.shape[1] != nq:
        raise ValueError(f"qpos must be [N, {nq}] for this scene, got shape {qpos.shape}")
    unknown = [c for c in cameras if CAMERA_NAMES.get(c, c) not in ("top", "wrist")]
    if unknown:
        raise ValueError(f"unknown cameras {unknown}; expected some of {sorted(CAMERA_NAMES)}")
    return qpos


class RenderPool:
    """Renders batches of `env`'s states in `processes` worker processes kept for the pool's
    life (each makes its GL context and scene once), in the background: `submit(qpos)` returns
    a function that waits for the frames, so a generator simulates the next batch meanwhile.
    With one process, or a batch of one chunk, the frames are rendered here, on `submit`."""

    def __init__(self, env, cameras: Sequence[str] = ("top",), size: int = 224, processes: int = 1,
                 chunk: int = 64):
        from sarm_jax.envs import scene

        self.env, self.cameras, self.chunk = env, tuple(cameras), int(chunk)
        self._xml = scene.scene_xml(dataclasses.replace(env.scene_config, offscreen_size=max(size, 64)))
        self._size, self._processes = int(size), int(processes)
        self._pool = None
        self._local = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool = None
        if self._local is not None:
            self._local[2].close()
            self._local = None

    def submit(self, qpos: np.ndarray):
        qpos = _check(self.env, qpos, self.cameras)
        if self._processes <= 1 or len(qpos) <= self.chunk:
            if self._local is None:
                self._local = _make(self._xml, self._size)
            frames = _render_chunk(*self._local, qpos, self.cameras)
            return lambda: frames
        if self._pool is None:
            self._pool = mp.get_context("spawn").Pool(self._processes, initializer=_init_worker,
                                                      initargs=(self._xml, self._size))
        pieces = [qpos[i : i + self.chunk] for i in range(0, len(qpos), self.chunk)]
        job = self._pool.map_async(_work, [(p, self.cameras) for p in pieces])

        def frames():
            parts = job.get()
            return {c: np.concatenate([p[c] for p in parts]) for c in self.cameras}
        return frames


def render_qpos(env, qpos: np.ndarray, cameras: Sequence[str] = ("top",), size: int = 224,
                processes: int = 1, chunk: int = 64) -> dict[str, np.ndarray]:
    """uint8 [N, size, size, 3] per camera for qpos [N, nq] of `env`'s scene."""
    with RenderPool(env, cameras, size, processes, chunk) as pool:
        return pool.submit(qpos)()
