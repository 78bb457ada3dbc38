#!/usr/bin/env bash
# GPU benchmark driver: runs the benchmarks of this folder one after another on one GPU
# machine, each under its own time limit, logging every part as it goes.
#
#   bash experiments/benchmarks/gpu_round.sh [PARTS]
#
# Run it from the repository root with the project installed (`pip install -e '.[cuda]'`).
# Logs go to $OUT (default /tmp/gpu_round): machine.txt (GPU, CPU cores, jax version) and one
# <part>.log per step.  Measured figures are in experiments/benchmarks/RESULTS.md.
#
# PARTS: a comma-separated list of the parts below, run in this order; "all" (the default,
# about 10 minutes) is every reward-model part (train, label, profile, probes).
#   train     the paper-size training step at batch 64, 256 and 1,024 (300 steps at 64);
#   label     whole-dataset labelling with and without the CLIP cache (24,000 frames, the
#             fastest of 3 runs per dataset);
#   profile   a device trace of the batch-64 step (kernel families, busy fraction, costliest
#             model operations) and its optimized HLO;
#   probes    CLIP alone and host-to-device copies;
#   policy    (named only) the diffusion policy's BC/RA-BC step and chunk latency at batch 256,
#             1,024 worlds x 1,000 steps of closed-loop evaluation, online RA-QL collection at
#             1,024 and 8,192 worlds, and LeRobot's DiffusionPolicy of the same size when its
#             wheels are in .whl_lerobot (about 9 minutes).
# MuJoCo / MJX wheels in .whl_mj are installed with .whl's.
set -uo pipefail
what=${1:-all}
if [ -d .whl ]; then  # optional: local packages for a machine without a package index
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" \
    .whl/*.whl $(ls .whl_mj/*.whl 2>/dev/null) && export PYTHONPATH="$HOME/site:${PYTHONPATH:-}" || exit 1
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
has() { [[ ",$what," == *",$1,"* || ($what == all && $1 != policy) ]]; }

T="python3 experiments/benchmarks/sarm_train_throughput.py"
L="python3 experiments/benchmarks/sarm_label_throughput.py --source=dataset --clip=vit-b32 --frames=500"
P="python3 experiments/benchmarks/policy_train_throughput.py"
E="python3 experiments/benchmarks/policy_eval_throughput.py"
Q="python3 experiments/benchmarks/raql_online_throughput.py"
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
if has policy; then
  step policy_train 90 $P --batch=256 --steps=300 --obs_dim=36 --action_dim=7
  step policy_eval 120 $E --policy=diffusion --json="$OUT/policy_eval.json"
  step raql_online 200 $Q --worlds=1024,8192
  if [ -d .whl_lerobot ]; then  # its own site folder: LeRobot's pins must not replace the project's
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/lerobot_site \
      .whl_lerobot/*.whl && step lerobot_policy 120 env PYTHONPATH=/tmp/lerobot_site \
      python3 experiments/benchmarks/lerobot_diffusion_baseline.py --batch=256 --env_dim=22
  fi
fi
ls -la "$OUT"
