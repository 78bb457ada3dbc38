r"""Ablation sweep. Observation steps 4 / 8 (paper default) / 12 at a fixed ~8 s horizon.

The horizon N * G is held at 8 s of frames (240 at 30 fps): N=4 at gap 60, N=8 at gap 30,
N=12 at gap 20 (paper Table "observation steps").

Command:
  python launch.py --config=experiments/sweeps/observation_steps.py --workdir=workdirs/sweep_obs_steps
  python launch.py --config=experiments/sweeps/observation_steps.py:base=configs/<sim config>.py --workdir=...

Runs each variant into workdir/<variant>/ and writes workdir/summary.{csv,md}.
"""

from experiments.sweeps._base import sweep_config

HORIZON_SECONDS = 8
FPS = 30
VARIANTS = [
    (f"steps{n}", {"window.observation_steps": n, "window.frame_gap": HORIZON_SECONDS * FPS // n})
    for n in (4, 8, 12)
]


def get_config(arg=None):
    return sweep_config(arg, VARIANTS)
