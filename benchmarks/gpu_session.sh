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
# The session of 2026-12-13 (afternoon), one part per call:
# A: correctness check, where a flowing drawdown step goes, the engine benchmark in both force modes
#    after the listing and health fixes, the finer slot sweep (105-115 mm) of issue 9.
# B: the geometry that scores best over the paper-preset slot runs (drawdown_study.py best-geometry); if
#    it is not the default 120 mm, the mu_r 0.2 study there; else the SJKR rows again (their angles
#    predate the surface-profile fix). Then the liquid fraction and the SJKR intersection area rule at
#    that geometry, and the per-kernel profile of the contact force mode.
# C: paper-scale speed-accuracy (1 s after gate opening), in three invocations that each tabulate
#    what is stored so far, so a limit reached late still leaves a table.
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
  step 290 $STUDY --st 0,1.8,2.0 --ced "" --rolling 0.2 --skip-single --set slot_width=0.105,0.11,0.115 --out "$OUT/slot"
  mkdir -p /tmp/warp_dem_keep && cp "$OUT/slot/study.json" /tmp/warp_dem_keep/slot.json
  ;;
B)
  read -r SLOT LF SCORE < <(python examples/drawdown_study.py best-geometry docs/validation_runs/slot100_paper_h100.json \
      docs/validation_runs/study_paper_h100_mu02.json /tmp/warp_dem_keep/slot.json)
  echo "== best geometry: slot ${SLOT:-?} m, liquid fraction ${LF:-?}, score ${SCORE:-?} pp"
  SLOT=${SLOT:-0.12}
  if [ "$SLOT" != "0.12" ]; then
    step 230 $STUDY --rolling 0.2 --skip-single --set slot_width="$SLOT" --out "$OUT/study"
  else
    step 170 $STUDY --st "" --rolling 0.1,0.2,0.3 --skip-single --out "$OUT/sjkr"
  fi
  step 120 $STUDY --st 1.8,2.0 --ced "" --rolling 0.2 --skip-single --set slot_width="$SLOT" \
      --set liquid_fraction=0.02,0.10 --out "$OUT/lf"
  step 70 $STUDY --st "" --ced 18e5 --rolling 0.2 --sjkr-area intersection --skip-single \
      --set slot_width="$SLOT" --out "$OUT/area"
  step 40 python benchmarks/profile_step.py --sizes 27000,1000000 --laws elb --force-mode contact --json "$OUT/profile.json"
  ;;
C)
  SA="python benchmarks/speed_accuracy.py --level drawdown --device cuda --preset paper --end-time 1.0 --out /tmp/warp_dem_sa"
  step 300 $SA --only "dt 5%,dt 10%,dt 20%,dt 40%"
  step 150 $SA --only "float32,f32 dt 20%,E x0.1,E x0.01"
  step 110 $SA --only "ref jitter,CG 1.5,CG 2,f32 dt 10%,skin 0.1R,skin 0.4R"
  cp -r /tmp/warp_dem_sa "$OUT/sa"
  ;;
esac
# One archive of everything (only files at most two folders down come back, at most 8 of them).
(cd "$OUT" && tar czf all.tgz --remove-files --exclude all.tgz -- * && ls -la all.tgz)
echo "== $(date +%T) done"
