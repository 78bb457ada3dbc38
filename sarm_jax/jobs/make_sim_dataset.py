"""Job: the simulated datasets of configs/make_sim_dataset.py, every set of `config.sets`
written under the workdir (resumably; see `sarm_jax.envs.generate.generate_set`)."""

from __future__ import annotations

import pathlib
import time
from typing import Any

import ml_collections

from sarm_jax.envs.generate import GeneratorError, generate_set


def run(config: ml_collections.ConfigDict, workdir: str) -> dict[str, float]:
    """Writes every set of `config.sets` under `workdir`; per-set counts and timings."""
    from tqdm import tqdm

    root = pathlib.Path(workdir)
    root.mkdir(parents=True, exist_ok=True)
    sets = list(config.sets)
    names = [s.name for s in sets]
    if len(set(names)) != len(names):
        raise GeneratorError(f"config.sets has duplicate set names: {names}")
    metrics: dict[str, Any] = {}
    t0 = time.perf_counter()
    with tqdm(total=sum(int(s.episodes) for s in sets), desc="episodes", unit="ep") as bar:
        for spec in sets:
            bar.set_postfix_str(spec.name)
            m = generate_set(config, spec, root, progress=bar)
            if f"{spec.name}/skipped" in m:
                bar.update(int(spec.episodes))
            metrics.update(m)
    metrics["total_s"] = time.perf_counter() - t0
    return metrics
