"""Throughput of the MJX manipulation tasks: physics steps/s and control steps/s, and rendering.

Commands (one GPU for the physics; the project installed with its GPU extra,
`pip install -e '.[cuda]'`):

    python experiments/benchmarks/env_throughput.py                       # all tasks, 1/1024/8192 worlds
    python experiments/benchmarks/env_throughput.py --tasks=cube_lift --worlds=8192 --steps=100
    python experiments/benchmarks/env_throughput.py --render_only --render_size=224

For each task and world count B it jits `AutoReset(env, B).step` inside a `lax.scan` of
`--steps` control steps (actions: the home pose plus a fresh random joint perturbation per step,
so arms move and contacts change) and reports, after one warm-up call, the best of `--repeats`
timed calls:
    physics steps/s = B * steps * n_substeps / seconds;  control steps/s = B * steps / seconds.
`--raw` also times bare `mjx.step` (no task logic) for reference.  Rendering: MuJoCo's
`Renderer` on the CPU through `sarm_jax.envs.render` (needs MUJOCO_GL=egl and a GL driver),
frames/s in one process and in `--render_procs` processes.

Measured figures, with their machine, command and commit, are in
experiments/benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
if any(a.startswith("--render") for a in sys.argv[1:]):
    # MuJoCo picks its GL backend at first import: EGL for headless rendering.
    os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from sarm_jax.envs import make_env  # noqa: E402
from sarm_jax.envs.wrappers import AutoReset  # noqa: E402


def bench_task(task: str, worlds: int, steps: int, repeats: int, overrides: dict) -> dict:
    env = make_env(task, **overrides)
    batch = AutoReset(env, worlds)
    home = env.home_action

    def run(state, rng):
        def body(carry, _):
            state, rng = carry
            rng, k = jax.random.split(rng)
            noise = 0.15 * jax.random.normal(k, (worlds, 7)) * jnp.array([1, 1, 1, 1, 1, 1, 0.2])
            state = batch.step(state, home + noise)
            return (state, rng), state.reward.sum()

        (state, rng), rew = jax.lax.scan(body, (state, rng), None, length=steps)
        return state, rng, rew.sum()

    run = jax.jit(run, donate_argnums=(0,))
    state = jax.jit(batch.reset)(jax.random.key(0))
    rng = jax.random.key(1)
    t0 = time.perf_counter()
    state, rng, r = run(state, rng)
    jax.block_until_ready(r)
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, rng, r = run(state, rng)
        jax.block_until_ready(r)
        best = min(best, time.perf_counter() - t0)
    ctrl = worlds * steps / best
    return {
        "task": task, "worlds": worlds, "first_call_s": compile_s, "seconds": best,
        "control_steps_per_s": ctrl, "physics_steps_per_s": ctrl * env.n_substeps,
        "finite": bool(np.all(np.isfinite(np.asarray(state.data.qpos)))),
    }


def bench_raw(task: str, worlds: int, steps: int, repeats: int, overrides: dict) -> dict:
    env = make_env(task, **overrides)
    m = env.mjx_model
    data = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), worlds)).data

    def run(d):
        def body(d, _):
            return jax.vmap(lambda x: mjx.step(m, x))(d), None

        d, _ = jax.lax.scan(body, d, None, length=steps * env.n_substeps)
        return d

    run = jax.jit(run)
    d = run(data)
    jax.block_until_ready(d.qpos)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        d = run(d)
        jax.block_until_ready(d.qpos)
        best = min(best, time.perf_counter() - t0)
    return {"task": task + " (bare mjx.step)", "worlds": worlds, "physics_steps_per_s": worlds * steps * env.n_substeps / best}


def bench_render(size: int, frames: int, procs: int) -> list[dict]:
    from sarm_jax.envs import render

    env = make_env("cube_lift")
    qpos = np.asarray(jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 8)).data.qpos)
    qpos = np.repeat(qpos, max(1, frames // 8), axis=0)
    out = []
    for n in sorted({1, procs}):
        t0 = time.perf_counter()
        imgs = render.render_qpos(env, qpos, cameras=("top",), size=size, processes=n)
        dt = time.perf_counter() - t0
        out.append({"render": f"top {size}x{size}", "processes": n, "frames": len(qpos),
                    "frames_per_s": len(qpos) / dt, "mean_pixel": float(imgs["top"].mean())})
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="cube_lift,unload")
    p.add_argument("--worlds", default="1,1024,8192")
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--raw", action="store_true", help="also time bare mjx.step")
    p.add_argument("--iterations", type=int, default=None, help="override solver iterations")
    p.add_argument("--ls_iterations", type=int, default=None)
    p.add_argument("--render", action="store_true", help="also measure CPU rendering")
    p.add_argument("--render_only", action="store_true")
    p.add_argument("--render_size", type=int, default=224)
    p.add_argument("--render_frames", type=int, default=256)
    p.add_argument("--render_procs", type=int, default=os.cpu_count() or 1)
    a = p.parse_args(argv)
    print(f"jax {jax.__version__}, devices {jax.devices()}", flush=True)
    overrides = {k: v for k, v in (("iterations", a.iterations), ("ls_iterations", a.ls_iterations)) if v is not None}
    if not a.render_only:
        for task in a.tasks.split(","):
            for w in (int(x) for x in a.worlds.split(",")):
                r = bench_task(task, w, a.steps, a.repeats, overrides)
                print(f"{r['task']:10s} worlds={w:6d}  physics steps/s={r['physics_steps_per_s']:14,.0f}  "
                      f"control steps/s={r['control_steps_per_s']:12,.0f}  (first call {r['first_call_s']:.1f} s, "
                      f"finite={r['finite']}) {overrides or ''}", flush=True)
                if a.raw:
                    r = bench_raw(task, w, max(1, a.steps // 5), a.repeats, overrides)
                    print(f"{r['task']:10s} worlds={w:6d}  physics steps/s={r['physics_steps_per_s']:14,.0f}", flush=True)
    if a.render or a.render_only:
        try:
            for r in bench_render(a.render_size, a.render_frames, a.render_procs):
                print(f"render {r['render']} processes={r['processes']}  frames/s={r['frames_per_s']:.1f} "
                      f"({r['frames']} frames, mean pixel {r['mean_pixel']:.1f})", flush=True)
        except Exception as e:  # report, do not hide: rendering needs a GL driver
            print(f"render unavailable: {type(e).__name__}: {e}", flush=True)


if __name__ == "__main__":
    main()
