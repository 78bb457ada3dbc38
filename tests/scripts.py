"""Scripts outside the package (benchmarks under experiments/) imported as modules by the tests."""

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load_script(relative: str):
    """The module of the script at `relative` (to the repository root), freshly executed."""
    path = REPO / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_notebook(relative: str) -> dict:
    """Executes the code cells of the notebook at `relative`, in order, in one namespace (no
    Jupyter), from the repository root; returns the namespace."""
    from experiments.execute_notebook import execute

    return execute(relative)
