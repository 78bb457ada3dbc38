"""Kernel statistics read off a Perfetto trace (the benchmarks' --profile summaries)."""

import gzip
import json

import pytest

from sarm_jax.profiling import op_path, summarize_trace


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


HLO = """
ENTRY %main {
  %loop_add_fusion.1 = f32[4]{0} fusion(%p), kind=kLoop, metadata={op_name="jit(step)/transpose(jvp(vmap(M.encode)))/backbone/block0/qkv/reduce_sum" source_file="x"}
  ROOT %gemm_fusion_dot.3 = bf16[4]{0} fusion(%a), kind=kCustom, metadata={op_name="jit(step)/jvp(vmap(M.encode))/backbone/block1/mlp_in/dot_general"}
  %loop_add_fusion.12 = f32[4]{0} fusion(%q), kind=kLoop, metadata={op_name="jit(step)/transpose(jvp(vmap(M.encode)))/backbone/block7/qkv/reduce_sum"}
}
"""


def test_kernels_are_grouped_by_the_model_operation_of_their_instruction(tmp_path):
    x = lambda ts, dur, name, hlo_op: {"ph": "X", "pid": 7, "tid": 1, "ts": ts, "dur": dur, "name": name,
                                       "args": {"hlo_op": hlo_op}}
    write_trace(tmp_path, [
        x(0, 10, "loop_add_fusion_1", "command_buffer_2"),  # inside a CUDA graph: named by the kernel
        x(10, 5, "loop_add_fusion_12", "loop_add_fusion.12"),  # another layer's same operation
        x(20, 30, "gemm_fusion_dot_3", "gemm_fusion_dot.3"),
        x(60, 7, "nvjet_sm90_tst_128x160", "command_buffer_2"),  # a library GEMM the module does not name
    ])
    (gpu,) = summarize_trace(str(tmp_path), hlo_text=HLO)
    assert gpu.by_op == [("fwd M.encode/backbone/blockN/mlp_in/dot_general", 30, 1),
                         ("bwd M.encode/backbone/blockN/qkv/reduce_sum", 15, 2),
                         ("nvjet_sm90_tst_128x160", 7, 1)]
    assert "by model operation:" in gpu.report(ops=3) and "by model operation:" not in gpu.report()
    (plain,) = summarize_trace(str(tmp_path))
    assert plain.by_op == []


def test_op_path_drops_the_wrappers_and_folds_layer_indices():
    assert op_path("jit(<lambda>)/transpose(jvp(vmap(StageModel.encode)))/backbone/block7/qkv/reduce_sum") == \
        "bwd StageModel.encode/backbone/blockN/qkv/reduce_sum"
    assert op_path("jit(f)/jvp(vmap(M.encode))/block3/attn/vmap(jit(_where))/select_n") == \
        "fwd M.encode/blockN/attn/jit(_where)/select_n"
    assert op_path("jit(f)/add") == "fwd add" and op_path("") == ""
