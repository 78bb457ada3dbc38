"""Where a Table 1 sweep's rollout errors come from, against the simulator's own progress.

Per group of rollouts (true class, operator profile, injected failure): the group's size and
mean length, the oracle's mean progress (`envs.rollouts.annotated_oracle` over the sparse or
dense subtasks each simulated rollout stores, with the reward model's own priors) and how the
paper's rule classifies the oracle curves over the whole set; then per variant, pooled over its
seeds, the rollouts it got wrong (by the class it gave them) and its mean offset from the
oracle's mean progress, on the rollouts it got right and on those it got wrong.

The oracle is a hindsight one: an unfinished rollout keeps only the subtasks it accomplished
and did not undo, so a failed reach reads 0 throughout, where a model that sees the arm
approach reads progress.  Its offsets say how far a variant credits what the rollout did
against what it kept.

    python -m experiments.tables.rollout_errors WORKDIR OUT_STEM [--variants=SARM,ReWiND]

reads WORKDIR/data/rollouts and each run's rollout_eval.json, takes the priors and the mode
from the first variant's first seed (its checkpoint: the run's own or its `eval.checkpoint`),
and writes OUT_STEM.csv and OUT_STEM.md.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from experiments.tables.reward_table import collect, git_commit
from sarm_jax.reward.evaluators.rollouts import CLASSES, EvaluationError, classify_rollouts, rollout_score
from sarm_jax.fileio import atomic_write_csv, atomic_write_text

GROUP_TAGS = ("outcome", "operator_profile", "failure")


def rollout_groups(dataset_path, names: Sequence[str], proportions, mode: str) -> dict[str, dict]:
    """episode id -> {"group": (outcome, operator_profile, failure), "length", "oracle"} for
    every episode of the rollout set at `dataset_path` (the oracle curve under `mode`)."""
    from sarm_jax.data.rlds import EpisodeDataset
    from sarm_jax.envs.rollouts import annotated_oracle

    ds = EpisodeDataset.open(dataset_path, quiet=True)
    out = {}
    for i, eid in enumerate(ds.episode_ids):
        ep = ds.episode(i)
        missing = [t for t in GROUP_TAGS if t not in ep.tags]
        if missing:
            raise EvaluationError(f"{dataset_path}: episode {eid} has no tag {missing[0]!r} "
                                  f"(expected a simulated rollout set tagged {', '.join(GROUP_TAGS)})")
        if ep.tags["outcome"] not in CLASSES:
            raise EvaluationError(f"{dataset_path}: episode {eid} has outcome {ep.tags['outcome']!r}; expected one of {CLASSES}")
        out[eid] = {"group": tuple(ep.tags[t] for t in GROUP_TAGS), "length": ep.num_frames,
                    "oracle": annotated_oracle(ep.annotations.get(mode, []), names, proportions, ep.num_frames)}
    return out


def _checkpoint(run_dir: Path) -> Path:
    if (run_dir / "checkpoints").is_dir():
        return run_dir / "checkpoints"
    cfg = run_dir / "config.json"
    ckpt = json.loads(cfg.read_text()).get("eval", {}).get("checkpoint", "") if cfg.exists() else ""
    if not ckpt:
        raise EvaluationError(f"{run_dir}: no checkpoints/ and no eval.checkpoint in config.json to take the priors from")
    return run_dir / ckpt / "checkpoints"  # relative to the run, as the evaluation job reads it


def priors(run_dir: Path, mode: str) -> tuple[list[str], list[float]]:
    """The subtask names and priors (alpha_bar) of protocol `mode` the run's model was trained with."""
    from sarm_jax.checkpoints import Checkpointer

    ckpt = Checkpointer(_checkpoint(run_dir))
    meta = ckpt.load_metadata()
    ckpt.close()
    if mode not in meta["proportions"]:
        raise EvaluationError(f"{run_dir}: the model has no {mode!r} protocol (it has {sorted(meta['proportions'])})")
    return list(meta["protocols"][mode]), list(meta["proportions"][mode])


def breakdown(groups: Mapping[str, dict], runs: Mapping[str, Mapping[int, dict]], variants: Sequence[str]) -> dict:
    """The table's rows and the oracle's rho on the set (see the module docstring)."""
    ids = list(groups)
    oracle_mean = {i: float(groups[i]["oracle"].mean()) for i in ids}
    oracle_labels = dict(zip(ids, classify_rollouts([groups[i]["oracle"] for i in ids])))
    oracle_rho = rollout_score([oracle_labels[i] for i in ids], [groups[i]["group"][0] for i in ids])
    rows: dict[tuple, dict] = {}
    for i in ids:
        g = groups[i]
        row = rows.setdefault(g["group"], {"outcome": g["group"][0], "operator_profile": g["group"][1],
                                           "failure": g["group"][2], "n": 0, "lengths": [], "oracle_means": [],
                                           "oracle_wrong": 0})
        row["n"] += 1
        row["lengths"].append(g["length"])
        row["oracle_means"].append(oracle_mean[i])
        row["oracle_wrong"] += oracle_labels[i] != g["group"][0]
    for v in variants:
        if v not in runs:
            raise EvaluationError(f"no finished runs of variant {v!r} (have {sorted(runs)})")
        for seed, run in sorted(runs[v].items()):
            r = run["rollouts"]
            for key in ("episodes", "labels", "truth", "mean_progress"):
                if key not in r:
                    raise EvaluationError(f"{v} seed {seed}: rollout_eval.json has no {key!r}")
            for ep, label, truth, mean in zip(r["episodes"], r["labels"], r["truth"], r["mean_progress"]):
                eid = ep.split("/", 1)[-1]
                if eid not in groups:
                    raise EvaluationError(f"{v} seed {seed}: rollout {ep!r} is not in the rollout set")
                g = groups[eid]
                if truth != g["group"][0]:
                    raise EvaluationError(f"{v} seed {seed}: rollout {ep!r} is {truth} there but {g['group'][0]} in the set")
                row = rows[g["group"]]
                off = mean - oracle_mean[eid]
                row.setdefault(f"{v}_scored", 0)
                row[f"{v}_scored"] += 1
                if label == truth:
                    row.setdefault(f"{v}_off_right", []).append(off)
                else:
                    row.setdefault(f"{v}_off_wrong", []).append(off)
                    row.setdefault(f"{v}_as", {}).setdefault(label, 0)
                    row[f"{v}_as"][label] += 1
    out = []
    for key in sorted(rows, key=lambda k: (CLASSES.index(k[0]), k[1], k[2])):
        row = rows[key]
        flat = {k: row[k] for k in ("outcome", "operator_profile", "failure", "n", "oracle_wrong")}
        flat["mean_length"] = float(np.mean(row.pop("lengths")))
        om = np.asarray(row.pop("oracle_means"))
        flat["oracle_mean"], flat["oracle_mean_sd"] = float(om.mean()), float(om.std())
        for v in variants:
            scored = row.get(f"{v}_scored", 0)
            wrong = len(row.get(f"{v}_off_wrong", []))
            flat[f"{v}_wrong"], flat[f"{v}_scored"] = wrong, scored
            flat[f"{v}_wrong_as"] = " ".join(f"{c}:{n}" for c, n in sorted(row.get(f"{v}_as", {}).items()))
            for side in ("right", "wrong"):
                offs = row.get(f"{v}_off_{side}", [])
                flat[f"{v}_offset_{side}"] = float(np.mean(offs)) if offs else float("nan")
        out.append(flat)
    return {"rows": out, "oracle_rho": oracle_rho, "n": len(ids)}


def _signed(x: float) -> str:
    return "-" if np.isnan(x) else f"{x:+.3f}"


def write(result: Mapping, variants: Sequence[str], stem, header: Sequence[str] = ()) -> None:
    rows = result["rows"]
    stem = Path(stem)
    cols = ["class", "operator", "failure", "n", "length", "oracle mean", "oracle wrong"]
    for v in variants:
        cols += [f"{v} wrong", f"{v} offset right / wrong"]
    lines = list(header) + ["", f"oracle rho on the set: {result['oracle_rho']:.3f} ({result['n']} rollouts)", "",
                            "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = [r["outcome"], r["operator_profile"], r["failure"], str(r["n"]), f"{r['mean_length']:.0f}",
                 f"{r['oracle_mean']:.3f} ± {r['oracle_mean_sd']:.3f}", str(r["oracle_wrong"])]
        for v in variants:
            cells.append(f"{r[f'{v}_wrong']}/{r[f'{v}_scored']}" + (f" ({r[f'{v}_wrong_as']})" if r[f"{v}_wrong_as"] else ""))
            cells.append(f"{_signed(r[f'{v}_offset_right'])} / {_signed(r[f'{v}_offset_wrong'])}")
        lines.append("| " + " | ".join(cells) + " |")
    stem.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_csv(stem.with_suffix(".csv"), rows, list(rows[0]))
    atomic_write_text(stem.with_suffix(".md"), "\n".join(lines) + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("workdir")
    p.add_argument("out_stem")
    p.add_argument("--variants", default="SARM,ReWiND", help="comma-separated; the first gives the priors")
    a = p.parse_args(argv)
    workdir = Path(a.workdir)
    variants = [v for v in a.variants.split(",") if v]
    runs = collect(workdir)
    if not variants or variants[0] not in runs:
        raise SystemExit(f"{workdir}: no finished runs of {variants[:1]} (have {sorted(runs)})")
    first = min(runs[variants[0]])
    run_dir = next(d for d in (workdir / f"{variants[0]}_seed{first}", workdir / variants[0]) if d.is_dir())
    mode = runs[variants[0]][first]["holdout"].get("mode", "sparse")
    names, props = priors(run_dir, mode)
    result = breakdown(rollout_groups(workdir / "data" / "rollouts", names, props, mode), runs, variants)
    seeds = {v: len(runs[v]) for v in variants}
    write(result, variants, a.out_stem,
          [f"# Rollout errors against the oracle ({workdir})", "",
           f"commit {git_commit()}; {mode} priors of {run_dir.name}: "
           + ", ".join(f"{n} {x:.3f}" for n, x in zip(names, props))
           + "; seeds " + ", ".join(f"{v} {n}" for v, n in seeds.items())
           + "; offset = the variant's mean progress minus the oracle's, on the rollouts it got right / wrong"])
    print(Path(a.out_stem).with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
