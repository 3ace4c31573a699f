#!/usr/bin/env bash
# The GPU measurements, in device calls of at most 10 minutes each (after the two Warp staging calls
# of ../shared/device/stage-warp.sh). Each step is time-limited so a slow one cannot eat the others;
# results land in $OUT (at most 8 files come back: keep it to these). Packings are cached under
# /tmp/warp_dem_packings, which survives between calls while the machine stays warm.
#
#   device run, carry [".device/warp2"]:
#     bash .device/warp1/setup.sh && export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh A
#   next call (machine still warm, nothing carried):
#     export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh B [SECONDS]
#
# The session of 2026-12-13 (afternoon), one part per call:
# A: correctness check, where a flowing drawdown step goes, the engine benchmark in both force modes
#    after the listing and health fixes, the finer slot sweep (105-115 mm) of issue 9.
# B: the geometry that scores best over the paper-preset slot runs (drawdown_study.py best-geometry); if
#    it is not the default 120 mm, the mu_r 0.2 study there; else the SJKR rows again (their angles
#    predate the surface-profile fix). Then the liquid fraction and the SJKR intersection area rule at
#    that geometry, and the per-kernel profile of the contact force mode.
# C: paper-scale speed-accuracy (0.6 s after gate opening, about half the discharge), in three invocations that each tabulate
#    what is stored so far, so a limit reached late still leaves a table.
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/warp_dem_out}
mkdir -p "$OUT"
export WARP_DEM_CACHE=/tmp/warp_dem_packings
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
# The part ends by this many seconds (argument 2, default 540) however its steps go: each step's limit
# is cut to what is left, so the device call never reaches its own limit and loses the archive.
DEADLINE=$(( $(date +%s) + ${2:-540} ))
step() {
  local limit=$1 left=$(( DEADLINE - $(date +%s) - 10 )); shift
  [ "$left" -lt "$limit" ] && limit=$left
  [ "$limit" -lt 5 ] && { echo "== skipped (part deadline): $*"; return; }
  echo "== $(date +%T) $* (limit ${limit}s)"; timeout "$limit" "$@" 2>&1 | grep -v '^Module\|^Warp'
}
STUDY="python examples/drawdown_study.py run --device cuda:0"
# Untimed study runs of a part go side by side under CUDA MPS when the machine has it (small batches
# leave most of the GPU idle; MPS lets their kernels overlap), else one after another.
MPS=0
mps_on() {
  command -v nvidia-cuda-mps-control >/dev/null || { echo "== no MPS: runs in sequence"; return; }
  nvidia-cuda-mps-control -d && sleep 1 &&
    timeout 60 python -c "import warp as wp; wp.config.quiet = True; wp.init(); wp.zeros(4, device='cuda:0')" &&
    MPS=1 && echo "== MPS on: runs side by side" && return
  echo quit | nvidia-cuda-mps-control 2>/dev/null; echo "== MPS failed: runs in sequence"
}
mps_off() { [ "$MPS" = 1 ] && echo quit | nvidia-cuda-mps-control && sleep 1; MPS=0; }
# side LIMIT CMD...: in the background under MPS (collect with `wait`), else in the foreground.
side() { if [ "$MPS" = 1 ]; then step "$@" > "$OUT/log_$RANDOM.txt" & else step "$@"; fi; }
case "${1:-A}" in
A)
  step 75 python benchmarks/gpu_check.py --out "$OUT/gpucheck"
  step 90 python benchmarks/profile_step.py --scene drawdown --preset paper --steps 2000 --json "$OUT/profile_dd.json"
  step 70 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws hertz,elb --force-modes particle,contact \
      --steps 200 --json "$OUT/bench_engine.json"
  mps_on
  for w in 0.105 0.11 0.115; do
    side 280 $STUDY --st 0,1.8,2.0 --ced "" --rolling 0.2 --skip-single --set slot_width=$w --out "$OUT/slot$w"
  done
  wait; mps_off; cat "$OUT"/log_*.txt 2>/dev/null; rm -f "$OUT"/log_*.txt
  mkdir -p /tmp/warp_dem_keep
  for w in 0.105 0.11 0.115; do cp "$OUT/slot$w/study.json" "/tmp/warp_dem_keep/slot$w.json"; done
  ;;
B)
  read -r SLOT LF SCORE < <(python examples/drawdown_study.py best-geometry docs/validation_runs/slot100_paper_h100.json \
      docs/validation_runs/study_paper_h100_mu02.json /tmp/warp_dem_keep/slot*.json)
  echo "== best geometry: slot ${SLOT:-?} m, liquid fraction ${LF:-?}, score ${SCORE:-?} pp"
  SLOT=${SLOT:-0.12}
  mps_on
  if [ "$SLOT" != "0.12" ]; then
    side 300 $STUDY --rolling 0.2 --skip-single --set slot_width="$SLOT" --out "$OUT/study"
  else
    side 300 $STUDY --st "" --rolling 0.1,0.2,0.3 --skip-single --out "$OUT/sjkr"
  fi
  side 300 $STUDY --st 1.8,2.0 --ced "" --rolling 0.2 --skip-single --set slot_width="$SLOT" \
      --set liquid_fraction=0.02,0.10 --out "$OUT/lf"
  side 300 $STUDY --st "" --ced 18e5 --rolling 0.2 --sjkr-area intersection --skip-single \
      --set slot_width="$SLOT" --out "$OUT/area"
  wait; mps_off; cat "$OUT"/log_*.txt 2>/dev/null; rm -f "$OUT"/log_*.txt
  step 40 python benchmarks/profile_step.py --sizes 27000,1000000 --laws elb --force-mode contact --json "$OUT/profile.json"
  ;;
C)
  SA="python benchmarks/speed_accuracy.py --level drawdown --device cuda --preset paper --end-time 0.6 --out /tmp/warp_dem_sa"
  step 300 $SA --only "dt 5%,dt 10%,dt 20%,dt 40%"
  step 150 $SA --only "float32,f32 dt 20%,E x0.1,E x0.01"
  step 110 $SA --only "ref jitter,CG 1.5,CG 2,f32 dt 10%,skin 0.1R,skin 0.4R"
  cp -r /tmp/warp_dem_sa "$OUT/sa"
  ;;
esac
# One archive of everything (only files at most two folders down come back, at most 8 of them).
(cd "$OUT" && tar czf all.tgz --remove-files --exclude all.tgz -- * && ls -la all.tgz)
echo "== $(date +%T) done"
