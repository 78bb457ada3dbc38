"""Closed-loop policy evaluation throughput: B cube-lift worlds x T control steps in MJX,
with one batched policy inference per executed action chunk.

Commands (one GPU; the project installed with its GPU extra, `pip install -e '.[cuda]'`):

    python experiments/benchmarks/policy_eval_throughput.py                      # 1,024 worlds x 1,000 steps, MLP stand-in
    python experiments/benchmarks/policy_eval_throughput.py --policy=diffusion         # the UNet diffusion policy
    python experiments/benchmarks/policy_eval_throughput.py --small              # CPU smoke size

The rollout is `sarm_jax.policy.rollouts.make_policy_rollout` (one jitted
`lax.scan`, evaluation mode: no resets, so every world asks for a chunk at the same steps and
the policy runs once per `--n_action_steps` steps).  It is compiled ahead of time
(`jit(...).lower(...).compile()`, reported as `compile_s`), then called `--repeats` times;
`seconds` is the fastest call, excluding compilation.

Policies (`--policy`):
* `mlp`: a stand-in with a diffusion policy's inference structure: `--denoise_steps` passes of
  an MLP denoiser (`--mlp_depth` layers of `--mlp_width`, bf16 matmuls) over a noisy
  [horizon, 7] chunk conditioned on the flattened observation history, under `lax.scan`.  Its
  FLOPs per query are printed (`policy_gflop_per_query`) so they can be matched against the
  real policy's.  Its weights are random, so it never succeeds; only the timing matters.
* `diffusion`: the project's diffusion policy (`sarm_jax.policy.learner.PolicyLearner`, imported
  lazily, default config of `configs/policy_common.py` with random weights: inference cost
  does not depend on them), sampled by DDIM with `--denoise_steps` steps from the EMA weights
  through `learner.act`, each world with its own key (`policy.rollouts.per_world_sampler`).

Measured figures, with their machine, command and commit, go to
experiments/benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from sarm_jax.envs import make_env  # noqa: E402
from sarm_jax.policy import rollouts as pr  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", choices=("mlp", "diffusion"), default="mlp")
    p.add_argument("--worlds", type=int, default=1024)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--n_obs", type=int, default=2)
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--n_action_steps", type=int, default=8)
    p.add_argument("--denoise_steps", type=int, default=10)
    p.add_argument("--mlp_width", type=int, default=2048)
    p.add_argument("--mlp_depth", type=int, default=6)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="CPU smoke size: 4 worlds x 24 steps, a tiny MLP")
    p.add_argument("--json", default=None, help="also write the result dict here")
    args = p.parse_args(argv)
    if args.small:
        args.worlds, args.steps, args.mlp_width, args.mlp_depth, args.denoise_steps, args.repeats = 4, 24, 32, 2, 2, 1
    return args


def mlp_act_fn(args, obs_dim: int, action_dim: int):
    """(act_fn, params, gflop_per_query): a random-weight MLP denoiser iterated `denoise_steps` times."""
    h, w, depth = args.horizon, args.mlp_width, args.mlp_depth
    d_in = args.n_obs * obs_dim + h * action_dim + 1
    sizes = [d_in] + [w] * depth + [h * action_dim]
    keys = jax.random.split(jax.random.key(args.seed + 1), len(sizes) - 1)
    params = [(jax.random.normal(k, (a, b), jnp.float32) / np.sqrt(a)).astype(jnp.bfloat16)
              for k, a, b in zip(keys, sizes[:-1], sizes[1:])]
    macs = sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))

    def denoiser(params, cond, x, t):
        z = jnp.concatenate([cond, x.reshape(x.shape[0], -1), jnp.broadcast_to(t, (x.shape[0], 1))], -1)
        z = z.astype(jnp.bfloat16)
        for wm in params[:-1]:
            z = jax.nn.mish(z @ wm)
        return (z @ params[-1]).astype(jnp.float32).reshape(x.shape)

    def act_fn(params, obs_hist, rng):
        b = obs_hist.shape[0]
        cond = obs_hist.reshape(b, -1)
        x = jax.vmap(lambda k: jax.random.normal(k, (h, action_dim)))(rng)

        def step(x, i):
            t = 1.0 - i.astype(jnp.float32) / args.denoise_steps
            return x - 0.1 * denoiser(params, cond, x, t), None

        x, _ = jax.lax.scan(step, x, jnp.arange(args.denoise_steps))
        return jnp.clip(x, -1.0, 1.0)

    return act_fn, params, 2.0 * macs * args.denoise_steps * args.worlds / 1e9


def diffusion_act_fn(args, env, obs_dim: int, action_dim: int):
    """(act_fn, learner, nan): the project's diffusion policy (`configs/policy_common.policy_config()`,
    random weights: the cost does not depend on them), DDIM with `--denoise_steps` steps."""
    from configs.policy_common import policy_config
    from sarm_jax.envs import scene
    from sarm_jax.policy import learner as learner_lib

    cfg = policy_config()
    cfg.policy.horizon, cfg.policy.n_obs_steps, cfg.policy.n_action_steps = args.horizon, args.n_obs, args.n_action_steps
    cfg.diffusion.num_inference_steps = args.denoise_steps
    lo, hi = np.asarray(env.mj_model.actuator_ctrlrange[:, 0]), np.asarray(env.mj_model.actuator_ctrlrange[:, 1])
    stats = {"obs": (-np.ones(obs_dim, np.float32), np.ones(obs_dim, np.float32)),
             "action": (np.concatenate([lo[:6], [0.0]]).astype(np.float32),
                        np.concatenate([hi[:6], [scene.MAX_OPENING]]).astype(np.float32))}
    lrn = learner_lib.PolicyLearner.create(jax.random.key(args.seed + 1), cfg, obs_dim, action_dim, stats)
    def act_fn(lrn, obs_hist, rng):  # the learner is a pytree: its weights enter as arguments
        return pr.per_world_sampler(lambda obs, key: lrn.act(obs, key))(obs_hist, rng)

    return act_fn, lrn, float("nan")


def main(argv=None) -> dict:
    args = parse_args(argv)
    env = make_env("cube_lift", max_steps=args.steps)
    obs_dim = int(np.prod(env.observation_size["joint_state"])) + int(np.prod(env.observation_size["privileged"]))
    if args.policy == "mlp":
        act_fn, params, gflop = mlp_act_fn(args, obs_dim, env.action_size)
    else:
        act_fn, params, gflop = diffusion_act_fn(args, env, obs_dim, env.action_size)
    run = pr.make_policy_rollout(env, act_fn, n_obs=args.n_obs, n_action_steps=args.n_action_steps,
                                 max_steps=args.steps, horizon=args.horizon, with_params=True)
    keys = pr.eval_keys(args.seed, args.worlds)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(keys, None, False, params).compile()
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(max(args.repeats, 1)):
        t0 = time.perf_counter()
        results, _, _ = compiled(keys, None, False, params)
        jax.block_until_ready(results)
        walls.append(time.perf_counter() - t0)
    results = jax.device_get(results)
    best = min(walls)
    summary = pr.summarize(results, max_steps=args.steps, dt=env.dt)
    out = {
        "policy": args.policy, "worlds": args.worlds, "steps": args.steps, "n_obs": args.n_obs,
        "horizon": args.horizon, "n_action_steps": args.n_action_steps, "denoise_steps": args.denoise_steps,
        "device": str(jax.devices()[0].device_kind), "compile_s": compile_s, "seconds": best, "all_seconds": walls,
        "control_steps_per_s": args.worlds * args.steps / best,
        "physics_steps_per_s": args.worlds * args.steps * env.n_substeps / best,
        "n_queries": int(results["n_queries"]), "policy_gflop_per_query": gflop,
        "success_rate": summary["success_rate"], "return_mean": summary["return_mean"],
    }
    print(json.dumps(out, indent=1))
    if args.json:
        from sarm_jax.fileio import atomic_write_json

        atomic_write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
