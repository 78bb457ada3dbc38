"""Runs a notebook's code cells in order in one namespace (no Jupyter), from the repository
root, and stores what each cell printed and drew as its outputs: stdout as a stream, each open
matplotlib figure as a PNG.

    python experiments/execute_notebook.py notebooks/05_ablations.ipynb [NAME=VALUE ...]
    python experiments/execute_notebook.py notebooks/05_ablations.ipynb --in-place   # to commit
    python experiments/execute_notebook.py notebooks/05_ablations.ipynb --output=x.ipynb

sets the environment variables NAME=VALUE (the notebooks read their inputs from them) and
writes the executed notebook to a copy, `workdirs/notebooks/<name>.ipynb` unless `--output`
names another file; `--in-place` rewrites the notebook itself, which is how the committed
outputs are made.  Paths under the repository are stored relative to it, so no output names
this machine's checkout.  The tests run the same loop without storing anything (`execute(path)`).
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


def default_output(path) -> Path:
    """Where an executed notebook goes unless told otherwise: a copy under workdirs/notebooks/."""
    return REPO / "workdirs" / "notebooks" / Path(path).name


def _relative(text: str) -> str:
    """`text` with the repository's absolute path removed from the paths under it."""
    return text.replace(str(REPO) + os.sep, "").replace(str(REPO), ".")


def execute(path, output=None) -> dict:
    """Executes the notebook at `path` (relative to the repository root or absolute); with
    `output` (a path, may be `path` itself), writes the notebook there with each code cell's
    outputs.  Returns the namespace."""
    store = output is not None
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
                text = _relative(buf.getvalue())
                cell["outputs"] = ([{"output_type": "stream", "name": "stdout", "text": text.splitlines(keepends=True)}]
                                   if text else []) + _figures()
                cell["execution_count"] = count
                sys.stdout.write(text)
    finally:
        os.chdir(cwd)
        plt.close("all")
    if store:
        from sarm_jax.fileio import atomic_write_text

        atomic_write_text(REPO / output, json.dumps(nb, indent=1, ensure_ascii=False) + "\n")
    return namespace


def main(argv=None) -> Path:
    """The command line above; returns the path the executed notebook was written to."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0].startswith("-"):
        raise SystemExit(__doc__)
    notebook, output, in_place = argv[0], None, False
    if not (REPO / notebook).is_file():
        raise SystemExit(f"error: notebook {notebook}: no such file")
    for item in argv[1:]:
        if item == "--in-place":
            in_place = True
            continue
        if item.startswith("--output="):
            output = Path(item.split("=", 1)[1]).absolute()  # relative to where the command runs
            continue
        name, sep, value = item.partition("=")
        if not sep or item.startswith("-"):
            raise SystemExit(f"error: expected NAME=VALUE, --in-place or --output=PATH after the notebook, got {item!r}")
        os.environ[name] = value
    if in_place and output is not None:
        raise SystemExit("error: --in-place and --output both name where the notebook goes; give one")
    target = REPO / notebook if in_place else (output if output is not None else default_output(notebook))
    target.parent.mkdir(parents=True, exist_ok=True)
    execute(notebook, output=target)
    print(f"executed notebook -> {_relative(str(target))}", file=sys.stderr)
    return target


if __name__ == "__main__":
    main()
