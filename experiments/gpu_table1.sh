#!/usr/bin/env bash
# Table 1 on pixels for one (task, training seed) on a GPU machine that starts empty: the
# task's sets are generated and rendered there (MuJoCo EGL; the GL loaders unpacked first),
# then the chosen variants train and evaluate in one sweep process.  Each finished variant's
# evaluation files are copied to $OUT as soon as they exist, so a run cut off at its time
# limit still returns what finished.
#
#   bash experiments/gpu_table1.sh TASK SEED [VARIANTS] [-- launch.py overrides...]
#
# TASK cube_lift | unload; VARIANTS comma-separated (default the six of Table 1).  Results:
# $OUT/<task>/<variant>_seed<k>/{holdout_eval,rollout_eval,config}.json, $OUT/<task>/launch.log
# and timings.txt; tabulate them with `python -m sarm_jax.evaluators.reward_table $OUT/<task> ...`.
# BASE_ARG adds variants of configs/sim_sarm.py joined by '+' (BASE_ARG=smoke: a quick check).
set -uo pipefail
task=$1 seed=$2
variants=${3:-SARM,ReWiND,Dense,Sparse,wo_rewind,SARM_VB}
shift $(( $# < 3 ? $# : 3 ))
[ "${1:-}" = "--" ] && shift
case $task in cube_lift) base_arg=resolution=64${BASE_ARG:++$BASE_ARG} ;; unload) base_arg=unload${BASE_ARG:++$BASE_ARG} ;;
  *) echo "error: TASK must be cube_lift or unload, got '$task'" >&2; exit 2 ;; esac
if [ -d .whl ] && ! python3 -c "import mujoco, ml_collections" 2>/dev/null; then  # carried packages
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" \
    .whl/*.whl $(ls .whl_mj/*.whl 2>/dev/null) && export PYTHONPATH="$HOME/site:${PYTHONPATH:-}" || exit 1
fi
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
OUT=${OUT:-/tmp/gpu_table1}
dest=$OUT/$task work=/tmp/table1_$task
mkdir -p "$dest"
procs=$(( $(nproc) > 4 ? $(nproc) - 2 : 2 ))
only=$(echo "$variants" | tr ',' '\n' | sed "s/\$/_seed$seed/" | paste -sd, -)
{ nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; echo "cores $(nproc)"; } > "$dest/timings.txt"
copy() {
  for d in "$work"/*_seed*/; do
    [ -f "$d/rollout_eval.json" ] || continue
    mkdir -p "$dest/$(basename "$d")"
    cp "$d"/*.json "$dest/$(basename "$d")/" 2>/dev/null
  done
  cp "$work"/summary.* "$dest/" 2>/dev/null
}
start=$(date +%s)
# seeds=SEED+1 names the runs <variant>_seed0..SEED; --only keeps this seed's
python3 launch.py --config="experiments/sweeps.py:table1,base=configs/sim_sarm.py,base_arg=$base_arg,seeds=$((seed + 1))" \
  --only="$only" --workdir="$work" \
  --config.data.datasets.sparse.generate.render_processes=$procs \
  --config.data.datasets.dense.generate.render_processes=$procs \
  --config.eval.rollouts.generate.render_processes=$procs "$@" > "$dest/launch.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null; copy' TERM INT
seen=""
while kill -0 $pid 2>/dev/null; do
  copy
  for d in "$dest"/*_seed*/; do
    [ -d "$d" ] && [[ " $seen " != *" $d "* ]] && { seen="$seen $d"; echo "$(basename "$d") done at $(( $(date +%s) - start )) s" >> "$dest/timings.txt"; }
  done
  sleep 10
done
wait $pid; rc=$?
copy
echo "exit $rc after $(( $(date +%s) - start )) s" >> "$dest/timings.txt"
exit $rc
