"""Job: generate the policy's dataset if missing (`data.generator`, as the reward job does), then
train the diffusion policy by BC or RA-BC and evaluate it in MJX (`sarm_jax.policy.train`);
`run_many` trains several runs of one dataset together (`train_and_evaluate_many`)."""

from __future__ import annotations

from pathlib import Path

import ml_collections

from sarm_jax.jobs.train_reward import prepare_dataset
from sarm_jax.policy.train import check_workdir  # noqa: F401  (the launcher's resume check)
from sarm_jax.policy.train import label_path


def check_inputs(config, workdir) -> None:
    """The launcher's input check: RA-BC's label file exists, before the data is generated."""
    label_path(config, Path(workdir))


def run(config, workdir: str) -> dict[str, float]:
    from sarm_jax.policy.train import train_and_evaluate  # noqa: PLC0415

    config = ml_collections.ConfigDict(config.to_dict())
    prepare_dataset(config.data, "policy_data", Path(workdir), int(config.seed) * 1000 + 7)
    return train_and_evaluate(config, workdir)


def run_many(configs, workdirs) -> list[dict[str, float]]:
    """`run` for configs that differ only in seed and per-sample weighting, trained as one pack."""
    from sarm_jax.policy.train import train_and_evaluate_many  # noqa: PLC0415

    configs = [ml_collections.ConfigDict(c.to_dict()) for c in configs]
    for c, w in zip(configs, workdirs):
        prepare_dataset(c.data, "policy_data", Path(w), int(c.seed) * 1000 + 7)
    return train_and_evaluate_many(configs, workdirs)
