"""RA-QL fine-tuning (`configs/raql.py`): Diffusion-QL with progress rewards against continued
BC, both from one BC-pretrained diffusion policy.

`check_workdir(config, workdir)` is the launcher's check before anything is written;
`train_and_evaluate(config, workdir)`:
  1. the actor: restored from ``config.pretrained`` (a configs/policy_sim.py workdir,
     `load_pretrained`), or, with ``pretrain.steps > 0`` (smoke), created from
     ``config.policy_config`` and BC-trained here for that many steps;
  2. the data: ``data.path`` (default: the pretrained policy's dataset) as a `PolicyDataset`
     joined with ``data.labels`` and turned into chunk transitions (`rl.transitions`); reward
     "given" uses the episodes' success tags (1 on the step that ends a successful episode,
     the simulator's sparse success signal) and needs no labels; reward "sim" recomputes the
     simulator's reward from the stored frames (`rl.online.sim_rewards`), and
     ``data.progress_source`` "height" labels the frames with the built-in cube-height progress
     (`rl.online.height_reward`) instead of a label file;
  3. `finetune`: the arms of ``config.arms`` from the same actor with the fine-tuning optimizer
     of ``train`` (constant rate; the actor keeps its step count, so continued BC's EMA goes on
     as in pre-training, while RA-QL's EMA follows Diffusion-QL's schedule from its own count),
     ``train.num_steps`` updates each, "raql" and "bc" on the same batches, MJX evaluation of
     each arm every ``eval.every_steps`` when ``eval.worlds > 0``
     (`sarm_jax.policy.train.make_evaluator`);
  4. the "online" arm (`make_collector`, `rl.online`): RA-QL from the same start and critics as
     "raql", in rounds of collection by the current EMA actor in ``online.worlds`` MJX worlds into
     a device replay buffer (`rl.replay`) and ``online.updates_per_round`` updates on batches
     mixing buffer rows (``online.online_fraction``) with offline transitions. Progress rewards
     in the loop come from the reward model of ``online.reward_model``
     (`rl.inloop_reward.load_inloop_reward`) or the cube-height pair; "sim" rewards from the
     simulator.

Outputs: <arm>/checkpoints/ (final learners), curves.png (success rate and discounted return per
arm against the step, when evaluated), train_log.json (per arm: logged losses, evaluations;
the online arm's collection rounds under "collection"), eval files from the evaluator, and the
returned metrics (final losses and evaluations per arm).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import ml_collections
import numpy as np

from sarm_jax import loop
from sarm_jax.checkpoints import Checkpointer, stored_metadata
from sarm_jax.configlib import ConfigError, apply_overrides
from sarm_jax.envs.datasets import prepare_dataset
from sarm_jax.fileio import atomic_write_json
from sarm_jax.policy.data import PolicyDataset
from sarm_jax.policy.learner import PolicyLearner
from sarm_jax.rl import online, replay
from sarm_jax.rl.learner import DiffQLLearner, with_optimizer
from sarm_jax.rl.transitions import ChunkTransitions, chunk_transitions

ARMS = ("raql", "bc")  # the offline arms, trained side by side on the same batches
ALL_ARMS = ARMS + ("online",)
REWARD_KINDS = ("delta", "progress", "given", "sim")
PROGRESS_SOURCES = ("model", "height")
# The in-loop reward model's head for each label key of whole-dataset labelling.
LABEL_HEADS = {"progress_sparse": "sparse", "progress_dense": "dense", "progress": "sparse"}
REPLAY_TAG = 0x5A3  # fold_in tag of the online arm's buffer draws


def pretrained_metadata(workdir) -> dict:
    """The checkpoint metadata of a policy workdir.

    Raises:
      ConfigError: when ``<workdir>/checkpoints`` holds no finished diffusion-policy checkpoint.
    """
    ckdir = Path(workdir).expanduser() / "checkpoints"
    meta = stored_metadata(ckdir) if ckdir.is_dir() else None
    if meta is None:
        raise ConfigError(f"{workdir}: no finished checkpoint in {ckdir}; expected the workdir of a "
                          "configs/policy_sim.py run")
    if meta.get("kind") != "diffusion_policy":
        raise ConfigError(f"{ckdir}: metadata kind is {meta.get('kind')!r}, expected 'diffusion_policy'")
    return meta


def load_pretrained(workdir, seed: int = 0) -> tuple[PolicyLearner, ml_collections.ConfigDict, dict]:
    """(the latest `PolicyLearner` checkpoint of a policy workdir, its config, its metadata).

    Raises:
      ConfigError: when ``<workdir>/checkpoints`` holds no finished diffusion-policy checkpoint.
    """
    meta = pretrained_metadata(workdir)
    ckpt = Checkpointer(Path(workdir).expanduser() / "checkpoints")
    try:
        pconf = ml_collections.ConfigDict(meta["config"])
        obs_dim, action_dim = int(meta["obs_dim"]), int(meta["action_dim"])
        stats = {"obs": (np.zeros(obs_dim), np.ones(obs_dim)), "action": (np.zeros(action_dim), np.ones(action_dim))}
        kappa = meta.get("kappa")
        template = PolicyLearner.create(jax.random.key(int(seed)), pconf, obs_dim, action_dim, stats,
                                        kappa=kappa, global_deltas=np.zeros(1))
        actor = ckpt.restore(template)  # FileNotFoundError without a checkpoint
    finally:
        ckpt.close()
    return actor, pconf, meta


def success_rewards(data: PolicyDataset) -> np.ndarray:
    """[N] per-frame rewards: 1 at the step into the last frame of a successful episode, else 0."""
    r = np.zeros(data.num_frames, np.float32)
    ends = data.offsets[1:] - 1
    r[ends[data.success & (data.lengths > 1)] - 1] = 1.0
    return r


def make_transitions(config, data: PolicyDataset, env=None) -> ChunkTransitions:
    """The offline chunk transitions every arm trains on (module docstring, step 2); ``env`` (the
    task's, for its lift height) is needed for reward "sim" and progress source "height"."""
    kind = config.data.reward
    gamma = float(config.gamma)
    if kind == "given":
        return chunk_transitions(data, gamma, "given", success_rewards(data))
    if kind == "sim":
        return chunk_transitions(data, gamma, "given", online.sim_rewards(env, data.obs, data.offsets))
    if config.data.progress_source == "height":
        data = dataclasses.replace(data, progress=online.label_episodes(online.height_reward(env), data.obs,
                                                                        data.offsets))
    return chunk_transitions(data, gamma, kind)


def arms_of(config) -> tuple[str, ...]:
    arms = tuple(config.arms)
    unknown = [a for a in arms if a not in ALL_ARMS]
    if unknown or not arms or len(set(arms)) != len(arms):
        raise ConfigError(f"arms must be distinct names of {ALL_ARMS}, got {arms}")
    return arms


def check_rewards(config) -> None:
    """Raises ConfigError where the reward settings (configs/raql.py's docstring) do not fit."""
    d = config.data
    kind, source = d.reward, d.progress_source
    if kind not in REWARD_KINDS:
        raise ConfigError(f"data.reward must be one of {REWARD_KINDS}, got {kind!r}")
    if source not in PROGRESS_SOURCES:
        raise ConfigError(f"data.progress_source must be one of {PROGRESS_SOURCES}, got {source!r}")
    progress = kind in ("delta", "progress")
    if progress and source == "model" and not d.labels:
        raise ConfigError(f"data.reward={kind!r} needs data.labels: a progress label file from whole-dataset "
                          "labelling (configs/label_progress.py)")
    if progress and source == "height" and d.labels:
        raise ConfigError("data.progress_source='height' labels the frames itself; leave data.labels empty")
    if "online" in arms_of(config):
        if kind == "given":
            raise ConfigError("the online arm needs data.reward 'delta', 'progress' or 'sim': success tags "
                              "(reward 'given') exist only for stored episodes")
        if progress and source == "model" and not config.online.reward_model:
            raise ConfigError(f"the online arm with data.reward={kind!r} scores its worlds with a reward model: set "
                              "online.reward_model to its training workdir (the model that wrote data.labels)")


def check_schedule(train) -> None:
    """Refuses a learning-rate schedule: the actor keeps its step count (its EMA warm-up goes
    on), so a schedule would start wherever pre-training stopped."""
    if train.lr_schedule != "constant":
        raise ConfigError(f"train.lr_schedule must be 'constant' for fine-tuning, got {train.lr_schedule!r}")


def task_env(pconf, max_steps: int = 0):
    """The policy's task env (``pconf.task``, ``pconf.env`` overrides), with episodes of
    ``max_steps`` (0: the task's limit)."""
    from sarm_jax.envs import make_env

    overrides = dict(pconf.get("env", {}) or {})
    if int(max_steps) > 0:
        overrides["max_steps"] = int(max_steps)
    return make_env(pconf.get("task", "cube_lift"), **overrides)


def make_collector(config, pconf, env):
    """The online arm's collector (`rl.online.make_collector`) for the policy config ``pconf`` in
    ``env``, rewarded as ``config.data`` says."""
    p, o, d = pconf.policy, config.online, config.data
    kind = d.reward
    reward = None
    if kind != "sim":
        if d.progress_source == "height":
            reward = online.height_reward(env)
        else:
            from sarm_jax.envs.base import JOINT_STATE_SIZE
            from sarm_jax.rl.inloop_reward import load_inloop_reward

            head = LABEL_HEADS.get(d.label_key, "sparse")
            reward = online.RewardFns(*load_inloop_reward(o.reward_model, joint_dim=JOINT_STATE_SIZE, head=head))
    return online.make_collector(env, online.learner_policy(str(o.selection), int(o.n_candidates)),
                                 n_obs=int(p.n_obs_steps), n_action_steps=int(p.n_action_steps),
                                 horizon=int(p.horizon), steps=int(o.collect_steps), reward=reward, kind=kind,
                                 gamma=float(config.gamma), starts=str(o.starts))


def _scalars(info, arm: str, step: int) -> dict:
    scalars = {k: float(v) for k, v in jax.device_get(info).items()}
    if not all(math.isfinite(v) for v in scalars.values()):
        raise FloatingPointError(f"RA-QL arm {arm!r}: non-finite losses at step {step} ({scalars}); "
                                 "lower the learning rates or eta")
    return scalars


def _start_learners(config, actor: PolicyLearner, arms) -> dict:
    """Each arm's learner, all from `actor` with the fine-tuning optimizer of ``train``."""
    start = with_optimizer(actor, config.train)
    learners = {}
    if "raql" in arms or "online" in arms:
        # The online arm starts from the same critics as "raql": the arms differ in their data only.
        learners["raql"] = DiffQLLearner.create(jax.random.key(int(config.seed) + 1), config.rl, start)
    if "bc" in arms:
        # Continued BC samples with the RA-QL step count too, so all arms act alike.
        learners["bc"] = start.replace(
            num_inference_steps=int(config.rl.num_inference_steps) or start.num_inference_steps)
    if "online" in arms:
        learners["online"] = learners["raql"]
    if "raql" not in arms:
        learners.pop("raql", None)
    return learners


def _offline_arms(config, learners: dict, transitions: ChunkTransitions, history: dict, run_eval) -> None:
    """The offline arms' updates, side by side on the same batches (their cadence:
    `sarm_jax.loop`); updates ``learners`` and appends the logged losses to ``history``."""
    t = config.train
    total, batch_size = int(t.num_steps), int(t.batch_size)
    log_every = max(1, int(t.log_every_steps))
    every = int(config.eval.every_steps)
    run_eval(0)
    for step in range(total):
        # The same batch for both arms: they differ only in their objective.
        batch = transitions.sample(np.random.default_rng([int(config.seed), step]), batch_size)
        infos = {}
        if "raql" in learners:
            learners["raql"], infos["raql"] = learners["raql"].update(batch)
        if "bc" in learners:
            learners["bc"], infos["bc"] = learners["bc"].update({k: batch[k] for k in ("obs", "action")})
        done = step + 1
        if loop.itstime(done, log_every, total):
            for arm, info in infos.items():
                history[arm].append({"step": done, **_scalars(info, arm, done)})
        if loop.itstime(done, every, total):
            run_eval(done)


def finetune(config, workdir, actor: PolicyLearner, transitions: ChunkTransitions,
             evaluate=None, collector=None) -> tuple[dict, dict]:
    """Runs the arms of ``config.arms`` (module docstring); returns (final metrics, {"raql":
    DiffQLLearner, "bc": PolicyLearner, "online": DiffQLLearner} for the arms run).

    ``evaluate(policy_learner, step, arm) -> dict`` (or None) scores an arm's actor;
    ``collector`` (`make_collector`, or any function with its contract) serves the online arm.
    """
    workdir = Path(workdir)
    t = config.train
    check_schedule(t)
    arms = arms_of(config)
    if "online" in arms and collector is None:
        raise ValueError("the online arm needs a collector (make_collector)")
    offline_arms = [a for a in ARMS if a in arms]
    learners = _start_learners(config, actor, arms)
    history = {arm: [] for arm in arms}
    evals = {arm: [] for arm in arms}

    def run_eval(step, which):
        if evaluate is None:
            return
        for arm in which:
            out = evaluate(learners[arm] if arm == "bc" else learners[arm].actor, step, arm)
            if out is not None:
                evals[arm].append({"step": step, **out})

    if offline_arms:
        offline = {arm: learners[arm] for arm in offline_arms}
        _offline_arms(config, offline, transitions, history, lambda step: run_eval(step, offline_arms))
        learners.update(offline)
    log = {"history": history, "evals": evals}
    if "online" in arms:
        learners["online"], log["collection"] = _online_arm(config, learners["online"], transitions, collector,
                                                            history["online"], lambda step: run_eval(step, ["online"]))
    for arm in arms:
        ckpt = Checkpointer(workdir / arm / "checkpoints", max_to_keep=1)
        ckpt.save(int(t.num_steps), jax.device_get(learners[arm]))
        ckpt.close()
    atomic_write_json(workdir / "train_log.json", log)
    if any(evals.values()):
        from sarm_jax import plotting

        plotting.plot_arm_curves(workdir / "curves.png", evals, f"RA-QL vs continued BC ({', '.join(arms)})")
    return _final_metrics(arms, history, evals), learners


def _final_metrics(arms, history: dict, evals: dict) -> dict:
    metrics = {}
    for arm in arms:
        last = history[arm][-1] if history[arm] else {}
        metrics.update({f"{arm}/{k}": v for k, v in last.items() if k != "step"})
        for e in evals[arm][-1:]:
            metrics.update({f"{arm}/{k if k.startswith('eval_') else 'eval_' + k}": float(v) for k, v in e.items()
                            if isinstance(v, (int, float)) and k != "step"})
    return metrics


def _online_arm(config, learner: DiffQLLearner, transitions: ChunkTransitions, collector, history: list,
                run_eval) -> tuple[DiffQLLearner, list]:
    """The online arm's rounds (module docstring, step 4); appends logged losses and collection
    figures to ``history`` and returns (the final learner, one record per collection round: the
    update count before it, the buffer's size after it, running totals and the collector's scalar
    ``info``).

    A round whose buffer is still empty (no transition complete yet) is followed by another
    round instead of updates."""
    o, t = config.online, config.train
    seed, total, batch_size = int(config.seed), int(t.num_steps), int(t.batch_size)
    n_online, n_offline = replay.split_batch(batch_size, float(o.online_fraction))
    log_every = max(1, int(t.log_every_steps))
    every = int(config.eval.every_steps)
    worlds, per_round = int(o.worlds), max(1, int(o.updates_per_round))
    collect = jax.jit(collector)
    insert = jax.jit(replay.insert, donate_argnums=0)
    state = collector.init(online.collect_keys(int(o.seed), worlds))
    key = jax.random.fold_in(jax.random.key(seed), REPLAY_TAG)
    buffer, rounds = None, []
    totals = {"env_steps": 0, "total_episodes": 0, "total_successes": 0}
    run_eval(0)
    done = 0
    while done < total:
        state, batch, mask, info = collect(state, learner)
        buffer = replay.ReplayBuffer.create(int(o.capacity), batch) if buffer is None else buffer
        buffer = insert(buffer, batch, mask)
        got = jax.device_get({k: v for k, v in info.items() if isinstance(v, jax.Array) and v.ndim == 0})
        totals["env_steps"] += worlds * int(o.collect_steps)
        totals["total_episodes"] += int(got.get("episodes", 0))
        totals["total_successes"] += int(got.get("successes", 0))
        size = int(buffer.size)
        rounds.append({"round": len(rounds), "step": done, "buffer_size": size,
                       **{k: float(v) for k, v in got.items()}, **totals})
        if n_online and size == 0:
            continue
        for _ in range(min(per_round, total - done)):
            offline = transitions.sample(np.random.default_rng([seed, 0x0E, done]), n_offline) if n_offline else None
            learner, info_q = learner.update(replay.sample_mixed(buffer, jax.random.fold_in(key, done), offline,
                                                                 n_online))
            done += 1
            if loop.itstime(done, log_every, total):
                history.append({"step": done, **_scalars(info_q, "online", done), "buffer_size": size, **totals})
            if loop.itstime(done, every, total):
                run_eval(done)
    return learner, rounds


def _pretrain(config, data: PolicyDataset) -> PolicyLearner:
    pconf = config.policy_config
    actor = PolicyLearner.create(jax.random.key(int(config.seed)), pconf, data.obs_dim, data.action_dim, data.stats())
    for step in range(int(config.pretrain.steps)):
        batch = data.sample(np.random.default_rng([int(config.seed), 0xB0, step]), int(pconf.train.batch_size))
        actor, _ = actor.update({k: batch[k] for k in ("obs", "action")})
    return actor


def check_workdir(config, workdir) -> None:
    """The launcher's check, before anything is written: the arms and reward settings fit
    (`check_rewards`), the optimizer's schedule is constant, and the actor has a source:
    ``pretrained`` holds a finished diffusion-policy checkpoint, or ``pretrain.steps > 0``."""
    del workdir  # RA-QL writes only final checkpoints: nothing in the workdir to resume
    if config.pretrained:
        pretrained_metadata(config.pretrained)
    elif int(config.pretrain.steps) <= 0:
        raise ConfigError("configs/raql.py needs pretrained=<policy workdir> (or pretrain.steps > 0)")
    check_rewards(config)
    check_schedule(config.train)


def _actor_and_data(config, workdir: Path):
    """(the actor or None when it is pre-trained here, its policy config, `config` with the
    dataset's path resolved: ``data.path``, default the pretrained policy's, generated when
    missing)."""
    if config.pretrained:
        actor, pconf, _ = load_pretrained(config.pretrained, int(config.seed))
        path = config.data.path or str(pconf.data.path)
    else:
        actor, pconf, path = None, config.policy_config, config.data.path
    entry = apply_overrides(config.data, {"path": path})
    config = apply_overrides(config, {"data.path": prepare_dataset(entry, "raql_data", workdir,
                                                                   int(config.seed) * 1000 + 11)})
    return actor, pconf, config


def _evaluator(config, pconf, workdir: Path):
    """``evaluate(learner, step, arm)``: the policy's MJX evaluation of an arm in ``eval.worlds``
    worlds, its files under <workdir>/<arm>/; None without worlds."""
    if int(config.eval.worlds) <= 0:
        return None
    from sarm_jax.policy import train as policy_train

    econf = ml_collections.ConfigDict(pconf.to_dict())
    econf.eval = config.eval
    evaluator = policy_train.make_evaluator(econf, int(config.eval.worlds))

    def evaluate(learner, step, arm):
        (workdir / arm).mkdir(parents=True, exist_ok=True)
        return policy_train._evaluate(econf, evaluator, learner, step, workdir / arm)

    return evaluate


def train_and_evaluate(config, workdir: str) -> dict[str, float]:
    """RA-QL fine-tuning into `workdir` (module docstring); returns the final metrics."""
    workdir = Path(workdir)
    check_workdir(config, workdir)
    arms = arms_of(config)
    actor, pconf, config = _actor_and_data(config, workdir)
    d = config.data
    kind, source = d.reward, d.progress_source
    labels = d.labels if kind in ("delta", "progress") and source == "model" else ""
    p = pconf.policy
    data = PolicyDataset.open(d.path, labels=labels or None, label_key=d.label_key, n_obs_steps=int(p.n_obs_steps),
                              horizon=int(p.horizon), n_action_steps=int(p.n_action_steps))
    if actor is None:
        actor = _pretrain(config, data)
    # One env serves the reward definitions and the online worlds (episodes of online.max_steps).
    needs_env = "online" in arms or kind == "sim" or (kind in ("delta", "progress") and source == "height")
    env = task_env(pconf, int(config.online.max_steps)) if needs_env else None
    transitions = make_transitions(config, data, env)
    collector = make_collector(config, pconf, env) if "online" in arms else None
    print(f"RA-QL: {len(transitions)} chunk transitions ({kind} rewards) from {data.num_episodes} episodes of "
          f"{data.path}; {int(config.train.num_steps)} updates per arm ({', '.join(arms)})")
    return finetune(config, workdir, actor, transitions, _evaluator(config, pconf, workdir), collector)[0]
