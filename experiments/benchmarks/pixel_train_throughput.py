r"""Pixel reward-model training throughput on generated cube-lift data, part by part.

Command (one GPU, MuJoCo EGL rendering working; or the CPU at a tiny size):

  PYTHONPATH=. python experiments/benchmarks/pixel_train_throughput.py --workdir=/tmp/pix --steps=200 --seeds=5

Generates (once) a small cube-lift sparse + dense set with `configs/sim_sarm.py`'s settings
(`--sparse`, `--dense` episodes; the step's cost does not depend on the episode count), builds
the model `configs/sim_sarm.py` trains (`--config_arg` picks its variant) and times, per step:

  sample             the host window sampler (`WindowSampler.sample`);
  gather             the host gather of frames, state and targets (`WindowInputs` on the host);
  put                the host-to-device copy of the gathered batch;
  loop_host_gather   the loop with all three (how training ran before the stores moved to
                     the device);
  step_device_xM     the jitted step of M models trained together (`reward.train.training_step`),
                     gathering from the stores on the device, on one batch of indices;
  loop_device_xM     the training loop as it runs: sample, send the indices, step;

as ms/step and steps/s, then the device loops against the host-gather loop, and M models'
wall time against one's.  Figures, with machine and commit, are in RESULTS.md.
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import ml_collections
import numpy as np

from experiments.benchmarks.args import int_list
from sarm_jax import parallel, profiling
from sarm_jax.configlib import load_config
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.envs.datasets import generate_if_missing, generated_path
from sarm_jax.reward.data import WindowInputs, hold_on_device, load_reward_data
from sarm_jax.reward.model import RewardModel
from sarm_jax.reward.train import training_step

REPO = Path(__file__).resolve().parents[2]


def _timed(fn, n: int) -> float:
    """Seconds per call of `fn` over `n` calls (its result blocked on)."""
    out = fn(0)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for i in range(n):
        out = fn(i + 1)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / n


def _args(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--config_arg", default="", help="configs/sim_sarm.py variant, e.g. 'unload'")
    ap.add_argument("--sparse", type=int, default=48)
    ap.add_argument("--dense", type=int, default=24)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=0, help="batch size (0: the config's)")
    ap.add_argument("--render_processes", type=int, default=2)
    ap.add_argument("--sim_threads", type=int, default=2)
    ap.add_argument("--seeds", type=int_list, default=(5,), help="models trained together, e.g. 1,5")
    ap.add_argument("--profile", default="", help="directory for a jax.profiler trace of the 1-model device step")
    return ap.parse_args(argv)


def _generate(config, args, workdir: Path) -> None:
    """The benchmark's datasets, resized, generated if missing; `config` names their paths."""
    for ds, n in (("sparse", args.sparse), ("dense", args.dense)):
        entry = config.data.datasets[ds]
        entry.generate.episodes = entry.generate.annotate = n
        entry.generate.render_processes = args.render_processes
        entry.generate.sim_threads = args.sim_threads
        t0 = time.perf_counter()
        path = generated_path(entry, ds, workdir)
        stats = generate_if_missing(entry, ds, path, 0) or {}
        entry.path = str(path)  # what load_reward_data reads
        print(f"dataset {ds}: {n} episodes ready in {time.perf_counter() - t0:.1f} s"
              + "".join(f", {k.split('/')[-1]} {v:.1f}" for k, v in stats.items()), flush=True)


def _device_loops(args, config, data, samplers, learners, mesh, batch_size: int, res: dict) -> None:
    """The device-gather step and loop of 1 and `args.seeds` models, timed into `res`."""
    t0 = time.perf_counter()
    config.data.device_memory_fraction = 0.5
    assert hold_on_device(config, data, sharding=parallel.replicated(mesh))
    print(f"stores on the device in {time.perf_counter() - t0:.1f} s", flush=True)
    inputs = WindowInputs(data, data.train, samplers[0].texts, config.encoder.kind)
    state, n = {}, args.steps
    for m in sorted({1, *args.seeds}):
        step, tables, next_batch = training_step(inputs, samplers[:m], batch_size, 0)
        state["l"] = parallel.replicate(parallel.stack(learners[:m]), mesh)
        fixed = parallel.shard_batch(next_batch(0), mesh, 1)

        def device_loop(i, step=step, tables=tables, next_batch=next_batch):
            state["l"], info = step(state["l"], tables, parallel.shard_batch(next_batch(i), mesh, 1))
            return info

        def device_step(i, step=step, tables=tables, fixed=fixed):
            state["l"], info = step(state["l"], tables, fixed)
            return info

        t0 = time.perf_counter()
        jax.block_until_ready(device_loop(0))
        print(f"compiled the device-gather update of {m} model(s) in {time.perf_counter() - t0:.1f} s", flush=True)
        res[f"step_device_x{m}"] = _timed(device_step, n)
        res[f"loop_device_x{m}"] = _timed(device_loop, n)
        if args.profile and m == 1:
            with jax.profiler.trace(args.profile, create_perfetto_trace=True):
                jax.block_until_ready([device_step(i) for i in range(5)])
            hlo = step.lower(state["l"], tables, fixed).compile().as_text()
            for summary in profiling.summarize_trace(args.profile, hlo_text=hlo):
                print(summary.report(steps=5, ops=30), flush=True)
        del state["l"]


def main(argv=None) -> dict:
    args = _args(argv)
    name = f"{REPO / 'configs/sim_sarm.py'}" + (f":{args.config_arg}" if args.config_arg else "")
    config = load_config(name)
    _generate(config, args, Path(args.workdir).resolve())
    t0 = time.perf_counter()
    config.data.device_memory_fraction = 0.0  # the host path first; held below
    data = load_reward_data(config)
    print(f"labels and frame stores in {time.perf_counter() - t0:.1f} s", flush=True)
    batch_size = args.batch or int(config.train.batch_size)
    spec = WindowSpec.from_config(config.window)
    mesh = parallel.make_mesh()
    seeds = max([1, *args.seeds])
    configs = []
    for k in range(seeds):
        c = ml_collections.ConfigDict(config.to_dict())
        c.seed = k
        configs.append(c)
    samplers = [WindowSampler(data.train, spec, seed=k, protocols=data.protocol_names) for k in range(seeds)]
    texts = samplers[0].texts
    models = [RewardModel(c, data.protocols, data.proportions, texts, spec) for c in configs]
    host_inputs = WindowInputs(data, data.train, texts, config.encoder.kind)
    assert not host_inputs.on_device
    example = host_inputs(samplers[0].sample(0, batch_size))
    learners = [m.create_learner(example, 10_000) for m in models]
    n = args.steps
    host = [samplers[0].sample(i, batch_size) for i in range(8)]
    gathered = [host_inputs(h) for h in host]
    nbytes = sum(np.asarray(v).nbytes for v in gathered[0].values())
    res = {
        "sample": _timed(lambda i: samplers[0].sample(i, batch_size), n),
        "gather": _timed(lambda i: host_inputs(host[i % 8]), n),
        "put": _timed(lambda i: parallel.shard_batch(gathered[i % 8], mesh), n),
    }
    # Today's loop before the stores moved to the device: host gather, copy, un-stacked step.
    update = jax.jit(lambda l, b: l.update(b), donate_argnums=0)
    state = {"l": parallel.replicate(models[0].create_learner(example, 10_000), mesh)}  # donated below

    def host_loop(i):
        batch = host_inputs(samplers[0].sample(i, batch_size))
        state["l"], info = update(state["l"], parallel.shard_batch(batch, mesh))
        return info

    t0 = time.perf_counter()
    jax.block_until_ready(host_loop(0))
    print(f"compiled the host-gather update in {time.perf_counter() - t0:.1f} s", flush=True)
    res["loop_host_gather"] = _timed(host_loop, n)
    del state["l"]
    _device_loops(args, config, data, samplers, learners, mesh, batch_size, res)
    print(f"{jax.devices()[0].device_kind}: batch {batch_size}, {nbytes / 1e6:.1f} MB per gathered batch, "
          f"{samplers[0].num_frames} train frames, {data.device.nbytes / 1e9:.2f} GB on the device")
    for k, v in res.items():
        print(f"  {k:20s} {v * 1e3:8.3f} ms/step  {1 / v:9.1f} steps/s", flush=True)
    base = res["loop_host_gather"]
    for m in sorted({1, *args.seeds}):
        print(f"  {m} model(s) on the device: {base / res[f'loop_device_x{m}']:.2f}x the host-gather loop's steps/s, "
              f"{res[f'loop_device_x{m}'] / res['loop_device_x1']:.2f}x the wall time of one model", flush=True)
    return res


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
