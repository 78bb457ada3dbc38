"""Job: train the SARM reward model on one or more annotated datasets and evaluate it.

`train_and_evaluate(config, workdir)`:
  1. opens every dataset of `config.data.datasets`, labels the training splits (priors from
     them) and the hold-out splits (same priors), builds a frame store per dataset;
  2. trains the stage + subtask models (AdamW, warmup + cosine, gradient clipping, masked
     losses) with data parallelism over all devices, checkpointing every
     `train.checkpoint_every_steps` and resuming from the latest checkpoint in the workdir;
  3. evaluates on the hold-out periodically and, at the end, labels every frame of every
     hold-out episode to report the demo MSE (two-scheme models in `eval.mode`, "sparse" by
     default, as in the paper), and writes progress plots and the loss curves.

Training stops with a clear message, keeping the last good checkpoint, if the loss becomes
non-finite.  On CPU the run is deterministic for a seed, also across a kill and resume.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sarm_jax import parallel, plotting
from sarm_jax.checkpoints import Checkpointer
from sarm_jax.configlib import ConfigError
from sarm_jax.data.labels import EpisodeLabels
from sarm_jax.data.sampling import WindowSampler, WindowSpec
from sarm_jax.evaluation import demo_mse
from sarm_jax.fileio import atomic_write_json, atomic_write_text
from sarm_jax.models.sarm_learner import SARMLearner, count_params, make_optimizer, pad_priors
from sarm_jax.reward_data import PROTOCOL_ORDER, RewardData, WindowInputs, frame_windows, load_reward_data


class TrainingError(RuntimeError):
    pass


def compute_dtype(name: str):
    if name == "auto":
        return jnp.bfloat16 if jax.default_backend() == "gpu" else jnp.float32
    return jnp.dtype(name)


def backbone_config(config, text_vocab: int) -> dict:
    m = config.model
    return dict(
        d_model=m.d_model, num_layers=m.num_layers, num_heads=m.num_heads, mlp_dim=m.mlp_dim,
        dropout=m.dropout, encoder=config.encoder.kind, use_joint_state=bool(config.data.use_joint_state),
        text_vocab=text_vocab if config.encoder.kind != "clip" else 0, dtype=compute_dtype(m.get("dtype", "auto")),
    )


class RewardModel:
    """A reward model's definition: config, protocols, priors and text table (no data needed).

    Enough to rebuild the learner from a checkpoint (`from_checkpoint`) for labelling/evaluation.
    """

    def __init__(self, config, protocols: dict, proportions: dict, texts, spec: WindowSpec):
        self.config = config
        self.spec = spec
        self.texts = tuple(texts)
        self.protocols = tuple(p for p in PROTOCOL_ORDER if p in protocols)
        self.protocol_names = {p: tuple(protocols[p]) for p in self.protocols}
        self.proportions = {p: np.asarray(proportions[p], np.float32) for p in self.protocols}
        self.num_stages = [len(self.protocol_names[p]) for p in self.protocols]
        self.priors = pad_priors([self.proportions[p] for p in self.protocols])
        self.kind = config.model.get("kind", "sarm")

    def create_learner(self, example: dict, total_steps: int):
        t = self.config.train
        tx = make_optimizer(t.learning_rate, t.weight_decay, total_steps,
                            int(t.warmup_fraction * total_steps), t.grad_clip_norm)
        backbone = backbone_config(self.config, len(self.texts))
        key = jax.random.PRNGKey(self.config.seed)
        if self.kind == "rewind":
            from sarm_jax.models.rewind import ReWiNDLearner
            return ReWiNDLearner.create(key, example, backbone, tx, self.config.model.head_dim,
                                        self.config.model.head_layers)
        return SARMLearner.create(key, example, self.num_stages, self.priors, backbone, tx,
                                  self.config.model.head_dim, self.config.model.head_layers,
                                  self.config.model.stage_conditioning_gt_prob)

    def metadata(self, example: dict, total_steps: int) -> dict:
        return {
            "kind": self.kind, "protocols": {p: list(v) for p, v in self.protocol_names.items()},
            "proportions": {p: v.tolist() for p, v in self.proportions.items()},
            "texts": list(self.texts), "total_steps": int(total_steps),
            "example_shapes": {k: [list(np.shape(v)[1:]), str(np.asarray(v).dtype)] for k, v in example.items()
                               if k not in ("stage", "tau", "progress")},
            "config": self.config.to_dict(),
        }

    @classmethod
    def from_checkpoint(cls, directory, step: int | None = None):
        """(model, learner) restored from a training workdir's `checkpoints/` (or that directory)."""
        directory = Path(directory)
        if (directory / "checkpoints").is_dir():
            directory = directory / "checkpoints"
        ckpt = Checkpointer(directory)
        meta = ckpt.load_metadata()
        config = ml_collections.ConfigDict(meta["config"])
        model = cls(config, meta["protocols"], meta["proportions"], meta["texts"], WindowSpec.from_config(config.window))
        example = {k: np.zeros([1] + shape, dtype) for k, (shape, dtype) in meta["example_shapes"].items()}
        learner = ckpt.restore(model.create_learner(example, meta["total_steps"]), step)
        ckpt.close()
        return model, learner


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
    buf = io.StringIO()
    keys = sorted({k for h in history for k in h})
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    w.writerows(history)
    atomic_write_text(workdir / "train_log.csv", buf.getvalue())


def predict_episode(model: RewardModel, learner, inputs_fn: WindowInputs, episode: int, num_frames: int,
                    protocol: int, predict_fn, batch_size: int) -> np.ndarray:
    """Progress of every frame of one episode (the prediction at each window's current slot)."""
    spec = dataclasses.replace(model.spec, max_rewind=0)  # no rewind when evaluating: drop those slots
    out = np.zeros(num_frames, np.float32)
    text_id = inputs_fn.texts.index(inputs_fn.episodes[episode].task)
    for a in range(0, num_frames, batch_size):
        frames = np.arange(a, min(num_frames, a + batch_size))
        n = frames.size
        frames_p = np.pad(frames, (0, batch_size - n), mode="edge")  # fixed shape: one compile
        idx, mask = frame_windows(num_frames, frames_p, spec)
        batch = {"episode": np.full(batch_size, episode), "indices": idx, "mask": mask,
                 "text_id": np.full(batch_size, text_id, np.int32), "protocol": np.full(batch_size, protocol, np.int32)}
        pred = predict_fn(learner, inputs_fn(batch))
        out[a : a + n] = np.asarray(pred)[:n, spec.observation_steps]
    return out


def train_and_evaluate(config, workdir: str) -> dict[str, float]:
    workdir = Path(workdir)
    parallel.maybe_initialize_distributed()
    data = load_reward_data(config)
    for text in data.summaries.values():
        print(text)
    spec = WindowSpec.from_config(config.window)
    sampler = WindowSampler(data.train, spec, seed=config.seed, protocols=data.protocol_names)
    model = RewardModel(config, data.protocols, data.proportions, sampler.texts, spec)
    inputs_fn = WindowInputs(data, data.train, sampler.texts, config.encoder.kind, config.data.use_joint_state)

    t = config.train
    batch_size = int(t.batch_size)
    steps_per_epoch = sampler.steps_per_epoch(batch_size)
    total_steps = int(t.max_steps) if t.get("max_steps", -1) > 0 else int(t.epochs * steps_per_epoch)
    mesh = parallel.make_mesh()
    local = batch_size // jax.process_count()
    offset = jax.process_index() * local

    example = inputs_fn(sampler.sample(0, batch_size))
    learner = model.create_learner(example, total_steps)
    print(f"reward model ({model.kind}): {count_params(learner.params) / 1e6:.2f}M parameters, "
          f"{len(data.train)} train / {len(data.holdout)} hold-out episodes, {sampler.num_frames} train frames, "
          f"{total_steps} steps of batch {batch_size} on {mesh.devices.size} device(s)")
    ckpt = Checkpointer(workdir / "checkpoints")
    ckpt.save_metadata(model.metadata(example, total_steps))
    start = 0
    if ckpt.latest_step() is not None:
        learner = ckpt.restore(learner)
        start = int(learner.step)
        print(f"resumed from the checkpoint at step {start}")
    learner = parallel.replicate(learner, mesh)
    update = jax.jit(lambda l, b: l.update(b), donate_argnums=0)
    evaluate = jax.jit(lambda l, b: l.evaluate(b))

    # A fixed set of hold-out windows (no augmentation) for the periodic evaluation.
    eval_batch = None
    if data.holdout:
        ho_sampler = WindowSampler(data.holdout, WindowSpec(spec.observation_steps, spec.frame_gap, spec.max_rewind, 0.0, 0.0),
                                   seed=config.seed + 1, protocols=data.protocol_names, wrong_instructions=())
        ho_inputs = WindowInputs(data, data.holdout, sampler.texts, config.encoder.kind, config.data.use_joint_state,
                                 batch_texts=ho_sampler.texts)
        eval_batch = parallel.shard_batch(ho_inputs(ho_sampler.sample(0, batch_size)), mesh)

    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(workdir / "tensorboard"))
    history_path = workdir / "train_history.json"
    history = json.loads(history_path.read_text()) if history_path.exists() and start else []
    history = [h for h in history if h["step"] <= start]
    log_every = max(1, int(t.get("log_every_steps", 50)))
    last_good = ckpt.latest_step()
    halt = int(t.get("halt_after_steps", -1))
    t0, info = time.time(), None
    bar = tqdm(range(start, total_steps), initial=start, total=total_steps, desc="train", disable=not t.get("progress", True))
    for step in bar:
        batch = inputs_fn(sampler.sample(step, local, offset))
        learner, info = update(learner, parallel.shard_batch(batch, mesh))
        done = step + 1
        if done % log_every == 0 or done == total_steps or done % t.checkpoint_every_steps == 0:
            scalars = {k: float(v) for k, v in jax.device_get(info).items()}
            if not all(math.isfinite(v) for v in scalars.values()):
                writer.close()
                raise TrainingError(
                    f"non-finite training loss at step {done} ({scalars}); stopped. The last good checkpoint "
                    f"(step {last_good}) is kept in {ckpt.directory}. Lower train.learning_rate or check the data."
                )
            entry = {"step": done, **scalars, "samples_per_s": batch_size * log_every / max(1e-9, time.time() - t0)}
            if eval_batch is not None and (done % t.eval_every_steps == 0 or done == total_steps):
                ev = {k: float(v) for k, v in jax.device_get(evaluate(learner, eval_batch)).items()}
                entry.update({f"eval_{k}": v for k, v in ev.items()})
            for k, v in entry.items():
                if k != "step":
                    writer.add_scalar(k, v, done)
            history.append(entry)
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            t0 = time.time()
        if done % t.checkpoint_every_steps == 0 or done == total_steps:
            ckpt.save(done, jax.device_get(learner))
            last_good = done
            atomic_write_json(history_path, history)
        if halt > 0 and done >= halt:
            print(f"halting after step {done} as configured (train.halt_after_steps)")
            break
    writer.close()
    atomic_write_json(history_path, history)
    _curve_plot(workdir, history)
    metrics = {"steps": float(int(learner.step))}
    if history:
        metrics.update({k: v for k, v in history[-1].items() if k != "step"})
    if int(learner.step) >= total_steps and data.holdout:
        metrics.update(evaluate_holdout(config, model, data, learner, sampler, workdir))
    ckpt.close()
    return metrics


def evaluate_holdout(config, model: RewardModel, data: RewardData, learner, sampler, workdir: Path) -> dict:
    """Demo MSE over every frame of every hold-out episode, plus a progress plot per episode."""
    mode = config.eval.get("mode", "sparse")
    route = model.protocols.index(mode) if mode in model.protocols else None
    inputs_fn = WindowInputs(data, data.holdout, sampler.texts, config.encoder.kind, config.data.use_joint_state)
    predict_fn = jax.jit(lambda l, x: l.predict(x)["progress"])
    preds, truths = [], []
    plot_dir = workdir / "holdout_progress"
    for i, ep in enumerate(data.holdout):
        protocol = route if route is not None else model.protocols.index(ep.protocol)
        y = predict_episode(model, learner, inputs_fn, i, ep.num_frames, protocol, predict_fn,
                            int(config.eval.get("batch_size", 256)))
        preds.append(y)
        truths.append(ep.progress)
        if i < int(config.eval.get("num_plots", 4)):
            plotting.plot_progress(plot_dir / f"{ep.episode_id.replace('/', '__')}.png",
                                   {"ground truth": ep.progress, model.kind: y},
                                   f"{ep.episode_id} ({ep.protocol}; predicted in {mode if route is not None else 'own'} mode)")
    out = {"demo_mse": demo_mse(preds, truths), "holdout_episodes": float(len(preds))}
    atomic_write_json(workdir / "holdout_eval.json", {
        **out, "mode": mode, "episodes": [e.episode_id for e in data.holdout],
        "per_episode_mse": [float(np.mean((p - t) ** 2)) for p, t in zip(preds, truths)],
    })
    print(f"hold-out demo MSE ({mode} mode): {out['demo_mse']:.5f} over {len(preds)} episodes")
    return out
