"""Demo MSE (paper, Q1): single-step MSE of predicted against ground-truth progress over every
frame of the held-out demonstrations, and its evaluator (curves and a JSON report)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from sarm_jax import plotting
from sarm_jax.evaluators.base import EvalContext, vb_copy
from sarm_jax.evaluators.rollouts import EvaluationError
from sarm_jax.fileio import atomic_write_json
from sarm_jax.reward.predict import curves, head_for


def demo_mse(predicted: Sequence[np.ndarray], truth: Sequence[np.ndarray]) -> float:
    """Single-step MSE over all frames of all held-out episodes (each frame counts once)."""
    if len(predicted) != len(truth) or not truth:
        raise EvaluationError("need one predicted curve per ground-truth curve")
    err, n = 0.0, 0
    for i, (p, t) in enumerate(zip(predicted, truth)):
        p, t = np.asarray(p, np.float64), np.asarray(t, np.float64)
        if p.shape != t.shape:
            raise EvaluationError(f"episode {i}: predicted shape {p.shape} != ground truth {t.shape}")
        err += float(((p - t) ** 2).sum())
        n += t.size
    return err / n


def evaluate_holdout(ctx: EvalContext) -> dict:
    """Demo MSE over the hold-out episodes through the `eval.mode` head; writes
    holdout_eval.json and the first `eval.num_plots` curves."""
    config, model, data, learner, workdir = ctx.config, ctx.model, ctx.data, ctx.learner, ctx.workdir
    mode, vb = ctx.mode, ctx.vb
    out: dict = {}
    holdout = list(data.holdout)
    if vb and holdout:  # same episodes and labels, perturbed frames
        by_dataset: dict[str, list[str]] = {}
        for e in holdout:
            d, _, local = e.episode_id.partition("/")
            by_dataset.setdefault(d, []).append(local)
        for d, ids in by_dataset.items():
            vb_copy(config, data, f"vb_{d}", d, ids, workdir)
        holdout = [dataclasses.replace(e, episode_id="vb_" + e.episode_id) for e in holdout]
    if holdout:
        heads = [head_for(model, mode, e.protocol) for e in holdout]
        preds = curves(config, model, learner, data, holdout, heads)
        truths = [e.progress for e in holdout]
        out["demo_mse"] = demo_mse(preds, truths)
        out["holdout_episodes"] = float(len(holdout))
        for i, (e, y) in enumerate(zip(holdout, preds)):
            if i < ctx.num_plots:
                plotting.plot_progress(workdir / "holdout_progress" / f"{e.episode_id.replace('/', '__')}.png",
                                       {"ground truth": e.progress, model.kind: y},
                                       f"{e.episode_id} ({e.protocol}; {mode} mode{', VB' if vb else ''})")
        atomic_write_json(workdir / "holdout_eval.json", {
            "demo_mse": out["demo_mse"], "mode": mode, "brightness": config.eval.get("brightness", 0.0),
            "episodes": [e.episode_id for e in holdout],
            "per_episode_mse": [float(np.mean((p - t) ** 2)) for p, t in zip(preds, truths)],
        })
        print(f"hold-out demo MSE ({mode} mode{', VB' if vb else ''}): {out['demo_mse']:.5f} over {len(holdout)} episodes")
    return out
