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

import collections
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
from sarm_jax.data.sampling import WindowSampler, WindowSpec, full_window
from sarm_jax.evaluation import demo_mse
from sarm_jax.fileio import atomic_write_json, atomic_write_text
from sarm_jax.models.sarm import ATTENTION, ATTENTION_BIASES, ATTENTION_KEYS
from sarm_jax.models.sarm_learner import SARMLearner, count_params, make_optimizer, pad_priors
from sarm_jax.reward_data import PROTOCOL_ORDER, RewardData, WindowInputs, load_reward_data


class TrainingError(RuntimeError):
    pass


def compute_dtype(name: str):
    if name == "auto":
        return jnp.bfloat16 if jax.default_backend() == "gpu" else jnp.float32
    return jnp.dtype(name)


def gpu_default(value, field: str) -> bool:
    """A boolean model option whose "auto" means on GPUs, where a small-batch step is
    latency-bound: `model.fuse_models` (both backbones in one vmapped computation) and
    `model.flat_params` (see `param_storage`)."""
    if isinstance(value, bool):
        return value
    text = str(value).lower()
    if text == "auto":
        return jax.default_backend() == "gpu"
    if text in ("true", "false"):
        return text == "true"
    raise ConfigError(f"model.{field} must be 'auto', True or False, got {value!r}")


def param_storage(value, fused_sarm: bool) -> bool | str:
    """`model.flat_params`: True (one vector), False (per tensor), "packed" (per tensor, the small
    tensors in one vector) or "auto": on GPUs "packed" for fused SARM models (whose backbones are
    stored stacked, `PairedLayout`) and one vector otherwise; per tensor on the CPU.

    On an H100 at the paper's size (batch 64, fused): packed 8,398 samples/s, paired per-tensor
    8,161, paired flat vector 7,871 (`experiments/benchmarks/sarm_train_throughput.py`)."""
    text = str(value).lower()
    if text == "packed":
        return "packed"
    if text == "auto" and fused_sarm:
        return "packed" if jax.default_backend() == "gpu" else False
    try:
        return gpu_default(value, "flat_params")
    except ConfigError:
        raise ConfigError(f"model.flat_params must be 'auto', True, False or 'packed', got {value!r}") from None


def adam_mu_dtype(name: str, dtype=jnp.float32):
    """`train.adam_mu_dtype`: "auto" (default), float32 or bfloat16: AdamW's first moment stored
    at half precision (less optimizer memory traffic).  "auto" is bfloat16 where the model
    computes in bfloat16 (the GPU default) and float32 otherwise.

    At the paper's size: on an H100 8,775 vs 8,638 samples/s (packed storage, grad_dtype auto),
    on an H200 9,573 vs 9,325 (`experiments/benchmarks/sarm_train_throughput.py`).  On the CPU
    demo (`configs/sim_sarm.py:demo`, float32 compute, one seed) bfloat16 gave Demo MSE 0.0359
    against 0.0365, the same rollout rho (0.17) and classes."""
    text = str(name)
    if text == "auto":
        return jnp.bfloat16 if jnp.dtype(dtype) == jnp.bfloat16 else None
    if text not in ("float32", "bfloat16"):
        raise ConfigError(f"train.adam_mu_dtype must be 'auto', 'float32' or 'bfloat16', got {name!r}")
    return None if text == "float32" else jnp.bfloat16


def gradient_dtype(name, dtype):
    """`train.grad_dtype`: the dtype of the large matrices' gradients (see
    `SARMLearner.grad_dtype`); "auto" (default) the compute dtype, float32 or bfloat16.  With
    packed storage (the GPU default) the matrices' bfloat16 cast is also kept between steps.

    The float32 gradient of a matrix used in bfloat16 is the upcast of a bfloat16 product, so
    this changes no value; the kept cast saves the step's reading of the float32 matrices (on an
    H200 at the paper's size: 9,325 against 9,205 samples/s; bfloat16 gradients without the
    kept cast, 9,200)."""
    text = str(name)
    if text == "auto":
        return None if jnp.dtype(dtype) == jnp.float32 else jnp.dtype(dtype)
    if text not in ("float32", "bfloat16"):
        raise ConfigError(f"train.grad_dtype must be 'auto', 'float32' or 'bfloat16', got {name!r}")
    return None if text == "float32" else jnp.dtype(jnp.bfloat16)


def steps_per_call(t, log_every: int) -> int:
    """`train.steps_per_call`: optimizer steps per dispatch of the jitted update (a `lax.scan`
    over that many batches; default 1).  The log (`log_every`, as the loop uses it), evaluation
    and checkpoint periods must be multiples of it; steps before a halt or the end that do not
    fill a group run one by one."""
    k = t.get("steps_per_call", 1)
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ConfigError(f"train.steps_per_call must be a positive integer, got {k!r}")
    periods = {"log_every_steps": log_every, **{f: t[f] for f in ("eval_every_steps", "checkpoint_every_steps") if f in t}}
    for field, every in periods.items():
        if int(every) % k:
            raise ConfigError(f"train.{field} ({every}) must be a multiple of train.steps_per_call ({k})")
    return k


def stack_steps(batches) -> dict:
    """k host batches as `multi_step` takes them: each field stacked on axis 1 ([B, k, ...]), so
    the data-parallel axis stays first and `parallel.shard_batch` splits it as usual."""
    return {key: np.stack([np.asarray(b[key]) for b in batches], 1) for key in batches[0]}


def multi_step(learner, batches):
    """Steps of `learner.update` over batches stacked by `stack_steps`; every step's metrics,
    stacked.  Each step folds its own step number into the dropout key, so this equals k single
    steps."""
    return jax.lax.scan(lambda l, b: l.update(b), learner, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), batches))


def _last_of_steps(learner, batches):
    learner, info = multi_step(learner, batches)
    return learner, jax.tree.map(lambda x: x[-1], info)


def attention_implementation(name: str, dtype) -> str:
    """`model.attention`: "xla", "cudnn", or "auto": cuDNN's fused attention where it runs (CUDA
    GPUs of compute capability 8.0 or more, computing in bf16), XLA's elsewhere.  Resolved per
    machine, like `compute_dtype`, so a checkpoint trained on a GPU still labels on a CPU."""
    if name != "auto":
        return name
    if jax.default_backend() != "gpu" or jnp.dtype(dtype) != jnp.bfloat16:
        return "xla"
    capability = getattr(jax.devices()[0], "compute_capability", None)  # absent on ROCm
    try:
        major = int(str(capability).split(".")[0])
    except ValueError:
        return "xla"
    return "cudnn" if major >= 8 else "xla"


def backbone_config(config, text_vocab: int) -> dict:
    m = config.model
    for field, choices in (("attention", ATTENTION + ("auto",)), ("attention_keys", ATTENTION_KEYS),
                           ("attention_biases", ATTENTION_BIASES)):
        if field in m and m[field] not in choices:
            raise ConfigError(f"model.{field} must be one of {choices}, got {m[field]!r}")
    dtype = compute_dtype(m.get("dtype", "auto"))
    return dict(
        d_model=m.d_model, num_layers=m.num_layers, num_heads=m.num_heads, mlp_dim=m.mlp_dim,
        dropout=m.dropout, encoder=config.encoder.kind, use_joint_state=bool(config.data.use_joint_state),
        text_vocab=text_vocab if config.encoder.kind != "clip" else 0, dtype=dtype,
        attention=attention_implementation(m.get("attention", "xla"), dtype),
        attention_keys=m.get("attention_keys", "mask"),
        attention_biases=m.get("attention_biases", "qkv"),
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

    def texts_for(self, tasks) -> tuple[str, ...]:
        """The model's text table, extended by tasks it never saw (a frozen text encoder embeds any)."""
        return self.texts + tuple(sorted(set(tasks) - set(self.texts)))

    def create_learner(self, example: dict, total_steps: int):
        t = self.config.train
        backbone = backbone_config(self.config, len(self.texts))
        # A config older than the field (none named it) keeps the float32 moment it trained with.
        tx = make_optimizer(t.learning_rate, t.weight_decay, total_steps,
                            int(t.warmup_fraction * total_steps), t.grad_clip_norm,
                            mu_dtype=adam_mu_dtype(t.get("adam_mu_dtype", "float32"), backbone["dtype"]))
        key = jax.random.PRNGKey(self.config.seed)
        fuse = gpu_default(self.config.model.get("fuse_models", "auto"), "fuse_models")
        flat = param_storage(self.config.model.get("flat_params", "auto"), fused_sarm=self.kind != "rewind" and fuse)
        if self.kind == "rewind":
            from sarm_jax.models.rewind import ReWiNDLearner
            return ReWiNDLearner.create(key, example, backbone, tx, self.config.model.head_dim,
                                        self.config.model.head_layers, flat_params=flat)
        grads = gradient_dtype(t.get("grad_dtype", "auto"), backbone["dtype"])
        return SARMLearner.create(key, example, self.num_stages, self.priors, backbone, tx,
                                  self.config.model.head_dim, self.config.model.head_layers,
                                  self.config.model.stage_conditioning_gt_prob,
                                  fuse, flat_params=flat, prepass=self.config.model.get("stage_prepass", "subset"),
                                  grad_dtype=grads, keep_compute_copy=grads is not None)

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


def predict_frames(model: RewardModel, learner, inputs_fn: WindowInputs, episode, frames, protocol,
                   predict_fn, batch_size: int) -> np.ndarray:
    """Progress at frames[i] of episodes[i] (indices into `inputs_fn.episodes`), through head protocol[i].

    Each frame's window (episode start + N frames, no rewind slots: empty slots are masked and
    change nothing, so they are left out) with the episode's own task text; fixed-size padded
    batches, so one compile serves every call.  Returns [n]; a `predict_fn` that returns every
    head at once ([H, B, W], `learner.predict_heads`) gives [H, n], and `protocol` is then unused.
    """
    spec = dataclasses.replace(model.spec, max_rewind=0)
    episode, frames, protocol = (np.asarray(x, np.int64) for x in (episode, frames, protocol))
    text_id = inputs_fn.task_ids[episode]
    if (text_id < 0).any():
        raise ConfigError(f"episode {inputs_fn.episodes[int(episode[np.argmax(text_id < 0)])].episode_id!r}: "
                          "its task is not in the model's text table")
    n = episode.size
    parts = []
    in_flight = collections.deque()  # (start, device result): the next batch is built meanwhile

    def retire():
        p, y = in_flight.popleft()
        parts.append(np.asarray(y)[..., : min(batch_size, n - p), spec.observation_steps])

    for a in range(0, n, batch_size):
        sel = np.pad(np.arange(a, min(n, a + batch_size)), (0, max(0, a + batch_size - n)), mode="edge")
        idx, mask = full_window(frames[sel], np.zeros(batch_size, np.int64), spec)
        batch = {"episode": episode[sel], "indices": idx, "mask": mask, "text_id": text_id[sel],
                 "protocol": protocol[sel].astype(np.int32)}
        in_flight.append((a, predict_fn(learner, inputs_fn(batch))))
        if len(in_flight) > 1:
            retire()
    while in_flight:
        retire()
    return np.concatenate(parts, axis=-1).astype(np.float32) if parts else np.zeros(0, np.float32)


def predict_episode(model: RewardModel, learner, inputs_fn: WindowInputs, episode: int, num_frames: int,
                    protocol: int, predict_fn, batch_size: int) -> np.ndarray:
    """Progress of every frame of one episode (the prediction at each window's current slot)."""
    return predict_frames(model, learner, inputs_fn, np.full(num_frames, episode), np.arange(num_frames),
                          np.full(num_frames, protocol), predict_fn, batch_size)


def train_and_evaluate(config, workdir: str) -> dict[str, float]:
    workdir = Path(workdir)
    parallel.maybe_initialize_distributed()
    data = load_reward_data(config)
    for text in data.summaries.values():
        print(text)
    if config.eval.get("checkpoint", ""):  # evaluation only, of a model trained elsewhere
        source = Path(config.eval.checkpoint)
        source = source if source.is_absolute() else (workdir / source).resolve()
        model, learner = RewardModel.from_checkpoint(source)
        print(f"evaluating the model trained in {source}")
        return {"steps": float(int(learner.step)), **evaluate(config, model, data, learner, workdir)}
    spec = WindowSpec.from_config(config.window)
    sampler = WindowSampler(data.train, spec, seed=config.seed, protocols=data.protocol_names)
    model = RewardModel(config, data.protocols, data.proportions, sampler.texts, spec)
    inputs_fn = WindowInputs(data, data.train, sampler.texts, config.encoder.kind)

    t = config.train
    batch_size = int(t.batch_size)
    log_every = max(1, int(t.get("log_every_steps", 50)))
    per_call = steps_per_call(t, log_every)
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
    update_many = jax.jit(_last_of_steps, donate_argnums=0) if per_call > 1 else None
    eval_step = jax.jit(lambda l, b: l.evaluate(b))

    # A fixed set of hold-out windows (no augmentation) for the periodic evaluation.
    eval_batch = None
    own_holdout = [e for e in data.holdout if e.protocol in data.protocols]  # cross-validated sets differ
    if own_holdout:
        ho_sampler = WindowSampler(own_holdout, WindowSpec(spec.observation_steps, spec.frame_gap, spec.max_rewind, 0.0, 0.0),
                                   seed=config.seed + 1, protocols=data.protocol_names, wrong_instructions=())
        ho_inputs = WindowInputs(data, own_holdout, sampler.texts, config.encoder.kind, batch_texts=ho_sampler.texts)
        eval_batch = parallel.shard_batch(ho_inputs(ho_sampler.sample(0, batch_size)), mesh)

    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(workdir / "tensorboard"))
    history_path = workdir / "train_history.json"
    history = json.loads(history_path.read_text()) if history_path.exists() and start else []
    history = [h for h in history if h["step"] <= start]
    last_good = ckpt.latest_step()
    halt = int(t.get("halt_after_steps", -1))
    # Where the logged throughput counts from: (step, time) once the first dispatch has run, so
    # no interval includes compilation, and reset after each log (with its evaluation and save).
    timed, info = None, None
    stop = min(total_steps, halt) if halt > 0 else total_steps
    bar = tqdm(total=total_steps, initial=start, desc="train", disable=not t.get("progress", True))
    done = start
    while done < stop:
        step = done
        # Several steps per dispatch only on whole aligned groups (the log and checkpoint periods
        # are multiples of it), so every logged, evaluated or saved step is one a group ends at.
        n = per_call if update_many is not None and step % per_call == 0 and step + per_call <= stop else 1
        if n > 1:
            batches = stack_steps([inputs_fn(sampler.sample(s, local, offset)) for s in range(step, step + n)])
            learner, info = update_many(learner, parallel.shard_batch(batches, mesh))
        else:
            batch = inputs_fn(sampler.sample(step, local, offset))
            learner, info = update(learner, parallel.shard_batch(batch, mesh))
        done = step + n
        bar.update(n)
        if timed is None:
            jax.block_until_ready(info)
            timed = (done, time.time())
        save = done % t.checkpoint_every_steps == 0 or done == total_steps
        if done % log_every == 0 or save:
            scalars = {k: float(v) for k, v in jax.device_get(info).items()}
            if not all(math.isfinite(v) for v in scalars.values()):
                writer.close()
                raise TrainingError(
                    f"non-finite training loss at step {done} ({scalars}); stopped. The last good checkpoint "
                    f"(step {last_good}) is kept in {ckpt.directory}. Lower train.learning_rate or check the data."
                )
            entry = {"step": done, **scalars}
            if done > timed[0]:  # not when the first logged step is the first step run
                entry["samples_per_s"] = batch_size * (done - timed[0]) / max(1e-9, time.time() - timed[1])
            if eval_batch is not None and (done % t.eval_every_steps == 0 or done == total_steps):
                ev = {k: float(v) for k, v in jax.device_get(eval_step(learner, eval_batch)).items()}
                entry.update({f"eval_{k}": v for k, v in ev.items()})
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
    metrics = {"steps": float(int(learner.step))}
    if history:
        metrics.update({k: v for k, v in history[-1].items() if k != "step"})
    if int(learner.step) >= total_steps:
        metrics.update(evaluate(config, model, data, learner, workdir))
    ckpt.close()
    return metrics


def head_for(model: RewardModel, mode: str, protocol: str | None) -> int:
    """The head an evaluated episode goes through: the `mode` head when the model has it, the
    episode's own protocol's for mode "own", else the model's first (a single-scheme model)."""
    if mode in model.protocols:
        return model.protocols.index(mode)
    if mode == "own" and protocol in model.protocols:
        return model.protocols.index(protocol)
    return 0


def _curves(config, model, learner, data, episodes, heads) -> list[np.ndarray]:
    inputs_fn = WindowInputs(data, episodes, model.texts_for(e.task for e in episodes), config.encoder.kind)
    predict_fn = jax.jit(lambda l, x: l.predict(x)["progress"])
    bs = int(config.eval.get("batch_size", 256))
    return [predict_episode(model, learner, inputs_fn, i, e.num_frames, h, predict_fn, bs)
            for i, (e, h) in enumerate(zip(episodes, heads))]


def _vb_copy(config, data: RewardData, name: str, source_name: str, episode_ids, workdir: Path) -> str:
    """A brightness-perturbed copy of some episodes of a dataset; returns the new store's name."""
    from sarm_jax.data.perturb import brightness_copy
    from sarm_jax.data.rlds import EpisodeDataset
    from sarm_jax.reward_data import add_eval_dataset

    src = EpisodeDataset.open(_dataset_path(config, source_name), quiet=True)
    wanted = set(episode_ids)
    idx = [i for i, e in enumerate(src.episode_ids) if e in wanted]
    path = brightness_copy(src, workdir / "vb_data" / name, max_delta=float(config.eval.brightness),
                           seed=config.seed, episodes=idx, name=name)
    add_eval_dataset(config, data, name, path)
    return name


def _dataset_path(config, name: str) -> Path:
    if name == "rollouts":
        return Path(config.eval.rollouts.path).expanduser()
    return Path(config.data.datasets[name].path).expanduser()


def evaluate(config, model: RewardModel, data: RewardData, learner, workdir: Path) -> dict:
    """Demo MSE on the hold-out and, with `eval.rollouts`, the SE/PSE/FE rollout classification.

    With `eval.brightness` > 0 both run on copies whose frames have perturbed brightness (VB).
    """
    import types

    from sarm_jax.evaluation import rollout_report
    from sarm_jax.reward_data import add_eval_dataset

    mode = config.eval.get("mode", "sparse")
    vb = float(config.eval.get("brightness", 0.0) or 0.0) > 0
    out: dict = {}
    holdout = list(data.holdout)
    if vb and holdout:  # same episodes and labels, perturbed frames
        by_dataset: dict[str, list[str]] = {}
        for e in holdout:
            d, _, local = e.episode_id.partition("/")
            by_dataset.setdefault(d, []).append(local)
        for d, ids in by_dataset.items():
            _vb_copy(config, data, f"vb_{d}", d, ids, workdir)
        holdout = [dataclasses.replace(e, episode_id="vb_" + e.episode_id) for e in holdout]
    if holdout:
        heads = [head_for(model, mode, e.protocol) for e in holdout]
        preds = _curves(config, model, learner, data, holdout, heads)
        truths = [e.progress for e in holdout]
        out["demo_mse"] = demo_mse(preds, truths)
        out["holdout_episodes"] = float(len(holdout))
        for i, (e, y) in enumerate(zip(holdout, preds)):
            if i < int(config.eval.get("num_plots", 4)):
                plotting.plot_progress(workdir / "holdout_progress" / f"{e.episode_id.replace('/', '__')}.png",
                                       {"ground truth": e.progress, model.kind: y},
                                       f"{e.episode_id} ({e.protocol}; {mode} mode{', VB' if vb else ''})")
        atomic_write_json(workdir / "holdout_eval.json", {
            "demo_mse": out["demo_mse"], "mode": mode, "brightness": config.eval.get("brightness", 0.0),
            "episodes": [e.episode_id for e in holdout],
            "per_episode_mse": [float(np.mean((p - t) ** 2)) for p, t in zip(preds, truths)],
        })
        print(f"hold-out demo MSE ({mode} mode{', VB' if vb else ''}): {out['demo_mse']:.5f} over {len(holdout)} episodes")
    rollouts_cfg = config.eval.get("rollouts", None)
    if rollouts_cfg is not None and rollouts_cfg.get("path", ""):
        metas = add_eval_dataset(config, data, "rollouts", rollouts_cfg.path)
        missing = [m["episode_id"] for m in metas if m["tags"].get("outcome") not in ("SE", "PSE", "FE")]
        if missing:
            raise ConfigError(f"rollouts {missing[:3]} in {rollouts_cfg.path} have no tags['outcome'] in SE/PSE/FE")
        if vb:
            _vb_copy(config, data, "vb_rollouts", "rollouts", [m["episode_id"].partition("/")[2] for m in metas], workdir)
            for m in metas:
                m["episode_id"] = "vb_" + m["episode_id"]
        eps = [types.SimpleNamespace(episode_id=m["episode_id"], task=m["task"], num_frames=m["num_frames"])
               for m in metas]
        curves = _curves(config, model, learner, data, eps, [head_for(model, mode, None)] * len(eps))
        truth = [m["tags"]["outcome"] for m in metas]
        report = rollout_report(curves, truth)
        out["rollout_rho"] = report["rho"]
        for c in ("SE", "PSE", "FE"):
            out[c] = f"{report[c + '_correct']}/{report[c + '_total']}"
        shown: dict[str, int] = {}
        for m, y, label in zip(metas, curves, report["labels"]):
            k = m["tags"]["outcome"]
            shown[k] = shown.get(k, 0) + 1
            if shown[k] <= int(config.eval.get("num_plots", 4)):
                plotting.plot_progress(workdir / "rollout_progress" / f"{m['episode_id'].replace('/', '__')}.png",
                                       {model.kind: y}, f"{m['episode_id']}: true {k}, classified {label}")
        atomic_write_json(workdir / "rollout_eval.json", {
            **report, "episodes": [m["episode_id"] for m in metas], "truth": truth,
            "mean_progress": [float(np.mean(c)) for c in curves], "final_progress": [float(c[-1]) for c in curves],
        })
        print(f"rollouts: rho {report['rho']:.2f}, SE {out['SE']}, PSE {out['PSE']}, FE {out['FE']}")
    return out
