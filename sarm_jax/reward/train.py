"""Train reward models (SARM or ReWiND) on one or more annotated datasets and evaluate them.

`train_and_evaluate(config, workdir)` trains one model; `train_and_evaluate_seeds(configs,
workdirs)` trains several that differ only in their seed as one computation (a sweep's seeds);
`check_workdir(config, workdir)` is the launcher's check before anything is written:
  0. generates the datasets of `config.data.datasets` (and `eval.rollouts`) that name a
     generator and are missing (`sarm_jax.envs.datasets`), relative paths under the workdir;
  1. opens every dataset of `config.data.datasets`, labels the training splits (priors from
     them) and the hold-out splits (same priors), builds a frame store per dataset, and holds
     the stores on the accelerator when they fit (`reward.device_data`);
  2. trains (AdamW, warmup + cosine, gradient clipping, masked losses) with data parallelism
     over all devices, the models' states stacked and updated by one vmapped step, each model
     drawing its own windows; checkpoints every `train.checkpoint_every_steps` into each
     model's workdir and resumes from the latest checkpoint there (after checking that the
     workdir's model is the one this run builds, `reward.compat`; `train.resume=False` deletes
     its checkpoints instead);
  3. evaluates on the hold-out periodically and, at the end, runs the evaluators of
     `config.evals` (`sarm_jax.reward.evaluators`) for each model, and writes the loss curves.

Training stops with a clear message, keeping the last good checkpoint, if the loss becomes
non-finite.  On CPU the run is deterministic for a seed, also across a kill and resume.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import jax
import numpy as np

from sarm_jax import loop, parallel, plotting
from sarm_jax.checkpoints import Checkpointer
from sarm_jax.data.rlds import EpisodeDataset
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.configlib import ConfigError, apply_overrides
from sarm_jax.envs.datasets import prepare_dataset
from sarm_jax.fileio import atomic_write_csv, atomic_write_json, under
from sarm_jax.reward import compat
from sarm_jax.reward.data import WindowInputs, hold_on_device, hold_out_targets, load_reward_data
from sarm_jax.reward.evaluators import evaluate
from sarm_jax.reward.model import RewardModel, checkpoint_directory
from sarm_jax.reward.sarm_learner import count_params


class TrainingError(RuntimeError):
    pass


def _curve_plot(workdir: Path, history: list[dict]) -> None:
    if not history:
        return
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    steps = [h["step"] for h in history]
    for key in ("loss", "stage_loss", "tau_loss", "eval_loss"):
        pts = [(s, h[key]) for s, h in zip(steps, history) if key in h]
        if pts:
            ax.plot(*zip(*pts), label=key)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.legend(fontsize=8)
    ax.set_title("reward-model training loss", fontsize=9)
    plotting._save(fig, workdir / "loss_curves.png")
    atomic_write_csv(workdir / "train_log.csv", history, sorted({k for h in history for k in h}))


def prepare_datasets(config, workdir: Path):
    """A copy of `config` whose generated datasets (`data.datasets`, and the evaluation sets
    `eval.rollouts` and `eval.paced` where an evaluator of `config.evals` reads them) name their
    absolute paths, each written first when missing; other entries keep their paths."""
    names = list(config.data.datasets.keys())
    paths = {f"data.datasets.{name}.path": prepare_dataset(config.data.datasets[name], name, workdir,
                                                           config.seed * 1000 + i) for i, name in enumerate(names)}
    evals = tuple(config.evals)
    for name, evaluator, offset in (("rollouts", "rollouts", 999), ("paced", "paced_demo_mse", 998)):
        if evaluator in evals:
            paths[f"eval.{name}.path"] = prepare_dataset(config.eval[name], name, workdir, config.seed * 1000 + offset)
    return apply_overrides(config, paths)


def check_workdir(config, workdir) -> None:
    """The launcher's check, before any dataset is generated or file written: a model to evaluate
    (`eval.checkpoint`, relative to the workdir) holds a finished checkpoint, and checkpoints
    in the workdir are of the model this config builds (`compat.check_workdir`)."""
    if config.eval.checkpoint:
        try:
            checkpoint_directory(under(workdir, config.eval.checkpoint))
        except ConfigError as e:
            raise ConfigError(f"eval.checkpoint: {e}") from None
    compat.check_workdir(config, workdir)


def _evaluate_trained_elsewhere(config, data, workdir: Path) -> dict[str, float]:
    """Evaluation only, of the model trained in `eval.checkpoint` (relative to the workdir)."""
    source = under(workdir, config.eval.checkpoint)
    model, learner = RewardModel.from_checkpoint(source)
    for name in data.stores:
        compat.check_dataset(model, learner, EpisodeDataset.open(Path(config.data.datasets[name].path).expanduser(),
                                                                 quiet=True), run_config=config)
    print(f"evaluating the model trained in {source}")
    return {"steps": float(int(learner.step)), **evaluate(config, model, data, learner, workdir)}


def _holdout_batch(config, data, spec: WindowSpec, texts, batch_size: int):
    """A fixed batch of hold-out windows (no augmentation) for the periodic evaluation, from the
    hold-out episodes of the trained protocols (cross-validated sets hold others), with the
    targets the model trains on (`hold_out_targets`); or None."""
    own = hold_out_targets(config, data)
    if not own:
        return None
    plain = WindowSpec(spec.observation_steps, spec.frame_gap, spec.max_rewind, 0.0, 0.0)
    sampler = WindowSampler(own, plain, seed=config.seed + 1, protocols=data.protocol_names, wrong_instructions=())
    inputs = WindowInputs(data, own, texts, config.encoder.kind, batch_texts=sampler.texts)
    return jax.device_get(inputs(sampler.sample(0, batch_size)))


def _stack_host(batches: list[dict]) -> dict:
    return {k: np.stack([np.asarray(b[k]) for b in batches]) for k in batches[0]}


# What the device gather reads of a sampler batch (the rest only describes it).
SAMPLE_KEYS = ("episode", "indices", "mask", "text_id", "protocol", "stage", "tau", "progress")


def training_step(inputs_fn: WindowInputs, samplers: list[WindowSampler], local: int, offset: int):
    """(update, tables, next_batch): `update(learner, tables, batch)` is the jitted step of a
    stacked learner (one model per sampler) on `next_batch(step)`, the host batch of that step
    stacked [M, local, ...], this host's slice (`offset`) of each sampler's global batch.

    With the stores on the device, the host batch is only the windows' indices and targets, and
    the step gathers their frames from `tables`; otherwise the host gathers the whole batch."""
    vupdate = jax.vmap(lambda l, b: l.update(b))
    if inputs_fn.on_device:
        def next_batch(step):
            return _stack_host([{k: v for k, v in s.sample(step, local, offset).items() if k in SAMPLE_KEYS}
                                for s in samplers])
        return (jax.jit(lambda l, tb, b: vupdate(l, inputs_fn.gather(tb, b)), donate_argnums=0),
                inputs_fn.tables, next_batch)

    def next_host_batch(step):
        return _stack_host([inputs_fn(s.sample(step, local, offset)) for s in samplers])
    return jax.jit(lambda l, tb, b: vupdate(l, b), donate_argnums=0), None, next_host_batch


def _check_pack(configs) -> None:
    """Refuses models trained together whose configs differ in more than the seed."""
    first = {**configs[0].to_dict(), "seed": None}
    for c in configs[1:]:
        if {**c.to_dict(), "seed": None} != first:
            raise ConfigError("models trained together must have configs that differ only in seed")
    seeds = [int(c.seed) for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"models trained together need distinct seeds, got {seeds}")


def _non_finite(scalars: dict, done: int, last_good, ckpt: Checkpointer, workdir: Path) -> TrainingError:
    return TrainingError(
        f"non-finite training loss at step {done} in {workdir} ({scalars}); stopped. "
        + (f"The last good checkpoint (step {last_good}) is kept in {ckpt.directory}. " if last_good is not None
           else "No checkpoint was written yet. ")
        + "Lower train.learning_rate or check the data."
    )


def train_and_evaluate(config, workdir: str) -> dict[str, float]:
    """Trains and evaluates one reward model into `workdir`; returns its final metrics."""
    return train_and_evaluate_seeds([config], [workdir])[0]


def train_and_evaluate_seeds(configs, workdirs) -> list[dict[str, float]]:
    """Trains the reward models of `configs`, which differ only in `seed`, as one computation:
    their parameters, optimizer states and random streams stacked along a leading axis and
    updated by one vmapped, jitted step, each model drawing its own windows (its seed's sampler)
    from the same data.  Each writes into its own workdir what a run alone writes, and its
    results equal that run's up to floating-point reassociation.  Returns the metrics per model."""
    workdirs = [Path(w) for w in workdirs]
    _check_pack(configs)
    parallel.maybe_initialize_distributed()
    elsewhere = bool(configs[0].eval.checkpoint)
    if elsewhere and len(configs) > 1:
        raise ConfigError("eval.checkpoint evaluates one trained model; it cannot be packed with others")
    if not elsewhere:
        for c, w in zip(configs, workdirs):
            compat.check_workdir(c, w)  # before the data work: the config alone
    configs = [prepare_datasets(c, w) for c, w in zip(configs, workdirs)]
    data = load_reward_data(configs[0])
    for text in data.summaries.values():
        print(text)
    mesh = parallel.make_mesh()
    hold_on_device(configs[0], data, sharding=parallel.replicated(mesh))
    if elsewhere:
        return [_evaluate_trained_elsewhere(configs[0], data, workdirs[0])]
    pack = _Pack.create(configs, workdirs, data, mesh)
    learner = _train(pack, data, mesh)
    return _finish(pack, data, learner)


@dataclasses.dataclass
class _Pack:
    """The models trained together, and what their loop needs."""
    configs: list
    workdirs: list[Path]
    models: list[RewardModel]
    samplers: list[WindowSampler]
    spec: WindowSpec
    inputs_fn: WindowInputs
    learners: list
    ckpts: list[Checkpointer]
    resume: int | None
    total_steps: int
    log: loop.PackLog | None = None  # opened by the loop

    @classmethod
    def create(cls, configs, workdirs, data, mesh) -> "_Pack":
        """The models, samplers and learners of `configs`, their workdirs checked and their
        checkpoints opened (deleted first with `train.resume=False`), restored where they exist."""
        config, t = configs[0], configs[0].train
        spec = WindowSpec.from_config(config.window)
        samplers = [WindowSampler(data.train, spec, seed=c.seed, protocols=data.protocol_names) for c in configs]
        texts = samplers[0].texts
        models = [RewardModel(c, data.protocols, data.proportions, texts, spec) for c in configs]
        inputs_fn = WindowInputs(data, data.train, texts, config.encoder.kind)
        batch_size = int(t.batch_size)
        total_steps = int(t.max_steps) if t.max_steps > 0 else int(t.epochs * samplers[0].steps_per_epoch(batch_size))
        example = jax.device_get(inputs_fn(samplers[0].sample(0, batch_size)))
        learners = [m.create_learner(example, total_steps) for m in models]
        print(f"reward model ({models[0].kind}): {count_params(learners[0].params) / 1e6:.2f}M parameters"
              f"{f' x {len(configs)} seeds trained together' if len(configs) > 1 else ''}, "
              f"{len(data.train)} train / {len(data.holdout)} hold-out episodes, {samplers[0].num_frames} train "
              f"frames, {total_steps} steps of batch {batch_size} on {mesh.devices.size} device(s)"
              f"{', windows gathered on the device' if inputs_fn.on_device else ''}")
        ckpts = []
        for c, w, m in zip(configs, workdirs, models):
            metadata = m.metadata(example, total_steps)
            compat.check_workdir(c, w, metadata)  # nothing is written into the workdir before this
            if not t.resume and (w / "checkpoints").exists():
                print(f"train.resume=False: deleting {w / 'checkpoints'} and starting over")
                shutil.rmtree(w / "checkpoints")
            ckpts.append(Checkpointer(w / "checkpoints"))
            ckpts[-1].save_metadata(metadata)
        resume = parallel.common_resume_step(ckpts, workdirs, TrainingError)
        if resume is not None:
            learners = [ckpt.restore(lrn, resume) for ckpt, lrn in zip(ckpts, learners)]
            print(f"resumed from the checkpoint{'s' if len(ckpts) > 1 else ''} at step {resume}")
        return cls(configs, workdirs, models, samplers, spec, inputs_fn, learners, ckpts, resume, total_steps)


def _train(pack: _Pack, data, mesh):
    """The training loop (its cadence: `sarm_jax.loop`); returns the stacked learner."""
    configs, t = pack.configs, pack.configs[0].train
    batch_size, total_steps = int(t.batch_size), pack.total_steps
    local = batch_size // jax.process_count()
    learner = parallel.replicate(parallel.stack(pack.learners), mesh)
    start = int(pack.resume or 0)
    update, tables, next_batch = training_step(pack.inputs_fn, pack.samplers, local, jax.process_index() * local)
    eval_step = jax.jit(jax.vmap(lambda l, b: l.evaluate(b)))
    eval_batch = [_holdout_batch(c, data, pack.spec, pack.samplers[0].texts, batch_size) for c in configs]
    eval_batch = None if eval_batch[0] is None else parallel.shard_batch(_stack_host(eval_batch), mesh, 1)

    from tqdm import tqdm

    pack.log = log = loop.PackLog(pack.workdirs, start)
    chrono, last_good = loop.Chrono(), pack.resume
    halt = int(t.halt_after_steps)
    bar = tqdm(total=total_steps, initial=start, desc="train", disable=not t.progress)
    for step in range(start, loop.last_step(total_steps, halt)):
        learner, info = update(learner, tables, parallel.shard_batch(next_batch(step), mesh, 1))
        done = step + 1
        bar.update(1)
        chrono.started(done, info)
        save = loop.itstime(done, t.checkpoint_every_steps, total_steps)
        if loop.itstime(done, t.log_every_steps) or save:
            evals = None
            if eval_batch is not None and loop.itstime(done, t.eval_every_steps, total_steps):
                evals = jax.device_get(eval_step(learner, eval_batch))
            rate = chrono.steps_per_s(done)

            def extra(k):
                return ({} if rate is None else {"samples_per_s": batch_size * rate}) | (
                    {} if evals is None else {f"eval_{key}": float(v[k]) for key, v in evals.items()})

            per_model = jax.device_get(info)
            log.record(done, per_model, extra, lambda k, scalars: _non_finite(
                scalars, done, last_good, pack.ckpts[k], pack.workdirs[k]))
            bar.set_postfix(loss=f"{float(per_model['loss'][0]):.4f}")
            if save:
                host = jax.device_get(learner)
                for k, ckpt in enumerate(pack.ckpts):
                    ckpt.save(done, parallel.unstack(host, k))
                    log.save(k)
                last_good = done
            chrono.restart(done)
        if halt > 0 and done >= halt:  # the loop ends here (`loop.last_step`)
            print(f"halting after step {done} as configured (train.halt_after_steps)")
    bar.close()
    return learner


def _finish(pack: _Pack, data, learner) -> list[dict[str, float]]:
    """Each model's history, curves and final metrics, with the evaluators' once its training
    is complete."""
    pack.log.close()
    results = []
    for k, (c, w, m) in enumerate(zip(pack.configs, pack.workdirs, pack.models)):
        pack.log.save(k)
        history = pack.log.histories[k]
        _curve_plot(w, history)
        own = parallel.unstack(learner, k)
        # The last logged metrics, and the evaluators' once training is complete.
        metrics = {"steps": float(int(own.step)), **{key: v for key, v in (history or [{}])[-1].items()
                                                      if key != "step"}}
        if int(own.step) >= pack.total_steps:
            metrics.update(evaluate(c, m, data, own, w))
        pack.ckpts[k].close()
        results.append(metrics)
    return results
