r"""The paper's Table-1 comparison: SARM, ReWiND, Dense-only, Sparse-only, w/o rewind, SARM (VB).

Command:
  python launch.py --config=experiments/sweeps/table1.py --workdir=workdirs/table1
  python launch.py --config=experiments/sweeps/table1.py:base_arg=smoke --workdir=/tmp/table1

Trains each model on the same generated data (shared in <workdir>/data/) and evaluates it by
the paper's protocol: Demo MSE on the hold-out (two-scheme models in sparse mode; single-scheme
models cross-validated: dense-only on the sparse hold-out, sparse-only on the dense one), and
the SE / PSE / FE classification of the rollouts (rho, per-class counts).  SARM (VB) evaluates
the SARM model on copies whose frame brightness is perturbed by up to +-0.3.  The table is
<workdir>/summary.md and summary.csv (columns demo_mse, rollout_rho, SE, PSE, FE, ...).
"""

from experiments.sweeps._base import sweep_config

VARIANTS = [
    ("SARM", {}),
    ("ReWiND", {"model.kind": "rewind"}),
    ("Dense", {"data.train_on": ("dense",), "eval.holdout_from": ("sparse",)}),
    ("Sparse", {"data.train_on": ("sparse",), "eval.holdout_from": ("dense",)}),
    ("wo_rewind", {"window.rewind_prob": 0.0}),
    ("SARM_VB", {"eval.brightness": 0.3, "eval.checkpoint": "../SARM"}),
]


def get_config(arg=None):
    if not arg or "base=" not in arg:
        arg = f"base=configs/synthetic_sarm.py{',' + arg if arg else ''}"
    config = sweep_config(arg, VARIANTS)
    # Every variant reads the same generated datasets and rollouts, one level above its workdir.
    for name in config.data.datasets.keys():
        config.data.datasets[name].path = f"../data/{name}"
    config.eval.rollouts.path = "../data/rollouts"
    config.summary_columns = ("demo_mse", "rollout_rho", "SE", "PSE", "FE", "holdout_episodes", "steps")
    return config
