"""experiments.campaign: which runs a table still needs, archives of finished runs, merging."""

import json
import tarfile

import pytest

from experiments import campaign

TABLE = "table1_cube_lift_pixels"


def _run(root, name, seed, rho=0.8):
    d = root / name
    d.mkdir(parents=True)
    holdout = {"demo_mse": 0.01, "demo_mse_lo": 0.009, "demo_mse_hi": 0.011, "linear_demo_mse": 0.03,
               "const_demo_mse": 0.09, "episodes": ["h0"], "per_episode_mse": [0.01], "mode": "sparse"}
    rollouts = {"rho": rho, "rho_lo": rho - 0.1, "rho_hi": rho + 0.1, "episodes": ["a", "b", "c"],
                "correct": [True, True, False], "SE_correct": 1, "SE_total": 1, "PSE_correct": 1, "PSE_total": 1,
                "FE_correct": 0, "FE_total": 1}
    paced = {**holdout, "demo_mse": 0.02, "linear_demo_mse": 0.05}
    for f, v in (("holdout_eval.json", holdout), ("paced_eval.json", paced), ("rollout_eval.json", rollouts),
                 ("config.json", {"seed": seed}), ("metrics.json", {"rollout_rho": rho})):
        (d / f).write_text(json.dumps(v))
    (d / "checkpoints").mkdir()
    (d / "checkpoints" / "big.bin").write_bytes(b"x" * 1000)  # never packed


def test_todo_is_every_unmerged_run_and_the_sarm_run_each_unmerged_vb_reads(tmp_path):
    runs = [r for r, _ in campaign.planned_runs(TABLE)]
    assert len(runs) == 30 and runs[0] == "SARM_seed0" and runs[-1] == "SARM_VB_seed4"
    assert campaign.todo(TABLE, tmp_path) == runs
    merged = tmp_path / "runs" / TABLE
    for k in range(5):
        _run(merged, f"SARM_seed{k}", k)
        if k != 2:
            _run(merged, f"SARM_VB_seed{k}", k)
    left = campaign.todo(TABLE, tmp_path)
    assert "SARM_seed2" in left and "SARM_VB_seed2" in left and "SARM_seed0" not in left
    assert len(left) == 30 - 9 + 1


def test_archives_hold_finished_runs_and_merge_regenerates_the_table(tmp_path):
    work = tmp_path / "work"
    _run(work, "SARM_seed0", 0, rho=0.9)
    _run(work, "ReWiND_seed0", 0, rho=0.5)
    (work / "Dense_seed0").mkdir()  # started, unfinished: not packed
    log = tmp_path / "launch.log"
    log.write_text("x" * (campaign.LOG_TAIL + 10))
    archive = tmp_path / "out.tgz"
    packed = campaign.pack(TABLE, work, archive, {"table": TABLE, "commit": "abc1234", "machine": "H100; 16 CPU cores"},
                           log)
    assert packed == ["ReWiND_seed0", "SARM_seed0"]
    with tarfile.open(archive) as tar:
        names = sorted(tar.getnames())
        assert f"{TABLE}/SARM_seed0/rollout_eval.json" in names and not any("checkpoints" in n for n in names)
        assert len(tar.extractfile(f"{TABLE}/launch.log").read()) == campaign.LOG_TAIL
        assert json.loads(tar.extractfile(f"{TABLE}/campaign.json").read())["runs"] == packed
    root = tmp_path / "results"
    assert campaign.merge([archive], root) == [TABLE]
    run = root / "runs" / TABLE / "SARM_seed0"
    assert json.loads((run / "provenance.json").read_text()) == {"commit": "abc1234", "machine": "H100; 16 CPU cores"}
    assert sorted(p.name for p in run.iterdir()) == sorted([*campaign.RUN_FILES[:5], "provenance.json"])
    md = (root / f"{TABLE}.md").read_text()
    assert "H100; 16 CPU cores at abc1234" in md and "| ReWiND | 1 |" in md
    assert "| paced Demo MSE [95%] | paced t/(T-1) |" in md and "| 0.0200 [0.0090, 0.0110] | 0.0500 |" in md
    assert campaign.finished(TABLE, root) == {"SARM_seed0", "ReWiND_seed0"}
    (run / "metrics.json").write_text(json.dumps({"kept": True}))
    campaign.merge([archive], root)  # a merged run is kept
    assert json.loads((run / "metrics.json").read_text()) == {"kept": True}


def test_merge_refuses_an_archive_of_no_table(tmp_path):
    bad = tmp_path / "bad.tgz"
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "campaign.json").write_text("{}")
    with tarfile.open(bad, "w:gz") as tar:
        tar.add(tmp_path / "x", arcname="nonsense")
    with pytest.raises(campaign.CampaignError, match=r"bad.tgz: not a campaign archive"):
        campaign.merge([bad], tmp_path / "results")


def test_a_run_stops_at_its_budget_and_still_returns_its_archive(tmp_path, capsys):
    out = tmp_path / "out"
    packed = campaign.run(TABLE, 3, out, tmp_path / "work", "abc1234", [], root=tmp_path / "results")
    assert packed == []
    with tarfile.open(out / f"{TABLE}.tgz") as tar:
        meta = json.loads(tar.extractfile(f"{TABLE}/campaign.json").read())
    assert meta["runs"] == [] and meta["commit"] == "abc1234" and meta["exit"] != 0 and len(meta["todo"]) == 30
    assert "budget of 3 s reached: stopping the sweep" in capsys.readouterr().out
    assert campaign.main(["status", "nope"]) == 2
    assert campaign.collapse_progress(b"a\rtrain 1%\rtrain 2%\nb\r\n") == b"train 2%\nb\n"


def test_tables_over_one_base_share_their_generated_data(tmp_path, capsys):
    campaign._share_data("table1_cube_lift_pixels", tmp_path / "table1_cube_lift_pixels")
    campaign._share_data("recipe_cube_lift_pixels", tmp_path / "recipe_cube_lift_pixels")
    campaign._share_data("table1_unload_pixels", tmp_path / "table1_unload_pixels")
    a, b, c = (tmp_path / t / "data" for t in ("table1_cube_lift_pixels", "recipe_cube_lift_pixels",
                                               "table1_unload_pixels"))
    assert a.resolve() == b.resolve() == (tmp_path / "data_sim_sarm_resolution_64").resolve()
    assert c.resolve() == (tmp_path / "data_sim_sarm_unload").resolve()
    (a / "sparse").mkdir()
    assert (b / "sparse").is_dir()  # one table's set is the other's
    campaign._share_data("table1_cube_lift_pixels", tmp_path / "table1_cube_lift_pixels")  # again: kept
    assert (a / "sparse").is_dir()
    # With less than a minute of the budget left a table is not started.
    assert campaign.run_tables(["table1_unload_pixels"], 30, tmp_path / "out", tmp_path, "abc", []) == {}
    assert "table1_unload_pixels: not started, 30 s of the budget left" in capsys.readouterr().out
