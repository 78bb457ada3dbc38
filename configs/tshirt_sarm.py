r"""SARM on the paper's T-shirt folding data: the exact recipe of the paper (Appendix).

Command:
  python launch.py --config=configs/tshirt_sarm.py --workdir=workdirs/tshirt_sarm \
      --config.data.datasets.sparse.path=/data/tshirt_sparse \
      --config.data.datasets.dense.path=/data/tshirt_dense

Trains the stage and subtask models with twin (sparse/dense) heads on the union of a
sparse-annotated dataset (5 subtasks, 500 episodes in the paper) and a dense-annotated one
(8 subtasks, 200 episodes), each with its 10% hold-out split, over frozen CLIP ViT-B/32
embeddings (cached once per frame) and joint state, and writes checkpoints, metrics and the
evaluation into the workdir.  The datasets are RLDS datasets of this project (import LeRobot v3
data with configs/import_lerobot.py, which makes the hold-out split).  The T-shirt data is
private: without it the command exits with a message naming the missing paths;
`configs/label_demo.py` runs without any data.

Variants (after ':', comma-separated):
  own     your own task: one dataset (`data.datasets.data.path`, e.g. a LeRobot dataset imported
          by configs/import_lerobot.py) trained under every protocol it annotates (sparse, and
          dense when present), with the subtask names its annotations give:
            python launch.py --config=configs/tshirt_sarm.py:own --workdir=workdirs/my_sarm \
                --config.data.datasets.data.path=/data/my_rlds
          A dataset without subtask annotations trains with --config.data.single_stage=True
          (one stage covering each episode, configs/common.py).
  smoke   tiny model and 2 steps, for checking a dataset end to end.

The recipe is `configs/common.py`'s defaults, whose paper values are marked there.
"""

import ml_collections

from configs import common
from sarm_jax.configlib import parse_arg

SPARSE_SUBTASKS = (  # [paper] appendix table "Average temporal portion"
    "Grab the T-shirt from the pile",
    "Move the T-shirt to the center",
    "Flatten the T-shirt out",
    "Fold the T-shirt",
    "Put folded T-shirt into corner",
)
SPARSE_REPORTED_PORTIONS = (0.05, 0.05, 0.25, 0.55, 0.10)  # [paper], reference only
DENSE_SUBTASKS = (  # [paper]
    "Grab T-shirt and move to center",
    "Flatten out the T-shirt",
    "Grab near side and fold",
    "Grab far side and fold",
    "Rotate the T-shirt 90 deg",
    "Grab bottom and fold",
    "Grab 2/3 side and fold",
    "Put folded T-shirt into corner",
)
DENSE_REPORTED_PORTIONS = (0.09, 0.26, 0.15, 0.13, 0.08, 0.09, 0.09, 0.11)  # [paper], sums to 1.00


def get_config(arg=None):
    arg = parse_arg(arg, own=False, smoke=False)
    c = common.reward_config()
    if arg.own:
        c.data.datasets = ml_collections.ConfigDict({"data": {"path": "", "protocol": ""}})
        c.data.missing_hint = ("Set --config.data.datasets.data.path to a dataset of this project with subtask "
                               "annotations; import LeRobot v3 data with configs/import_lerobot.py")
        if arg.smoke:
            common.smoke(c, batch_size=4, max_steps=2, every=2)
        return c
    c.data.datasets = ml_collections.ConfigDict({
        "sparse": {"path": "~/data/sarm/tshirt_sparse", "protocol": "sparse"},
        "dense": {"path": "~/data/sarm/tshirt_dense", "protocol": "dense"},
    })
    c.data.missing_hint = (
        "It needs two RLDS datasets of T-shirt folding demonstrations written by sarm_jax "
        "(top camera at 30 fps, joint state, subtask annotations under the 'sparse' protocol "
        f"{list(SPARSE_SUBTASKS)} and the 'dense' protocol {list(DENSE_SUBTASKS)}); import "
        "LeRobot v3 data with configs/import_lerobot.py and pass the paths with "
        "--config.data.datasets.sparse.path=... --config.data.datasets.dense.path=...\n"
        "To run without private data: python launch.py --config=configs/label_demo.py --workdir=workdirs/demo"
    )
    c.protocols = ml_collections.ConfigDict({"sparse": SPARSE_SUBTASKS, "dense": DENSE_SUBTASKS})
    c.reference_proportions = ml_collections.ConfigDict(
        {"sparse": SPARSE_REPORTED_PORTIONS, "dense": DENSE_REPORTED_PORTIONS}
    )
    if arg.smoke:
        common.smoke(c, batch_size=4, max_steps=2, every=2)
        c.train.epochs = 1
    return c
