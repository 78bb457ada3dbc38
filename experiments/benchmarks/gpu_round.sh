#!/usr/bin/env bash
# One device-tool call that takes issue 5's pending GPU figures, most wanted first, each under
# its own time limit, with every log written to $OUT as it goes (a call cut short still returns
# what finished).  GPU machines are scarce: one call should bring back everything.
#
#   here:    ../shared/tools/device-wheels zstandard tqdm        # fills .whl/ (git-ignored)
#   device:  run(command="bash experiments/benchmarks/gpu_round.sh [PARTS]", carry=[".whl"])
#
# PARTS: a comma-separated list of the parts below, run in this order; "all" (the default, about
# 10 min: what does not fit the call's 600 s is cut, last first) is every part but train_grid.
#   train        the training step (packed storage, subset pre-pass): the defaults against qkv
#                biases over 300 steps (issue 5's figure); then cuDNN's fused attention against
#                XLA's (the default), keys masked or as lengths; then the fastest of those with a
#                float32 and a bf16 first moment, with and without the key/value biases, and
#                with four steps per dispatch;
#   train_grid   float32 gradients (the former default) and bf16 ones with their cast kept (the
#                default), with and without dropout;
#   label        the labelling default with and without the CLIP cache (8 decoding worker
#                processes here, encoder batches joined on the device), then the encode case
#                again in the same process with host staging and with 15 processes (--variants);
#   profile      device traces (kernel families, busy fraction, costliest model operations) and
#                the optimized HLO of the cuDNN-attention steps;
#   probes       CLIP alone and host-to-device copies;
#   flags        the training step under XLA GPU options, one process each.
set -uo pipefail
what=${1:-all}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl \
  && export PYTHONPATH="$HOME/site:$PWD:${PYTHONPATH:-}" || exit 1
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
has() { [[ ",$what," == *",$1,"* || ( $what == all && $1 != train_grid ) ]]; }

T=experiments/benchmarks/sarm_train_throughput.py
B="--batch=64 --steps=60 --fuse=1"
L="python3 experiments/benchmarks/sarm_label_throughput.py --source=dataset --clip=vit-b32 --frames=500"
if has train; then
  # The figure first: the defaults (query biases only since session 13) and the former qkv
  # biases, 300 steps each, in one process (H200, session 13: 10,052 against 9,670).
  step train_default 120 python3 $T $B --steps=300 --attention_biases=q,qkv
  # Then, most wanted first (a machine taken back mid-call still returns what finished): cuDNN's fused
  # attention (BTNH operands: none of the dq/dk/dv transposes of XLA's per-head products, 0.53
  # of 7.4 ms on the H100 in session 9) against the default, with the mask as a bias (padded to
  # an even length) and as key lengths (valid tokens first: no bias); then a float32 and a bf16
  # first moment (train.adam_mu_dtype; bf16 the GPU default since session 11), with and without
  # the key and value biases (model.attention_biases="q": the same functions, a third of the bias
  # gradients).
  step train_attention 170 python3 $T $B --attention=xla,cudnn --attention_keys=mask,lengths
  # The fastest attention and keys of that sweep (XLA with masks if none ran) in the rest.
  best=$(grep -hs "samples/s" "$OUT/train_attention.log" | sort -k3,3nr | head -1 \
    | sed -E 's/.*attention ([a-z]+), keys ([a-z]+),.*/--attention=\1 --attention_keys=\2/')
  [[ $best == --attention=* ]] || best=""
  step train_biases 170 python3 $T $B $best --attention_biases=qkv,q --mu_dtype=float32,bfloat16
  # Four optimizer steps per dispatch (a scan over four batches): what the device's idle time
  # between steps (2% of the step in session 9's profile) is worth.
  step train_scan 100 python3 $T $B $best --attention_biases=q --mu_dtype=bfloat16 --steps_per_call=4
fi
if has train_grid; then
  # Taken in sessions 8 and 9: float32 gradients (the former default) against bf16 ones with
  # their cast kept (the default), with and without dropout, in one process.
  step train_grid 150 python3 $T $B --grad_dtype=float32,bfloat16+copy --dropout=0.1,0
fi
if has label; then
  # The defaults (here: 8 decode processes, batches joined on the device), then host staging and
  # 15 processes again in the same process; 24,000 frames and the fastest of 3 runs per dataset
  # (session 9: single runs of 12,000 frames moved the steady figure by +-30%, 7,290-14,222).
  step label 280 $L --episodes=48 --budget-s=240 --variants="assemble=host;decode_workers=15"
fi
if has profile; then
  step train_profile 120 env XLA_FLAGS="--xla_dump_to=/tmp/hlo --xla_dump_hlo_as_text" \
    python3 $T $B --attention=cudnn --attention_keys=mask,lengths --profile="$OUT/prof" --profile_steps=5
  # The training steps' optimized HLO (the two largest modules; module numbers follow the
  # compile order, mask first), for reading their fusions offline (session 9 has the xla step's).
  for f in $(ls -S /tmp/hlo/*after_optimizations.txt 2>/dev/null | head -2); do
    gzip -c "$f" > "$OUT/$(basename "$f").gz"
  done
  # Traces live 4 folders down, deeper than the device tool brings back: copy them up.
  for f in $(find "$OUT/prof" -name perfetto_trace.json.gz 2>/dev/null); do
    cp "$f" "$OUT/$(basename "$(dirname "$(dirname "$(dirname "$(dirname "$f")")")")").json.gz"
  done
  rm -rf "$OUT/prof"
fi
if has probes; then
  # CLIP alone and host-to-device copies (the budget stops it before labelling; session 6 timed
  # decoding alone with --decode-threads=4,15 --decode-processes=4,8,15).
  step label_probes 100 $L --episodes=2 --budget-s=45 --clip-probe --h2d-probe
fi
if has flags; then
  # XLA options that fuse GEMM epilogues or capture more of the step in CUDA graphs, each in its
  # own process.  Session 9 (H100): all within 2% of the default (8,591 samples/s): cublaslt
  # 8,617, graph_min_graph_size=1 8,625, triton_gemm_any 8,580, command buffers off 8,409;
  # --xla_gpu_enable_triton_gemm=false fails (cublasLtMatmul: "the requested functionality is
  # not supported", with or without command buffers), so it is not run.
  [[ $what != all ]] && step flags_default 80 python3 $T $B
  for f in --xla_gpu_enable_cublaslt=true --xla_gpu_graph_min_graph_size=1 --xla_gpu_enable_command_buffer= \
           --xla_gpu_triton_gemm_any=true; do
    name=$(printf %s "${f#--xla_gpu_}" | tr -c 'a-zA-Z0-9_' '_')
    step "flags_$name" 80 env XLA_FLAGS="$f" python3 $T $B
  done
fi
ls -la "$OUT"
