#!/usr/bin/env bash
# The training step of two checkouts timed alternately on one GPU, for a before/after figure:
#
#   git archive <base commit> sarm_jax experiments configs | tar -x -C /tmp/base
#   bash experiments/benchmarks/side_by_side.sh /tmp/base "--fuse=1" . "" [ROUNDS]
#
# BASE_ARGS / NEW_ARGS: extra options of each checkout's sarm_train_throughput.py (a checkout
# before the per-backend defaults needs --fuse=1 for the GPU path).  Each round runs both, base
# first, 300 steps at batch 64 (the paper's size); logs to $OUT/side_by_side.log (default /tmp).
set -uo pipefail
base=$1 base_args=$2 new=$3 new_args=$4 rounds=${5:-2}
OUT=${OUT:-/tmp}
export PYTHONUNBUFFERED=1
run() {  # run LABEL DIR ARGS
  (cd "$2" && PYTHONPATH="$PWD:${PYTHONPATH:-}" timeout 150 python3 experiments/benchmarks/sarm_train_throughput.py \
    --batch=64 --steps=300 $3) 2>&1 | grep -E "samples/s|Error" | sed "s/^/$1: /" | tee -a "$OUT/side_by_side.log"
}
for i in $(seq "$rounds"); do
  run "base $i" "$base" "$base_args"
  run "new $i" "$new" "$new_args"
done
