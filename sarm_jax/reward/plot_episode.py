"""One episode as a trained reward model sees it: each stage's probability and the predicted
progress over the episode's frames, beside its label (what LeRobot's SARM visualisation in
`compute_rabc_weights --visualize-only` shows).

Command:
  python -m sarm_jax.reward.plot_episode --checkpoint=workdirs/synthetic_sarm \
      --dataset=workdirs/synthetic_sarm/data/sparse --episode=sparse_0003 [--head=dense] [--output=x.png]

`--episode` is an episode id of the dataset or its index; `--head` a protocol head of the model
(default: its first, sparse).  Every frame is predicted from its window as labelling predicts it
(`reward.predict.predict_frames`: the episode start and N frames at the model's gap, no rewind,
the episode's own task).  The label is the target the model would train on for this episode:
the episode's annotation under the head's protocol, with the model's priors (Eq. 2); t / (T - 1)
for a single-stage or ReWiND model; none when the episode has no valid annotation for the head.
Writes the PNG (default ./<episode>_<head>.png; the top panel progress, the lower the stage
probabilities stacked, with the label's stage changes marked) and the plotted arrays beside it
(.npz: frame, progress, stage_probs [T, K], stage_names, and label_progress, label_stage when
there is a label).  Bad input (checkpoint, dataset, episode, head) ends with one `error:` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import sys
import types
from pathlib import Path

import numpy as np

from sarm_jax.configlib import ConfigError
from sarm_jax.fileio import atomic_write_bytes


@dataclasses.dataclass
class EpisodePlot:
    png: Path
    arrays: dict  # what the figure shows (the .npz's contents)


def find_episode(ds, episode: str) -> int:
    """The index in `ds` of the episode with id `episode`, or of index `episode` (digits) when no
    id is that; raises ConfigError in one line naming the dataset and some of its ids."""
    ids = list(ds.episode_ids)
    if episode in ids:
        return ids.index(episode)
    if episode.strip().isdigit() and int(episode) < len(ids):
        return int(episode)
    shown = ", ".join(ids[:3]) + (", ..." if len(ids) > 3 else "")
    raise ConfigError(f"episode {episode!r} is not in {ds.path}: it has {len(ids)} episodes, ids {shown} "
                      f"(or an index 0-{len(ids) - 1})")


def episode_label(model, meta: dict, head: str):
    """(progress, stage) the model would be trained towards on this episode through `head`, or None:
    t / (T - 1) in one stage for a single-stage or ReWiND model, else the episode's annotation
    under `head` with the model's priors when it passes validation."""
    from sarm_jax.data import annotations as ann
    from sarm_jax.data.labels import EpisodeLabels
    from sarm_jax.reward.data import single_stage_labels

    if model.config.data.single_stage or model.kind == "rewind":  # trained on t / (T - 1)
        e = single_stage_labels(meta["episode_id"], meta["task"], int(meta["num_frames"]))
        return e.progress, e.stage
    subs = meta["annotations"].get(head)
    if subs is None:
        return None
    names = model.protocol_names[head]
    verdict = ann.check_trajectory(subs, names, meta["num_frames"], meta.get("mistakes") or (),
                                   trajectory=meta["episode_id"])
    if not verdict.kept:
        return None
    e = EpisodeLabels.from_annotation(meta["episode_id"], meta["task"], head, subs, meta["num_frames"], names,
                                      model.proportions[head])
    return e.progress, e.stage


def _progress_and_stages(learner, inputs):
    """[1 + K, B, W]: progress, then each stage's probability (only progress for ReWiND)."""
    import jax.numpy as jnp

    out = learner.predict(inputs)
    if "stage_probs" not in out:
        return out["progress"][None]
    return jnp.concatenate([out["progress"][None], jnp.moveaxis(out["stage_probs"], -1, 0)], axis=0)


def plot_episode(checkpoint, dataset, episode: str, head: str = "", output=None, batch_size: int = 256) -> EpisodePlot:
    """Predicts every frame of one episode of `dataset` with the model of `checkpoint` through
    `head` and writes the figure and its arrays; returns them.  Inputs are checked (checkpoint,
    dataset fit, episode, head) before the dataset's frame store is built."""
    import jax

    from sarm_jax import plotting
    from sarm_jax.data.rlds import EpisodeDataset
    from sarm_jax.reward.compat import check_dataset
    from sarm_jax.reward.data import check_env_state, load_frozen_encoder, open_store
    from sarm_jax.reward.labelling import _label_inputs, _store_name
    from sarm_jax.reward.model import RewardModel, checkpoint_directory
    from sarm_jax.reward.predict import predict_frames
    from sarm_jax.reward.sarm import ENV_STATE_ENCODER, env_state_dim

    checkpoint_directory(checkpoint)  # one line for a path that holds no checkpoint
    path = Path(dataset).expanduser()
    if not path.is_dir():
        raise ConfigError(f"dataset {dataset}: no such directory; expected a dataset directory of this project")
    ds = EpisodeDataset.open(path, quiet=True)
    index = find_episode(ds, str(episode))
    model, learner = RewardModel.from_checkpoint(Path(checkpoint).expanduser())
    head = head or model.protocols[0]
    if head not in model.protocols:
        raise ConfigError(f"head {head!r}: the model's heads are {list(model.protocols)}")
    check_dataset(model, learner, ds)
    cfg = model.config
    if cfg.encoder.kind == ENV_STATE_ENCODER:
        check_env_state(ds, _store_name(cfg, Path(ds.path)), env_state_dim(learner.param_tree()))
    meta = ds.metadata(index)
    texts = model.texts_for([meta["task"]])
    encoder = load_frozen_encoder(cfg) if cfg.encoder.kind == "clip" else None
    store = open_store(cfg, ds, _store_name(cfg, Path(ds.path)), encoder, sorted(texts))
    eps = [types.SimpleNamespace(episode_id=f"label/{meta['episode_id']}", task=meta["task"])]
    inputs_fn = _label_inputs(model, store, eps, texts)
    n = int(meta["num_frames"])
    h = model.protocols.index(head)
    out = predict_frames(model, learner, inputs_fn, np.zeros(n), np.arange(n), np.full(n, h),
                         jax.jit(_progress_and_stages), batch_size)
    names = model.protocol_names[head] if model.kind == "sarm" else ()
    arrays = {"frame": np.arange(n), "progress": out[0], "stage_names": np.array(names, dtype=str),
              "stage_probs": out[1 : 1 + len(names)].T.copy() if names else np.zeros((n, 0), np.float32)}
    label = episode_label(model, meta, head)
    if label is not None:
        arrays["label_progress"], arrays["label_stage"] = label
    png = Path(output).expanduser() if output else Path(f"{meta['episode_id']}_{head}.png")
    kind = f"{model.kind}, single stage" if cfg.data.single_stage else model.kind
    title = f"{Path(ds.path).name}/{meta['episode_id']}: \"{meta['task']}\" ({kind}, {head} head)"
    plotting.plot_stage_probabilities(png, arrays["progress"], arrays["stage_probs"], list(names), title,
                                      label=arrays.get("label_progress"), label_stage=arrays.get("label_stage"),
                                      fps=float(meta["fps"]))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(png.with_suffix(".npz"), buf.getvalue())
    return EpisodePlot(png, arrays)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sarm_jax.reward.plot_episode", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="a reward-model training workdir (or its checkpoints/)")
    p.add_argument("--dataset", required=True, help="a dataset directory of this project")
    p.add_argument("--episode", required=True, help="an episode id of the dataset, or its index")
    p.add_argument("--head", default="", help="the protocol head (default: the model's first)")
    p.add_argument("--output", default="", help="the PNG (default ./<episode>_<head>.png); the arrays go beside it")
    p.add_argument("--batch_size", type=int, default=256)
    args = p.parse_args(argv)
    from sarm_jax.launcher import is_user_error

    try:
        result = plot_episode(args.checkpoint, args.dataset, args.episode, args.head, args.output or None,
                              args.batch_size)
    except Exception as e:
        if not is_user_error(e):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"episode plot -> {result.png} (arrays: {result.png.with_suffix('.npz')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
