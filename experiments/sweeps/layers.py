r"""Ablation sweep. Transformer depth: 4 / 8 (paper default) / 12 layers, about 30M / 60M / 90M parameters per model (paper "Scale Analysis").

Command (the paper's recipe as base; any config with the same fields works as base):
  python launch.py --config=experiments/sweeps/layers.py --workdir=workdirs/sweep_layers
  python launch.py --config=experiments/sweeps/layers.py:base=configs/<sim config>.py --workdir=...

Runs each variant into workdir/<variant>/ and writes workdir/summary.{csv,md} with every
variant's final metrics.  Runnable once the base config's job (reward-model training) exists.
"""

from experiments.sweeps._base import sweep_config

VARIANTS = [(f"layers{n}", {"model.num_layers": n}) for n in (4, 8, 12)]


def get_config(arg=None):
    return sweep_config(arg, VARIANTS)
