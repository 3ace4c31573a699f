#!/usr/bin/env bash
# The GPU measurements, in device calls of at most 10 minutes each (after the two Warp staging calls
# of ../shared/device/stage-warp.sh). Each step is time-limited so a slow one cannot eat the others;
# results land in $OUT (at most 8 files come back: keep it to these). Packings are cached under
# /tmp/warp_dem_packings, which survives between calls while the machine stays warm.
#
#   device run, carry [".device/warp2"]:
#     bash .device/warp1/setup.sh && export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh D 540
#   next call (machine still warm, nothing carried):
#     export PYTHONPATH=/tmp/site:$PWD && bash benchmarks/gpu_session.sh PART [SECONDS]
#
# Parts A-C ran twice on 2026-12-13: on an H200 (tree 4296aa7) and on an H100 (tree 6674f9e; RESULTS.md,
# "H100 session 2"); D, E and F on an H200 and G on an H100 in session 5 (RESULTS.md, "Session 5"); I, J
# and part of K on an H200 in session 6 (RESULTS.md, "Session 6"); L, N, O and P in session 7 (RESULTS.md,
# "Session 7"; Q did not run); R, S and T in session 8 (.device/old_tree = 05f6faf; U did not run: it times
# the branch-free sum pass of git branch sum-pass-branch-free); V, Y and Z in session 9 (.device/old_tree = 4613463);
# AC, AD, AF and AH in session 10 (AH2 was a command of its own: RESULTS.md); AC, AD, AF and AH ran on trees
# with the fused mode or the sum pass's lanes, which left main after them (git branches fused-step, sum-lanes):
# their variants of those need those branches. AJ (session 11) is on git branch grouped-mode (the grouped force
# mode, slower everywhere), AL ran in session 11 on this tree; AO and AP (session 12) ran on git branches
# pair-pass-max-blocks (with ell-layout in .device/tree_ell) and list-layout, whose options they need, and AQ
# (session 13) on git branch bridge-cache; AR (session 13) ran on this tree; AW and AS in session 15 (f79d071: AS
# stalled in the host's 27 identical insertions, fixed since, so AS is due again (session 16 could start no machine); AT, AU and AV not run);
# AZ and AY in session 23 (H100; RESULTS.md, "Session 23"), BB written then for the next session (.device/old_tree = 02c3f92);
# BC in session 24 (the search's stage; RESULTS.md, "Session 24"; session 25 added the frozen worlds' batches). They stay here to
# rerun on another card or tree; F, G, L, O, P and Q time this tree against the one in .device/old_tree
# (`git archive COMMIT warp_dem | tar -x -C .device/old_tree; echo COMMIT > .device/old_tree/COMMIT`, carried
# with the second staging call).
# A: the engine benchmark in six force-mode / block-size variants (alone on the card), then side by side
#    under MPS the correctness check, the 18 study runs at 110 mm for mu_r 0.1 and 0.3 (ELB ST 0.3-1.5
#    and every SJKR CED), and SJKR 18e5 and Hertz run to 4 s. 560 s.
# B: paper-scale speed-accuracy: coarse graining, skin, f32 at 10% T_R (the reference is rerun: stored
#    variants are keyed by the device). 545 s.
# C: the flowing-drawdown profile after the gate has stopped in the force modes, then the window of the
#    H200's profile (120 mm, gate still moving). The 64-case batch (15-30 min) fits no single call.
# D: the check with ELB rebuilding in the graph and the launch fusions (walls in kick_drift, the second
#    kick in the slot modes' sum, and at step boundaries inside an interval one launch for the kick that
#    ends a step and the kick and drift that start the next: in the slot modes the sum pass) and the pair
#    mode (each pair once), the engine and the flowing drawdown after them, then the drawdown scenes'
#    default force mode (contact) against the per-particle gather end to end. (Ran: the pair mode is
#    slower on a GPU, and the check found the contraction problem that F and G answer.)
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
# Shared by the parts that compare trees: the older tree carried in .device/old_tree; the flowing drawdown's
# step with the gate stopped (the skin pinned at 0.2 R so that every tree runs the same lists; the scene's
# force mode); the 64-world batch to 0.5 s.
OLD="env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD"
# The "new" side of box_trees and kernel_trees: this checkout, or .device/new_tree where it is carried (session 26:
# `git archive one-division warp_dem | tar -x -C .device/new_tree; echo one-division > .device/new_tree/COMMIT`).
NEW=""; [ -f .device/new_tree/COMMIT ] && NEW="env PYTHONPATH=/tmp/site:$PWD/.device/new_tree:$PWD"
PROF_STOPPED="python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 --steps 1000 --skin 7.5e-4"
BD64="python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.5 --skip-single"
# Untimed runs of a part go side by side under CUDA MPS when the machine has it (a 27,000-particle
# batch leaves most of the GPU idle; MPS lets the kernels of several processes overlap), else in turn.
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
# Shared by AZ and BA, each tree in turn (this one, and .device/old_tree): the settled 1M ELB box in the particle
# mode, and the flowing 64-world batch to END s (the first run settles the packing, the same format in both).
box_trees() {
  local t P BE="python benchmarks/bench_engine.py --sizes 1000000 --laws elb --steps 100 --force-modes particle:64 --no-reference"
  for t in old new; do
    P=$NEW; [ $t = old ] && P=$OLD
    step 75 $P $BE --json "$OUT/be_$t.json" > "$OUT/log_be_$t.txt"; echo "== box $t"; grep -i "elb" "$OUT/log_be_$t.txt" | tail -1
  done
}
batch_trees() {
  local t P BD64S="python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time $1 --skip-single"
  for t in new old; do
    P=""; [ $t = old ] && P=$OLD
    step 150 $P $BD64S --json "$OUT/bd64_$t.json" > "$OUT/log_bd64_$t.txt"
    echo "== batch $t"; grep -i "batch x" "$OUT/log_bd64_$t.txt" | tail -2
  done
}
# Shared by BD and BE (session 26): a kernel change against .device/old_tree on one card: the 27k ELB box in both
# force modes, alternating trees twice; the settled 1M ELB box (particle mode) per tree; the paper-scale case end to
# end per tree; then gpu_check (elb).
kernel_trees() {
  local t P
  local BE27="python benchmarks/bench_engine.py --sizes 27000 --laws elb --steps 500 --force-modes contact,particle --no-reference"
  for t in new old new old; do
    P=$NEW; [ $t = old ] && P=$OLD
    step 60 $P $BE27 > "$OUT/log_be27_$t.txt"; echo "== box27k $t"; grep -i "elb" "$OUT/log_be27_$t.txt"
  done
  box_trees
  for t in new old; do
    P=$NEW; [ $t = old ] && P=$OLD
    step 90 $P $STUDY --st 1.8 --ced '' --rolling 0.2 --out /tmp/case_$t > /tmp/log_case_$t.txt
    echo "== case $t"; tr '\r' '\n' < /tmp/log_case_$t.txt | grep -i "end to end\|^elb " | tail -2
  done
  step 90 $NEW python benchmarks/gpu_check.py --laws elb > "$OUT/log_check.txt"; grep -c "bitwise.*True" "$OUT/log_check.txt"
  grep "False\|FAIL\|PASS\|rror" "$OUT/log_check.txt" | head -8
}
case "${1:-A}" in
A)
  # Timed first, alone on the card; then the untimed runs side by side.
  # MODE:THREADS: the force kernels' block size (Warp's default 256; 27,000 particles fill only 106 blocks
  # of 256 on the 132 multiprocessors, and the force kernel's 100 registers per thread cap occupancy).
  step 120 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws hertz,elb \
      --force-modes particle,contact,balanced,particle:64,balanced:64,contact:128 --steps 200 --json "$OUT/bench_engine.json"
  mps_on
  side 120 python benchmarks/gpu_check.py --out "$OUT/gpucheck"
  # One process: the ELB batch settles the two packings (mu_r 0.1, 0.3) that the SJKR batch then loads;
  # study.json is rewritten after each batch.
  side 420 $STUDY --st 0.3,0.75,1.0,1.5 --rolling 0.1,0.3 --skip-single --set slot_width=0.11 --out "$OUT/mu"
  # SJKR 18e5 and Hertz still drain at 2.0 s: run them to 4 s for the final mass loss and the flow time.
  side 420 $STUDY --st 0 --ced 18e5 --rolling 0.2 --end-time 4.0 --skip-single --set slot_width=0.11 \
      --out "$OUT/long"
  wait; mps_off; cat "$OUT"/log_*.txt 2>/dev/null; rm -f "$OUT"/log_*.txt
  ;;
B)
  SA="python benchmarks/speed_accuracy.py --level drawdown --device cuda --preset paper --end-time 0.6 --out /tmp/warp_dem_sa"
  # The noise floor (ref jitter) was measured on the H200 of 2026-12-13; the call fits the rest only.
  step 525 $SA --only "CG 1.5,CG 2,f32 dt 10%,skin 0.1R,skin 0.4R"
  cp -r /tmp/warp_dem_sa "$OUT/sa"
  ;;
C)
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode particle --json "$OUT/profile_dd_flow.json"   # after the gate has stopped (it moves for 9,600 steps)
  # The polydisperse packing fills a warp unevenly (max/mean listed pairs ~2, against 1.01 in the lattice
  # of bench_engine), which the per-particle gather pays; the contact and balanced modes avoid it.
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode contact --json "$OUT/profile_dd_contact.json"
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode balanced --json "$OUT/profile_dd_balanced.json"
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode balanced --force-block-dim 64 --json "$OUT/profile_dd_balanced64.json"
  step 80 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --steps 2000 \
      --force-mode particle --json "$OUT/profile_dd.json"
  ;;
D)
  step 100 python benchmarks/gpu_check.py --out "$OUT/gpucheck"
  # After fusing the wall motion into kick_drift and, in the contact mode, the second kick into the sum.
  step 100 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws hertz,elb \
      --force-modes particle,contact,pair,particle:64,pair:128 --steps 200 --json "$OUT/bench_engine.json"
  step 45 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode contact --json "$OUT/profile_dd_contact.json"
  step 45 python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 \
      --steps 2000 --force-mode pair --json "$OUT/profile_dd_pair.json"
  # The force mode on the real scene: the single case (end to end, settling its packing) and a 3-world
  # batch, first in the scenes' default (contact), then with the packings cached in the per-particle gather.
  step 130 $STUDY --st 1.8 --ced '' --rolling 0.1,0.2,0.3 --out "$OUT/contact"
  step 150 $STUDY --st 1.8 --ced '' --rolling 0.1,0.2,0.3 --force-mode particle --out "$OUT/particle"  # if time is left
  ;;
E)
  # Hardware counters of the step's kernels (Nsight Compute; clocks left as they are): speed of light,
  # occupancy, launch statistics, memory workload, for ELB at 1M and 27k in the particle and pair modes.
  # Plain launches: Nsight Compute cannot profile the kernel nodes of a graph with conditional nodes.
  NCU="ncu --clock-control none --kernel-name regex:compute_forces|contact_forces|sum_forces|kick_drift --launch-skip 40 --launch-count 6 --section SpeedOfLight --section Occupancy --section LaunchStats --section MemoryWorkloadAnalysis --csv"
  for size in 1000000 27000; do
    for mode in particle:64 contact; do
      step 60 $NCU --log-file "$OUT/ncu_${size}_${mode%%:*}.csv" python benchmarks/bench_engine.py --sizes $size \
          --laws elb --force-modes $mode --steps 50 --no-reference --no-graphs
    done
  done
  ;;
F)
  # After D (H200, 2026-12-13): a kick fused into another kernel gave other bits than its own launch (the
  # compiler contracts multiplies and adds into FMAs by context), so the step's kernels now compile without
  # contraction. First the check of that, then the same-card baseline: the tree in .device/old_tree (its
  # commit in .device/old_tree/COMMIT; first run: 6674f9e, no launch fusion; second: 8843d29, fusion
  # with contraction) against this one.
  step 120 python benchmarks/gpu_check.py --out "$OUT/gpucheck"
  OLD=$(cat .device/old_tree/COMMIT 2>/dev/null || echo old)
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference"
  # MODE:THREADS:REGISTERS: the force kernels' register cap (105 per thread for ELB + rolling caps the
  # resident warps at 25% of the multiprocessor's: Nsight Compute, part E).
  step 120 $BENCH --force-modes particle,contact,particle:64,particle:64:64,particle:64:80,contact::64,contact::80 \
      --json "$OUT/bench_now.json"
  step 80 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $BENCH --force-modes particle,contact,particle:64 \
      --json "$OUT/bench_$OLD.json"
  PROF="python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 --steps 2000 --force-mode contact"
  step 45 $PROF --json "$OUT/profile_dd_contact_now.json"
  step 90 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $PROF --json "$OUT/profile_dd_contact_$OLD.json"  # if time is left
  ;;
G)
  # After F: the neighbour search split over nine threads per particle and the chunk sums of the scan
  # scanned by one block in tiles (the flowing drawdown rebuilds every ~20 steps; its listing took
  # ~800 us and the scan's single-thread pass 72 us per rebuild on the H200), on top of the
  # contraction-free step kernels. The check first, then this tree against .device/old_tree (8843d29:
  # contraction on, one search thread per particle), then the paper-scale case end to end.
  step 110 python benchmarks/gpu_check.py --out "$OUT/gpucheck"
  OLD=$(cat .device/old_tree/COMMIT 2>/dev/null || echo old)
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference"
  step 100 $BENCH --force-modes particle,contact,particle:64,particle:64:64,particle:64:80,contact::64 \
      --json "$OUT/bench_now.json"
  step 60 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $BENCH --force-modes particle,contact,particle:64 \
      --json "$OUT/bench_$OLD.json"
  PROF="python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 --steps 2000 --force-mode contact"
  step 45 $PROF --json "$OUT/profile_dd_contact_now.json"
  step 90 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/single"
  step 75 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $PROF --json "$OUT/profile_dd_contact_$OLD.json"
  ;;
H)
  # A 64-world batch of the paper-scale case (ELB ST 0.03-1.92, mu_r 0.2: one settled packing), cut at
  # 0.05 s after gate opening: the batched step's cost at 64 x 27,000 particles, for the 64-case wall time.
  # Not yet run (session 5's device time ran out).
  step 200 $STUDY --st 0.03,0.06,0.09,0.12,0.15,0.18,0.21,0.24,0.27,0.30,0.33,0.36,0.39,0.42,0.45,0.48,0.51,0.54,0.57,0.60,0.63,0.66,0.69,0.72,0.75,0.78,0.81,0.84,0.87,0.90,0.93,0.96,0.99,1.02,1.05,1.08,1.11,1.14,1.17,1.20,1.23,1.26,1.29,1.32,1.35,1.38,1.41,1.44,1.47,1.50,1.53,1.56,1.59,1.62,1.65,1.68,1.71,1.74,1.77,1.80,1.83,1.86,1.89,1.92 --ced '' --rolling 0.2 --end-time 0.05 --skip-single --out "$OUT/batch64"
  ;;
I)
  # Session 6: the wall contacts in a pass of their own over the particles at a wall (the pair kernels lose
  # the wall loop's registers: ELB gather 102 -> 77, sum 104 -> 32), and listed pairs that are apart and
  # unbridged skipping the law. The check, this tree against .device/old_tree (1856b4c: walls inside the
  # pair kernels), a wider skin (apart pairs are cheap now), then the paper-scale case end to end (it
  # settles the packing part J loads).
  step 100 python benchmarks/gpu_check.py --out "$OUT/gpucheck"
  OLD=$(cat .device/old_tree/COMMIT 2>/dev/null || echo old)
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200"
  step 110 $BENCH --force-modes particle,contact,particle:64,particle:64:64,particle:64:72,contact::64 \
      --json "$OUT/bench_now.json"
  step 50 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $BENCH --no-reference \
      --force-modes contact,particle:64:80 --json "$OUT/bench_$OLD.json"
  PROF="python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 15000 --steps 2000 --force-mode contact"
  step 45 $PROF --json "$OUT/profile_dd_contact_now.json"
  step 60 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $PROF --json "$OUT/profile_dd_contact_$OLD.json"
  step 45 $PROF --skin 2.25e-3 --json "$OUT/profile_dd_contact_skin06.json"   # 0.6 R (then the default was 0.2 R)
  step 90 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/single"
  ;;
K)
  # The skin, now that a listed pair that is apart costs little (results bitwise the same at any skin:
  # tests/test_detection.py): the gate-moving window (the falling stream and the gate trigger rebuilds) at
  # 0.2, 0.6 and 1.0 R, then the paper-scale case end to end at 0.6 and 1.0 R. (Session 6 ran the last two
  # and the 64-world batch at 0.6 R by hand; the drawdown scenes' default is 0.6 R since.)
  PROF="python benchmarks/profile_step.py --scene drawdown --preset paper --slot-width 0.12 --warmup 3000 --steps 2000 --force-mode contact"
  step 45 $PROF --skin 7.5e-4 --json "$OUT/profile_dd_moving_skin02.json"   # --skin in m: 0.2, 0.6, 1.0 R
  step 45 $PROF --skin 2.25e-3 --json "$OUT/profile_dd_moving_skin06.json"
  step 45 $PROF --skin 3.75e-3 --json "$OUT/profile_dd_moving_skin10.json"
  step 90 $STUDY --st 1.8 --ced '' --rolling 0.2 --set skin_factor=0.6 --out "$OUT/single_skin06"
  step 90 $STUDY --st 1.8 --ced '' --rolling 0.2 --set skin_factor=1.0 --out "$OUT/single_skin10"
  ;;
L)
  # Not yet run (session 6's device time ran out). After I (H200): the separate wall pass made the flowing
  # drawdown's contact-mode step slower (61.8 against 53.1 us: its few long mesh-query threads ran alone
  # before the pair pass), so the slot modes went back to their walls in the sum pass (now only for the
  # particles the wall list flags) while the particle mode keeps the pass (2.12e9 against 1.95e9
  # particle-steps/s at 1M). The drawdown step (gate stopped) and the box of three trees: 1856b4c
  # (.device/old_tree), f171772 (.device/sep_tree: separate pass in every mode) and this one.
  # The skin is pinned at 0.2 R (7.5e-4 m for the paper preset's mean radius; profile_step prints the ratio):
  # the older trees do not know DrawdownConfig.skin_factor and would run at 0.2 R against this tree's 0.6 R.
  PROF="$PROF_STOPPED --force-mode contact"
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference --force-modes contact,particle:64"
  step 70 $PROF --json "$OUT/profile_dd_now.json"
  step 45 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $PROF --json "$OUT/profile_dd_1856b4c.json"
  step 45 env PYTHONPATH=/tmp/site:$PWD/.device/sep_tree:$PWD $PROF --json "$OUT/profile_dd_f171772.json"
  step 40 $BENCH --json "$OUT/bench_now.json"
  step 40 env PYTHONPATH=/tmp/site:$PWD/.device/old_tree:$PWD $BENCH --json "$OUT/bench_1856b4c.json"
  ;;
M)
  # The 64-world batch to 0.5 s on this tree (the scenes' skin is 0.6 R since session 6), against session
  # 6's run of f171772 at 0.6 R on an H200 (149.0 s of stepping, 141.2 s to t = 0.53 s). Not yet run.
  step 200 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.5 --skip-single \
      --json "$OUT/bench_drawdown64_0.5s.json"
  ;;
N)
  # Where the 64-world batch's step goes (it reached 5.4e8 particle-steps/s against 2.1e9 in the box at 1M):
  # kernel times of the flowing batch (gate still moving, 3,000 steps after opening) in the scenes' contact
  # mode and in the particle mode at block 64 (the box's fastest at 1M), then the batch to 0.5 s in both.
  PROFB="python benchmarks/profile_step.py --scene drawdown --preset paper --worlds 64 --warmup 3000 --steps 500"
  step 75 $PROFB --force-mode contact --json "$OUT/profile_batch64_contact.json"
  step 75 $PROFB --force-mode particle --force-block-dim 64 --json "$OUT/profile_batch64_particle64.json"
  BD=$BD64
  step 190 $BD --force-mode particle:64 --json "$OUT/bench_drawdown64_0.5s_particle64.json"
  step 190 $BD --json "$OUT/bench_drawdown64_0.5s_contact.json"
  ;;
O)
  # Session 7: the slot modes' wall contacts moved from the sum pass into the pair pass (threads of the
  # wall list first, then the slots), against the tree before it in .device/old_tree. The GPU check first
  # (every mode bitwise), then the flowing drawdown (gate stopped, skin pinned at 0.2 R as in L) and the box
  # of both trees, the paper-scale case end to end, and the 64-world batch's kernel times (each step's
  # output also in a log of its own, so that a step cut by its limit still tells where it was).
  PROF="$PROF_STOPPED --force-mode contact"
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference --force-modes contact,pair,particle:64"
  step 100 python benchmarks/gpu_check.py --out "$OUT/gpucheck" > "$OUT/log_check.txt"; tail -5 "$OUT/log_check.txt"
  step 70 $PROF --json "$OUT/profile_dd_now.json" > "$OUT/log_prof.txt"; head -9 "$OUT/log_prof.txt"
  step 45 $OLD $PROF --json "$OUT/profile_dd_old.json" > "$OUT/log_prof_old.txt"; head -9 "$OUT/log_prof_old.txt"
  step 45 $BENCH --json "$OUT/bench_now.json"
  step 45 $OLD $BENCH --json "$OUT/bench_old.json"
  step 60 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -8 "$OUT/log_paper.txt"
  step 150 python benchmarks/profile_step.py --scene drawdown --preset paper --worlds 64 --warmup 3000 --steps 300 \
      --json "$OUT/profile_batch64_contact.json" > "$OUT/log_batch.txt"; tail -25 "$OUT/log_batch.txt"
  ;;
P)
  # Session 7, after O: the drawdown's walls are rectangles in closed form (no mesh query; the kernels
  # compile only the scene's wall kinds), against .device/old_tree (mesh walls, their contacts in the sum
  # pass); the contact kernel capped at 80 registers (86 without: 2 blocks of 256 per multiprocessor
  # instead of 3); then the 64-world batch's step in the particle mode at block 64 and in the contact mode,
  # to choose the batch's force mode.
  PROF="$PROF_STOPPED --force-mode contact"
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference --force-modes contact,contact::80,particle:64"
  PROFB="python benchmarks/profile_step.py --scene drawdown --preset paper --worlds 64 --warmup 1500 --steps 200"
  step 60 $PROF --json "$OUT/profile_dd_now.json" > "$OUT/log_prof.txt"; head -8 "$OUT/log_prof.txt"
  step 55 $OLD $PROF --json "$OUT/profile_dd_old.json" > "$OUT/log_prof_old.txt"; head -8 "$OUT/log_prof_old.txt"
  step 60 python benchmarks/gpu_check.py --out "$OUT/gpucheck" > "$OUT/log_check.txt"; tail -2 "$OUT/log_check.txt"
  step 30 $PROF --force-max-registers 80 --json "$OUT/profile_dd_now80.json" > "$OUT/log_prof80.txt"; head -8 "$OUT/log_prof80.txt"
  step 30 $BENCH --json "$OUT/bench_now.json"
  step 60 $PROFB --force-mode particle --force-block-dim 64 --json "$OUT/profile_b64_particle64.json" > "$OUT/log_b64_p64.txt"; grep -A4 "^drawdown" "$OUT/log_b64_p64.txt"
  step 40 $PROFB --force-mode contact --json "$OUT/profile_b64_contact.json" > "$OUT/log_b64_c.txt"; grep -A4 "^drawdown" "$OUT/log_b64_c.txt"
  step 45 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -4 "$OUT/log_paper.txt"
  ;;
Q)
  # Not yet run: session 7's final tree as a whole (the pair pass capped at 80 registers by default,
  # force_mode="auto" in the scenes), against .device/old_tree (1c47f97, session 6's last tree). The
  # drawdown step and the box first, the paper-scale case end to end, then the 64-world batch's kernel
  # times in the mode "auto" picks for it (the particle mode at block 64; call P's ran out of time on a
  # fresh machine: the limits here allow for the settling and the builds), then the batch to 0.5 s.
  PROF=$PROF_STOPPED
  step 60 $PROF --json "$OUT/profile_dd_now.json" > "$OUT/log_prof.txt"; head -8 "$OUT/log_prof.txt"
  step 55 $OLD $PROF --force-mode contact --json "$OUT/profile_dd_old.json" > "$OUT/log_prof_old.txt"; head -8 "$OUT/log_prof_old.txt"
  step 40 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --force-modes contact,particle:64 \
      --json "$OUT/bench_now.json"
  step 50 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -4 "$OUT/log_paper.txt"
  step 120 python benchmarks/profile_step.py --scene drawdown --preset paper --worlds 64 --warmup 3000 --steps 300 \
      --json "$OUT/profile_b64.json" > "$OUT/log_b64.txt"; grep -A6 "^drawdown" "$OUT/log_b64.txt"
  step 180 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.5 --skip-single \
      --json "$OUT/bd64.json" > "$OUT/log_bd64.txt"; grep "t = \|x64: run" "$OUT/log_bd64.txt"
  ;;
R)
  # Session 8: apart pairs cost no stores (ELB: springs zeroed once, bridge state BRIDGE_CLEARED; slot modes:
  # an apart slot's force is not stored, SLOT_SKIPPED), against .device/old_tree (05f6faf, session 7's last
  # tree, never timed as a whole: part Q did not run). Both trees in one call: the GPU check (every mode
  # bitwise), the drawdown step (gate stopped; "auto" runs the contact mode at 27,000), the box at 27,000
  # and 1M in the two modes "auto" picks between, and the paper-scale case end to end.
  PROF=$PROF_STOPPED
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference --force-modes contact,particle:64"
  step 100 python benchmarks/gpu_check.py --out "$OUT/gpucheck" > "$OUT/log_check.txt"; tail -3 "$OUT/log_check.txt"
  step 60 $PROF --json "$OUT/profile_dd_now.json" > "$OUT/log_prof.txt"; head -8 "$OUT/log_prof.txt"
  step 55 $OLD $PROF --json "$OUT/profile_dd_old.json" > "$OUT/log_prof_old.txt"; head -8 "$OUT/log_prof_old.txt"
  step 45 $BENCH --json "$OUT/bench_now.json"
  step 45 $OLD $BENCH --json "$OUT/bench_old.json"
  step 55 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -4 "$OUT/log_paper.txt"
  step 50 $OLD $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_old" > "$OUT/log_paper_old.txt"; tail -4 "$OUT/log_paper_old.txt"
  ;;
S)
  # Session 8, after R (machine warm: packing and kernels cached): the 64-world batch, which "auto" runs in
  # the particle mode at block 64: its kernel times, then the batch to 0.5 s of both trees.
  BD=$BD64
  step 110 python benchmarks/profile_step.py --scene drawdown --preset paper --worlds 64 --warmup 2000 --steps 300 \
      --json "$OUT/profile_b64.json" > "$OUT/log_b64.txt"; grep -A8 "^drawdown" "$OUT/log_b64.txt"
  step 200 $BD --json "$OUT/bd64_now.json" > "$OUT/log_bd64.txt"; grep "t = \|x64: run" "$OUT/log_bd64.txt" | tail -4
  step 200 $OLD $BD --json "$OUT/bd64_old.json" > "$OUT/log_bd64_old.txt"; grep "t = \|x64: run" "$OUT/log_bd64_old.txt" | tail -4
  ;;
T)
  # Session 8, after R and S: the slot modes store their apart slots' zeros again (R: leaving them out made the
  # sum pass slower), the bridge state BRIDGE_CLEARED kept (S: the batch 4% faster), against .device/old_tree
  # (05f6faf). The older tree first this time (R ran it second), then the step while the gate still moves.
  PROF=$PROF_STOPPED
  step 100 python benchmarks/gpu_check.py --out "$OUT/gpucheck" > "$OUT/log_check.txt"; tail -1 "$OUT/log_check.txt"
  step 55 $OLD $PROF --json "$OUT/profile_dd_old.json" > "$OUT/log_prof_old.txt"; head -8 "$OUT/log_prof_old.txt"
  step 55 $PROF --json "$OUT/profile_dd_now.json" > "$OUT/log_prof.txt"; head -8 "$OUT/log_prof.txt"
  step 60 $OLD $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_old" > "$OUT/log_paper_old.txt"; tail -4 "$OUT/log_paper_old.txt"
  step 50 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -4 "$OUT/log_paper.txt"
  step 50 python benchmarks/profile_step.py --scene drawdown --preset paper --warmup 3000 --steps 1000 \
      --json "$OUT/profile_dd_moving.json" > "$OUT/log_prof_moving.txt"; head -12 "$OUT/log_prof_moving.txt"
  ;;
U)
  # Not yet run (session 8 had no device time left): the slot modes' sum pass without a branch in its loop
  # (the touch count and force sum added branch-free, so that the next slot's loads can issue early;
  # bitwise the same), on git branch sum-pass-branch-free: check it out, then time it against
  # .device/old_tree (05f6faf or main): the drawdown step of both trees, the older one first and last.
  PROF=$PROF_STOPPED
  step 50 $OLD $PROF --json "$OUT/profile_dd_old.json" > "$OUT/log_prof_old.txt"; head -6 "$OUT/log_prof_old.txt" | tail -4
  step 35 $PROF --json "$OUT/profile_dd_now.json" > "$OUT/log_prof.txt"; head -6 "$OUT/log_prof.txt" | tail -4
  step 35 $OLD $PROF --json "$OUT/profile_dd_old2.json" > "$OUT/log_prof_old2.txt"; head -6 "$OUT/log_prof_old2.txt" | tail -4
  # Then the 64-world batch in the balanced mode, never timed at batch scale: the gather with each tile's
  # threads regrouped by listed-pair count gained 14% on the single drawdown (H100 session 2), and the batch's
  # packing is as polydisperse; against 118.4 s for "auto" (particle:64, call S).
  BD=$BD64
  for fm in balanced:64 balanced; do
    f=${fm/:/_}; step 150 $BD --force-mode $fm --json "$OUT/bd64_$f.json" > "$OUT/log_bd64_$f.txt"; grep "x64: run" "$OUT/log_bd64_$f.txt"
  done
  ;;
V)
  # Session 9: the neighbour search on bucket-ordered copies (one contiguous load per candidate, threads in
  # bucket order) and the slot modes' sum pass four slots a round, against .device/old_tree (4613463,
  # session 8's last tree; both changes are bitwise neutral on the CPU). The GPU check, the drawdown step
  # with the gate stopped (the sum pass) and moving (the search: 1 rebuild in ~70 steps), the box.
  PROF=$PROF_STOPPED
  MOVING="python benchmarks/profile_step.py --scene drawdown --preset paper --warmup 3000 --steps 1000"
  BENCH="python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --force-modes contact,particle:64"
  step 100 python benchmarks/gpu_check.py --out "$OUT/gpucheck" > "$OUT/log_check.txt"; tail -2 "$OUT/log_check.txt"
  step 60 $OLD $PROF --json "$OUT/profile_dd_old.json" > "$OUT/log_prof_old.txt"; head -8 "$OUT/log_prof_old.txt"
  step 45 $PROF --json "$OUT/profile_dd_now.json" > "$OUT/log_prof.txt"; head -8 "$OUT/log_prof.txt"
  step 45 $OLD $MOVING --json "$OUT/profile_mv_old.json" > "$OUT/log_mv_old.txt"; head -9 "$OUT/log_mv_old.txt"
  step 45 $MOVING --json "$OUT/profile_mv_now.json" > "$OUT/log_mv.txt"; head -9 "$OUT/log_mv.txt"
  step 50 $BENCH --json "$OUT/bench_now.json"
  step 45 $OLD $BENCH --no-reference --json "$OUT/bench_old.json"
  ;;
Y)
  # Session 9, on a fresh machine after V (V: the bucket-ordered search gained only 5% of its launch, the
  # four-slot sum pass lost 0.5-1.3 us and was reverted), with the search skipping the cells beyond a
  # particle's largest cutoff (42% fewer candidates on the CPU). The search's register cap (90 registers
  # uncapped: 2.4 waves of the GPU at 27,000 particles) on the flowing drawdown and on the 64-world batch;
  # the batch's best cap then times the batch against .device/old_tree (4613463), after the paper-scale case
  # of both trees.
  step 70 python benchmarks/bench_search.py --device cuda:0 --caps none,32,40,48,56,64,72 \
      --json "$OUT/search_single.json" > "$OUT/log_search.txt"; grep -v "^ *$" "$OUT/log_search.txt" | tail -8
  step 70 python benchmarks/bench_search.py --device cuda:0 --worlds 64 --warmup 2000 --repeats 10 \
      --caps none,40,48,56,64 --json "$OUT/search_b64.json" > "$OUT/log_search_b64.txt"; tail -6 "$OUT/log_search_b64.txt"
  CAP=$(python -c "import json; r = min(json.load(open('$OUT/search_b64.json'))['rows'], key=lambda r: r['rebuild_us']); print(r['search_max_registers'] or '')" 2>/dev/null)
  echo "== the batch's cap: ${CAP:-none}"
  step 60 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -4 "$OUT/log_paper.txt"
  step 50 $OLD $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_old" > "$OUT/log_paper_old.txt"; tail -4 "$OUT/log_paper_old.txt"
  step 150 $BD64 ${CAP:+--search-max-registers $CAP} --json "$OUT/bd64_now.json" > "$OUT/log_bd64.txt"; grep "x64: run" "$OUT/log_bd64.txt"
  step 150 $OLD $BD64 --json "$OUT/bd64_old.json" > "$OUT/log_bd64_old.txt"; grep "x64: run" "$OUT/log_bd64_old.txt"
  ;;
Z)
  # Session 9, the last device minutes: the paper-scale case with the search's "auto" register cap (56 at
  # 27,000 particles), then .device/old_tree's (4613463).
  step 70 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -3 "$OUT/log_paper.txt"
  step 50 $OLD $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_old" > "$OUT/log_paper_old.txt"; tail -3 "$OUT/log_paper_old.txt"
  ;;
AC)
  # (AC, AD, AF and AH ran on trees that had the fused mode or the sum pass's lanes, which left main after
  # them: git branches fused-step and sum-lanes.)
  # Session 10: force_mode="fused" (one launch a step: LANES threads a particle evaluate its slots in rounds,
  # exchange them by warp shuffles and add them in list order; the state in two copies). The GPU check first
  # (the shuffles run only on a GPU: every lane count against the particle mode, bitwise), then the flowing
  # drawdown's step with the gate stopped and moving: the contact mode ("auto" at 27,000) against the lanes
  # and a register cap (94 registers uncapped, 2 blocks of 256 a multiprocessor; 80 holds 3).
  step 170 python benchmarks/gpu_check.py --out "$OUT/gpucheck" > "$OUT/log_check.txt"
  grep -c "bitwise.*True" "$OUT/log_check.txt"; grep "False\|FAIL\|PASS\|rror" "$OUT/log_check.txt" | head -12
  MOVING="python benchmarks/profile_step.py --scene drawdown --preset paper --warmup 3000 --steps 1000"
  for v in contact fused@8 fused@4 fused@16 fused@8::80 fused@2 fused@4::80; do
    opts=$(python -c "from benchmarks.bench_engine import force_options as f; o = f('$v'); print(' '.join(
        f'--{k.replace(\"_\", \"-\")} {x}' for k, x in o.items()))")
    f=${v//[@:]/_}
    step 40 $PROF_STOPPED $opts --json "$OUT/prof_stopped_$f.json" > "$OUT/log_prof_$f.txt"; head -8 "$OUT/log_prof_$f.txt" | grep "drawdown\|fused\|contact_forces\|sum_forces"
  done
  for v in contact fused@8 fused@4; do
    opts=$(python -c "from benchmarks.bench_engine import force_options as f; o = f('$v'); print(' '.join(
        f'--{k.replace(\"_\", \"-\")} {x}' for k, x in o.items()))")
    f=${v//[@:]/_}
    step 40 $MOVING $opts --json "$OUT/prof_moving_$f.json" > "$OUT/log_mv_$f.txt"; head -8 "$OUT/log_mv_$f.txt" | grep "drawdown\|fused\|contact_forces\|sum_forces"
  done
  ;;
AD)
  # Session 10, after AC: the box at 27,000 and 1M particles in the contact, particle and fused modes, the
  # paper-scale case to rest in the fused mode (LANES: argument 3, default 8) against the contact mode, then
  # the rebuild of the flowing drawdown on git branches carry-lanes and search-bridged-row (their warp_dem
  # trees carried in .device/tree_<branch>) against this tree's.
  L=${3:-8}
  step 150 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 \
      --force-modes contact,particle:64,fused@$L,fused@1:64,fused@2:64,fused@4 --json "$OUT/bench.json" \
      | grep -v "^ *$"
  [ "${4:-}" = paper ] && step 70 $STUDY --st 1.8 --ced '' --rolling 0.2 --force-mode fused --force-lanes $L \
      --out "$OUT/paper_fused" > "$OUT/log_paper_fused.txt" && tail -3 "$OUT/log_paper_fused.txt"
  for b in main carry-lanes search-bridged-row; do
    T=python; [ "$b" != main ] && T="env PYTHONPATH=/tmp/site:$PWD/.device/tree_$b:$PWD python"
    step 45 $T benchmarks/bench_search.py --device cuda:0 --caps 56 --json "$OUT/search_$b.json" | tail -1
  done
  ;;
AF)
  # Session 10, after AC and AD (the fused mode slower at every lane count; the search-bridged-row branch's
  # search 15% faster, merged): Simulator(fast_math=True), the step's kernels with approximate division, square
  # root and transcendentals and still no contraction (the pair pass's PTX: 1,696 instructions against 2,252).
  # The GPU check of fast math for ELB (the modes and step boundaries bitwise among themselves), the flowing
  # drawdown's step, the box at 27,000 and 1M (with the fused mode's one lane capped at 80 registers: 94
  # uncapped, AD: 644 against 505 us at 1M), the paper-scale case of both builds; then the 64-world batch's
  # rebuild of git branch carry-lanes (.device/tree_carry-lanes) against its base (.device/old_tree, 5c4e9e9).
  step 40 python benchmarks/gpu_check.py --laws elb --fast-math-only > "$OUT/log_check.txt"; tail -4 "$OUT/log_check.txt"
  MOVING="python benchmarks/profile_step.py --scene drawdown --preset paper --warmup 3000 --steps 1000"
  for fm in "" --fast-math; do
    step 40 $PROF_STOPPED $fm --json "$OUT/prof_stopped${fm}.json" > "$OUT/log_prof${fm}.txt"; head -4 "$OUT/log_prof${fm}.txt"
  done
  step 40 $MOVING --fast-math --json "$OUT/prof_moving--fast-math.json" > "$OUT/log_mv--fast-math.txt"; head -4 "$OUT/log_mv--fast-math.txt"
  step 110 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference \
      --force-modes contact,contact+fast,particle:64,particle:64+fast,fused@1:64:80 --json "$OUT/bench.json" | grep -v "^ *$"
  step 60 $STUDY --st 1.8 --ced '' --rolling 0.2 --fast-math --out "$OUT/paper_fast" > "$OUT/log_paper_fast.txt"; tail -3 "$OUT/log_paper_fast.txt"
  step 45 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -3 "$OUT/log_paper.txt"
  for b in old_tree carry-lanes; do
    T=python; [ "$b" = old_tree ] && T="$OLD python"
    [ "$b" = carry-lanes ] && T="env PYTHONPATH=/tmp/site:$PWD/.device/tree_$b:$PWD python"
    step 60 $T benchmarks/bench_search.py --device cuda:0 --worlds 64 --warmup 2000 --repeats 10 --caps 40 \
        --json "$OUT/search_b64_$b.json" | tail -1
  done
  NCU="ncu --clock-control none --kernel-name regex:contact_forces|sum_forces --launch-skip 2000 --launch-count 2 --section LaunchStats --section Occupancy --section SpeedOfLight --section WarpStateStats --section SchedulerStats --section SourceCounters --section MemoryWorkloadAnalysis --csv"
  step 120 $NCU --log-file "$OUT/ncu_dd.csv" python benchmarks/profile_step.py --scene drawdown --preset paper \
      --warmup 1100 --steps 20 --force-mode contact > "$OUT/log_ncu.txt"; tail -2 "$OUT/log_ncu.txt"
  grep -i "stall\|Duration\|Registers\|Achieved Occupancy\|Warp Cycles" "$OUT/ncu_dd.csv" | cut -c1-200 | head -40
  ;;
AH)
  # Session 10, the last device minutes, after AF (fast math: the drawdown's step 39.6 -> 32.5 us; Nsight
  # Compute: the sum pass at 11% achieved occupancy, 61% of its stalls on its loads, 82% of its sectors
  # excess): the sum pass with several lanes a particle (force_lanes; the fused mode left main, slower). The GPU
  # check for ELB (every lane count bitwise the particle mode), the flowing drawdown's step over the lanes and
  # with fast math, the box at 27,000, then the paper-scale case of the default and of fast math with LANES
  # (argument 3, default 4) lanes, the packing now settled without fast math.
  L=${3:-4}
  step 80 python benchmarks/gpu_check.py --laws elb > "$OUT/log_check.txt"; grep -c "bitwise.*True" "$OUT/log_check.txt"
  grep "False\|FAIL\|PASS\|rror" "$OUT/log_check.txt" | head -8
  for v in "" "--force-lanes 4" "--force-lanes 8" "--force-lanes 2" "--force-lanes $L --fast-math"; do
    f=$(echo "$v" | tr -d ' -'); step 35 $PROF_STOPPED $v --json "$OUT/prof_stopped_$f.json" > "$OUT/log_prof_$f.txt"
    grep "drawdown\|sum_forces\|contact_forces" "$OUT/log_prof_$f.txt" | head -3
  done
  step 50 python benchmarks/bench_engine.py --sizes 27000 --laws elb --steps 200 --no-reference \
      --force-modes contact,contact@4,contact@$L+fast,contact+fast --json "$OUT/bench.json" | grep "elb"
  step 60 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -3 "$OUT/log_paper.txt"
  step 45 $STUDY --st 1.8 --ced '' --rolling 0.2 --fast-math --force-lanes $L --out "$OUT/paper_fast" \
      > "$OUT/log_paper_fast.txt"; tail -3 "$OUT/log_paper_fast.txt"
  ;;
AB)
  # Written in session 9 on git branch search-bridged-row (merged in session 10 after part AD timed its search
  # 15% faster: a tenth thread a particle takes the bridged pairs beyond contact from the old lists; 69
  # registers uncapped instead of 80), against .device/old_tree: the rebuild of the flowing drawdown and of
  # the 64-world batch over the register caps, then the paper-scale case of both trees.
  step 50 $OLD python benchmarks/bench_search.py --device cuda:0 --caps none,48,56,64 --json "$OUT/search_old.json" | tail -4
  step 50 python benchmarks/bench_search.py --device cuda:0 --caps none,48,56,64 --json "$OUT/search_now.json" | tail -4
  step 70 $OLD python benchmarks/bench_search.py --device cuda:0 --worlds 64 --warmup 2000 --repeats 10 --caps none,40,48 \
      --json "$OUT/search_b64_old.json" | tail -3
  step 70 python benchmarks/bench_search.py --device cuda:0 --worlds 64 --warmup 2000 --repeats 10 --caps none,40,48 \
      --json "$OUT/search_b64_now.json" | tail -3
  step 60 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -3 "$OUT/log_paper.txt"
  step 50 $OLD $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_old" > "$OUT/log_paper_old.txt"; tail -3 "$OUT/log_paper_old.txt"
  ;;
AA)
  # Written in session 9 on git branch carry-lanes (merged in session 10 after part AF timed the batch's rebuild
  # 19% faster): the history carried by four threads a particle (each binary-searching every fourth slot of
  # the new list; bitwise the same), against .device/old_tree. The rebuild of the flowing drawdown and of the 64-world batch, each tree
  # twice (carry_pair_history took 4.1 ms of a 28 ms batch rebuild in session 8).
  for k in 1 2; do
    step 50 $OLD python benchmarks/bench_search.py --device cuda:0 --caps 56 --json "$OUT/search_old$k.json" | tail -1
    step 50 python benchmarks/bench_search.py --device cuda:0 --caps 56 --json "$OUT/search_now$k.json" | tail -1
  done
  for k in 1 2; do
    step 60 $OLD python benchmarks/bench_search.py --device cuda:0 --worlds 64 --warmup 2000 --repeats 10 --caps 40 \
        --json "$OUT/search_b64_old$k.json" | tail -1
    step 60 python benchmarks/bench_search.py --device cuda:0 --worlds 64 --warmup 2000 --repeats 10 --caps 40 \
        --json "$OUT/search_b64_now$k.json" | tail -1
  done
  ;;
AL)
  # Session 11, after AJ (force_mode="grouped", on git branch grouped-mode: slower everywhere): the scan as
  # three parallel launches (tile scans, one block over the tile sums, the offsets added; about 39 us a scan for the
  # three serial-chunk launches at 27,000 particles before; kept) and the slot modes' sum pass at 64 threads a
  # block (106 blocks of 256 at 27,000 particles leave a fifth of an H100 without one; no gain, reverted), against
  # .device/old_tree (4ecd029). The GPU check for ELB, the flowing drawdown's step with the gate stopped (this
  # tree, this tree with the sum pass at 256, the old tree), the rebuild and the search's register caps, then
  # the paper-scale case of both trees.
  step 90 $NEW python benchmarks/gpu_check.py --laws elb > "$OUT/log_check.txt"; grep -c "bitwise.*True" "$OUT/log_check.txt"
  grep "False\|FAIL\|PASS\|rror" "$OUT/log_check.txt" | head -8
  step 35 $PROF_STOPPED --json "$OUT/prof_stopped_new.json" > "$OUT/log_prof_new.txt"
  step 35 $PROF_STOPPED --force-block-dim 256 --json "$OUT/prof_stopped_new256.json" > "$OUT/log_prof_new256.txt"
  step 35 $OLD $PROF_STOPPED --json "$OUT/prof_stopped_old.json" > "$OUT/log_prof_old.txt"
  for f in new new256 old; do grep "drawdown\|contact_forces\|sum_forces\|_scan" "$OUT/log_prof_$f.txt" | head -7; done
  step 50 $OLD python benchmarks/bench_search.py --device cuda:0 --caps 56 --json "$OUT/search_old.json" | tail -1
  step 70 python benchmarks/bench_search.py --device cuda:0 --caps none,48,56,64 --json "$OUT/search_new.json" | tail -5
  step 45 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -3 "$OUT/log_paper.txt"
  step 45 $OLD $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_old" > "$OUT/log_paper_old.txt"; tail -3 "$OUT/log_paper_old.txt"
  step 30 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper2" > "$OUT/log_paper2.txt"; tail -3 "$OUT/log_paper2.txt"
  ;;
AO)
  # Session 12 (ran on git branch pair-pass-max-blocks, which --force-max-blocks needs): the slot modes' force
  # records particle-minor (.device/tree_ell = git branch ell-layout: record k of particle i at k * N + i, so
  # the sum pass's warps read consecutive records) and the pair pass on a capped grid, against main uncapped, in alternation; the layouts'
  # memory traffic alone first (bench_slot_layout.py); the paper-scale case of each; the GPU check of the
  # particle-minor tree last.
  ELL="env PYTHONPATH=/tmp/site:$PWD/.device/tree_ell:$PWD"
  step 60 python benchmarks/bench_slot_layout.py --device cuda:0 --sizes 27000,1000000 --json "$OUT/slot_layout.json"
  step 30 python benchmarks/bench_slot_layout.py --device cuda:0 --sizes 27000,1000000 --mean-count 16 --max-count 40
  for v in base ell b396 base ell b264; do
    case $v in base) P="$PROF_STOPPED";; ell) P="$ELL $PROF_STOPPED";; b*) P="$PROF_STOPPED --force-max-blocks ${v#b}";; esac
    step ${L:-90} $P --json "$OUT/prof_$v.json" > "$OUT/log_prof_$v.txt"
    echo "-- $v"; grep "drawdown\|contact_forces\|sum_forces" "$OUT/log_prof_$v.txt" | head -3
    L=30  # the first settles the packing on a fresh machine
  done
  step 30 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -3 "$OUT/log_paper.txt"
  step 30 $ELL $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_ell" > "$OUT/log_paper_ell.txt"; tail -3 "$OUT/log_paper_ell.txt"
  step 30 $STUDY --st 1.8 --ced '' --rolling 0.2 --force-max-blocks 396 --out "$OUT/paper_b" > "$OUT/log_paper_b.txt"; tail -3 "$OUT/log_paper_b.txt"
  step 90 $ELL python .device/tree_ell/benchmarks/gpu_check.py --laws elb > "$OUT/log_check_ell.txt"; grep -c "bitwise.*True" "$OUT/log_check_ell.txt"
  grep "False\|FAIL\|PASS\|rror" "$OUT/log_check_ell.txt" | head -8
  ;;
AP)
  # Session 12 (ran on git branch list-layout, which the +ell labels and gpu_check's ELL variants need):
  # list_layout="ell" (slot k of particle i at k * N + i: the particle mode's gather and the sum pass
  # read consecutive slots a turn). The box at 1M and 27,000 in the particle (the default from 262,144
  # particles) and contact modes in both layouts, then the 64-world batch (the particle mode) to 0.1 s in both,
  # then the GPU check (the layouts bitwise equal over in-graph rebuilds).
  step 220 python benchmarks/bench_engine.py --sizes 1000000,27000 --laws elb --steps 200 --no-reference \
      --force-modes particle:64,particle:64+ell,contact,contact+ell --json "$OUT/engine.json"
  for v in particle:64 particle:64+ell; do
    step 150 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.1 --skip-single \
        --force-mode $v --json "$OUT/batch_${v//[:+]/_}.json" > "$OUT/log_batch_${v//[:+]/_}.txt"
    echo "-- batch $v"; tail -n 4 "$OUT/log_batch_${v//[:+]/_}.txt"
  done
  step 110 python benchmarks/gpu_check.py --laws elb > "$OUT/log_check.txt"; grep -c "bitwise.*True" "$OUT/log_check.txt"
  grep "False\|FAIL\|PASS\|rror\|ell lists" "$OUT/log_check.txt" | head -8
  ;;
J)
  # The 64-case batch: 64 worlds of the paper-scale case (ELB, ST 0-2 N/m, mu_r 0.2, one packing), 2 s after
  # gate opening, no early stop. Progress lines every 0.1 s simulated give the rate if the limit cuts it.
  step 575 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 2.0 --skip-single \
      --json "$OUT/bench_drawdown64.json"
  ;;
AQ)
  # Ran in session 13 on git branch bridge-cache, which its +cache labels need (slower: RESULTS.md, "Session
  # 13"): the ELB pair constants (rupture distance, Easo coefficients) kept per slot between rebuilds, on by
  # default in the slot modes.
  # Against main in .device/old_tree (`git archive main warp_dem | tar -x -C .device/old_tree`): the flowing
  # drawdown's step (contact mode) in alternation, the box at 27,000 and 1M, the 64-world batch to 0.1 s in the
  # particle mode with and without the cache, the paper-scale case of each tree, the GPU check.
  for v in new old new old; do
    P="$PROF_STOPPED"; [ $v = old ] && P="$OLD $PROF_STOPPED"
    step ${L:-90} $P --json "$OUT/prof_$v.json" > "$OUT/log_prof_$v.txt"
    echo "-- $v"; grep "drawdown\|contact_forces\|sum_forces" "$OUT/log_prof_$v.txt" | head -3
    L=30  # the first settles the packing on a fresh machine
  done
  step 150 python benchmarks/bench_engine.py --sizes 27000,1000000 --laws elb --steps 200 --no-reference \
      --force-modes contact,particle:64,particle:64+cache --json "$OUT/engine.json"
  for v in particle:64 particle:64+cache particle:64; do
    step 70 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.1 --skip-single \
        --force-mode $v 2>&1 | grep "batch x64: run" | sed "s/^/$v /"
  done
  step 30 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper" > "$OUT/log_paper.txt"; tail -3 "$OUT/log_paper.txt"
  step 30 $OLD $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/paper_old" > "$OUT/log_paper_old.txt"; tail -3 "$OUT/log_paper_old.txt"
  step 90 $NEW python benchmarks/gpu_check.py --laws elb > "$OUT/log_check.txt"; grep -c "bitwise.*True" "$OUT/log_check.txt"
  grep "False\|FAIL\|PASS\|rror" "$OUT/log_check.txt" | head -8
  ;;
AR)
  # Session 13: the sweep command at paper scale, end to end on a fresh machine (the packing's settle,
  # the kernels' build, one batch of 27 worlds run to rest or 3 s), in this process (no Dask worker).
  t0=$(date +%s)
  step 560 python -m warp_dem.cli sweep --model elb --surface-tension 0:2:0.25 --rolling-friction 0.1,0.2,0.3 \
      --preset paper --workers 0 --device cuda:0 --out "$OUT/sweep" > "$OUT/log_sweep.txt"
  echo "== sweep: $(( $(date +%s) - t0 )) s wall"; tr '\r' '\n' < "$OUT/log_sweep.txt" | grep -v '^$' | tail -6
  [ -f "$OUT/sweep/summary.csv" ] && wc -l "$OUT/sweep/summary.csv"
  ;;
AS)
  # AR at the 2 s a case (--end-time 2.0: the paper preset's own is 3 s), with the runner's reports in the
  # log (a line at most every 30 s), then the same with --fast-math into another folder (its packing and kernels
  # cached by then). AS_VARIANTS=default: only the first; "default hertz": the default, then --settle-law hertz.
  # Session 15 (f79d071) ran it: both stalled in the 27 identical host insertions, since made once. A step's
  # limit is AS_LIMIT (default 280 s); a whole 27-world sweep may take 300-500 s on an H100. Since session 16 each
  # packing is stored as its world settles: a call cut short keeps those settled (in /tmp/warp_dem_packings, while
  # the machine stays warm), so the same call again (a resumed sweep) times the rest, the 2 s runs.
  # Session 19 (6269d09, H200) ran AS_VARIANTS=hertz: 195.6 s. A sweep folder's series (21 MB) cannot come back
  # (16 MiB a file): the sweep writes under /tmp and only its summary, manifest and figure are copied to $OUT.
  for v in ${AS_VARIANTS:-default fast}; do
    F=""; [ $v = fast ] && F="--fast-math"; [ $v = hertz ] && F="--settle-law hertz"  # AS_VARIANTS="default hertz"
    t0=$(date +%s)
    step ${AS_LIMIT:-280} python -m warp_dem.cli sweep --model elb --surface-tension 0:2:0.25 --rolling-friction 0.1,0.2,0.3 \
        --preset paper --end-time 2.0 --workers 0 --device cuda:0 $F --out "/tmp/sweep_$v" > "$OUT/log_sweep_$v.txt"
    echo "== sweep $v: $(( $(date +%s) - t0 )) s wall"; tail -4 "$OUT/log_sweep_$v.txt"
    for f in summary.csv sweep.json sweep_summary.png; do [ -f "/tmp/sweep_$v/$f" ] && cp "/tmp/sweep_$v/$f" "$OUT/${v}_$f"; done
  done
  ;;
AX)
  # Session 17, when only ~5 minutes of device time are left: this session's changes to the stepping loop
  # (a third health kernel per check, the overflow step recorded in the list rebuilds) on the paper-scale
  # case end to end (settling its packing on a fresh machine) against session 13's 9.1 s of stepping, the
  # 27k ELB step, then the bitwise checks (a world in a batch equals the world alone, on the GPU).
  step 170 $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/case" > "$OUT/log_case.txt"
  tr '\r' '\n' < "$OUT/log_case.txt" | grep -v '^$' | tail -5
  step 70 python benchmarks/bench_engine.py --sizes 27000 --laws elb --steps 200 --no-reference \
      --json "$OUT/bench_engine.json" > "$OUT/log_engine.txt"; tail -6 "$OUT/log_engine.txt"
  step 90 $NEW python benchmarks/gpu_check.py --laws elb > "$OUT/log_check.txt"; grep -c "bitwise.*True" "$OUT/log_check.txt"
  grep "False\|FAIL\|PASS\|rror" "$OUT/log_check.txt" | head -8
  ;;
AY)
  # Session 20: the study's 66 cases as one sweep, end to end: SJKR CED 0-20e5 step 2e5 and ELB ST 0-2 step 0.2
  # (11 each) at mu_r 0.1, 0.2, 0.3, the paper preset to 2 s, one packing per mu_r (--settle-law hertz, as in the
  # validation study), so two batches of 33 worlds (a batch holds one model). Rerunning the same command resumes
  # (finished cases skipped, packings cached while the machine stays warm). Summary, manifest and figure come back.
  # AY_FAST=1 (session 26): the same sweep with --fast-math, into its own directory; AY_MODELS=elb,sjkr: the ELB
  # batch first (the default runs SJKR's first), so that a deadline that cuts the sweep leaves the ELB batch.
  t0=$(date +%s); P=""; [ "${AY_OLD:-0}" = 1 ] && P=$OLD  # AY_OLD=1: the tree in .device/old_tree
  F=""; D=sweep66; [ "${AY_FAST:-0}" = 1 ] && F=--fast-math && D=sweep66_fast
  step ${AY_LIMIT:-560} $P python -m warp_dem.cli sweep --model ${AY_MODELS:-sjkr,elb} --ced 0:20e5:2e5 --surface-tension 0:2:0.2 \
      --rolling-friction 0.1,0.2,0.3 --preset paper --end-time 2.0 --workers 0 --device cuda:0 --settle-law hertz \
      $F --out /tmp/$D > "$OUT/log_$D.txt"
  echo "== $D: $(( $(date +%s) - t0 )) s wall"; tr '\r' '\n' < "$OUT/log_$D.txt" | grep -v '^$' | tail -6
  for f in summary.csv sweep.json sweep_summary.png; do [ -f "/tmp/$D/$f" ] && cp "/tmp/$D/$f" "$OUT/${D}_$f"; done
  ;;
BC)
  # Session 24: the search's stage (Simulator search_stage_width: the counting pass keeps each particle's
  # neighbours, the fill pass copies them instead of scanning the cells again), 24 against 0 (two scans, the
  # default until this part ran in session 25 on an H100; 24 is the default since) on this tree: the rebuild alone at 27k and
  # in the 64-world batch (lists compared), the 64-world batch to 0.05 s in alternation, the bitwise checks
  # (in-graph rebuilds); then BB's 27k box and paper-scale case on this tree and the old one (.device/old_tree =
  # 02c3f92: the contact mode's slot order, reverted since, and no stage) while the deadline lets them.
  # The caps too: the stage adds 16 B of spills at the search's caps (local frame 40 -> 56 B at 56 registers,
  # 104 -> 120 B at 40; uncapped 70 -> 72 registers; sm_90, read without a GPU).
  step 150 python benchmarks/bench_search.py --device cuda:0 --caps 56,64 --stage-widths 0,24,0,24,16,32 \
      --json "$OUT/search27k.json" | grep -v '^Module'
  step 120 python benchmarks/bench_search.py --device cuda:0 --worlds 64 --warmup 2000 --repeats 10 --caps 40,48 \
      --stage-widths 0,24,0,24 --json "$OUT/search64.json" | grep -v '^Module'
  for w in 0 24 0 24; do
    step 60 python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.05 --skip-single \
        --search-stage-width $w > /tmp/log_bd64_$w.txt
    echo "== batch stage $w"; grep -i "batch x" /tmp/log_bd64_$w.txt | tail -2
  done
  # Session 25's frozen worlds add a load and a branch a thread to a batch's kernels (none here: every world
  # ends at 0.05 s): this tree at stage 0 against the old one, which has neither.
  step 60 $OLD python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.05 --skip-single \
      > /tmp/log_bd64_old.txt
  echo "== batch old tree"; grep -i "batch x" /tmp/log_bd64_old.txt | tail -2
  # What the freezing saves: world k ends at (k + 1) / 32 of 0.32 s, its finished worlds frozen or stepping on
  # (session 25 ran it on the warm machine after BC: the first world's end time must be 0.01 s at least).
  for f in "" --no-freeze; do
    step 90 python benchmarks/bench_drawdown.py --device cuda:0 --cases 32 --end-time 0.32 --skip-single --staggered \
        $f > /tmp/log_bd64_stagger$f.txt
    echo "== batch staggered $f"; grep -i "batch x" /tmp/log_bd64_stagger$f.txt | tail -2
  done
  step 110 python benchmarks/gpu_check.py --out /tmp/gpucheck > /tmp/log_check.txt
  echo "== check"; grep -i "pass\|fail\|false" /tmp/log_check.txt | tail -6
  BE27="python benchmarks/bench_engine.py --sizes 27000 --laws elb --steps 500 --force-modes contact,particle --no-reference"
  for t in new old new old; do
    P=""; [ $t = old ] && P=$OLD
    step 60 $P $BE27 > /tmp/log_be27_$t.txt; echo "== box27k $t"; grep -i "elb" /tmp/log_be27_$t.txt
  done
  for t in new old; do
    P=""; [ $t = old ] && P=$OLD
    step 60 $P $STUDY --st 1.8 --ced '' --rolling 0.2 --out /tmp/case_$t > /tmp/log_case_$t.txt
    echo "== case $t"; tr '\r' '\n' < /tmp/log_case_$t.txt | grep -i "end to end\|^elb " | tail -2
  done
  ;;
BD)
  # Session 26: Easo's force and rupture distance from one logarithm (an exp in place of each of the two pow of a
  # bridged pair's evaluation) against .device/old_tree (c4fede9, the tree before it), kernel_trees.
  kernel_trees
  ;;
BE)
  # Session 26, after BD: one division where there were several (a contact's unit normal: 1/d times the
  # vector, not a division a component; both bridge shares from one 1/(R_a+R_b)^2; the sliding spring's cut)
  # against .device/old_tree (main, with BD's change), kernel_trees. Not timed in session 26 (no machine came): the
  # change is on git branch one-division, reverted on main; carry it as .device/new_tree (see NEW above) beside
  # .device/old_tree = main (`git archive main warp_dem`).
  kernel_trees
  ;;
BB)
  # Session 23, for the next session: main against 02c3f92 (.device/old_tree: the contact mode's slot order still
  # in, the isfinite test already out), so the slot order's revert (a9ec738) is timed on one card: the 27k box in
  # both force modes twice per tree, the paper-scale case end to end per tree, then the 66-case sweep with
  # fast_math (AY's grid, --fast-math: the default's time is session 23's 404 s).
  BE27="python benchmarks/bench_engine.py --sizes 27000 --laws elb --steps 500 --force-modes contact,particle --no-reference"
  for t in new old new old; do
    P=""; [ $t = old ] && P=$OLD
    step 60 $P $BE27 > "$OUT/log_be27_$t.txt"; echo "== box27k $t"; grep -i "elb" "$OUT/log_be27_$t.txt"
  done
  for t in new old; do
    P=""; [ $t = old ] && P=$OLD
    step 90 $P $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/case_$t" > "$OUT/log_case_$t.txt"
    echo "== case $t"; tr '\r' '\n' < "$OUT/log_case_$t.txt" | grep -i "end to end\|^elb " | tail -2
  done
  t0=$(date +%s)
  step ${BB_LIMIT:-420} python -m warp_dem.cli sweep --model sjkr,elb --ced 0:20e5:2e5 --surface-tension 0:2:0.2 \
      --rolling-friction 0.1,0.2,0.3 --preset paper --end-time 2.0 --workers 0 --device cuda:0 --settle-law hertz \
      --fast-math --out /tmp/sweep66_fast > "$OUT/log_sweep66_fast.txt"
  echo "== sweep66 fast: $(( $(date +%s) - t0 )) s wall"; tr '\r' '\n' < "$OUT/log_sweep66_fast.txt" | grep -v '^$' | tail -4
  for f in summary.csv sweep_summary.png; do [ -f "/tmp/sweep66_fast/$f" ] && cp "/tmp/sweep66_fast/$f" "$OUT/sweep66_fast_$f"; done
  ;;
BA)
  # Session 21: AZ cut for a short window (device time nearly spent): the settled 1M ELB box in the particle mode
  # first (old tree, then this one: where the while-while loop can only cost), then the flowing 64-world batch
  # to ${AZ_END:-0.05} s (this tree, then the old), as far as the deadline lets them.
  box_trees
  batch_trees "${AZ_END:-0.05}"
  ;;
AZ)
  # Session 20: this tree's apart slots out of the full law's way against main 6a35ad9 (.device/old_tree): the
  # particle mode's while-while gather on the flowing 64-world batch to 0.1 s (half its listed pairs apart; the
  # first run settles the packing, the same format in both trees), the contact mode's slot order on the
  # paper-scale case end to end, then the settled 1M ELB box in the particle mode (every listed pair touches:
  # the inner loop's gap test is pure cost there).
  batch_trees "${AZ_END:-0.1}"
  for t in new old; do
    P=""; [ $t = old ] && P=$OLD
    step 90 $P $STUDY --st 1.8 --ced '' --rolling 0.2 --out "$OUT/case_$t" > "$OUT/log_case_$t.txt"
    echo "== case $t"; tr '\r' '\n' < "$OUT/log_case_$t.txt" | grep -i "end to end\|^elb " | tail -2
  done
  [ "${AZ_BOX:-1}" = 0 ] || box_trees  # AZ_BOX=0: without the box
  ;;
AT)
  # Not run yet (session 13): where the 64-world batch's step goes beyond the engine. The batch runs at 39% of
  # the 1M box's particle-steps/s (H100, session 10); the same flowing batch profiled without and with the
  # run's metrics recorders (one per world, sampling every 0.01 s), kernels and graph-replay step time.
  for r in "" "--recorders"; do
    step 240 python benchmarks/profile_step.py --scene drawdown --preset paper --worlds 64 --warmup 2000 \
        --steps 1000 $r --json "$OUT/prof_batch${r:+_rec}.json" > "$OUT/log_prof_batch${r:+_rec}.txt"
    grep "drawdown\|^  [a-z_]" "$OUT/log_prof_batch${r:+_rec}.txt" | head -14
  done
  ;;
AW)
  # One call for both of session 14's changes, when only one fits: the 64-world batch to 0.5 s on this tree
  # without and with a re-sort every 2,000 steps (the first settles the format-5 packing), then main bb99333
  # (.device/old_tree: packings kept in the insertion's order) for the settled packings' re-sort. A run the
  # deadline cuts keeps its rates so far in its JSON.
  for r in 0 2000; do
    step 200 $BD64 --reorder-interval $r --json "$OUT/bd64_reorder$r.json" > "$OUT/log_bd64_reorder$r.txt"
    echo "== reorder $r"; grep -i "batch x" "$OUT/log_bd64_reorder$r.txt"
  done
  step 200 $OLD $BD64 --json "$OUT/bd64_old.json" > "$OUT/log_bd64_old.txt"; echo "== old"; grep -i "batch x" "$OUT/log_bd64_old.txt"
  ;;
AV)
  # The periodic spatial re-sort (Simulator reorder_interval, this tree) in the 64-world batch to 0.5 s (the flow
  # scatters the packing's order: 0.109 -> 0.168 sectors per neighbour over 1 s of a quick drawdown): without,
  # every 2,000 and every 10,000 steps (about 120 s each on an H100); the packing cached by the first run.
  for r in 0 2000 10000; do
    step 175 $BD64 --reorder-interval $r --json "$OUT/bd64_reorder$r.json" > "$OUT/log_bd64_reorder$r.txt"
    echo "== reorder $r"; grep -i "batch x\|particle-steps" "$OUT/log_bd64_reorder$r.txt" | tail -2
  done
  ;;
AU)
  # The settled packings stored in Z-order again (this tree) against main bb99333 in .device/old_tree (the
  # insertion's Z-order kept through settling): the 64-world batch to 0.1 s, trees alternated (each settles its
  # own packing first: the packing format differs), then the profile of the batch on this tree.
  BD64S="python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --end-time 0.1 --skip-single"
  for t in old new old new; do
    if [ $t = old ]; then step 150 $OLD $BD64S --json "$OUT/bd64_$t.json" > "$OUT/log_bd64_$t.txt"
    else step 150 $BD64S --json "$OUT/bd64_$t.json" > "$OUT/log_bd64_$t.txt"; fi
    echo "== $t"; grep -i "batch\|particle-steps" "$OUT/log_bd64_$t.txt" | tail -3
  done
  ;;
esac
# One archive of everything (only files at most two folders down come back, at most 8 of them).
(cd "$OUT" && [ -n "$(ls -A)" ] && tar czf all.tgz --remove-files --exclude all.tgz -- * && ls -la all.tgz)
echo "== $(date +%T) done"
