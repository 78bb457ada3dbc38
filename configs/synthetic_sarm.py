r"""SARM on generated visual data (no data or pretrained weights needed): the full training path.

Command:
  python launch.py --config=configs/synthetic_sarm.py --workdir=workdirs/synthetic_sarm
  python launch.py --config=configs/synthetic_sarm.py:smoke --workdir=/tmp/sarm_smoke

Generates (once, into <workdir>/data/) a sparse-annotated dataset (3 subtasks) and a
dense-annotated one (5 subtasks) of synthetic episodes whose frames show the task state while
durations vary, then trains the stage and subtask models with twin heads on their union
(small conv image encoder trained jointly, joint state, learned task-text table), checkpoints
and resumes, evaluates the hold-out demo MSE in sparse mode, and classifies 12 SE / 12 PSE / 12 FE
generated rollouts by the paper's rule (rho and per-class counts).  Outputs: checkpoints/,
tensorboard/, train_log.csv, loss_curves.png, holdout_progress/*.png, rollout_progress/*.png,
holdout_eval.json, rollout_eval.json, metrics.json.  The paper's Table-1 comparison on this
data: experiments/sweeps.py:table1.

Variants (after ':'):
  smoke    a few episodes, a tiny model, a few steps (CI)
  state    joint-state-only encoder (no images)
  rewind   the ReWiND baseline (frame-index labels, one head) on the same data
"""

import ml_collections

from configs import common
from sarm_jax.configlib import parse_arg

SPARSE = ("approach", "grasp", "deliver")
DENSE = ("approach", "align", "grasp", "lift", "deliver")


def _dataset(protocol, subtasks, portions, num_episodes):
    return {
        "path": "", "protocol": protocol, "generator": "synthetic",
        "generate": {"num_episodes": num_episodes, "subtasks": subtasks, "portions": portions,
                     "task": "move the block to the goal", "fps": 30.0, "mean_seconds": 12.0,
                     "defect_rate": 0.05, "image_size": 32},
    }


def get_config(arg=None):
    arg = parse_arg(arg, smoke=False, state=False, rewind=False)
    c = common.reward_config()
    c.data.datasets = ml_collections.ConfigDict({
        "sparse": _dataset("sparse", SPARSE, (0.3, 0.3, 0.4), 200),
        "dense": _dataset("dense", DENSE, (0.2, 0.15, 0.15, 0.2, 0.3), 80),
    })
    c.protocols = ml_collections.ConfigDict({"sparse": SPARSE, "dense": DENSE})
    c.encoder = ml_collections.ConfigDict({"kind": "state" if arg.state else "conv", "image_size": 32})
    c.model.kind = "rewind" if arg.rewind else "sarm"
    common.small_model(c, 128, 2, 4)
    c.train.learning_rate = 3e-4
    c.train.log_every_steps, c.train.eval_every_steps, c.train.checkpoint_every_steps = 25, 200, 500
    c.eval.batch_size, c.eval.num_plots = 256, 4
    c.eval.rollouts = ml_collections.ConfigDict({
        "path": "", "generator": "synthetic_rollouts",
        "generate": {"per_class": 12, "num_stages": len(SPARSE), "task": "move the block to the goal",
                     "image_size": 32, "fps": 30.0, "mean_seconds": 12.0},
    })
    if arg.smoke:
        c.data.datasets.sparse.generate.num_episodes = 12
        c.data.datasets.dense.generate.num_episodes = 8
        for name in ("sparse", "dense"):
            c.data.datasets[name].generate.mean_seconds = 4.0
            c.data.datasets[name].generate.image_size = 16
        c.encoder.image_size = 16
        common.smoke(c, batch_size=8, max_steps=6, every=3)
        c.eval.rollouts.generate.per_class = 2
        c.eval.rollouts.generate.image_size = 16
        c.eval.rollouts.generate.mean_seconds = 3.0
    return c
