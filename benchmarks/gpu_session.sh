#!/usr/bin/env bash
# The GPU measurements, in device calls of at most 10 minutes each (after the two Warp staging calls
# of ../shared/device/stage-warp.sh). Each step is time-limited so a slow one cannot eat the others;
# results land in $OUT (at most 8 files come back: keep it to these). Packings are cached under
# /tmp/warp_dem_packings, which survives between calls while the machine stays warm.
#
#   device run, carry [".device/warp2"]:
#     bash .device/warp1/setup.sh && export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh A
#   next call (machine still warm, nothing carried):
#     export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh B
#
# What is left to measure after the H100 session of 2026-12-13 (benchmarks/RESULTS.md), one part per call:
# A: correctness check, where a flowing drawdown step goes (it was 4.5x the benchmark box's step), the box
#    profile after the listing and health fixes, the finer slot sweep (105-115 mm) of issue 9.
# B: the 64-case drawdown batch (progress lines give the rate even if the call's limit stops it).
# C, D: paper-scale speed-accuracy (1 s after gate opening; the stored reference of C is reused by D while
#    the machine stays warm, /tmp/warp_dem_sa), then the paper-scale liquid-fraction check.
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/warp_dem_out}
mkdir -p "$OUT"
export WARP_DEM_CACHE=/tmp/warp_dem_packings
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
step() { local limit=$1; shift; echo "== $(date +%T) $* (limit ${limit}s)"; timeout "$limit" "$@" 2>&1 | grep -v '^Module\|^Warp'; }
STUDY="python examples/drawdown_study.py run --device cuda:0"
case "${1:-A}" in
A)
  step 75 python benchmarks/gpu_check.py
  step 90 python benchmarks/profile_step.py --scene drawdown --preset paper --steps 2000 --json "$OUT/profile_dd.json"
  step 70 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws hertz,elb --force-modes particle,contact \
      --steps 200 --json "$OUT/bench_engine.json"
  step 40 python benchmarks/profile_step.py --sizes 27000,1000000 --laws elb --force-mode contact --json "$OUT/profile.json"
  step 300 $STUDY --st 0,1.8,2.0 --ced "" --rolling 0.2 --skip-single --set slot_width=0.105,0.11,0.115 --out "$OUT/slot"
  ;;
B)
  step 580 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --skip-single --json "$OUT/bench_drawdown.json"
  ;;
C)
  # The float64 reference (dt 2.5% T_R, ~0.8M steps for 1 s) dominates; variants are stored one file each
  # under $OUT/sa/drawdown/variants and reused by part D (copy them back in before running D).
  step 580 python benchmarks/speed_accuracy.py --level drawdown --device cuda --preset paper --end-time 1.0 \
      --only "dt 5%,dt 10%,dt 20%,dt 40%" --out /tmp/warp_dem_sa
  cp -r /tmp/warp_dem_sa "$OUT/sa"
  ;;
D)
  step 330 python benchmarks/speed_accuracy.py --level drawdown --device cuda --preset paper --end-time 1.0 \
      --only "float32,E x0.1,E x0.01,CG 1.5,CG 2,f32 dt 20%" --out /tmp/warp_dem_sa
  cp -r /tmp/warp_dem_sa "$OUT/sa"
  step 250 $STUDY --st 1.8,2.0 --ced "" --rolling 0.2 --skip-single --set liquid_fraction=0.02,0.10 --out "$OUT/lf"
  ;;
esac
# One archive of everything (only files at most two folders down come back, at most 8 of them).
(cd "$OUT" && tar czf all.tgz --remove-files --exclude all.tgz -- * && ls -la all.tgz)
echo "== $(date +%T) done"
