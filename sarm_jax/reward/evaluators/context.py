"""What every evaluator of a trained reward model receives, and the brightness-perturbed data
copies of SARM (VB).

An evaluator is a function `(EvalContext) -> dict` of flat metrics; `config.evals` names the
ones a run uses, in order (`sarm_jax.reward.evaluators.evaluate`).  With `eval.brightness` > 0
each evaluator runs on copies of its episodes whose frames' brightness is perturbed (`vb_copy`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from sarm_jax.reward.data import RewardData
from sarm_jax.reward.model import RewardModel


@dataclasses.dataclass
class EvalContext:
    config: Any
    model: RewardModel
    data: RewardData
    learner: Any
    workdir: Path

    @property
    def mode(self) -> str:
        """The head two-scheme models are evaluated through ("sparse", as in the paper)."""
        return self.config.eval.mode

    @property
    def vb(self) -> bool:
        return float(self.config.eval.brightness) > 0

    @property
    def num_plots(self) -> int:
        return int(self.config.eval.num_plots)


def vb_copy(config, data: RewardData, name: str, source_name: str, episode_ids, workdir: Path) -> str:
    """A brightness-perturbed copy of some episodes of a dataset; returns the new store's name."""
    from sarm_jax.data.perturb import brightness_copy
    from sarm_jax.data.rlds import EpisodeDataset
    from sarm_jax.reward.data import add_eval_dataset

    src = EpisodeDataset.open(dataset_path(config, source_name), quiet=True)
    wanted = set(episode_ids)
    idx = [i for i, e in enumerate(src.episode_ids) if e in wanted]
    path = brightness_copy(src, workdir / "vb_data" / name, max_delta=float(config.eval.brightness),
                           seed=config.seed, episodes=idx, name=name)
    add_eval_dataset(config, data, name, path)
    return name


def dataset_path(config, name: str) -> Path:
    if name in ("rollouts", "paced"):
        return Path(config.eval[name].path).expanduser()
    return Path(config.data.datasets[name].path).expanduser()
