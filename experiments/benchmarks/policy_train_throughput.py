r"""Diffusion-policy throughput: steps/s of the jitted BC and RA-BC updates, and action-chunk latency.

Command (one GPU; the project installed with its GPU extra):

  PYTHONPATH=. python experiments/benchmarks/policy_train_throughput.py --batch=256 --steps=300

Targets: at least 150 steps/s at batch 256 on an H100 (UNet 256/512/1024, bfloat16
compute), an RA-BC overhead over BC of at most 3%, and an action chunk at batch 1 with 10 DDIM
steps in at most 5 ms. Measured figures, with their machine, command and commit, belong in
experiments/benchmarks/RESULTS.md.

What it measures: `PolicyLearner` built from `configs/policy_common.policy_config()` (Chi's
UNet, horizon 16, 2 observation steps, AdamW, EMA) with random dataset statistics and one random
batch placed on the device once (the step's cost does not depend on the values). For each mode
("bc", then "rabc" with online Welford statistics) the update is compiled (with the learner
donated), then ``--steps`` steps are timed; then `act` on one observation history is compiled,
called ``--latency_calls`` times, each waited for, and the median is reported.

Output, one line per figure, ``<key> <value> | <details>``:

  bc_steps_per_s, rabc_steps_per_s, rabc_overhead_pct, act_latency_ms_median

``--small`` shrinks everything (a one-level UNet of width 16, horizon 8, batch 8, float32, a few steps) so a
CPU test runs the script in seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from configs.policy_common import policy_config  # noqa: E402
from experiments.benchmarks.args import int_list  # noqa: E402
from sarm_jax.policy.learner import PolicyLearner, train_step  # noqa: E402

# One jitted step for both modes (the mode is static: each compiles once), donating the learner.
STEP = jax.jit(train_step, donate_argnums=0)

KEYS = ("bc_steps_per_s", "rabc_steps_per_s", "rabc_overhead_pct", "act_latency_ms_median")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=300, help="timed update steps per mode")
    p.add_argument("--latency_calls", type=int, default=200)
    p.add_argument("--obs_dim", type=int, default=20)
    p.add_argument("--action_dim", type=int, default=4)
    p.add_argument("--kind", choices=("unet", "transformer"), default="unet")
    p.add_argument("--down_dims", type=int_list, default=(256, 512, 1024))
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--inference_steps", type=int, default=10)
    p.add_argument("--dtype", choices=("auto", "float32", "bfloat16"), default="auto")
    p.add_argument("--small", action="store_true", help="tiny sizes for a CPU test")
    args = p.parse_args(argv)
    if args.small:
        args.batch, args.steps, args.latency_calls = 8, 3, 5
        args.down_dims, args.horizon, args.dtype = (16,), 8, "float32"
        args.obs_dim, args.action_dim = 5, 2
    return args


def make_config(args, mode: str):
    c = policy_config()
    c.mode = mode
    c.model.kind = args.kind
    c.model.dtype = args.dtype
    c.model.unet.down_dims = tuple(args.down_dims)
    c.policy.horizon = args.horizon
    c.diffusion.num_inference_steps = args.inference_steps
    c.train.batch_size = args.batch
    if args.small:
        c.model.unet.diffusion_step_embed_dim = 16
        c.model.transformer.n_layer, c.model.transformer.n_emb = 1, 32
    return c


def random_inputs(args, n_obs: int):
    rng = np.random.default_rng(0)
    stats = {"obs": (-np.ones(args.obs_dim), np.ones(args.obs_dim)),
             "action": (-np.ones(args.action_dim), np.ones(args.action_dim))}
    batch = {
        "obs": rng.uniform(-1, 1, (args.batch, n_obs, args.obs_dim)).astype(np.float32),
        "action": rng.uniform(-1, 1, (args.batch, args.horizon, args.action_dim)).astype(np.float32),
        "progress_delta": (rng.normal(size=args.batch) * 0.02).astype(np.float32),
    }
    return stats, batch


def time_updates(args, mode: str) -> tuple[float, float, int]:
    """(steps/s, compile seconds, parameter count) of `mode`'s update."""
    config = make_config(args, mode)
    stats, batch = random_inputs(args, config.policy.n_obs_steps)
    learner = PolicyLearner.create(jax.random.PRNGKey(0), config, args.obs_dim, args.action_dim, stats, kappa=0.01)
    n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(learner.params)))
    batch = jax.device_put(batch)
    step = STEP
    t0 = time.perf_counter()
    learner, info = step(learner, batch)
    jax.block_until_ready(info)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.steps):
        learner, info = step(learner, batch)
    jax.block_until_ready((learner.params, info))
    return args.steps / (time.perf_counter() - t0), compile_s, n_params


def time_act(args) -> tuple[float, float]:
    """(median, 90th percentile) milliseconds of one action chunk at batch 1."""
    config = make_config(args, "bc")
    stats, batch = random_inputs(args, config.policy.n_obs_steps)
    learner = PolicyLearner.create(jax.random.PRNGKey(0), config, args.obs_dim, args.action_dim, stats)
    obs = jax.device_put(batch["obs"][:1])
    keys = jax.random.split(jax.random.PRNGKey(1), args.latency_calls + 3)
    for k in keys[:3]:
        jax.block_until_ready(learner.act(obs, k))
    times = []
    for k in keys[3:]:
        t0 = time.perf_counter()
        jax.block_until_ready(learner.act(obs, k))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), 1e3 * float(np.quantile(times, 0.9))


def main(argv=None) -> dict:
    args = parse_args(argv)
    device = jax.devices()[0].device_kind
    figures = {}
    for mode in ("bc", "rabc"):
        rate, compile_s, n_params = time_updates(args, mode)
        figures[f"{mode}_steps_per_s"] = rate
        print(f"{mode}_steps_per_s {rate:.2f} | batch {args.batch}, {args.kind} {tuple(args.down_dims)}, "
              f"dtype {args.dtype}, {n_params / 1e6:.2f}M params, {args.steps} steps, compile {compile_s:.1f} s, "
              f"{device}", flush=True)
    overhead = 100.0 * (figures["bc_steps_per_s"] / figures["rabc_steps_per_s"] - 1.0)
    figures["rabc_overhead_pct"] = overhead
    print(f"rabc_overhead_pct {overhead:.2f} | RA-BC step time over BC step time, minus 1", flush=True)
    median, p90 = time_act(args)
    figures["act_latency_ms_median"] = median
    print(f"act_latency_ms_median {median:.3f} | batch 1, DDIM {args.inference_steps} steps, "
          f"{args.latency_calls} calls after 3 warm-up, p90 {p90:.3f} ms, {device}", flush=True)
    return figures


if __name__ == "__main__":
    main()
