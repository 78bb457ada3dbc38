r"""SARM training throughput from cached embeddings: samples/s of the jitted AdamW step.

Command (one GPU; the project installed with its GPU extra, `pip install -e '.[cuda]'`):

  PYTHONPATH=. python experiments/benchmarks/sarm_train_throughput.py --batch=64 --steps=300

The target is at least 10,000 samples/s at batch 64 with the paper's size on one H100/H200.
Measured figures, with their machine, command and commit, are in
experiments/benchmarks/RESULTS.md.

What it measures: the training step of `RewardModel.create_learner` at the paper's size by
default: two SARM models of 8 layers x 768 (about 59M parameters each), windows of 9 + 4 slots,
the top camera (512-d CLIP embeddings) plus joint state, twin heads (5 and 8 stages), AdamW
(a bfloat16 first moment where the model computes in bfloat16), and the backend's path
(on GPUs fused backbones with packed storage).  Inputs are random: the step's cost does not
depend on their values.  Each batch size is compiled, then `--steps` steps are timed and one
line is printed: samples/s, ms/step, compile time, the configuration, and the step-0 loss and
gradient norm (every configuration starts from the same parameters and batch).

Options (`--help` lists all):
  --batch=64,256,1024   batch sizes, one configuration each
  --steps=N             timed steps per configuration (after compilation)
  --layers, --d_model   model size (8 x 768: the paper's; heads of 64, MLP 4x)
  --dtype               compute dtype (bfloat16 by default)
  --dropout, --gt_prob  dropout rate and stage-conditioning ground-truth probability
  --fused=auto|0|1      the backbones' path: auto takes the backend's (fused on GPUs)
  --profile=DIR         also records `--profile_steps` steps of each configuration with
                        jax.profiler and prints the device's busy fraction, the kernels per
                        step, the costliest kernel families and the costliest model operations.
"""

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax import parallel, profiling
from sarm_jax.reward.model import on_gpu
from sarm_jax.reward.sarm_learner import SARMLearner, count_params, make_optimizer, pad_priors


def random_batch(rng, b, w=13, cams=1, embed=512, state_dim=14):
    return {
        "frames": rng.normal(size=(b, w, cams, embed)).astype(np.float32),
        "text": rng.normal(size=(b, embed)).astype(np.float32),
        "state": rng.normal(size=(b, w, state_dim)).astype(np.float32),
        "mask": rng.random((b, w)) < 0.9,
        "protocol": rng.integers(0, 2, b).astype(np.int32),
        "stage": rng.integers(0, 5, (b, w)).astype(np.int32),
        "tau": rng.random((b, w)).astype(np.float32),
        "progress": rng.random((b, w)).astype(np.float32),
    }


def make_learner(args, batch, fused: bool) -> SARMLearner:
    """The learner `RewardModel.create_learner` builds for these sizes."""
    dtype = jnp.dtype(args.dtype)
    backbone = dict(d_model=args.d_model, num_layers=args.layers, num_heads=max(1, args.d_model // 64),
                    mlp_dim=4 * args.d_model, dropout=args.dropout, dtype=dtype)
    tx = make_optimizer(5e-5, 1e-3, 10_000, 100, 1.0, mu_dtype=jnp.bfloat16 if dtype == jnp.bfloat16 else None)
    return SARMLearner.create(jax.random.PRNGKey(0), batch, [5, 8], pad_priors([np.full(5, 0.2), np.full(8, 0.125)]),
                              backbone, tx, gt_stage_prob=args.gt_prob, fused=fused)


def run_config(args, mesh, b: int, fused: bool) -> tuple[float, tuple[float, float]]:
    batch = random_batch(np.random.default_rng(0), b)
    learner = parallel.replicate(make_learner(args, batch, fused), mesh)
    step = jax.jit(lambda l, bt: l.update(bt), donate_argnums=0)
    data = parallel.shard_batch(batch, mesh)
    t0 = time.perf_counter()
    learner, info = step(learner, data)
    jax.block_until_ready(info)
    compile_s = time.perf_counter() - t0
    step0 = (float(info["loss"]), float(info["grad_norm"]))
    for _ in range(3):
        learner, info = step(learner, data)
    jax.block_until_ready(info)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        learner, info = step(learner, data)
    jax.block_until_ready(info)
    dt = time.perf_counter() - t0
    n = args.steps * b
    print(f"batch {b:5d}: {n / dt:10.0f} samples/s  ({dt / args.steps * 1e3:.2f} ms/step, compile {compile_s:.1f}s, "
          f"params/model {count_params(learner.param_tree()['stage']) / 1e6:.1f}M, fused {fused}, "
          f"dtype {args.dtype}, dropout {args.dropout}, gt_prob {args.gt_prob}; "
          f"step-0 loss {step0[0]:.5f} grad norm {step0[1]:.5f})", flush=True)
    if args.profile:
        logdir = os.path.join(args.profile, f"b{b}_fused{int(fused)}")
        with jax.profiler.trace(logdir, create_perfetto_trace=True):
            for _ in range(args.profile_steps):
                learner, info = step(learner, data)
            jax.block_until_ready(info)
        hlo = step.lower(learner, data).compile().as_text()  # the executable just run (cached)
        for summary in profiling.summarize_trace(logdir, hlo_text=hlo):
            print(summary.report(steps=args.profile_steps, ops=30), flush=True)
    return n / dt, step0


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", default="64,256,1024", help="batch sizes, comma-separated")
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--d_model", type=int, default=768, help="width (heads of 64, MLP 4x); 768 is the paper's")
    ap.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"))
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--dropout", type=float, default=0.1)
    ap.add_argument("--gt_prob", type=float, default=0.75, help="stage_conditioning_gt_prob (1: no stage pre-pass)")
    ap.add_argument("--fused", default="auto", choices=("auto", "0", "1"),
                    help="auto: the backend's training path (fused on GPUs); 0/1 to force one")
    ap.add_argument("--profile", default="", help="directory for jax.profiler traces (one per configuration)")
    ap.add_argument("--profile_steps", type=int, default=5)
    args = ap.parse_args(argv)
    try:
        args.batch = [int(x) for x in args.batch.split(",")]
    except ValueError:
        ap.error(f"--batch: expected a comma-separated list of integers, got {args.batch!r}")
    args.fused = on_gpu() if args.fused == "auto" else args.fused == "1"
    return args


def main(argv=None) -> list[tuple[float, tuple[float, float]]]:
    args = parse_args(argv)
    mesh = parallel.make_mesh()
    print(f"devices: {jax.devices()}  dtype={args.dtype} layers={args.layers} d_model={args.d_model}")
    return [run_config(args, mesh, b, args.fused) for b in args.batch]


if __name__ == "__main__":
    main()
