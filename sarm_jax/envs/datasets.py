"""The datasets a config's entries generate when missing: an entry (`{path, generator,
generate}`, e.g. one of `config.data.datasets`) with a `generator` is written into its path when
that path holds no finished dataset, resumably.  Generators:

  synthetic            `sarm_jax.data.synthetic` episodes: pixels and joint state show the task
                       state, durations vary, a fraction of annotations is defective.
  synthetic_rollouts   unannotated SE / PSE / FE rollouts (`eval.rollouts`), tagged by outcome.
  sim                  one set of the MJX tasks' scripted demonstrations or rollouts
                       (`sarm_jax.envs.generate`; see configs/sim_sarm.py).
"""

from __future__ import annotations

import time
from pathlib import Path

import ml_collections

from sarm_jax.configlib import ConfigError
from sarm_jax.data import rlds, store_lock
from sarm_jax.data.synthetic import synthetic_episodes, synthetic_records
from sarm_jax.fileio import under


def _generate_synthetic(entry, name: str, path: Path, seed: int) -> None:
    g = entry.generate
    protocol = entry.protocol
    records = synthetic_records(
        g.num_episodes, g.subtasks, g.portions, protocol_name=protocol, task=g.task, fps=g.fps,
        mean_seconds=g.mean_seconds, defect_rate=g.defect_rate, seed=seed, id_prefix=f"{name}_",
    )
    with rlds.DatasetWriter(path, name=name, protocols={protocol: list(g.subtasks)}, resume=True) as writer:
        for ep in synthetic_episodes(records, image_size=g.image_size, fps=g.fps, seed=seed):
            if ep.episode_id not in writer:
                writer.add(ep)


def _generate_synthetic_rollouts(entry, name: str, path: Path, seed: int) -> None:
    from sarm_jax.data.synthetic import synthetic_rollouts

    g = entry.generate
    with rlds.DatasetWriter(path, name=name, holdout_fraction=0.0, resume=True) as writer:
        for ep in synthetic_rollouts(g.per_class, g.num_stages, task=g.task, image_size=g.image_size, fps=g.fps,
                                     mean_seconds=g.mean_seconds, seed=seed):
            if ep.episode_id not in writer:
                writer.add(ep)


def _generate_sim(entry, name: str, path: Path, seed: int) -> None:
    """One set of `sarm_jax.envs.generate` (the fields of configs/make_sim_dataset.py's sets)."""
    from tqdm import tqdm

    from sarm_jax.envs.generate import generate_set

    g = entry.generate
    settings = ml_collections.ConfigDict({k: g[k] for k in (
        "seed", "resolution", "cameras", "image_format", "batch_size", "sim_threads", "render_processes")})
    spec = ml_collections.ConfigDict({k: g[k] for k in (
        "task", "episodes", "profiles", "protocols", "annotate", "failures", "env")})
    spec.name = path.name  # the set's directory is <root>/<name>
    with tqdm(total=int(spec.episodes), desc=f"generating {name}", unit="ep") as bar:
        return generate_set(settings, spec, path.parent, progress=bar)


GENERATORS = {"synthetic": _generate_synthetic, "synthetic_rollouts": _generate_synthetic_rollouts,
              "sim": _generate_sim}


def generated_path(entry, name: str, workdir: Path) -> Path:
    """Where a generated entry's dataset lives: its `path` (default data/<name>), a relative
    one under `workdir` (a sweep's variants share "../data/x")."""
    return under(workdir, entry.path or Path("data") / name)


def generate_if_missing(entry, name: str, path: Path, seed: int) -> dict | None:
    """Writes `entry`'s dataset into `path` unless a finished one is there; returns the
    generator's statistics (the sim generator's timings and counts), if it ran."""
    generator = entry.generator
    if generator not in GENERATORS:
        raise ConfigError(f"dataset {name!r}: unknown generator {generator!r}; expected one of {sorted(GENERATORS)}")
    # Runs of a sweep share a generated dataset: one generates it, the others wait and use it.
    with store_lock.exclusive(path, "the dataset"):
        if rlds.is_complete(path):
            return None
        print(f"generating dataset {name!r} ({generator}) into {path}")
        t0 = time.perf_counter()
        stats = GENERATORS[generator](entry, name, path, seed)
        timings = "".join(f", {k.rsplit('/', 1)[-1]} {v:.1f}" for k, v in (stats or {}).items() if k.endswith("_s"))
        print(f"dataset {name!r} generated in {time.perf_counter() - t0:.1f} s{timings}", flush=True)
        return stats


def prepare_dataset(entry, name: str, workdir: Path, seed: int) -> str:
    """The path a job reads `entry`'s dataset from: a generated entry's absolute path, its
    dataset written first if missing; any other entry's own `path`."""
    if not entry.get("generator", ""):
        return entry.path
    path = generated_path(entry, name, Path(workdir))
    generate_if_missing(entry, name, path, seed)
    return str(path)
