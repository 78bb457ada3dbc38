r"""SARM on the simulated MuJoCo tasks: generate demonstrations, train, evaluate, label.

Command:
  python launch.py --config=configs/sim_sarm.py --workdir=workdirs/sim_sarm               # cube-lift
  python launch.py --config=configs/sim_sarm.py:unload --workdir=workdirs/sim_sarm_unload
  python launch.py --config=configs/sim_sarm.py:demo --workdir=workdirs/demo              # ~CPU minutes
  python launch.py --config=configs/sim_sarm.py:state --workdir=workdirs/sim_sarm_state   # no pixels
  python launch.py --config=experiments/sweeps.py:table1,base=configs/sim_sarm.py --workdir=workdirs/table1

Generates (once, resumably, into <workdir>/data/) the task's mixed-quality demonstrations of
expert / average / poor scripted operators with automatic subtask annotations — a
sparse-annotated set and a dense-annotated set of distinct episodes, the paper's 500 and 200 —
100 SE / 100 PSE / 100 FE rollouts labelled by simulator ground truth, and 50 demonstrations
whose pace varies (hesitant and careless operators); trains the stage and subtask models with
twin heads on the union (a small conv encoder on the top camera trained jointly, joint state,
learned task text), evaluates the Demo MSE in sparse mode on the hold-out and on the paced
set, and the rollout classification (rho, per-class counts), and writes plots, metrics and
checkpoints.

Variants (after ':'):
  unload   the long-horizon unload task instead of cube-lift
  demo     a small set and a short run, for the README's main job on a 2-core CPU
  small    the default data with the demo's small model and short run (the default-size data
           on a 2-core CPU: about 40 minutes for the Table-1 sweep)
  smoke    a handful of episodes, a tiny model, a few steps (tests)
  rewind   the ReWiND baseline on the same data
  state    SARM on simulator state instead of pixels (encoder.kind "env_state"): each frame's
           environment state (the datasets' `environment_state` extra, the env's privileged
           observation) through a 2-layer MLP, with the joint state; the model the online RA-QL
           loop scores MJX worlds with, no rendering (sarm_jax/rl/inloop_reward.py).  Combines
           with the others (e.g. `:smoke,state`; `:state,rewind` is ReWiND on the same inputs);
           the data are the same sets, images unused.
  mixed_rollouts  the SE/PSE/FE rollouts by the training mix of operators (expert / average /
           poor: pauses, misgrasps and retries, drops and regrasps, table hits) instead of the
           expert alone, with the same failure injection: recoveries and slow episodes inside
           every class, like a policy's rollouts (classes still from the final state; the
           oracle gate passes on it, tests/envs/test_oracle_gate.py)
"""

import ml_collections

from configs import common
from sarm_jax.configlib import parse_arg

MIXED = {"expert": 0.4, "average": 0.4, "poor": 0.2}
PACED = {"hesitant": 0.5, "careless": 0.5}

# The window on the task's time scale: the paper's 8 observation steps, with the gap chosen as
# the largest that leaves >= 90% of windows full (all 8 slots inside the episode, frame t >= 7 *
# gap), so the count of valid slots does not leak elapsed time on most frames.  Measured on
# host-backend episodes (seed 11) of the configs' own mixes, full fraction at gap 1 / 2 / 3:
#   cube_lift eval (12 per class, 84-256 frames, mean 132): 0.947 / 0.894 / 0.841
#   cube_lift training (48 mixed, 82-457 frames, mean 157):  0.955 / 0.911 / 0.866
#   unload eval (6 per class, 3 cubes, 111-502, mean 264):   0.974 / 0.947 / 0.921
#   unload training (24 mixed, 442-1707 frames, mean 781):   0.991 / 0.982 / 0.973
# so gap 1 for cube_lift and 2 for unload (whose 2-cube demo variant is shorter; the window
# check in tests/envs/test_oracle_gate.py runs on it).  The paper's gap of 30 (tshirt_sarm.py)
# spans 210 frames: 2% / 34% of these evaluation frames would have a full window.  Rewind slots
# step back by the same gap, so rewound frames lie 1-4 (cube_lift) or 2-8 (unload) frames back.
FRAME_GAP = {"cube_lift": 1, "unload": 2}
# SE / PSE / FE rollouts each at the default size: one rollout of 300 moves rho by 1/150, so the
# stratified bootstrap interval of rho (sarm_jax.stats) is narrow enough to tell models apart.
EVAL_PER_CLASS = 100


def _sim(task, episodes, profiles, protocols, failures=None, resolution=64, env=None, seed=0):
    return {
        "task": task, "episodes": episodes, "profiles": dict(profiles), "protocols": tuple(protocols),
        "annotate": episodes, "failures": dict(failures or {}), "env": dict(env or {}),
        "seed": seed, "resolution": resolution, "cameras": ("top", "left_wrist"), "image_format": "raw",
        "batch_size": 64, "sim_threads": 0, "render_processes": 0,  # 0: one per core
    }


def _eval_failures(task, per_class):
    # One definition of the SE/PSE/FE mix for every config that generates evaluation rollouts.
    from configs.make_sim_dataset import _eval_failures as eval_failures

    return eval_failures(task, per_class)


def get_config(arg=None):
    arg = parse_arg(arg, unload=False, demo=False, small=False, smoke=False, rewind=False, state=False,
                    mixed_rollouts=False, resolution=64)
    task = "unload" if arg.unload else "cube_lift"
    n_sparse, n_dense, per_class, n_paced = 500, 200, EVAL_PER_CLASS, 50
    if arg.demo:
        # Up to 64 rollouts are simulated as one batch (generate.batch_size), so more of them
        # cost mostly rendering: on 2 shared cores 12 took 127 s and 24 took 121 s.
        n_sparse, n_dense, per_class = 48, 24, 12
    if arg.smoke:
        n_sparse, n_dense, per_class, n_paced = 4, 4, 1, 2
    resolution = 32 if arg.smoke else arg.resolution
    env = {"n_cubes": 2} if (task == "unload" and (arg.smoke or arg.demo)) else {}
    c = common.reward_config()
    c.window = common.window(frame_gap=FRAME_GAP[task])
    c.data.datasets = ml_collections.ConfigDict({
        "sparse": {"path": "", "protocol": "sparse", "generator": "sim",
                   "generate": _sim(task, n_sparse, MIXED, ("sparse",), resolution=resolution, env=env)},
        "dense": {"path": "", "protocol": "dense", "generator": "sim",
                  "generate": _sim(task, n_dense, MIXED, ("dense",), resolution=resolution, env=env, seed=1)},
    })
    c.encoder = ml_collections.ConfigDict({"kind": "conv", "image_size": min(64, resolution)})
    c.model.kind = "rewind" if arg.rewind else "sarm"
    c.model.d_model, c.model.num_layers, c.model.num_heads, c.model.mlp_dim, c.model.head_dim = 256, 4, 8, 1024, 256
    c.train.learning_rate = 3e-4
    c.eval.batch_size, c.eval.num_plots = 256, 6
    c.eval.rollouts = ml_collections.ConfigDict({
        "path": "", "generator": "sim",
        "generate": _sim(task, 3 * per_class, MIXED if arg.mixed_rollouts else {"expert": 1}, ("sparse", "dense"),
                         failures=_eval_failures(task, per_class), resolution=resolution, env=env, seed=2),
    })
    # Demonstrations whose pace varies, both annotations, none trained on: the Demo MSE where
    # t/(T-1) is a poor guess.  The hesitant operator (the expert's motions, long pauses) and the
    # careless one (rushes, misgrasps and drops).  On 16 cube-lift episodes of each (seed 5, the
    # sparse priors 0.445 / 0.555), t/(T-1)'s per-episode MSE was 0.0084 and 0.0098, against
    # 0.0017 on the training mix.
    c.eval.paced = ml_collections.ConfigDict({
        "path": "", "generator": "sim",
        "generate": _sim(task, n_paced, PACED, ("sparse", "dense"), resolution=resolution, env=env, seed=3),
    })
    if arg.demo:  # the main job's short table has no column for the paced set: not made
        c.evals = tuple(e for e in c.evals if e != "paced_demo_mse")
    if arg.demo or arg.small:
        common.small_model(c, 128, 2, 4)
        c.encoder.image_size = 32
        c.train.batch_size, c.train.max_steps, c.train.learning_rate = 32, 600, 1e-3
        c.train.eval_every_steps, c.train.checkpoint_every_steps = 200, 300
    if arg.smoke:
        common.smoke(c, batch_size=8, max_steps=4, every=2)
        c.encoder.image_size = 16
        for name in ("sparse", "dense"):
            c.data.datasets[name].generate.render_processes = 1
        c.eval.rollouts.generate.render_processes = 1
        c.eval.paced.generate.render_processes = 1
    if arg.state:
        # The embedding MLP as wide as the transformer.
        c.encoder = ml_collections.ConfigDict({"kind": "env_state", "hidden_dim": c.model.d_model})
    return c
