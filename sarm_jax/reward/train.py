"""Job body: train reward models (SARM or ReWiND) on one or more annotated datasets and evaluate them.

`train_and_evaluate(config, workdir)` trains one model; `train_and_evaluate_seeds(configs,
workdirs)` trains several that differ only in their seed as one computation (a sweep's seeds):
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

import json
import math
import shutil
import time
from pathlib import Path

import jax
import numpy as np

from sarm_jax import parallel, plotting
from sarm_jax.checkpoints import Checkpointer
from sarm_jax.data.rlds import EpisodeDataset
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.reward.evaluators import evaluate
from sarm_jax.fileio import atomic_write_csv, atomic_write_json
from sarm_jax.reward import compat
from sarm_jax.configlib import ConfigError
from sarm_jax.reward.data import WindowInputs, hold_on_device, hold_out_targets, load_reward_data
from sarm_jax.reward.model import RewardModel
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


def _evaluate_trained_elsewhere(config, data, workdir: Path) -> dict[str, float]:
    """Evaluation only, of the model trained in `eval.checkpoint` (relative to the workdir)."""
    source = Path(config.eval.checkpoint)
    source = source if source.is_absolute() else (workdir / source).resolve()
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


def _resume_step(ckpts: list[Checkpointer], workdirs: list[Path]) -> int | None:
    return parallel.common_resume_step(ckpts, workdirs, TrainingError)


def _history_until(path: Path, step: int) -> list[dict]:
    """The logged history of an earlier run of this workdir, up to the step it resumes from."""
    history = json.loads(path.read_text()) if path.exists() and step else []
    return [h for h in history if h["step"] <= step]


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


def _log_entry(scalars: dict, done: int, timed, batch_size: int) -> dict:
    entry = {"step": done, **scalars}
    if done > timed[0]:  # not when the first logged step is the first step run
        entry["samples_per_s"] = batch_size * (done - timed[0]) / max(1e-9, time.time() - timed[1])
    return entry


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
    config = configs[0]
    parallel.maybe_initialize_distributed()
    elsewhere = bool(config.eval.get("checkpoint", ""))
    if elsewhere and len(configs) > 1:
        raise ConfigError("eval.checkpoint evaluates one trained model; it cannot be packed with others")
    if not elsewhere:
        for c, w in zip(configs, workdirs):
            compat.check_workdir(c, w)  # before the data work: the config alone
    data = load_reward_data(config)
    for text in data.summaries.values():
        print(text)
    mesh = parallel.make_mesh()
    hold_on_device(config, data, sharding=parallel.replicated(mesh))
    if elsewhere:
        return [_evaluate_trained_elsewhere(config, data, workdirs[0])]
    spec = WindowSpec.from_config(config.window)
    samplers = [WindowSampler(data.train, spec, seed=c.seed, protocols=data.protocol_names) for c in configs]
    texts = samplers[0].texts
    models = [RewardModel(c, data.protocols, data.proportions, texts, spec) for c in configs]
    inputs_fn = WindowInputs(data, data.train, texts, config.encoder.kind)

    t = config.train
    batch_size = int(t.batch_size)
    log_every = int(t.log_every_steps)
    total_steps = int(t.max_steps) if t.max_steps > 0 else int(t.epochs * samplers[0].steps_per_epoch(batch_size))
    local = batch_size // jax.process_count()
    offset = jax.process_index() * local

    example = jax.device_get(inputs_fn(samplers[0].sample(0, batch_size)))
    learners = [m.create_learner(example, total_steps) for m in models]
    print(f"reward model ({models[0].kind}): {count_params(learners[0].params) / 1e6:.2f}M parameters"
          f"{f' x {len(configs)} seeds trained together' if len(configs) > 1 else ''}, "
          f"{len(data.train)} train / {len(data.holdout)} hold-out episodes, {samplers[0].num_frames} train frames, "
          f"{total_steps} steps of batch {batch_size} on {mesh.devices.size} device(s)"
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
    resume = _resume_step(ckpts, workdirs)
    if resume is not None:
        learners = [ckpt.restore(lrn, resume) for ckpt, lrn in zip(ckpts, learners)]
        print(f"resumed from the checkpoint{'s' if len(ckpts) > 1 else ''} at step {resume}")
    learner = parallel.replicate(parallel.stack(learners), mesh)
    start = int(resume or 0)
    update, tables, next_batch = training_step(inputs_fn, samplers, local, offset)
    eval_step = jax.jit(jax.vmap(lambda l, b: l.evaluate(b)))

    eval_batch = [_holdout_batch(c, data, spec, texts, batch_size) for c in configs]
    eval_batch = None if eval_batch[0] is None else parallel.shard_batch(_stack_host(eval_batch), mesh, 1)

    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    writers = [SummaryWriter(str(w / "tensorboard")) for w in workdirs]
    history_paths = [w / "train_history.json" for w in workdirs]
    histories = [_history_until(p, start) for p in history_paths]
    last_good = resume
    halt = int(t.halt_after_steps)
    # Where the logged throughput counts from: (step, time) once the first dispatch has run, so
    # no interval includes compilation, and reset after each log (with its evaluation and save).
    timed, info = None, None
    stop = min(total_steps, halt) if halt > 0 else total_steps
    bar = tqdm(total=total_steps, initial=start, desc="train", disable=not t.progress)
    for step in range(start, stop):
        learner, info = update(learner, tables, parallel.shard_batch(next_batch(step), mesh, 1))
        done = step + 1
        bar.update(1)
        if timed is None:
            jax.block_until_ready(info)
            timed = (done, time.time())
        save = done % t.checkpoint_every_steps == 0 or done == total_steps
        if done % log_every == 0 or save:
            per_model = jax.device_get(info)
            evals = None
            if eval_batch is not None and (done % t.eval_every_steps == 0 or done == total_steps):
                evals = jax.device_get(eval_step(learner, eval_batch))
            for k, (w, writer, history) in enumerate(zip(workdirs, writers, histories)):
                scalars = {key: float(v[k]) for key, v in per_model.items()}
                if not all(math.isfinite(v) for v in scalars.values()):
                    for wr in writers:
                        wr.close()
                    raise _non_finite(scalars, done, last_good, ckpts[k], w)
                entry = _log_entry(scalars, done, timed, batch_size)
                if evals is not None:
                    entry.update({f"eval_{key}": float(v[k]) for key, v in evals.items()})
                for key, v in entry.items():
                    if key != "step":
                        writer.add_scalar(key, v, done)
                history.append(entry)
            bar.set_postfix(loss=f"{float(per_model['loss'][0]):.4f}")
            if save:
                host = jax.device_get(learner)
                for k, (ckpt, path, history) in enumerate(zip(ckpts, history_paths, histories)):
                    ckpt.save(done, parallel.unstack(host, k))
                    atomic_write_json(path, history)
                last_good = done
            timed = (done, time.time())
        if halt > 0 and done >= halt:  # the loop ends here (`stop`)
            print(f"halting after step {done} as configured (train.halt_after_steps)")
    bar.close()
    results = []
    for k, (c, w, m) in enumerate(zip(configs, workdirs, models)):
        writers[k].close()
        atomic_write_json(history_paths[k], histories[k])
        _curve_plot(w, histories[k])
        own = parallel.unstack(learner, k)
        # The last logged metrics, and the evaluators' once training is complete.
        metrics = {"steps": float(int(own.step)), **{key: v for key, v in (histories[k] or [{}])[-1].items()
                                                      if key != "step"}}
        if int(own.step) >= total_steps:
            metrics.update(evaluate(c, m, data, own, w))
        ckpts[k].close()
        results.append(metrics)
    return results
