"""Job: label every frame of every episode of a dataset with a trained reward model's progress.

For each protocol head of the model (SARM: sparse and dense; ReWiND: its one head) and every
frame t of every episode, the window ending at t (episode start + N frames at gap G, no rewind,
the episode's own task text) is evaluated and the progress at the current-frame slot kept.
Frames of all episodes are packed into large fixed-size batches of one jitted function that
labels every head at once, and
per-frame inputs are gathered from a frame store (built once), so nothing is decoded or encoded
twice.  Output, beside the dataset unless `output` is given:

    <dataset>/progress/<name>.npz   episode_ids, offsets [E+1], progress_<protocol> [N] float32
                                    (and progress_<protocol>_smoothed when smoothing is on)
    <dataset>/progress/<name>.json  the model, protocols, settings and throughput

Several datasets in one run (`config.dataset` comma-separated, e.g. a sparse and a dense one)
share the model and the loaded frozen encoder; with `output` set, each dataset's labels go to
<output>/<dataset directory name>/.

Smoothing (`smooth_progress`) is a separate, optional step: a centred moving average within
each episode, off by default because RA-BC uses the raw progress deltas of the paper.
"""

from __future__ import annotations

import io
import time
import types
from pathlib import Path

import jax
import numpy as np

from sarm_jax.configlib import ConfigError
from sarm_jax.data.rlds import EpisodeDataset
from sarm_jax.fileio import atomic_write_bytes, atomic_write_json
from sarm_jax.reward_data import RewardData, WindowInputs, load_frozen_encoder, open_store
from sarm_jax.train import RewardModel, predict_frames


def smooth_progress(progress: np.ndarray, offsets: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of width `window` frames inside each episode (edges use fewer frames)."""
    if window <= 1:
        return progress.copy()
    out = np.empty_like(progress)
    kernel = np.ones(window)
    for a, b in zip(offsets[:-1], offsets[1:]):
        y = progress[a:b].astype(np.float64)
        num = np.convolve(y, kernel, mode="same")
        den = np.convolve(np.ones_like(y), kernel, mode="same")
        out[a:b] = num / den
    return out


@jax.jit
def _predict_heads(learner, inputs):
    # Module-level, so repeated labelling calls in one process reuse the compiled function.
    return learner.predict_heads(inputs)


def label_dataset(model: RewardModel, learner, dataset_path, *, name: str = "sarm", output=None,
                  batch_size: int = 1024, smoothing_window: int = 0, decode: str | None = None,
                  encoder=None) -> Path:
    """Progress of every frame of the dataset at `dataset_path` under each head of `model`,
    written to `output` (default <dataset>/progress/) as <name>.npz + <name>.json; returns the
    npz path.  A CLIP model's embedding cache is built first if missing or stale, decoding in
    threads or worker processes (`decode`, default the model config's `data.decode`, else "auto").
    `encoder`: the model's frozen encoder, already loaded (`reward_data.load_frozen_encoder`), to
    label several datasets without reloading and re-fingerprinting it each time (about 2.3 s of
    each call on an H100 host for ViT-B/32); default: loaded here."""
    cfg = model.config
    if encoder is not None and cfg.encoder.kind != "clip":
        raise ConfigError(f"an encoder was passed, but the model's encoder is {cfg.encoder.kind!r},"
                          " not a frozen CLIP")
    ds = EpisodeDataset.open(Path(dataset_path).expanduser(), quiet=True)
    cameras = tuple(cfg.data.cameras) if cfg.encoder.kind != "state" else ()
    metas = [ds.metadata(i) for i in range(len(ds))]
    unknown = sorted({m["task"] for m in metas} - set(model.texts))
    if unknown and cfg.encoder.kind != "clip":
        raise ConfigError(f"{ds.path}: tasks {unknown[:3]} were not in the reward model's training data, "
                          "and its learned text table cannot embed them")
    texts = model.texts_for(m["task"] for m in metas)
    if encoder is None and cfg.encoder.kind == "clip":
        encoder = load_frozen_encoder(cfg)
    store = open_store(cfg, ds, "label", encoder, sorted(texts), decode=decode)
    episodes = [types.SimpleNamespace(episode_id=f"label/{m['episode_id']}", task=m["task"]) for m in metas]
    data = RewardData(model.protocol_names, model.proportions, [], [], {"label": store}, cameras, {})
    inputs_fn = WindowInputs(data, episodes, texts, cfg.encoder.kind)
    lengths = np.array([m["num_frames"] for m in metas], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    episode_of = np.repeat(np.arange(len(metas)), lengths)
    frame_of = np.arange(offsets[-1]) - offsets[episode_of]
    heads = model.protocols if model.kind == "sarm" else ("progress",)
    arrays = {"episode_ids": np.array([m["episode_id"] for m in metas]), "offsets": offsets}
    n = int(offsets[-1])
    t0 = time.perf_counter()
    # Every head in one pass: each window is gathered once and the stage backbone, which no
    # head changes, runs once (SARMLearner.predict_heads).
    every_head = predict_frames(model, learner, inputs_fn, episode_of, frame_of, np.zeros(n), _predict_heads,
                                batch_size)
    for h, head in enumerate(heads):
        out = every_head[h]
        key = f"progress_{head}" if model.kind == "sarm" else "progress"
        arrays[key] = out
        if smoothing_window > 1:
            arrays[f"{key}_smoothed"] = smooth_progress(out, offsets, smoothing_window).astype(np.float32)
    seconds = time.perf_counter() - t0
    out_dir = Path(output) if output else Path(ds.path) / "progress"
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path = atomic_write_bytes(out_dir / f"{name}.npz", buf.getvalue())
    atomic_write_json(out_dir / f"{name}.json", {
        "model": model.kind, "protocols": {p: list(v) for p, v in model.protocol_names.items()},
        "heads": list(heads), "frames": n, "episodes": len(metas), "batch_size": batch_size,
        "smoothing_window": smoothing_window, "seconds": seconds,
        "frames_per_second": n / max(seconds, 1e-9),  # dataset frames, every head labelled
        "frames_per_second_per_head": n * len(heads) / max(seconds, 1e-9),
    })
    print(f"labelled {n} frames of {len(metas)} episodes x {len(heads)} head(s) in {seconds:.1f}s -> {path}")
    return path


def run(config, workdir: str) -> dict[str, float]:
    datasets = [d.strip() for d in str(config.dataset).split(",") if d.strip()]
    if not config.checkpoint or not datasets:
        raise ConfigError("set --config.checkpoint=<training workdir> and --config.dataset=<dataset directory>"
                          " (several: comma-separated)")
    names = [Path(d).expanduser().resolve().name for d in datasets]
    if config.output and len(datasets) > 1 and len(set(names)) < len(names):
        raise ConfigError(f"datasets {datasets} share directory names, so their labels would collide under"
                          f" output={config.output!r}: leave output empty (labels go beside each dataset)")
    model, learner = RewardModel.from_checkpoint(Path(config.checkpoint).expanduser())
    # One model and one loaded encoder for every dataset of the run.
    encoder = load_frozen_encoder(model.config) if model.config.encoder.kind == "clip" else None
    metrics: dict[str, float] = {}
    for d, base in zip(datasets, names):
        output = config.output or None
        if output and len(datasets) > 1:
            output = str(Path(output) / base)
        path = label_dataset(model, learner, d, name=config.name, output=output, batch_size=config.batch_size,
                             smoothing_window=config.smoothing_window, decode=config.get("decode", "auto"),
                             encoder=encoder)
        prefix = f"{base}/" if len(datasets) > 1 else ""
        with np.load(path) as z:
            keys = [k for k in z.files if k.startswith("progress")]
            metrics |= {f"{prefix}mean_{k}": float(z[k].mean()) for k in keys}
            metrics[f"{prefix}frames"] = float(z["offsets"][-1])
    return metrics
