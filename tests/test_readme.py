"""The README's commands name configs, variants and fields that exist, and no file of the
repository points at something outside it."""

import re
import shlex
import subprocess
from pathlib import Path

from sarm_jax import configlib

REPO = Path(__file__).resolve().parents[1]


def readme_commands() -> list[list[str]]:
    text = re.sub(r"\\\n\s*", " ", (REPO / "README.md").read_text())
    return [shlex.split(line.strip().split("#")[0]) for line in text.splitlines()
            if line.strip().startswith("python launch.py --config=configs/") and "<name>" not in line]


def test_readme_commands_resolve_against_the_configs():
    commands = readme_commands()
    assert len(commands) == 3  # the LeRobot recipe: import, train, label
    for argv in commands:
        spec = next(a.split("=", 1)[1] for a in argv if a.startswith("--config="))
        config = configlib.load_config(str(REPO / spec))
        keys = [a[len("--config."):].split("=", 1)[0] for a in argv if a.startswith("--config.")]
        configlib.check_override_keys(config, keys)  # raises naming an unknown field
        assert any(a.startswith("--workdir=") for a in argv), argv


def test_no_file_refers_outside_the_repository():
    """A document cited by name is one of the repository's (README.md, RESULTS.md, ...); the paper
    is cited by title and arXiv id, never by a source file; and no file carries a directory of
    the machine that wrote it (a stored output, a merged table's header)."""
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    tracked = {Path(f).name for f in files}
    document = re.compile(r"\b[A-Z][A-Z0-9]*\.md\b")
    elsewhere = re.compile(r"\.tex\b|(?<![\w.])/(work|root|home)/|/tmp/pytest")
    exempt = {"tests/test_readme.py", "tests/test_notebooks.py"}  # the checks themselves

    def outside(line: str) -> bool:
        return bool(elsewhere.search(line)) or any(m not in tracked for m in document.findall(line))

    found = [f"{f}:{i}" for f in files if f not in exempt and f.endswith((".py", ".md", ".ipynb", ".sh", ".toml", ".json", ".csv"))
             for i, line in enumerate((REPO / f).read_text(errors="replace").splitlines(), 1) if outside(line)]
    assert found == []
