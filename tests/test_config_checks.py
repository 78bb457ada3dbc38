"""Range checks of config values (sarm_jax/config_checks.py), as a user meets them: through
launch.py with a bad override, and through the launcher's library calls; nothing is written."""

import glob
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from sarm_jax import config_checks, configlib, launcher

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
REWARD = "configs/synthetic_sarm.py:smoke,state"


def launch(*args):
    env = dict(os.environ, PYTHONPATH=f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    env.pop("SARM_TRACEBACK", None)
    return subprocess.run([sys.executable, str(REPO / "launch.py"), *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("spec,override,message", [
    (REWARD, "train.batch_size=0", "train.batch_size must be an integer >= 1, got 0"),
    (REWARD, "train.checkpoint_every_steps=0", "train.checkpoint_every_steps must be an integer >= 1, got 0"),
    (REWARD, "train.learning_rate=-1", "train.learning_rate must be a finite number > 0, got -1.0"),
    ("configs/label_demo.py:smoke", "batch_size=-3", "batch_size must be an integer >= 1, got -3"),
    (REWARD, "train.max_steps=-5", "train.max_steps must be an integer >= 1, or -1 (train.epochs decides), got -5"),
    ("configs/policy_sim.py:smoke", "eval.worlds=-4", "eval.worlds must be an integer >= 0, got -4"),
])
def test_launch_rejects_an_out_of_range_override_before_writing(tmp_path, spec, override, message):
    wd = tmp_path / "wd"
    r = launch(f"--config={spec}", f"--workdir={wd}", f"--config.{override}")
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines()[-1] == f"error: {message}"
    assert "Traceback" not in r.stderr
    assert not wd.exists()


def _config(spec: str, **overrides):
    return configlib.apply_overrides(configlib.load_config(str(REPO / spec)), overrides)


@pytest.mark.parametrize("field,value,message", [
    ("train.log_every_steps", 0, "train.log_every_steps must be an integer >= 1, got 0"),
    ("train.eval_every_steps", -2, "train.eval_every_steps must be an integer >= 1, got -2"),
    ("eval.batch_size", 0, "eval.batch_size must be an integer >= 1, got 0"),
    ("train.learning_rate", float("nan"), "train.learning_rate must be a finite number > 0, got nan"),
    ("train.learning_rate", float("inf"), "train.learning_rate must be a finite number > 0, got inf"),
    ("train.weight_decay", -1e-3, "train.weight_decay must be a finite number >= 0, got -0.001"),
    ("train.warmup_fraction", 1.5, "train.warmup_fraction must be a number in [0, 1], got 1.5"),
    ("train.grad_clip_norm", -1.0, "train.grad_clip_norm must be a finite number >= 0, got -1.0"),
    ("window.rewind_prob", -0.1, "window.rewind_prob must be a number in [0, 1], got -0.1"),
    ("window.perturb_prob", 2.0, "window.perturb_prob must be a number in [0, 1], got 2.0"),
    ("window.observation_steps", 0, "window.observation_steps must be an integer >= 1, got 0"),
    ("window.frame_gap", 0, "window.frame_gap must be an integer >= 1, got 0"),
    ("window.max_rewind", -1, "window.max_rewind must be an integer >= 0, got -1"),
    ("model.dropout", 1.0, "model.dropout must be a number in [0, 1), got 1.0"),
    ("model.stage_conditioning_gt_prob", 1.01, "model.stage_conditioning_gt_prob must be a number in [0, 1], got 1.01"),
    ("model.num_layers", 0, "model.num_layers must be an integer >= 1, got 0"),
    ("model.num_heads", 3, "model.d_model (32) must be divisible by model.num_heads (3)"),
    ("train.max_steps", 0, "train.max_steps must be an integer >= 1, or -1 (train.epochs decides), got 0"),
    ("train.halt_after_steps", -2, "train.halt_after_steps must be an integer >= 1, or -1 (no halt), got -2"),
    ("data.datasets.sparse.generate.num_episodes", 0,
     "data.datasets.sparse.generate.num_episodes must be an integer >= 1, got 0"),
])
def test_reward_config_fields(field, value, message):
    with pytest.raises(configlib.ConfigError) as e:
        config_checks.check_config(_config(REWARD, **{field: value}))
    assert str(e.value) == message


def test_epochs_must_be_positive_unless_max_steps_is():
    assert config_checks.range_errors(_config(REWARD, **{"train.epochs": 0})) == []  # smoke sets max_steps
    c = _config(REWARD, **{"train.epochs": 0, "train.max_steps": -1})
    assert config_checks.range_errors(c) == ["train.epochs must be a finite number > 0 unless train.max_steps > 0, got 0"]


@pytest.mark.parametrize("spec,field,value,message", [
    ("configs/label_progress.py", "smoothing_window", -1, "smoothing_window must be an integer >= 0, got -1"),
    ("configs/label_progress.py", "batch_size", 0, "batch_size must be an integer >= 1, got 0"),
    ("configs/import_lerobot.py", "encode_batch_size", 0, "encode_batch_size must be an integer >= 1, got 0"),
    ("configs/import_lerobot.py", "sample_batch_size", -1, "sample_batch_size must be an integer >= 1, got -1"),
    ("configs/import_lerobot.py", "holdout_fraction", 1.5, "holdout_fraction must be a number in [0, 1], got 1.5"),
    ("configs/make_sim_dataset.py:smoke", "batch_size", 0, "batch_size must be an integer >= 1, got 0"),
    ("configs/policy_sim.py:smoke", "eval.max_steps", -1, "eval.max_steps must be an integer >= 0, got -1"),
    ("configs/policy_sim.py:smoke", "train.num_steps", 0, "train.num_steps must be an integer >= 1, got 0"),
    ("configs/raql.py:online,smoke", "online.worlds", 0, "online.worlds must be an integer >= 1, got 0"),
])
def test_other_config_kinds(spec, field, value, message):
    with pytest.raises(configlib.ConfigError) as e:
        config_checks.check_config(_config(spec, **{field: value}))
    assert str(e.value) == message


def test_every_shipped_config_and_sweep_variant_passes():
    sys.path.insert(0, str(REPO))
    try:
        from experiments.sweeps import SWEEPS, WINDOW_SWEEPS
    finally:
        sys.path.remove(str(REPO))
    specs = [f"{f}{arg}" for f in sorted(glob.glob(str(REPO / "configs/*.py")))
             if not f.endswith(("__init__.py", "common.py")) for arg in ("", ":smoke")]
    specs += [f"{REPO / 'experiments/sweeps.py'}:{name},base={REPO / 'configs/sim_sarm.py'},base_arg=smoke"
              for name in sorted({*SWEEPS, *WINDOW_SWEEPS} - {"raql_eta"})]
    specs.append(f"{REPO / 'experiments/sweeps.py'}:raql_eta,base_arg=smoke")
    specs += [f"{REPO / 'configs/raql.py'}:{arg}" for arg in ("pretrain", "pretrain,smoke", "online", "online,smoke")]
    for spec in specs:
        c = configlib.load_config(spec)
        for name, cfg in launcher.sweep_variants(c) if c.get("sweep", None) else [("", c)]:
            assert config_checks.range_errors(cfg) == [], (spec, name)


TOY = textwrap.dedent('''
    import ml_collections

    def get_config(arg=None):
        c = ml_collections.ConfigDict()
        c.job = "toy_jobs:quadratic"
        c.x = 1.0
        c.opt = ml_collections.ConfigDict({"tag": "base"})
        c.train = ml_collections.ConfigDict({"batch_size": 4})
        c.sweep = [
            {"name": "good", "overrides": {"x": 3.0}},
            {"name": "bad", "overrides": {"train.batch_size": 0}},
        ]
        return c
''')


def test_sweep_checks_every_variant_before_running_any(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    (tmp_path / "toy.py").write_text(TOY)
    c = configlib.load_config(str(tmp_path / "toy.py"))
    wd = tmp_path / "sweep"
    with pytest.raises(configlib.ConfigError) as e:
        launcher.run(c, wd)
    assert str(e.value) == "sweep variant 'bad': train.batch_size must be an integer >= 1, got 0"
    assert not wd.exists()
    rows = launcher.run(c, wd, only=["good"])  # the bad variant is not selected
    assert [r["variant"] for r in rows] == ["good"] and (wd / "good/calls.txt").exists()


def test_run_job_writes_nothing_for_a_bad_config(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    (tmp_path / "toy.py").write_text(TOY)
    c = configlib.load_config(str(tmp_path / "toy.py"))
    c.sweep = []
    c.train.batch_size = -1
    with pytest.raises(configlib.ConfigError, match=r"^train.batch_size must be an integer >= 1, got -1$"):
        launcher.run(c, tmp_path / "wd")
    assert not (tmp_path / "wd").exists()
