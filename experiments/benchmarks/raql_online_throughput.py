r"""Online RA-QL collection throughput: env steps/s of B auto-resetting cube-lift worlds in MJX
acting with the diffusion policy's EMA actor and scored by an in-loop progress reward, and the
reward's share of a collection step.

Commands (one GPU; the project installed with its GPU extra, `pip install -e '.[cuda]'`):

  PYTHONPATH=. python experiments/benchmarks/raql_online_throughput.py           # 1,024 and 8,192 worlds
  PYTHONPATH=. python experiments/benchmarks/raql_online_throughput.py --reward_model=workdirs/sim_sarm_state
  PYTHONPATH=. python experiments/benchmarks/raql_online_throughput.py --small   # CPU smoke size

The first scores with a random-weight SARM of the paper's size, the second with a trained one.

Target: SARM in the loop costs at most 20% of a collection step. Measured figures,
with their machine, command and commit, belong in experiments/benchmarks/RESULTS.md.

What it measures: `sarm_jax.rl.online.make_collector` (one jitted call: `--collect_steps`
control steps of the driver `policy.rollouts.make_policy_rollout` with auto-reset,
the in-loop reward scanned over the recorded frames, and the cut into chunk transitions) with a
`DiffQLLearner` around the default diffusion policy of `configs/policy_common.py` (Chi's UNet,
horizon 16, 2 observation steps, 8 executed actions, random weights: the cost does not depend
on them) sampled by DDIM with `--denoise_steps` steps from its EMA weights, each world with its
own key (`online.learner_policy`). Each collector is compiled ahead of time (`compile_s`), run
once to warm up, then `--calls` calls continuing the same worlds are timed; `seconds` is the
fastest call.

Rewards (`--reward`): "sarm", `sarm_jax.rl.inloop_reward.make_inloop_reward` of an env_state
SARM (`configs/sim_sarm.py:state`, the paper's size, random weights) or of the trained model of
`--reward_model`; "height", the built-in cube-height progress (`online.height_reward`). The
reward's share is measured twice: `reward_share_pct` times the reward alone (its `reward_step`
scanned over the same number of recorded frames of B worlds, one jitted call) against the
collection call, and `reward_overhead_pct` compares the collection call with one that runs no
reward (kind "sim": the simulator's reward, otherwise the same program).

Output, one line per figure, ``<key> <value> | <details>``, per world count B:

  collect_env_steps_per_s@B, collect_sim_env_steps_per_s@B, reward_share_pct@B, reward_overhead_pct@B

``--small`` shrinks everything (4 worlds, 8 steps per call, a one-level UNet, the smoke-size
SARM, 2 DDIM steps) so a CPU test runs the script in minutes (mostly MJX compilation).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from experiments.benchmarks.args import int_list  # noqa: E402
from sarm_jax.envs import make_env, scene  # noqa: E402
from sarm_jax.envs.base import JOINT_STATE_SIZE  # noqa: E402
from sarm_jax.rl import online  # noqa: E402

KEYS = ("collect_env_steps_per_s", "collect_sim_env_steps_per_s", "reward_share_pct", "reward_overhead_pct")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int_list, default=(1024, 8192), help="world counts, comma-separated")
    p.add_argument("--collect_steps", type=int, default=32, help="control steps per collection call")
    p.add_argument("--calls", type=int, default=3, help="timed calls after one warm-up call")
    p.add_argument("--denoise_steps", type=int, default=5, help="DDIM steps per chunk (RA-QL's)")
    p.add_argument("--reward", choices=("sarm", "height"), default="sarm")
    p.add_argument("--reward_model", default="", help="a trained env_state SARM's workdir (default: random weights)")
    p.add_argument("--max_steps", type=int, default=0, help="episode limit (0: the task's 1,000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="CPU smoke size: 4 worlds x 8 steps, tiny models")
    args = p.parse_args(argv)
    if args.small:
        args.worlds, args.collect_steps, args.calls, args.denoise_steps = (4,), 8, 1, 2
    return args


def make_learner(args, env, obs_dim: int):
    """A `DiffQLLearner` around the default policy (random weights), DDIM `--denoise_steps` steps."""
    from configs.policy_common import policy_config
    from configs.raql import rl_config
    from sarm_jax.policy.learner import PolicyLearner
    from sarm_jax.rl.learner import DiffQLLearner

    cfg = policy_config()
    if args.small:
        cfg.model.unet.down_dims = (16, 32)
        cfg.model.unet.diffusion_step_embed_dim = 16
    lo, hi = np.asarray(env.mj_model.actuator_ctrlrange[:, 0]), np.asarray(env.mj_model.actuator_ctrlrange[:, 1])
    stats = {"obs": (-np.ones(obs_dim, np.float32), np.ones(obs_dim, np.float32)),
             "action": (np.concatenate([lo[:6], [0.0]]).astype(np.float32),
                        np.concatenate([hi[:6], [scene.MAX_OPENING]]).astype(np.float32))}
    actor = PolicyLearner.create(jax.random.key(args.seed + 1), cfg, obs_dim, env.action_size, stats)
    rl = rl_config()
    rl.num_inference_steps = args.denoise_steps
    return DiffQLLearner.create(jax.random.key(args.seed + 2), rl, actor), cfg.policy


def random_sarm(args, obs_dim: int):
    """(RewardModel, learner) of configs/sim_sarm.py:state (smoke size with --small) with random
    weights and cube-lift's protocols, one task text."""
    from configs import sim_sarm
    from sarm_jax.data.sampling import WindowSpec
    from sarm_jax.envs.cube_lift import DENSE, SPARSE, TASK
    from sarm_jax.reward.model import RewardModel

    c = sim_sarm.get_config("state,smoke" if args.small else "state")
    spec = WindowSpec.from_config(c.window)
    protocols = {"sparse": SPARSE, "dense": DENSE}
    proportions = {k: np.full(len(v), 1.0 / len(v), np.float32) for k, v in protocols.items()}
    model = RewardModel(c, protocols, proportions, (TASK,), spec)
    w, env_dim = spec.length, obs_dim - JOINT_STATE_SIZE
    example = {"state": np.zeros((1, w, JOINT_STATE_SIZE), np.float32),
               "env_state": np.zeros((1, w, env_dim), np.float32), "mask": np.ones((1, w), bool), "text_id": np.zeros((1,), np.int32), "protocol": np.zeros((1,), np.int32),
               "stage": np.zeros((1, w), np.int32), "tau": np.zeros((1, w), np.float32),
               "progress": np.zeros((1, w), np.float32)}
    learner = jax.jit(model.create_learner, static_argnums=1)(example, int(c.train.max_steps))
    return model, learner


def make_reward(args, env, obs_dim: int) -> tuple[online.RewardFns, str]:
    if args.reward == "height":
        return online.height_reward(env), "cube-height progress"
    from sarm_jax.rl.inloop_reward import load_inloop_reward, make_inloop_reward

    if args.reward_model:
        return online.RewardFns(*load_inloop_reward(args.reward_model, joint_dim=JOINT_STATE_SIZE)), args.reward_model
    model, learner = random_sarm(args, obs_dim)
    fns = make_inloop_reward((model, learner), joint_dim=JOINT_STATE_SIZE, gap=model.spec.frame_gap)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(learner.params))
    spec = model.spec
    return online.RewardFns(*fns), (f"random env_state SARM, {n:,} parameters, {spec.observation_steps} observation "
                                    f"steps at gap {spec.frame_gap}")


def time_calls(compiled, state, learner, calls: int) -> tuple[float, object]:
    """(fastest seconds of `calls` calls after one warm-up, the final state)."""
    state = jax.block_until_ready(compiled(state, learner))[0]
    walls = []
    for _ in range(max(calls, 1)):
        t0 = time.perf_counter()
        state = jax.block_until_ready(compiled(state, learner))[0]
        walls.append(time.perf_counter() - t0)
    return min(walls), state


def time_collector(args, env, learner, p, b: int, reward, kind: str) -> tuple[float, float, dict]:
    """(fastest seconds per call, compile seconds, last call's info scalars) of one collector."""
    collect = online.make_collector(env, online.learner_policy(), n_obs=int(p.n_obs_steps),
                                    n_action_steps=int(p.n_action_steps), horizon=int(p.horizon),
                                    steps=args.collect_steps, reward=reward, kind=kind)
    state = collect.init(online.collect_keys(args.seed, b))
    t0 = time.perf_counter()
    compiled = jax.jit(collect).lower(state, learner).compile()
    compile_s = time.perf_counter() - t0
    seconds, state = time_calls(compiled, state, learner, args.calls)
    info = compiled(state, learner)[3]
    return seconds, compile_s, {k: float(v) for k, v in info.items() if isinstance(v, jax.Array) and v.ndim == 0}


def time_reward(args, reward: online.RewardFns, b: int, obs_dim: int) -> float:
    """Fastest seconds of the reward alone over `--collect_steps` frames of b worlds."""
    frames = jax.random.uniform(jax.random.key(args.seed + 3), (args.collect_steps, b, obs_dim), minval=-1, maxval=1)
    first = jnp.zeros((args.collect_steps, b), bool).at[0].set(True)

    @jax.jit
    def scan(rstate, frames, first):
        rstate, phi = jax.lax.scan(lambda r, x: reward.step(r, *x), rstate, (frames, first))
        return rstate, phi

    rstate = reward.init(b)
    jax.block_until_ready(scan(rstate, frames, first))
    walls = []
    for _ in range(max(args.calls, 1)):
        t0 = time.perf_counter()
        jax.block_until_ready(scan(rstate, frames, first))
        walls.append(time.perf_counter() - t0)
    return min(walls)


def main(argv=None) -> dict:
    args = parse_args(argv)
    device = jax.devices()[0].device_kind
    env = make_env("cube_lift", **({"max_steps": args.max_steps} if args.max_steps else {}))
    obs_dim = JOINT_STATE_SIZE + int(np.prod(env.observation_size["privileged"]))
    learner, p = make_learner(args, env, obs_dim)
    reward, about = make_reward(args, env, obs_dim)
    figures = {}
    for b in args.worlds:
        steps = b * args.collect_steps
        sec, compile_s, info = time_collector(args, env, learner, p, b, reward, "delta")
        sim_sec, sim_compile_s, _ = time_collector(args, env, learner, p, b, None, "sim")
        reward_sec = time_reward(args, reward, b, obs_dim)
        f = {"collect_env_steps_per_s": steps / sec, "collect_sim_env_steps_per_s": steps / sim_sec,
             "reward_share_pct": 100.0 * reward_sec / sec, "reward_overhead_pct": 100.0 * (sec / sim_sec - 1.0)}
        figures.update({f"{k}@{b}": v for k, v in f.items()})
        common = f"{b} worlds x {args.collect_steps} steps per call, DDIM {args.denoise_steps}, {device}"
        print(f"collect_env_steps_per_s@{b} {f['collect_env_steps_per_s']:.0f} | {common}, reward {args.reward} "
              f"({about}), best of {args.calls} calls {sec:.3f} s, compile {compile_s:.1f} s, "
              f"{info['transitions']:.0f} transitions and {info['episodes']:.0f} episode ends in the last call",
              flush=True)
        print(f"collect_sim_env_steps_per_s@{b} {f['collect_sim_env_steps_per_s']:.0f} | {common}, no in-loop reward "
              f"(simulator reward), best call {sim_sec:.3f} s, compile {sim_compile_s:.1f} s", flush=True)
        print(f"reward_share_pct@{b} {f['reward_share_pct']:.2f} | the reward alone over {args.collect_steps} frames "
              f"of {b} worlds ({reward_sec:.4f} s) over the collection call", flush=True)
        print(f"reward_overhead_pct@{b} {f['reward_overhead_pct']:.2f} | collection call with the reward over the "
              "one without, minus 1", flush=True)
    return figures


if __name__ == "__main__":
    main()
