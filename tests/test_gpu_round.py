"""experiments/benchmarks/gpu_round.sh: every benchmark command it runs parses.

GPU calls are scarce (minutes of a session's budget each): an unknown flag or value in the
script must fail here, not on the GPU machine.
"""

import re
import shlex

import pytest
from scripts import REPO, load_script

SCRIPT = REPO / "experiments" / "benchmarks" / "gpu_round.sh"


def _commands(text: str) -> dict[str, list[list[str]]]:
    """The argument lists of the script's train ($T $B ...) and label ($L ...) benchmark calls."""
    vars_ = {k: shlex.split(v.strip('"')) for k, v in re.findall(r'^(B|L)="?(.*?)"?$', text, re.M)}
    lines = text.replace("\\\n", " ").splitlines()
    out = {"train": [], "label": []}
    for line in lines:
        if line.lstrip().startswith("#"):
            continue
        for kind, marker, prefix in (("train", "$T $B", vars_["B"]), ("label", "$L", vars_["L"][2:])):
            if marker in line:
                rest = line.split(marker, 1)[1].replace('"$OUT/prof"', "/tmp/prof").replace("$OUT", "/tmp")
                out[kind].append(prefix + shlex.split(rest))
    return out


def test_every_benchmark_command_of_the_script_parses(capsys):
    commands = _commands(SCRIPT.read_text())
    assert len(commands["train"]) >= 5 and len(commands["label"]) >= 2, commands
    train = load_script("experiments/benchmarks/sarm_train_throughput.py")
    label = load_script("experiments/benchmarks/sarm_label_throughput.py")
    for argv in commands["train"]:
        train.parse_args(argv)
    for argv in commands["label"]:
        label.parse_args(argv)
    # The checks fail on what a typo would produce.
    for argv, message in ((["--attention=xla,cudn"], "--attention: unknown 'cudn'; expected a comma-separated list of"),
                          (["--grad_dtype=bf16"], "--grad_dtype: unknown 'bf16'"),
                          (["--dropout=0.1,O"], "--dropout: expected a comma-separated list of floats")):
        with pytest.raises(SystemExit):
            train.parse_args(argv)
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit, match="assemble must be one of"):
        label.parse_args(["--variants=assemble=gpu"])
    with pytest.raises(SystemExit, match="decode_workers must be an integer"):
        label.parse_args(["--variants=decode_workers=eight"])
