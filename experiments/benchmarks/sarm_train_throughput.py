r"""SARM training throughput from cached embeddings: samples/s of the jitted AdamW step.

Command (GPU machine):
  python experiments/benchmarks/sarm_train_throughput.py --batch=64,256,1024 --layers=8

Paper size by default: two models of 8 layers x 768 (about 59M parameters each), windows of
9 + 4 slots, top camera (512-d CLIP embeddings) + joint state, twin heads (5 and 8 stages).
Inputs are random: the step's cost does not depend on their values.  Prints one line per
configuration.  Target (issue 5): >= 10,000 samples/s at batch 64 on one H100/H200.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax import parallel
from sarm_jax.models.sarm_learner import SARMLearner, count_params, make_optimizer, pad_priors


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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", default="64,256,1024")
    ap.add_argument("--layers", type=int, default=8)
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--steps_per_call", type=int, default=1)
    ap.add_argument("--flat_optimizer", type=int, default=1)
    args = ap.parse_args()
    dtype = jnp.dtype(args.dtype)
    mesh = parallel.make_mesh()
    print(f"devices: {jax.devices()}  dtype={dtype.name} layers={args.layers} flat_optimizer={args.flat_optimizer}")
    backbone = dict(d_model=768, num_layers=args.layers, num_heads=12, mlp_dim=3072, dropout=0.1, dtype=dtype)
    rng = np.random.default_rng(0)
    for b in [int(x) for x in args.batch.split(",")]:
        batch = random_batch(rng, b)
        learner = SARMLearner.create(jax.random.PRNGKey(0), batch, [5, 8],
                                     pad_priors([np.full(5, 0.2), np.full(8, 0.125)]), backbone,
                                     make_optimizer(5e-5, 1e-3, 10_000, 100, 1.0, flat=bool(args.flat_optimizer)))
        learner = parallel.replicate(learner, mesh)
        k = args.steps_per_call
        if k > 1:  # several optimizer steps per dispatch, over k different batches
            batches = parallel.shard_batch({key: np.stack([v] * k, 1) for key, v in batch.items()}, mesh)

            def multi(l, bs):
                def body(l, b):
                    return l.update(b)
                return jax.lax.scan(body, l, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), bs))

            step = jax.jit(multi, donate_argnums=0)
            data = batches
        else:
            step = jax.jit(lambda l, bt: l.update(bt), donate_argnums=0)
            data = parallel.shard_batch(batch, mesh)
        t0 = time.perf_counter()
        learner, info = step(learner, data)
        jax.block_until_ready(info)
        compile_s = time.perf_counter() - t0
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
              f"compile {compile_s:.1f}s, params/model {count_params(learner.params['stage']) / 1e6:.1f}M, "
              f"steps/call {k})", flush=True)


if __name__ == "__main__":
    main()
