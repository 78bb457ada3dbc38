"""Device-time summaries of a jax.profiler trace, for the benchmarks under experiments/.

Record with `jax.profiler.trace(logdir, create_perfetto_trace=True)`; `summarize_trace` reads
the Perfetto JSON that jax.profiler writes and reports, per device, the busy time (union of kernel
intervals), the idle gaps between kernels, the kernel count and the kernels that cost most.
A latency-bound step shows up as many short kernels and a busy fraction well below 1.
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

    def report(self, steps: int = 1, top: int = 20) -> str:
        lines = [f"{self.device}: {self.kernels / steps:.0f} kernels/step, busy {self.busy_us / steps / 1e3:.3f} ms/step "
                 f"of {self.span_us / steps / 1e3:.3f} ms ({self.busy_us / max(self.span_us, 1e-9):.0%})"]
        for name, us, n in self.by_name[:top]:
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


def summarize_trace(logdir: str, group: bool = True) -> list[DeviceSummary]:
    """Per-device kernel statistics of the newest trace under `logdir` (device processes only)."""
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
        tot: dict[str, float] = collections.defaultdict(float)
        cnt: dict[str, int] = collections.Counter()
        for e in kern:
            key = _kernel_family(e["name"]) if group else e["name"]
            tot[key] += e["dur"]
            cnt[key] += 1
        by_name = sorted(((k, v, cnt[k]) for k, v in tot.items()), key=lambda t: -t[1])
        out.append(DeviceSummary(dev, intervals[-1][1] - intervals[0][0], busy, len(kern), by_name))
    return out
