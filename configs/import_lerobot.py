r"""Imports a LeRobot v3.0 dataset into our RLDS/TFDS format, caches embeddings, serves windows.

Command:
  python launch.py --config=configs/import_lerobot.py --workdir=workdirs/import \
      --config.source=/path/to/lerobot_dataset [--config.output=/path/to/rlds_out] \
      [--config.encoder_checkpoint=/path/to/clip-vit-base-patch32]

With `encoder_checkpoint` (a local Hugging Face CLIP directory: config.json, model.safetensors,
vocab.json, merges.txt) every frame and task text is also encoded once into the frozen-embedding
cache beside the dataset, and a batch of training windows is served from it into
<workdir>/sample_batch.npz (see sarm_jax/jobs/import_lerobot.py).

Reads meta/info.json, meta/tasks.parquet, meta/episodes/*.parquet, data/*.parquet and
videos/<key>/*.mp4 (AV1 or H.264, decoded with PyAV), maps video keys to our cameras, reads
LeRobot's SARM subtask columns and meta/temporal_proportions_{sparse,dense}.json, and writes an
RLDS dataset (array_record shards + sarm_index.json + summary.{json,txt}) to `output`
(default <workdir>/rlds).  Nothing is left at `output` if the import fails; with resume=True
(the default here) a rerun continues after the episodes already imported.

Fields:
  cameras            'observation.images.top=top,observation.images.wrist=left_wrist';
                     empty: keys ending in top/left_wrist/right_wrist (a single key -> top)
  annotation_frames  'lerobot' (shared subtask boundaries, see sarm_jax/data/lerobot.py)
                     or 'inclusive' (frames used as given)
  resize             'HxW' to resize every frame at import (e.g. '224x224'); empty keeps sizes
  image_format       'raw' (lossless, fastest), 'png' (lossless, smaller) or 'jpeg' (lossy)

Variants (after ':'):
  smoke   imports only the first 2 episodes, without a progress bar.
"""

import ml_collections

from configs import common
from sarm_jax.configlib import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, smoke=False)
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.jobs.import_lerobot:run"
    c.source = ""
    c.output = ""
    c.name = ""
    c.cameras = ""
    c.state_key = "observation.state"
    c.action_key = "action"
    c.annotation_frames = "lerobot"
    c.resize = ""
    c.tolerance_s = 0.0  # 0: a quarter of a frame period
    c.image_format = "raw"
    c.holdout_fraction = 0.1
    c.split_seed = 0
    c.max_episodes = 0  # 0: all
    c.resume = True
    c.overwrite = False
    c.progress = True
    c.encoder_checkpoint = ""  # local CLIP directory; empty: import only
    c.encode_batch_size = 512
    c.seed = 0
    c.sample_batch_size = 8
    c.window = common.window()
    if arg.smoke:
        c.max_episodes = 2
    return c
