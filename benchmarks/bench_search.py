"""The neighbour search of a flowing drawdown, in variants of its register cap and stage width.

The paper-scale drawdown (27,000 particles, ELB ST 1.8 N/m; with ``--worlds`` a batch of it) flows
for ``--warmup`` steps with the gate opening; then, on that state, the rebuild runs ``--repeats``
times per variant of ``Simulator(search_max_registers=..., search_stage_width=...)`` (the search kernel is
swapped in place: the lists it writes are the same for every variant, and the benchmark checks it: exit
status 1 if not). Reported per variant: GPU time of one rebuild and of its two search launches (count, fill)
[µs], from CUDA events around each kernel (the rebuild's memsets, such as the stage counter's, are not in
the sum).

    python benchmarks/bench_search.py --device cuda:0 --caps none,40,48,56,64 --json results/search.json
    python benchmarks/bench_search.py --device cuda:0 --caps auto --stage-widths 0,16,24,32

On the CPU the numbers are one thread's and only compare variants with each other.
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import warp as wp

# Run as a script: the repository's root, for benchmarks.profile_step.
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1]))
from warp_dem.kernels.detection import make_detection_kernels  # noqa: E402
from warp_dem.simulator import resolve_search_registers  # noqa: E402


def time_rebuilds(sim, repeats):
    """Mean GPU time [s] of one rebuild, and of the search launches in it (CUDA activity timing; on the
    CPU wall time, the search not timed apart: NaN)."""
    wp.synchronize_device(sim.device)
    if not sim.device.is_cuda:
        start = time.perf_counter()
        for _ in range(repeats):
            sim._rebuild()
        return (time.perf_counter() - start) / repeats, float("nan")
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(repeats):
        sim._rebuild()
    results = wp.timing_end(synchronize=True)
    total = sum(r.elapsed for r in results) * 1e-3
    search = sum(r.elapsed for r in results if "list_neighbors" in r.name) * 1e-3
    return total / repeats, search / repeats


def lists(sim):
    """The lists a rebuild wrote: offsets, counts, and the used part of the neighbour and bridge arrays."""
    c = sim.contacts
    count = c.count.numpy().copy()
    used = int(count.sum())
    bridge = c.bridge.numpy()[:used].copy() if c.bridge.shape[0] else np.zeros(0)
    return c.offset.numpy().copy(), count, c.neighbor.numpy()[:used].copy(), bridge


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None)
    p.add_argument("--preset", default="paper")
    p.add_argument("--worlds", type=int, default=1, help="> 1: a batch of that many worlds (ST 0-2 N/m)")
    p.add_argument("--warmup", type=int, default=3000, help="steps of flow before the timing (gate opening)")
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--caps", default="none,40,48,56,64",
                   help="search_max_registers variants (none: no cap; auto: the Simulator's default for the scene)")
    p.add_argument("--stage-widths", default=None,
                   help="search_stage_width variants, each with every cap (default: the Simulator's; 0: two scans)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    from benchmarks.profile_step import drawdown_sim

    dd, _config = drawdown_sim(device, args.preset, graphs=False, worlds=args.worlds)
    dd.step(args.warmup)
    sim = dd.sim
    key = sim.law.kernel_key()
    reference = None
    rows = []
    print(f"search of the flowing drawdown ({args.preset}, {sim.model.particle_count:,} particles, after "
          f"{args.warmup} steps) on {device.name}: {args.repeats} rebuilds a variant")
    count = sim.contacts.count.numpy()
    print(f"  listed a particle: mean {count.mean():.2f}, max {count.max()}; particles above 16, 24, 32: "
          + ", ".join(f"{(count > w).mean():.2%}" for w in (16, 24, 32)))
    widths = [sim.search_stage_width] if args.stage_widths is None else [int(w) for w in args.stage_widths.split(",")]
    if min(widths) < 0:
        p.error(f"--stage-widths: integers >= 0, not {args.stage_widths}")
    for width in widths:
        for cap in args.caps.split(","):
            registers = None if cap == "none" else int(cap) if cap != "auto" else resolve_search_registers(
                "auto", sim.model.particle_count, sim.model.precision)
            sim.search_stage_width = width
            kept = sim._search_stage()[0]  # at most what the borrowed memory holds a particle
            sim._list_kernel = make_detection_kernels(sim.model.scalar, key, sim.model.wall_kinds, registers,
                                                      kept > 0)[0]
            sim._rebuild()  # compile and load outside the timing
            now = lists(sim)
            if reference is None:
                reference = now
            same = all(np.array_equal(a, b) for a, b in zip(reference, now))
            rebuild_s, search_s = time_rebuilds(sim, args.repeats)
            rows.append({"search_max_registers": registers, "search_stage_width": kept, "rebuild_us": 1e6 * rebuild_s,
                         "search_us": 1e6 * search_s, "lists_equal": same})
            print(f"  stage {kept:3d}, cap {cap:>5s}: rebuild {1e6 * rebuild_s:8.1f} us, search (2 launches) "
                  f"{1e6 * search_s:8.1f} us, lists equal {same}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device.name, "listed_mean": float(count.mean()), "listed_max": int(count.max()),
                       "preset": args.preset, "worlds": args.worlds, "warmup": args.warmup, "repeats": args.repeats,
                       "particles": sim.model.particle_count, "command": sys.argv, "rows": rows}, f, indent=1)
    return 0 if all(r["lists_equal"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
