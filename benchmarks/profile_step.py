"""Where a step's time goes: GPU time per kernel (Warp activity timing), against the graph-replay step time.

For each size and law, the benchmark packing of ``bench_engine.py`` is stepped twice:

* with CUDA graphs (what users run): wall time per step;
* with plain launches under ``wp.timing_begin`` (CUDA events per launch): GPU time per kernel.

The difference between the graph step time and the summed kernel time is the launch and
dependency overhead the graph still pays (gaps between nodes). The table lists, per kernel, the
launches per step, the GPU time per step [µs] and its share.

    python benchmarks/profile_step.py --sizes 27000,1000000 --laws hertz,elb --json results/profile.json

The drawdown scene (paper preset: 27,000 particles, ELB ST 1.8 N/m; settled packing from the cache or
settled first), profiled while it flows: the gate opens, ``--warmup`` steps run, then ``--steps``
are timed, so rebuilds (triggered by the falling grains) and mesh-wall contacts are included:

    python benchmarks/profile_step.py --scene drawdown --preset paper --steps 2000 --json results/profile_dd.json

Under Nsight Compute (hardware counters of a few launches after warm-up, plain launches):

    ncu --clock-control none --launch-skip 400 --launch-count 12 --section SpeedOfLight \\
        --section MemoryWorkloadAnalysis --section Occupancy --csv \\
        python benchmarks/profile_step.py --sizes 1000000 --laws elb --ncu
"""

import argparse
import json
import pathlib
import sys
import time
from collections import defaultdict

import numpy as np
import warp as wp

# Run as a script: the repository's root, after PYTHONPATH (gpu_session.sh puts an older tree first).
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1]))
import warp_dem as wd  # noqa: E402
from benchmarks.bench_engine import LAWS, settling_box  # noqa: E402


def register_cap(text):
    """A register-cap option: "auto", "none" (None: the compiler's choice) or an integer."""
    return text if text == "auto" else None if text == "none" else int(text)


def kernel_times(sim, steps):
    """GPU time per kernel over ``steps`` plain-launch steps: {name: (launches, seconds)}."""
    wp.synchronize_device(sim.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    sim.step(steps)
    results = wp.timing_end()
    table = defaultdict(lambda: [0, 0.0])
    for r in results:
        name = r.name.split("(")[0].strip()
        name = name.replace("forward kernel ", "")
        table[name][0] += 1
        table[name][1] += r.elapsed * 1e-3  # ms -> s
    return {k: tuple(v) for k, v in table.items()}


def force_attribution(sim, reps=200):
    """Where the force evaluation's time goes, at the current state: seconds per evaluation as it is and
    with every wall slot emptied (the mesh-wall share), and how unevenly the listed pairs fill a warp.

    Evaluating the forces again updates the contact histories: call this last on a simulator.
    """
    c = sim.contacts
    n = sim.model.particle_count
    clock = time.perf_counter if sim.device.is_cuda else time.process_time  # CPU: one thread's work

    def per_call():
        sim._compute_forces()
        wp.synchronize_device(sim.device)
        t0 = clock()
        for _ in range(reps):
            sim._compute_forces()
        wp.synchronize_device(sim.device)
        return (clock() - t0) / reps

    counts = c.count.numpy()[:n].astype(np.float64)
    if sim.particle_order.shape[0]:  # force_mode="balanced": the threads' particles, in thread order
        counts = counts[sim.particle_order.numpy()]
    warps = counts[: n - n % 32].reshape(-1, 32) if n >= 32 else counts.reshape(1, -1)
    slots = c.wall_wall.numpy()
    out = {"pairs_per_particle": float(counts.mean()), "pairs_max": int(counts.max()),
           # a warp runs as long as its busiest thread: mean over warps of max/mean listed pairs
           "warp_pair_imbalance": float(np.mean(warps.max(axis=1) / np.maximum(warps.mean(axis=1), 1e-30))),
           "wall_slots_per_particle": float((slots >= 0).sum() / n)}
    out["force_s"] = per_call()
    saved = wp.clone(c.wall_wall)
    c.wall_wall.fill_(-1)
    sim._write_thread_maps()  # the wall pass's list, now empty
    out["force_no_walls_s"] = per_call()
    wp.copy(c.wall_wall, saved)
    sim._write_thread_maps()
    out["wall_share"] = 1.0 - out["force_no_walls_s"] / out["force_s"]
    print(f"  force evaluation {1e6 * out['force_s']:.1f} us, without wall slots "
          f"{1e6 * out['force_no_walls_s']:.1f} us (walls {out['wall_share']:.0%}); listed pairs per particle "
          f"{out['pairs_per_particle']:.2f} (max {out['pairs_max']}), warp imbalance max/mean "
          f"{out['warp_pair_imbalance']:.2f}, wall slots per particle {out['wall_slots_per_particle']:.2f}")
    return out


def graph_step_time(model_args, law, steps, check_interval, force_mode="particle"):
    """Median seconds per step with CUDA graphs (3 timed runs after warm-up)."""
    model = settling_box(*model_args)
    sim = wd.Simulator(model, LAWS[law](), dt=1e-6, check_interval=check_interval, force_mode=force_mode)
    sim.step(check_interval)
    wp.synchronize_device(sim.device)
    samples = []
    for _ in range(3):
        t0 = time.perf_counter()
        sim.step(steps)
        wp.synchronize_device(sim.device)
        samples.append((time.perf_counter() - t0) / steps)
    return float(np.median(samples)), sim.rebuild_count


def drawdown_sim(device, preset, graphs, force_mode=None, slot_width=None, block_dim=None, skin=None,
                 max_registers=None, worlds=1, search_registers="auto", fast_math=False, recorders=False,
                 stage_width=None):
    """A flowing drawdown (gate open) of ``preset`` (``slot_width`` [m]: None keeps the preset's;
    ``force_mode`` None: the scene's; ``skin`` [m] None: the scene's, DrawdownConfig.skin_factor x mean radius;
    ``worlds`` > 1: a :class:`~warp_dem.scenes.DrawdownBatch` of that many worlds, ELB ST 0-2 N/m; ``recorders``:
    with the metrics recorders a batch run attaches, one per world, sampling every 0.01 s; ``stage_width``:
    Simulator search_stage_width, None the Simulator's): returns
    (the Drawdown or batch with its gate opening, its DrawdownConfig)."""
    from warp_dem.scenes import DrawdownConfig, build_drawdown, build_drawdown_batch
    from warp_dem.scenes.batch import PRESETS

    kw = dict(PRESETS[preset], settle_law="hertz")
    if slot_width is not None:
        kw["slot_width"] = slot_width
    config = DrawdownConfig(**kw)
    sim_options = dict(use_graphs=graphs, force_block_dim=block_dim,
                       **({"force_mode": force_mode} if force_mode else {}),
                       **({"skin": skin} if skin else {}),
                       **({"force_max_registers": max_registers} if max_registers else {}),
                       **({"fast_math": True} if fast_math else {}),
                       **({"search_stage_width": stage_width} if stage_width is not None else {}),
                       search_max_registers=search_registers)
    if worlds > 1:  # the batch benchmark's worlds: one packing, surface tensions over the study's 0-2 N/m
        laws = [wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=float(st)))
                for st in np.linspace(0.0, 2.0, worlds)]
        dd = build_drawdown_batch([config] * worlds, laws, device=device, sim_options=sim_options)
        if recorders:
            from warp_dem.scenes.batch import RECORD_PERIOD

            dd._attach_recorders(max(1, round(RECORD_PERIOD / dd.sim.dt)))
    else:
        dd = build_drawdown(config, wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8)),
                            device=device, sim_options=sim_options)
    dd.open_gate()  # dd.step stops the gate once it has cleared the slot
    return dd, config


def report_rows(label, n, device, steps, rebuilds, kernels, graph_s):
    total = sum(t for _, t in kernels.values())
    print(f"\n{label} {n:,} particles on {device.name}: {rebuilds} rebuilds in {steps} steps; "
          f"kernels {1e6 * total / steps:.1f} us/step of GPU time; graph replay "
          f"{1e6 * graph_s:.1f} us/step (overhead {1e6 * (graph_s - total / steps):.1f} us/step)")
    print(f"  {'kernel':56s} {'launches/step':>13s} {'us/step':>9s} {'share':>6s}")
    for name, (count, t) in sorted(kernels.items(), key=lambda kv: -kv[1][1]):
        print(f"  {name[:56]:56s} {count / steps:13.3f} {1e6 * t / steps:9.2f} {t / max(total, 1e-30):6.1%}")
    return {"law": label, "particles": n, "steps": steps, "rebuilds": rebuilds, "kernel_s_per_step": total / steps,
            "graph_s_per_step": graph_s,
            "kernels": {k: {"launches": c, "seconds": t} for k, (c, t) in kernels.items()}}


def profile_drawdown(args, device):
    """Kernel times of the flowing drawdown (plain launches), then its graph-replay step time."""
    dd, config = drawdown_sim(device, args.preset, graphs=False, force_mode=args.force_mode,
                              slot_width=args.slot_width, block_dim=args.force_block_dim, skin=args.skin,
                              max_registers=args.force_max_registers, worlds=args.worlds,
                              search_registers=args.search_max_registers, fast_math=args.fast_math,
                              recorders=args.recorders, stage_width=args.search_stage_width)
    dd.step(args.warmup)
    sim = dd.sim
    gate_moving = dd.gate_moving  # the timed steps below do not stop it: report it
    mode = (sim.force_mode, sim.force_block_dim)  # as resolved ("auto" picks by size)
    r0 = sim.rebuild_count
    kernels = kernel_times(sim, args.steps) if device.is_cuda else {}
    rebuilds = sim.rebuild_count - r0
    n = sim.model.particle_count
    skin = {"skin_m": sim.skin, "skin_over_mean_radius": sim.skin / float(np.mean(sim.model.radius_host))}
    attribution = force_attribution(sim)
    del sim, dd
    graph_s = float("nan")
    if device.is_cuda:
        dd, _ = drawdown_sim(device, args.preset, graphs=True, force_mode=args.force_mode,
                             slot_width=args.slot_width, block_dim=args.force_block_dim, skin=args.skin,
                             max_registers=args.force_max_registers, worlds=args.worlds,
                             search_registers=args.search_max_registers, fast_math=args.fast_math,
                             recorders=args.recorders, stage_width=args.search_stage_width)
        dd.step(args.warmup)
        sim = dd.sim
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        sim.step(args.steps)
        wp.synchronize_device(device)
        graph_s = (time.perf_counter() - t0) / args.steps
    state = "gate moving" if gate_moving else "gate stopped"
    cohesion = "ELB 1.8" if args.worlds == 1 else f"{args.worlds} worlds, ELB 0-2" + (
        ", recorders" if args.recorders else "")
    label = (f"drawdown ({args.preset}, {1000 * config.slot_width:.0f} mm slot, {cohesion}, {state}, skin "
             f"{skin['skin_over_mean_radius']:.2f} R)")
    row = report_rows(label, n,
                      device, args.steps, rebuilds, kernels, graph_s)
    row["config"] = config.to_dict()
    row["force_attribution"] = attribution
    row.update(skin)
    row["gate_moving"] = gate_moving
    row["worlds"] = args.worlds
    row["recorders"] = args.recorders
    row["force_mode"], row["force_block_dim"] = mode
    row["fast_math"] = args.fast_math
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="27000,1000000")
    p.add_argument("--laws", default="hertz,elb")
    p.add_argument("--steps", type=int, default=200, help="steps per measurement")
    p.add_argument("--check-interval", type=int, default=50)
    p.add_argument("--device", default=None)
    p.add_argument("--ncu", action="store_true", help="plain launches only, few steps (run under ncu)")
    # (older trees, timed with this script by gpu_session.sh, have no "auto")
    modes = getattr(wd.simulator, "FORCE_MODE_CHOICES", wd.simulator.FORCE_MODES)
    p.add_argument("--force-mode", choices=modes, default=None,
                   help="Simulator force_mode (default: the scene's: particle for the box, auto for the drawdown)")
    p.add_argument("--fast-math", action="store_true",
                   help="Simulator fast_math=True (approximate division, square root and transcendentals on CUDA)")
    p.add_argument("--force-block-dim", type=int, default=None,
                   help="drawdown: threads per block of the force kernels (default: Warp's 256)")
    p.add_argument("--scene", choices=("box", "drawdown"), default="box",
                   help="box: the bench_engine packing per size and law; drawdown: the flowing drawdown")
    p.add_argument("--preset", default="paper", help="drawdown preset (paper: 27,000 particles)")
    p.add_argument("--slot-width", type=float, default=None,
                   help="drawdown: slot width [m] (default: the preset's; the H200 profile of 2026-12-13 used 0.12)")
    p.add_argument("--force-max-registers", type=int, default=None,
                   help="drawdown: Simulator force_max_registers (default: the compiler's choice)")
    p.add_argument("--search-max-registers", type=register_cap, default="auto", metavar="auto|none|N",
                   help="drawdown: Simulator search_max_registers (default: the Simulator's auto; none: uncapped)")
    p.add_argument("--search-stage-width", type=int, default=None, metavar="N",
                   help="drawdown: Simulator search_stage_width (default: the Simulator's; 0: the search scans twice)")
    p.add_argument("--skin", type=float, default=None,
                   help="drawdown: Verlet skin [m] (default: the scene's, DrawdownConfig.skin_factor x mean radius); "
                        "metres, not a factor, so that trees without skin_factor run the same skin")
    p.add_argument("--warmup", type=int, default=3000, help="drawdown: steps after gate opening before timing")
    p.add_argument("--recorders", action="store_true",
                   help="drawdown batch (--worlds > 1): with the run's metrics recorders, one per world, sampling "
                        "every 0.01 s (their kernels and host monitors in the profile)")
    p.add_argument("--worlds", type=int, default=1,
                   help="drawdown: worlds of a batch (bench_drawdown's: one packing, ELB ST 0-2 N/m); 1: one scene")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.recorders and (args.scene != "drawdown" or args.worlds < 2):
        p.error("--recorders needs --scene drawdown and --worlds >= 2 (the recorders of a batch run)")
    if args.force_mode is None:
        from warp_dem.scenes.drawdown import SCENE_SIM_OPTIONS

        args.force_mode = SCENE_SIM_OPTIONS["force_mode"] if args.scene == "drawdown" else "particle"
    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device or ("cuda:0" if wp.is_cuda_available() else "cpu"))
    if device.is_cpu:
        print("note: on the CPU there is no kernel timing nor graph replay (CUDA only): the GPU columns read 0 and "
              "nan; this run only checks the script", file=sys.stderr)
    report = {"device": device.name, "warp": wp.config.version, "rows": []}
    if args.scene == "drawdown":
        report["rows"].append(profile_drawdown(args, device))
        args.sizes = ""
    for n in (int(s) for s in args.sizes.split(",") if s):
        for law in args.laws.split(","):
            model = settling_box(n, device)
            sim = wd.Simulator(model, LAWS[law](), dt=1e-6, check_interval=args.check_interval, use_graphs=False,
                               force_mode=args.force_mode,
                               **({"fast_math": True} if args.fast_math else {}))
            sim.step(args.check_interval)  # warm-up: compile, first rebuilds
            if args.ncu:
                sim.step(4)
                wp.synchronize_device(device)
                continue
            rebuilds0 = sim.rebuild_count
            kernels = kernel_times(sim, args.steps)
            rebuilds = sim.rebuild_count - rebuilds0
            del sim
            graph_s, _ = (graph_step_time((n, device), law, args.steps, args.check_interval, args.force_mode)
                          if device.is_cuda
                          else (float("nan"), 0))
            report["rows"].append(report_rows(law, n, device, args.steps, rebuilds, kernels, graph_s))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
