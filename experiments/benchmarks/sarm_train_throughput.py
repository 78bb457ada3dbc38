r"""SARM training throughput from cached embeddings: samples/s of the jitted AdamW step.

Command (GPU machine):
  python experiments/benchmarks/sarm_train_throughput.py --batch=64,256,1024 --layers=8

Paper size by default: two models of 8 layers x 768 (about 59M parameters each), windows of
9 + 4 slots, top camera (512-d CLIP embeddings) + joint state, twin heads (5 and 8 stages).
Inputs are random: the step's cost does not depend on their values.  Prints one line per
configuration.  Target (issue 5): >= 10,000 samples/s at batch 64 on one H100/H200.

The defaults are the GPU training step's (packed storage, bf16 gradients with their cast kept,
since session 11 a bf16 first moment, train.adam_mu_dtype "auto", and since session 13 a query
bias only, model.attention_biases "q"); in the older figures below, "the default" is the float32
first moment and the qkv biases that were the defaults then.

Measured on one NVIDIA H200 (16 CPU cores, device tool, jax 0.11.2; session 13, at 45448b0; packed
storage, batch 64, bf16, dropout 0.1, gt_prob 0.75, subset pre-pass):
  `--steps=300 --attention_biases=q,qkv --prng=threefry2x32,rbg,unsafe_rbg` (one process):
  biases q 10,052 samples/s (6.37 ms/step; threefry keys, the default), 10,094 (rbg), 10,084
  (unsafe_rbg); biases qkv 9,670, 9,712, 9,711.  The 10,000 target is met with "q" biases.
  `gpu_round.sh train` (60 steps, each sweep one process): attention xla/cudnn x keys
  mask/lengths (qkv biases): xla+mask 9,608 (6.66 ms), xla+lengths 9,363, cudnn+mask 9,223,
  cudnn+lengths 9,337 (step-0 loss/grad norm agree within 8e-5/1.6e-4 with masks, 2.5e-4/3.4e-4
  with lengths): XLA's attention stays the default.  Biases x first moment: qkv 9,440 (float32)
  / 9,584 (bf16); q 9,817 / 9,950 (6.43 ms).  Four steps per call (q, bf16 moment): 9,558, so
  `train.steps_per_call` stays 1.

Measured on one NVIDIA H100 80GB HBM3 (16 CPU cores, device tool, jax 0.11.2; session 9, at
9853fdc + gpu_round.sh reordered; packed storage, batch 64, bf16, dropout 0.1, gt_prob 0.75,
subset pre-pass, 60 steps; each line one process): the default (bf16 gradients, cast kept)
8,638 samples/s (7.41 ms/step), 8,599, 8,591 and 8,620 (profiled) in four processes; with
`--mu_dtype=bfloat16` 8,775 (7.29 ms); `--grad_dtype=float32,bfloat16+copy --dropout=0.1,0`:
8,420 (float32 gradients, the former default), 8,567, and without dropout 8,176 / 8,418 (again
slower than with it).  The heads-in-rows attention (all heads in one product per sample, other
heads' scores masked; since removed) ran 7,009 (9.13 ms): its 12x score arithmetic and
softmax took more than the transposes it removed, and XLA still transposed dq/dk/dv.  XLA
options (gpu_round.sh flags) moved nothing beyond 2%.  The 10,000 target is not met.  Profile
of the default (5 steps): 836 kernels/step, busy 7.44 of 7.60 ms; the AdamW fusions (writing
the kept bf16 copy) 1.17 ms; the dq/dk/dv transposes 0.53 ms; the qkv bias gradients 0.29 ms.

Measured on one NVIDIA H200 (16 CPU cores, device tool, jax 0.11.2; session 8, at 4f74afa,
`gpu_round.sh train`; packed storage, batch 64, bf16, dropout 0.1, gt_prob 0.75, subset
pre-pass, 60 steps): `--grad_dtype=float32,bfloat16,bfloat16+copy` (one process): 9,205
samples/s (6.95 ms/step; the former default), 9,200 (6.96 ms), 9,325 (6.86 ms; now the
default); in separate processes, bfloat16+copy with `--mu_dtype=bfloat16` 9,573 (6.69 ms),
the former default without dropout 8,961 (7.14 ms, slower than with it) and the former
default again 9,290 (the profiled process).  Taken before f05a178 upcast the bf16 gradients
for clipping and AdamW (the float32 path's own pattern; not re-measured).  The 10,000 target
is not met.  Profile of the former default (5 steps): 859 kernels/step, busy 6.89 of 7.06 ms;
GEMMs 2.87 ms (cuBLAS 1.26, Triton GEMM fusions 1.61); the AdamW update fusions 0.83 ms
(memory-bound: 28 bytes per parameter); the qkv bias gradients 0.29 ms (16 reductions of the
attention's dq/dk/dv through a transposed layout) and the transposes of dq/dk/dv back to the
projection's layout 0.47 ms; the parameter casts 0.27 ms (what the kept copy removes); all
dropout masks in one threefry fusion 0.17 ms.

Measured before (one NVIDIA H100 80GB HBM3, 16 CPU cores, device tool, jax 0.11.2; batch 64,
bf16, dropout 0.1, gt_prob 0.75, fused backbones, 60 steps, `gpu_round.sh all`):
  session 6 (same command, at d8af342): packed 8,355 (7.66 ms), paired_tree 8,128 (7.87 ms).
  session 5, prepass subset, threefry keys: `--layout=paired_tree,packed,flat`: packed 8,398
  samples/s (7.62 ms/step, now the default), paired_tree 8,161 (7.84 ms), flat 7,871 (8.13 ms);
  `--layout=paired_tree --mu_dtype=bfloat16` 8,338 (7.68 ms), adding `--prng=rbg` 8,346 (7.67
  ms): the bf16 first moment gains ~2%, rbg keys nothing.  The 10,000 target is not met.
  session 4: storage (prepass full): paired_tree 7,669 samples/s (8.35 ms/step), flat 7,475
  (8.56 ms; the backbones stacked in the vector), flat_unpaired 6,937 (9.23 ms; session 3's
  default).  Stage pre-pass (flat): gt_prob 1 (no pre-pass) 8,510 (7.52 ms); subset 7,863 (8.14
  ms); full 7,475 (8.56 ms).  Attention: cudnn (sequence padded to 64) 7,086 (9.03 ms) vs xla
  8,308 (7.70 ms), both `--layout=paired_tree --prepass=subset --prng=rbg --mu_dtype=bfloat16`:
  XLA's stays default.
  Profiles (session 4, `--profile`): paired_tree 1,094 kernels/step, device busy 84% of the
  profiled step (7.66 of 9.14 ms); flat 784 kernels, busy 98%, of which the gradient concatenate
  0.56 ms, slices of the vector 0.39 ms and the AdamW kernel 0.94 ms.  Packing the 92 tensors
  below 2^20 elements (of 124) leaves 32 large ones per-tensor with no large concatenate.
  Session 3 (flat_unpaired, prepass full): 6,921; `--prng=rbg --mu_dtype=bfloat16` 7,098.
  Earlier sessions (per-tensor + optax.flatten): fused 5,728, separate models 4,810 at batch
  64; separate 5,654 / 12,772 / 15,105 at batch 64 / 256 / 1024 (other H100s).

Every configuration starts from the same parameters and batch, so each line's step-0 loss and
gradient norm agree across implementations of the same arithmetic (storage layouts, attention
implementations; to bf16 precision in bf16): a check that each computes it.  Key lengths
agree with masking without dropout (they reorder the tokens, and so where dropout falls).
After the sweep, a "step-0 agreement" line per group of configurations that differ only in
attention implementation or storage gives their largest relative step-0 differences.
`--profile=DIR` also records a few steps of each configuration with jax.profiler and prints the
device's busy fraction, kernels per step, the costliest kernel families and the costliest model
operations (kernels grouped by their instruction's op_name, `profiling.op_path`).  The option
flags take comma-separated lists, run as separate configurations in one process.
"""

import argparse
import itertools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax import parallel, profiling
from sarm_jax.models.sarm import ATTENTION, ATTENTION_BIASES, ATTENTION_KEYS
from sarm_jax.models.sarm_learner import PREPASS_MODES, SARMLearner, count_params, make_optimizer, pad_priors
from sarm_jax.train import multi_step, stack_steps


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
