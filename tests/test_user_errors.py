"""Bad input as a user meets it through launch.py: one `error: ...` line, nothing created that
the user did not ask for, and the checks run before any expensive step."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_launch import REPO, TESTS, launch

from sarm_jax import launcher

TOY = '''
import ml_collections

def get_config(arg=None):
    c = ml_collections.ConfigDict()
    c.job = "toy_jobs:" + (arg or "quadratic")
    c.x = 1.0
    c.opt = ml_collections.ConfigDict({"tag": "base"})
    return c
'''


@pytest.fixture()
def toy(tmp_path):
    path = tmp_path / "toy.py"
    path.write_text(TOY)
    return path


def one_error_line(r) -> str:
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_workdir_that_is_a_file(tmp_path, toy):
    f = tmp_path / "taken"
    f.write_text("not a directory")
    assert one_error_line(launch(f"--config={toy}", f"--workdir={f}")) == (
        f"error: workdir {f} is a file; expected a directory (or a new path)")
    assert one_error_line(launch(f"--config={toy}", f"--workdir={f}/run")) == (
        f"error: workdir {f}/run lies under {f}, a file; expected a directory (or a new path)")
    assert f.read_text() == "not a directory"


def test_finished_job_names_its_output_directory(tmp_path, toy):
    wd = tmp_path / "wd"
    r = launch(f"--config={toy}", f"--workdir={wd}")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1] == f"outputs in {wd}"


def test_label_progress_names_the_label_directories(tmp_path):
    from configs import label_progress

    c = label_progress.get_config()
    c.checkpoint, c.dataset = "ck", f"{tmp_path}/a,{tmp_path}/b"
    assert launcher.output_dirs(c, tmp_path / "wd") == [tmp_path / "wd", tmp_path / "a/progress", tmp_path / "b/progress"]
    c.output = str(tmp_path / "labels")
    assert launcher.output_dirs(c, tmp_path / "wd") == [tmp_path / "wd", tmp_path / "labels"]


def test_nan_metric_is_written_as_null(tmp_path, toy):
    wd = tmp_path / "wd"
    r = launch(f"--config={toy}:diverged", f"--workdir={wd}")
    assert r.returncode == 0, r.stderr
    assert json.loads((wd / "metrics.json").read_text()) == {"loss": None, "steps": 3}


def test_checkpoint_that_is_missing_or_not_a_checkpoint(tmp_path):
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    wd, missing = tmp_path / "wd", tmp_path / "typo"
    expected = "expected a reward-model training workdir or its checkpoints/ directory"
    args = ["--config=configs/label_progress.py", f"--workdir={wd}", f"--config.dataset={dataset}"]
    assert one_error_line(launch(*args, f"--config.checkpoint={missing}")) == (
        f"error: {missing}: no such directory; {expected}")
    assert not missing.exists() and not wd.exists()  # neither the mistyped path nor the workdir is created
    empty = tmp_path / "empty"
    (empty / "checkpoints").mkdir(parents=True)
    assert one_error_line(launch(*args, f"--config.checkpoint={empty}")) == (
        f"error: {empty}: holds no finished reward-model checkpoint (no model_metadata.json beside a saved step);"
        f" {expected}")
    assert one_error_line(launch(*args, f"--config.checkpoint={dataset / 'x.npz'}")) == (
        f"error: {dataset / 'x.npz'}: no such directory; {expected}")
    assert not wd.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["dataset", "empty"]


def test_rabc_label_file_is_checked_before_the_data_is_generated(tmp_path):
    wd = tmp_path / "wd"
    r = launch("--config=configs/policy_sim.py:smoke,rabc", f"--workdir={wd}", "--config.data.labels=nope/sarm.npz")
    assert one_error_line(r) == (
        f"error: data.labels: {wd / 'nope/sarm.npz'} is not a file; expected the <name>.npz progress label file "
        "that configs/label_progress.py writes (<dataset>/progress/sarm.npz)")
    assert not wd.exists()  # no workdir, so no generated data


@pytest.mark.parametrize("spec", ["sarm_jax.policy.data:PolicyDataError", "sarm_jax.policy.train:PolicyTrainingError",
                                  "sarm_jax.policy.rollouts:PolicyRolloutError",
                                  "sarm_jax.data.lerobot_progress:ProgressExportError"])
def test_policy_and_export_errors_are_user_errors(spec):
    import importlib

    module, _, name = spec.partition(":")
    assert spec in launcher.USER_ERRORS
    assert launcher.is_user_error(getattr(importlib.import_module(module), name)("bad input"))


def test_every_user_error_names_a_class():
    import importlib

    for spec in launcher.USER_ERRORS:
        module, _, name = spec.partition(":")
        cls = getattr(importlib.import_module(module), name)
        assert isinstance(cls, type) and issubclass(cls, Exception), spec


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])


def test_ctrl_c_names_the_step_to_resume_from(tmp_path, toy):
    wd = tmp_path / "wd"
    # The fault handler dumps every thread's stack on SIGABRT, sent if the run outlives its Ctrl-C,
    # so that a run which missed its signal names the line it was in.
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "PYTHONFAULTHANDLER": "1"}
    env.pop("SARM_TRACEBACK", None)
    # Started as a shell starts a command: SIGINT handled by default and not blocked, whatever an
    # earlier test in this worker left in this process (an ignored or blocked SIGINT is inherited).
    p = subprocess.Popen([sys.executable, str(REPO / "launch.py"), f"--config={toy}:interruptible", f"--workdir={wd}"],
                         cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=_default_sigint)
    deadline = time.time() + 60
    while not (wd / "ready.txt").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGABRT)
        _, err = p.communicate(timeout=60)
        here = (signal.getsignal(signal.SIGINT), signal.pthread_sigmask(signal.SIG_BLOCK, []))
        pytest.fail(f"the run did not end within 60 s of its Ctrl-C (this process's SIGINT handler and "
                    f"blocked signals: {here}); its stacks:\n{err[-6000:]}")
    assert p.returncode == 130
    assert err.strip().splitlines() == [
        f"interrupted at step 5; rerun the same command to resume (latest checkpoint: {wd / 'checkpoints/5'})"]


def test_interrupt_before_any_checkpoint_and_in_a_sweep(tmp_path):
    assert launcher.interrupted_message(tmp_path / "absent") == (
        "interrupted before the first checkpoint; rerun the same command to resume")
    for variant, step in (("SARM", 300), ("ReWiND", 200)):  # ReWiND is the one in progress
        (tmp_path / variant / "checkpoints" / str(step)).mkdir(parents=True)
        time.sleep(0.02)
    assert launcher.interrupted_message(tmp_path) == (
        f"interrupted at step 200; rerun the same command to resume (latest checkpoint: "
        f"{tmp_path / 'ReWiND/checkpoints/200'})")
