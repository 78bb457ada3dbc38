"""Kernel statistics read off a Perfetto trace (the benchmarks' --profile summaries)."""

import gzip
import json

import pytest

from sarm_jax.profiling import summarize_trace


def write_trace(root, events):
    d = root / "plugins" / "profile" / "2026_01_01_00_00_00"
    d.mkdir(parents=True)
    meta = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
            {"ph": "M", "pid": 7, "name": "process_name", "args": {"name": "/device:GPU:0"}}]
    with gzip.open(d / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": meta + events}, f)


def test_busy_time_is_the_union_of_kernel_intervals_and_families_are_grouped(tmp_path):
    x = lambda pid, ts, dur, name: {"ph": "X", "pid": pid, "tid": 1, "ts": ts, "dur": dur, "name": name}
    write_trace(tmp_path, [
        x(7, 0, 10, "loop_add_fusion.1"), x(7, 5, 10, "loop_add_fusion.12"),  # overlap: union 0..15
        x(7, 20, 30, "gemm_fusion_dot.3"), x(7, 100, 0, "zero_length"),  # a gap 15..20; zero-length ignored
        x(1, 0, 1000, "host_work"),  # host events are not device time
    ])
    (gpu,) = summarize_trace(str(tmp_path))
    assert gpu.device == "/device:GPU:0"
    assert gpu.kernels == 3
    assert gpu.span_us == pytest.approx(50) and gpu.busy_us == pytest.approx(45)
    assert gpu.by_name == [("gemm_fusion_dot", 30, 1), ("loop_add_fusion", 20, 2)]
    text = gpu.report(steps=1, top=5)
    assert "3 kernels/step" in text and "(90%)" in text


def test_a_directory_without_a_trace_names_what_is_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="create_perfetto_trace=True"):
        summarize_trace(str(tmp_path))
