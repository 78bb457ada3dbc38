r"""Fill a result table over several short GPU runs on machines that start empty.

  python -m experiments.campaign run TABLE [TABLE ...] --budget_s=540 [--out=DIR] [--workdir=DIR]
  python -m experiments.campaign merge ARCHIVE [ARCHIVE ...]
  python -m experiments.campaign status [TABLE]

`run` trains and evaluates the runs of TABLE (`TABLES` below: a sweep of experiments/sweeps.py
over a base, with its seeds) that `experiments/results/runs/<TABLE>/` does not hold yet,
generating the table's data first, within `--budget_s` seconds of wall time: the sweep runs
as a child process (its seeds packed into one computation per variant), and each run's small
result files (config, metrics, hold-out and rollout evaluations, training history) are packed
into `<out>/<TABLE>.tgz` as soon as the run finishes, with the log and the machine's
description, so a run cut off at its limit still returns what finished.  At the budget the
sweep is stopped.  SARM (VB) evaluates the SARM checkpoint of its seed, which is not brought
back: a VB run still to do is run with its SARM seed.  Several tables run one after the other
within the one budget; tables over the same base and base_arg read one generated data
directory (`<workdir>/data_<base>_<base_arg>`), so a machine generates the sets once.

`merge` unpacks returned archives into `experiments/results/runs/<TABLE>/<run>/` (a run
already there is kept) and regenerates `experiments/results/<TABLE>.{csv,md}` with
`experiments.tables.reward_table`; the next `run` skips the merged runs, so a table fills up
over several machines.  `status` lists what each table holds and still needs.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

from sarm_jax.data import rlds

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "experiments" / "results"
RUN_FILES = ("config.json", "metrics.json", "holdout_eval.json", "paced_eval.json", "rollout_eval.json",
             "train_history.json")
LOG_TAIL = 200_000  # bytes of the sweep's log kept in an archive


def _table(sweep: str, base_arg: str, seeds: int, reference: str, title: str) -> dict:
    return {"sweep": sweep, "base": "configs/sim_sarm.py", "base_arg": base_arg, "seeds": seeds,
            "reference": reference, "title": title}


# Each table: a sweep of experiments/sweeps.py over configs/sim_sarm.py and its reference arm.
TABLES = {
    # A few episodes and steps: the whole campaign path in a few CPU minutes.
    "table1_cube_lift_smoke": _table("table1", "smoke", 2, "SARM", "Table 1, cube-lift, smoke size"),
    "table1_cube_lift_pixels": _table("table1", "resolution=64", 5, "SARM", "Table 1, cube-lift, pixels"),
    "table1_unload_pixels": _table("table1", "unload", 5, "SARM", "Table 1, unload, pixels"),
    "recipe_cube_lift_pixels": _table("recipe", "resolution=64", 5, "SARM", "Training recipe, cube-lift, pixels"),
    "frame_gap_cube_lift_pixels": _table("frame_gap", "resolution=64", 3, "gap1", "Frame gap, cube-lift, pixels"),
    "layers_cube_lift_pixels": _table("layers", "resolution=64", 3, "layers4", "Layers, cube-lift, pixels"),
    "observation_steps_cube_lift_pixels": _table("observation_steps", "resolution=64", 3, "steps8",
                                                 "Observation steps, cube-lift, pixels"),
    "joint_state_cube_lift_pixels": _table("joint_state", "resolution=64", 3, "joint_state",
                                           "Joint state, cube-lift, pixels"),
}


class CampaignError(ValueError):
    pass


def _spec(name: str) -> dict:
    if name not in TABLES:
        raise CampaignError(f"unknown table {name!r}; tables: {sorted(TABLES)}")
    return TABLES[name]


def sweep_arg(name: str) -> str:
    t = _spec(name)
    return f"experiments/sweeps.py:{t['sweep']},base={t['base']},base_arg={t['base_arg']},seeds={t['seeds']}"


def planned_runs(name: str) -> list[tuple[str, dict]]:
    """(run name, overrides) of every run of the table, in the sweep's order."""
    from sarm_jax.configlib import load_config

    config = load_config(str(REPO / sweep_arg(name)))
    return [(v["name"], dict(v["overrides"])) for v in config.sweep]


def finished(name: str, root: Path = RESULTS) -> set[str]:
    """The runs of the table merged into `root/runs/<name>/` (with their metrics)."""
    d = root / "runs" / name
    return {p.name for p in d.iterdir() if (p / "metrics.json").exists()} if d.is_dir() else set()


def todo(name: str, root: Path = RESULTS) -> list[str]:
    """The runs still to do, plus the SARM run of each seed whose VB run is still to do (VB
    reads that checkpoint, which merged results do not keep)."""
    runs = planned_runs(name)
    done = finished(name, root)
    need = [r for r, _ in runs if r not in done]
    extra = set()
    for run, overrides in runs:
        source = overrides.get("eval.checkpoint", "")
        if run in need and source:
            extra.add(Path(source).name)
    return [r for r, _ in runs if r in need or r in extra]


def _machine() -> str:
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        gpu = ""
    return f"{gpu or 'no GPU'}; {os.cpu_count()} CPU cores"


def collapse_progress(text: bytes) -> bytes:
    """`text` with each line's carriage-return updates (progress bars) reduced to the last."""
    return b"\n".join(next((p for p in reversed(line.split(b"\r")) if p), b"") for line in text.split(b"\n"))


def pack(name: str, workdir: Path, archive: Path, meta: dict, log: Path | None) -> list[str]:
    """Writes `archive` (atomically) with the small files of every finished run under `workdir`,
    `meta` as campaign.json and the tail of `log`; returns the runs packed."""
    runs = sorted(p.name for p in workdir.iterdir() if (p / "metrics.json").exists()) if workdir.is_dir() else []
    tmp = archive.with_suffix(".tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        def add(arcname: str, data: bytes):
            info = tarfile.TarInfo(arcname)
            info.size, info.mtime = len(data), int(time.time())
            tar.addfile(info, io.BytesIO(data))
        add(f"{name}/campaign.json", json.dumps({**meta, "runs": runs}, indent=2).encode())
        if log is not None and log.exists():
            add(f"{name}/launch.log", collapse_progress(log.read_bytes())[-LOG_TAIL:])
        for run in runs:
            for f in RUN_FILES:
                if (workdir / run / f).exists():
                    add(f"{name}/{run}/{f}", (workdir / run / f).read_bytes())
    os.replace(tmp, archive)
    return runs


def run(name: str, budget_s: float, out: Path, workdir: Path, commit: str, extra: list[str],
        root: Path = RESULTS) -> list[str]:
    start = time.time()
    runs = todo(name, root)
    out.mkdir(parents=True, exist_ok=True)
    archive, log = out / f"{name}.tgz", out / f"{name}.log"
    meta = {"table": name, "sweep": sweep_arg(name), "commit": commit, "machine": _machine(), "todo": runs}
    if not runs:
        print(f"{name}: every run is merged already")
        return []
    print(f"{name}: {len(runs)} runs to do ({', '.join(runs)}) within {budget_s:.0f} s", flush=True)
    _share_data(name, workdir)
    cmd = [sys.executable, str(REPO / "launch.py"), f"--config={REPO / sweep_arg(name)}", f"--workdir={workdir}",
           f"--only={','.join(runs)}", *extra]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log, "ab") as f:
        child = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO, env=env, start_new_session=True)
    packed: list[str] = []
    ready: dict[str, float] = {}  # generated set -> seconds until it was complete
    try:
        while child.poll() is None and time.time() - start < budget_s:
            time.sleep(5)
            for d in sorted((workdir / "data").glob("*")) if (workdir / "data").is_dir() else ():
                if d.name not in ready and rlds.is_complete(d):
                    ready[d.name] = round(time.time() - start, 1)
                    print(f"  data/{d.name} ready at {ready[d.name]:.0f} s", flush=True)
            meta["data_ready_s"] = ready
            now = pack(name, workdir, archive, {**meta, "elapsed_s": time.time() - start}, log)
            for r in now:
                if r not in packed:
                    print(f"  {r} finished at {time.time() - start:.0f} s", flush=True)
            packed = now
    finally:
        if child.poll() is None:
            print(f"budget of {budget_s:.0f} s reached: stopping the sweep", flush=True)
            os.killpg(child.pid, signal.SIGTERM)
            try:
                child.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
        packed = pack(name, workdir, archive, {**meta, "elapsed_s": time.time() - start,
                                               "exit": child.returncode}, log)
    print(f"{name}: {len(packed)} runs in {archive} after {time.time() - start:.0f} s (sweep exit {child.returncode})")
    return packed


def _share_data(name: str, workdir: Path) -> None:
    """Points the table's `data/` (where its sweep generates the sets) at the directory shared by
    every table over the same base and base_arg, beside the table's workdir."""
    t = _spec(name)
    key = re.sub(r"[^A-Za-z0-9]+", "_", f"{Path(t['base']).stem}_{t['base_arg']}").strip("_")
    shared = workdir.parent / f"data_{key}"
    shared.mkdir(parents=True, exist_ok=True)
    link = workdir / "data"
    workdir.mkdir(parents=True, exist_ok=True)
    if not link.exists() and not link.is_symlink():
        link.symlink_to(shared.resolve(), target_is_directory=True)


def run_tables(names: list[str], budget_s: float, out: Path, root_workdir: Path, commit: str,
               extra: list[str]) -> dict[str, list[str]]:
    """`run` for each table in turn, each within what is left of the one budget (a table is not
    started with less than a minute left)."""
    start, done = time.time(), {}
    for name in names:
        left = budget_s - (time.time() - start)
        if left < 60:
            print(f"{name}: not started, {left:.0f} s of the budget left", flush=True)
            continue
        done[name] = run(name, left, out, root_workdir / name, commit, extra)
    return done


def merge(archives: list[Path], root: Path = RESULTS) -> list[str]:
    """Unpacks each archive's runs into `root/runs/<table>/<run>/` (a run already there is
    kept), each with `provenance.json` (commit, machine), and regenerates the tables they
    belong to; returns the tables regenerated."""
    from experiments.tables import reward_table

    tables = []
    for path in archives:
        with tarfile.open(path) as tar:
            files = {m.name: m for m in tar.getmembers() if m.isfile()}
            names = {n.split("/")[0] for n in files}
            name = names.pop() if len(names) == 1 else ""
            if name not in TABLES or f"{name}/campaign.json" not in files:
                raise CampaignError(f"{path}: not a campaign archive (one top folder named for a table of "
                                    f"{sorted(TABLES)}, holding campaign.json)")
            meta = json.loads(tar.extractfile(files[f"{name}/campaign.json"]).read())
            dest = root / "runs" / name
            for run in meta["runs"]:
                if (dest / run / "metrics.json").exists():
                    print(f"{name}/{run}: merged before, kept")
                    continue
                tmp = dest / f".{run}.partial"
                tmp.mkdir(parents=True, exist_ok=True)
                for f in RUN_FILES:
                    if f"{name}/{run}/{f}" in files:
                        (tmp / f).write_bytes(tar.extractfile(files[f"{name}/{run}/{f}"]).read())
                (tmp / "provenance.json").write_text(json.dumps({k: meta[k] for k in ("commit", "machine")}) + "\n")
                os.replace(tmp, dest / run)
                print(f"{name}/{run}: merged")
        if name not in tables:
            tables.append(name)
    for name in tables:
        t = TABLES[name]
        runs = root / "runs" / name
        origins = sorted({f"{p['machine']} at {p['commit']}" for p in
                          (json.loads(f.read_text()) for f in runs.glob("*/provenance.json"))})
        reward_table.main([str(runs), str(root / name), f"--title={t['title']}",
                           f"--device={'; '.join(origins)}", f"--reference={t['reference']}"])
    return tables


def status(names: list[str]) -> None:
    for name in names or sorted(TABLES):
        done, runs = finished(name), [r for r, _ in planned_runs(name)]
        print(f"{name}: {len([r for r in runs if r in done])}/{len(runs)} runs merged; to do: "
              f"{', '.join(r for r in runs if r not in done) or 'none'}")


def _commit() -> str:
    r = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() or "unknown"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("tables", nargs="+")
    r.add_argument("--budget_s", type=float, default=540)
    r.add_argument("--out", default=os.environ.get("OUT", "/tmp/campaign_out"))
    r.add_argument("--workdir", default="/tmp/campaign")
    r.add_argument("--commit", default="", help="the commit being run (default: git's HEAD here)")
    m = sub.add_parser("merge")
    m.add_argument("archives", nargs="+")
    s = sub.add_parser("status")
    s.add_argument("tables", nargs="*")
    a, extra = p.parse_known_args(argv)
    if extra and a.command != "run":
        p.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        if a.command == "run":
            for t in a.tables:
                _spec(t)
            run_tables(a.tables, a.budget_s, Path(a.out), Path(a.workdir), a.commit or _commit(), extra)
        elif a.command == "merge":
            merge([Path(x) for x in a.archives])
        else:
            status(a.tables)
    except CampaignError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
