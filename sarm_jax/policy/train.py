"""Train diffusion policies by BC or RA-BC on one dataset, and evaluate them in MJX.

`train_and_evaluate(config, workdir)` trains one policy; `train_and_evaluate_many(configs,
workdirs)` trains several that differ only in their seed and their per-sample weighting
(`PACKABLE`: BC's weight 1, or RA-BC's progress weights from a label file) as one computation;
`check_workdir(config, workdir)` is the launcher's check before anything is written:
  1. opens `config.data.path` (generated first when `config.data.generator` says so,
     `sarm_jax.envs.datasets`; relative paths under the workdir) once as a
     `PolicyDataset`, optionally a named subset (`data.subset`, e.g. the fastest successful
     episodes), and joins each RA-BC run's whole-dataset progress label file (`data.labels`);
  2. trains the runs' `PolicyLearner`s stacked along a leading axis and updated by one vmapped,
     jitted step, with data parallelism over all devices.  Each run keeps its own parameters,
     EMA, optimizer state, PRNG stream and RA-BC statistics; runs of one seed share that seed's
     batches (the frames a run alone with that seed draws).  Each run checkpoints every
     `train.checkpoint_every_steps` into its own workdir and resumes from the latest checkpoint
     there (a checkpoint of a different model, mode or data is refused, naming the fields);
  3. at each step of `eval.at_steps` (and at the end) rolls each run's EMA policy out in
     `eval.worlds` MJX worlds of `config.task` (0: no evaluation) and logs success with Wilson
     intervals.

Outputs, per workdir: checkpoints/, tensorboard/, train_log.csv, eval_<step>.json,
success_curve.png, rollouts_<step>.png (a strip of frames of a few worlds, when `eval.render` is
on), metrics.json (written by the launcher).  RA-BC's kappa is resolved here ("auto":
`rabc.auto_kappa` over the training set's successful episodes) and logged with the weight
statistics of every logged step.  Each run's results equal those of the run alone up to
floating-point reassociation.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax import loop, parallel
from sarm_jax.checkpoints import Checkpointer, stored_metadata
from sarm_jax.configlib import ConfigError, apply_overrides
from sarm_jax.envs.datasets import prepare_dataset
from sarm_jax.fileio import atomic_write_csv, atomic_write_json, under
from sarm_jax.policy import rabc
from sarm_jax.policy.data import PolicyDataset
from sarm_jax.policy.learner import PolicyLearner, train_step

# Fields whose change makes a workdir's checkpoint another experiment (resume refused).
IDENTITY = ("mode", "policy", "model", "diffusion", "rabc", "data.path", "data.subset", "data.labels",
            "data.label_key", "task", "seed")
# What runs trained together may differ in: the seed, and what sets each sample's weight.  A
# `data.subset` is other data, not a weighting: as a 0/1 weight over the all-data stream, a run on
# the fastest 10% of the successful episodes would keep a few percent of each batch.
PACKABLE = ("seed", "mode", "data.labels", "data.label_key")


class PolicyTrainingError(RuntimeError):
    pass


def _get(config, dotted: str):
    node = config
    for part in dotted.split("."):
        node = node.get(part, None) if hasattr(node, "get") else None
        if node is None:
            return None
    return node.to_dict() if hasattr(node, "to_dict") else node


# Identity fields that name files: compared as the files they name (relative paths are under
# the workdir), so a stage config's "../data/x" resumes a checkpoint that stored the absolute path.
IDENTITY_PATHS = ("data.path", "data.labels")


def _resolved(identity: dict, workdir: Path) -> dict:
    return {k: str(under(workdir, v)) if k in IDENTITY_PATHS and v else v for k, v in identity.items()}


def _identity(config, workdir: Path) -> dict:
    return _resolved(json.loads(json.dumps({k: _get(config, k) for k in IDENTITY}, default=list)), workdir)


def check_workdir(config, workdir: Path) -> None:
    """Refuses RA-BC without its label file (before the data is generated, so a typo costs no
    minutes), and a workdir whose checkpoint was trained with other settings."""
    label_path(config, workdir)
    meta = stored_metadata(Path(workdir) / "checkpoints")
    if meta is None or not config.train.resume:
        return
    stored, now = _resolved(meta.get("identity", {}), Path(workdir)), _identity(config, Path(workdir))
    differ = sorted(k for k in set(stored) | set(now) if stored.get(k) != now.get(k))
    if differ:
        raise ConfigError(f"{workdir}: its checkpoint was trained with other settings ({', '.join(differ)}); "
                          "use a new workdir or --config.train.resume=False to start over")


def label_path(config, workdir: Path) -> Path | None:
    """RA-BC's progress label file (`data.labels`, relative to the workdir), None for BC; raises
    `ConfigError` when RA-BC has none or it does not exist (called before data generation, so a
    typo costs no minutes)."""
    if config.mode != "rabc":
        return None
    d = config.data
    if not d.labels:
        raise ConfigError("mode='rabc' needs data.labels: a progress label file from whole-dataset labelling "
                          "(configs/label_progress.py)")
    labels = under(workdir, d.labels)
    if not labels.is_file():
        raise ConfigError(f"data.labels: {labels} is not a file; expected the <name>.npz progress label file that "
                          "configs/label_progress.py writes (<dataset>/progress/sarm.npz)")
    return labels


def data_path(config, workdir: Path) -> Path:
    return under(workdir, config.data.path)


def open_data(config, workdir: Path, with_labels: bool = True) -> PolicyDataset:
    """`config.data`'s episodes, with RA-BC's progress labels joined unless `with_labels` is off."""
    d = config.data
    labels = label_path(config, workdir) if with_labels else None
    p = config.policy
    return PolicyDataset.open(data_path(config, workdir), subset=d.subset or None, labels=labels,
                              label_key=d.label_key, n_obs_steps=int(p.n_obs_steps),
                              horizon=int(p.horizon), n_action_steps=int(p.n_action_steps))


def resolve_kappa(config, data: PolicyDataset) -> float | None:
    if config.mode != "rabc":
        return None
    kappa = config.rabc.kappa
    if isinstance(kappa, str) and kappa == "auto":
        lengths = data.successful_lengths()
        if len(lengths) == 0:
            raise ConfigError(f"{data.path}: rabc.kappa='auto' needs successful episodes to take L_5% from; "
                              "set rabc.kappa to a number")
        return float(rabc.auto_kappa(int(config.policy.n_action_steps), lengths))
    try:
        return float(kappa)
    except (TypeError, ValueError):
        raise ConfigError(f"rabc.kappa must be 'auto' or a positive number, got {kappa!r}") from None


def make_evaluator(config, n_worlds: int):
    """A jitted `fn(learner, keys) -> per-world results` for `config.task`'s MJX env, shared by
    every run of this process with the same task and rollout shape (a sweep compiles it once)."""
    p = config.policy
    env_overrides = tuple(sorted(dict(config.env).items()))
    return _evaluator(config.task, env_overrides, int(config.eval.max_steps), int(p.n_obs_steps),
                      int(p.n_action_steps), int(p.horizon), bool(config.eval.render), int(n_worlds))


@functools.lru_cache(maxsize=4)
def _evaluator(task, env_overrides, max_steps, n_obs, n_action_steps, horizon, render, n_worlds):
    from sarm_jax.envs import make_env
    from sarm_jax.policy.rollouts import make_policy_rollout, per_world_sampler

    env = make_env(task, **dict(env_overrides))
    max_steps = max_steps or int(env.config.max_steps)

    def run(learner, keys):
        # One DDIM draw per world from its own key: world i behaves as it would alone.
        rollout = make_policy_rollout(env, per_world_sampler(learner.act), n_obs=n_obs, n_action_steps=n_action_steps, max_steps=max_steps,
                                      horizon=horizon, record=("qpos",) if render else (),
                                      record_worlds=min(4, n_worlds))
        results, trace = rollout(keys)[:2]
        return results, trace

    return env, max_steps, jax.jit(run)


def _evaluate(config, evaluator, learner, step: int, workdir: Path) -> dict:
    from sarm_jax.policy.rollouts import eval_keys, summarize, write_frame_strip

    env, max_steps, run = evaluator
    t0 = time.perf_counter()
    # Acting does not depend on the training mode, a static field: with it fixed, BC and RA-BC
    # policies of one shape share the compiled rollout.
    policy = learner.replace(mode="bc")
    results, trace = jax.device_get(run(policy, eval_keys(int(config.eval.seed), int(config.eval.worlds))))
    seconds = time.perf_counter() - t0
    summary = summarize(results, max_steps=max_steps, step_limits=tuple(config.eval.step_limits) or None,
                        dt=float(env.dt))
    summary.update(step=step, eval_seconds=seconds)
    atomic_write_json(workdir / f"eval_{step}.json", summary)
    if config.eval.render and "qpos" in trace:
        write_frame_strip(workdir / f"rollouts_{step}.png", env, np.asarray(trace["qpos"]),
                          np.asarray(results["length"])[: trace["qpos"].shape[0]])
    return summary


def _write_logs(workdir: Path, history: list[dict], evals: list[dict]) -> None:
    atomic_write_csv(workdir / "train_log.csv", history, sorted({k for h in history for k in h}))
    if evals:
        import matplotlib.pyplot as plt

        from sarm_jax import plotting

        fig, ax = plt.subplots(figsize=(5, 3.2))
        steps = [e["step"] for e in evals]
        rate = [e["success_rate"] for e in evals]
        lo = [e["success_rate_lo"] for e in evals]
        hi = [e["success_rate_hi"] for e in evals]
        ax.plot(steps, rate, marker="o")
        ax.fill_between(steps, lo, hi, alpha=0.25)
        ax.set_ylim(0, 1)
        ax.set_xlabel("training step")
        ax.set_ylabel("success rate (Wilson 95%)")
        plotting._save(fig, workdir / "success_curve.png")


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def pack_key(config) -> str:
    """What runs trained together share: the config without its `PACKABLE` fields."""
    return json.dumps({k: v for k, v in _flat(config.to_dict()).items() if k not in PACKABLE}, sort_keys=True,
                      default=str)


def check_pack(configs, workdirs) -> None:
    """Refuses runs trained together that differ in more than `PACKABLE`, read different data
    directories, repeat a run or share a workdir; one line naming what differs."""
    if not configs or len(configs) != len(workdirs):
        raise ConfigError(f"a pack needs one workdir per config, got {len(configs)} configs and {len(workdirs)} workdirs")
    flat = [_flat(c.to_dict()) for c in configs]
    differ = sorted({k for f in flat[1:] for k in set(f) | set(flat[0])
                     if k not in PACKABLE and f.get(k) != flat[0].get(k)})
    if differ:
        raise ConfigError(f"policy runs trained together may differ only in {', '.join(PACKABLE)}; "
                          f"these differ: {', '.join(differ)}")
    paths = sorted({str(data_path(c, w)) for c, w in zip(configs, workdirs)})
    if len(paths) > 1:
        raise ConfigError(f"policy runs trained together must read one dataset; data.path resolves to {', '.join(paths)}")
    runs = [(int(c.seed), c.mode) + ((str(label_path(c, w)), c.data.label_key)
                                     if c.mode == "rabc" else ()) for c, w in zip(configs, workdirs)]
    if len(set(runs)) < len(runs) or len({str(Path(w).resolve()) for w in workdirs}) < len(workdirs):
        raise ConfigError(f"policy runs trained together must be distinct runs in distinct workdirs, got {runs}")


# One jitted function for every pack of the process: packs of equal shapes (a sweep's, a
# test's runs alone) share its compilation.
_packed_update = jax.jit(jax.vmap(train_step), donate_argnums=0)


def _as_weighted(learner: PolicyLearner) -> PolicyLearner:
    """A BC learner in RA-BC form, so BC and RA-BC runs share one vmapped step (whose static mode
    is one): kappa = -inf gives every item weight 1 (Eq. 7, r > kappa) and frozen statistics keep
    their initial state, so the step computes and logs what BC does."""
    if learner.mode == "rabc":
        return learner
    return learner.replace(mode="rabc", kappa=jnp.asarray(-np.inf, jnp.float32), frozen_stats=jnp.asarray(True))


def _own(stacked, k: int, original: PolicyLearner) -> PolicyLearner:
    """Run `k` of the stacked learner in its own form (mode, kappa and statistics flag of
    `original`, which training never changes): what a run alone checkpoints and evaluates."""
    return parallel.unstack(stacked, k).replace(mode=original.mode, kappa=original.kappa,
                                                frozen_stats=original.frozen_stats)


def train_and_evaluate(config, workdir: str) -> dict[str, float]:
    """Trains and evaluates one policy into `workdir`; returns its final metrics."""
    return train_and_evaluate_many([config], [workdir])[0]


def train_and_evaluate_many(configs, workdirs) -> list[dict[str, float]]:
    """Trains the policies of `configs`, which share data and model and differ only in
    `PACKABLE`, as one stacked learner updated by one vmapped, jitted step; each writes into
    its own workdir what a run alone writes.  Returns the metrics per run."""
    workdirs = [Path(w) for w in workdirs]
    check_pack(configs, workdirs)
    parallel.maybe_initialize_distributed()
    configs = [apply_overrides(c, {"data.path": prepare_dataset(c.data, "policy_data", w, int(c.seed) * 1000 + 7)})
               for c, w in zip(configs, workdirs)]
    for c, w in zip(configs, workdirs):
        check_workdir(c, w)
    pack = _Pack.create(configs, workdirs)
    learner = _train(pack)
    return _finish(pack, learner)


@dataclasses.dataclass
class _Pack:
    """The runs trained together, and what their loop needs."""
    configs: list
    workdirs: list[Path]
    base: PolicyDataset
    datas: list[PolicyDataset]
    kappas: list
    learners: list[PolicyLearner]
    ckpts: list[Checkpointer]
    resume: int | None
    mesh: object
    log: loop.PackLog | None = None  # opened by the loop
    evals: list | None = None

    @classmethod
    def create(cls, configs, workdirs) -> "_Pack":
        """The runs' data (RA-BC's labels joined once per label file), learners and
        checkpoints (deleted first with `train.resume=False`), restored where they exist."""
        config, t = configs[0], configs[0].train
        base = open_data(config, workdirs[0], with_labels=False)
        joined: dict[tuple, PolicyDataset] = {}
        datas = []
        for c, w in zip(configs, workdirs):
            labels = label_path(c, w)
            key = (labels, c.data.label_key)
            if labels is not None and key not in joined:
                joined[key] = base.with_labels(*key)
            datas.append(base if labels is None else joined[key])
        kappas = [resolve_kappa(c, d) for c, d in zip(configs, datas)]
        mesh = parallel.make_mesh()
        if int(t.batch_size) % mesh.devices.size:
            raise ConfigError(f"train.batch_size={int(t.batch_size)} is not divisible by the {mesh.devices.size} devices")
        stats = base.stats()
        learners = [PolicyLearner.create(
            jax.random.key(int(c.seed)), c, base.obs_dim, base.action_dim, stats, kappa=kappa,
            global_deltas=d.global_deltas() if c.mode == "rabc" and c.rabc.statistics == "global" else None)
            for c, d, kappa in zip(configs, datas, kappas)]
        _describe(configs, base, learners[0], kappas, mesh)
        ckpts = []
        for c, w, kappa in zip(configs, workdirs, kappas):
            if not t.resume and (w / "checkpoints").exists():
                print(f"train.resume=False: deleting {w / 'checkpoints'} and starting over")
                shutil.rmtree(w / "checkpoints")
            ckpts.append(Checkpointer(w / "checkpoints"))
            ckpts[-1].save_metadata({"kind": "diffusion_policy", "identity": _identity(c, w), "config": c.to_dict(),
                                     "obs_dim": base.obs_dim, "action_dim": base.action_dim, "kappa": kappa})
        resume = parallel.common_resume_step(ckpts, workdirs, PolicyTrainingError)
        if resume is not None:
            learners = [ckpt.restore(lrn, resume) for ckpt, lrn in zip(ckpts, learners)]
            print(f"resuming from step {resume}")
        return cls(configs, workdirs, base, datas, kappas, learners, ckpts, resume, mesh)


def _describe(configs, base: PolicyDataset, learner: PolicyLearner, kappas, mesh) -> None:
    config = configs[0]
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(learner.params))
    modes = "+".join(dict.fromkeys(c.mode for c in configs))
    print(f"diffusion policy ({config.model.kind}, {modes}): {n_params / 1e6:.2f}M parameters"
          + (f" x {len(configs)} runs trained together" if len(configs) > 1 else "")
          + f", {base.num_episodes} episodes / {base.num_frames} frames of {base.path}"
          + (f" ({config.data.subset})" if config.data.subset else "")
          + "".join(f", kappa {k:.4g}" for k in dict.fromkeys(k for k in kappas if k is not None))
          + f"; {int(config.train.num_steps)} steps of batch {int(config.train.batch_size)} on "
          f"{mesh.devices.size} device(s)")


def _batches(pack: _Pack, weighted: bool):
    """`next_batch(step)`: the stacked batch of every run at `step`."""
    configs, base, batch_size = pack.configs, pack.base, int(pack.configs[0].train.batch_size)
    seeds = [int(c.seed) for c in configs]
    zeros = np.zeros((batch_size,), np.float32)

    def next_batch(step: int) -> dict:
        # Batch `step` of a seed depends on (seed, step) only (what `PolicyDataset.sample` draws
        # from that generator), so a resumed or packed run draws what it would have alone.
        frames = {s: np.random.default_rng([s, step]).integers(0, base.num_frames, size=batch_size)
                  for s in dict.fromkeys(seeds)}
        rows = {s: base.batch_at(f) for s, f in frames.items()}
        batch = {k: np.stack([rows[s][k] for s in seeds]) for k in ("obs", "action")}
        if weighted:
            batch["progress_delta"] = np.stack([zeros if d.deltas is None or c.mode != "rabc" else d.deltas[frames[s]]
                                                for c, d, s in zip(configs, pack.datas, seeds)])
        return batch

    return next_batch


def _evaluate_pack(pack: _Pack, evaluator, learner, done: int) -> None:
    """Each run's MJX evaluation at step `done`: its summary file, scalars and printed line."""
    for k, (c, w, writer) in enumerate(zip(pack.configs, pack.workdirs, pack.log.writers)):
        summary = _evaluate(c, evaluator, _own(learner, k, pack.learners[k]), done, w)
        pack.evals[k].append(summary)
        for key in ("success_rate", "return_mean"):
            if key in summary:
                writer.add_scalar(f"eval/{key}", summary[key], done)
        print(f"step {done}{f' ({w.name})' if len(pack.configs) > 1 else ''}: success "
              f"{summary['success_rate']:.3f} [{summary['success_rate_lo']:.3f}, "
              f"{summary['success_rate_hi']:.3f}] over {summary['n_worlds']} worlds")


def _train(pack: _Pack):
    """The training loop (its cadence: `sarm_jax.loop`); returns the stacked learner."""
    config, t = pack.configs[0], pack.configs[0].train
    total, mesh = int(t.num_steps), pack.mesh
    weighted = any(c.mode == "rabc" for c in pack.configs)
    learner = parallel.replicate(parallel.stack([_as_weighted(l) if weighted else l for l in pack.learners]), mesh)
    start = int(pack.resume or 0)
    next_batch = _batches(pack, weighted)
    worlds = int(config.eval.worlds)  # 0: train only
    evaluator = make_evaluator(config, worlds) if worlds > 0 else None
    at_steps = [] if evaluator is None else sorted(
        {int(s) for s in config.eval.at_steps if 0 < int(s) <= total} | {total})
    pack.evals = [[json.loads((w / f"eval_{s}.json").read_text()) for s in at_steps
                   if s <= start and (w / f"eval_{s}.json").exists()] for w in pack.workdirs]

    from tqdm import tqdm

    pack.log = log = loop.PackLog(pack.workdirs, start)
    chrono = loop.Chrono()
    bar = tqdm(total=total, initial=start, desc="policy", disable=not t.progress)
    for step in range(start, total):
        learner, info = _packed_update(learner, parallel.shard_batch(next_batch(step), mesh, 1))
        done = step + 1
        bar.update(1)
        chrono.started(done, info)
        save = loop.itstime(done, int(t.checkpoint_every_steps), at=at_steps)
        if loop.itstime(done, max(1, int(t.log_every_steps))) or save:
            rate = chrono.steps_per_s(done)
            per_run = jax.device_get(info)
            log.record(done, per_run, lambda k: {} if rate is None else {"steps_per_s": rate},
                       lambda k, scalars: PolicyTrainingError(
                           f"non-finite policy loss at step {done} in {pack.workdirs[k]} ({scalars}); stopped. "
                           "Lower train.learning_rate or check the data."))
            bar.set_postfix(loss=f"{float(per_run['loss'][0]):.4f}")
            if save:
                host = jax.device_get(learner)
                for k, ckpt in enumerate(pack.ckpts):
                    ckpt.save(done, _own(host, k, pack.learners[k]))
                    log.save(k)
            if done in at_steps:
                _evaluate_pack(pack, evaluator, learner, done)
            chrono.restart(done)
    bar.close()
    return learner


def _finish(pack: _Pack, learner) -> list[dict[str, float]]:
    """Each run's history, curves and final metrics."""
    pack.log.close()
    results = []
    for k, (w, kappa) in enumerate(zip(pack.workdirs, pack.kappas)):
        pack.ckpts[k].close()
        pack.log.save(k)
        history, evals = pack.log.histories[k], pack.evals[k]
        _write_logs(w, history, evals)
        metrics = {"steps": float(int(learner.step[k])), "kappa": float(kappa) if kappa is not None else float("nan")}
        metrics.update({key: float(v) for key, v in (history or [{}])[-1].items() if key != "step"})
        for e in evals:
            metrics[f"success_rate@{e['step']}"] = float(e["success_rate"])
        last = evals[-1] if evals else {}
        metrics.update({f"eval_{key}": float(v) for key, v in last.items() if isinstance(v, (int, float))})
        results.append(metrics)
    return results
