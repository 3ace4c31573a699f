"""Drawdown throughput: one paper-scale drawdown end to end, and a batch of cases as worlds of one model.

The paper-scale case (27,000 particles, ELB ST 1.8 N/m, mu_r 0.2, dt 1e-5 s) runs the full
``--end-time`` (2 s by default) after gate opening with the drawdown procedure of ``warp-dem
drawdown`` (device recorder every 0.01 s, energy check per interval, final metrics); early stopping
is off (``stop_ke_ratio=0``) so every run does the same work. Settling is excluded and reported on
its own line: the packing is settled once (cohesionless settle, ``settle_law="hertz"``, so one
packing serves every surface tension) or loaded from the packing cache.

The batch runs ``--cases`` worlds of the same packing with surface tensions spread over the study's
range 0-2 N/m (one model, one simulator, gates opening together), and reports its wall time, the
cases per hour (build + run) and the particle-steps per second.

    python benchmarks/bench_drawdown.py --device cuda:0 --cases 64 --json results/bench_drawdown.json
    python benchmarks/bench_drawdown.py --device cpu --preset quick --cases 2 --end-time 0.02   # smoke test

Prints a compact table; with --json PATH writes every number.
"""

import argparse
import dataclasses
import json
import math
import pathlib
import platform
import sys
import time

import numpy as np
import warp as wp

wp.config.quiet = True
if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.19: module-load messages are INFO
    wp.config.log_level = wp.LOG_WARNING

# Run as a script: the repository's root, after PYTHONPATH (gpu_session.sh puts an older tree first).
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1]))
import warp_dem as wd  # noqa: E402
from benchmarks import bench_engine  # noqa: E402
from warp_dem.scenes import DrawdownConfig, build_drawdown, build_drawdown_batch  # noqa: E402
from warp_dem.scenes.batch import PRESETS, run_drawdown_case  # noqa: E402
from warp_dem.scenes.drawdown import RECORD_PERIOD, SCENE_SIM_OPTIONS  # noqa: E402

ST_RANGE = (0.0, 2.0)  # surface tensions of the batch [N/m], the study's range


def make_config(args) -> DrawdownConfig:
    """The benchmark scene: the preset, cohesionless settle (one packing for all strengths), no early stop."""
    kw = dict(PRESETS[args.preset], settle_law="hertz", stop_ke_ratio=0.0, end_time=args.end_time,
              rolling_friction=0.2)
    if args.cache_dir:
        kw["cache_dir"] = args.cache_dir
    if args.settle_max_time is not None:
        kw.update(settle_max_time=args.settle_max_time, settle_min_time=min(args.settle_max_time, 0.15))
    if args.particles is not None:
        kw["particle_count"] = args.particles
    if args.skin_factor is not None:
        kw["skin_factor"] = args.skin_factor
    return DrawdownConfig(**kw)


def law(st) -> wd.ContactLaw:
    return wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=float(st)))


def run_single(config, device, precision):
    """One drawdown as ``warp-dem drawdown`` runs it: returns (build info, run row)."""
    t0 = time.perf_counter()
    dd = build_drawdown(config, law(1.8), device=device, precision=precision)
    wp.synchronize_device(device)
    build_s = time.perf_counter() - t0
    sim = dd.sim
    t0 = time.perf_counter()
    info, series, summary = run_drawdown_case(dd)
    wall = time.perf_counter() - t0
    n = dd.model.particle_count
    settle = dict(dd.settle_info)
    return ({"worlds": 1, "from_cache": dd.from_cache, "build_s": build_s, "settle": settle, "particles": n},
            {"worlds": 1, "particles": n, "steps": info.steps, "wall_s": wall, "run_loop_s": info.wall_time,
             "particle_steps_per_s": n * info.steps / wall, "cases_per_hour": 3600.0 / wall,
             "mass_loss": summary["mass_loss"], "shear_angle_deg": summary["shear_angle_deg"],
             "angle_of_repose_deg": summary["angle_of_repose_deg"], "rebuilds": sim.rebuild_count})


def _progress_printer(sim, t0, n_particles, every_s=0.1, on_line=None):
    """A progress(sim) callback printing simulated time, wall time and the rate every ``every_s`` simulated
    seconds, so a run stopped by a time limit still tells how fast it went; ``on_line(row)`` also gets each
    line as a dict (the report keeps them, written as they come)."""
    state = {"next": sim.time + every_s, "steps0": sim.step_count}

    def progress(s):
        if s.time + 1e-12 < state["next"]:
            return
        state["next"] = s.time + every_s
        wall = time.perf_counter() - t0
        steps = s.step_count - state["steps0"]
        rate = n_particles * steps / max(wall, 1e-9)
        print(f"  t = {s.time:.2f} s simulated, {wall:.1f} s wall, {steps} steps, "
              f"{rate:.3e} particle-steps/s, {s.rebuild_count} rebuilds", flush=True)
        if on_line is not None:
            on_line({"time_s": s.time, "wall_s": wall, "steps": steps, "particle_steps_per_s": rate,
                     "rebuilds": s.rebuild_count})

    return progress


def register_cap(text):
    """``--search-max-registers``: "auto", "none" (None: the compiler's choice) or an integer."""
    return text if text == "auto" else None if text == "none" else int(text)


def force_options(spec):
    """Simulator options of ``--force-mode`` MODE[:THREADS[:REGISTERS]][+fast] (None or "": the scene's;
    see :func:`benchmarks.bench_engine.force_options`)."""
    return bench_engine.force_options(spec) if spec else {}


def run_batch(config, cases, device, precision, on_line=None, sim_options=None, staggered=False, freeze=None):
    """``cases`` worlds (surface tensions over ST_RANGE) in one model: build and run rows (``on_line``: as
    for :func:`_progress_printer`; ``sim_options``: extra Simulator options; ``staggered``: world k ends at
    (k + 1) / cases of the end time, as worlds of a sweep that come to rest one after the other, and the
    particle-steps per second count every world to the last one's end, the rate of a batch that ran them all;
    ``freeze``: ``DrawdownBatch.run``'s freeze_finished, None: its default)."""
    sts = np.linspace(*ST_RANGE, cases) if cases > 1 else np.array([1.8])
    configs = [config] * cases
    if staggered:
        configs = [dataclasses.replace(config, end_time=config.end_time * (k + 1) / cases) for k in range(cases)]
    t0 = time.perf_counter()
    batch = build_drawdown_batch(configs, [law(st) for st in sts], device=device, precision=precision,
                                 sim_options=sim_options)
    wp.synchronize_device(device)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = batch.run(progress=_progress_printer(batch.sim, t0, n_particles=batch.model.particle_count,
                                               on_line=on_line),
                    log=lambda line: print(f"  {line}", flush=True),
                    **({} if freeze is None else {"freeze_finished": freeze}))
    run_s = time.perf_counter() - t0
    n = batch.model.particle_count
    steps = max(r.info.steps for r in res)
    total = build_s + run_s
    return ({"worlds": cases, "particles": n, "wall_s": build_s},
            {"worlds": cases, "particles": n, "steps": steps, "wall_s": run_s,
             "particle_steps_per_s": n * steps / run_s, "cases_per_hour": 3600.0 * cases / total,
             "build_plus_run_s": total, "rebuilds": batch.sim.rebuild_count,
             "force_mode": batch.sim.force_mode, "force_block_dim": batch.sim.force_block_dim,
             "end_times": [c.end_time for c in configs], "freeze_finished": freeze,
             "mass_loss": [r.summary["mass_loss"] for r in res], "surface_tension": sts.tolist(),
             "shear_angle_deg": [r.summary["shear_angle_deg"] for r in res]})


def _fmt(v, spec):
    width = int(spec.split(".")[0].rstrip("dfe") or 0)
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-".rjust(width)
    return format(v, spec)


def print_table(report):
    rows = [("settle (once, excluded)", report["settle_row"]),
            ("single: build (cached packing)", report["single_build"]), ("single: run", report["single"]),
            (f"batch x{report['cases']}: build", report["batch_build"]),
            (f"batch x{report['cases']}: run", report["batch"])]
    print(f"drawdown benchmark: {report['device_name']} ({report['device']}), {report['precision']}, ELB, "
          f"{report['preset']} preset, dt {report['dt']:.3g} s, end time {report['end_time']:g} s")
    print(f"{'phase':32s} {'worlds':>6s} {'particles':>10s} {'steps':>8s} {'wall [s]':>10s} {'cases/h':>9s} "
          f"{'particle-steps/s':>17s}")
    for name, r in rows:
        print(f"{name:32s} {_fmt(r.get('worlds'), '6d')} {_fmt(r.get('particles'), '10d')} "
              f"{_fmt(r.get('steps'), '8d')} {_fmt(r.get('wall_s'), '10.2f')} {_fmt(r.get('cases_per_hour'), '9.1f')} "
              f"{_fmt(r.get('particle_steps_per_s'), '17.3e')}")
    s, b = report["single"], report["batch"]
    print(f"batch speed-up per case: {b['cases_per_hour'] / s['cases_per_hour']:.2f}x "
          f"(single {s['wall_s']:.1f} s per case; batch {b['build_plus_run_s'] / report['cases']:.2f} s per case)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    p.add_argument("--cases", type=int, default=64, help="worlds in the batch")
    p.add_argument("--end-time", type=float, default=2.0, help="simulated time after gate opening [s]")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="paper: 27,000 particles")
    p.add_argument("--precision", choices=("float32", "float64"), default="float32")
    p.add_argument("--particles", type=int, default=None, help="particle count before coarse graining")
    p.add_argument("--settle-max-time", type=float, default=None, help="cap the settling [s] (CPU smoke tests)")
    p.add_argument("--skin-factor", type=float, default=None,
                   help="Verlet skin / mean radius (DrawdownConfig.skin_factor; default: the scene's, 0.6)")
    p.add_argument("--force-mode", default=None, metavar="MODE[:THREADS[:REGISTERS]][+fast]",
                   help="the batch's Simulator force mode, force-kernel block size and register cap, +fast for "
                        "fast_math=True (default: the scene's, auto)")
    p.add_argument("--search-max-registers", type=register_cap, default="auto", metavar="auto|none|N",
                   help="the batch's Simulator search_max_registers (default: the Simulator's auto; none: uncapped)")
    p.add_argument("--search-stage-width", type=int, default=None, metavar="N",
                   help="the batch's Simulator search_stage_width (default: the Simulator's; 0: two scans)")
    p.add_argument("--reorder-interval", type=int, default=0, metavar="STEPS",
                   help="the batch's Simulator reorder_interval: a spatial re-sort every STEPS steps, a multiple of "
                        "the scenes' check_interval (100), or 0: none")
    p.add_argument("--staggered", action="store_true",
                   help="world k of the batch ends at (k + 1) / cases of --end-time (worlds of a sweep coming to rest "
                        "one after the other: what frozen worlds save)")
    p.add_argument("--no-freeze", action="store_true",
                   help="keep stepping the batch's finished worlds (DrawdownBatch.run freeze_finished=False)")
    p.add_argument("--cache-dir", default=None, help="packing cache (default: the library's)")
    p.add_argument("--skip-single", action="store_true", help="only the batch")
    p.add_argument("--json", default=None, metavar="PATH", help="write every number to PATH")
    args = p.parse_args(argv)
    every = SCENE_SIM_OPTIONS["check_interval"]
    if args.cases < 1 or not (math.isfinite(args.end_time) and args.end_time > 0) or args.reorder_interval < 0 \
            or args.reorder_interval % every:
        p.error(f"--cases must be >= 1, --end-time > 0 and --reorder-interval a multiple of {every} (the scenes' "
                "check_interval) or 0")
    if args.staggered and args.end_time / args.cases < RECORD_PERIOD:
        p.error(f"--staggered needs --end-time / --cases >= {RECORD_PERIOD} s (the first world's end time: a record "
                "needs a sample after gate opening)")
    wp.init()
    device = wp.get_device(args.device or ("cuda:0" if wp.is_cuda_available() else "cpu"))
    config = make_config(args)
    # Settle (or load) the shared packing first: excluded from every timing below.
    t0 = time.perf_counter()
    pre = build_drawdown(config, law(1.8), device=device, precision=args.precision)
    wp.synchronize_device(device)
    settle_wall = time.perf_counter() - t0
    settle_row = {"worlds": 1, "particles": pre.model.particle_count, "steps": int(pre.settle_info.get("steps", 0)),
                  "wall_s": settle_wall if not pre.from_cache else float(pre.settle_info.get("wall_time", math.nan))}
    from_cache_at_start = pre.from_cache
    del pre
    report = {"device": str(device), "device_name": device.name, "precision": args.precision, "preset": args.preset,
              "cases": args.cases, "end_time": args.end_time, "dt": config.time_step, "host": platform.node(),
              "warp": wp.config.version, "settle_row": settle_row, "packing_was_cached": from_cache_at_start,
              "config": config.to_dict(), "command": sys.argv}
    if args.skip_single:
        report["single_build"], report["single"] = {}, {"cases_per_hour": math.nan, "wall_s": math.nan}
    else:
        report["single_build"], report["single"] = run_single(config, device, args.precision)
        report["single_build"]["wall_s"] = report["single_build"]["build_s"]
    report["complete"], report["batch_progress"] = False, []

    def on_line(row):  # a run cut by a time limit keeps its rates on file
        report["batch_progress"].append(row)
        write_report(report, args.json)

    report["force_mode_asked"] = args.force_mode  # None: the scene's (auto); the batch row has the mode run
    report["batch_build"], report["batch"] = run_batch(config, args.cases, device, args.precision, on_line,
                                                       {**force_options(args.force_mode),
                                                        "search_max_registers": args.search_max_registers,
                                                        **reorder_options(args.reorder_interval),
                                                        **stage_options(args.search_stage_width)},
                                                       staggered=args.staggered,
                                                       freeze=False if args.no_freeze else None)
    report["complete"] = True
    print_table(report)
    if args.json:
        write_report(report, args.json)
        print(f"wrote {args.json}")
    return 0


def stage_options(width):
    """The search's stage width, only when asked for (an older tree has no such option)."""
    return {} if width is None else {"search_stage_width": width}


def reorder_options(interval):
    """The re-sort's Simulator option, only when asked for (an older tree, run for comparison, has none)."""
    return {"reorder_interval": interval} if interval else {}


def write_report(report, path):
    """Write ``report`` as JSON to ``path`` (None: nothing), atomically: a cut run leaves the last whole file."""
    if path is None:
        return
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(report, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
                   + "\n")
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
