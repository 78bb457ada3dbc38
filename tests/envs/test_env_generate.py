"""Rendering and the simulated-dataset generator (configs/make_sim_dataset.py:smoke)."""

import jax
import numpy as np
import pytest

from configs import make_sim_dataset as sim_config
from sarm_jax.configlib import ConfigError
from sarm_jax.data.annotations import check_trajectory
from sarm_jax.envs import generate, make_env, render
from sarm_jax.jobs import make_sim_dataset as sim_job

pytestmark = pytest.mark.compile_bound

rlds = pytest.importorskip("sarm_jax.data.rlds", reason="the dataset writer sarm_jax/data/rlds.py is not in this tree")


def test_render_cameras():
    env = make_env("cube_lift")
    qpos = np.stack([np.asarray(env.reset_parts(k)[0]) for k in jax.random.split(jax.random.key(0), 2)])
    imgs = render.render_qpos(env, qpos, cameras=("top", "left_wrist"), size=48)
    assert imgs["top"].shape == (2, 48, 48, 3) and imgs["top"].dtype == np.uint8
    assert imgs["top"].std() > 10  # a scene, not a blank frame
    assert not np.array_equal(imgs["top"][0], imgs["top"][1])  # the cube moved between seeds
    assert not np.array_equal(imgs["top"][0], imgs["left_wrist"][0])
    with pytest.raises(ValueError, match=r"qpos must be \[N, 15\]"):
        render.render_qpos(env, qpos[:, :7])
    with pytest.raises(ValueError, match="unknown cameras"):
        render.render_qpos(env, qpos, cameras=("side",))


def test_config_variants():
    c = sim_config.get_config()
    assert c.job == "sarm_jax.jobs.make_sim_dataset:run" and c.task == "cube_lift"
    sizes = {s.name: (s.episodes, s.annotate, tuple(s.protocols)) for s in c.sets}
    assert sizes == {"lift_rl_demos": (300, 100, ("sparse", "dense")), "lift_sparse": (500, 500, ("sparse",)),
                     "lift_dense": (200, 200, ("dense",)), "lift_eval": (300, 300, ("sparse", "dense"))}
    u = sim_config.get_config("unload,large_eval")
    assert [s.name for s in u.sets] == ["unload_sparse", "unload_dense", "unload_eval", "unload_eval_large"]
    with pytest.raises(ConfigError, match="choose one task variant"):
        sim_config.get_config("cube_lift,unload")
    plan = generate.episode_plan(c.sets[3])
    assert len(plan) == 300 and [f for _, f in plan].count("none") == 100
    assert sum(f in ("miss_giveup", "push_away") for _, f in plan) == 100
    mixed = generate.episode_plan(c.sets[1])
    assert {p: sum(q == p for q, _ in mixed) for p in ("expert", "average", "poor")} == {"expert": 200, "average": 200, "poor": 100}


def test_smoke_dataset(tmp_path):
    cfg = sim_config.get_config("smoke")
    metrics = sim_job.run(cfg, str(tmp_path))
    assert metrics["lift_smoke_demos/episodes_written"] == 3
    demos = rlds.EpisodeDataset.open(tmp_path / "lift_smoke_demos", quiet=True)
    env = make_env("cube_lift")
    assert len(demos) == 3
    for i in range(3):
        ep = demos.episode(i)
        assert ep.images["top"].shape == (ep.num_frames, 32, 32, 3) and "left_wrist" in ep.images
        assert ep.joint_state.shape == (ep.num_frames, 14) and ep.action.shape == (ep.num_frames, 7)
        assert ep.tags["source"] == "sim" and ep.tags["outcome"] == "SE" and ep.tags["success"] == "true"
        assert ep.tags["operator_profile"] in ("expert", "average")
        for proto in ("sparse", "dense"):
            assert check_trajectory(ep.annotations[proto], env.protocols[proto], ep.num_frames, ep.mistakes).kept
    assert demos.protocols == {p: tuple(v) for p, v in env.protocols.items()}
    ev = rlds.EpisodeDataset.open(tmp_path / "lift_smoke_eval", quiet=True)
    outcomes = {ev.episode(i).tags["failure"]: ev.episode(i).tags["outcome"] for i in range(len(ev))}
    assert outcomes == {"none": "SE", "hold_outside": "PSE", "miss_giveup": "FE"}
    # a finished set is not regenerated
    again = sim_job.run(cfg, str(tmp_path))
    assert again["lift_smoke_demos/skipped"] == 1.0 and again["lift_smoke_eval/skipped"] == 1.0


def test_interrupted_generation_resumes(tmp_path, monkeypatch):
    cfg = sim_config.get_config("smoke")
    cfg.batch_size = 1
    cfg.sets = (cfg.sets[0],)
    real = generate.render.RenderPool.submit
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        frames = real(*args, **kwargs)

        def wait():  # the third batch's frames never arrive
            calls["n"] += 1
            if calls["n"] == 3:
                raise KeyboardInterrupt("simulated interruption")
            return frames()
        return wait

    monkeypatch.setattr(generate.render.RenderPool, "submit", flaky)
    with pytest.raises(KeyboardInterrupt):
        sim_job.run(cfg, str(tmp_path))
    assert not (tmp_path / "lift_smoke_demos").exists()  # nothing half-written opens as a dataset
    metrics = sim_job.run(cfg, str(tmp_path))
    assert metrics["lift_smoke_demos/episodes_written"] == 1  # two were staged before the interruption
    ds = rlds.EpisodeDataset.open(tmp_path / "lift_smoke_demos", quiet=True)
    assert sorted(ds.episode_ids) == ["lift_smoke_demos_00000", "lift_smoke_demos_00001", "lift_smoke_demos_00002"]
