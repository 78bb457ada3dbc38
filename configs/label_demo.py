r"""Annotation -> progress-label pipeline on a generated dataset (no data needed).

Command:
  python launch.py --config=configs/label_demo.py --workdir=workdirs/label_demo

Generates synthetic sparse (5 subtasks) and dense (8 subtasks) annotations with the T-shirt
protocols and portions of the paper, some with injected annotation defects, then validates them,
estimates the temporal priors, labels every frame, and draws a training batch of observation
windows.  Outputs in the workdir: labels.npz, label_summary.{json,txt}, progress_*.png,
window_example.png, sample_batch.npz, metrics.json (see sarm_jax/jobs/label_annotations.py).

To label your own annotations instead (JSON Lines, one episode per line):
  python launch.py --config=configs/label_demo.py --workdir=... \
      --config.synthetic.enabled=False --config.annotations=/path/annotations.jsonl

Variants (after ':'):
  smoke   a handful of episodes.
"""

import ml_collections

from configs import common
from configs import tshirt_sarm as tshirt
from sarm_jax.configlib import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, smoke=False)
    base = tshirt.get_config()
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.jobs.label_annotations:run"
    c.seed = 0
    c.fps = 30.0
    c.annotations = ""  # JSON Lines file; used when synthetic.enabled is False
    c.protocols = base.protocols
    c.reference_proportions = base.reference_proportions
    c.window = common.window()
    c.batch_size = 64
    c.num_plots = 4
    c.synthetic = ml_collections.ConfigDict()
    c.synthetic.enabled = True
    c.synthetic.task = "fold the T-shirt"
    c.synthetic.mean_seconds = 60.0
    c.synthetic.defect_rate = 0.1
    c.synthetic.protocols = ml_collections.ConfigDict({
        "sparse": {"num_episodes": 500, "portions": tshirt.SPARSE_REPORTED_PORTIONS},
        "dense": {"num_episodes": 200, "portions": tshirt.DENSE_REPORTED_PORTIONS},
    })
    if arg.smoke:
        c.synthetic.protocols.sparse.num_episodes = 12
        c.synthetic.protocols.dense.num_episodes = 6
        c.synthetic.mean_seconds = 20.0
        c.batch_size = 8
        c.num_plots = 1
    return c
