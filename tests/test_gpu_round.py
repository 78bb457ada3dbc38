"""experiments/benchmarks/gpu_round.sh: every benchmark command it runs parses, so an unknown
flag or value fails here rather than on a GPU machine."""

import re
import shlex

import pytest
from scripts import REPO, load_script

SCRIPT = REPO / "experiments" / "benchmarks" / "gpu_round.sh"


def _commands(text: str) -> dict[str, list[list[str]]]:
    """The argument lists of the script's train ($T ...) and label ($L ...) benchmark calls."""
    defs = {k: shlex.split(v) for k, v in re.findall(r'^(T|L)="(.*?)"$', text, re.M)}
    out = {"train": [], "label": []}
    for line in text.replace("\\\n", " ").splitlines():
        if line.lstrip().startswith("#"):
            continue
        for kind, marker in (("train", "$T "), ("label", "$L ")):
            if marker in line:
                rest = line.split(marker, 1)[1].replace('"$OUT/prof"', "/tmp/prof")
                out[kind].append(defs[marker[1]][2:] + shlex.split(rest))
    return out


def test_every_benchmark_command_of_the_script_parses(capsys):
    commands = _commands(SCRIPT.read_text())
    assert len(commands["train"]) == 3 and len(commands["label"]) == 2, commands
    train = load_script("experiments/benchmarks/sarm_train_throughput.py")
    label = load_script("experiments/benchmarks/sarm_label_throughput.py")
    parsed = [train.parse_args(argv) for argv in commands["train"]]
    assert [a.batch for a in parsed] == [[64], [256, 1024], [64]] and parsed[2].profile == "/tmp/prof"
    for argv in commands["label"]:
        label.parse_args(argv)
    # The parser fails on what a typo would produce.
    for argv, message in ((["--batch=64,6x"], "--batch: expected a comma-separated list of integers"),
                          (["--dtype=bf16"], "argument --dtype: invalid choice: 'bf16'")):
        with pytest.raises(SystemExit):
            train.parse_args(argv)
        assert message in capsys.readouterr().err
