r"""Label every frame of a dataset with a trained reward model's progress (for RA-BC).

Command:
  python launch.py --config=configs/label_progress.py --workdir=workdirs/label \
      --config.checkpoint=../synthetic_sarm --config.dataset=../synthetic_sarm/data/sparse

Relative paths are under the workdir (here workdirs/label).

Writes <dataset>/progress/<name>.npz (per-frame progress under each protocol head, with
episode offsets) and <name>.json (settings and frames/s); see sarm_jax/data/progress.py.
With --config.lerobot_root=auto (a dataset imported from LeRobot) or =<LeRobot root>, also
LeRobot's RA-BC inputs: <LeRobot root>/sarm_progress.parquet (older releases) and the named
scores <LeRobot root>/scores/<name>.parquet of `lerobot-score` (sarm_jax/data/lerobot_progress.py).
"""

import ml_collections

from sarm_jax.configlib import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, smoke=False)
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.jobs.label_progress:run"
    c.check_workdir = "sarm_jax.jobs.label_progress:check_workdir"  # the model and datasets exist
    c.output_dirs = "sarm_jax.jobs.label_progress:output_dirs"  # the labels, beside each dataset
    c.checkpoint = ""  # a training workdir (or its checkpoints/ directory)
    c.dataset = ""  # an RLDS dataset directory of this project; several: comma-separated
    c.output = ""  # default: <dataset>/progress/; several datasets: <output>/<dataset name>/
    c.name = "sarm"
    c.batch_size = 64 if arg.smoke else 1024
    c.smoothing_window = 0  # frames; 0 = no smoothing
    # Also write LeRobot's sarm_progress.parquet (its RA-BC's input) into a LeRobot dataset root:
    # "auto" = the LeRobot dataset the labelled dataset was imported from; "" = off.
    c.lerobot_root = ""
    return c
