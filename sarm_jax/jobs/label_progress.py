"""Job: label every frame of one or more datasets with a trained reward model's progress (RA-BC).

Several datasets in one run (`config.dataset` comma-separated, e.g. a sparse and a dense one)
share the model and the loaded frozen encoder; with `output` set, each dataset's labels go to
<output>/<dataset directory name>/.  Relative paths (`checkpoint`, `dataset`, `output`,
`lerobot_root`) are under the workdir, as the reward and policy trainers take theirs, so that a
staged config (configs/table3.py) names a sibling stage's outputs.  The label files are
described in `sarm_jax.data.progress`.
"""

from __future__ import annotations

from pathlib import Path

from sarm_jax.configlib import ConfigError
from sarm_jax.data.progress import read_progress
from sarm_jax.fileio import under
from sarm_jax.reward.data import load_frozen_encoder
from sarm_jax.reward.labelling import label_dataset
from sarm_jax.reward.model import RewardModel, checkpoint_directory


def _datasets(config, workdir) -> list[Path]:
    return [under(workdir, d.strip()) for d in str(config.dataset).split(",") if d.strip()]


def check_workdir(config, workdir) -> None:
    """The launcher's input check: the settings, the checkpoint and every dataset directory,
    before the workdir is created."""
    _check_settings(config, workdir)
    checkpoint_directory(under(workdir, config.checkpoint))
    for d in _datasets(config, workdir):
        if not d.is_dir():
            raise ConfigError(f"dataset {d}: no such directory; expected a dataset directory of this project "
                              "(configs/import_lerobot.py converts a LeRobot dataset)")


def _check_settings(config, workdir) -> None:
    datasets = _datasets(config, workdir)
    if not config.checkpoint or not datasets:
        raise ConfigError("set --config.checkpoint=<training workdir> and --config.dataset=<dataset directory>"
                          " (several: comma-separated)")
    names = [d.name for d in datasets]
    if config.output and len(datasets) > 1 and len(set(names)) < len(names):
        raise ConfigError(f"datasets {[str(d) for d in datasets]} share directory names, so their labels would "
                          f"collide under output={config.output!r}: leave output empty (labels go beside each "
                          "dataset)")
    if config.lerobot_root not in ("", "auto") and len(datasets) > 1:
        raise ConfigError("lerobot_root names one LeRobot dataset but several datasets are labelled; use"
                          " lerobot_root=auto (each dataset's recorded import source)")


def output_dirs(config, workdir) -> list[Path]:
    """Where the labels go (the launcher prints it when the job ends)."""
    if config.output:
        return [under(workdir, config.output)]
    return [d / "progress" for d in _datasets(config, workdir)]


def run(config, workdir: str) -> dict[str, float]:
    _check_settings(config, workdir)
    datasets = _datasets(config, workdir)
    names = [d.name for d in datasets]
    checkpoint = under(workdir, config.checkpoint)
    model, learner = RewardModel.from_checkpoint(checkpoint)
    # One model and one loaded encoder for every dataset of the run.
    encoder = load_frozen_encoder(model.config) if model.config.encoder.kind == "clip" else None
    metrics: dict[str, float] = {}
    for d, base in zip(datasets, names):
        output = str(under(workdir, config.output)) if config.output else None
        if output and len(datasets) > 1:
            output = str(Path(output) / base)
        path = label_dataset(model, learner, d, name=config.name, output=output, batch_size=config.batch_size,
                             smoothing_window=config.smoothing_window, encoder=encoder)
        prefix = f"{base}/" if len(datasets) > 1 else ""
        z = read_progress(path)
        keys = [k for k in z if k.startswith("progress")]
        metrics |= {f"{prefix}mean_{k}": float(z[k].mean()) for k in keys}
        metrics[f"{prefix}frames"] = float(z["offsets"][-1])
        if config.lerobot_root:
            # LeRobot's own RA-BC reads this file (sarm_jax.data.lerobot_progress).
            from sarm_jax.data.lerobot_progress import source_root, write_lerobot_scores, write_sarm_progress

            root = source_root(d) if config.lerobot_root == "auto" else under(workdir, config.lerobot_root)
            out = write_sarm_progress(path, root, reward_model_path=str(config.checkpoint))
            print(f"LeRobot progress file -> {out}")
            out = write_lerobot_scores(path, root, name=config.name, reward_model_path=str(config.checkpoint))
            print(f"LeRobot scores '{config.name}' -> {out}")
    return metrics
