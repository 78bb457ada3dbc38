"""launch.py end to end (subprocess, as a user runs it) and the sweep mechanism."""

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from sarm_jax import configlib, launcher

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


def launch(*args, cwd=REPO):
    env = dict(os.environ, PYTHONPATH=f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    return subprocess.run([sys.executable, str(REPO / "launch.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


TOY = textwrap.dedent('''
    """Toy config for tests."""
    import ml_collections
    from sarm_jax.configlib import parse_arg

    def get_config(arg=None):
        arg = parse_arg(arg, sweep=False, bad=False)
        c = ml_collections.ConfigDict()
        c.job = "toy_jobs:quadratic"
        c.x = 1.0
        c.opt = ml_collections.ConfigDict({"tag": "base"})
        c.sweep = []
        if arg.sweep:
            c.sweep = [
                {"name": "x1", "overrides": {"x": 1.0}},
                {"name": "x3", "overrides": {"x": 3.0, "opt.tag": "best"}},
                {"name": "x5", "overrides": {"x": 5.0}},
            ]
            if arg.bad:
                c.sweep.append({"name": "neg", "overrides": {"x": -1.0}})
        return c
''')


@pytest.fixture()
def toy_config(tmp_path):
    path = tmp_path / "toy.py"
    path.write_text(TOY)
    return path


def test_tshirt_recipe_without_data_exits_with_clear_message(tmp_path):
    r = launch("--config=configs/tshirt_sarm.py", f"--workdir={tmp_path / 'wd'}",
               f"--config.data.datasets.sparse.path={tmp_path / 'no_sparse'}",
               f"--config.data.datasets.dense.path={tmp_path / 'no_dense'}")
    assert r.returncode != 0
    assert "needs data that is not on this machine" in r.stderr
    assert str(tmp_path / "no_sparse") in r.stderr and str(tmp_path / "no_dense") in r.stderr
    assert "configs/label_demo.py" in r.stderr  # which config runs without the data
    assert "Traceback" not in r.stderr


def test_tshirt_recipe_numbers_from_the_paper():
    c = configlib.load_config(str(REPO / "configs/tshirt_sarm.py"))
    assert len(c.protocols.sparse) == 5 and len(c.protocols.dense) == 8
    assert sum(c.reference_proportions.sparse) == pytest.approx(1.0)
    assert sum(c.reference_proportions.dense) == pytest.approx(1.0)
    assert (c.window.observation_steps, c.window.frame_gap, c.window.max_rewind) == (8, 30, 4)
    assert (c.window.rewind_prob, c.window.perturb_prob) == (0.8, 0.2)
    assert (c.model.num_layers, c.model.num_heads, c.model.d_model) == (8, 12, 768)
    assert (c.model.head_layers, c.model.head_dim) == (2, 512)
    assert (c.train.learning_rate, c.train.weight_decay, c.train.batch_size, c.train.epochs) == (5e-5, 1e-3, 64, 2)
    assert c.encoder.kind == "clip" and c.encoder.checkpoint.endswith("clip-vit-base-patch32")
    assert c.job == "sarm_jax.reward.train:train_and_evaluate" and c.evals == ("demo_mse", "paced_demo_mse", "rollouts")
    smoke = configlib.load_config(str(REPO / "configs/tshirt_sarm.py") + ":smoke")
    assert smoke.model.num_layers == 1 and set(smoke.keys()) == set(c.keys())


def test_reward_configs_share_the_common_recipe():
    """Every reward-model config has the common fields, and nothing the code does not read."""
    from configs import common
    base = common.reward_config()
    for spec in ("configs/tshirt_sarm.py", "configs/sim_sarm.py", "configs/synthetic_sarm.py"):
        c = configlib.load_config(str(REPO / spec))
        for section in ("train", "window", "eval"):
            assert set(c[section].keys()) == set(base[section].keys()), (spec, section)
        assert set(c.model.keys()) == set(base.model.keys()), spec
    sim = configlib.load_config(str(REPO / "configs/sim_sarm.py"))
    assert sim.train.learning_rate == 3e-4 and sim.encoder.kind == "conv" and sim.model.d_model == 256


def test_unknown_override_field_is_rejected_naming_valid_fields(tmp_path, toy_config):
    r = launch(f"--config={toy_config}", f"--workdir={tmp_path}", "--config.opt.tga=x")
    assert r.returncode != 0
    assert "unknown config field 'opt.tga': 'opt' has no field 'tga' (its fields: tag)" in r.stderr
    assert "Traceback" not in r.stderr


def test_unknown_variant_and_missing_config_file(tmp_path, toy_config):
    r = launch(f"--config={toy_config}:smok", f"--workdir={tmp_path}")
    assert r.returncode != 0 and "unknown config argument 'smok'" in r.stderr
    r = launch(f"--config={tmp_path / 'nope.py'}", f"--workdir={tmp_path}")
    assert r.returncode != 0 and "does not exist" in r.stderr


def test_single_job_writes_resolved_config_and_metrics(tmp_path, toy_config):
    r = launch(f"--config={toy_config}", f"--workdir={tmp_path / 'wd'}", "--config.x=5", "--config.opt.tag=cli")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "wd/config.json").read_text())["x"] == 5.0
    assert json.loads((tmp_path / "wd/metrics.json").read_text()) == {"loss": 4.0, "x": 5.0, "tag": "cli"}


def test_sweep_runs_every_variant_and_tabulates(tmp_path, toy_config):
    wd = tmp_path / "sweep"
    r = launch(f"--config={toy_config}:sweep", f"--workdir={wd}")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((wd / "summary.csv").open()))
    assert [row["variant"] for row in rows] == ["x1", "x3", "x5"]
    assert [float(row["loss"]) for row in rows] == [4.0, 0.0, 4.0]
    assert [row["tag"] for row in rows] == ["base", "best", "base"]
    assert json.loads((wd / "x3/config.json").read_text())["opt"]["tag"] == "best"
    md = (wd / "summary.md").read_text().splitlines()
    assert md[0] == "| variant | status | loss | x | tag |" and md[3].startswith("| x3 | ok | 0 | 3 | best |")
    # Resume: finished variants are not run again.
    r = launch(f"--config={toy_config}:sweep", f"--workdir={wd}")
    assert r.returncode == 0
    assert (wd / "x1/calls.txt").read_text() == "called\n"


def test_sweep_only_and_failed_variant(tmp_path, toy_config):
    wd = tmp_path / "sweep"
    r = launch(f"--config={toy_config}:sweep,bad", f"--workdir={wd}", "--only=x5,neg")
    assert r.returncode != 0 and "sweep variants failed: ['neg']" in r.stderr
    rows = list(csv.DictReader((wd / "summary.csv").open()))
    assert [row["variant"] for row in rows] == ["x5", "neg"]
    assert rows[1]["status"] == "failed: ValueError: x must be >= 0"
    assert not (wd / "x1").exists()
    r = launch(f"--config={toy_config}:sweep", f"--workdir={wd}", "--only=x9")
    assert r.returncode != 0 and "--only names variants ['x9']" in r.stderr


def test_sweep_variant_with_unknown_field_is_rejected():
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:layers")
    c.sweep = [{"name": "v", "overrides": {"model.num_layer": 2}}]
    with pytest.raises(configlib.ConfigError, match="sweep variant 'v'.*no field 'num_layer'"):
        launcher.sweep_variants(c)


@pytest.mark.parametrize("name,key,values", [
    ("frame_gap", "window.frame_gap", [15, 30, 60]),
    ("layers", "model.num_layers", [2, 4, 8, 12]),
    ("recipe", "train.learning_rate", [5e-5, 5e-5, 5e-5, 1e-4, 1e-4, 5e-5, 5e-5] + [5e-5] * 4),
    ("joint_state", "data.use_joint_state", [True, False]),
    ("wrist_cameras", "data.cameras", [("top",), ("top", "left_wrist", "right_wrist")]),
    ("observation_steps", "window.observation_steps", [4, 8, 12]),
    ("raql_eta", "rl.eta", [0.05, 0.2, 1.0]),
])
def test_paper_ablation_sweeps_resolve_against_the_recipe(name, key, values):
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:{name}")
    variants = launcher.sweep_variants(c)
    section, field = key.split(".")
    assert [v[section][field] for _, v in variants] == values
    if name == "observation_steps":  # fixed ~8 s horizon at 30 fps
        assert [v.window.observation_steps * v.window.frame_gap for _, v in variants] == [240] * 3


@pytest.mark.parametrize("base_arg, gaps, span", [("", (1, 2, 4), 8), ("unload", (1, 2, 4), 16)])
def test_window_sweeps_follow_a_simulated_base_time_scale(base_arg, gaps, span):
    """On the simulated tasks (gap 1 / 2, episodes of a few seconds) the window sweeps scale
    with the base's gap and span instead of the recipe's 15/30/60 frames."""
    arg = f",base_arg={base_arg}" if base_arg else ""
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:frame_gap,base=configs/sim_sarm.py{arg}")
    base_gap = c.window.frame_gap
    got = [v.window.frame_gap for _, v in launcher.sweep_variants(c)]
    assert got == ([base_gap // 2, base_gap, 2 * base_gap] if base_gap >= 2 else list(gaps))
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:observation_steps,base=configs/sim_sarm.py{arg}")
    windows = [(v.window.observation_steps, v.window.frame_gap) for _, v in launcher.sweep_variants(c)]
    assert [n for n, _ in windows] == [4, 8, 12] and (8, base_gap) in windows
    assert all(g == max(1, round(span / n)) for n, g in windows) and 8 * base_gap == span


@pytest.mark.parametrize("arg", ["", "layers,frame_gap", "base=configs/sim_sarm.py"])
def test_sweeps_module_needs_exactly_one_sweep_name(arg):
    with pytest.raises(configlib.ConfigError, match=r"name one sweep after ':'.*'frame_gap', 'joint_state'"):
        configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:{arg}" if arg else str(REPO / "experiments/sweeps.py"))


def test_recipe_sweep_arms_change_only_their_named_settings_over_the_pixel_base():
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:recipe,base=configs/sim_sarm.py,base_arg=smoke")
    v = dict(launcher.sweep_variants(c))
    base = v["SARM"]
    assert base.model.ema_decay == 0.0 and base.train.random_shift == 0 and base.train.epochs == 2
    assert v["ema"].model.ema_decay == 0.999 and v["shift4"].train.random_shift == 4
    assert v["epochs4"].train.epochs == 4 and v["lr1e-4"].train.learning_rate == 1e-4
    assert v["ReWiND_lr1e-4"].model.kind == v["ReWiND_epochs4"].model.kind == "rewind"
    assert v["shift8"].train.random_shift == 8 and v["ReWiND_shift4"].train.random_shift == 4
    both = v["ReWiND_shift4_epochs4"]
    assert both.model.kind == "rewind" and both.train.random_shift == 4 and both.train.epochs == 4
    assert v["shift4_epochs4"].to_dict() == {**base.to_dict(), "train": {**base.train.to_dict(), "random_shift": 4,
                                                                         "epochs": 4}}
    assert {x.data.datasets.sparse.path for x in v.values()} == {"../data/sparse"}


def test_table1_sweep_shares_the_generated_data():
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:table1,base=configs/sim_sarm.py,base_arg=smoke")
    variants = dict(launcher.sweep_variants(c))
    assert list(variants) == ["SARM", "ReWiND", "Dense", "Sparse", "wo_rewind", "SARM_VB"]
    assert variants["SARM"].data.datasets.sparse.path == "../data/sparse"
    assert variants["SARM_VB"].eval.rollouts.path == "../data/rollouts"
    assert variants["Dense"].data.train_on == ("dense",) and variants["ReWiND"].model.kind == "rewind"


def test_ablations_over_a_generating_base_share_its_data_and_the_recipe_keeps_its_paths():
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:layers,base=configs/sim_sarm.py,base_arg=smoke,seeds=2")
    variants = dict(launcher.sweep_variants(c))
    assert list(variants) == [f"layers{n}_seed{k}" for n in (2, 4, 8, 12) for k in (0, 1)]
    assert {v.data.datasets.dense.path for v in variants.values()} == {"../data/dense"}
    assert {v.eval.rollouts.path for v in variants.values()} == {"../data/rollouts"}
    recipe = configlib.load_config(str(REPO / "configs/tshirt_sarm.py"))
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:layers")
    for _, v in launcher.sweep_variants(c):
        assert {k: d.path for k, d in v.data.datasets.items()} == {k: d.path for k, d in recipe.data.datasets.items()}


def test_seeds_of_a_variant_run_together_and_everything_else_alone():
    """`packs`: the seeds of each trained variant form one group; SARM (VB), which evaluates a
    checkpoint per seed, runs each seed alone; configs without a packed job never group."""
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:table1,base=configs/sim_sarm.py,base_arg=smoke,seeds=3")
    variants = launcher.sweep_variants(c)
    groups = [[variants[i][0] for i in g] for g in launcher.packs(variants)]
    assert groups[:2] == [["SARM_seed0", "SARM_seed1", "SARM_seed2"], ["ReWiND_seed0", "ReWiND_seed1", "ReWiND_seed2"]]
    assert len(groups) == 5 + 3 and groups[-3:] == [[f"SARM_VB_seed{k}"] for k in range(3)]
    for _, cfg in variants:
        cfg.packed_job = ""
    assert launcher.packs(variants) == [[i] for i in range(len(variants))]


def test_table1_over_seeds_names_each_run_and_pairs_vb_with_its_seed():
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:table1,base=configs/sim_sarm.py,base_arg=smoke,seeds=2")
    variants = dict(launcher.sweep_variants(c))
    assert list(variants)[:4] == ["SARM_seed0", "SARM_seed1", "ReWiND_seed0", "ReWiND_seed1"] and len(variants) == 12
    assert [variants[f"SARM_seed{k}"].seed for k in (0, 1)] == [0, 1]
    assert variants["SARM_VB_seed1"].eval.checkpoint == "../SARM_seed1" and variants["SARM_VB_seed1"].seed == 1
    # On simulator state (base_arg flags joined by '+') there are no pixels to perturb: no VB row.
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:table1,base=configs/sim_sarm.py,base_arg=smoke+state")
    assert c.encoder.kind == "env_state"
    assert [v["name"] for v in c.sweep] == ["SARM", "ReWiND", "Dense", "Sparse", "wo_rewind"]
    with pytest.raises(configlib.ConfigError, match="seeds=-1: need a count of training seeds"):
        configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:table1,seeds=-1")


def test_table1_can_evaluate_a_finished_sweeps_models_on_other_rollouts(tmp_path):
    done = tmp_path / "table1_state"
    for v in ("SARM", "ReWiND", "Dense", "Sparse", "wo_rewind"):
        (done / f"{v}_seed0").mkdir(parents=True)
    arg = f"table1,base=configs/sim_sarm.py,base_arg=smoke+state+mixed_rollouts,seeds=1,checkpoints={done}"
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:{arg}")
    variants = dict(launcher.sweep_variants(c))
    assert {n: v.eval.checkpoint for n, v in variants.items()} == {n: str(done / n) for n in variants}
    assert variants["Dense_seed0"].eval.holdout_from == ("sparse",)  # the variant's own evaluation
    assert dict(variants["SARM_seed0"].eval.rollouts.generate.profiles) == {"expert": 0.4, "average": 0.4, "poor": 0.2}
    # pixels: SARM (VB) reads the finished sweep's SARM of the same seed
    (done / "SARM_VB_seed0").mkdir()
    c = configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:table1,base=configs/sim_sarm.py,base_arg=smoke,"
                              f"seeds=1,checkpoints={done}")
    assert dict(launcher.sweep_variants(c))["SARM_VB_seed0"].eval.checkpoint == str(done / "SARM_seed0")
    (done / "wo_rewind_seed0").rmdir()
    with pytest.raises(configlib.ConfigError, match="no run 'wo_rewind_seed0' there for variant 'wo_rewind_seed0'"):
        configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:{arg}")
    with pytest.raises(configlib.ConfigError, match="checkpoints=/nonexistent: not a directory"):
        configlib.load_config(f"{REPO / 'experiments/sweeps.py'}:table1,checkpoints=/nonexistent")


def test_label_demo_smoke_end_to_end(tmp_path):
    wd = tmp_path / "demo"
    r = launch("--config=configs/label_demo.py:smoke", f"--workdir={wd}")
    assert r.returncode == 0, r.stderr
    metrics = json.loads((wd / "metrics.json").read_text())
    assert metrics["sparse_kept"] + metrics["sparse_not_kept"] == 12
    assert metrics["dense_kept"] + metrics["dense_not_kept"] == 6
    summary = json.loads((wd / "label_summary.json").read_text())
    assert abs(sum(summary["proportions"]["sparse"]) - 1) < 1e-6 and len(summary["proportions"]["dense"]) == 8
    for name in ("labels.npz", "window_example.png", "sample_batch.npz", "annotations.jsonl"):
        assert (wd / name).stat().st_size > 0
    assert len(list(wd.glob("progress_*.png"))) == 1
    # The same annotations labelled from the file give the same labels.
    r = launch("--config=configs/label_demo.py:smoke", f"--workdir={tmp_path / 'again'}",
               "--config.synthetic.enabled=False", f"--config.annotations={wd / 'annotations.jsonl'}")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "again/labels.npz").read_bytes() == (wd / "labels.npz").read_bytes()


def test_parse_arg_types_and_errors():
    a = configlib.parse_arg("smoke,n=3,name=x,flag=false", smoke=False, n=1, name="", flag=True)
    assert (a.smoke, a.n, a.name, a.flag) == (True, 3, "x", False)
    with pytest.raises(configlib.ConfigError, match="expected int"):
        configlib.parse_arg("n=x", n=1)
    with pytest.raises(configlib.ConfigError, match="needs a value"):
        configlib.parse_arg("n", n=1)
    with pytest.raises(configlib.ConfigError, match="'package.module:function'"):
        configlib.resolve_job("sarm_jax.train")


def _bad_annotations(tmp_path):
    path = tmp_path / "ann.jsonl"
    path.write_text(json.dumps({"episode_id": "e0", "task": "t", "num_frames": 600,
                                "annotations": {"sparse": [["A", 0, 599]]}, "mistakes": [[5]]}) + "\n")
    return path


def test_data_error_prints_one_line_without_traceback(tmp_path):
    path = _bad_annotations(tmp_path)
    wd = tmp_path / "wd"
    r = launch("--config=configs/label_demo.py:smoke", f"--workdir={wd}", "--config.synthetic.enabled=False",
               f"--config.annotations={path}")
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        f"error: {path}:1: trajectory 'e0': field 'mistakes': segment 0 must be a pair [start, end] "
        "of integer frames, got [5]"
    ]
    assert sorted(p.name for p in wd.iterdir()) == ["config.json"]  # no labels, no metrics
    source = tmp_path / "not_lerobot"
    source.mkdir()
    r = launch("--config=configs/import_lerobot.py:smoke", f"--workdir={tmp_path / 'imp'}", f"--config.source={source}")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == f"error: {source}/meta/info.json: the LeRobot dataset info is missing"


@pytest.mark.parametrize("how", ["flag", "env"])
def test_verbose_errors_show_the_traceback(tmp_path, how, monkeypatch):
    path = _bad_annotations(tmp_path)
    args = ["--config=configs/label_demo.py:smoke", f"--workdir={tmp_path / 'wd'}",
            "--config.synthetic.enabled=False", f"--config.annotations={path}"]
    if how == "flag":
        args.append("--verbose_errors")
    else:
        monkeypatch.setenv("SARM_TRACEBACK", "1")
    r = launch(*args)
    assert r.returncode == 1
    assert "Traceback" in r.stderr and "AnnotationError: " in r.stderr and "field 'mistakes'" in r.stderr
