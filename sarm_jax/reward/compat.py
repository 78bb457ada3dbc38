"""Whether a trained reward model fits a run: resuming its workdir, or labelling/evaluating data.

A workdir's `checkpoints/model_metadata.json` (`RewardModel.metadata`) records the config and
the input shapes the model was built for.  A run that resumes the workdir must build the same
model on the same kind of inputs, or orbax fails deep inside the restore (after the run has
overwritten the metadata, leaving a workdir nothing can read).  `check_workdir` compares the
two before anything is written and names every differing field in one `ConfigError`.

The fields compared (`COMPARED`) are those that define the model and what it is trained on:
the model, data, window and encoder sections, the protocols and the seed.  Where the data and
caches live and whether they are held on the accelerator may change (`RESUMABLE`), and so may
everything outside those sections: how long and how often the run trains, logs, evaluates and
checkpoints, the optimizer's settings (the non-finite-loss stop asks for a lower learning rate
on resume), what is evaluated.

Labelling and evaluating from a checkpoint feed a model inputs from a dataset it was not
trained on: `check_dataset` compares the dataset's joint-state size, cameras, protocols and
tasks with the model's, naming the dataset and each field.
"""

from __future__ import annotations

import fnmatch
import json
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from sarm_jax.configlib import ConfigError

# Top-level config keys compared on resume, and dotted keys below them (fnmatch patterns; a
# key also covers everything below it) that may still change.
COMPARED = ("seed", "protocols", "model", "data", "window", "encoder")
RESUMABLE = ("data.cache_dir", "data.device_memory_fraction", "data.datasets.*.path", "data.datasets.*.generator", "data.datasets.*.generate")


def _plain(value: Any) -> Any:
    """`value` as its JSON form (tuples as lists, numpy as Python), as metadata stores it."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist()))


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _resumable(key: str) -> bool:
    return any(fnmatch.fnmatchcase(key, p) or fnmatch.fnmatchcase(key, p + ".*") for p in RESUMABLE)


class _NotSet:
    def __repr__(self) -> str:
        return "(not set)"


_ABSENT = _NotSet()


def config_differences(stored: Mapping, run: Mapping, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, checkpoint value, this run's value) for every `COMPARED` config field that
    differs and is not `RESUMABLE`; a field one side lacks shows as "(not set)"."""
    out = []
    for k in sorted(set(stored) | set(run)):
        key = f"{prefix}{k}"
        if (not prefix and k not in COMPARED) or _resumable(key):
            continue
        a, b = stored.get(k, _ABSENT), run.get(k, _ABSENT)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, key + ".")
            continue
        if a != b:
            out.append((key, a, b))
    return out


def model_differences(stored: Mapping, run: Mapping) -> list[tuple[str, Any, Any]]:
    """Differences of the model-defining parts of two `RewardModel.metadata` dicts besides the
    config: the protocols found in the training data, input shapes, priors, and a learned text
    table's texts."""
    out = []
    if stored.get("protocols") != run.get("protocols"):
        out.append(("protocols of the training data", stored.get("protocols"), run.get("protocols")))
    a, b = stored.get("example_shapes", {}), run.get("example_shapes", {})
    for name in sorted(set(a) | set(b)):
        if a.get(name) != b.get(name):
            out.append((f"input {name!r} (shape, dtype per sample)", a.get(name), b.get(name)))
    pa, pb = stored.get("proportions", {}), run.get("proportions", {})
    for p in sorted(set(pa) & set(pb)):
        if len(pa[p]) != len(pb[p]) or not np.allclose(pa[p], pb[p], atol=1e-6):
            out.append((f"proportions[{p!r}] (priors from the training data)", pa[p], pb[p]))
    learned_texts = run.get("config", {}).get("encoder", {}).get("kind") != "clip"
    if learned_texts and stored.get("texts") != run.get("texts"):
        out.append(("texts (the learned text table)", stored.get("texts"), run.get("texts")))
    return out


def _ways_out(workdir) -> str:
    return (f"Use a new --workdir, or pass --config.train.resume=False to start over here "
            f"(deletes {Path(workdir) / 'checkpoints'})")


def resume_message(workdir, differences: Iterable[tuple[str, Any, Any]]) -> str:
    fields = "; ".join(f"{k}: checkpoint {_show(a)}, this run {_show(b)}" for k, a, b in differences)
    return f"{workdir} holds checkpoints of a reward model this run cannot resume: {fields}. {_ways_out(workdir)}"


def check_workdir(config, workdir, metadata: Mapping | None = None) -> None:
    """Raises ConfigError when `workdir` holds checkpoints that `config` cannot resume.

    Without `metadata` only the config is compared (callable before any data is loaded, e.g.
    by the launcher before it writes config.json); with the metadata this run would save
    (`RewardModel.metadata`), its protocols, input shapes, priors and texts too.  Does nothing
    when the workdir holds no checkpoint or `train.resume` is False (the run starts over)."""
    if not config.train.resume:
        return
    directory = Path(workdir) / "checkpoints"
    from sarm_jax.reward.model import check_format, stored_reward_metadata

    stored = stored_reward_metadata(directory)
    if stored is None:
        return
    try:
        check_format(stored, directory)
    except ConfigError as e:
        raise ConfigError(f"{e}. {_ways_out(workdir)}") from None
    differences = config_differences(stored["config"], _plain(config.to_dict()))
    if metadata is not None:
        differences += model_differences(stored, _plain(metadata))
    if differences:
        raise ConfigError(resume_message(workdir, differences))


def model_inputs(model, learner) -> dict:
    """What a trained model takes as input: encoder kind, cameras, joint-state size (None when
    it reads no joint state), protocols and tasks."""
    import jax

    from sarm_jax.models.param_storage import as_tree_layout
    from sarm_jax.reward.data import reads_images

    cfg = model.config
    params = jax.eval_shape(lambda l: as_tree_layout(l).params, learner)
    dims = {int(leaf.shape[-2]) for path, leaf in jax.tree_util.tree_leaves_with_path(params)
            if "state_proj" in jax.tree_util.keystr(path) and jax.tree_util.keystr(path).endswith("['kernel']")}
    return {
        "encoder": cfg.encoder.kind,
        "cameras": list(cfg.data.cameras) if reads_images(cfg.encoder.kind) else [],
        "joint_state_dim": dims.pop() if len(dims) == 1 else None,
        "protocols": {p: list(v) for p, v in model.protocol_names.items()},
        "tasks": list(model.texts),
        "single_stage": bool(cfg.data.single_stage),
    }


def dataset_inputs(ds) -> dict:
    """The same summary of an opened `EpisodeDataset` (tasks: its episodes' task texts)."""
    return {
        "cameras": list(ds.schema.cameras),
        "joint_state_dim": int(ds.schema.joint_state_dim),
        "protocols": {p: list(v) for p, v in ds.protocols.items()},
        "tasks": sorted({ds.metadata(i)["task"] for i in range(len(ds))}),
    }


def dataset_differences(model: Mapping, dataset: Mapping) -> list[str]:
    """Why a model (`model_inputs`) cannot label a dataset (`dataset_inputs`), one entry per field.

    Protocols the dataset annotates under another list of subtasks than the model's heads mean
    another task (not for a `data.single_stage` model, whose one stage covers any); unseen tasks
    matter only for a learned text table (a frozen encoder embeds any)."""
    out = []
    dim = model.get("joint_state_dim")
    if dim is not None and dim != dataset["joint_state_dim"]:
        out.append(f"joint state: the model reads {dim} dims, the dataset has {dataset['joint_state_dim']}")
    missing = [c for c in model["cameras"] if c not in dataset["cameras"]]
    if missing:
        out.append(f"cameras: the model reads {model['cameras']}, the dataset lacks {missing} "
                   f"(it has {dataset['cameras']})")
    for p, names in dataset["protocols"].items():  # a single-stage model reads no annotation
        if p in model["protocols"] and list(names) != list(model["protocols"][p]) and not model.get("single_stage"):
            out.append(f"protocol {p!r}: the model's subtasks are {model['protocols'][p]}, "
                       f"the dataset's {list(names)}")
    unseen = sorted(set(dataset["tasks"]) - set(model["tasks"]))
    if unseen and model["encoder"] != "clip":
        out.append(f"tasks {unseen[:3]} were not in the model's training data, and its learned text table "
                   f"(encoder {model['encoder']!r}) cannot embed them")
    return out


def input_config_differences(model_config: Mapping, run_config: Mapping) -> list[str]:
    """Where a run's config, which decides the inputs it feeds a model, differs from the config
    the model was trained with: encoder kind, joint state on or off, and the cameras and image
    size of the encoders that read images."""
    kind = model_config["encoder"]["kind"]
    keys = [("encoder", "kind"), ("data", "use_joint_state")]
    keys += [("data", "cameras")] if kind != "state" else []
    keys += [("encoder", "image_size")] if kind == "conv" else []
    out = []
    for section, field in keys:
        a = _plain(model_config.get(section, {}).get(field))
        b = _plain(run_config.get(section, {}).get(field))
        if a != b:
            out.append(f"{section}.{field}: the model {_show(a)}, this run {_show(b)}")
    return out


def check_dataset(model, learner, ds, *, run_config=None) -> None:
    """Raises ConfigError, naming the dataset and every field, when `model` cannot take inputs
    from the opened dataset `ds` (and, with `run_config`, from a run configured so)."""
    problems = dataset_differences(model_inputs(model, learner), dataset_inputs(ds))
    if run_config is not None:
        problems = input_config_differences(model.config.to_dict(), run_config.to_dict()) + problems
    if problems:
        raise ConfigError(f"dataset {ds.path} does not fit the reward model: " + "; ".join(problems))
