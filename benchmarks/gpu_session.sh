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
# B: engine throughput table, the 64-case drawdown batch, slot-width / liquid-fraction sweep, sensitivity.
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/warp_dem_out}
mkdir -p "$OUT"
export WARP_DEM_CACHE=/tmp/warp_dem_packings
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
step() { local limit=$1; shift; echo "== $(date +%T) $* (limit ${limit}s)"; timeout "$limit" "$@" 2>&1 | grep -v '^Module\|^ \|^Warp'; }
study() { python examples/drawdown_study.py run --device cuda:0 "$@"; }
case "${1:-A}" in
A)
  step 55 python benchmarks/gpu_check.py
  step 380 study --out "$OUT/study"
  step 70 python benchmarks/profile_step.py --sizes 27000,1000000 --laws hertz,elb --json "$OUT/profile.json"
  step 55 ncu --clock-control none -k 'regex:compute_forces|kick|list_neighbors' --launch-skip 3 --launch-count 6 \
      --section SpeedOfLight --section MemoryWorkloadAnalysis --section Occupancy --section LaunchStats --csv \
      --log-file "$OUT/ncu_elb_1m.csv" python benchmarks/profile_step.py --sizes 1000000 --laws elb --ncu
  ;;
B)
  step 150 python benchmarks/bench_engine.py --sizes 27000,250000,1000000,4000000 --laws hertz,sjkr,elb --steps 200 \
      --json "$OUT/bench_engine.json"
  step 250 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --skip-single --json "$OUT/bench_drawdown.json"
  step 190 study --st 0,1.8,2.0 --ced "" --rolling 0.2 --skip-single --set slot_width=0.08,0.10,0.14 \
      --set liquid_fraction=0.02,0.05,0.10 --out "$OUT/slot"
  ;;
C)
  step 200 study --st 1.8 --ced "" --rolling 0.2 --skip-single --set gate_speed=0.8,3.2 --out "$OUT/sens_gate"
  step 200 study --st 1.8 --ced "" --rolling 0.2 --skip-single --set psd_exponent=0,-3,-9 --out "$OUT/sens_psd"
  ;;
esac
echo "== $(date +%T) done"
