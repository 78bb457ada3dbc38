r"""Pixel reward-model training throughput on generated cube-lift data, part by part.

Command (one GPU, MuJoCo EGL rendering working; or the CPU at `--smoke` size):

  PYTHONPATH=. python experiments/benchmarks/pixel_train_throughput.py --workdir=/tmp/pix --steps=300

Generates (once) a small cube-lift sparse + dense set with `configs/sim_sarm.py`'s settings
(`--sparse`, `--dense` episodes; the step's cost does not depend on the episode count), builds
the model `configs/sim_sarm.py` trains (`--config_arg` picks its variant) and times, per step:

  sample   the host window sampler (`WindowSampler.sample`);
  gather   the host gather of frames, state and targets (`WindowInputs`);
  put      the host-to-device copy of the gathered batch;
  step     the jitted update alone, on one batch already on the device;
  loop     the training loop of `reward.train` as it runs (sample, gather, put, step);

each as ms/step and steps/s.  Figures, with machine and commit, are in RESULTS.md.
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

from sarm_jax import parallel
from sarm_jax.configlib import load_config
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.jobs.train_reward import prepare_dataset
from sarm_jax.reward.data import WindowInputs, load_reward_data
from sarm_jax.reward.model import RewardModel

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


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--config_arg", default="", help="configs/sim_sarm.py variant, e.g. 'unload'")
    ap.add_argument("--sparse", type=int, default=48)
    ap.add_argument("--dense", type=int, default=24)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=0, help="batch size (0: the config's)")
    ap.add_argument("--render_processes", type=int, default=2)
    args = ap.parse_args(argv)
    name = f"{REPO / 'configs/sim_sarm.py'}" + (f":{args.config_arg}" if args.config_arg else "")
    config = load_config(name)
    workdir = Path(args.workdir).resolve()
    for ds, n in (("sparse", args.sparse), ("dense", args.dense)):
        entry = config.data.datasets[ds]
        entry.generate.episodes = entry.generate.annotate = n
        entry.generate.render_processes = args.render_processes
        t0 = time.perf_counter()
        stats = prepare_dataset(entry, ds, workdir, 0) or {}
        print(f"dataset {ds}: {n} episodes ready in {time.perf_counter() - t0:.1f} s"
              + "".join(f", {k.split('/')[-1]} {v:.1f}" for k, v in stats.items()), flush=True)
    t0 = time.perf_counter()
    data = load_reward_data(config)
    print(f"labels and frame stores in {time.perf_counter() - t0:.1f} s", flush=True)
    batch_size = args.batch or int(config.train.batch_size)
    spec = WindowSpec.from_config(config.window)
    sampler = WindowSampler(data.train, spec, seed=0, protocols=data.protocol_names)
    model = RewardModel(config, data.protocols, data.proportions, sampler.texts, spec)
    inputs_fn = WindowInputs(data, data.train, sampler.texts, config.encoder.kind)
    mesh = parallel.make_mesh()
    example = inputs_fn(sampler.sample(0, batch_size))
    learner = parallel.replicate(model.create_learner(example, 10_000), mesh)
    update = jax.jit(lambda l, b: l.update(b), donate_argnums=0)
    n = args.steps
    host = [sampler.sample(i, batch_size) for i in range(8)]
    gathered = [inputs_fn(h) for h in host]
    nbytes = sum(np.asarray(v).nbytes for v in gathered[0].values())
    res = {
        "sample": _timed(lambda i: sampler.sample(i, batch_size), n),
        "gather": _timed(lambda i: inputs_fn(host[i % 8]), n),
        "put": _timed(lambda i: parallel.shard_batch(gathered[i % 8], mesh), n),
    }
    device_batch = parallel.shard_batch(gathered[0], mesh)
    state = {"l": learner}

    def one_step(i):
        state["l"], info = update(state["l"], device_batch)
        return info

    t0 = time.perf_counter()
    jax.block_until_ready(one_step(0))
    print(f"compiled the update in {time.perf_counter() - t0:.1f} s", flush=True)
    res["step"] = _timed(one_step, n)

    def loop_step(i):
        batch = inputs_fn(sampler.sample(i, batch_size))
        state["l"], info = update(state["l"], parallel.shard_batch(batch, mesh))
        return info

    res["loop"] = _timed(loop_step, n)
    print(f"{jax.devices()[0].device_kind}: batch {batch_size}, {nbytes / 1e6:.1f} MB per gathered batch, "
          f"{sampler.num_frames} train frames")
    for k, v in res.items():
        print(f"  {k:7s} {v * 1e3:8.3f} ms/step  {1 / v:9.1f} steps/s", flush=True)
    return res


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
