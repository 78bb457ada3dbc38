"""experiments/benchmarks/sarm_train_throughput.py times the training step on both paths (tiny sizes, CPU)."""

import math

import pytest
from scripts import load_script

pytestmark = pytest.mark.compile_bound


def test_train_benchmark_times_both_paths_from_the_same_first_step(capsys, tmp_path):
    module = load_script("experiments/benchmarks/sarm_train_throughput.py")
    small = ["--batch=2", "--layers=1", "--d_model=64", "--steps=2", "--dtype=float32", "--dropout=0", "--gt_prob=0.5"]
    (cpu,) = module.main(small + ["--fused=0"])
    (gpu,) = module.main(small + ["--fused=1", f"--profile={tmp_path}", "--profile_steps=1"])
    out = capsys.readouterr().out
    assert all(math.isfinite(r) and r > 0 for r, _ in (cpu, gpu)), out
    assert out.count("samples/s") == 2 and "fused False" in out and "fused True" in out
    # The same parameters and batch: the two paths compute the same first step.
    assert cpu[1][1] > 0 and gpu[1] == pytest.approx(cpu[1], rel=1e-4)
    assert list(tmp_path.glob("b2_fused1/plugins/profile/*/perfetto_trace.json.gz"))
    with pytest.raises(SystemExit):
        module.parse_args(["--batch=64,x"])
    assert "--batch: expected a comma-separated list of integers, got '64,x'" in capsys.readouterr().err
