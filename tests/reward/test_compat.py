"""A workdir or checkpoint against the run that uses it: resume, start over, label, evaluate.

Each test probes as a user would: train a smoke model, rerun into its workdir with a
changed config, label a dataset of another shape, and assert the message and that nothing in
the workdir was rewritten.
"""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sarm_jax import launcher
from sarm_jax.configlib import ConfigError
from sarm_jax.data import rlds
from sarm_jax.data.synthetic import synthetic_episodes, synthetic_records
from sarm_jax.reward import compat
from sarm_jax.reward.train import train_and_evaluate

from test_train import data_dir, params_of, tiny_config  # noqa: F401  (module-scoped data fixture)

pytestmark = pytest.mark.compile_bound

FILES = ("checkpoints/model_metadata.json", "config.json")
SPARSE = ("approach", "grasp", "deliver")
DENSE = ("approach", "align", "grasp", "lift", "deliver")


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory):
    """JAX's persistent compilation cache for this module: runs that build the same step (the
    start-over run after the resumed one) compile it once."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    old = {k: getattr(jax.config, k) for k in keys}
    cc.reset_cache()
    for k, v in zip(keys, (str(tmp_path_factory.mktemp("jax_cache")), 0.0, 0)):
        jax.config.update(k, v)
    yield
    for k, v in old.items():
        jax.config.update(k, v)
    cc.reset_cache()


def _config(data_dir, **train):
    c = tiny_config(data_dir, **train)
    c.evals, c.eval.rollouts.generator = (), ""
    return c


@pytest.fixture(scope="module")
def trained(data_dir, tmp_path_factory):  # noqa: F811
    """A workdir trained by the launcher for 2 steps (checkpoint at step 2)."""
    wd = tmp_path_factory.mktemp("trained")
    launcher.run_job(_config(data_dir, max_steps=2, checkpoint_every_steps=2), wd)
    return wd


def _copy(trained, tmp_path) -> Path:
    shutil.copytree(trained, tmp_path / "wd")
    return tmp_path / "wd"


def _dataset(path: Path, joint_dims: int, protocol: str = "sparse", subtasks=SPARSE) -> Path:
    """A small dataset annotated under `protocol` whose joint state has `joint_dims` dims."""
    records = synthetic_records(3, subtasks, [1 / len(subtasks)] * len(subtasks), protocol_name=protocol,
                                task="move the block to the goal", mean_seconds=1.0, defect_rate=0.0)
    with rlds.DatasetWriter(path, name="other", protocols={protocol: subtasks}, holdout_fraction=0.0) as writer:
        for ep in synthetic_episodes(records, image_size=16):
            joint = np.resize(ep.joint_state, (len(ep.joint_state), joint_dims))
            writer.add(dataclasses.replace(ep, joint_state=joint, action=joint))
    return path


@pytest.fixture(scope="module")
def nine(tmp_path_factory):
    """A sparse and a dense dataset whose joint state has 9 dims (the model's has 3)."""
    d = tmp_path_factory.mktemp("nine")
    return {"sparse": _dataset(d / "sparse", 9), "dense": _dataset(d / "dense", 9, "dense", DENSE)}


def test_changed_model_config_is_refused_before_anything_is_written(data_dir, trained):  # noqa: F811
    before = {f: (trained / f).read_bytes() for f in FILES}
    c = _config(data_dir, max_steps=2, checkpoint_every_steps=2)
    c.model.d_model = 64
    c.seed = 1
    # Through the launcher (its check runs before it writes config.json), then the job itself.
    with pytest.raises(ConfigError) as hook:
        launcher.run_job(c, trained)
    with pytest.raises(ConfigError) as job:
        train_and_evaluate(c, str(trained))
    for e in (hook, job):
        msg = str(e.value)
        assert "model.d_model: checkpoint 32, this run 64" in msg and "seed: checkpoint 0, this run 1" in msg
        assert "--config.train.resume=False" in msg and "new --workdir" in msg and "\n" not in msg
        assert "max_steps" not in msg
    assert {f: (trained / f).read_bytes() for f in FILES} == before
    assert params_of(trained)[0] == 2


def test_resuming_on_data_of_another_shape_is_refused(data_dir, trained, nine):  # noqa: F811
    """Data paths may change on resume; data that changes the model's inputs may not."""
    before = {f: (trained / f).read_bytes() for f in FILES}
    c = _config(data_dir, max_steps=2, checkpoint_every_steps=2)
    for name, path in nine.items():
        c.data.datasets[name].path = str(path)
    compat.check_workdir(c, trained)  # the config alone is resumable
    with pytest.raises(ConfigError, match=r"cannot resume: input 'state' \(shape, dtype per sample\): "
                                          r"checkpoint \[\[\d+, 3\], 'float32'\], this run \[\[\d+, 9\], 'float32'\]"):
        train_and_evaluate(c, str(trained))
    assert {f: (trained / f).read_bytes() for f in FILES} == before


def test_harmless_changes_still_resume(data_dir, trained, tmp_path, capsys):  # noqa: F811
    wd = _copy(trained, tmp_path)
    c = _config(data_dir, max_steps=4, checkpoint_every_steps=4, log_every_steps=2, eval_every_steps=4)
    c.eval.num_plots = 3
    metrics = train_and_evaluate(c, str(wd))
    assert "resumed from the checkpoint at step 2" in capsys.readouterr().out
    assert metrics["steps"] == 4 and params_of(wd)[0] == 4
    assert json.loads((wd / FILES[0]).read_text())["total_steps"] == 4


def test_resume_false_starts_over(data_dir, trained, tmp_path, capsys):  # noqa: F811
    wd = _copy(trained, tmp_path)
    c = _config(data_dir, max_steps=4, checkpoint_every_steps=4, resume=False)
    c.seed = 1  # refused on resume (see above); the same step as the resumed run's, so compiled once
    metrics = train_and_evaluate(c, str(wd))
    assert metrics["steps"] == 4 and "resumed" not in capsys.readouterr().out
    assert sorted(p.name for p in (wd / "checkpoints").iterdir() if p.name.isdigit()) == ["4"]
    assert json.loads((wd / FILES[0]).read_text())["config"]["seed"] == 1
    assert [h["step"] for h in json.loads((wd / "train_history.json").read_text())] == [1, 2, 3, 4]


def test_labelling_a_dataset_of_another_joint_state_size_names_it(trained, nine, tmp_path):
    from sarm_jax.reward.labelling import label_dataset
    from sarm_jax.reward.model import RewardModel

    model, learner = RewardModel.from_checkpoint(trained)
    assert compat.model_inputs(model, learner)["joint_state_dim"] == 3
    with pytest.raises(ConfigError, match=r"dataset .*nine\S*/sparse does not fit the reward model: joint state: "
                                          r"the model reads 3 dims, the dataset has 9"):
        label_dataset(model, learner, nine["sparse"], output=tmp_path / "labels")
    assert not (tmp_path / "labels").exists()


def test_evaluating_a_checkpoint_on_other_data_names_the_dataset(data_dir, trained, nine, tmp_path):  # noqa: F811
    c = _config(data_dir)
    for name, path in nine.items():
        c.data.datasets[name].path = str(path)
    c.eval.checkpoint = str(trained)
    c.encoder.kind = "conv"
    with pytest.raises(ConfigError, match=r"nine\S*/(sparse|dense) does not fit the reward model: encoder.kind: the model "
                                          r"'state', this run 'conv'; joint state: the model reads 3 dims"):
        train_and_evaluate(c, str(tmp_path / "eval"))
    ok = _config(data_dir)
    ok.eval.checkpoint = str(trained)
    assert train_and_evaluate(ok, str(tmp_path / "eval_ok"))["steps"] == 2


def test_dataset_differences_name_every_field():
    model = {"encoder": "conv", "cameras": ["top", "wrist"], "joint_state_dim": 3,
             "protocols": {"sparse": ["a", "b"]}, "tasks": ["fold"]}
    dataset = {"cameras": ["top"], "joint_state_dim": 9, "protocols": {"sparse": ["a", "c"], "dense": ["x"]},
               "tasks": ["fold", "pour"]}
    problems = compat.dataset_differences(model, dataset)
    assert len(problems) == 4, problems
    for problem, start in zip(problems, ("joint state: the model reads 3 dims, the dataset has 9",
                                         "cameras: the model reads ['top', 'wrist'], the dataset lacks ['wrist']",
                                         "protocol 'sparse': the model's subtasks are ['a', 'b'], the dataset's ['a', 'c']",
                                         "tasks ['pour'] were not in the model's training data")):
        assert problem.startswith(start), problem
    assert compat.dataset_differences({**model, "encoder": "clip", "joint_state_dim": None, "cameras": ["top"],
                                       "protocols": {}}, dataset) == []


def test_config_differences_skip_resumable_fields_and_name_missing_ones():
    stored = {"seed": 0, "train": {"max_steps": 2, "learning_rate": 1e-3}, "data": {"datasets": {"a": {"path": "/x"}}},
              "model": {"d_model": 32, "dropout": 0.1}, "window": {"frame_gap": 30}}
    run = {"seed": 0, "train": {"max_steps": 9, "learning_rate": 1e-4, "resume": True}, "evals": [],
           "data": {"datasets": {"a": {"path": "/y"}}}, "model": {"d_model": 32, "dropout": 0.1},
           "window": {"frame_gap": 30}}
    assert compat.config_differences(stored, run) == []
    run["model"]["dropout"], run["window"]["frame_gap"] = 0.0, 5
    assert compat.config_differences(stored, run) == [("model.dropout", 0.1, 0.0), ("window.frame_gap", 30, 5)]
    del stored["model"]["dropout"]
    assert [(k, repr(a)) for k, a, _ in compat.config_differences(stored, run)][0] == ("model.dropout", "(not set)")
    del run["data"]["datasets"]["a"]
    assert [k for k, _, _ in compat.config_differences(stored, run)][0] == "data.datasets.a"


def test_a_checkpoint_without_the_added_fields_loads_and_resumes_as_before_them(data_dir, trained, tmp_path):  # noqa: F811
    """A checkpoint written before `ADDED_FIELDS` existed means their old behaviour (no EMA, no
    shift, ...): it resumes under a config that sets them so, and is refused under one that
    does not, naming the field."""
    from sarm_jax.reward.model import ADDED_FIELDS, RewardModel

    wd = _copy(trained, tmp_path)
    path = wd / FILES[0]
    meta = json.loads(path.read_text())
    for key in ADDED_FIELDS:
        section, field = key.split(".")
        del meta["config"][section][field]
    path.write_text(json.dumps(meta))
    c = _config(data_dir, max_steps=2, checkpoint_every_steps=2)
    compat.check_workdir(c, wd)
    c.model.ema_decay = 0.9
    with pytest.raises(ConfigError, match=r"model\.ema_decay: checkpoint 0\.0, this run 0\.9"):
        compat.check_workdir(c, wd)
    model, learner = RewardModel.from_checkpoint(wd)
    assert {k: model.config[k.split(".")[0]][k.split(".")[1]] for k in ADDED_FIELDS} == ADDED_FIELDS
    assert int(learner.step) == 2


def test_a_live_config_without_a_field_fails_naming_it(data_dir):  # noqa: F811
    """A config the run builds is read as it is: a missing field is an error, not a default."""
    from sarm_jax.reward.data import load_reward_data

    c = _config(data_dir)
    del c.data["single_stage"]
    with pytest.raises(AttributeError, match="single_stage"):
        load_reward_data(c)
