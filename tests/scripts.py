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
    import json
    import os

    import matplotlib

    matplotlib.use("Agg")
    path = REPO / relative
    namespace = {"__name__": "__notebook__"}
    cwd = os.getcwd()
    os.chdir(REPO)
    try:
        for i, cell in enumerate(c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"):
            exec(compile("".join(cell["source"]), f"{path.name}[cell {i}]", "exec"), namespace)  # noqa: S102
    finally:
        os.chdir(cwd)
        matplotlib.pyplot.close("all")
    return namespace
