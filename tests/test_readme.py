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
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    # Also this machine's directories, which a stored output or a merged table could carry.
    pattern = re.compile(r"DESIGN\.md|\bshared/|design card|\.tex\b|(?<![\w.])/(work|root|home)/|/tmp/pytest")
    exempt = {"tests/test_readme.py", "tests/test_notebooks.py"}  # the checks themselves
    found = [f"{f}:{i}" for f in files if f not in exempt and f.endswith((".py", ".md", ".ipynb", ".sh", ".toml", ".json", ".csv"))
             for i, line in enumerate((REPO / f).read_text(errors="replace").splitlines(), 1) if pattern.search(line)]
    assert found == []
