r"""RA-QL (paper Appendix, "Reinforcement Learning Example"): Diffusion-QL fine-tuning of a
BC-pretrained diffusion policy with SARM rewards, against continued BC from the same checkpoint.

Pre-training (`:pretrain`, job `sarm_jax.jobs.raql_pretrain:run`), then fine-tuning from it:
  python launch.py --config=configs/raql.py:pretrain --workdir=workdirs/raql_pretrain
  python launch.py --config=configs/raql.py:offline --workdir=workdirs/raql_pretrain/raql_offline \
      --config.pretrained=workdirs/raql_pretrain/policy \
      --config.data.path=workdirs/raql_pretrain/data/lift_rl_demos \
      --config.data.labels=workdirs/raql_pretrain/data/lift_rl_demos/progress/sarm.npz
  python launch.py --config=configs/raql.py:pretrain,smoke --workdir=/tmp/raql_pretrain_smoke  # CPU, ~1-2 min
The pretrain job writes that follow-up command, with absolute paths, to
<workdir>/next_command.txt (and prints it; next_command_online.txt: the same for `:online`
with `--config.online.reward_model=<workdir>/reward_sarm`).  Its stages, each skipped when its
metrics.json exists (a rerun continues where it stopped): data/ (only the `lift_rl_demos` set
of configs/make_sim_dataset.py:cube_lift: 300 expert demonstrations, the first 100 annotated
under the sparse and dense protocols), policy/ (BC pre-training of the diffusion transformer
policy on all 300: configs/policy_sim.py as `_policy_stage` sets it), reward_sarm/ (SARM
of configs/sim_sarm.py:state, encoder "env_state", on the annotated episodes: 90 trained on,
the set's deterministic 10% hold-out of them for the Demo MSE; rollout evaluation on sim_sarm's
own SE/PSE/FE set, generated into data/reward_rollouts), label_sarm/ (every frame of the expert
set labelled: data/lift_rl_demos/progress/sarm.npz, what `:offline` reads as `data.labels`),
and metrics.json (per stage its final metrics), outputs.json (the paths).  `pretrain,smoke`:
8 expert episodes (6 annotated) at 32x32, a 1-layer transformer trained 6 steps with no MJX
evaluation, the smoke SARM (4 steps, Demo MSE only) and a follow-up command sized like `:smoke`.

Commands:
  python launch.py --config=configs/raql.py:offline --workdir=workdirs/raql_offline \
      --config.pretrained=workdirs/policy_bc_all --config.data.labels=<dataset>/progress/sarm.npz
  python launch.py --config=configs/raql.py:online --workdir=workdirs/raql_online \
      --config.pretrained=workdirs/policy_bc_all --config.data.labels=<dataset>/progress/sarm.npz \
      --config.online.reward_model=workdirs/sim_sarm_state
  python launch.py --config=configs/raql.py:smoke --workdir=/tmp/raql_smoke
  python launch.py --config=configs/raql.py:online,smoke --workdir=/tmp/raql_online_smoke

`pretrained` is the workdir of a configs/policy_sim.py run: its `checkpoints/` (latest step) and
`checkpoints/model_metadata.json` (the policy's config) are restored into a `PolicyLearner`.
Data: `data.path` (default: the dataset that policy trained on, from its metadata) joined with
the per-frame progress of `data.labels` (`data.label_key`), turned into chunk transitions
(`sarm_jax.rl.transitions`: `data.reward` "delta" by default, "progress" as the option; gamma
0.995). Both arms start from the checkpoint with the same fresh optimizer (`train`), and take
`train.num_steps` updates of batch `train.batch_size`: "raql" (`sarm_jax.rl.learner`, settings
in `rl`) and "bc" (`PolicyLearner.update`). Evaluation: `eval.worlds` MJX worlds every
`eval.every_steps` (the paper: 10 rollouts every 500 steps; 0 worlds: none), success rate and
discounted return per arm.

The "online" arm (`arms`; `sarm_jax.rl.online`, settings in `online`) starts from the same
checkpoint and critics as "raql" and alternates rounds: `online.collect_steps` control steps of
the current EMA actor in `online.worlds` auto-resetting MJX worlds (episodes of
`online.max_steps`, 0: the task's limit), their chunk transitions into a device replay buffer
of `online.capacity` (`sarm_jax.rl.replay`), then `online.updates_per_round` RA-QL updates on
batches whose `online.online_fraction` comes from the buffer and the rest from the offline
transitions, until `train.num_steps` updates; evaluated as the other arms.

Rewards: `data.reward` is the per-step kind ("delta" | "progress" of a per-frame progress,
"given": 1 on the step that ends a successful episode (offline only), "sim": the simulator's
reward, recomputed from the stored frames offline); the progress comes from
`data.progress_source`: "model" (offline the labels of `data.labels`, from whole-dataset
labelling; online a reward model in the loop, `online.reward_model`: a SARM or ReWiND training
workdir whose encoder reads simulator state, e.g. configs/sim_sarm.py:state, the model that
wrote `data.labels`) or "height" (the built-in cube-height progress of `sarm_jax.rl.online`, for
smoke runs). Every arm trains on the same offline transitions.

Outputs: <arm>/checkpoints/ (the final learner of each arm of `arms`), curves.png (success and
return per arm against the step; notebooks/04_raql.ipynb draws it from the workdir), train_log.json (every
arm's logged losses and evaluations, and the online arm's collection rounds), <arm>/eval_<step>.json
(`policy.train`'s evaluation summary), metrics.json (written by the launcher).

Variants (after ':'): offline (default; the paper's 10k steps) | online (offline's arms plus the
online arm in 1,024 worlds) | pretrain (the pre-training job above; pretrain,smoke: its CPU size;
pretrain,rewind: ReWiND as its reward model)
| smoke (no checkpoint needed: the tiny UNet policy of configs/policy_sim.py:smoke BC-trained
here for 20 steps on the smoke cube-lift set generated into the workdir, rewards "given" = 1 on
the step that ends a successful episode (no label file), 20 updates per arm, no evaluation);
online,smoke runs the three arms at that size with the online arm in 4 worlds of 40-step
episodes and delta rewards of the cube-height progress.
"""

import ml_collections

from configs import label_progress, make_sim_dataset, policy_sim, sim_sarm
from sarm_jax.configlib import ConfigError, parse_arg


def rl_config() -> ml_collections.ConfigDict:
    """Diffusion-QL's settings ([DQL]: the reference agents/ql_diffusion.py and its paper's
    hyperparameters; [ours] otherwise)."""
    r = ml_collections.ConfigDict()
    r.eta = 1.0  # [DQL] weight of the Q term; tuned per task (small for good data)
    r.tau = 0.005  # [DQL] Polyak rate of the target critics
    r.max_q_backup = False  # [DQL] option: max over sampled a' per critic, then min
    r.n_backup_samples = 10  # [DQL]
    r.num_inference_steps = 5  # [DQL] 5 diffusion steps; here DDIM steps for a~, a' and evaluation
    r.remat = True  # [ours] jax.checkpoint each denoiser call of the differentiated sampler
    r.critic_hidden = (256, 256, 256)  # [DQL] Mish MLPs
    r.critic_lr = 3e-4  # [DQL] Adam
    r.critic_grad_clip = 1.0  # [DQL] grad_norm default; 0: no clipping
    r.ema_decay = 0.995  # [DQL]
    r.ema_every = 5  # [DQL]
    r.ema_start = 1000  # [DQL] step_start_ema
    return r


def online_config() -> ml_collections.ConfigDict:
    """The online arm's settings ([ours] unless marked)."""
    o = ml_collections.ConfigDict()
    o.worlds = 1024  # [ours] >= 1,024 MJX worlds collecting in parallel
    o.collect_steps = 32  # control steps per world per round (one lax.scan)
    o.updates_per_round = 20  # RA-QL updates after each round (~1,600 env steps per update)
    o.capacity = 1_000_000  # replay rows (chunk transitions), ~1 KB each on the device
    o.online_fraction = 0.5  # [RLPD] half of each batch from the buffer, half offline
    o.reward_model = ""  # the reward model's training workdir (data.progress_source "model")
    o.max_steps = 0  # episode limit of the collection worlds; 0: the task's (cube-lift: 1,000)
    o.selection = "ema"  # action selection while collecting (`DiffQLLearner.act`)
    o.n_candidates = 50
    o.starts = "all"  # transitions at every frame, as offline; "query": at fresh chunks only
    o.seed = 20_000  # collection worlds: `online.collect_keys(seed, worlds)`
    return o


def _set_config(smoke: bool) -> ml_collections.ConfigDict:
    """configs/make_sim_dataset.py:cube_lift reduced to its expert set `lift_rl_demos` ([paper]
    300 expert demonstrations, the first 100 annotated under both protocols); smoke: 8 episodes
    (6 annotated) at 32x32."""
    sim = make_sim_dataset.get_config("cube_lift,resolution=32" if smoke else "cube_lift")
    spec = next(s for s in sim.sets if s.name == "lift_rl_demos")
    if smoke:
        spec.update(name="lift_rl_demos_smoke", episodes=8, annotate=6)
        sim.render_processes = 1
    sim.sets = (spec,)
    return sim


def _policy_stage(entry, smoke: bool) -> ml_collections.ConfigDict:
    """configs/policy_sim.py on the whole expert set: [paper] pure BC pre-training of a diffusion
    transformer policy."""
    c = policy_sim.get_config("smoke" if smoke else None)
    c.data = entry
    c.mode = "bc"
    c.model.kind = "transformer"
    # [Chi] the transformer workspace's optimizer (policy_common.py: betas (0.9, 0.95), wd 1e-3,
    # 1,000 warm-up steps); lr 1e-4 as policy_sim; policy_sim's 40k steps (the paper gives none
    # for pre-training).
    c.train.update(betas=(0.9, 0.95), weight_decay=1e-3, warmup_steps=1000, num_steps=40_000)
    c.eval.worlds = 256  # BC's success before fine-tuning (policy_sim's at_steps and end)
    if smoke:
        c.model.transformer.update(n_layer=1, n_emb=16, n_head=2, p_drop_attn=0.0)
        c.train.update(warmup_steps=2, num_steps=6)  # policy_sim:smoke's
        c.eval.worlds = 0  # no MJX evaluation
    return c


def _reward_stage(entry, rm: str, smoke: bool) -> ml_collections.ConfigDict:
    """configs/sim_sarm.py:state (encoder "env_state", so that the same model also scores MJX
    worlds in the loop) on the annotated episodes of the expert set: one dataset entry whose
    `protocol` is empty, so both annotation protocols train the twin heads.  The SE/PSE/FE
    rollouts and the paced demonstrations (sim_sarm's own) are generated into
    ../data/reward_rollouts and ../data/reward_paced; smoke: neither."""
    c = sim_sarm.get_config(",".join(a for a in ("smoke" if smoke else "", "state",
                                                 "rewind" if rm == "rewind" else "") if a))
    c.data.datasets = ml_collections.ConfigDict({"expert": {
        "path": entry.path, "protocol": "", "generator": entry.generator, "generate": entry.generate.to_dict()}})
    if smoke:
        c.evals = ("demo_mse",)
        c.eval.rollouts = ml_collections.ConfigDict({"path": "", "generator": ""})
    else:
        c.eval.rollouts.path = "../data/reward_rollouts"
        c.eval.paced.path = "../data/reward_paced"
    return c


def pretrain_config(smoke: bool = False, rm: str = "sarm") -> ml_collections.ConfigDict:
    """`:pretrain`: the stages of `sarm_jax.jobs.raql_pretrain`, each run as given into
    <workdir>/<stage>/ (relative paths under that directory): `data` (the expert set into
    data/), `policy` (BC pre-training), `reward_<rm>` (SARM, or ReWiND with `rewind`) and
    `label_<rm>` (whole-dataset labelling).  Any field of a stage can be overridden on the
    command line, e.g. --config.stages.policy.train.num_steps=20000; `next.overrides` are
    nested fields of the follow-up configs/raql.py:offline."""
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.jobs.raql_pretrain:run"
    sim = _set_config(smoke)
    # The expert set as a dataset entry, seen from a stage directory beside data/.
    entry = policy_sim.set_entry(sim, sim.sets[0], f"../data/{sim.sets[0].name}")
    label = label_progress.get_config("smoke" if smoke else None)
    label.update(checkpoint=f"../reward_{rm}", dataset=entry.path, name=rm)
    c.stages = ml_collections.ConfigDict({
        "data": sim, "policy": _policy_stage(entry, smoke), f"reward_{rm}": _reward_stage(entry, rm, smoke),
        f"label_{rm}": label})
    c.next = ml_collections.ConfigDict({
        "config": "configs/raql.py",  # the follow-up: its :offline (and :online) variant
        "workdir": "raql_offline",  # under this job's workdir
        "online_workdir": "raql_online",
        "overrides": ml_collections.ConfigDict(),  # nested fields of the follow-up's config
    })
    if smoke:
        c.next.overrides = ml_collections.ConfigDict({
            "train": {"batch_size": 8, "num_steps": 20, "log_every_steps": 5, "checkpoint_every_steps": 10,
                      "progress": False},
            "rl": {"num_inference_steps": 2, "ema_start": 5},
            "eval": {"worlds": 0},
        })
    return c


def get_config(arg=None):
    a = parse_arg(arg, offline=False, online=False, smoke=False, pretrain=False, rewind=False)
    if a.pretrain and (a.offline or a.online):
        raise ConfigError("choose one of 'pretrain', 'offline' or 'online'")
    if a.rewind and not a.pretrain:
        raise ConfigError("'rewind' selects the pretrain job's reward model: use it with 'pretrain'")
    if a.pretrain:
        return pretrain_config(a.smoke, "rewind" if a.rewind else "sarm")
    if a.offline and a.smoke:
        raise ConfigError("choose one of 'offline' or 'smoke'")
    if a.offline and a.online:
        raise ConfigError("choose one of 'offline' or 'online'")
    c = ml_collections.ConfigDict()
    c.job = "sarm_jax.rl.train:train_and_evaluate"
    # The reward settings and the pretrained checkpoint are checked before anything is written.
    c.check_workdir = "sarm_jax.rl.train:check_workdir"
    c.seed = 0
    c.pretrained = ""  # workdir of a configs/policy_sim.py run (required unless smoke)
    c.gamma = 0.995  # [paper]
    c.rl = rl_config()
    c.arms = ("raql", "bc")  # of "raql", "bc", "online"
    c.data = ml_collections.ConfigDict({"path": "", "labels": "", "label_key": "progress_sparse", "reward": "delta",
                                        "progress_source": "model"})
    c.online = online_config()
    c.train = ml_collections.ConfigDict({
        "batch_size": 256,  # [DQL]
        "num_steps": 10_000,  # [paper] 10k fine-tuning steps per arm
        "learning_rate": 3e-4,  # [DQL] actor lr
        "lr_schedule": "constant",  # [DQL] lr_decay off
        "warmup_steps": 0,
        "betas": (0.9, 0.999),  # [DQL] Adam
        "adam_eps": 1e-8,
        "weight_decay": 0.0,  # [DQL] Adam
        "grad_clip_norm": 1.0,  # [DQL] actor grad_norm
        "log_every_steps": 100,
        "checkpoint_every_steps": 1000,
        "progress": True,
    })
    c.eval = ml_collections.ConfigDict({
        "worlds": 10,  # [paper] 10 randomised rollouts per evaluation
        "every_steps": 500,  # [paper]
        "max_steps": 0,  # 0: the task's episode limit (cube-lift: 1,000 steps [paper])
        "seed": 10_000,
        "render": False,
        "step_limits": (),
    })
    c.pretrain = ml_collections.ConfigDict({"steps": 0})  # > 0: BC pre-training here (smoke)
    if a.smoke:
        c.policy_config = policy_sim.get_config("smoke")
        c.data = policy_sim.data_entry("cube_lift", smoke=True)
        c.data.reward = "given"  # success tags as a sparse reward: no reward model needed
        c.data.progress_source = "model"
        c.pretrain.steps = 20
        c.rl.critic_hidden = (32, 32, 32)
        c.rl.num_inference_steps = 2
        c.rl.ema_start = 5
        c.train.update(batch_size=8, num_steps=20, log_every_steps=5, checkpoint_every_steps=10)
        c.eval.worlds = 0
    if a.online:
        c.arms = ("raql", "bc", "online")
        if a.smoke:
            c.data.update(reward="delta", progress_source="height")  # no reward model needed
            c.online.update(worlds=4, collect_steps=16, updates_per_round=5, capacity=4096, max_steps=40,
                            n_candidates=4)
    return c
