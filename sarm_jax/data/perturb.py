"""Perturbed copies of datasets for robustness evaluation (the paper's "SARM (VB)").

`brightness_copy` writes the chosen episodes of a dataset into a new dataset whose every frame's
brightness is shifted by delta ~ U[-max_delta, max_delta] (on the [0, 1] intensity scale, clipped),
drawn per frame from (seed, episode id, frame), so the copy is reproducible.  Metadata,
annotations, joint state and actions are unchanged; every episode of the copy is in its
training split (the copy is evaluated in full).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Sequence

import numpy as np

from sarm_jax.data import rlds


def brightness_deltas(seed: int, episode_id: str, num_frames: int, max_delta: float) -> np.ndarray:
    digest = hashlib.sha256(f"{seed}:{episode_id}".encode()).digest()
    rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
    return rng.uniform(-max_delta, max_delta, num_frames).astype(np.float32)


def perturb_brightness(frames: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    x = frames.astype(np.float32) / 255.0 + deltas[:, None, None, None]
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def brightness_copy(ds: rlds.EpisodeDataset, out, *, max_delta: float = 0.3, seed: int = 0,
                    episodes: Sequence[int] | None = None, name: str | None = None) -> Path:
    out = Path(out)
    if rlds.is_complete(out):
        return out
    indices = range(len(ds)) if episodes is None else episodes
    with rlds.DatasetWriter(out, name=name or f"{ds.summary.get('name', 'dataset')}_vb", protocols=ds.protocols,
                            holdout_fraction=0.0, resume=True) as writer:
        for i in indices:
            ep = ds.episode(int(i))
            if ep.episode_id in writer:
                continue
            d = brightness_deltas(seed, ep.episode_id, ep.num_frames, max_delta)
            writer.add(dataclasses.replace(ep, images={c: perturb_brightness(f, d) for c, f in ep.images.items()}))
    return out
