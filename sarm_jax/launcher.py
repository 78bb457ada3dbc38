"""What `launch.py` does, importable: run a config's job, or every variant of its sweep.

A config names its functions as "package.module:function": `job(config, workdir)`, and where
it has them `packed_job(configs, workdirs)` (below), `check_workdir(config, workdir)` (run
before the workdir is written: refuses a missing input or a workdir the job cannot resume) and
`output_dirs(config, workdir)` (directories outside the workdir that the job writes to).

A config may declare `sweep`: a list of `{"name": str, "overrides": {"dotted.key": value}}`,
and `summary_columns`: the metrics that lead the summary table.
Each variant runs into `workdir/<name>/` with the overrides applied; a variant whose
`metrics.json` exists is not run again, so an interrupted sweep resumes.  The final metrics of
every variant are tabulated in `workdir/summary.csv` and `workdir/summary.md`.  Variants whose
configs name a `packed_job` and differ only in their seed (a sweep's `seeds=N`) run together,
as one call of that job (`run_jobs_together`), each still into its own directory.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import traceback
from pathlib import Path
from typing import Any, Sequence

import ml_collections

from sarm_jax import config_checks, configlib
from sarm_jax.fileio import atomic_write_csv, atomic_write_json, atomic_write_text

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.json"
_VARIANT_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")

# Errors that mean bad user input (a config, a dataset, an annotation file, a checkpoint) or a
# machine setup the user can fix; their messages name the field, file or episode, so
# `launch.py` prints them as one line.  Named, not imported, so launching stays light: an
# error of a module that was never imported cannot have been raised.
USER_ERRORS = (
    "sarm_jax.configlib:ConfigError",
    "sarm_jax.configlib:MissingDataError",
    "sarm_jax.data.annotations:AnnotationError",
    "sarm_jax.data.embeddings:EmbeddingCacheError",
    "sarm_jax.data.episode:EpisodeError",
    "sarm_jax.data.example_wire:WireError",
    "sarm_jax.data.frame_store:FrameStoreError",
    "sarm_jax.data.lerobot:LeRobotError",
    "sarm_jax.data.lerobot_progress:ProgressExportError",
    "sarm_jax.data.rlds:DatasetError",
    "sarm_jax.data.sampling:SamplerError",
    "sarm_jax.data.video:VideoError",
    "sarm_jax.envs.generate:GeneratorError",
    "sarm_jax.envs.render:RenderError",
    "sarm_jax.models.clip:CLIPError",
    "sarm_jax.policy.data:PolicyDataError",
    "sarm_jax.policy.rollouts:PolicyRolloutError",
    # A diverged policy loss: the message names the step and the settings to change.
    "sarm_jax.policy.train:PolicyTrainingError",
    "sarm_jax.reward.evaluators.rollouts:EvaluationError",
    "sarm_jax.reward.train:TrainingError",
)


def is_user_error(error: BaseException) -> bool:
    """Whether `error` is one of `USER_ERRORS` (a message for the user, not a bug report)."""
    for spec in USER_ERRORS:
        module, _, name = spec.partition(":")
        cls = getattr(sys.modules.get(module), name, None)
        if isinstance(cls, type) and isinstance(error, cls):
            return True
    return False


def write_config(config: ml_collections.ConfigDict, workdir: Path) -> None:
    atomic_write_text(workdir / CONFIG_FILE, config.to_json_best_effort(indent=2, sort_keys=True) + "\n")


def check_workdir_path(workdir: Path) -> None:
    """Refuses a workdir that is, or lies under, an existing file (mkdir would raise an OSError)."""
    for path in (workdir, *workdir.parents):
        if path.exists():
            if not path.is_dir():
                where = "is a file" if path == workdir else f"lies under {path}, a file"
                raise configlib.ConfigError(f"workdir {workdir} {where}; expected a directory (or a new path)")
            return


def _prepare(config: ml_collections.ConfigDict, workdir: Path, config_name: str):
    """Checks a job's config, inputs and workdir, then creates the workdir with its config.json;
    returns the job function.  The config's values are range-checked, its data paths, inputs and
    job resolved, before the workdir is created, so a bad config leaves nothing behind."""
    check_workdir_path(workdir)
    config_checks.check_config(config)
    configlib.check_data_paths(config, config_name)
    job = configlib.resolve_job(config.job)
    # A job that reads files the user names (checkpoints, label files) or resumes from
    # checkpoints names its check: a typo, or a workdir it cannot resume, is reported before
    # data generation or training, and before the workdir exists.
    if config.get("check_workdir", ""):
        configlib.resolve_job(config.check_workdir, "check_workdir")(config, workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    write_config(config, workdir)
    return job


def _plain_metrics(metrics) -> dict:
    return {k: (v.item() if hasattr(v, "item") else v) for k, v in dict(metrics or {}).items()}


def run_job(config: ml_collections.ConfigDict, workdir: str | Path, config_name: str = "this config") -> dict:
    """Runs `config.job` into `workdir`; returns its final metrics (also in metrics.json)."""
    workdir = Path(workdir)
    job = _prepare(config, workdir, config_name)
    metrics = _plain_metrics(job(config, str(workdir)))
    atomic_write_json(workdir / METRICS_FILE, metrics)
    return metrics


def run_stage(config: ml_collections.ConfigDict, workdir: Path) -> dict:
    """One stage of a staged job (a config of `stages`, e.g. configs/table3.py): `run_job` into
    `workdir`, unless its metrics.json says it is done; returns its final metrics."""
    if (workdir / METRICS_FILE).exists():
        return json.loads((workdir / METRICS_FILE).read_text())
    print(f"== {workdir}")
    return run_job(config, workdir)


def run_jobs_together(configs: Sequence[ml_collections.ConfigDict], workdirs: Sequence[Path],
                      config_names: Sequence[str]) -> list[dict]:
    """Runs configs that differ only in their seed through their `packed_job` (one process, one
    computation), each into its workdir as `run_job` would; returns the metrics of each."""
    for c, w, n in zip(configs, workdirs, config_names):
        _prepare(c, Path(w), n)
    job = configlib.resolve_job(configs[0].packed_job)
    results = [_plain_metrics(m) for m in job(list(configs), [str(w) for w in workdirs])]
    for w, metrics in zip(workdirs, results):
        atomic_write_json(Path(w) / METRICS_FILE, metrics)
    return results


def packs(variants: Sequence[tuple[str, ml_collections.ConfigDict]]) -> list[list[int]]:
    """Indices of `variants` grouped into the runs made together: configs with a `packed_job`
    that differ only in their seed form one group (in the order of their first member); every
    other variant runs alone."""
    groups: dict[str, list[int]] = {}
    out: list[list[int]] = []
    for i, (_, cfg) in enumerate(variants):
        if not cfg.get("packed_job", ""):
            out.append([i])
            continue
        key = json.dumps({**cfg.to_dict(), "seed": None}, sort_keys=True, default=str)
        if key not in groups:
            groups[key] = []
            out.append(groups[key])
        groups[key].append(i)
    return out


def sweep_variants(config: ml_collections.ConfigDict) -> list[tuple[str, ml_collections.ConfigDict]]:
    """The configs of a sweep, each with its overrides applied and its own `sweep` emptied."""
    variants = list(config.get("sweep", None) or [])
    base = ml_collections.ConfigDict(config.to_dict())
    base.sweep = []
    if "summary_columns" in base:
        del base["summary_columns"]
    out, seen = [], set()
    for i, variant in enumerate(variants):
        if not isinstance(variant, dict) or set(variant) - {"name", "overrides"} or "name" not in variant:
            raise configlib.ConfigError(
                f"sweep entry {i} must be a dict with 'name' and 'overrides', got {variant!r}"
            )
        name = variant["name"]
        if not isinstance(name, str) or not _VARIANT_NAME.match(name):
            raise configlib.ConfigError(f"sweep entry {i}: name {name!r} must be letters, digits, '_', '-', '.'")
        if name in seen:
            raise configlib.ConfigError(f"sweep names variant {name!r} twice")
        seen.add(name)
        try:
            cfg = configlib.apply_overrides(base, dict(variant.get("overrides") or {}))
        except configlib.ConfigError as e:
            raise configlib.ConfigError(f"sweep variant {name!r}: {e}") from None
        out.append((name, cfg))
    return out


def run_sweep(
    config: ml_collections.ConfigDict, workdir: str | Path, only: Sequence[str] | None = None,
    config_name: str = "this config",
) -> list[dict[str, Any]]:
    """Runs the sweep's variants (those in `only`, if given) into `workdir/<variant>/`.

    Every selected variant's values are range-checked before the workdir is created or any
    variant runs, so a typo in the last variant does not surface after hours of the first.
    """
    workdir = Path(workdir)
    variants = sweep_variants(config)
    names = [n for n, _ in variants]
    unknown = sorted(set(only or ()) - set(names))
    if unknown:
        raise configlib.ConfigError(f"--only names variants {unknown} that the sweep lacks; it has {names}")
    errors = [f"sweep variant {name!r}: {'; '.join(errs)}" for name, cfg in variants
              if (not only or name in only) and (errs := config_checks.range_errors(cfg))]
    if errors:
        raise configlib.ConfigError("; ".join(errors))
    check_workdir_path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    write_config(config, workdir)
    selected = [(n, c) for n, c in variants if not only or n in only]
    rows: dict[str, dict] = {}
    todo = []
    for name, cfg in selected:
        done = workdir / name / METRICS_FILE
        if done.exists():
            print(f"sweep variant {name}: already done, reading {done}")
            rows[name] = {"variant": name, "status": "ok", **json.loads(done.read_text())}
        else:
            todo.append((name, cfg))
    for group in packs(todo):
        names = [todo[i][0] for i in group]
        cfgs = [todo[i][1] for i in group]
        print(f"sweep variant{'s' if len(names) > 1 else ''} {', '.join(names)} -> "
              f"{', '.join(str(workdir / n) for n in names)}", flush=True)
        try:
            if len(group) == 1:
                results = [run_job(cfgs[0], workdir / names[0], f"{config_name} (variant {names[0]})")]
            else:
                results = run_jobs_together(cfgs, [workdir / n for n in names],
                                            [f"{config_name} (variant {n})" for n in names])
            rows.update({n: {"variant": n, "status": "ok", **m} for n, m in zip(names, results)})
        except configlib.MissingDataError:
            raise
        except Exception as e:  # one failed variant must not lose the others' results
            logging.error("sweep variant(s) %s failed:\n%s", ", ".join(names), traceback.format_exc())
            rows.update({n: {"variant": n, "status": f"failed: {type(e).__name__}: {e}"} for n in names})
    rows = [rows[n] for n, _ in selected]
    write_summary(rows, workdir, tuple(config.get("summary_columns", ()) or ()))
    return rows


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return "" if value is None else str(value)


def write_summary(rows: list[dict[str, Any]], workdir: Path, first: Sequence[str] = ()) -> None:
    """summary.csv and summary.md: one row per variant; `first` columns lead, the rest follow."""
    columns = ["variant", "status"] + [c for c in first if any(c in r for r in rows)]
    for row in rows:
        columns += [k for k in row if k not in columns]
    atomic_write_csv(workdir / "summary.csv", ({c: _cell(row.get(c)) for c in columns} for row in rows), columns)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(c)).replace("|", "\\|") for c in columns) + " |")
    atomic_write_text(workdir / "summary.md", "\n".join(lines) + "\n")


def output_dirs(config: ml_collections.ConfigDict, workdir: str | Path) -> list[Path]:
    """The directories a finished run's outputs are in: the workdir, and those a job writes
    beside its inputs (the function the config names as `output_dirs`, e.g. labels beside a
    dataset)."""
    workdir = Path(workdir)
    if config.get("sweep", None) or not config.get("output_dirs", ""):
        return [workdir]
    more = configlib.resolve_job(config.output_dirs, "output_dirs")
    return [workdir, *(Path(p) for p in more(config, workdir))]


def _checkpoint_steps(directory: Path) -> list[int]:
    # Orbax names a finished step's directory by the bare number; in-progress saves carry a suffix.
    return [int(p.name) for p in directory.iterdir() if p.name.isdigit() and p.is_dir()]


def interrupted_message(workdir: str | Path) -> str:
    """What Ctrl-C prints: the step of the latest checkpoint of the run in progress (the most
    recently written `checkpoints/` at most three levels under `workdir`, which covers a sweep's
    variants and table3's stages), from which rerunning the same command resumes."""
    workdir = Path(workdir)
    found = [d for depth in range(4) for d in workdir.glob("/".join(["*"] * depth + ["checkpoints"]))
             if d.is_dir() and _checkpoint_steps(d)]
    if not found:
        return "interrupted before the first checkpoint; rerun the same command to resume"
    latest = max(found, key=lambda d: max((d / str(s)).stat().st_mtime for s in _checkpoint_steps(d)))
    step = max(_checkpoint_steps(latest))
    return f"interrupted at step {step}; rerun the same command to resume (latest checkpoint: {latest / str(step)})"


def run(config: ml_collections.ConfigDict, workdir: str | Path, only: Sequence[str] | None = None,
        config_name: str = "this config"):
    """Entry point: a sweep if the config declares one, else a single job."""
    if config.get("sweep", None):
        return run_sweep(config, workdir, only, config_name)
    if only:
        raise configlib.ConfigError("--only selects sweep variants, but this config declares no sweep")
    return run_job(config, workdir, config_name)
