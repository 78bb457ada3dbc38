"""The paper's reward-model evaluation (Section "Q1: Reward Model Evaluation").

* Demo MSE: single-step MSE of predicted vs ground-truth progress over held-out demonstrations.
* Rollout classification of predicted progress curves:
    SE  if P_final > 0.8 and the mean over the last third of the rollout > 0.6;
    PSE if the mean progress over the whole rollout >= xi;
    FE  otherwise,
  where xi is the median of the mean progress over the rollouts *not* classified SE, so the
  non-successful rollouts split evenly between PSE and FE (a rollout exactly at xi is PSE).
* rho = (#correct - #wrong) / N over all rollouts, and per-class success counts.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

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


def classify_rollouts(curves: Sequence[Sequence[float]]) -> list[str]:
    """Labels each predicted progress curve SE / PSE / FE by the paper's rule."""
    curves = [_curve(c, i) for i, c in enumerate(curves)]
    labels = ["SE" if (c[-1] > 0.8 and last_third_mean(c) > 0.6) else None for c in curves]
    rest = [float(c.mean()) for c, label in zip(curves, labels) if label is None]
    if rest:
        xi = float(np.median(rest))
        labels = [label or ("PSE" if float(c.mean()) >= xi else "FE") for c, label in zip(curves, labels)]
    return labels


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


def rollout_report(predicted_curves: Sequence[np.ndarray], truth: Sequence[str]) -> Mapping[str, object]:
    labels = classify_rollouts(predicted_curves)
    success = class_success(labels, truth)
    return {
        "rho": rollout_score(labels, truth),
        "labels": labels,
        **{f"{c}_correct": success[c][0] for c in CLASSES},
        **{f"{c}_total": success[c][1] for c in CLASSES},
    }
