#!/usr/bin/env bash
# The GPU measurements, in device calls of at most 10 minutes each (after the two Warp staging calls
# of ../shared/device/stage-warp.sh). Each step is time-limited so a slow one cannot eat the others;
# results land in $OUT (at most 8 files come back: keep it to these). Packings are cached under
# /tmp/warp_dem_packings, which survives between calls while the machine stays warm.
#
#   device run, carry [".device/warp2"]:
#     bash .device/warp1/setup.sh && export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh A 560
#   next call (machine still warm, nothing carried):
#     export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh B [SECONDS]
#
# Parts A-C of 2026-12-13 ran (benchmarks/RESULTS.md, H200 section). What is left, one part per call:
# A: the full correctness check and the engine benchmark (three force modes) on an H100 (the card of
#    issue 6's targets and of the 64644b1 figures), then the 18 study runs still missing at the
#    calibrated 110 mm slot (mu_r 0.1 and 0.3 for ELB ST 0.3-1.5 and every SJKR CED).
#    Give it 560 s: `gpu_session.sh A 560`.
# B: paper-scale speed-accuracy, the axes the call limit cut: coarse graining, skin, f32 at 10% T_R
#    (the reference is rerun: stored variants are keyed by the device).
# C: the flowing-drawdown profile in the H200's window and geometry (120 mm, gate still moving), then
#    after the gate has stopped in the three force modes, then SJKR 18e5 and Hertz run to 4 s (they
#    still drain at 2 s). The 64-case batch (15-30 min) fits no single call: its rate is in RESULTS.md.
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
# (The runs of 2026-12-13 went side by side under CUDA MPS: `nvidia-cuda-mps-control -d` before them,
# `echo quit | nvidia-cuda-mps-control` after; see this file's history in git.)
case "${1:-A}" in
A)
  step 100 python benchmarks/gpu_check.py --out "$OUT/gpucheck"
  step 90 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws hertz,elb \
      --force-modes particle,contact,balanced --steps 200 --json "$OUT/bench_engine.json"
  # One process: the ELB batch settles the two packings (mu_r 0.1, 0.3) that the SJKR batch then loads;
  # study.json is rewritten after each batch. The same profile as the H200's (120 mm) comes in part C.
  step 360 $STUDY --st 0.3,0.75,1.0,1.5 --rolling 0.1,0.3 --skip-single --set slot_width=0.11 --out "$OUT/mu"
  ;;
B)
  SA="python benchmarks/speed_accuracy.py --level drawdown --device cuda --preset paper --end-time 0.6 --out /tmp/warp_dem_sa"
  step 520 $SA --only "ref jitter,CG 1.5,CG 2,f32 dt 10%,skin 0.1R,skin 0.4R"
  cp -r /tmp/warp_dem_sa "$OUT/sa"
  ;;
C)
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --steps 2000 \
      --json "$OUT/profile_dd.json"
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --json "$OUT/profile_dd_flow.json"   # after the gate has stopped (it moves for 9,600 steps)
  # The polydisperse packing fills a warp unevenly (max/mean listed pairs ~2, against 1.01 in the lattice
  # of bench_engine), which the per-particle gather pays; the contact and balanced modes avoid it.
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode contact --json "$OUT/profile_dd_contact.json"
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode balanced --json "$OUT/profile_dd_balanced.json"
  # SJKR 18e5 and Hertz still drain at 2.0 s: run them to 4 s for the final mass loss and the flow time.
  step 400 $STUDY --st 0 --ced 18e5 --rolling 0.2 --end-time 4.0 --skip-single --set slot_width=0.11 \
      --out "$OUT/long"
  ;;
esac
# One archive of everything (only files at most two folders down come back, at most 8 of them).
(cd "$OUT" && [ -n "$(ls -A)" ] && tar czf all.tgz --remove-files --exclude all.tgz -- * && ls -la all.tgz)
echo "== $(date +%T) done"
