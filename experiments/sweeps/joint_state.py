r"""Ablation sweep. Joint state as an extra input: yes (paper default) / no (paper Table "joint state").

Command (the paper's recipe as base; any config with the same fields works as base):
  python launch.py --config=experiments/sweeps/joint_state.py --workdir=workdirs/sweep_joint_state
  python launch.py --config=experiments/sweeps/joint_state.py:base=configs/<sim config>.py --workdir=...

Runs each variant into workdir/<variant>/ and writes workdir/summary.{csv,md} with every
variant's final metrics.  Runnable once the base config's job (reward-model training) exists.
"""

from experiments.sweeps._base import sweep_config

VARIANTS = [("joint_state", {"data.use_joint_state": True}), ("vision_only", {"data.use_joint_state": False})]


def get_config(arg=None):
    return sweep_config(arg, VARIANTS)
