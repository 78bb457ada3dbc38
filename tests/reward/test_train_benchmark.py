"""experiments/benchmarks/sarm_train_throughput.py runs every layout/option it offers (tiny sizes, CPU)."""

import math
import re

import pytest
from scripts import load_script


def test_train_benchmark_runs_each_configuration(capsys, tmp_path):
    module = load_script("experiments/benchmarks/sarm_train_throughput.py")
    rates = module.main(["--batch=2", "--layers=1", "--d_model=64", "--steps=2", "--dtype=float32",
                         "--layout=flat,flat_unpaired,paired_tree,packed,tree_flatopt", "--mu_dtype=bfloat16",
                         "--grad_dtype=bfloat16+copy", "--gt_prob=0.5", "--prepass=subset", "--fuse=1",
                         "--dropout=0"])
    out = capsys.readouterr().out
    assert len(rates) == 5 and all(math.isfinite(r) and r > 0 for r in rates), out
    assert "failed" not in out
    assert out.count("samples/s") == 5 and out.count("keys mask") == 5
    assert "params flat," in out and "params tree_flatopt" in out
    assert "params flat_unpaired" in out and "params paired_tree" in out and "params packed" in out and "prepass subset" in out
    assert "mu_dtype bfloat16" in out and "grad_dtype bfloat16+copy" in out and "gt_prob 0.5" in out
    assert out.count("biases q,") == 5  # the training configs' default
    # Every storage computes the same first step (same parameters and batch).
    first = [tuple(map(float, m)) for m in re.findall(r"step-0 loss ([\d.]+) grad norm ([\d.]+)", out)]
    assert len(first) == 5 and first[0][1] > 0
    assert all(f == pytest.approx(first[0], rel=1e-4) for f in first), first
    (agree,) = re.findall(r"step-0 agreement over 5 configurations differing in attention/layout: "
                          r"loss rel diff (\S+), grad norm rel diff (\S+)", out)
    assert 0 <= float(agree[0]) < 1e-4 and 0 <= float(agree[1]) < 1e-4
    # Groups: the options other than attention/storage; the varied ones name the group.
    def config(attention, keys):
        return (attention, keys) + (None,) * (len(module.GRID) - 2)
    step0 = {config("xla", "mask"): (1.0, 2.0), config("cudnn", "mask"): (1.01, 2.0),
             config("xla", "lengths"): (1.0, 2.0), config("cudnn", "lengths"): (1.0, 1.0)}
    assert module.step0_agreement(step0) == [
        "step-0 agreement over 2 configurations differing in attention/layout, attention_keys mask: "
        "loss rel diff 1.00e-02, grad norm rel diff 0.00e+00",
        "step-0 agreement over 2 configurations differing in attention/layout, attention_keys lengths: "
        "loss rel diff 0.00e+00, grad norm rel diff 5.00e-01"]
    rates = module.main(["--batch=2", "--layers=1", "--d_model=64", "--steps=2", "--dtype=float32", "--layout=packed",
                         "--gt_prob=0.5", "--attention_keys=lengths", "--attention_biases=qkv,q", "--dropout=0",
                         f"--profile={tmp_path}", "--profile_steps=1"])
    out = capsys.readouterr().out
    assert len(rates) == 2 and all(math.isfinite(r) and r > 0 for r in rates), out
    assert "keys lengths, biases qkv, params packed" in out and "keys lengths, biases q, params packed" in out, out
    assert "step-0 agreement" not in out  # the biases change the arithmetic: nothing to compare
    with_kv, no_kv = [tuple(map(float, m)) for m in re.findall(r"step-0 loss ([\d.]+) grad norm ([\d.]+)", out)]
    assert list(tmp_path.glob("*_lengths_qkv_packed_*/plugins/profile/*/perfetto_trace.json.gz"))  # the profiled steps
    assert no_kv == pytest.approx(first[0], rel=1e-4)  # the default "q" biases, keys as lengths: the same step
    # With key/value biases (zero at initialization): the same loss, and a value-bias gradient too.
    assert with_kv[0] == pytest.approx(first[0][0], rel=1e-4) and with_kv[1] > first[0][1]
    # Two steps per dispatch (train.multi_step's scan): the first of them is the same step 0.
    rates = module.main(["--batch=2", "--layers=1", "--d_model=64", "--steps=4", "--dtype=float32", "--layout=packed",
                         "--mu_dtype=bfloat16", "--grad_dtype=bfloat16+copy", "--gt_prob=0.5", "--prepass=subset",
                         "--fuse=1", "--dropout=0", "--steps_per_call=2"])
    out = capsys.readouterr().out
    assert len(rates) == 1 and math.isfinite(rates[0]) and rates[0] > 0 and "steps/call 2" in out, out
    (scan0,) = [tuple(map(float, m)) for m in re.findall(r"step-0 loss ([\d.]+) grad norm ([\d.]+)", out)]
    assert scan0 == pytest.approx(first[0], rel=1e-4)
