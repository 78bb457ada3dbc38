"""Diffusion-policy defaults, written once: every policy config starts from `policy_config()` and
overrides only what its task changes.

Values from Chi et al.'s Diffusion Policy reference (its low-dimensional UNet workspace unless
said otherwise) are marked [Chi]; values from the SARM paper [paper]; the rest are this
project's choices [ours].
"""

import ml_collections


def policy_config() -> ml_collections.ConfigDict:
    """The low-dimensional diffusion policy trained by BC (`mode="bc"`) or RA-BC (`"rabc"`)."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.mode = "bc"  # "bc" or "rabc" [paper: BC-All / BC-2min use "bc", RA-BC rows "rabc"]

    c.policy = ml_collections.ConfigDict()
    c.policy.horizon = 16  # [Chi] predicted actions per chunk
    c.policy.n_obs_steps = 2  # [Chi] observation history
    c.policy.n_action_steps = 8  # [Chi] executed actions per chunk; also RA-BC's delta [paper: stride = chunk]
    c.policy.observation = "low_dim"  # [ours] joint state + environment state (policy/observations.py)

    c.model = ml_collections.ConfigDict()
    c.model.kind = "unet"  # "unet" [Chi] or "transformer" [paper: the RL example's diffusion transformer]
    c.model.dtype = "auto"  # [ours] compute dtype: bfloat16 on GPUs, float32 on the CPU; params float32
    c.model.unet = ml_collections.ConfigDict()
    c.model.unet.down_dims = (256, 512, 1024)  # [Chi]
    c.model.unet.kernel_size = 5  # [Chi]
    c.model.unet.n_groups = 8  # [Chi] GroupNorm groups
    # [Chi] 256 in the low-dimensional workspace (its image/hybrid workspaces use 128).
    c.model.unet.diffusion_step_embed_dim = 256
    c.model.transformer = ml_collections.ConfigDict()
    c.model.transformer.n_layer = 8  # [Chi] low-dimensional transformer workspace
    c.model.transformer.n_head = 4  # [Chi]
    c.model.transformer.n_emb = 256  # [Chi]
    c.model.transformer.p_drop_emb = 0.0  # [Chi]
    c.model.transformer.p_drop_attn = 0.3  # [Chi]
    c.model.transformer.causal_attn = True  # [Chi]
    c.model.transformer.n_cond_layers = 0  # [Chi] 0: an MLP encodes the conditioning tokens

    c.diffusion = ml_collections.ConfigDict()
    c.diffusion.num_train_steps = 100  # [Chi]
    c.diffusion.beta_schedule = "squaredcos_cap_v2"  # [Chi]
    c.diffusion.prediction = "epsilon"  # [Chi] the only one implemented
    c.diffusion.num_inference_steps = 10  # [ours] DDIM steps (Chi's low-dim runs use 100 DDPM steps)
    c.diffusion.eta = 0.0  # [ours] deterministic DDIM given the initial noise
    c.diffusion.clip_sample = 1.0  # [Chi] clip_sample=True, range 1

    c.ema = ml_collections.ConfigDict()
    c.ema.power = 0.75  # [Chi]
    c.ema.max_value = 0.9999  # [Chi]
    c.ema.min_value = 0.0  # [Chi]
    c.ema.inv_gamma = 1.0  # [Chi]
    c.ema.update_after_step = 0  # [Chi]
    c.ema.evaluate_ema = True  # [Chi] use_ema: rollouts act with the EMA weights

    c.train = ml_collections.ConfigDict()
    c.train.batch_size = 256  # [Chi]
    c.train.learning_rate = 1e-4  # [Chi] AdamW
    c.train.betas = (0.95, 0.999)  # [Chi] (its transformer workspace: (0.9, 0.95), wd 1e-3)
    c.train.adam_eps = 1e-8  # [Chi]
    c.train.weight_decay = 1e-6  # [Chi]
    c.train.lr_schedule = "cosine"  # [Chi] linear warm-up from 0, cosine decay to 0
    c.train.warmup_steps = 500  # [Chi] (transformer workspace: 1000)
    c.train.num_steps = 40_000  # [paper] policies evaluated at 20k and 40k steps
    c.train.grad_clip_norm = 0.0  # [Chi] no clipping; > 0 clips the global norm
    c.train.log_every_steps = 100  # [ours]
    c.train.checkpoint_every_steps = 5000  # [ours]
    c.train.progress = True  # a progress bar
    c.train.resume = True  # False: start over, deleting the workdir's checkpoints

    c.rabc = ml_collections.ConfigDict()
    c.rabc.statistics = "online"  # [paper] Welford running stats; "global": once over all frames [LeRobot]
    # [ours] "auto": delta / L_5% of successful episode lengths (rabc.auto_kappa); a number
    # (given as text, e.g. --config.rabc.kappa=0.01 [paper]) fixes it.
    c.rabc.kappa = "auto"
    c.rabc.eps = 1e-6  # [paper]
    c.rabc.progress_head = "sparse"  # [ours] which labelled progress gives the deltas
    return c
