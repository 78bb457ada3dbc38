"""Job: the paper's Table 3 analogue: the stages of configs/table3.py, in order, each resumable
and skipped when done (`launcher.run_stage`).

Per task of `config.stages` (cube_lift, unload2, unload3), each stage's config run as given into
<workdir>/<task>/<stage>/ (its relative paths are under that directory):
  data/                the all-data set (configs/make_sim_dataset.py:rabc, one set), generated
                       first: labelling needs it, and every method reads it;
  reward_<rm>/         the reward models (SARM, ReWiND) trained on the task's own annotated
                       mixed-quality demonstrations (configs/sim_sarm.py, data shared in data/),
                       distinct from the policy's data;
  label_<rm>/          whole-dataset labelling of the all-data set by that model (labels land in
                       data/<set>/progress/<rm>.npz);
  <method>/seed<k>/    the policy runs (configs/policy_sim.py): BC on all data, BC on the
                       duration-filtered subset, RA-BC with ReWiND progress, RA-BC with SARM.
                       Runs over the same data train together as one pack
                       (`policy.train.train_and_evaluate_many`): BC on all data and both
                       RA-BC methods x seeds in one, the filtered subset's seeds in another.
A stage whose metrics.json exists is not run again, so the job continues where it stopped (on a
GPU machine that starts empty, rerun the same command with the same workdir).
<workdir>/table3.csv and table3.md: per task and method, success at each evaluation step
(pooled over seeds, Wilson 95% interval, and the seeds' mean and range), the paper's 12-trial
format (first 12 worlds of each seed), and the RA-BC weight statistics at the end of training.
"""

from __future__ import annotations

import json
from pathlib import Path

import ml_collections

from sarm_jax.fileio import atomic_write_csv, atomic_write_text
from sarm_jax.stats import wilson_interval

# The table's methods, in its order (configs/table3.py defines what each one trains).
METHODS = ("BC_all", "BC_filtered", "RABC_ReWiND", "RABC_SARM")
REWARD_MODELS = ("sarm", "rewind")


def train_policies(runs: list[tuple[str, ml_collections.ConfigDict, Path]]) -> None:
    """Trains the unfinished runs of (name, config, workdir), those over the same data and model
    together as one pack."""
    from sarm_jax.launcher import METRICS_FILE, run_jobs_together
    from sarm_jax.policy.train import pack_key

    packs: dict[str, list] = {}
    for name, c, w in runs:
        if not (w / METRICS_FILE).exists():
            packs.setdefault(pack_key(c), []).append((name, c, w))
    for pack in packs.values():
        names, configs, workdirs = zip(*pack)
        print("== " + ", ".join(str(w) for w in workdirs))
        run_jobs_together(configs, workdirs, names)


def policy_runs(stages: ml_collections.ConfigDict, task: str, root: Path) -> list:
    """(name, config, workdir) of every policy run of a task's stages, in method, seed order."""
    return [(f"{task}/{method}/{seed}", stages[method][seed], root / method / seed)
            for method in METHODS if method in stages for seed in sorted(stages[method].keys())]


def run_task(stages: ml_collections.ConfigDict, task: str, root: Path) -> None:
    from sarm_jax.launcher import run_stage

    run_stage(stages.data, root / "data")
    for kind in REWARD_MODELS:
        if f"reward_{kind}" in stages:
            run_stage(stages[f"reward_{kind}"], root / f"reward_{kind}")
            run_stage(stages[f"label_{kind}"], root / f"label_{kind}")
    train_policies(policy_runs(stages, task, root))


def collect(root: Path) -> list[dict]:
    """Every finished policy run under `root` (<task>/<method>/seed<k>/ with metrics.json):
    its final metrics and its evaluations, in task, method, seed order."""
    rows = []
    for metrics_path in sorted(Path(root).glob("*/*/seed*/metrics.json")):
        workdir = metrics_path.parent
        method, task = workdir.parent.name, workdir.parent.parent.name
        if method not in METHODS:
            continue
        evals = sorted(workdir.glob("eval_*.json"), key=lambda p: int(p.stem.split("_")[1]))
        rows.append({"task": task, "method": method, "seed": int(workdir.name[len("seed"):]),
                     "metrics": json.loads(metrics_path.read_text()),
                     "evals": [json.loads(p.read_text()) for p in evals]})
    return rows


def table(rows: list[dict]) -> list[dict]:
    """One line per (task, method, evaluation step): pooled Wilson interval, seeds' mean/range."""
    out = []
    keys = sorted({(r["task"], r["method"]) for r in rows}, key=lambda k: (k[0], METHODS.index(k[1])))
    for task, method in keys:
        runs = [r for r in rows if (r["task"], r["method"]) == (task, method)]
        steps = sorted({e["step"] for r in runs for e in r["evals"]})
        for step in steps:
            evs = [e for r in runs for e in r["evals"] if e["step"] == step]
            k, n = sum(int(e["successes"]) for e in evs), sum(int(e["n_worlds"]) for e in evs)
            lo, hi = wilson_interval(k, n)
            rates = [float(e["success_rate"]) for e in evs]
            last = [r["metrics"] for r in runs]
            out.append({
                "task": task, "method": method, "step": step, "seeds": len(evs), "worlds": n,
                "success": k / n, "success_lo": lo, "success_hi": hi,
                "seed_mean": sum(rates) / len(rates), "seed_min": min(rates), "seed_max": max(rates),
                "trials_12": " ".join(e["trial_format"] for e in evs),
                "weight_mean": sum(m.get("weight_mean", float("nan")) for m in last) / len(last),
                "weight_frac_zero": sum(m.get("weight_frac_zero", float("nan")) for m in last) / len(last),
                "kappa": last[0].get("kappa", float("nan")),
            })
    return out


def write_table(lines: list[dict], workdir: Path) -> None:
    if not lines:
        return
    atomic_write_csv(workdir / "table3.csv", lines, list(lines[0]))
    md = ["| task | method | step | success (pooled, 95% CI) | seeds: mean [min, max] | 12-trial | mean weight |",
          "|---|---|---|---|---|---|---|"]
    for r in lines:
        md.append(f"| {r['task']} | {r['method']} | {r['step']} | {r['success']:.3f} [{r['success_lo']:.3f}, "
                  f"{r['success_hi']:.3f}] (n={r['worlds']}) | {r['seed_mean']:.3f} [{r['seed_min']:.3f}, "
                  f"{r['seed_max']:.3f}] ({r['seeds']}) | {r['trials_12']} | {r['weight_mean']:.3f} |")
    atomic_write_text(workdir / "table3.md", "\n".join(md) + "\n")


def plot_curves(lines: list[dict], path: Path) -> None:
    """Success vs training step per task and method (pooled over seeds, Wilson 95% bands)."""
    import matplotlib.pyplot as plt

    from sarm_jax import plotting

    tasks = sorted({r["task"] for r in lines})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for method in METHODS:
            pts = [r for r in lines if r["task"] == task and r["method"] == method]
            if not pts:
                continue
            steps = [r["step"] for r in pts]
            ax.plot(steps, [r["success"] for r in pts], marker="o", label=method)
            ax.fill_between(steps, [r["success_lo"] for r in pts], [r["success_hi"] for r in pts], alpha=0.2)
        ax.set_title(task, fontsize=9)
        ax.set_ylim(0, 1)
        ax.set_xlabel("training step")
    axes[0][0].set_ylabel("success (pooled over seeds)")
    axes[0][-1].legend(fontsize=7)
    plotting._save(fig, path)


def run(config, workdir: str) -> dict[str, float]:
    root = Path(workdir).resolve()
    for task in config.stages.keys():
        run_task(config.stages[task], task, root / task)
    lines = table([r for r in collect(root) if r["method"] in config.stages.get(r["task"], {})
                   and f"seed{r['seed']}" in config.stages[r["task"]][r["method"]]])
    write_table(lines, root)
    if lines:
        plot_curves(lines, root / "table3_curves.png")
    print((root / "table3.md").read_text() if lines else "no policy runs")
    return {f"{r['task']}/{r['method']}/success@{r['step']}": r["success"] for r in lines}
