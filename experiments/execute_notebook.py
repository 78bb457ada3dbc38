"""Runs a notebook's code cells in order in one namespace (no Jupyter), from the repository
root, and optionally stores what each cell printed and drew as its outputs, so that a notebook
is committed with the full-size results it builds.

    python experiments/execute_notebook.py notebooks/05_ablations.ipynb [NAME=VALUE ...]

sets the environment variables NAME=VALUE (the notebooks read their workdirs from them) and
rewrites the notebook with its outputs: stdout as a stream, each open matplotlib figure as a
PNG.  The tests run the same loop without storing anything (`execute(path)`).
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _figures() -> list[dict]:
    import matplotlib.pyplot as plt

    out = []
    for n in plt.get_fignums():
        buf = io.BytesIO()
        plt.figure(n).savefig(buf, format="png", dpi=80)
        out.append({"output_type": "display_data", "metadata": {},
                    "data": {"image/png": base64.b64encode(buf.getvalue()).decode("ascii"), "text/plain": ["<Figure>"]}})
    plt.close("all")
    return out


def execute(path, store: bool = False) -> dict:
    """Executes the notebook at `path` (relative to the repository root or absolute); with
    `store`, writes each code cell's outputs back into the file.  Returns the namespace."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = REPO / path
    nb = json.loads(path.read_text())
    namespace = {"__name__": "__notebook__"}
    cwd = os.getcwd()
    os.chdir(REPO)
    # Run as a script, this file puts experiments/ first on the path, not the root the notebooks
    # import from (`experiments.tables`).
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    try:
        count = 0
        for cell in nb["cells"]:
            if cell["cell_type"] != "code":
                continue
            count += 1
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf) if store else contextlib.nullcontext():
                exec(compile("".join(cell["source"]), f"{path.name}[cell {count - 1}]", "exec"), namespace)  # noqa: S102
            if store:
                text = buf.getvalue()
                cell["outputs"] = ([{"output_type": "stream", "name": "stdout", "text": text.splitlines(keepends=True)}]
                                   if text else []) + _figures()
                cell["execution_count"] = count
                sys.stdout.write(text)
    finally:
        os.chdir(cwd)
        plt.close("all")
    if store:
        from sarm_jax.fileio import atomic_write_text

        atomic_write_text(path, json.dumps(nb, indent=1, ensure_ascii=False) + "\n")
    return namespace


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        raise SystemExit(__doc__)
    for item in argv[1:]:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"expected NAME=VALUE after the notebook, got {item!r}")
        os.environ[name] = value
    execute(argv[0], store=True)


if __name__ == "__main__":
    main()
