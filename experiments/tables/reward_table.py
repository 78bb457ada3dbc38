"""Table 1 over training seeds, from a sweep's workdir (experiments/sweeps.py:table1,seeds=N).

Per variant: the Demo MSE and rollout rho as the mean over seeds with a Student-t 95% interval
(with one seed, that run's own bootstrap interval), each seed's value with its bootstrap
interval, the per-class counts pooled over seeds, the label-free t/(T-1) and constant baselines
on the same hold-out, and the comparison with the reference variant (SARM, or an ablation's
base value with --reference) on the same rollouts: McNemar per seed and the seed-paired
difference of rho with its t interval.  Where every seed of a variant scored `eval.paced`
(paced_eval.json), its Demo MSE on demonstrations whose pace varies, beside that set's t/(T-1).

    python -m experiments.tables.reward_table WORKDIR OUT_STEM [--title=...] [--reference=gap1] [--short]

writes OUT_STEM.csv and OUT_STEM.md (e.g. experiments/results/table1_cube_lift_state), with the
workdir, the commit it was tabulated at, the device, the rollouts per class and the hold-out
mode in the Markdown header; with --short, OUT_STEM.md is the main job's 8-column table and a
sentence on what a run of that size can decide (`short_table`).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from sarm_jax import stats
from sarm_jax.reward.evaluators.rollouts import CLASSES, EvaluationError, paired_comparison, rho_difference
from sarm_jax.fileio import atomic_write_csv, atomic_write_text

SEEDED = re.compile(r"^(?P<variant>.+)_seed(?P<seed>\d+)$")
ORDER = ("SARM", "ReWiND", "Dense", "Sparse", "wo_rewind", "SARM_VB")
REFERENCE = "SARM"


def collect(workdir) -> dict[str, dict[int, dict]]:
    """variant -> seed -> {"holdout", "rollouts"} for every run under `workdir` with both
    holdout_eval.json and rollout_eval.json (`<variant>_seed<k>/`, or `<variant>/` read as the
    seed in its config.json).  Unfinished runs are left out."""
    if not Path(workdir).is_dir():
        raise EvaluationError(f"{workdir}: no such sweep workdir (run the table1 sweep with --workdir={workdir})")
    runs: dict[str, dict[int, dict]] = {}
    for d in sorted(Path(workdir).iterdir()):
        h, r = d / "holdout_eval.json", d / "rollout_eval.json"
        if not (d.is_dir() and h.exists() and r.exists()):
            continue
        m = SEEDED.match(d.name)
        if m:
            variant, seed = m["variant"], int(m["seed"])
        else:
            cfg = d / "config.json"
            variant, seed = d.name, int(json.loads(cfg.read_text()).get("seed", 0)) if cfg.exists() else 0
        if seed in runs.get(variant, {}):
            raise EvaluationError(f"{d}: variant {variant!r} seed {seed} appears twice under {workdir}")
        paced = d / "paced_eval.json"
        runs.setdefault(variant, {})[seed] = {"holdout": json.loads(h.read_text()),
                                              "rollouts": json.loads(r.read_text()),
                                              "paced": json.loads(paced.read_text()) if paced.exists() else None}
    return runs


def _interval(values: Sequence[float], own: tuple[float, float], bounds: tuple[float, float]
              ) -> tuple[float, float, float, str]:
    """Mean and interval over seeds, clipped to the statistic's range (rho in [-1, 1], an MSE
    >= 0); a single seed keeps its own bootstrap interval."""
    if len(values) == 1:
        return float(values[0]), float(own[0]), float(own[1]), "bootstrap"
    m, lo, hi = stats.mean_interval(values)
    return m, max(lo, bounds[0]), min(hi, bounds[1]), "t over seeds"


def _confusion(reports: Sequence[Mapping]) -> str:
    """Pooled over seeds, per true class the predicted SE/PSE/FE counts: `PSE->12/80/8` means
    12 PSE rollouts were called SE (empty when the reports carry no labels)."""
    if not all("labels" in r and "truth" in r for r in reports):
        return ""
    counts = {t: {p: 0 for p in CLASSES} for t in CLASSES}
    for r in reports:
        for p, t in zip(r["labels"], r["truth"]):
            counts[t][p] += 1
    return " ".join(f"{t}->{'/'.join(str(counts[t][p]) for p in CLASSES)}" for t in CLASSES)


def _fmt(x: float, lo: float, hi: float, digits: int) -> str:
    return f"{x:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _natural(name: str) -> list:
    """Sort key with numbers in numeric order (an ablation's layers4 before layers12)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _paced_columns(reports: Sequence[Mapping | None]) -> dict:
    """The paced Demo MSE over seeds with its t/(T-1) baseline, where every seed has one."""
    if not reports or any(r is None for r in reports):
        return {}
    mse = _interval([r["demo_mse"] for r in reports], (reports[0]["demo_mse_lo"], reports[0]["demo_mse_hi"]),
                    (0.0, float("inf")))
    return {"paced_demo_mse": mse[0], "paced_demo_mse_lo": mse[1], "paced_demo_mse_hi": mse[2],
            "paced_linear_demo_mse": reports[0]["linear_demo_mse"],
            "paced_const_demo_mse": reports[0]["const_demo_mse"], "paced_episodes": len(reports[0]["episodes"])}


def table(runs: Mapping[str, Mapping[int, dict]], reference: str = REFERENCE) -> list[dict]:
    """One row per variant (the paper's order first), as described in the module docstring."""
    names = [v for v in ORDER if v in runs] + sorted(set(runs) - set(ORDER), key=_natural)
    out = []
    for v in names:
        seeds = sorted(runs[v])
        hs = [runs[v][s]["holdout"] for s in seeds]
        rs = [runs[v][s]["rollouts"] for s in seeds]
        mse = _interval([h["demo_mse"] for h in hs], (hs[0]["demo_mse_lo"], hs[0]["demo_mse_hi"]),
                        (0.0, float("inf")))
        ep = [float(np.mean(h["per_episode_mse"])) for h in hs]
        rho = _interval([r["rho"] for r in rs], (rs[0]["rho_lo"], rs[0]["rho_hi"]), (-1.0, 1.0))
        row = {
            "variant": v, "seeds": len(seeds), "seed_list": " ".join(map(str, seeds)),
            "demo_mse": mse[0], "demo_mse_lo": mse[1], "demo_mse_hi": mse[2],
            "demo_mse_per_episode": float(np.mean(ep)),
            "linear_demo_mse": hs[0]["linear_demo_mse"], "const_demo_mse": hs[0]["const_demo_mse"],
            "holdout_episodes": len(hs[0]["episodes"]),
            "rho": rho[0], "rho_lo": rho[1], "rho_hi": rho[2], "interval": rho[3],
            "rho_per_seed": "; ".join(_fmt(r["rho"], r["rho_lo"], r["rho_hi"], 2) for r in rs),
            **{c: f"{sum(r[c + '_correct'] for r in rs)}/{sum(r[c + '_total'] for r in rs)}" for c in CLASSES},
            "rollouts_per_class": "/".join(str(rs[0][c + "_total"]) for c in CLASSES),
            "confusion": _confusion(rs),
        }
        row.update(_paced_columns([runs[v][s].get("paced") for s in seeds]))
        ref = runs.get(reference, {})
        common = [s for s in seeds if s in ref]
        if v != reference and common and all(runs[v][s]["rollouts"]["episodes"] == ref[s]["rollouts"]["episodes"]
                                              for s in common):
            tests = [paired_comparison(ref[s]["rollouts"], runs[v][s]["rollouts"]) for s in common]
            row[f"mcnemar_vs_{reference}"] = "; ".join(f"b={t['b']} c={t['c']} p={t['p']:.2g}" for t in tests)
            pairable = all(k in r[s]["rollouts"] for r in (ref, runs[v]) for s in common
                           for k in ("labels", "truth", "mean_progress"))
            if len(common) == 1 and pairable:  # one seed: the paired bootstrap over its rollouts
                s = common[0]
                d = rho_difference(ref[s]["rollouts"], runs[v][s]["rollouts"], seed=s)
            else:
                d = stats.mean_interval([ref[s]["rollouts"]["rho"] - runs[v][s]["rollouts"]["rho"] for s in common])
            row[f"rho_{reference}_minus"] = d[0]
            row[f"rho_{reference}_minus_lo"], row[f"rho_{reference}_minus_hi"] = d[1], d[2]
        out.append(row)
    return out


def _shown(path) -> str:
    """`path` as a table's header names it: relative to the repository when inside it, so a
    committed table names no directory of the machine that made it."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path(__file__).resolve().parents[2]))
    except ValueError:
        return str(path)


def git_commit(repo: Path | None = None) -> str:
    repo = repo or Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo, capture_output=True,
                               text=True, timeout=10).stdout.strip()
    except OSError:
        return "unknown"
    return (r.stdout.strip() or "unknown") + (" (uncommitted changes)" if dirty else "")


def write(rows: list[dict], stem, header: Sequence[str] = (), reference: str = REFERENCE) -> None:
    """stem.csv (every field) and stem.md (the table, under `header` lines; the comparison
    columns against `reference`, the variant `table` compared with)."""
    if not rows:
        raise EvaluationError(f"no finished variant to tabulate for {stem}")
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_csv(stem.with_suffix(".csv"), rows)
    ref = f"rho_{reference}_minus"
    paced = any("paced_demo_mse" in r for r in rows)
    md = [*header, "",
          f"| variant | seeds | Demo MSE [95%] | per episode | t/(T-1) | const | "
          + ("paced Demo MSE [95%] | paced t/(T-1) | " if paced else "")
          + f"rho [95%] | rho per seed | SE | PSE | FE "
          f"| {reference} - variant rho [95%] | McNemar vs {reference} per seed | true->called SE/PSE/FE |",
          "|---|---|---|---|---|---|" + ("---|---|" if paced else "") + "---|---|---|---|---|---|---|---|"]
    for r in rows:
        d = _fmt(r[ref], r[ref + "_lo"], r[ref + "_hi"], 3) if ref in r else ""
        p = ""
        if paced:
            p = (f"{_fmt(r['paced_demo_mse'], r['paced_demo_mse_lo'], r['paced_demo_mse_hi'], 4)} | "
                 f"{r['paced_linear_demo_mse']:.4f} | ") if "paced_demo_mse" in r else " | | "
        md.append(f"| {r['variant']} | {r['seeds']} | {_fmt(r['demo_mse'], r['demo_mse_lo'], r['demo_mse_hi'], 4)} | "
                  f"{r['demo_mse_per_episode']:.4f} | {r['linear_demo_mse']:.4f} | {r['const_demo_mse']:.4f} | {p}"
                  f"{_fmt(r['rho'], r['rho_lo'], r['rho_hi'], 3)} | {r['rho_per_seed']} | {r['SE']} | {r['PSE']} | "
                  f"{r['FE']} | {d} | {r.get('mcnemar_vs_' + reference, '')} | {r['confusion']} |")
    md += ["", "Intervals: over seeds, Student t (a single seed: its stratified bootstrap over rollouts / "
           "hold-out episodes, paired for the difference). Class counts pooled over seeds; McNemar pairs each "
           f"seed's rollouts with the same seed's {reference}. An interval written nan [nan, nan] has one seed "
           "whose reports lack the per-rollout labels."]
    atomic_write_text(stem.with_suffix(".md"), "\n".join(md) + "\n")


def short_table(rows: list[dict], workdir, reference: str = REFERENCE) -> list[str]:
    """The main job's ending: a table of 8 columns (Demo MSE, t/(T-1), rho, the class counts and
    the difference to `reference`, with intervals) and one sentence on what a run of this size
    can decide.  Every other field is in the full table."""
    ref = f"rho_{reference}_minus"
    seeds = max(r["seeds"] for r in rows)
    lines = [f"| method | Demo MSE [95%] | t/(T-1) | rho [95%] | SE | PSE | FE | {reference} - method rho [95%] |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        d = _fmt(r[ref], r[ref + "_lo"], r[ref + "_hi"], 3) if ref in r else ""
        lines.append(f"| {r['variant']} | {_fmt(r['demo_mse'], r['demo_mse_lo'], r['demo_mse_hi'], 4)} | "
                     f"{r['linear_demo_mse']:.4f} | {_fmt(r['rho'], r['rho_lo'], r['rho_hi'], 3)} | {r['SE']} | "
                     f"{r['PSE']} | {r['FE']} | {d} |")
    per_class = rows[0]["rollouts_per_class"].split("/")[0]
    lines += ["", f"At this size ({per_class} rollouts per class, {seeds} training seed{'s' if seeds > 1 else ''}, a "
              "small model trained for minutes) the table shows that every step runs and whether each model fits "
              "the demonstrations better than the label-free t/(T-1) curve, but it cannot decide whether SARM is "
              "better than ReWiND; the full-size tables are in experiments/results/ and the progress plots in "
              f"{workdir}/<method>/holdout_progress/ and rollout_progress/."]
    return lines


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("workdir")
    p.add_argument("out_stem")
    p.add_argument("--title", default="Table 1")
    p.add_argument("--device", default="", help="where the runs trained (default: this machine's JAX device)")
    p.add_argument("--reference", default=REFERENCE,
                   help="the variant the others are compared with on the same rollouts (an ablation's base value)")
    p.add_argument("--short", action="store_true",
                   help="OUT_STEM.md and the printout: the 8-column table and what this size can decide")
    a = p.parse_args(argv)
    runs = collect(a.workdir)
    if not runs:
        raise SystemExit(f"error: {a.workdir}: no run with holdout_eval.json and rollout_eval.json")
    if not a.device:
        import os

        import jax
        a.device = f"{jax.devices()[0].device_kind} x{jax.device_count()}, {os.cpu_count()} CPU cores"
    base = next(iter(next(iter(runs.values())).values()))
    if a.reference not in runs:
        raise SystemExit(f"error: {a.workdir}: no finished run of the reference variant {a.reference!r}; "
                         f"variants: {', '.join(sorted(runs))}")
    rows = table(runs, a.reference)
    per_class = rows[0]["rollouts_per_class"]
    header = [f"# {a.title}", "",
              f"- workdir: `{_shown(a.workdir)}`; tabulated at commit {git_commit()}; device: {a.device}",
              f"- rollouts per class (SE/PSE/FE) per seed: {per_class}; hold-out episodes: {rows[0]['holdout_episodes']}",
              f"- hold-out mode: {base['holdout'].get('mode', '?')}"]
    write(rows, a.out_stem, header, a.reference)
    if a.short:
        atomic_write_text(Path(a.out_stem).with_suffix(".md"), "\n".join(short_table(rows, a.workdir, a.reference)) + "\n")
    print(Path(a.out_stem).with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
