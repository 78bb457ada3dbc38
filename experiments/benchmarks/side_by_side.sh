#!/usr/bin/env bash
# One benchmark of two checkouts timed alternately on one GPU, for a before/after figure:
#
#   git archive <base commit> sarm_jax experiments configs | tar -x -C /tmp/base
#   bash experiments/benchmarks/side_by_side.sh /tmp/base "--fuse=1" . "" [ROUNDS]
#
# BASE_ARGS / NEW_ARGS: extra options of each checkout's benchmark (a checkout before the
# per-backend defaults needs --fuse=1 for the GPU path).  Each round runs both, base first.
# BENCH (default sarm_train_throughput.py) and BENCH_ARGS (default --batch=64 --steps=300, the
# paper's size) choose the benchmark, e.g. the diffusion policy's step before and after a change:
#
#   BENCH=policy_train_throughput.py BENCH_ARGS="--batch=256 --steps=300 --obs_dim=36 --action_dim=7" \
#     bash experiments/benchmarks/side_by_side.sh /tmp/base "" . ""
#
# Logs to $OUT/side_by_side.log (default /tmp).
set -uo pipefail
base=$1 base_args=$2 new=$3 new_args=$4 rounds=${5:-2}
bench=${BENCH:-sarm_train_throughput.py}
bench_args=${BENCH_ARGS:---batch=64 --steps=300}
OUT=${OUT:-/tmp}
export PYTHONUNBUFFERED=1
run() {  # run LABEL DIR ARGS
  (cd "$2" && PYTHONPATH="$PWD:${PYTHONPATH:-}" timeout 150 python3 "experiments/benchmarks/$bench" \
    $bench_args $3) 2>&1 | grep -E "samples/s|steps_per_s|latency_ms|Error" | sed "s/^/$1: /" | tee -a "$OUT/side_by_side.log"
}
for i in $(seq "$rounds"); do
  run "base $i" "$base" "$base_args"
  run "new $i" "$new" "$new_args"
done
