"""Demo MSE (paper, Q1): single-step MSE of predicted against ground-truth progress over every
frame of the held-out demonstrations, and its evaluators (curves and a JSON report).

`evaluate_holdout` scores the training sets' hold-out split.  `evaluate_paced` scores a set of
demonstrations whose pace varies (`eval.paced`: on the simulated tasks, a hesitant operator's
long pauses), never trained on: there elapsed time is a poor guide to progress, so the
label-free t/(T-1) curve, hard to beat on regularly paced demonstrations, is no longer a
strong baseline.

Reported per frame (every frame counts once, the paper's figure) and per episode (the mean of
the episodes' MSEs), each with a 95% percentile-bootstrap interval over episodes (frames of one
episode are not independent), beside two label-free baselines on the same episodes: the
linear curve t / (T - 1) and the constant 0.5.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from sarm_jax import plotting, stats
from sarm_jax.reward.evaluators.context import EvalContext, vb_copy
from sarm_jax.reward.evaluators.rollouts import EvaluationError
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


def linear_curve(num_frames: int) -> np.ndarray:
    """The label-free baseline t / (T - 1) (0 for a one-frame episode)."""
    return np.linspace(0.0, 1.0, int(num_frames)) if num_frames > 1 else np.zeros(1)


def per_episode_mse(predicted: Sequence[np.ndarray], truth: Sequence[np.ndarray]) -> np.ndarray:
    demo_mse(predicted, truth)  # checks counts and shapes
    return np.array([float(np.mean((np.asarray(p, np.float64) - np.asarray(t, np.float64)) ** 2))
                     for p, t in zip(predicted, truth)])


def demo_mse_report(predicted: Sequence[np.ndarray], truth: Sequence[np.ndarray], n_resamples: int = 2000,
                    seed: int = 0) -> dict[str, float]:
    """Demo MSE per frame and per episode with 95% bootstrap intervals (episodes resampled, the
    same resamples for every curve, so the three are compared on equal draws), for the model
    (`demo_mse*`), the t/(T-1) baseline (`linear_demo_mse*`) and the constant 0.5
    (`const_demo_mse*`)."""
    frames = np.array([np.asarray(t).size for t in truth], np.float64)
    out: dict[str, float] = {}
    for prefix, curves in (("", predicted), ("linear_", [linear_curve(n) for n in frames.astype(int)]),
                           ("const_", [np.full(int(n), 0.5) for n in frames])):
        per_ep = per_episode_mse(curves, truth)
        out[f"{prefix}demo_mse"] = float((per_ep * frames).sum() / frames.sum())
        out[f"{prefix}demo_mse_lo"], out[f"{prefix}demo_mse_hi"] = stats.bootstrap_mean_interval(
            per_ep, frames, n_resamples=n_resamples, seed=seed)
        out[f"{prefix}demo_mse_episode"] = float(per_ep.mean())
        out[f"{prefix}demo_mse_episode_lo"], out[f"{prefix}demo_mse_episode_hi"] = stats.bootstrap_mean_interval(
            per_ep, n_resamples=n_resamples, seed=seed)
    return out


def _report_line(label: str, out: dict, prefix: str, count: int) -> str:
    g = lambda k: out[prefix + k]  # noqa: E731
    return (f"{label}: {g('demo_mse'):.5f} [95% {g('demo_mse_lo'):.5f}, {g('demo_mse_hi'):.5f}] per frame, "
            f"{g('demo_mse_episode'):.5f} [{g('demo_mse_episode_lo'):.5f}, {g('demo_mse_episode_hi'):.5f}] per episode "
            f"over {count} episodes; t/(T-1): {g('linear_demo_mse'):.5f}, constant 0.5: {g('const_demo_mse'):.5f}")


def _perturbed(ctx: EvalContext, episodes: list) -> list:
    """The same episodes and labels on brightness-perturbed copies of their datasets (VB)."""
    by_dataset: dict[str, list[str]] = {}
    for e in episodes:
        d, _, local = e.episode_id.partition("/")
        by_dataset.setdefault(d, []).append(local)
    for d, ids in by_dataset.items():
        vb_copy(ctx.config, ctx.data, f"vb_{d}", d, ids, ctx.workdir)
    return [dataclasses.replace(e, episode_id="vb_" + e.episode_id) for e in episodes]


def _score(ctx: EvalContext, episodes: list) -> tuple[list[np.ndarray], dict, dict]:
    """(predicted curves, `demo_mse_report`, the JSON record) of labelled episodes through the
    `eval.mode` head."""
    config = ctx.config
    preds = curves(config, ctx.model, ctx.learner, ctx.data, episodes,
                   [head_for(ctx.model, ctx.mode, e.protocol) for e in episodes])
    truths = [e.progress for e in episodes]
    report = demo_mse_report(preds, truths, n_resamples=int(config.eval.bootstrap_resamples), seed=int(config.seed))
    record = {**report, "mode": ctx.mode, "episodes": [e.episode_id for e in episodes],
              "per_episode_mse": [float(np.mean((p - t) ** 2)) for p, t in zip(preds, truths)]}
    return preds, report, record


def evaluate_paced(ctx: EvalContext) -> dict:
    """Demo MSE over the demonstrations of `eval.paced` (nothing without a path), labelled with
    the training priors, through the `eval.mode` head, beside the t/(T-1) and constant
    baselines: metrics prefixed `paced_`, and paced_eval.json."""
    from sarm_jax.reward.data import add_eval_dataset, label_annotated

    config, data = ctx.config, ctx.data
    paced = config.eval.paced
    if not paced.path:
        return {}
    metas = add_eval_dataset(config, data, "paced", paced.path)
    labelled = label_annotated(metas, data.label_protocols, data.label_proportions)
    episodes = [e for e in labelled if e.protocol == ctx.mode] or labelled
    if not episodes:
        raise EvaluationError(f"eval.paced ({paced.path}): no episode is annotated under the model's protocols "
                              f"{sorted(data.label_proportions)} and passes the trajectory check")
    if ctx.vb:
        episodes = _perturbed(ctx, episodes)
    _, report, record = _score(ctx, episodes)
    out = {f"paced_{k}": v for k, v in report.items()}
    out["paced_episodes"] = float(len(episodes))
    atomic_write_json(ctx.workdir / "paced_eval.json", record)
    print(_report_line(f"paced demo MSE ({ctx.mode} mode)", out, "paced_", len(episodes)))
    return out


def evaluate_holdout(ctx: EvalContext) -> dict:
    """Demo MSE over the hold-out episodes through the `eval.mode` head; writes
    holdout_eval.json and the first `eval.num_plots` curves."""
    model, workdir, mode, vb = ctx.model, ctx.workdir, ctx.mode, ctx.vb
    out: dict = {}
    holdout = list(ctx.data.holdout)
    if vb and holdout:  # same episodes and labels, perturbed frames
        holdout = _perturbed(ctx, holdout)
    if holdout:
        preds, report, record = _score(ctx, holdout)
        out.update(report)
        out["holdout_episodes"] = float(len(holdout))
        for i, (e, y) in enumerate(zip(holdout, preds)):
            if i < ctx.num_plots:
                plotting.plot_progress(workdir / "holdout_progress" / f"{e.episode_id.replace('/', '__')}.png",
                                       {"ground truth": e.progress, model.kind: y},
                                       f"{e.episode_id} ({e.protocol}; {mode} mode{', VB' if vb else ''})")
        atomic_write_json(workdir / "holdout_eval.json", {**record, "brightness": ctx.config.eval.brightness})
        print(_report_line(f"hold-out demo MSE ({mode} mode{', VB' if vb else ''})", out, "", len(holdout)))
    return out
