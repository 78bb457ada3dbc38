"""Progress predictions of a trained reward model: every frame of an episode, or any frames.

Each frame's window is the episode start + N frames at the model's gap ending at that frame, with
no rewind slots (empty slots are masked and change nothing, so they are left out) and the
episode's own task text; the prediction at the current-frame slot is kept.
"""

from __future__ import annotations

import collections
import dataclasses

import jax
import numpy as np

from sarm_jax.configlib import ConfigError
from sarm_jax.data.sampling import full_window
from sarm_jax.reward.data import WindowInputs
from sarm_jax.reward.model import RewardModel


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


def head_for(model: RewardModel, mode: str, protocol: str | None) -> int:
    """The head an evaluated episode goes through: the `mode` head when the model has it, the
    episode's own protocol's for mode "own", else the model's first (a single-scheme model)."""
    if mode in model.protocols:
        return model.protocols.index(mode)
    if mode == "own" and protocol in model.protocols:
        return model.protocols.index(protocol)
    return 0


# One jitted prediction for every evaluator, episode set and seed: it compiles once per learner
# structure and batch shape (the seeds of a pack share both) instead of once per call.
_predict_progress = jax.jit(lambda learner, x: learner.predict(x)["progress"])


def curves(config, model, learner, data, episodes, heads) -> list[np.ndarray]:
    """Progress curves of whole episodes (of `data`'s stores), episode i through head heads[i].

    The frames of all episodes go through `predict_frames` as one stream of full batches, so
    short episodes share batches instead of each padding its own."""
    inputs_fn = WindowInputs(data, episodes, model.texts_for(e.task for e in episodes), config.encoder.kind)
    lengths = np.array([int(e.num_frames) for e in episodes], np.int64)
    if lengths.size == 0:
        return []
    episode = np.repeat(np.arange(lengths.size), lengths)
    frames = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    protocol = np.repeat(np.asarray(heads, np.int64), lengths)
    y = predict_frames(model, learner, inputs_fn, episode, frames, protocol, _predict_progress,
                       int(config.eval.batch_size))
    return np.split(y, np.cumsum(lengths)[:-1])
