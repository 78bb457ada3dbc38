"""Every notebook's code cells run, in order, against the current library (no Jupyter needed),
each says what it reproduces and is committed with its outputs, and executing one writes a copy.

The notebooks that draw a job's results from its workdir run inside the tests that build such a
workdir (named below); 02 and 05 also run here as committed, on experiments/results."""

import json
import sys
from pathlib import Path

import pytest
from scripts import run_notebook

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
RUN_ON_A_WORKDIR_BY = {
    "02_table1.ipynb": "tests/reward/test_table1.py",
    "03_table3.ipynb": "tests/policy/test_table3.py",
    "04_raql.ipynb": "tests/rl/test_raql_job.py",
    "05_ablations.ipynb": "tests/tables/test_reward_table.py",
}


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("name", sorted(RUN_ON_A_WORKDIR_BY))
def test_workdir_notebooks_run_in_their_job_tests(name):
    assert (REPO / "notebooks" / name).exists()
    assert f'run_notebook("notebooks/{name}")' in (REPO / RUN_ON_A_WORKDIR_BY[name]).read_text()


@pytest.mark.parametrize("path", [p for p in NOTEBOOKS if p.name not in RUN_ON_A_WORKDIR_BY], ids=lambda p: p.name)
def test_notebook_runs(path):
    run_notebook(str(path.relative_to(REPO)))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_says_what_it_reproduces_and_is_committed_with_its_outputs(path):
    nb = json.loads(path.read_text())
    first = "".join(nb["cells"][0]["source"])
    assert nb["cells"][0]["cell_type"] == "markdown" and "**Reproduces**" in first.split("\n\n")[1]
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert [c["execution_count"] for c in code] == list(range(1, len(code) + 1))  # every cell ran, in order
    assert sum(len(c["outputs"]) for c in code) >= 2
    text = path.read_text()
    assert str(REPO) not in text and "/tmp/" not in text and "/root" not in text and "/home/" not in text


def test_table1_and_ablation_notebooks_build_from_experiments_results(capsys):
    ns = run_notebook("notebooks/02_table1.ipynb")
    assert [r["variant"] for r in ns["rows"]] == ["SARM", "ReWiND", "Dense", "Sparse", "wo_rewind", "SARM_VB"]
    assert all(r["seeds"] == 5 for r in ns["rows"])
    out = capsys.readouterr().out
    assert "the rebuilt table matches experiments/results/table1_cube_lift_pixels.csv (6 variants)" in out
    assert "table1_cube_lift_state.csv: SARM rho 0.982 [0.906, 1.000], Demo MSE 0.0041" in out
    ns = run_notebook("notebooks/05_ablations.ipynb")
    assert {k: b for k, (b, _) in ns["tables"].items()} == {
        "frame_gap": "gap1", "layers": "layers2", "observation_steps": "steps8", "frame_gap_unload": "gap2"}
    rows = {r["variant"]: r for r in ns["tables"]["frame_gap"][1]}
    assert rows["gap2"]["rho_gap1_minus"] == pytest.approx(-0.00888888888888891) and rows["gap1"]["seeds"] == 3
    out = capsys.readouterr().out
    pixel = sorted(p.name for p in (REPO / "experiments/results").glob("*_pixels*.csv") if not p.name.startswith("table1_"))
    assert f"pixel tables in experiments/results besides Table 1: {', '.join(pixel) or 'none'}\n" in out
    for name in pixel:  # every row, with the time prior beside the model
        for r in ns["read_table"](REPO / "experiments/results" / name):
            assert (f"\n{r['variant']} | {r['seeds']} | {r['demo_mse']:.4f} [{r['demo_mse_lo']:.4f}, "
                    f"{r['demo_mse_hi']:.4f}] | {r['linear_demo_mse']:.4f} | ") in out


def test_executing_writes_a_copy_unless_in_place(tmp_path, monkeypatch):
    from experiments import execute_notebook as ex

    source = REPO / "notebooks/01_labels_and_windows.ipynb"
    before = source.read_bytes()
    copy = ex.main(["notebooks/01_labels_and_windows.ipynb", f"--output={tmp_path / 'out.ipynb'}"])
    assert copy == tmp_path / "out.ipynb" and source.read_bytes() == before
    outputs = [o for c in json.loads(copy.read_text())["cells"] if c["cell_type"] == "code" for o in c["outputs"]]
    assert "alpha_bar = [0.6 0.4]\n" in outputs[0]["text"]
    assert any("image/png" in o.get("data", {}) for o in outputs)
    assert ex.default_output("notebooks/01_labels_and_windows.ipynb") == REPO / "workdirs/notebooks/01_labels_and_windows.ipynb"
    # --in-place rewrites the notebook itself (here a copy of it inside the repository's tree).
    inside = REPO / "workdirs" / "test_in_place" / "nb.ipynb"
    inside.parent.mkdir(parents=True, exist_ok=True)
    bare = json.loads(before)
    for c in bare["cells"]:
        if c["cell_type"] == "code":
            c["outputs"], c["execution_count"] = [], None
    inside.write_text(json.dumps(bare))
    try:
        assert ex.main([str(inside.relative_to(REPO)), "--in-place"]) == inside
        cells = [c for c in json.loads(inside.read_text())["cells"] if c["cell_type"] == "code"]
        assert cells[1]["execution_count"] == 2 and cells[1]["outputs"][0]["text"][0] == "alpha_bar = [0.6 0.4]\n"
    finally:
        inside.unlink()
        inside.parent.rmdir()
    for argv, message in ((["notebooks/none.ipynb"], "error: notebook notebooks/none.ipynb: no such file"),
                          (["notebooks/01_labels_and_windows.ipynb", "--in-place", "--output=x.ipynb"],
                           "error: --in-place and --output both name where the notebook goes; give one"),
                          (["notebooks/01_labels_and_windows.ipynb", "--inplace"],
                           "error: expected NAME=VALUE, --in-place or --output=PATH after the notebook, got '--inplace'")):
        with pytest.raises(SystemExit) as e:
            ex.main(argv)
        assert str(e.value) == message
