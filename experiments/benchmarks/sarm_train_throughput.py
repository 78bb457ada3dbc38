r"""SARM training throughput from cached embeddings: samples/s of the jitted AdamW step.

Command (one GPU; the project installed with its GPU extra, `pip install -e '.[cuda]'`):

  PYTHONPATH=. python experiments/benchmarks/sarm_train_throughput.py --batch=64 --steps=300 --fuse=1

The target figure (issue 5) is at least 10,000 samples/s at batch 64 with the paper's size
on one H100/H200.  Measured figures, with their machine, command and commit, are in
experiments/benchmarks/RESULTS.md.

What it measures: the paper-size step by default.  That is two SARM models of 8 layers x 768
(about 59M parameters each), windows of 9 + 4 slots, the top camera (512-d CLIP embeddings)
plus joint state, and twin heads (5 and 8 stages).  The options use the GPU training step's
defaults, and the
step is built from the same learner and optimizer as training (`SARMLearner`, `make_optimizer`).  Inputs are random, since the step's cost does
not depend on their values.  Each configuration is compiled, then `--steps` steps are timed
and one line is printed: samples/s, ms/step, compile time, the configuration, and the step-0
loss and gradient norm.

Options (`--help` lists all):
  --batch=64,256,1024   batch sizes, one configuration each
  --steps=N             timed steps per configuration (after compilation)
  --layers, --d_model   model size (8 x 768: the paper's; heads of 64, MLP 4x)
  --dtype               compute dtype (bfloat16 by default)
  --dropout, --gt_prob  dropout rate and stage-conditioning ground-truth probability (lists)
  --fuse=1              both backbones in one vmapped step (0/1 list)
  --profile=DIR         also records `--profile_steps` steps of each configuration with
                        jax.profiler.  It prints the device's busy fraction, the kernels per
                        step, the costliest kernel families and the costliest model operations
                        (kernels grouped by their instruction's op_name, `profiling.op_path`).
Options that take lists accept comma-separated values.  Each combination runs as a separate
configuration in one process.  Every configuration starts from the same parameters and batch,
so configurations that compute the same arithmetic must print the same step-0 loss and
gradient norm (to bf16 precision in bf16).  This checks that each one computes it.
"""

import argparse
import itertools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax import parallel, profiling
from sarm_jax.reward.sarm import ATTENTION, ATTENTION_BIASES, ATTENTION_KEYS
from sarm_jax.reward.sarm_learner import PREPASS_MODES, SARMLearner, count_params, make_optimizer, pad_priors
from sarm_jax.reward.train import multi_step, stack_steps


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


def run_config(args, mesh, attention, keys, biases, fuse, prng, dropout, layout, mu_dtype, grad_dtype, gt_prob, prepass,
               b):
    jax.config.update("jax_default_prng_impl", prng)
    dtype = jnp.dtype(args.dtype)
    backbone = dict(d_model=args.d_model, num_layers=args.layers, num_heads=max(1, args.d_model // 64),
                    mlp_dim=4 * args.d_model, dropout=dropout, dtype=dtype,
                    attention=attention, attention_keys=keys, attention_biases=biases)
    batch = random_batch(np.random.default_rng(0), b)  # the same batch in every configuration
    learner = SARMLearner.create(jax.random.PRNGKey(0), batch, [5, 8],
                                 pad_priors([np.full(5, 0.2), np.full(8, 0.125)]), backbone,
                                 make_optimizer(5e-5, 1e-3, 10_000, 100, 1.0, flat=layout == "tree_flatopt",
                                                mu_dtype=None if mu_dtype == "float32" else mu_dtype),
                                 gt_stage_prob=gt_prob, fuse_models=bool(fuse),
                                 flat_params="packed" if layout == "packed" else layout in ("flat", "flat_unpaired"),
                                 prepass=prepass, pair_backbones=bool(fuse) and layout in ("flat", "paired_tree", "packed"),
                                 grad_dtype=None if grad_dtype == "float32" else grad_dtype.split("+")[0],
                                 keep_compute_copy=grad_dtype.endswith("+copy"))
    learner = parallel.replicate(learner, mesh)
    k = args.steps_per_call
    if k > 1:  # several optimizer steps per dispatch (k copies of the batch)
        data = parallel.shard_batch(stack_steps([batch] * k), mesh)
        step = jax.jit(multi_step, donate_argnums=0)  # train.steps_per_call's scan
    else:
        step = jax.jit(lambda l, bt: l.update(bt), donate_argnums=0)
        data = parallel.shard_batch(batch, mesh)
    t0 = time.perf_counter()
    learner, info = step(learner, data)
    jax.block_until_ready(info)
    compile_s = time.perf_counter() - t0
    # The same parameters and batch in every configuration: the first step's figures agree across
    # implementations of one arithmetic (attention, storage, keys), a check that each computes it.
    step0 = (float(np.ravel(info["loss"])[0]), float(np.ravel(info["grad_norm"])[0]))
    first = f"step-0 loss {step0[0]:.5f} grad norm {step0[1]:.5f}"
    for _ in range(3):
        learner, info = step(learner, data)
    jax.block_until_ready(info)
    calls = max(1, args.steps // k)
    t0 = time.perf_counter()
    for _ in range(calls):
        learner, info = step(learner, data)
    jax.block_until_ready(info)
    dt = time.perf_counter() - t0
    n = calls * k * b
    print(f"batch {b:5d}: {n / dt:10.0f} samples/s  ({dt / (calls * k) * 1e3:.2f} ms/step, "
          f"compile {compile_s:.1f}s, params/model {count_params(learner.param_tree()['stage']) / 1e6:.1f}M, "
          f"steps/call {k}, dropout {dropout}, prng {prng}, fused {fuse}, gt_prob {gt_prob}, "
          f"attention {attention}, keys {keys}, biases {biases}, params {layout}, mu_dtype {mu_dtype}, grad_dtype {grad_dtype}, "
          f"prepass {prepass}; {first})", flush=True)
    if args.profile:
        logdir = os.path.join(args.profile,
                              f"b{b}_d{dropout}_{prng}_f{fuse}_{attention}_{keys}_{biases}_{layout}_{mu_dtype}_{grad_dtype}_g{gt_prob}_{prepass}"
                              .replace("+", "_"))  # plain names: the device tool returns no others
        with jax.profiler.trace(logdir, create_perfetto_trace=True):
            for _ in range(args.profile_steps):
                learner, info = step(learner, data)
            jax.block_until_ready(info)
        hlo = step.lower(learner, data).compile().as_text()  # the executable just run (cached)
        for summary in profiling.summarize_trace(logdir, hlo_text=hlo):
            print(summary.report(steps=args.profile_steps * k, ops=30), flush=True)
    return n / dt, step0


LAYOUTS = ("packed", "paired_tree", "flat", "flat_unpaired", "tree", "tree_flatopt")
# The list options in `run_config`'s order: (name, type, allowed values or None).  parse_args
# turns each into a typed list, checked before anything compiles (a typo costs no GPU time).
GRID = (("attention", str, ATTENTION), ("attention_keys", str, ATTENTION_KEYS),
        ("attention_biases", str, ATTENTION_BIASES), ("fuse", int, (0, 1)),
        ("prng", str, None), ("dropout", float, None), ("layout", str, LAYOUTS),
        ("mu_dtype", str, ("float32", "bfloat16")), ("grad_dtype", str, ("float32", "bfloat16", "bfloat16+copy")),
        ("gt_prob", float, None), ("prepass", str, PREPASS_MODES), ("batch", int, None))


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", default="64,256,1024")
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--d_model", type=int, default=768, help="width (heads of 64, MLP 4x); 768 is the paper's")
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--steps_per_call", type=int, default=1)
    ap.add_argument("--layout", default="packed",
                    help="parameter storage list: packed (per tensor, the two backbones stacked, the tensors below "
                         "2^20 elements in one vector: the GPU training default of fused models), paired_tree "
                         "(the same without the vector), flat (one vector; fused: the backbones stacked), "
                         "flat_unpaired (one vector in tree order), tree (per tensor), tree_flatopt (per tensor, "
                         "optax.flatten around AdamW)")
    ap.add_argument("--mu_dtype", default="bfloat16",
                    help="dtype list of Adam's first moment (float32, bfloat16: the GPU training default, "
                         "train.adam_mu_dtype='auto')")
    ap.add_argument("--grad_dtype", default="bfloat16+copy",
                    help="dtype list of the large matrices' gradients (float32, bfloat16: differentiated at their "
                         "bfloat16 cast, half the gradient bytes; bfloat16+copy: that cast kept between steps, "
                         "written by the optimizer: the GPU training default, train.grad_dtype='auto')")
    ap.add_argument("--dropout", default="0.1")
    ap.add_argument("--prng", default="threefry2x32", help="jax_default_prng_impl values, comma-separated")
    ap.add_argument("--fuse", default="1", help="fuse the two backbones into one vmapped step (0/1 list)")
    ap.add_argument("--attention", default="xla", help="list of xla, cudnn")
    ap.add_argument("--attention_keys", default="mask", help="list of mask (invalid keys masked in place), lengths "
                                                           "(valid tokens first, per-sample key lengths: no bias)")
    ap.add_argument("--attention_biases", default="q",
                    help="list of qkv, qv, q: which projections carry a bias (the same functions: see "
                         "sarm_jax.models.sarm.ATTENTION_BIASES)")
    ap.add_argument("--gt_prob", default="0.75", help="stage_conditioning_gt_prob (1: no stage pre-pass)")
    ap.add_argument("--prepass", default="subset", help="stage pre-pass list: full (whole batch), subset (only the "
                                                      "rows conditioned on the prediction, inference mode)")
    ap.add_argument("--profile", default="", help="directory for jax.profiler traces (one per configuration)")
    ap.add_argument("--profile_steps", type=int, default=5)
    args = ap.parse_args(argv)
    for name, kind, choices in GRID:
        text = getattr(args, name)
        try:
            values = [kind(x) for x in text.split(",")]
        except ValueError:
            ap.error(f"--{name}: expected a comma-separated list of {kind.__name__}s, got {text!r}")
        for value in values:
            if choices is not None and value not in choices:
                ap.error(f"--{name}: unknown {value!r}; expected a comma-separated list of "
                         f"{', '.join(map(str, choices))}")
        setattr(args, name, values)
    return args


def main(argv=None) -> list[float]:
    args = parse_args(argv)
    mesh = parallel.make_mesh()
    print(f"devices: {jax.devices()}  dtype={args.dtype} layers={args.layers}")
    grid = itertools.product(*(getattr(args, name) for name, _, _ in GRID))
    rates, step0 = [], {}
    for config in grid:
        try:
            rate, step0[config] = run_config(args, mesh, *config)
            rates.append(rate)
        except Exception as e:  # one failing configuration (e.g. a cuDNN shape) must not end the sweep
            print(f"{config}: failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
            rates.append(float("nan"))
    for line in step0_agreement(step0):
        print(line, flush=True)
    return rates


# Options that change how the step is computed, not what: configurations differing only in them
# start from the same parameters and batch and must agree on the first step (to bf16 precision).
IMPLEMENTATION = ("attention", "layout")


def step0_agreement(step0: dict) -> list[str]:
    """One line per group of configurations that differ only in IMPLEMENTATION options: the
    largest relative difference of their step-0 loss and gradient norm."""
    names = [name for name, _, _ in GRID]
    # The other options that the sweep varies name each group.
    varied = [i for i, name in enumerate(names)
              if name not in IMPLEMENTATION and len({config[i] for config in step0}) > 1]
    groups: dict[tuple, list] = {}
    for config, values in step0.items():
        rest = tuple(v for name, v in zip(names, config) if name not in IMPLEMENTATION)
        groups.setdefault(rest, []).append((config, values))
    lines = []
    for members in groups.values():
        if len(members) < 2:
            continue
        ref = members[0][1]
        diff = [max(abs(v[i] - ref[i]) / max(abs(ref[i]), 1e-12) for _, v in members) for i in (0, 1)]
        shown = "".join(f", {names[i]} {members[0][0][i]}" for i in varied)
        lines.append(f"step-0 agreement over {len(members)} configurations differing in {'/'.join(IMPLEMENTATION)}"
                     f"{shown}: loss rel diff {diff[0]:.2e}, grad norm rel diff {diff[1]:.2e}")
    return lines


if __name__ == "__main__":
    main()
