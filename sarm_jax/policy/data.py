"""Training data of a low-dimensional policy: chunks of one RLDS dataset held in memory.

`PolicyDataset.open(path)` reads every episode of an `sarm_jax.data.rlds` dataset (or the
subset named by `episode_ids` / `subset`) once and keeps its policy observation
(`observations.low_dim_episode`: joint state + the `environment_state` extra) and actions as
concatenated float32 arrays; images are never kept.  With `labels` (a whole-dataset label file,
`<dataset>/progress/<name>.npz`, `sarm_jax.data.progress`) every frame's progress is
joined by episode id and the per-frame RA-BC delta over one executed chunk is precomputed.

A sample for frame t of an episode of T frames (`observations` module, Chi et al.'s timing):
observations of frames t-n_obs+1 .. t, frames before the start repeating frame 0; actions
a_{t-n_obs+1} .. a_{t-n_obs+H}, indices clamped to [0, T-1] (after the end the last action
repeats; before the start, which only the history part of the chunk can reach, the first);
`progress_delta` = phi[min(t + n_action_steps, T - 1)] - phi[t].  Frames are drawn uniformly
over all frames of the selected episodes, from a seed, so a batch is a pure function of
(dataset, selection, seed, batch size).

The duration-filtered subset (the paper's D_2min analogue, `configs/make_sim_dataset.py:rabc`)
is a selection of the all-data set's episodes, not a dataset of its own:
`subset="fastest_successful"` (or `"fastest_successful:<fraction>"`) keeps the fastest
`fraction` (default 10 %) of the successful episodes, `fastest_successful_ids`.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Sequence

import numpy as np

from sarm_jax.policy import observations, rabc

FASTEST_SUCCESSFUL = "fastest_successful"
DEFAULT_FILTER_FRACTION = 0.1


class PolicyDataError(ValueError):
    """Policy training data is missing or inconsistent; the message names the dataset/file and episode."""


def _successful(meta: dict, where: str) -> bool:
    value = meta["tags"].get("success")
    if value not in ("true", "false"):
        raise PolicyDataError(f"{where}, episode {meta['episode_id']!r}: tag 'success' is {value!r}, expected "
                              "'true' or 'false' (the generator tags every episode; other datasets need it too)")
    return value == "true"


def fastest_successful_ids(metas: Sequence[dict], fraction: float = DEFAULT_FILTER_FRACTION,
                           where: str = "dataset") -> list[str]:
    """Episode ids of the fastest `fraction` of the successful episodes (at least one).

    `metas` are index entries (`EpisodeDataset.metadata(i)`: episode_id, num_frames, tags with
    success "true"/"false").  Ties in length go to the smaller episode id, so the selection is
    a function of the index alone; the ids come back in the order of `metas`.
    """
    if not 0 < fraction <= 1:
        raise PolicyDataError(f"{where}: subset fraction must lie in (0, 1], got {fraction!r}")
    ok = [m for m in metas if _successful(m, where)]
    if not ok:
        raise PolicyDataError(f"{where}: no successful episode to select the fastest {fraction:.0%} from")
    k = max(1, int(np.floor(fraction * len(ok) + 0.5)))
    keep = {m["episode_id"] for m in sorted(ok, key=lambda m: (int(m["num_frames"]), m["episode_id"]))[:k]}
    return [m["episode_id"] for m in metas if m["episode_id"] in keep]


def _parse_subset(subset: str, where: str) -> float:
    name, _, frac = subset.partition(":")
    if name != FASTEST_SUCCESSFUL:
        raise PolicyDataError(f"{where}: unknown subset {subset!r}; expected {FASTEST_SUCCESSFUL!r} or "
                              f"'{FASTEST_SUCCESSFUL}:<fraction>'")
    try:
        return float(frac) if frac else DEFAULT_FILTER_FRACTION
    except ValueError:
        raise PolicyDataError(f"{where}: subset {subset!r}: the fraction is not a number") from None


def _read_labels(path: pathlib.Path, key: str, dataset) -> dict[str, np.ndarray]:
    """episode id -> per-frame progress [T] from a label file of `dataset` (checked against its
    sidecar json by `data.progress.read_progress`)."""
    from sarm_jax.data.progress import read_progress

    if not path.is_file():
        raise PolicyDataError(f"{path}: label file is missing")
    z = read_progress(path, dataset)
    missing = [k for k in ("episode_ids", "offsets", key) if k not in z]
    if missing:
        raise PolicyDataError(f"{path}: label file lacks {missing} (has {sorted(z)})")
    ids = [str(x) for x in z["episode_ids"]]
    offsets = np.asarray(z["offsets"], np.int64)
    progress = np.asarray(z[key], np.float32)
    if offsets.shape != (len(ids) + 1,) or offsets[0] != 0 or offsets[-1] != len(progress) or (np.diff(offsets) < 0).any():
        raise PolicyDataError(f"{path}: offsets {offsets.shape} do not split {key} [{len(progress)}] into "
                              f"{len(ids)} episodes")
    return {e: progress[a:b] for e, a, b in zip(ids, offsets[:-1], offsets[1:])}


def _checked_labels(labels: pathlib.Path, label_key: str, ds, metas: Sequence[dict]) -> dict[str, np.ndarray]:
    """`_read_labels`, refusing a selected episode (index entry of `metas`) that has no label,
    another frame count or a NaN, naming it."""
    label_map = _read_labels(labels, label_key, ds)
    for m in metas:
        ep_where = f"{ds.path}, episode {m['episode_id']!r}"
        p = label_map.get(m["episode_id"])
        if p is None:
            raise PolicyDataError(f"{labels}: no progress label for {ep_where} (every training frame "
                                  "needs one; relabel the dataset)")
        if len(p) != m["num_frames"]:
            raise PolicyDataError(f"{labels}: {ep_where} has {len(p)} labelled frames, the episode has "
                                  f"{m['num_frames']}")
        if np.isnan(p).any():
            raise PolicyDataError(f"{labels}: {ep_where}: progress is NaN (unlabelled) at frame "
                                  f"{int(np.flatnonzero(np.isnan(p))[0])}")
    return label_map


@dataclasses.dataclass
class PolicyDataset:
    """Low-dimensional observations and actions of the selected episodes, concatenated.

    `obs` [N, D] and `action` [N, A] hold all frames back to back, episode e at rows
    offsets[e]:offsets[e+1]; `progress` and `deltas` [N] are set when labels were joined.
    """

    path: pathlib.Path
    episode_ids: list[str]
    dataset_index: np.ndarray  # [E] position of each episode in the RLDS dataset
    offsets: np.ndarray  # [E+1] int64
    obs: np.ndarray  # [N, D] float32
    action: np.ndarray  # [N, A] float32
    success: np.ndarray  # [E] bool (False where the episode has no success tag)
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    progress: np.ndarray | None = None  # [N] float32
    deltas: np.ndarray | None = None  # [N] float32
    labels_path: pathlib.Path | None = None
    tags: list[dict] = dataclasses.field(default_factory=list, repr=False)  # [E] episode tags

    @classmethod
    def open(cls, path, *, episode_ids: Sequence[str] | None = None, subset: str | None = None,
             labels=None, label_key: str = "progress_sparse", n_obs_steps: int = 2, horizon: int = 16,
             n_action_steps: int = 8, split: str | None = None) -> "PolicyDataset":
        """Reads the dataset at `path`.

        Args:
          episode_ids: keep only these episodes (in the dataset's order); an unknown id is an error.
          subset: a named selection instead, `"fastest_successful[:<fraction>]"`.
          labels: a label file (.npz) to join by episode id; `label_key` picks its array
            (`progress_sparse`, `progress_dense`, or `progress` for a ReWiND model).  Every
            selected episode must be labelled, with one value per frame and none NaN.
          split: "train" or "holdout" to keep that split only; default all episodes.
        """
        from sarm_jax.data.rlds import DatasetError, EpisodeDataset

        for name, v in (("n_obs_steps", n_obs_steps), ("horizon", horizon), ("n_action_steps", n_action_steps)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise PolicyDataError(f"{name} must be a positive int, got {v!r}")
        if n_obs_steps - 1 + n_action_steps > horizon:
            raise PolicyDataError(f"horizon {horizon} is shorter than n_obs_steps - 1 + n_action_steps "
                                  f"({n_obs_steps - 1 + n_action_steps}): the executed actions must lie in the chunk")
        if episode_ids is not None and subset is not None:
            raise PolicyDataError("pass episode_ids or subset, not both")
        try:
            ds = EpisodeDataset.open(pathlib.Path(path).expanduser(), quiet=True)
        except DatasetError as e:
            raise PolicyDataError(str(e)) from None
        where = str(ds.path)
        metas = [ds.metadata(i) for i in range(len(ds))]
        if split is not None:
            metas = [m for m in metas if m["split"] == split]
            if not metas:
                raise PolicyDataError(f"{where}: no episodes in split {split!r}")
        if subset is not None:
            episode_ids = fastest_successful_ids(metas, _parse_subset(subset, where), where)
        if episode_ids is not None:
            wanted = [str(e) for e in episode_ids]
            known = {m["episode_id"] for m in metas}
            unknown = [e for e in wanted if e not in known]
            if unknown:
                raise PolicyDataError(f"{where}: no episode {unknown[0]!r} (of {len(unknown)} unknown ids)"
                                      + (f" in split {split!r}" if split else ""))
            keep = set(wanted)
            metas = [m for m in metas if m["episode_id"] in keep]
        if not metas:
            raise PolicyDataError(f"{where}: no episodes selected")

        label_map = None
        if labels is not None:
            labels = pathlib.Path(labels).expanduser()
            # From the index alone, before any episode is read.
            label_map = _checked_labels(labels, label_key, ds, metas)

        obs, act = [], []
        for m in metas:
            ep = ds.episode(m["index"])
            try:
                obs.append(observations.low_dim_episode(ep.joint_state, ep.extras))
            except KeyError as e:
                raise PolicyDataError(f"{where}, episode {m['episode_id']!r}: {e.args[0]}") from None
            act.append(np.asarray(ep.action, np.float32))
        dims = {o.shape[1] for o in obs}
        if len(dims) > 1:
            raise PolicyDataError(f"{where}: episodes have observations of different sizes {sorted(dims)}")
        lengths = np.array([len(o) for o in obs], np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        out = cls(
            path=ds.path, episode_ids=[m["episode_id"] for m in metas],
            dataset_index=np.array([m["index"] for m in metas], np.int64), offsets=offsets,
            obs=np.concatenate(obs), action=np.concatenate(act),
            success=np.array([m["tags"].get("success") == "true" for m in metas]),
            n_obs_steps=int(n_obs_steps), horizon=int(horizon), n_action_steps=int(n_action_steps),
            labels_path=labels, tags=[m["tags"] for m in metas],
        )
        return out if label_map is None else out._joined(label_map, labels)

    def with_labels(self, labels, label_key: str = "progress_sparse") -> "PolicyDataset":
        """This selection with the label file `labels` joined (checked as `open` checks it),
        sharing its frames: runs that differ only in their labels read the episodes once."""
        from sarm_jax.data.rlds import DatasetError, EpisodeDataset

        try:
            ds = EpisodeDataset.open(self.path, quiet=True)
        except DatasetError as e:
            raise PolicyDataError(str(e)) from None
        labels = pathlib.Path(labels).expanduser()
        metas = [ds.metadata(int(i)) for i in self.dataset_index]
        return self._joined(_checked_labels(labels, label_key, ds, metas), labels)

    def _joined(self, label_map: dict[str, np.ndarray], labels: pathlib.Path) -> "PolicyDataset":
        progress = np.concatenate([label_map[e] for e in self.episode_ids])
        deltas = np.asarray(rabc.progress_deltas_ragged(progress, self.offsets, self.n_action_steps), np.float32)
        return dataclasses.replace(self, progress=progress, deltas=deltas, labels_path=labels)

    # ---- sizes ---------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self.episode_ids)

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Per-dimension min and max of observations and actions over the selected frames
        (`normalize.MinMaxNormalizer.from_stats`)."""
        return {"obs": {"min": self.obs.min(0), "max": self.obs.max(0)},
                "action": {"min": self.action.min(0), "max": self.action.max(0)}}

    def successful_lengths(self) -> np.ndarray:
        """Frame counts of the selected episodes tagged success=true (for `rabc.auto_kappa`)."""
        for eid, tags in zip(self.episode_ids, self.tags):
            _successful({"episode_id": eid, "tags": tags}, str(self.path))
        ok = self.lengths[self.success]
        if not len(ok):
            raise PolicyDataError(f"{self.path}: none of the {self.num_episodes} selected episodes is successful")
        return ok

    # ---- sampling ------------------------------------------------------------------------
    def indices(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        """Row indices into `obs`/`action` of the samples at global frames `frames` [B]:
        "obs" [B, n_obs], "action" [B, horizon], "episode" [B], "t" [B]."""
        g = np.asarray(frames, np.int64)
        if g.ndim != 1 or (g < 0).any() or (g >= self.num_frames).any():
            raise PolicyDataError(f"{self.path}: frames must be a vector in [0, {self.num_frames})")
        e = np.searchsorted(self.offsets, g, side="right") - 1
        start, end = self.offsets[e], self.offsets[e + 1]
        t = g - start
        first = t - self.n_obs_steps + 1
        o = first[:, None] + np.arange(self.n_obs_steps)[None]
        a = first[:, None] + np.arange(self.horizon)[None]
        last = (end - start - 1)[:, None]
        return {"obs": start[:, None] + np.maximum(o, 0), "action": start[:, None] + np.clip(a, 0, last),
                "episode": e, "t": t}

    def batch_at(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        """The samples at global frames `frames` [B] (what `sample` returns for its draw)."""
        ix = self.indices(frames)
        out = {"obs": self.obs[ix["obs"]], "action": self.action[ix["action"]],
               "episode": ix["episode"].astype(np.int32), "t": ix["t"].astype(np.int32)}
        if self.deltas is not None:
            out["progress_delta"] = self.deltas[np.asarray(frames, np.int64)]
        return out

    def sample(self, rng, batch_size: int) -> dict[str, np.ndarray]:
        """A batch of `batch_size` chunks at frames drawn uniformly (with replacement) over all
        selected frames.  `rng`: an int seed, a numpy Generator or a JAX key; the same seed
        gives the same batch.

        Returns {"obs": float32 [B, n_obs, D], "action": float32 [B, horizon, A],
        "episode": int32 [B] (position in `episode_ids`), "t": int32 [B] (frame in the
        episode)} and "progress_delta": float32 [B] when labels were joined.
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise PolicyDataError(f"batch_size must be a positive int, got {batch_size!r}")
        frames = _generator(rng).integers(0, self.num_frames, size=int(batch_size))
        return self.batch_at(frames)

    def global_deltas(self) -> np.ndarray:
        """Every selected frame's progress delta (RA-BC's "global" statistics mode)."""
        if self.deltas is None:
            raise PolicyDataError(f"{self.path}: no progress labels were joined (pass labels=)")
        return self.deltas


def _generator(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    import jax

    key = rng if jax.dtypes.issubdtype(getattr(rng, "dtype", None), jax.dtypes.prng_key) else jax.random.wrap_key_data(rng)
    return np.random.default_rng(np.asarray(jax.random.key_data(key)).astype(np.uint32).tolist())
