"""Whole-dataset labelling: every frame of every episode with a trained reward model's progress.

For each protocol head of the model (SARM: sparse and dense; ReWiND: its one head) and every
frame t of every episode, the window ending at t (episode start + N frames at gap G, no rewind,
the episode's own task text) is evaluated and the progress at the current-frame slot kept.
Frames of all episodes are packed into large fixed-size batches of one jitted function that
labels every head at once, and
per-frame inputs are gathered from a frame store (built once; a dataset the model was trained on
reuses its training store), so nothing is decoded or encoded twice.  When a CLIP embedding cache
has to be built first, the episodes it has finished are labelled on a background thread while
it encodes the rest (`_LabelsDuringBuild`), with the same labels.  Output, beside the dataset
unless `output` is given:

    <dataset>/progress/<name>.npz   episode_ids, offsets [E+1], progress_<protocol> [N] float32
                                    (and progress_<protocol>_smoothed when smoothing is on)
    <dataset>/progress/<name>.json  the model, protocols, settings and throughput

written and read back by `sarm_jax.data.progress`.

Smoothing (`smooth_progress`) is a separate, optional step: a centred moving average within
each episode, off by default because RA-BC uses the raw progress deltas of the paper.
"""

from __future__ import annotations

import hashlib
import queue
import threading
import time
import types
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from sarm_jax.configlib import ConfigError
from sarm_jax.data.progress import write_progress
from sarm_jax.data.rlds import EpisodeDataset
from sarm_jax.reward.compat import check_dataset
from sarm_jax.reward.data import (EmbeddingStore, RewardData, WindowInputs, check_env_state, load_frozen_encoder,
                                  open_store, reads_images)
from sarm_jax.reward.model import RewardModel
from sarm_jax.reward.predict import predict_frames
from sarm_jax.reward.sarm import ENV_STATE_ENCODER, env_state_dim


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


class _LabelsDuringBuild:
    """Labels the episodes a CLIP cache build finishes (`build_cache`'s `on_episode`), in full
    batches on a background thread, while the build decodes and encodes later ones.  The caller
    then labels only what is left: the last partial batch.  The inputs are the finished cache's,
    byte for byte, through the same compiled function, so the labels are the same."""

    def __init__(self, model, learner, texts, episodes, offsets: np.ndarray, batch_size: int, heads: int):
        self._model, self._learner, self._texts, self._episodes = model, learner, texts, episodes
        self._offsets, self._batch_size = offsets, batch_size
        n = int(offsets[-1])
        self.progress = np.zeros((heads, n), np.float32)
        self.labelled = np.zeros(n, bool)
        self.seconds = 0.0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def __call__(self, view, i: int) -> None:  # on the build's thread
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, args=(view,), name="label-during-build", daemon=True)
            self._thread.start()
        self._queue.put(i)

    def _run(self, view) -> None:
        try:
            inputs_fn = _label_inputs(self._model, EmbeddingStore(view), self._episodes, self._texts)
            pending = np.zeros(0, np.int64)
            while (i := self._queue.get()) is not None:
                pending = np.concatenate([pending, np.arange(self._offsets[i], self._offsets[i + 1])])
                k = len(pending) // self._batch_size * self._batch_size
                if k:
                    t0 = time.perf_counter()
                    rows, pending = pending[:k], pending[k:]
                    self.progress[:, rows] = _label_rows(self._model, self._learner, inputs_fn, self._offsets, rows,
                                                         self._batch_size)
                    self.labelled[rows] = True
                    self.seconds += time.perf_counter() - t0
        except BaseException as e:  # re-raised by stop() on the caller's thread
            self._error = e

    def stop(self, raise_error: bool = True) -> None:
        """Waits for the batches in hand; raises what the thread raised (unless the build itself
        failed: its error is the one to see)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        if self._error is not None and raise_error:
            raise self._error


def _store_name(cfg, path: Path) -> str:
    """The frame store's (embedding cache's) name for the dataset at `path`: its name in the
    model's training config when the model was trained on it, so that store is reused, else one
    of its own (stores of different datasets under one `data.cache_dir` must not share a name)."""
    for name, d in cfg.data.datasets.items():
        if d.path and Path(d.path).expanduser().resolve() == path.resolve():
            return name
    return f"label_{path.name}_{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:8]}"


def _label_inputs(model, store, episodes, texts) -> WindowInputs:
    """Model inputs of the windows of `episodes` (ids "label/<episode>"), read from `store`."""
    cfg = model.config
    cameras = tuple(cfg.data.cameras) if reads_images(cfg.encoder.kind) else ()
    data = RewardData(model.protocol_names, model.proportions, [], [], {"label": store}, cameras, {})
    return WindowInputs(data, episodes, texts, cfg.encoder.kind)


def _label_rows(model, learner, inputs_fn, offsets: np.ndarray, rows: np.ndarray, batch_size: int) -> np.ndarray:
    """[heads, len(rows)] progress of dataset frames `rows` (flat frame indices)."""
    episode = np.searchsorted(offsets, rows, side="right") - 1
    return predict_frames(model, learner, inputs_fn, episode, rows - offsets[episode], np.zeros(len(rows)),
                          _predict_heads, batch_size)


def label_dataset(model: RewardModel, learner, dataset_path, *, name: str = "sarm", output=None,
                  batch_size: int = 1024, smoothing_window: int = 0, encoder=None) -> Path:
    """Progress of every frame of the dataset at `dataset_path` under each head of `model`,
    written to `output` (default <dataset>/progress/) as <name>.npz + <name>.json; returns the
    npz path.  A CLIP model's embedding cache is built first if missing or stale (`build_cache`),
    and episodes it finishes are labelled while later ones encode.
    `encoder`: the model's frozen encoder, already loaded (`reward.data.load_frozen_encoder`), to
    label several datasets without reloading and re-fingerprinting it each time (seconds per
    call for ViT-B/32); default: loaded here."""
    cfg = model.config
    if encoder is not None and cfg.encoder.kind != "clip":
        raise ConfigError(f"an encoder was passed, but the model's encoder is {cfg.encoder.kind!r},"
                          " not a frozen CLIP")
    ds = EpisodeDataset.open(Path(dataset_path).expanduser(), quiet=True)
    check_dataset(model, learner, ds)
    if cfg.encoder.kind == ENV_STATE_ENCODER:
        check_env_state(ds, _store_name(cfg, Path(ds.path)), env_state_dim(learner.param_tree()))
    metas = [ds.metadata(i) for i in range(len(ds))]
    texts = model.texts_for(m["task"] for m in metas)
    if encoder is None and cfg.encoder.kind == "clip":
        encoder = load_frozen_encoder(cfg)
    episodes = [types.SimpleNamespace(episode_id=f"label/{m['episode_id']}", task=m["task"]) for m in metas]
    lengths = np.array([m["num_frames"] for m in metas], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    heads = model.protocols if model.kind == "sarm" else ("progress",)
    # Called by a CLIP cache build only: other stores are complete before labelling starts.
    during = _LabelsDuringBuild(model, learner, texts, episodes, offsets, batch_size, len(heads))
    try:
        store = open_store(cfg, ds, _store_name(cfg, Path(ds.path)), encoder, sorted(texts), on_episode=during)
    except BaseException:
        during.stop(raise_error=False)
        raise
    during.stop()
    inputs_fn = _label_inputs(model, store, episodes, texts)
    arrays = {"episode_ids": np.array([m["episode_id"] for m in metas]), "offsets": offsets}
    n = int(offsets[-1])
    t0 = time.perf_counter()
    # Every head in one pass: each window is gathered once and the stage backbone, which no
    # head changes, runs once (SARMLearner.predict_heads).  What a cache build labelled as it
    # went is kept.
    every_head = during.progress
    rest = np.flatnonzero(~during.labelled)
    # In chunks of whole batches (the same padded batches, so the same labels) for a progress bar.
    chunk = 16 * batch_size
    with tqdm(total=len(rest), desc=f"labelling {Path(ds.path).name}", unit="frame", disable=not len(rest)) as bar:
        for a in range(0, len(rest), chunk):
            rows = rest[a : a + chunk]
            every_head[:, rows] = _label_rows(model, learner, inputs_fn, offsets, rows, batch_size)
            bar.update(len(rows))
    for h, head in enumerate(heads):
        out = every_head[h]
        key = f"progress_{head}" if model.kind == "sarm" else "progress"
        arrays[key] = out
        if smoothing_window > 1:
            arrays[f"{key}_smoothed"] = smooth_progress(out, offsets, smoothing_window).astype(np.float32)
    seconds = time.perf_counter() - t0
    during_s, during_n = during.seconds, int(during.labelled.sum())
    out_dir = Path(output) if output else Path(ds.path) / "progress"
    path = write_progress(out_dir / f"{name}.npz", arrays, ds, {
        "model": model.kind, "protocols": {p: list(v) for p, v in model.protocol_names.items()},
        "heads": list(heads), "frames": n, "episodes": len(metas), "batch_size": batch_size,
        "smoothing_window": smoothing_window,
        # Labelling after the embeddings were ready, on this thread; and during the cache build,
        # overlapped with it.  The rates are of the labelling work itself, both parts.
        "seconds": seconds, "seconds_during_build": during_s, "frames_during_build": during_n,
        "frames_per_second": n / max(seconds + during_s, 1e-9),  # dataset frames, every head labelled
        "frames_per_second_per_head": n * len(heads) / max(seconds + during_s, 1e-9),
    })
    during_msg = f" ({during_n} of them during the cache build, {during_s:.1f}s)" if during_n else ""
    print(f"labelled {n} frames of {len(metas)} episodes x {len(heads)} head(s) in {seconds + during_s:.1f}s"
          f"{during_msg} -> {path}")
    return path
