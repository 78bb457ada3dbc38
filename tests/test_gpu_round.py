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
                # $best: options the script picks from an earlier sweep (none if that found nothing).
                rest = (line.split(marker, 1)[1].replace('"$OUT/prof"', "/tmp/prof").replace("$OUT", "/tmp")
                        .replace("$best", ""))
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


def _line(rate: int, attention: str, keys: str) -> str:
    return (f"batch    64: {rate:10d} samples/s  (7.41 ms/step, compile 20.1s, dropout 0.1, fused 1, "
            f"attention {attention}, keys {keys}, biases qkv, params packed; step-0 loss 1.2 grad norm 3.4)")


@pytest.mark.parametrize("log, expected", [
    ([_line(8638, "xla", "mask"), _line(10038, "cudnn", "lengths"), _line(9638, "cudnn", "mask"),
      "('cudnn', 'mask'): failed: XlaRuntimeError: ..."], "--attention=cudnn --attention_keys=lengths"),
    ([_line(8638, "xla", "lengths"), _line(958, "cudnn", "mask")], "--attention=xla --attention_keys=lengths"),
    (["('cudnn', 'mask'): failed: XlaRuntimeError: ..."], ""),
    (None, ""),
])
def test_train_part_carries_the_fastest_attention_into_its_second_sweep(tmp_path, log, expected):
    import subprocess

    text = SCRIPT.read_text()
    snippet = re.search(r"^\s*best=\$\(.*?\n\s*\[\[ \$best .*?$", text, re.S | re.M).group(0)
    if log is not None:
        (tmp_path / "train_attention.log").write_text("\n".join(log) + "\n")
    out = subprocess.run(["bash", "-c", f'OUT="{tmp_path}"\n{snippet}\nprintf %s "$best"'],
                         capture_output=True, text=True, check=True)
    assert out.stdout == expected and out.stderr == ""
