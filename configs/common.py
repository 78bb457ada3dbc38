"""Reward-model defaults, written once: every reward-model config starts from `reward_config()`
and overrides only what its task changes.

Values from the paper are marked [paper]; [LeRobot] marks LeRobot's values where the paper gives
none; the rest are this project's choices.
"""

import ml_collections


def window(observation_steps: int = 8, frame_gap: int = 30) -> ml_collections.ConfigDict:
    """The observation window: the episode's first frame, then `observation_steps` frames ending
    at t, `frame_gap` frames apart; up to `max_rewind` rewound frames."""
    return ml_collections.ConfigDict(dict(
        observation_steps=observation_steps,  # [paper] 8 frames after the episode start (9 in all)
        frame_gap=frame_gap,  # [paper] 30 frames: 1 s at 30 fps
        max_rewind=4,  # [paper] up to four rewound frames
        rewind_prob=0.8,  # [LeRobot]; the paper gives no probability
        perturb_prob=0.2,  # [LeRobot] language perturbation; the paper: "occasionally"
    ))


def _model() -> ml_collections.ConfigDict:
    """The reward model: the SARM transformer and its twin heads."""
    d = ml_collections.ConfigDict()
    d.kind = "sarm"  # or "rewind": the ReWiND baseline with the same backbone
    d.dtype = "auto"  # compute dtype: bfloat16 on GPUs, float32 on the CPU
    d.num_layers = 8  # [paper]
    d.num_heads = 12  # [paper]
    d.d_model = 768  # [paper]
    d.mlp_dim = 4 * 768
    d.head_layers = 2  # [paper] twin MLP heads of 2 layers x 512
    d.head_dim = 512  # [paper]
    d.dropout = 0.1
    d.stage_conditioning_gt_prob = 0.75  # the subtask model sees the true stage this often
    # [ours] Evaluate, label and checkpoint-serve an EMA of the parameters with this decay
    # (warmed up over the first steps, see reward/sarm_learner.py:update_ema); 0: the raw ones.
    d.ema_decay = 0.0
    return d


def _train() -> ml_collections.ConfigDict:
    """The optimiser, its schedule and the training loop's cadence."""
    d = ml_collections.ConfigDict()
    d.learning_rate = 5e-5  # [paper] AdamW
    d.weight_decay = 1e-3  # [paper]
    d.batch_size = 64  # [paper]
    d.epochs = 2  # [paper]
    d.max_steps = -1  # > 0: overrides epochs
    d.warmup_fraction = 0.05  # [ours] linear warmup, then cosine decay to 1% (the paper names neither)
    d.grad_clip_norm = 1.0  # [ours] global-norm clipping (not in the paper); 0: none
    # [ours] Pixel encoders: each training window's frames are shifted by up to this many
    # pixels (pad-and-crop, one offset per window and camera, as DrQ); 0: none.
    d.random_shift = 0
    d.log_every_steps = 50
    d.eval_every_steps = 500
    d.checkpoint_every_steps = 1000
    d.halt_after_steps = -1  # > 0: stop after this step (the run resumes later)
    d.progress = True
    d.resume = True  # False: start over, deleting the workdir's checkpoints
    return d


def _evaluation() -> ml_collections.ConfigDict:
    """The evaluation of a trained (or `checkpoint`-named) model."""
    d = ml_collections.ConfigDict()
    d.mode = "sparse"  # [paper] two-scheme models are evaluated through the sparse head
    d.holdout_from = ()  # dataset names whose hold-out is evaluated; empty: every trained one
    d.batch_size = 1024
    d.num_plots = 8
    d.bootstrap_resamples = 2000  # resamples of every bootstrap interval (Demo MSE, rho)
    d.brightness = 0.0  # > 0: evaluate on frames with brightness perturbed by up to this (VB)
    d.checkpoint = ""  # evaluate a model trained elsewhere instead of training
    # SE/PSE/FE rollouts: an RLDS dataset whose episodes carry tags['outcome'], or a generator.
    d.rollouts = ml_collections.ConfigDict({"path": "", "generator": ""})
    # [ours] Demonstrations whose pace varies (pauses), scored like the hold-out; empty: none.
    d.paced = ml_collections.ConfigDict({"path": "", "generator": ""})
    return d


def reward_config() -> ml_collections.ConfigDict:
    """The paper's SARM recipe with the CLIP encoder; `data.datasets` is for the task to fill."""
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.reward.train:train_and_evaluate"
    # Runs of this config that differ only in the seed (a sweep's seeds=N) train as one
    # vmapped computation through this job, each into its own workdir.
    c.packed_job = "sarm_jax.reward.train:train_and_evaluate_seeds"
    # Refuses a workdir this config cannot resume, or a missing eval.checkpoint, before the
    # launcher writes anything.
    c.check_workdir = "sarm_jax.reward.train:check_workdir"
    c.seed = 0

    c.data = ml_collections.ConfigDict()
    c.data.datasets = ml_collections.ConfigDict()  # name -> {path, protocol[, generator, generate]}
    c.data.train_on = ()  # dataset names trained on; empty: all
    c.data.cameras = ("top",)  # [paper] wrist cameras excluded from the final design
    c.data.use_joint_state = True  # [paper]
    c.data.cache_dir = ""  # frozen-embedding caches and frame stores; default: beside each dataset
    # [ours] The stores (pixels or embeddings, state) are held on the accelerator, and batches
    # gathered there, when they fit this fraction of its free memory; 0: always gather on the host.
    c.data.device_memory_fraction = 0.5
    c.protocols = ml_collections.ConfigDict()  # protocol -> subtask names; empty: from the datasets
    # [LeRobot] annotation_mode "single_stage": True trains SARM without subtask annotations, one
    # stage "task" covering each whole episode (sparse head only, prior 1) with target progress
    # t / (T - 1); annotations, where the datasets have them, only give the hold-out truth.
    c.data.single_stage = False

    c.window = window()

    c.encoder = ml_collections.ConfigDict()
    c.encoder.kind = "clip"  # "clip" (frozen, embeddings cached once per frame), "conv" or "state"
    c.encoder.checkpoint = "~/models/clip-vit-base-patch32"  # [paper] ViT-B/32, a local HF directory
    c.encoder.image_size = 224

    c.model = _model()
    c.train = _train()

    c.evals = ("demo_mse", "paced_demo_mse", "rollouts")  # sarm_jax.reward.evaluators, run in this order
    c.eval = _evaluation()
    return c


def small_model(c: ml_collections.ConfigDict, d_model: int, num_layers: int, num_heads: int) -> None:
    """A smaller transformer for CPU runs and tests (MLP 2x, heads d_model wide, no dropout)."""
    c.model.d_model, c.model.num_layers, c.model.num_heads = d_model, num_layers, num_heads
    c.model.mlp_dim, c.model.head_dim, c.model.dropout = 2 * d_model, d_model, 0.0


def smoke(c: ml_collections.ConfigDict, batch_size: int, max_steps: int, every: int) -> None:
    """A tiny model and a few steps, logged every step, evaluated and checkpointed `every` steps."""
    small_model(c, 32, 1, 2)
    c.train.batch_size, c.train.max_steps = batch_size, max_steps
    c.train.log_every_steps = 1
    c.train.eval_every_steps = c.train.checkpoint_every_steps = every
    c.eval.batch_size, c.eval.num_plots = 64, 1
