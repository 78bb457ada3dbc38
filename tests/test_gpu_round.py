"""experiments/benchmarks/gpu_round.sh: every benchmark command it runs parses, so an unknown
flag or value fails here rather than on a GPU machine."""

import re
import shlex

import pytest
from scripts import REPO, load_script

SCRIPT = REPO / "experiments" / "benchmarks" / "gpu_round.sh"


def _commands(text: str) -> dict[str, list[list[str]]]:
    """The argument lists of the script's benchmark calls: train ($T ...), label ($L ...), policy
    training ($P ...), policy evaluation ($E ...) and online collection ($Q ...)."""
    defs = {k: shlex.split(v) for k, v in re.findall(r'^(T|L|P|E|Q)="(.*?)"$', text, re.M)}
    markers = (("train", "$T "), ("label", "$L "), ("policy_train", "$P "), ("policy_eval", "$E "), ("online", "$Q "))
    out = {kind: [] for kind, _ in markers}
    for line in text.replace("\\\n", " ").splitlines():
        if line.lstrip().startswith("#"):
            continue
        for kind, marker in markers:
            if marker in line:
                rest = line.split(marker, 1)[1].replace('"$OUT/prof"', "/tmp/prof")
                rest = rest.replace('"$OUT/policy_eval.json"', "/tmp/policy_eval.json")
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
    assert [len(commands[k]) for k in ("policy_train", "policy_eval", "online")] == [1, 1, 1], commands
    policy = load_script("experiments/benchmarks/policy_train_throughput.py").parse_args(commands["policy_train"][0])
    assert (policy.batch, policy.obs_dim, policy.action_dim) == (256, 36, 7)
    evaluation = load_script("experiments/benchmarks/policy_eval_throughput.py").parse_args(commands["policy_eval"][0])
    assert (evaluation.policy, evaluation.worlds, evaluation.steps) == ("diffusion", 1024, 1000)
    online = load_script("experiments/benchmarks/raql_online_throughput.py").parse_args(commands["online"][0])
    assert online.worlds == (1024, 8192)
    # The parser fails on what a typo would produce.
    for argv, message in ((["--batch=64,6x"], "--batch: expected a comma-separated list of integers"),
                          (["--dtype=bf16"], "argument --dtype: invalid choice: 'bf16'")):
        with pytest.raises(SystemExit):
            train.parse_args(argv)
        assert message in capsys.readouterr().err
