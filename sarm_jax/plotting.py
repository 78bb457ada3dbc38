"""PNG figures people look at: progress curves, stage probabilities over an episode and observation
windows (matplotlib, no display)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sarm_jax.fileio import atomic_write_bytes  # noqa: E402


def _save(fig, path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_progress(path, curves: Mapping[str, np.ndarray], title: str, fps: float = 30.0,
                  boundaries: Sequence[tuple[str, int, int]] = ()) -> Path:
    """Progress over time, one line per named curve (e.g. "ground truth", "SARM"), subtasks shaded."""
    fig, ax = plt.subplots(figsize=(8, 3))
    colors = plt.cm.tab10.colors
    for i, (name, start, end) in enumerate(boundaries):
        ax.axvspan(start / fps, (end + 1) / fps, color=colors[i % 10], alpha=0.12, lw=0)
        ax.text((start + end) / 2 / fps, 1.04, str(i + 1), ha="center", fontsize=7)
    for name, y in curves.items():
        ax.plot(np.arange(len(y)) / fps, y, label=name, lw=1.5)
    ax.set_ylim(-0.05, 1.1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("progress")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def plot_stage_probabilities(path, progress: np.ndarray, stage_probs: np.ndarray, stage_names: Sequence[str],
                             title: str, label: np.ndarray | None = None, label_stage: np.ndarray | None = None,
                             fps: float = 30.0) -> Path:
    """One episode frame by frame: predicted progress beside its label (top), and each stage's
    probability stacked (below, `stage_probs` [T, K]), with the label's stage changes marked.
    Without stages (K = 0, ReWiND) the lower panel says so."""
    fig, (ax_p, ax_s) = plt.subplots(2, 1, figsize=(8, 4.6), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    frames = np.arange(len(progress))
    ax_p.plot(frames, progress, lw=1.6, color="C0", label="predicted")
    if label is not None:
        ax_p.plot(frames, label, lw=1.4, ls="--", color="C2", label="label")
    ax_p.set_ylim(-0.05, 1.1)
    ax_p.set_ylabel("progress")
    ax_p.set_title(title, fontsize=9)
    ax_p.legend(fontsize=7, loc="upper left")
    if stage_probs.shape[-1]:
        colors = plt.cm.tab10(np.arange(stage_probs.shape[-1]) % 10)
        ax_s.stackplot(frames, *stage_probs.T, colors=colors, alpha=0.85, labels=list(stage_names))
        ax_s.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the stacks, not over them
    else:
        ax_s.text(0.5, 0.5, "no stages (a single-head progress model)", ha="center", va="center",
                  transform=ax_s.transAxes, fontsize=8)
    if label_stage is not None:
        for ax in (ax_p, ax_s):
            for change in np.flatnonzero(np.diff(label_stage)) + 1:
                ax.axvline(change, color="k", lw=0.8, alpha=0.6)
    ax_s.set_ylim(0, 1)
    ax_s.set_ylabel("stage probability")
    ax_s.set_xlabel(f"frame ({fps:g} fps)")
    return _save(fig, path)


def plot_window(path, progress: np.ndarray, indices: np.ndarray, mask: np.ndarray,
                targets: np.ndarray, observation_steps: int, title: str) -> Path:
    """One sampled window over its episode's progress: which frames it shows and their targets."""
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(np.arange(len(progress)), progress, color="0.6", lw=1, label="episode progress")
    kinds = np.where(np.arange(len(indices)) == 0, "start",
                     np.where(np.arange(len(indices)) <= observation_steps, "observation", "rewind"))
    for kind, marker, color in (("start", "s", "k"), ("observation", "o", "C0"), ("rewind", "v", "C3")):
        sel = (kinds == kind) & mask
        ax.scatter(indices[sel], targets[sel], marker=marker, color=color, label=kind, zorder=3)
    rew = np.where((kinds == "rewind") & mask)[0]
    for order, slot in enumerate(rew, 1):
        ax.annotate(f"r{order}", (indices[slot], targets[slot]), textcoords="offset points",
                    xytext=(3, -10), fontsize=7, color="C3")
    ax.set_xlabel("frame")
    ax.set_ylabel("target progress")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    return _save(fig, path)


def plot_arm_curves(path, evals: Mapping[str, Sequence[Mapping]], title: str = "") -> Path:
    """Success rate (with its Wilson interval when given) and discounted return against the
    training step, one line per arm (RA-QL's "raql", "online", "bc"), from evaluation summaries
    (`policy.rollouts.summarize` plus "step").  An arm without return figures gets
    only the success panel's line."""
    fig, (ax_s, ax_r) = plt.subplots(1, 2, figsize=(9, 3.2))
    for name, rows in evals.items():
        rows = sorted(rows, key=lambda r: r["step"])
        if not rows:
            continue
        steps = [r["step"] for r in rows]
        line, = ax_s.plot(steps, [r["success_rate"] for r in rows], marker="o", ms=3, label=name)
        if all("success_rate_lo" in r for r in rows):
            ax_s.fill_between(steps, [r["success_rate_lo"] for r in rows], [r["success_rate_hi"] for r in rows],
                              color=line.get_color(), alpha=0.2, lw=0)
        if all("return_mean" in r for r in rows):
            ax_r.plot(steps, [r["return_mean"] for r in rows], marker="o", ms=3, color=line.get_color(), label=name)
            if all("return_lo" in r for r in rows):
                ax_r.fill_between(steps, [r["return_lo"] for r in rows], [r["return_hi"] for r in rows],
                                  color=line.get_color(), alpha=0.2, lw=0)
    ax_s.set_ylim(-0.02, 1.02)
    ax_s.set_xlabel("fine-tuning step")
    ax_s.set_ylabel("success rate (95% CI)")
    ax_r.set_xlabel("fine-tuning step")
    ax_r.set_ylabel("discounted return (95% CI)")
    ax_s.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)
