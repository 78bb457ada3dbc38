"""Job: generate the configured datasets if missing, then train and evaluate the reward model.

A dataset entry of `config.data.datasets` with a `generator` is produced by this job when its
path holds no finished dataset (`path` empty: `<workdir>/data/<name>`), resumably.  Generators:

  synthetic   `sarm_jax.data.synthetic` episodes: pixels and joint state show the task state,
              durations vary, a fraction of annotations is defective (settings in `generate`).
"""

from __future__ import annotations

from pathlib import Path

import ml_collections

from sarm_jax.configlib import ConfigError
from sarm_jax.data import rlds
from sarm_jax.data.synthetic import synthetic_episodes, synthetic_records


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


GENERATORS = {"synthetic": _generate_synthetic}


def prepare_datasets(config, workdir: Path) -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict(config.to_dict())
    for i, name in enumerate(config.data.datasets.keys()):
        entry = config.data.datasets[name]
        generator = entry.get("generator", "")
        if not generator:
            continue
        if generator not in GENERATORS:
            raise ConfigError(f"dataset {name!r}: unknown generator {generator!r}; expected one of {sorted(GENERATORS)}")
        path = Path(entry.path).expanduser() if entry.path else workdir / "data" / name
        if not (path / rlds.INDEX_FILE).exists():
            print(f"generating dataset {name!r} ({generator}) into {path}")
            GENERATORS[generator](entry, name, path, config.seed * 1000 + i)
        entry.path = str(path)
    return config


def run(config, workdir: str) -> dict[str, float]:
    from sarm_jax.train import train_and_evaluate

    return train_and_evaluate(prepare_datasets(config, Path(workdir)), workdir)
