"""Job body: train a reward model (SARM or ReWiND) on one or more annotated datasets and evaluate it.

`train_and_evaluate(config, workdir)`:
  1. opens every dataset of `config.data.datasets`, labels the training splits (priors from
     them) and the hold-out splits (same priors), builds a frame store per dataset;
  2. trains (AdamW, warmup + cosine, gradient clipping, masked losses) with data parallelism
     over all devices, checkpointing every `train.checkpoint_every_steps` and resuming from
     the latest checkpoint in the workdir (after checking that the workdir's model is the one
     this run builds, `reward.compat`; `train.resume=False` deletes its checkpoints instead);
  3. evaluates on the hold-out periodically and, at the end, runs the evaluators of
     `config.evals` (`sarm_jax.evaluators`), and writes the loss curves.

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

from sarm_jax import parallel, plotting
from sarm_jax.checkpoints import Checkpointer
from sarm_jax.data.rlds import EpisodeDataset
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.evaluators import evaluate
from sarm_jax.fileio import atomic_write_csv, atomic_write_json
from sarm_jax.reward import compat
from sarm_jax.reward.data import WindowInputs, load_reward_data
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
    hold-out episodes of the trained protocols (cross-validated sets hold others); or None."""
    own = [e for e in data.holdout if e.protocol in data.protocols]
    if not own:
        return None
    plain = WindowSpec(spec.observation_steps, spec.frame_gap, spec.max_rewind, 0.0, 0.0)
    sampler = WindowSampler(own, plain, seed=config.seed + 1, protocols=data.protocol_names, wrong_instructions=())
    inputs = WindowInputs(data, own, texts, config.encoder.kind, batch_texts=sampler.texts)
    return inputs(sampler.sample(0, batch_size))


def _resumed(ckpt: Checkpointer, learner):
    """`learner` restored from the latest checkpoint, if there is one."""
    if ckpt.latest_step() is None:
        return learner
    learner = ckpt.restore(learner)
    print(f"resumed from the checkpoint at step {int(learner.step)}")
    return learner


def _history_until(path: Path, step: int) -> list[dict]:
    """The logged history of an earlier run of this workdir, up to the step it resumes from."""
    history = json.loads(path.read_text()) if path.exists() and step else []
    return [h for h in history if h["step"] <= step]


def _evaluate_batch(eval_step, learner, batch) -> dict[str, float]:
    return {f"eval_{k}": float(v) for k, v in jax.device_get(eval_step(learner, batch)).items()}


def train_and_evaluate(config, workdir: str) -> dict[str, float]:
    workdir = Path(workdir)
    parallel.maybe_initialize_distributed()
    if not config.eval.get("checkpoint", ""):
        compat.check_workdir(config, workdir)  # before the data work: the config alone
    data = load_reward_data(config)
    for text in data.summaries.values():
        print(text)
    if config.eval.get("checkpoint", ""):
        return _evaluate_trained_elsewhere(config, data, workdir)
    spec = WindowSpec.from_config(config.window)
    sampler = WindowSampler(data.train, spec, seed=config.seed, protocols=data.protocol_names)
    model = RewardModel(config, data.protocols, data.proportions, sampler.texts, spec)
    inputs_fn = WindowInputs(data, data.train, sampler.texts, config.encoder.kind)

    t = config.train
    batch_size = int(t.batch_size)
    log_every = max(1, int(t.get("log_every_steps", 50)))
    total_steps = int(t.max_steps) if t.get("max_steps", -1) > 0 else int(t.epochs * sampler.steps_per_epoch(batch_size))
    mesh = parallel.make_mesh()
    local = batch_size // jax.process_count()
    offset = jax.process_index() * local

    example = inputs_fn(sampler.sample(0, batch_size))
    learner = model.create_learner(example, total_steps)
    print(f"reward model ({model.kind}): {count_params(learner.params) / 1e6:.2f}M parameters, "
          f"{len(data.train)} train / {len(data.holdout)} hold-out episodes, {sampler.num_frames} train frames, "
          f"{total_steps} steps of batch {batch_size} on {mesh.devices.size} device(s)")
    metadata = model.metadata(example, total_steps)
    compat.check_workdir(config, workdir, metadata)  # nothing is written into the workdir before this
    if not t.get("resume", True) and (workdir / "checkpoints").exists():
        print(f"train.resume=False: deleting {workdir / 'checkpoints'} and starting over")
        shutil.rmtree(workdir / "checkpoints")
    ckpt = Checkpointer(workdir / "checkpoints")
    ckpt.save_metadata(metadata)
    learner = parallel.replicate(_resumed(ckpt, learner), mesh)
    start = int(learner.step)
    update = jax.jit(lambda l, b: l.update(b), donate_argnums=0)
    eval_step = jax.jit(lambda l, b: l.evaluate(b))

    eval_batch = _holdout_batch(config, data, spec, sampler.texts, batch_size)
    eval_batch = None if eval_batch is None else parallel.shard_batch(eval_batch, mesh)

    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(workdir / "tensorboard"))
    history_path = workdir / "train_history.json"
    history = _history_until(history_path, start)
    last_good = ckpt.latest_step()
    halt = int(t.get("halt_after_steps", -1))
    # Where the logged throughput counts from: (step, time) once the first dispatch has run, so
    # no interval includes compilation, and reset after each log (with its evaluation and save).
    timed, info = None, None
    stop = min(total_steps, halt) if halt > 0 else total_steps
    bar = tqdm(total=total_steps, initial=start, desc="train", disable=not t.get("progress", True))
    for step in range(start, stop):
        batch = inputs_fn(sampler.sample(step, local, offset))
        learner, info = update(learner, parallel.shard_batch(batch, mesh))
        done = step + 1
        bar.update(1)
        if timed is None:
            jax.block_until_ready(info)
            timed = (done, time.time())
        save = done % t.checkpoint_every_steps == 0 or done == total_steps
        if done % log_every == 0 or save:
            scalars = {k: float(v) for k, v in jax.device_get(info).items()}
            if not all(math.isfinite(v) for v in scalars.values()):
                writer.close()
                raise TrainingError(
                    f"non-finite training loss at step {done} ({scalars}); stopped. "
                    + (f"The last good checkpoint (step {last_good}) is kept in {ckpt.directory}. " if last_good is not None
                       else "No checkpoint was written yet. ")
                    + "Lower train.learning_rate or check the data."
                )
            entry = {"step": done, **scalars}
            if done > timed[0]:  # not when the first logged step is the first step run
                entry["samples_per_s"] = batch_size * (done - timed[0]) / max(1e-9, time.time() - timed[1])
            if eval_batch is not None and (done % t.eval_every_steps == 0 or done == total_steps):
                entry.update(_evaluate_batch(eval_step, learner, eval_batch))
            for k, v in entry.items():
                if k != "step":
                    writer.add_scalar(k, v, done)
            history.append(entry)
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            if save:
                ckpt.save(done, jax.device_get(learner))
                last_good = done
                atomic_write_json(history_path, history)
            timed = (done, time.time())
        if halt > 0 and done >= halt:  # the loop ends here (`stop`)
            print(f"halting after step {done} as configured (train.halt_after_steps)")
    bar.close()
    writer.close()
    atomic_write_json(history_path, history)
    _curve_plot(workdir, history)
    # The last logged metrics, and the evaluators' once training is complete.
    metrics = {"steps": float(int(learner.step)), **{k: v for k, v in (history or [{}])[-1].items() if k != "step"}}
    if int(learner.step) >= total_steps:
        metrics.update(evaluate(config, model, data, learner, workdir))
    ckpt.close()
    return metrics
