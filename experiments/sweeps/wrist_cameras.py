r"""Ablation sweep. Wrist cameras beside the top camera: no (paper default) / yes (paper Table "wrist cameras").

Command (the paper's recipe as base; any config with the same fields works as base):
  python launch.py --config=experiments/sweeps/wrist_cameras.py --workdir=workdirs/sweep_wrist_cameras
  python launch.py --config=experiments/sweeps/wrist_cameras.py:base=configs/<sim config>.py --workdir=...

Runs each variant into workdir/<variant>/ and writes workdir/summary.{csv,md} with every
variant's final metrics.  Runnable once the base config's job (reward-model training) exists.
"""

from experiments.sweeps._base import sweep_config

VARIANTS = [("top_only", {"data.cameras": ("top",)}), ("top_and_wrists", {"data.cameras": ("top", "left_wrist", "right_wrist")})]


def get_config(arg=None):
    return sweep_config(arg, VARIANTS)
