"""The paper's rollout classification (Section "Q1: Reward Model Evaluation"), and its evaluator.

* Rollout classification of predicted progress curves:
    SE  if P_final > 0.8 and the mean over the last third of the rollout > 0.6;
    PSE if the mean progress over the whole rollout >= xi;
    FE  otherwise,
  where xi is the median of the mean progress over the rollouts *not* classified SE, so the
  non-successful rollouts split evenly between PSE and FE (a rollout exactly at xi is PSE).
* rho = (#correct - #wrong) / N over all rollouts, and per-class success counts.
* Uncertainty: a stratified bootstrap interval for rho (rollouts resampled within their true
  class, xi recomputed on every resample, `rho_interval`), and McNemar's exact test on the
  per-rollout correctness of two models classified on the same rollouts (`paired_comparison`).
"""

from __future__ import annotations

import types
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from sarm_jax import plotting, stats
from sarm_jax.configlib import ConfigError
from sarm_jax.fileio import atomic_write_json

if TYPE_CHECKING:
    from sarm_jax.reward.evaluators.context import EvalContext

CLASSES = ("SE", "PSE", "FE")


class EvaluationError(ValueError):
    pass


def _curve(c, i) -> np.ndarray:
    c = np.asarray(c, np.float64).reshape(-1)
    if c.size == 0:
        raise EvaluationError(f"rollout {i} has an empty progress curve")
    if not np.isfinite(c).all():
        raise EvaluationError(f"rollout {i} has non-finite progress values")
    return c


def last_third_mean(curve: np.ndarray) -> float:
    t = curve.shape[0]
    return float(curve[(2 * t) // 3 :].mean())


def rollout_summaries(curves: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    """Per curve: whether it passes the SE test (which does not depend on the other rollouts),
    and its mean progress (which the PSE/FE threshold xi is taken over)."""
    curves = [_curve(c, i) for i, c in enumerate(curves)]
    is_se = np.array([c[-1] > 0.8 and last_third_mean(c) > 0.6 for c in curves], bool)
    return is_se, np.array([float(c.mean()) for c in curves], np.float64)


def labels_from_summaries(is_se: np.ndarray, mean_progress: np.ndarray) -> list[str]:
    """The paper's labels from `rollout_summaries`, xi the median over the set's non-SE rollouts."""
    is_se, mean_progress = np.asarray(is_se, bool), np.asarray(mean_progress, np.float64)
    labels = np.where(is_se, "SE", "FE").astype(object)
    if (~is_se).any():
        xi = float(np.median(mean_progress[~is_se]))
        labels[~is_se & (mean_progress >= xi)] = "PSE"
    return [str(x) for x in labels]


def classify_rollouts(curves: Sequence[Sequence[float]]) -> list[str]:
    """Labels each predicted progress curve SE / PSE / FE by the paper's rule."""
    return labels_from_summaries(*rollout_summaries(curves))


def rollout_score(predicted: Sequence[str], truth: Sequence[str]) -> float:
    """rho = (#correct - #wrong) / N."""
    if len(predicted) != len(truth) or not truth:
        raise EvaluationError(f"need equally many predicted and true labels, got {len(predicted)} and {len(truth)}")
    for label in list(predicted) + list(truth):
        if label not in CLASSES:
            raise EvaluationError(f"unknown rollout class {label!r}; expected one of {CLASSES}")
    correct = sum(p == t for p, t in zip(predicted, truth))
    return (correct - (len(truth) - correct)) / len(truth)


def class_success(predicted: Sequence[str], truth: Sequence[str]) -> dict[str, tuple[int, int]]:
    """Per true class: (correctly classified, total), e.g. {"SE": (12, 12), ...}."""
    out = {}
    for c in CLASSES:
        idx = [i for i, t in enumerate(truth) if t == c]
        out[c] = (sum(predicted[i] == c for i in idx), len(idx))
    return out


def rho_interval(predicted_curves: Sequence[np.ndarray], truth: Sequence[str], n_resamples: int = 2000,
                 seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Stratified percentile-bootstrap interval for rho: rollouts are resampled with replacement
    within their true class (each class keeps its count) and every resample is classified
    afresh, xi included, as a new evaluation set of the same make-up would be."""
    is_se, mean = rollout_summaries(predicted_curves)
    truth = np.asarray(list(truth), object)
    rollout_score(labels_from_summaries(is_se, mean), list(truth))  # checks lengths and class names
    return stats.stratified_bootstrap(
        lambda idx: rollout_score(labels_from_summaries(is_se[idx], mean[idx]), list(truth[idx])),
        truth.astype(str), n_resamples=n_resamples, seed=seed, level=level)


def rollout_report(predicted_curves: Sequence[np.ndarray], truth: Sequence[str], n_resamples: int = 2000,
                   seed: int = 0) -> Mapping[str, object]:
    """rho with its stratified bootstrap 95% interval, labels, per-rollout correctness, and
    per true class the correct count, the total and a Wilson 95% interval of the class's rate."""
    labels = classify_rollouts(predicted_curves)
    success = class_success(labels, truth)
    lo, hi = rho_interval(predicted_curves, truth, n_resamples=n_resamples, seed=seed)
    return {
        "rho": rollout_score(labels, truth),
        "rho_lo": lo,
        "rho_hi": hi,
        "labels": labels,
        "correct": [p == t for p, t in zip(labels, truth)],
        **{f"{c}_correct": success[c][0] for c in CLASSES},
        **{f"{c}_total": success[c][1] for c in CLASSES},
        **{f"{c}_rate_interval": list(stats.wilson_interval(*success[c])) for c in CLASSES if success[c][1]},
    }


def paired_comparison(report_a: Mapping, report_b: Mapping) -> dict:
    """McNemar's exact test between two models' reports (`rollout_report` or rollout_eval.json)
    on the same rollouts: {"b": A right and B wrong, "c": the reverse, "p": two-sided}."""
    for key in ("episodes", "truth"):
        if key in report_a and key in report_b and list(report_a[key]) != list(report_b[key]):
            raise EvaluationError(f"paired_comparison: the two reports differ in {key!r}; pairing needs the same rollouts in the same order")
    if len(report_a["correct"]) != len(report_b["correct"]):
        raise EvaluationError(f"paired_comparison: {len(report_a['correct'])} vs {len(report_b['correct'])} rollouts")
    return stats.mcnemar_exact(report_a["correct"], report_b["correct"])


def rho_difference(report_a: Mapping, report_b: Mapping, n_resamples: int = 2000, seed: int = 0,
                   level: float = 0.95) -> tuple[float, float, float]:
    """rho(A) - rho(B) of two models on the same rollouts (rollout_eval.json reports), with a
    paired stratified bootstrap interval: one resample of the rollouts within their true class
    serves both models, and each model's xi is recomputed on it, as `rho_interval` does for one."""
    for key in ("episodes", "truth"):
        if list(report_a[key]) != list(report_b[key]):
            raise EvaluationError(f"rho_difference: the two reports differ in {key!r}; pairing needs the same rollouts in the same order")
    truth = np.asarray(list(report_a["truth"]), object)
    # SE is decided per rollout (final and last-third progress), so the labels keep it; PSE/FE
    # hang on xi, which each resample recomputes from the mean progress.
    summaries = [(np.asarray(r["labels"]) == "SE", np.asarray(r["mean_progress"], np.float64))
                 for r in (report_a, report_b)]

    def diff(idx):
        a, b = (rollout_score(labels_from_summaries(se[idx], mean[idx]), list(truth[idx])) for se, mean in summaries)
        return a - b

    lo, hi = stats.stratified_bootstrap(diff, truth.astype(str), n_resamples=n_resamples, seed=seed, level=level)
    return float(diff(np.arange(truth.size))), lo, hi


def evaluate_rollouts(ctx: EvalContext) -> dict:
    """rho and per-class counts over the SE/PSE/FE rollouts of `eval.rollouts.path` (an RLDS
    dataset whose episodes carry tags['outcome']); nothing without a path.  Writes
    rollout_eval.json and a few curves per class."""
    from sarm_jax.reward.evaluators.context import vb_copy
    from sarm_jax.reward.data import add_eval_dataset
    from sarm_jax.reward.predict import curves, head_for

    config, model, data, learner, workdir = ctx.config, ctx.model, ctx.data, ctx.learner, ctx.workdir
    mode, vb = ctx.mode, ctx.vb
    out: dict = {}
    rollouts_cfg = config.eval.rollouts
    if not rollouts_cfg.path:
        return out
    metas = add_eval_dataset(config, data, "rollouts", rollouts_cfg.path)
    missing = [m["episode_id"] for m in metas if m["tags"].get("outcome") not in CLASSES]
    if missing:
        raise ConfigError(f"rollouts {missing[:3]} in {rollouts_cfg.path} have no tags['outcome'] in SE/PSE/FE")
    if vb:
        vb_copy(config, data, "vb_rollouts", "rollouts", [m["episode_id"].partition("/")[2] for m in metas], workdir)
        for m in metas:
            m["episode_id"] = "vb_" + m["episode_id"]
    eps = [types.SimpleNamespace(episode_id=m["episode_id"], task=m["task"], num_frames=m["num_frames"])
           for m in metas]
    predicted = curves(config, model, learner, data, eps, [head_for(model, mode, None)] * len(eps))
    truth = [m["tags"]["outcome"] for m in metas]
    report = rollout_report(predicted, truth, n_resamples=int(config.eval.bootstrap_resamples),
                            seed=int(config.seed))
    out["rollout_rho"] = report["rho"]
    out["rollout_rho_lo"], out["rollout_rho_hi"] = report["rho_lo"], report["rho_hi"]
    for c in CLASSES:
        out[c] = f"{report[c + '_correct']}/{report[c + '_total']}"
    shown: dict[str, int] = {}
    for m, y, label in zip(metas, predicted, report["labels"]):
        k = m["tags"]["outcome"]
        shown[k] = shown.get(k, 0) + 1
        if shown[k] <= ctx.num_plots:
            plotting.plot_progress(workdir / "rollout_progress" / f"{m['episode_id'].replace('/', '__')}.png",
                                   {model.kind: y}, f"{m['episode_id']}: true {k}, classified {label}")
    atomic_write_json(workdir / "rollout_eval.json", {
        **report, "episodes": [m["episode_id"] for m in metas], "truth": truth,
        "mean_progress": [float(np.mean(c)) for c in predicted], "final_progress": [float(c[-1]) for c in predicted],
    })
    print(f"rollouts: rho {report['rho']:.2f} [95% {report['rho_lo']:.2f}, {report['rho_hi']:.2f}], "
          f"SE {out['SE']}, PSE {out['PSE']}, FE {out['FE']}")
    return out
