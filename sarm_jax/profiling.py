"""Device-time summaries of a jax.profiler trace, for the benchmarks under experiments/.

Record with `jax.profiler.trace(logdir, create_perfetto_trace=True)`; `summarize_trace` reads
the Perfetto JSON that jax.profiler writes and reports, per device, the busy time (union of kernel
intervals), the idle gaps between kernels, the kernel count and the kernels that cost most.
A latency-bound step shows up as many short kernels and a busy fraction well below 1.
Given the compiled module's text (`jax.jit(f).lower(...).compile().as_text()`), kernels are also
grouped by the model operation they come from (`by_op`): the op_name that XLA records for each
kernel's instruction (the trace names the instruction), reduced to a forward/backward mark and
the module path with layer indices folded ("bwd StageModel.encode/backbone/blockN/qkv/
reduce_sum"), so the cost of, say, every layer's qkv bias gradient reads as one line.  Kernels
the module does not name (library GEMMs inside a CUDA graph, copies) keep their kernel family.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
from dataclasses import dataclass, field


@dataclass
class DeviceSummary:
    device: str
    span_us: float  # first kernel start to last kernel end
    busy_us: float  # union of kernel intervals
    kernels: int
    by_name: list[tuple[str, float, int]] = field(default_factory=list)  # (name, total us, count), costliest first
    by_op: list[tuple[str, float, int]] = field(default_factory=list)  # the same per model operation (`op_path`)

    def report(self, steps: int = 1, top: int = 20, ops: int = 0) -> str:
        """The summary line, the `top` costliest kernel names and the `ops` costliest operations."""
        lines = [f"{self.device}: {self.kernels / steps:.0f} kernels/step, busy {self.busy_us / steps / 1e3:.3f} ms/step "
                 f"of {self.span_us / steps / 1e3:.3f} ms ({self.busy_us / max(self.span_us, 1e-9):.0%})"]
        for name, us, n in self.by_name[:top]:
            lines.append(f"  {us / steps:9.1f} us/step  {n / steps:6.1f}x  {name[:110]}")
        if ops:
            lines.append("  by model operation:")
        for name, us, n in self.by_op[:ops]:
            lines.append(f"  {us / steps:9.1f} us/step  {n / steps:6.1f}x  {name[:110]}")
        return "\n".join(lines)


def _trace_file(logdir: str) -> str:
    files = sorted(glob.glob(os.path.join(logdir, "plugins", "profile", "*", "perfetto_trace.json.gz")))
    if not files:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {logdir}/plugins/profile/: "
                                "was the trace recorded with create_perfetto_trace=True?")
    return files[-1]


def _kernel_family(name: str) -> str:
    # Fusion and kernel names carry numeric suffixes (loop_add_fusion.12); group them by family.
    return re.sub(r"[._]\d+(?=$|[^0-9a-zA-Z])", "", name)


_WRAPPER = re.compile(r"\b(?:transpose|jvp|vmap)\(((?:[^()]|\([^()]*\))*)\)")


def op_path(op_name: str) -> str:
    """"fwd "/"bwd " and the module path of an XLA op_name, without the jit and autodiff
    wrappers and with layer indices folded: "jit(f)/transpose(jvp(vmap(M.encode)))/block3/qkv/
    reduce_sum" -> "bwd M.encode/blockN/qkv/reduce_sum".  An empty name stays empty."""
    if not op_name:
        return ""
    path = re.sub(r"^jit\([^()]*\)/", "", op_name)
    direction = "bwd " if "transpose(" in path else "fwd "
    while True:
        unwrapped = _WRAPPER.sub(r"\1", path)
        if unwrapped == path:
            break
        path = unwrapped
    return direction + re.sub(r"/+", "/", re.sub(r"(block|layer)\d+", r"\1N", path))


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """{instruction name: op_name} of an HLO module's text (instructions with metadata only), also
    under the name with "." as "_", as kernels are named."""
    names = dict(re.findall(r'^\s*(?:ROOT )?%([\w.\-]+) = .*?metadata=\{op_name="([^"]*)"', hlo_text, re.M))
    return {**{k.replace(".", "_"): v for k, v in names.items()}, **names}


def _op_name(event: dict, op_names: dict[str, str]) -> str:
    # Kernels launched inside a CUDA graph name the graph as their instruction; their own name is
    # the fused instruction's (dots as underscores).
    hlo_op = event.get("args", {}).get("hlo_op", "")
    return op_names.get(hlo_op) or op_names.get(event["name"], "")


def summarize_trace(logdir: str, group: bool = True, hlo_text: str = "") -> list[DeviceSummary]:
    """Per-device kernel statistics of the newest trace under `logdir` (device processes only);
    `hlo_text`: the traced module's text, for `by_op` (otherwise empty)."""
    op_names = hlo_op_names(hlo_text) if hlo_text else {}
    with gzip.open(_trace_file(logdir), "rt") as f:
        events = json.load(f)["traceEvents"]
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    devices = {pid: n for pid, n in names.items() if n.startswith("/device:")}
    out = []
    for pid, dev in sorted(devices.items(), key=lambda kv: kv[1]):
        kern = [e for e in events if e.get("ph") == "X" and e.get("pid") == pid and e.get("dur", 0) > 0]
        if not kern:
            continue
        intervals = sorted((e["ts"], e["ts"] + e["dur"]) for e in kern)
        busy, cur_s, cur_e = 0.0, *intervals[0]
        for s, e in intervals[1:]:
            if s > cur_e:
                busy += cur_e - cur_s
                cur_s, cur_e = s, e
            else:
                cur_e = max(cur_e, e)
        busy += cur_e - cur_s
        by_name = _costliest(kern, lambda e: _kernel_family(e["name"]) if group else e["name"])
        by_op = _costliest(kern, lambda e: op_path(_op_name(e, op_names)) or _kernel_family(e["name"])) if op_names else []
        out.append(DeviceSummary(dev, intervals[-1][1] - intervals[0][0], busy, len(kern), by_name, by_op))
    return out


def _costliest(kernels, key) -> list[tuple[str, float, int]]:
    tot: dict[str, float] = collections.defaultdict(float)
    cnt: dict[str, int] = collections.Counter()
    for e in kernels:
        k = key(e)
        tot[k] += e["dur"]
        cnt[k] += 1
    return sorted(((k, v, cnt[k]) for k, v in tot.items()), key=lambda t: -t[1])
