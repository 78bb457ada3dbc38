"""Every notebook's code cells run, in order, against the current library (no Jupyter needed).

The notebooks that draw a job's results from its workdir run inside the tests that build such a
workdir (named below); here they would only meet a missing folder."""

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
