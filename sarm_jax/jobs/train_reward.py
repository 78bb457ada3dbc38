"""Job: generate the configured datasets if missing, then train and evaluate the reward model.

A dataset entry of `config.data.datasets` with a `generator` is produced by this job when its
path holds no finished dataset (`path` empty: `<workdir>/data/<name>`), resumably.  Generators:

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
from sarm_jax.reward.evaluators import DEFAULT_EVALS
from sarm_jax.reward.compat import check_workdir  # noqa: F401  (the launcher's resume check)
from sarm_jax.reward.model import checkpoint_directory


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
    from sarm_jax.envs.generate import generate_set

    g = ml_collections.ConfigDict(entry.generate.to_dict())
    settings = ml_collections.ConfigDict({k: g[k] for k in (
        "seed", "resolution", "cameras", "image_format", "batch_size", "sim_threads", "render_processes")})
    spec = ml_collections.ConfigDict({k: g[k] for k in (
        "task", "episodes", "profiles", "protocols", "annotate", "failures", "env")})
    spec.name = path.name  # the set's directory is <root>/<name>
    from tqdm import tqdm

    with tqdm(total=int(spec.episodes), desc=f"generating {name}", unit="ep") as bar:
        return generate_set(settings, spec, path.parent, progress=bar)


GENERATORS = {"synthetic": _generate_synthetic, "synthetic_rollouts": _generate_synthetic_rollouts,
              "sim": _generate_sim}


def prepare_dataset(entry, name: str, workdir: Path, seed: int) -> dict | None:
    """Generates `entry`'s dataset when it has a `generator` and its path holds no finished
    dataset; sets `entry.path` to the absolute path (relative paths are under `workdir`).
    Returns the generator's statistics (the sim generator's timings and counts), if any."""
    generator = entry.get("generator", "")
    if not generator:
        return None
    if generator not in GENERATORS:
        raise ConfigError(f"dataset {name!r}: unknown generator {generator!r}; expected one of {sorted(GENERATORS)}")
    # A generated dataset's relative path is relative to the workdir (a sweep shares "../data/x").
    path = Path(entry.path).expanduser() if entry.path else Path("data") / name
    path = path if path.is_absolute() else (workdir / path).resolve()
    stats = None
    # Runs of a sweep share a generated dataset: one generates it, the others wait and use it.
    with store_lock.exclusive(path, "the dataset"):
        if not rlds.is_complete(path):
            print(f"generating dataset {name!r} ({generator}) into {path}")
            t0 = time.perf_counter()
            stats = GENERATORS[generator](entry, name, path, seed)
            timings = "".join(f", {k.rsplit('/', 1)[-1]} {v:.1f}" for k, v in (stats or {}).items() if k.endswith("_s"))
            print(f"dataset {name!r} generated in {time.perf_counter() - t0:.1f} s{timings}", flush=True)
    entry.path = str(path)
    return stats


def prepare_datasets(config, workdir: Path) -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict(config.to_dict())
    for i, name in enumerate(config.data.datasets.keys()):
        prepare_dataset(config.data.datasets[name], name, workdir, config.seed * 1000 + i)
    # An evaluation set is made only for a run whose evaluators read it.
    evals = tuple(config.get("evals", DEFAULT_EVALS))
    for name, evaluator, offset in (("rollouts", "rollouts", 999), ("paced", "paced_demo_mse", 998)):
        entry = config.get("eval", {}).get(name, None)
        if entry is not None and evaluator in evals:
            prepare_dataset(entry, name, workdir, config.seed * 1000 + offset)
    return config


def check_inputs(config, workdir) -> None:
    """The launcher's input check: a model to evaluate (`eval.checkpoint`, relative to the
    workdir) holds a finished checkpoint, before any dataset is generated."""
    source = config.get("eval", {}).get("checkpoint", "")
    if source:
        source = Path(source).expanduser()
        try:
            checkpoint_directory(source if source.is_absolute() else (Path(workdir) / source).resolve())
        except ConfigError as e:
            raise ConfigError(f"eval.checkpoint: {e}") from None


def run(config, workdir: str) -> dict[str, float]:
    from sarm_jax.reward.train import train_and_evaluate

    return train_and_evaluate(prepare_datasets(config, Path(workdir)), workdir)


def run_seeds(configs, workdirs) -> list[dict[str, float]]:
    """`run` for configs that differ only in their seed, trained together (one vmapped step)."""
    from sarm_jax.reward.train import train_and_evaluate_seeds

    prepared = [prepare_datasets(c, Path(w)) for c, w in zip(configs, workdirs)]
    return train_and_evaluate_seeds(prepared, workdirs)
