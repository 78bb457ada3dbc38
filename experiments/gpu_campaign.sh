#!/usr/bin/env bash
# One campaign run (experiments/campaign.py) on a GPU machine that starts empty: installs the
# carried wheels (.whl, from requirements.lock), unpacks the carried GL loaders (.gl, for
# MuJoCo's EGL renderer on the NVIDIA driver), then runs the next unfinished runs of the
# tables (one, or several quoted: "T1 T2") within the budget; each table's archive lands in
# $OUT/<TABLE>.tgz.
#
#   bash experiments/gpu_campaign.sh "TABLE [TABLE ...]" BUDGET_S [COMMIT] [-- launch.py overrides...]
#
# Merge what comes back here with `python -m experiments.campaign merge <archive>`.
set -uo pipefail
table=$1 budget=$2 commit=${3:-}
shift $(( $# < 3 ? $# : 3 ))
[ "${1:-}" = "--" ] && shift
if [ -d .gl ]; then for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig; fi
export __EGL_VENDOR_LIBRARY_FILENAMES=${__EGL_VENDOR_LIBRARY_FILENAMES:-/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json}
if [ -d .whl ] && ! python3 -c "import mujoco, ml_collections" 2>/dev/null; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$HOME/site" .whl/*.whl \
    && export PYTHONPATH="$HOME/site:${PYTHONPATH:-}" || exit 1
fi
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
exec python3 -m experiments.campaign run $table --budget_s="$budget" ${commit:+--commit="$commit"} --out="${OUT:-/tmp/campaign_out}" "$@"
