"""Reward-model data: datasets -> labelled train/hold-out episodes -> model inputs per window.

One run trains on the union of several datasets, each annotated under its own protocol (the
paper: a sparse dataset and a dense one).  Priors are estimated on the training splits; the
hold-out episodes are labelled with the same priors.  Per-frame arrays come from a `FrameStore`
per dataset, so building a batch is a gather of rows, never a decode.  The env_state encoder
reads each frame's `environment_state` extra beside the joint state (`EnvStateStore`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from sarm_jax.configlib import ConfigError
from sarm_jax.data import annotations as ann
from sarm_jax.data.episode import ENV_STATE_EXTRA
from sarm_jax.data.frame_store import FrameStore
from sarm_jax.data.labels import EpisodeLabels, build_labels
from sarm_jax.data.rlds import EpisodeDataset, format_summary
from sarm_jax.reward.device_data import DeviceTables, gather_rows
from sarm_jax.reward.sarm import ENV_STATE_ENCODER

# Protocols in a fixed order: the model's head index of a protocol is its position here.
PROTOCOL_ORDER = ("sparse", "dense")
# `data.single_stage` (LeRobot's annotation_mode "single_stage"): one stage of this name covers
# every episode, under the sparse head, with prior 1.
SINGLE_STAGE = {"sparse": ("task",)}


class EmbeddingStore:
    """A frozen-embedding cache seen through the `FrameStore` interface (rows, gather)."""

    def __init__(self, cache):
        self.cache = cache
        self.root = cache.directory

    @property
    def num_rows(self) -> int:
        return len(self.cache.joint_state)

    def flat_index(self, episode_ids, frames):
        frames = np.asarray(frames, np.int64)
        rows = np.array([self.cache.offsets[self.cache.row_of(e)] for e in episode_ids], np.int64)
        return rows.reshape((-1,) + (1,) * (frames.ndim - 1)) + frames

    def gather(self, rows, cameras=()):
        flat = rows.reshape(-1)
        out = {"state": np.asarray(self.cache.joint_state[flat], np.float32).reshape(rows.shape + (-1,))}
        if cameras:
            out["frames"] = self.cache.gather(rows, cameras)
        return out

    def text_table(self, texts):
        return np.asarray(self.cache.text_embeddings(texts), np.float32)


def reads_images(kind: str) -> bool:
    """Whether an encoder kind reads camera frames (clip, conv) rather than simulator state."""
    return kind in ("clip", "conv")


class EnvStateStore:
    """A dataset's joint state (its `FrameStore`) and per-frame environment state, through the
    `FrameStore` interface; `gather` adds "env_state" [..., P].

    The environment state is read once, when the store opens, into one array with the frame
    store's row order (tens of floats a frame)."""

    def __init__(self, frames: FrameStore, env_state: np.ndarray):
        if len(env_state) != int(frames.lengths.sum()):
            raise ConfigError(f"{frames.root}: {int(frames.lengths.sum())} frames, but {len(env_state)} rows of"
                              f" {ENV_STATE_EXTRA!r}")
        self.frames = frames
        self.root = frames.root
        self.env_state = env_state

    @property
    def num_rows(self) -> int:
        return self.frames.num_rows

    @classmethod
    def open(cls, ds, frames: FrameStore, name: str) -> "EnvStateStore":
        """The store of dataset `ds` (named `name` in the config) over its built frame store."""
        check_env_state(ds, name)
        rows = [ds.episode(ds.index_of(e)).extras[ENV_STATE_EXTRA] for e in frames.episode_ids]
        return cls(frames, np.concatenate(rows).astype(np.float32, copy=False))

    def flat_index(self, episode_ids, frames):
        return self.frames.flat_index(episode_ids, frames)

    def gather(self, rows, cameras=()):
        out = self.frames.gather(rows)
        out[ENV_STATE_ENCODER] = self.env_state[rows.reshape(-1)].reshape(rows.shape + self.env_state.shape[1:])
        return out


def check_env_state(ds, name: str, size: int | None = None) -> None:
    """Raises ConfigError, in one line naming the dataset, an episode and the field, when the
    episodes of `ds` carry no per-frame environment state, or (with `size`, what a trained
    model reads) one of another size.  The dataset schema gives every episode the same extras."""
    first = ds.episode_ids[0] if len(ds) else "(none)"
    where = f"dataset {name!r} ({ds.path}), episode {first!r}"
    shape = ds.schema.extras.get(ENV_STATE_EXTRA)
    if shape is None:
        raise ConfigError(
            f"{where}: no field 'extras/{ENV_STATE_EXTRA}', which encoder.kind {ENV_STATE_ENCODER!r} reads (its extras:"
            f" {sorted(ds.schema.extras) or 'none'}); the simulated generator (sarm_jax/envs/generate.py) writes it")
    if size is not None and tuple(shape) != (size,):
        raise ConfigError(f"{where}: field 'extras/{ENV_STATE_EXTRA}' has per-frame shape {list(shape)}, but the"
                          f" reward model reads [{size}] (another task or env version)")


def load_frozen_encoder(config):
    from sarm_jax.models import clip

    path = Path(config.encoder.checkpoint).expanduser()
    dtype = "bfloat16" if config.model.dtype in ("auto", "bfloat16") else "float32"
    import jax

    if dtype == "bfloat16" and jax.default_backend() != "gpu":
        dtype = "float32"
    return clip.load_encoder(path, dtype=dtype, require_tokenizer=True)


def open_store(config, ds, name: str, encoder=None, extra_texts=(), on_episode=None):
    """The per-frame store of dataset `ds` for the configured encoder (built or updated once).

    `on_episode`: `build_cache`'s hook, called for each episode a CLIP cache build finishes
    (other stores are built before use)."""
    kind = config.encoder.kind
    cameras = tuple(config.data.cameras)
    missing = [c for c in cameras if c not in ds.schema.cameras] if reads_images(kind) else []
    if missing:
        raise ConfigError(f"dataset {name!r} ({ds.path}) lacks cameras {missing}; it has {list(ds.schema.cameras)}")
    cache_dir = config.data.cache_dir
    if kind == ENV_STATE_ENCODER:
        check_env_state(ds, name)  # before any store is built
    if kind == "clip":
        from sarm_jax.data.embeddings import build_cache

        root = Path(cache_dir).expanduser() / f"embeddings_{name}" if cache_dir else None
        return EmbeddingStore(build_cache(ds, encoder, root=root, texts=tuple(extra_texts), on_episode=on_episode,
                                          progress=bool(config.train.progress)))
    base = Path(cache_dir).expanduser() if cache_dir else Path(ds.path)
    conv = kind == "conv"
    store = FrameStore.build(ds, base / f"frame_store_{name}", keyed=True, cameras=cameras if conv else (),
                             image_size=config.encoder.image_size if conv else None)
    return EnvStateStore.open(ds, store, name) if kind == ENV_STATE_ENCODER else store


@dataclasses.dataclass
class RewardData:
    protocols: dict[str, tuple[str, ...]]  # the model's heads, in PROTOCOL_ORDER
    proportions: dict[str, np.ndarray]
    train: list[EpisodeLabels]  # episode ids are "<dataset>/<episode>"
    holdout: list[EpisodeLabels]
    stores: dict[str, FrameStore]  # per dataset name
    cameras: tuple[str, ...]
    summaries: dict[str, str]
    label_protocols: dict[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)  # ground truth
    label_proportions: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    encoder: object = None
    device: DeviceTables | None = None  # the stores held on the accelerator (`hold_on_device`)
    # Evaluation stores added by `add_eval_dataset`: name -> (resolved dataset path, episode ids).
    eval_sources: dict[str, tuple[str, tuple[str, ...]]] = dataclasses.field(default_factory=dict)

    @property
    def protocol_names(self) -> tuple[str, ...]:
        return tuple(self.protocols)

    def store_of(self, episode_id: str) -> tuple[FrameStore, str]:
        dataset, _, local = episode_id.partition("/")
        return self.stores[dataset], local


def time_labels(ep: EpisodeLabels) -> EpisodeLabels:
    """ReWiND's frame-index labels: progress t / (T - 1), one stage."""
    t = ep.num_frames
    y = (np.arange(t) / max(1, t - 1)).astype(np.float32)
    return dataclasses.replace(ep, stage=np.zeros(t, np.int32), tau=y, progress=y)


def single_stage_labels(episode_id: str, task: str, num_frames: int) -> EpisodeLabels:
    """The targets of `data.single_stage`, as LeRobot's SARM computes them for its
    annotation_mode "single_stage": stage 0 ("task") on every frame, tau = progress = t / (T - 1)
    (0 for a one-frame episode), under the sparse protocol.  Read from no annotation."""
    ep = EpisodeLabels(episode_id, task, "sparse", np.zeros(num_frames, np.int32), np.zeros(num_frames, np.float32),
                       np.zeros(num_frames, np.float32))
    return time_labels(ep)


def label_annotated(records, protocols, proportions) -> list[EpisodeLabels]:
    """Ground-truth labels of evaluation episodes (metadata records): one per annotation under
    a protocol of `proportions` that passes the trajectory check, from the training priors."""
    out = []
    for rec in records:
        for p, subs in rec["annotations"].items():
            if p not in proportions:
                continue
            v = ann.check_trajectory(subs, protocols[p], rec["num_frames"], rec.get("mistakes") or (),
                                     trajectory=rec["episode_id"])
            if v.kept:
                out.append(EpisodeLabels.from_annotation(
                    rec["episode_id"], rec["task"], p, subs, rec["num_frames"], protocols[p], proportions[p]))
    return out


def load_reward_data(config) -> RewardData:
    """Labels, priors and stores for `config.data.datasets`.

    `data.train_on` names the datasets trained on (default: all); `eval.holdout_from` the ones
    whose hold-out split is evaluated (default: the trained ones), e.g. a dense-only model
    cross-validated on the sparse hold-out.  Priors of every protocol come from the training
    splits of all datasets annotated with it, so ground truth is the same for every model.
    With `data.single_stage` no annotation is needed (`_single_stage_data`).
    """
    entries = config.data.datasets
    names = list(entries.keys())
    train_on = list(config.data.train_on or names)
    holdout_from = list(config.eval.holdout_from or train_on)
    for field, chosen in (("data.train_on", train_on), ("eval.holdout_from", holdout_from)):
        unknown = [n for n in chosen if n not in names]
        if unknown:
            raise ConfigError(f"{field} names datasets {unknown} that data.datasets lacks; it has {names}")
    cameras = tuple(config.data.cameras) if reads_images(config.encoder.kind) else ()
    single_stage = bool(config.data.single_stage)
    train_records, holdout_records, stores, summaries, datasets = {}, [], {}, {}, {}
    declared = {k: tuple(v) for k, v in config.protocols.items()}
    for name in names:
        entry = entries[name]
        if "/" in name:
            raise ConfigError(f"dataset name {name!r} must not contain '/'")
        ds = EpisodeDataset.open(Path(entry.path).expanduser(), quiet=True)
        summaries[name] = format_summary(ds.summary)
        wanted = entry.protocol
        for p, pnames in ds.protocols.items():
            if wanted and p != wanted:
                continue
            if p in declared and tuple(declared[p]) != tuple(pnames):
                raise ConfigError(
                    f"dataset {name!r} ({entry.path}) annotates protocol {p!r} as {list(pnames)}, "
                    f"but the config declares {list(declared[p])}"
                )
            declared.setdefault(p, tuple(pnames))
        if wanted and wanted not in ds.protocols and not single_stage:
            raise ConfigError(f"dataset {name!r} ({entry.path}) has no {wanted!r} annotations; it has {sorted(ds.protocols)}")
        for split in ("train", "holdout"):
            for i in ds.split(split):
                meta = dict(ds.metadata(int(i)))
                meta["episode_id"] = f"{name}/{meta['episode_id']}"
                meta["annotations"] = {p: s for p, s in meta["annotations"].items() if not wanted or p == wanted}
                if split == "train":
                    train_records.setdefault(name, []).append(meta)
                elif name in holdout_from:
                    holdout_records.append(meta)
        datasets[name] = ds
    unknown = [p for p in declared if p not in PROTOCOL_ORDER]
    if unknown:
        raise ConfigError(f"protocols {unknown} are not supported; expected names from {PROTOCOL_ORDER}")
    all_train = [r for n in names for r in train_records.get(n, [])]
    all_protocols = {p: declared[p] for p in PROTOCOL_ORDER if p in declared and any(p in r["annotations"] for r in all_train)}
    if single_stage:
        protocols, proportions, train, holdout, all_protocols, all_proportions, summaries["labels"] = \
            _single_stage_data(train_records, holdout_records, train_on, all_train, all_protocols)
    else:
        if not all_protocols:
            raise ConfigError("no training episode carries an annotation under the configured protocols; "
                              "--config.data.single_stage=True trains without annotations")
        priors_set = build_labels(all_train, all_protocols)
        used = {p for n in train_on for r in train_records.get(n, []) for p in r["annotations"]}
        protocols = {p: v for p, v in all_protocols.items() if p in used and p in priors_set.proportions}
        if not protocols:
            raise ConfigError(f"the datasets trained on ({train_on}) have no usable annotation")
        train = [e for e in priors_set.episodes if e.episode_id.partition("/")[0] in train_on and e.protocol in protocols]
        holdout = label_annotated(holdout_records, all_protocols, priors_set.proportions)
        if config.model.kind == "rewind":
            train = [time_labels(e) for e in train]  # evaluation keeps the annotation-based truth
        summaries["labels"] = priors_set.report()
        proportions = {p: priors_set.proportions[p] for p in protocols}
        all_proportions = dict(priors_set.proportions)
    encoder = load_frozen_encoder(config) if config.encoder.kind == "clip" else None
    all_tasks = sorted({r["task"] for r in all_train + holdout_records})
    for name, ds in datasets.items():
        if name in train_on or name in holdout_from:
            stores[name] = open_store(config, ds, name, encoder, all_tasks)
    return RewardData(protocols, proportions, train, holdout, stores, cameras, summaries, all_protocols,
                      all_proportions, encoder)


def _single_stage_data(train_records, holdout_records, train_on, all_train, annotated):
    """`load_reward_data`'s labels under `data.single_stage`: every training episode of the
    datasets trained on gets `single_stage_labels`, whatever it annotates.  The hold-out truth is
    the annotations' where the training splits give priors for them (so Demo MSE is comparable
    with annotated runs, as for ReWiND), else the single-stage targets; the periodic hold-out
    loss reads the single-stage targets (`hold_out_targets`)."""
    train = [single_stage_labels(r["episode_id"], r["task"], int(r["num_frames"]))
             for n in train_on for r in train_records.get(n, [])]
    if not train:
        raise ConfigError(f"the datasets trained on ({train_on}) have no episode in their training split")
    priors = None
    if annotated:
        try:
            priors = build_labels(all_train, annotated)
        except ann.AnnotationError:  # no usable annotation: the hold-out is scored on t / (T - 1)
            priors = None
    holdout = label_annotated(holdout_records, annotated, priors.proportions) if priors is not None else []
    labelled = {e.episode_id for e in holdout}
    holdout += [single_stage_labels(r["episode_id"], r["task"], int(r["num_frames"]))
                for r in holdout_records if r["episode_id"] not in labelled]
    by_annotation = f" by their annotations ({', '.join(priors.proportions)})" if priors is not None else ""
    report = (f"[single stage] annotations not read: {len(train)} training episodes, each one stage 'task' with "
              f"progress t / (T - 1); hold-out truth: {len(labelled)} episodes{by_annotation}, "
              f"{len(holdout_records) - len(labelled)} by t / (T - 1)")
    proportions = {"sparse": np.ones(1, np.float32)}
    truth_protocols = {p: annotated[p] for p in priors.proportions} if priors else dict(SINGLE_STAGE)
    truth_proportions = dict(priors.proportions) if priors else dict(proportions)
    return dict(SINGLE_STAGE), proportions, train, holdout, truth_protocols, truth_proportions, report


def hold_out_targets(config, data: RewardData) -> list[EpisodeLabels]:
    """The hold-out episodes whose targets the periodic evaluation loss compares with: those of
    the trained protocols, or under `data.single_stage` every hold-out episode once with the
    single-stage targets it trains on (its annotation truth has other stages)."""
    if not config.data.single_stage:
        return [e for e in data.holdout if e.protocol in data.protocols]
    seen, out = set(), []
    for e in data.holdout:
        if e.episode_id not in seen:
            seen.add(e.episode_id)
            out.append(single_stage_labels(e.episode_id, e.task, e.num_frames))
    return out


def add_eval_dataset(config, data: RewardData, name: str, path) -> list[dict]:
    """Opens a dataset evaluated in full (rollouts, perturbed copies), adds its store to `data`,
    and returns its episodes' metadata (ids prefixed with `name/`)."""
    resolved = Path(path).expanduser().resolve()
    ds = EpisodeDataset.open(resolved, quiet=True)
    metas = []
    for i in range(len(ds)):
        m = dict(ds.metadata(i))
        m["episode_id"] = f"{name}/{m['episode_id']}"
        metas.append(m)
    # The seeds of a pack evaluate the same sets in turn: a store already open for the same
    # dataset (a rebuilt dataset resolves to a new version directory) is kept, and so is its
    # copy on the device.
    source = (str(resolved), tuple(m["episode_id"] for m in metas))
    if name in data.stores and data.eval_sources.get(name) == source:
        return metas
    data.stores[name] = open_store(config, ds, name, data.encoder,
                                   sorted({m["task"] for m in metas}))
    data.eval_sources[name] = source
    if data.device is not None:  # a store of this name held before may hold other episodes
        data.device.drop(name)
        hold_on_device(config, data, [name])
    return metas


def hold_on_device(config, data: RewardData, names=None, sharding=None) -> bool:
    """Copies the stores `names` (default: all of `data.stores`) to the accelerator when they fit
    `data.device_memory_fraction` of its free memory (0: never); returns whether they are held.

    A run of several processes keeps gathering on each host (see `reward.device_data`)."""
    import jax

    fraction = float(config.data.device_memory_fraction)
    if fraction <= 0 or jax.process_count() > 1:
        return False
    names = list(data.stores) if names is None else list(names)
    if data.device is None:
        data.device = DeviceTables(data.cameras if reads_images(config.encoder.kind) else (), fraction, sharding)
    held = data.device.add({n: data.stores[n] for n in names})
    if held:
        print(f"holding the frames of {', '.join(names)} on {jax.devices()[0].device_kind} "
              f"({data.device.nbytes / 1e9:.2f} GB in all)")
    return held


class WindowInputs:
    """Turns sampler output (episode indices into `episodes`, slot frame indices) into model inputs.

    When every store of `episodes` is held on the accelerator (`data.device`), batches are
    gathered there (`gather`, a pure function of the tables and the batch's indices, also run
    inside a jitted step) and come back as device arrays; otherwise they are gathered from the
    stores on the host as numpy arrays.  The two give the same values."""

    def __init__(self, data: RewardData, episodes: Sequence[EpisodeLabels], texts: Sequence[str],
                 encoder: str, batch_texts: Sequence[str] | None = None):
        """`texts` is the model's text table; `batch_texts` the table the batches' text ids index
        (a sampler's `texts`; defaults to the model's)."""
        self.data = data
        self.episodes = list(episodes)
        self.encoder = encoder
        self.texts = tuple(texts)
        # Each episode's own task in the model's table (-1: not in it), for un-augmented windows.
        self.task_ids = np.array([self.texts.index(e.task) if e.task in self.texts else -1 for e in self.episodes],
                                 np.int32)
        batch_texts = self.texts if batch_texts is None else tuple(batch_texts)
        unseen = [t for t in batch_texts if t not in self.texts]
        if unseen and encoder != "clip":
            raise ConfigError(
                f"tasks {unseen[:3]} do not occur in the training data; a model with a learned text table "
                "cannot embed them (use a frozen text encoder)"
            )
        self._text_map = np.array([self.texts.index(t) for t in batch_texts], np.int32)
        # A frozen text encoder: every store holds the embeddings of every text of the model.
        self._text_table = None
        if encoder == "clip":
            self._text_table = next(iter(data.stores.values())).text_table(self.texts)
        datasets = [ep.episode_id.partition("/")[0] for ep in self.episodes]
        names = [n for n in data.stores if n in set(datasets)]
        self._store_idx = np.zeros(len(episodes), np.int64)
        self._offset = np.zeros(len(episodes), np.int64)
        for i, ep in enumerate(episodes):
            store, local = data.store_of(ep.episode_id)
            self._store_idx[i] = names.index(datasets[i])
            self._offset[i] = store.flat_index([local], np.zeros((1, 1), np.int64))[0, 0]
        self._names = names
        self._stores = [data.stores[n] for n in names]
        self.on_device = data.device is not None and data.device.holds(names)
        if self.on_device:
            import jax

            self._gather = jax.jit(self.gather)

    @property
    def tables(self):
        """The device tables `gather` reads (only with `on_device`)."""
        return {n: self.data.device.arrays[n] for n in self._names}

    def gather(self, tables, batch: Mapping) -> dict:
        """Model inputs of `batch` (any leading shape [..., W]) from device `tables`: jit-able."""
        import jax.numpy as jnp

        ep = jnp.asarray(batch["episode"])
        rows = jnp.asarray(self._offset, jnp.int32)[ep][..., None] + batch["indices"]
        out = gather_rows(tables, self._names, jnp.asarray(self._store_idx, jnp.int32)[ep][..., None], rows)
        out["state"] = out["state"].astype(jnp.float32)
        out.update(mask=batch["mask"], text_id=jnp.asarray(self._text_map)[batch["text_id"]], protocol=batch["protocol"])
        if self._text_table is not None:
            out["text"] = jnp.asarray(self._text_table)[out["text_id"]]
        for key in ("stage", "tau", "progress"):
            if key in batch:
                out[key] = batch[key]
        return out

    def __call__(self, batch: Mapping[str, np.ndarray], protocol: np.ndarray | None = None) -> dict:
        if protocol is not None:
            batch = {**batch, "protocol": protocol}
        if self.on_device:
            return self._gather(self.tables, dict(batch))
        ep = batch["episode"]
        rows = self._offset[ep][:, None] + batch["indices"]
        b, w = rows.shape
        per_frame = {}  # "state", and "frames" or "env_state" where the encoder reads them
        for s, store in enumerate(self._stores):
            sel = self._store_idx[ep] == s
            if not sel.any():
                continue
            got = store.gather(rows[sel], self.data.cameras if reads_images(self.encoder) else ())
            for key, value in got.items():
                if key not in per_frame:
                    per_frame[key] = np.zeros((b, w) + value.shape[2:], np.float32 if key == "state" else value.dtype)
                per_frame[key][sel] = value
        out = {
            "state": per_frame.pop("state"),
            "mask": batch["mask"],
            "text_id": self._text_map[batch["text_id"]],
            "protocol": batch["protocol"],
        }
        out.update(per_frame)
        if self._text_table is not None:
            out["text"] = self._text_table[out["text_id"]]
        for key in ("stage", "tau", "progress"):
            if key in batch:
                out[key] = batch[key]
        return out
