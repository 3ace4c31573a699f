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
# A: GPU correctness check, the whole validation study (39 cases, batched), per-kernel profile at 27k
#    and 1M, Nsight Compute counters of the main kernels at 1M.
# B: the 64-case drawdown batch, slot-width sweep, paper-scale speed-accuracy (1 s), engine re-measure.
# C: liquid-fraction sweep and sensitivity (gate speed, PSD).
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
  step 55 python benchmarks/gpu_check.py
  step 380 $STUDY --out "$OUT/study"
  step 70 python benchmarks/profile_step.py --sizes 27000,1000000 --laws hertz,elb --json "$OUT/profile.json"
  step 55 ncu --clock-control none -k 'regex:compute_forces|kick|list_neighbors' --launch-skip 3 --launch-count 6 \
      --section SpeedOfLight --section MemoryWorkloadAnalysis --section Occupancy --section LaunchStats --csv \
      --log-file "$OUT/ncu_elb_1m.csv" python benchmarks/profile_step.py --sizes 1000000 --laws elb --ncu
  ;;
B)
  step 240 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --skip-single --json "$OUT/bench_drawdown.json"
  step 140 $STUDY --st 0,1.8,2.0 --ced "" --rolling 0.2 --skip-single --set slot_width=0.09,0.10,0.14 --out "$OUT/slot"
  step 150 python benchmarks/speed_accuracy.py --level drawdown --device cuda --preset paper --end-time 1.0 \
      --only "dt 5%,dt 10%,dt 20%,dt 40%,E x0.1,CG 2" --out "$OUT/sa"
  step 50 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws hertz,elb --steps 200 \
      --json "$OUT/bench_engine.json"
  ;;
C)
  step 100 $STUDY --st 1.8,2.0 --ced "" --rolling 0.2 --skip-single --set liquid_fraction=0.02,0.10 --out "$OUT/lf"
  step 200 $STUDY --st 1.8 --ced "" --rolling 0.2 --skip-single --set gate_speed=0.8,3.2 --out "$OUT/sens_gate"
  step 200 $STUDY --st 1.8 --ced "" --rolling 0.2 --skip-single --set psd_exponent=0,-3,-9 --out "$OUT/sens_psd"
  ;;
esac
# One archive of everything (only files at most two folders down come back, at most 8 of them).
(cd "$OUT" && tar czf all.tgz --remove-files --exclude all.tgz -- * && ls -la all.tgz)
echo "== $(date +%T) done"
