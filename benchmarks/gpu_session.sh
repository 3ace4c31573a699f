#!/usr/bin/env bash
# Everything the GPU still has to measure, in one device call (after the two Warp staging calls of
# ../shared/device/stage-warp.sh). Each step is time-limited so a slow one cannot eat the others;
# results land in $OUT (at most 8 files come back: keep it to these).
#
#   device run, carry [".device/warp2"]:
#     bash .device/warp1/setup.sh && export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/warp_dem_out}
mkdir -p "$OUT"
export WARP_DEM_CACHE=/tmp/warp_dem_packings
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
step() { local limit=$1; shift; echo "== $* (limit ${limit}s)"; timeout "$limit" "$@" 2>&1 | grep -v '^Module\|^ \|^Warp'; }
step 60 python benchmarks/gpu_check.py --out "$OUT"
step 200 python benchmarks/bench_drawdown.py --device cuda:0 --cases 16 --json "$OUT/bench_drawdown.json"
step 330 python examples/drawdown_study.py run --device cuda:0 --out "$OUT/study"
rm -f "$OUT"/gpu_*.npz
