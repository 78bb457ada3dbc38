r"""SARM on the paper's T-shirt folding data: the exact recipe of the paper (Appendix).

Command:
  python launch.py --config=configs/tshirt_sarm.py --workdir=workdirs/tshirt_sarm \
      --config.data.datasets.sparse.path=/data/tshirt_sparse \
      --config.data.datasets.dense.path=/data/tshirt_dense

Trains the stage and subtask models with twin (sparse/dense) heads on the union of a
sparse-annotated dataset (5 subtasks, 500 episodes in the paper) and a dense-annotated one
(8 subtasks, 200 episodes), holding out 10% of each, and writes checkpoints, metrics and the
evaluation into the workdir.  The datasets are RLDS datasets of this project (import LeRobot v3
data with configs/import_lerobot.py).  The T-shirt data is private: without it the command
exits with a message naming the missing paths; `configs/label_demo.py` runs without any data.

Variants (after ':'):
  smoke   tiny model and 2 steps, for checking a dataset end to end.

Numbers from the paper are marked [paper]; the rest are this project's choices.
"""

import ml_collections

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
    arg = parse_arg(arg, smoke=False)
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.jobs.train_reward:run"  # the reward-model trainer
    c.seed = 0

    c.data = ml_collections.ConfigDict()
    c.data.datasets = ml_collections.ConfigDict({
        "sparse": {"path": "~/data/sarm/tshirt_sparse", "protocol": "sparse"},
        "dense": {"path": "~/data/sarm/tshirt_dense", "protocol": "dense"},
    })
    c.data.holdout_fraction = 0.1  # [paper] 10% of each dataset
    c.data.fps = 30  # [paper]
    c.data.cameras = ("top",)  # [paper] wrist cameras excluded from the final design
    c.data.use_joint_state = True  # [paper]
    c.data.train_on = ()  # dataset names trained on; empty: all
    c.data.cache_dir = ""  # default: beside each dataset
    c.data.decode = "auto"  # CLIP cache builds: "threads", worker "processes", or "auto" (processes on 8+ cores)
    c.data.assemble = "auto"  # CLIP cache builds join encoder batches on the "host", the "device" or auto (GPU: device)
    c.data.decode_workers = 0  # episodes a CLIP cache build decodes at once; 0: per thread/process default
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

    c.window = ml_collections.ConfigDict()
    c.window.observation_steps = 8  # [paper] 8 frames after the episode start (9 in all)
    c.window.frame_gap = 30  # [paper] 1 s at 30 fps
    c.window.max_rewind = 4  # [paper] up to four rewound frames
    c.window.rewind_prob = 0.8  # [paper]
    c.window.perturb_prob = 0.2  # [paper] language perturbation

    c.encoder = ml_collections.ConfigDict()
    c.encoder.kind = "clip"  # frozen; embeddings cached once per frame
    c.encoder.name = "clip-vit-base-patch32"  # [paper]
    c.encoder.checkpoint = "~/models/clip-vit-base-patch32"  # local Hugging Face directory
    c.encoder.embed_dim = 512
    c.encoder.image_size = 224

    c.model = ml_collections.ConfigDict()
    c.model.kind = "sarm"  # or "rewind" (the ReWiND baseline, matched backbone)
    c.model.dtype = "auto"  # bf16 compute on GPU, fp32 on CPU
    c.model.num_layers = 8  # [paper]
    c.model.num_heads = 12  # [paper]
    c.model.d_model = 768  # [paper]
    c.model.mlp_dim = 4 * 768
    c.model.head_layers = 2  # [paper] twin MLP heads of 2 layers x 512
    c.model.head_dim = 512  # [paper]
    c.model.dropout = 0.1
    c.model.stage_conditioning_gt_prob = 0.75  # subtask model sees the true stage this often in training
    c.model.fuse_models = "auto"  # both backbones in one vmapped step (on GPUs; same arithmetic)
    c.model.flat_params = "auto"  # GPUs: fused SARM per tensor with the small tensors packed, else one vector
    c.model.stage_prepass = "subset"  # a fixed count per batch sees the predicted stage; "full": Bernoulli
    c.model.attention = "xla"  # or "cudnn" (GPUs, bf16): jax.nn.dot_product_attention's implementation
    c.model.attention_keys = "mask"  # or "lengths": valid tokens first, key lengths instead of a mask
    # A query bias only: the same functions as "qkv" (see ATTENTION_BIASES), fewer bias gradients
    # (10,052 against 9,670 samples/s on an H200).  A config or checkpoint without the field: "qkv".
    c.model.attention_biases = "q"

    c.train = ml_collections.ConfigDict()
    c.train.optimizer = "adamw"  # [paper]
    c.train.learning_rate = 5e-5  # [paper]
    c.train.weight_decay = 1e-3  # [paper]
    c.train.batch_size = 64  # [paper]
    c.train.epochs = 2  # [paper]
    c.train.warmup_fraction = 0.05
    c.train.grad_clip_norm = 1.0
    c.train.adam_mu_dtype = "auto"  # AdamW's first moment in bf16 where the model computes in bf16 (GPUs: ~2-3% faster)
    c.train.grad_dtype = "auto"  # the large matrices' gradients in the compute dtype (bf16 on GPUs; same values)
    c.train.eval_every_steps = 500
    c.train.checkpoint_every_steps = 1000
    c.train.max_steps = -1  # -1: `epochs` decides
    c.train.log_every_steps = 50
    c.train.halt_after_steps = -1
    c.train.steps_per_call = 1  # optimizer steps per dispatch (a scan); log/eval/checkpoint periods its multiples
    c.train.progress = True

    c.eval = ml_collections.ConfigDict()
    c.eval.mode = "sparse"  # [paper] two-scheme models are evaluated in sparse mode
    c.eval.holdout_from = ()  # default: the hold-out of every trained dataset (union of each 10%)
    c.eval.batch_size = 1024
    c.eval.num_plots = 8
    c.eval.brightness = 0.0  # 0.3 for the paper's SARM (VB)
    c.eval.checkpoint = ""  # evaluate a model trained elsewhere instead of training
    # Policy rollouts (an RLDS dataset whose episodes carry tags['outcome'] in SE/PSE/FE), if any.
    c.eval.rollouts = ml_collections.ConfigDict({"path": "", "generator": ""})

    if arg.smoke:
        c.model.num_layers, c.model.num_heads, c.model.d_model = 1, 2, 32
        c.model.mlp_dim, c.model.head_dim = 64, 32
        c.train.batch_size, c.train.epochs = 4, 1
        c.train.max_steps = 2
        c.train.log_every_steps, c.train.eval_every_steps, c.train.checkpoint_every_steps = 1, 2, 2
        c.train.progress = False
        c.eval.batch_size, c.eval.num_plots = 64, 1
    return c
