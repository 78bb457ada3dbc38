"""experiments/benchmarks/policy_train_throughput.py runs at tiny size and prints its four figures."""

import math

import pytest
from scripts import load_script

pytestmark = pytest.mark.compile_bound


def test_policy_benchmark_prints_every_figure(capsys):
    module = load_script("experiments/benchmarks/policy_train_throughput.py")
    figures = module.main(["--small"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    parsed = {ln.split()[0]: float(ln.split()[1]) for ln in lines}
    assert list(parsed) == list(module.KEYS)
    assert parsed == pytest.approx(figures, rel=1e-2, abs=1e-2)
    assert all(math.isfinite(v) for v in parsed.values())
    assert parsed["bc_steps_per_s"] > 0 and parsed["rabc_steps_per_s"] > 0 and parsed["act_latency_ms_median"] > 0
    assert figures["rabc_overhead_pct"] == pytest.approx(
        100 * (figures["bc_steps_per_s"] / figures["rabc_steps_per_s"] - 1), rel=1e-9)
    with pytest.raises(SystemExit):
        module.parse_args(["--down_dims=256,x"])
    assert "expected a comma-separated list of integers, got '256,x'" in capsys.readouterr().err
