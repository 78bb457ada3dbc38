r"""Ablation sweep. Frame gap between observation steps: 15 / 30 (paper default) / 60 frames (paper Table "frame gap").

Command (the paper's recipe as base; any config with the same fields works as base):
  python launch.py --config=experiments/sweeps/frame_gap.py --workdir=workdirs/sweep_frame_gap
  python launch.py --config=experiments/sweeps/frame_gap.py:base=configs/<sim config>.py --workdir=...

Runs each variant into workdir/<variant>/ and writes workdir/summary.{csv,md} with every
variant's final metrics.  Runnable once the base config's job (reward-model training) exists.
"""

from experiments.sweeps._base import sweep_config

VARIANTS = [(f"gap{g}", {"window.frame_gap": g}) for g in (15, 30, 60)]


def get_config(arg=None):
    return sweep_config(arg, VARIANTS)
