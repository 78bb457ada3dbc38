#!/usr/bin/env bash
# GPU benchmark driver: runs the reward-model benchmarks of this folder one after another on
# one GPU machine, each under its own time limit, logging every part as it goes.
#
#   bash experiments/benchmarks/gpu_round.sh [PARTS]
#
# Run it from the repository root with the project installed (`pip install -e '.[cuda]'`).
# Logs go to $OUT (default /tmp/gpu_round): machine.txt (GPU, CPU cores, jax version) and one
# <part>.log per step.  Measured figures are in experiments/benchmarks/RESULTS.md.
#
# PARTS: a comma-separated list of the parts below, run in this order; "all" (the default,
# about 10 minutes) is every part.
#   train     the paper-size training step at batch 64, 256 and 1,024 (300 steps at 64);
#   label     whole-dataset labelling with and without the CLIP cache (24,000 frames, the
#             fastest of 3 runs per dataset);
#   profile   a device trace of the batch-64 step (kernel families, busy fraction, costliest
#             model operations) and its optimized HLO;
#   probes    CLIP alone and host-to-device copies.
set -uo pipefail
what=${1:-all}
if [ -d .whl ]; then  # optional: local packages for a machine without a package index
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl \
    && export PYTHONPATH="$HOME/site:${PYTHONPATH:-}" || exit 1
fi
export PYTHONPATH="$PWD:${PYTHONPATH:-}"
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/gpu_round}
mkdir -p "$OUT"
{ nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc; python3 -c "import jax; print(jax.__version__)"; } \
  | tee "$OUT/machine.txt"

step() {  # step NAME SECONDS command...
  local name=$1 limit=$2
  shift 2
  echo "== $name (limit ${limit}s): $*"
  timeout "$limit" "$@" 2>&1 | grep -v -i -E "warn|shards" | tee "$OUT/$name.log"
}
has() { [[ ",$what," == *",$1,"* || $what == all ]]; }

T="python3 experiments/benchmarks/sarm_train_throughput.py"
L="python3 experiments/benchmarks/sarm_label_throughput.py --source=dataset --clip=vit-b32 --frames=500"
if has train; then
  step train 120 $T --batch=64 --steps=300
  step train_batches 120 $T --batch=256,1024 --steps=50
fi
if has label; then
  step label 280 $L --episodes=48 --budget-s=240
fi
if has profile; then
  step train_profile 120 env XLA_FLAGS="--xla_dump_to=/tmp/hlo --xla_dump_hlo_as_text" \
    $T --batch=64 --steps=20 --profile="$OUT/prof" --profile_steps=5
  for f in $(ls -S /tmp/hlo/*after_optimizations.txt 2>/dev/null | head -1); do
    gzip -c "$f" > "$OUT/$(basename "$f").gz"
  done
  # Traces live 4 folders down: copy them up to $OUT's top level, one file per configuration.
  for f in $(find "$OUT/prof" -name perfetto_trace.json.gz 2>/dev/null); do
    cp "$f" "$OUT/$(basename "$(dirname "$(dirname "$(dirname "$(dirname "$f")")")")").json.gz"
  done
  rm -rf "$OUT/prof"
fi
if has probes; then
  # CLIP alone and host-to-device copies (the budget stops it before labelling).
  step label_probes 100 $L --episodes=2 --budget-s=45 --clip-probe --h2d-probe
fi
ls -la "$OUT"
