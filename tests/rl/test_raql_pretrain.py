"""RA-QL's `:pretrain` protocol at smoke size, end to end on real data paths: the expert set (and
only it) generated, a diffusion transformer policy BC-trained on it, SARM (env_state encoder)
trained on its annotated episodes and labelling every frame of it, a rerun that does nothing,
and the follow-up command, parsed as launch.py parses it, is configs/raql.py:offline pointing at
these outputs.  The full config is checked without running: the paper's set and sizes."""

import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from configs import raql
from sarm_jax.configlib import ConfigError, load_config
from sarm_jax.fileio import under
from sarm_jax.jobs import raql_pretrain
from sarm_jax.launcher import run_job

pytestmark = pytest.mark.compile_bound

REPO = Path(__file__).resolve().parents[2]
SET = "lift_rl_demos_smoke"


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("raql_pretrain").resolve()  # the job resolves its workdir
    config = load_config(f"{REPO}/configs/raql.py:pretrain,smoke")
    metrics = run_job(config, workdir)
    return config, workdir, metrics


def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and np.isnan(v))


def same(a: dict, b: dict) -> bool:
    """Metric dicts equal, NaN matching NaN or null, metrics.json's spelling of it (a BC
    policy's kappa is NaN)."""
    return a.keys() == b.keys() and all(a[k] == b[k] or (_missing(a[k]) and _missing(b[k])) for k in a)


def parse_launch(command: str):
    """(config, workdir) of a `python launch.py --config=... --workdir=... --config.x=v` command,
    parsed by absl + ml_collections config_flags as launch.py does (run from the repo root)."""
    from absl import flags
    from ml_collections import config_flags

    argv = shlex.split(command)
    assert argv[:2] == ["python", "launch.py"], command
    argv = ["launch.py", *argv[2:]]
    fv = flags.FlagValues()
    holder = config_flags.DEFINE_config_file("config", None, "", flag_values=fv, lock_config=True, sys_argv=argv)
    flags.DEFINE_string("workdir", None, "", flag_values=fv)
    fv(argv)
    return holder.value, fv.workdir, config_flags.get_config_filename(fv["config"])


def test_every_stage_wrote_its_outputs(smoke):
    from sarm_jax.data import rlds

    _, workdir, metrics = smoke
    data = workdir / "data" / SET
    assert rlds.is_complete(data)
    # Only the expert set was generated (no mixed-quality or evaluation sets, no SE/PSE/FE rollouts).
    assert sorted(p.name for p in (workdir / "data").iterdir() if p.is_dir()) == [SET]
    for stage in ("data", "policy", "reward_sarm", "label_sarm"):
        assert (workdir / stage / "metrics.json").exists(), stage
    assert (workdir / "policy" / "checkpoints" / "model_metadata.json").exists()
    assert (workdir / "reward_sarm" / "checkpoints").is_dir()
    assert metrics["data/episodes"] == 8 and metrics["data/annotated"] == 6
    # 10% of the annotated group held out (round(0.6) = 1), the rest trained on.
    assert metrics["data/annotated_train"] == 5 and metrics["data/annotated_holdout"] == 1
    assert metrics["policy/steps"] == 6 and np.isfinite(metrics["policy/loss"])
    assert metrics["reward/steps"] == 4 and metrics["labels/frames"] == metrics["data/frames"]
    assert {k.split("/")[0] for k in metrics} == set(raql_pretrain.STAGES)
    saved = json.loads((workdir / "metrics.json").read_text())
    assert same(saved, metrics)
    outputs = json.loads((workdir / "outputs.json").read_text())
    assert outputs["dataset"] == str(data) and outputs["labels"] == str(data / "progress" / "sarm.npz")


def test_policy_is_a_transformer_trained_by_bc_on_the_expert_set(smoke):
    from sarm_jax.rl.train import load_pretrained
    from sarm_jax.policy.transformer import TransformerDenoiser

    _, workdir, _ = smoke
    cfg = json.loads((workdir / "policy" / "config.json").read_text())
    assert cfg["model"]["kind"] == "transformer" and cfg["mode"] == "bc"
    assert under(workdir / "policy", cfg["data"]["path"]) == workdir / "data" / SET and cfg["data"]["subset"] == ""
    assert cfg["eval"]["worlds"] == 0  # no MJX evaluation at smoke size
    actor, pconf, meta = load_pretrained(workdir / "policy")  # what configs/raql.py:offline restores
    assert isinstance(actor.model, TransformerDenoiser) and actor.mode == "bc" and int(actor.step) == 6
    assert pconf.data.path == str(workdir / "data" / SET)


def test_sarm_reads_env_state_and_trains_on_the_annotated_episodes(smoke):
    from sarm_jax.reward.model import RewardModel

    _, workdir, _ = smoke
    cfg = json.loads((workdir / "reward_sarm" / "config.json").read_text())
    assert cfg["encoder"]["kind"] == "env_state" and cfg["model"]["kind"] == "sarm"
    assert list(cfg["data"]["datasets"]) == ["expert"]
    assert under(workdir / "reward_sarm", cfg["data"]["datasets"]["expert"]["path"]) == workdir / "data" / SET
    model, _ = RewardModel.from_checkpoint(workdir / "reward_sarm")
    assert model.protocols == ("sparse", "dense")  # both annotation protocols of the set
    holdout = json.loads((workdir / "reward_sarm" / "holdout_eval.json").read_text())["episodes"]
    assert holdout and all(e.startswith(f"expert/{SET}_") for e in holdout)


def test_labels_cover_every_frame_of_the_expert_set(smoke):
    from sarm_jax.data.rlds import EpisodeDataset
    from sarm_jax.policy.data import PolicyDataset
    from sarm_jax.data.progress import read_progress

    _, workdir, _ = smoke
    path = workdir / "data" / SET
    ds = EpisodeDataset.open(path, quiet=True)
    z = read_progress(path / "progress" / "sarm.npz", dataset=ds)
    lengths = [int(ds.metadata(i)["num_frames"]) for i in range(len(ds))]
    assert list(z["episode_ids"]) == list(ds.episode_ids) and len(ds) == 8
    np.testing.assert_array_equal(z["offsets"], np.concatenate([[0], np.cumsum(lengths)]))
    for key in ("progress_sparse", "progress_dense"):
        assert z[key].shape == (sum(lengths),) and np.isfinite(z[key]).all()
        assert (z[key] >= 0).all() and (z[key] <= 1).all()
    # The join configs/raql.py:offline makes (PolicyDataset with these labels) accepts them.
    joined = PolicyDataset.open(path, labels=path / "progress" / "sarm.npz", label_key="progress_sparse")
    assert joined.num_frames == sum(lengths)


def test_rerun_is_a_no_op(smoke, capsys):
    config, workdir, metrics = smoke
    watched = [*workdir.glob("*/metrics.json"), workdir / "data" / SET / "progress" / "sarm.npz",
               *(workdir / "policy" / "checkpoints").rglob("*"), *(workdir / "reward_sarm" / "checkpoints").rglob("*")]
    stamps = {p: p.stat().st_mtime_ns for p in watched}
    assert same(run_job(config, workdir), metrics)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    out = capsys.readouterr().out
    assert f"== {workdir}" not in out  # `_stage` prints "== <dir>" for a stage it runs
    assert (workdir / "next_command.txt").read_text().strip() in out


@pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")  # config_flags' own import
def test_follow_up_command_is_raql_offline_on_these_paths(smoke, monkeypatch):
    from sarm_jax.rl import train as rl_train

    _, workdir, _ = smoke
    monkeypatch.chdir(REPO)
    command = (workdir / "next_command.txt").read_text().strip()
    cfg, run_dir, name = parse_launch(command)
    assert name == "configs/raql.py:offline"
    offline = load_config(f"{REPO}/configs/raql.py:offline")
    assert cfg.job == offline.job == "sarm_jax.rl.train:train_and_evaluate" and tuple(cfg.arms) == tuple(offline.arms)
    data = workdir / "data" / SET
    assert cfg.pretrained == str(workdir / "policy") and run_dir == str(workdir / "raql_offline")
    assert cfg.data.path == str(data) and cfg.data.labels == str(data / "progress" / "sarm.npz")
    assert cfg.data.label_key == "progress_sparse" and cfg.data.reward == "delta"
    assert cfg.train.num_steps == 20 and cfg.eval.worlds == 0  # sized like :smoke
    rl_train.check_rewards(cfg)
    online, online_dir, _ = parse_launch((workdir / "next_command_online.txt").read_text().strip())
    assert tuple(online.arms) == ("raql", "bc", "online") and online.online.reward_model == str(workdir / "reward_sarm")
    assert online.data.labels == cfg.data.labels and online_dir == str(workdir / "raql_online")


def test_full_config_selects_the_papers_set_and_models(tmp_path):
    from sarm_jax import config_checks

    c = load_config(f"{REPO}/configs/raql.py:pretrain")
    assert c.job == "sarm_jax.jobs.raql_pretrain:run"
    sim = c.stages.data
    assert [(s.name, s.episodes, s.annotate, dict(s.profiles)) for s in sim.sets] == [
        ("lift_rl_demos", 300, 100, {"expert": 1})]
    policy = c.stages.policy
    assert policy.model.kind == "transformer" and policy.mode == "bc"
    assert under(tmp_path / "policy", policy.data.path) == tmp_path / "data" / "lift_rl_demos"
    assert policy.eval.worlds == 256
    assert policy.train.num_steps == 40_000 and tuple(policy.train.betas) == (0.9, 0.95)
    reward = c.stages.reward_sarm
    assert reward.encoder.kind == "env_state" and tuple(reward.evals) == ("demo_mse", "paced_demo_mse", "rollouts")
    assert under(tmp_path / "reward_sarm", reward.data.datasets.expert.path) == tmp_path / "data" / "lift_rl_demos"
    assert under(tmp_path / "reward_sarm", reward.eval.rollouts.path) == tmp_path / "data" / "reward_rollouts"
    assert under(tmp_path / "reward_sarm", reward.eval.paced.path) == tmp_path / "data" / "reward_paced"
    assert raql_pretrain.reward_model(c.stages) == "sarm"
    assert raql_pretrain.reward_model(load_config(f"{REPO}/configs/raql.py:pretrain,rewind").stages) == "rewind"
    for stage in (sim, policy, reward, c.stages.label_sarm):
        config_checks.check_config(stage)
    with pytest.raises(ConfigError, match="choose one"):
        raql.get_config("pretrain,offline")
