"""``warp-dem`` command line: ``warp-dem drawdown ...`` runs the drawdown test and writes its results.

Outputs in ``--out DIR``: ``metrics.csv`` (time series), ``summary.json`` (final metrics and the full
configuration), PNG figures, ``drawdown.usd`` and, with ``--vtk``, a VTK series in ``DIR/vtk``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import re
import signal
import sys
import time
import warnings

from .cli_args import fraction_float, nonneg_float, nonneg_int, positive_float, quiet_warp
from .errors import CapacityError, SimulationUnstable
from .interrupt import DeferredInterrupt
from .scenes.drawdown import PRESETS as SCENE_PRESETS

PRESETS = tuple(SCENE_PRESETS)
MODELS = ("hertz", "sjkr", "elb")
SNAPSHOT_TIMES = (0.2, 0.6, 1.2)
CHECKPOINT_NAME = "checkpoint.npz"
#: Coarse-graining factor of the quick preset: 27,000 / 2.5^3 = 1,728 particles (ELB: ST x 2.5).
QUICK_COARSE_GRAINING = SCENE_PRESETS["quick"]["coarse_graining"]

#: CPU cost model for the printed estimate (Warp CPU backend, one thread): per step and per
#: particle-step [s], measured on the 2-core development machine with the ELB law (the quick preset,
#: 1,728 particles: 427 steps/s, 1.3 us per particle-step, in session 18; the engine's health checks
#: and bookkeeping have grown since the 0.85 us of the first sessions).
CPU_STEP_OVERHEAD = 6e-5
CPU_PARTICLE_STEP = 1.35e-6
#: Flow time the estimate assumes before the stop rule ends a run [s] (the quick preset stops near 2.4 s).
CPU_ESTIMATE_FLOW_TIME = 2.5


class ProgressBar:
    """Plain-text progress bar on a stream (``\\r`` updates): simulated time, steps/s, time left.

    Args:
        label: Text before the bar.
        total: Simulated time at 100% [s].
        stream: Output stream (default stderr).
        min_interval: Least wall time between redraws [s].
        enabled: False draws nothing.
        at_most: ``total`` is a bound the run may stop short of (a settling that ends once the packing rests):
            the total and the time left are shown as "<=". A :meth:`stage` has its exact duration.
        terminal: Redraw one line in place (``\r``); False writes a line per update, at most every
            ``log_interval`` [s] (a log file got a redraw every 0.2 s, 8.8 KB for a 30 s run). Default: whether
            the stream is a terminal.
    """

    def __init__(self, label, total, *, stream=None, min_interval=0.2, width=28, enabled=True, at_most=False,
                 terminal=None, log_interval=30.0):
        self.label = label
        self.total = float(total)
        self.at_most = bool(at_most)
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = bool(getattr(self.stream, "isatty", lambda: False)()) if terminal is None else bool(terminal)
        self.min_interval = min_interval if self.terminal else max(min_interval, log_interval)
        self.width = width
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.start_steps = None
        self.last = 0.0
        self.start_time = None
        self._sim = None
        self.offset = 0.0  # simulated time [s] of the earlier simulators (settling, then relaxation)
        self.t_from = 0.0

    def __call__(self, sim, sim_time=None):
        """Redraw from a simulator (``sim.step_count``, ``sim.time``); ``sim_time`` overrides the time shown.
        A new simulator (the relaxation after the settling) continues the bar where the last one ended and
        restarts the rate."""
        now = time.perf_counter()
        if self.start_steps is None or sim is not self._sim:
            if self._sim is not None:
                self.offset += self._sim.time - self.start_time
            self._sim = sim
            self.start_steps, self.start_time, self.t0 = sim.step_count, sim.time, now
            self.t_from = self.offset if sim_time is None else sim_time  # the time shown when this pace began
        if not self.enabled or (now - self.last < self.min_interval):
            return
        self.last = now
        t = (self.offset + sim.time - self.start_time) if sim_time is None else sim_time
        self.draw(t, sim.step_count - self.start_steps, now - self.t0, t_from=self.t_from)

    def stage(self, label, duration):
        """A new stage of ``duration`` [s] of simulated time from now on (the relaxation after the settling, or
        the only one when the packing came from the cache): the label changes and the total becomes the time
        shown so far + ``duration``."""
        self.label = label
        self.at_most = False
        shown = self.offset + (self._sim.time - self.start_time) if self._sim is not None else 0.0
        self.total = shown + float(duration)

    def draw(self, t, steps, elapsed, t_from=0.0):
        """Draw the bar for simulated time ``t`` [s] after ``steps`` steps in ``elapsed`` wall seconds, those of
        the simulated time since ``t_from`` [s] (the time left extrapolates their pace)."""
        frac = min(max(t / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        fill = int(round(frac * self.width))
        rate = steps / elapsed if elapsed > 0 else 0.0
        done = min(t, self.total) - t_from
        left = elapsed * (self.total - min(t, self.total)) / done if done > 0 else math.nan
        bound = "<=" if self.at_most else ""
        text = (f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {t:6.3f}/{bound}{self.total:.3f} s "
                f"{rate:8.0f} steps/s  left {bound if math.isfinite(left) else ''}{format_duration(left)} ")
        self.stream.write(f"\r{text}" if self.terminal else f"{text.rstrip()}\n")
        self.stream.flush()

    def close(self, note=""):
        """Finish the line (off a terminal: a line with the note, if any)."""
        if self.enabled and (self.terminal or note):
            self.stream.write((f"  {note}\n" if note else "\n") if self.terminal else f"{self.label.strip()}: {note}\n")
            self.stream.flush()


def format_duration(seconds) -> str:
    """'1h02m', '3m05s', '42s' or '--' for NaN."""
    if seconds is None or not math.isfinite(seconds):
        return "--"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults, except None and False (their help text says what happens)."""

    def _get_help_string(self, action):
        if action.default in (None, False):
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    """The ``warp-dem`` argument parser."""
    from . import __version__

    parser = argparse.ArgumentParser(prog="warp-dem", description="DEM of wet cohesive granular materials on Warp.")
    parser.add_argument("--version", action="version", version=f"warp-dem {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser("drawdown", help="run the drawdown test (REFERENCE.md section 3)",
                       description="Run the drawdown test: fill and settle the upper box (cached), open the gate, "
                                   "run until at rest, and write metrics.csv, summary.json, figures and USD.",
                       formatter_class=_HelpFormatter)
    p.add_argument("--model", choices=MODELS, default="elb", help="contact law: Hertz-Mindlin, SJKR or Easo bridge")
    p.add_argument("--ced", type=nonneg_float("--ced"), default=None,
                   help=f"SJKR cohesion energy density [J/m^3] (default {DRAWDOWN_DEFAULTS['ced']:g}; --model sjkr "
                        "only)")
    p.add_argument("--sjkr-area", choices=("intersection", "paper"), default=None,
                   help="SJKR contact-area rule (default intersection: the exact circle of the two spheres; paper: "
                        "a = sqrt(R* delta), the rule that reproduces the study's SJKR row, docs/validation.md; "
                        "--model sjkr only)")
    p.add_argument("--surface-tension", type=nonneg_float("--surface-tension"), default=None,
                   help=f"ELB surface tension [N/m] (default {DRAWDOWN_DEFAULTS['surface_tension']:g}; --model elb "
                        "only)")
    p.add_argument("--rolling-friction", type=nonneg_float("--rolling-friction"), default=0.2,
                   help="rolling friction mu_r (EPSD2; 0 disables rolling resistance)")
    p.add_argument("--liquid-fraction", type=fraction_float("--liquid-fraction"), default=0.05,
                   help="ELB liquid volume per solid volume [-], in (0, 1]")
    p.add_argument("--contact-angle", type=nonneg_float("--contact-angle"), default=40.0,
                   help="ELB contact angle [deg]")
    p.add_argument("--preset", choices=PRESETS, default="paper",
                   help="paper: 27,000 particles as in the study (110 mm slot); quick: the same box with a 120 mm "
                        "slot and physics coarse-grained x2.5 (1,728 particles, cohesion scaled to keep the bulk "
                        "cohesive stress), about 5 min on one CPU core")
    p.add_argument("--coarse-graining", type=positive_float("--coarse-graining"), default=None,
                   help="override the preset's coarse-graining factor (>= 1)")
    p.add_argument("--cohesion-scaling", choices=("stress", "bond"), default="stress",
                   help="coarse-grained cohesion: keep the bulk cohesive stress or the granular Bond number")
    p.add_argument("--particles", type=int, default=None, help="particle count before coarse graining "
                   "(default 27,000)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu, cuda:0 (default: CUDA when available)")
    p.add_argument("--precision", choices=("float32", "float64"), default="float32",
                   help="floating-point precision of every kernel")
    p.add_argument("--dt", type=positive_float("--dt"), default=None,
                   help="time step [s] (default 1e-5 x coarse-graining factor)")
    p.add_argument("--end-time", type=positive_float("--end-time"), default=None,
                   help="longest run after gate opening [s] (stops earlier once at rest; default 3.0, quick 2.5)")
    p.add_argument("--seed", type=nonneg_int("--seed"), default=0, help="seed of the size draw and the insertion")
    p.add_argument("--settle-law", choices=("run", "hertz"), default="run",
                   help="settle with the run law, or cohesionless (one packing for a whole cohesion sweep)")
    p.add_argument("--cache-dir", default=None, help="settled-packing cache (default $WARP_DEM_CACHE or "
                   "~/.cache/warp_dem/packings)")
    p.add_argument("--no-cache", action="store_true", help="always settle; do not store the packing")
    p.add_argument("--out", default="results/drawdown", help="output directory")
    p.add_argument("--vtk", action="store_true", help="also write a VTK series (needs meshio) to OUT/vtk")
    p.add_argument("--frame-interval", type=positive_float("--frame-interval"), default=0.02,
                   help="simulated time between USD/VTK frames [s]")
    p.add_argument("--checkpoint-interval", type=nonneg_float("--checkpoint-interval"), default=0.25,
                   help="simulated time between checkpoints OUT/checkpoint.npz [s] (0: only at the end)")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="continue the run whose checkpoint is in DIR (its options are reused; --end-time may "
                        "extend it beyond the time simulated); results are rewritten in DIR, frames go to "
                        "drawdown_resume.usd (a later resume: drawdown_resume_2.usd, ...)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of an earlier run in --out (without it such an --out is refused: "
                        "its checkpoint, figures or frames would pass for this run's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_drawdown)
    from .sweep_command import add_sweep_command  # warp-dem sweep (batched drawdown worlds)

    add_sweep_command(sub)
    return parser


def make_law(args):
    """The :class:`warp_dem.ContactLaw` selected by the arguments (study particle scale)."""
    from .laws import SJKR, ContactLaw, EasoBridge

    _fill_drawdown_defaults(args)
    rolling = args.rolling_friction > 0
    if args.model == "sjkr":
        return ContactLaw(rolling=rolling, cohesion=SJKR(energy_density=args.ced,
                                                         area=getattr(args, "sjkr_area", None) or "intersection"))
    if args.model == "elb":
        return ContactLaw(rolling=rolling, cohesion=EasoBridge(surface_tension=args.surface_tension,
                                                               contact_angle=math.radians(args.contact_angle),
                                                               liquid_fraction=args.liquid_fraction))
    return ContactLaw(rolling=rolling, cohesion=None)


#: DrawdownConfig fields a checkpoint records, so that a resumed run keeps the walls it was built with
#: even where the scene's defaults changed since.
GEOMETRY_FIELDS = ("upper_width", "upper_depth", "upper_height", "fill_height", "slot_width", "gate_gap",
                   "gate_overlap", "gate_speed", "lower_width", "lower_depth", "lower_drop")


def _resumed_geometry(config, meta):
    """``config`` with the geometry recorded in checkpoint ``meta``.

    Checkpoints written before the geometry was recorded date from the 120 mm default slot
    (REFERENCE.md section 3, before the 110 mm calibration); they resume in that slot.
    """
    geometry = meta.get("geometry")
    if geometry is None:
        _log("note: the checkpoint records no geometry (written before the 110 mm default slot): resuming "
             "with its 120 mm slot")
        geometry = {"slot_width": 0.12}
    return dataclasses.replace(config, **geometry)


def make_config(args):
    """The :class:`warp_dem.scenes.DrawdownConfig` selected by the arguments."""
    from .scenes import DrawdownConfig

    kw = dict(seed=args.seed, rolling_friction=args.rolling_friction, liquid_fraction=args.liquid_fraction,
              contact_angle_deg=args.contact_angle, settle_law=args.settle_law, cache_dir=args.cache_dir,
              use_cache=not args.no_cache, cohesion_scaling=args.cohesion_scaling, dt=args.dt)
    kw.update(SCENE_PRESETS[args.preset])
    if args.coarse_graining is not None:
        kw["coarse_graining"] = args.coarse_graining
    if args.end_time is not None:
        kw["end_time"] = args.end_time
    if args.particles is not None:
        kw["particle_count"] = args.particles
    return DrawdownConfig(**kw)


def estimate_cpu_seconds(config, cached=False) -> tuple[float, float]:
    """Rough single-thread CPU wall time (settling, run) [s] from the cost model constants."""
    n = config.effective_particle_count
    per_step = CPU_STEP_OVERHEAD + CPU_PARTICLE_STEP * n
    settle_steps = 0 if cached else min(config.settle_max_time, 0.4) / config.time_step
    run_steps = (config.relax_time + min(config.end_time, CPU_ESTIMATE_FLOW_TIME)) / config.time_step
    return settle_steps * per_step, run_steps * per_step


def _log(msg):
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def _saved_args(args) -> dict:
    return {k: v for k, v in vars(args).items() if k not in ("func", "command_line")}


def _setup_device(device):
    import warp as wp

    quiet_warp()
    wp.init()
    if device is None:
        device = "cuda:0" if wp.is_cuda_available() else "cpu"
    from .builder import warp_device

    return warp_device(device, "--device")


def _resume_suffix(out) -> str:
    """``"_resume"``, or ``"_resume_2"``, ``"_resume_3"``, ... for later resumes: no resume writes over the frames
    of an earlier one."""
    k = 1
    while True:
        suffix = "_resume" if k == 1 else f"_resume_{k}"
        if not (out / f"drawdown{suffix}.usd").exists() and not (out / f"vtk{suffix}").exists():
            return suffix
        k += 1


#: Files and folders a drawdown writes in --out (the figures, exports, checkpoint and results).
DRAWDOWN_OUTPUTS = ("checkpoint.npz", "metrics.csv", "metrics_columns.csv", "summary.json", "losses.png",
                    "density_contacts.png", "contact_distribution.png", "bridges.png", "side_views.png",
                    "drawdown*.usd", "vtk", "vtk_resume*")


def earlier_outputs(out) -> list:
    """The paths in ``out`` that an earlier drawdown run wrote (:data:`DRAWDOWN_OUTPUTS`), sorted."""
    out = pathlib.Path(out)
    if not out.is_dir():
        return []
    return sorted({p for pattern in DRAWDOWN_OUTPUTS for p in out.glob(pattern)})


def _remove_earlier_output(path):
    """Remove one of an earlier run's outputs; of a VTK folder only the series files (io.vtk.series_files), so
    that a file of the user's there is kept (and said so)."""
    if not path.is_dir():
        path.unlink()
        return
    from .io.vtk import series_files

    for f in series_files(path):
        (path / f).unlink()
    kept = sorted(f.name for f in path.iterdir())
    if kept:
        _log(f"note: --overwrite kept {len(kept)} file(s) in {path} that no run writes: {', '.join(kept[:4])}"
             f"{', ...' if len(kept) > 4 else ''}")
    else:
        path.unlink() if path.is_symlink() else path.rmdir()


def run_drawdown(args) -> int:
    """Run the drawdown test as configured by ``args`` (see :func:`build_parser`). Returns the exit code."""
    t_start = time.perf_counter()
    _fill_drawdown_defaults(args)
    resume = args.resume is not None
    if resume:
        folder = pathlib.Path(args.resume)
        if folder.is_file() and folder.name == CHECKPOINT_NAME:
            folder = folder.parent  # the checkpoint itself given: its run's folder
        ckpt = folder / CHECKPOINT_NAME
        if not ckpt.is_file():
            _log(f"warp-dem drawdown: error: --resume {args.resume}: no {CHECKPOINT_NAME} there (give the run's "
                 f"--out folder; a run writes it every --checkpoint-interval s and at its end)")
            return 2
        args.resume = str(folder)
        try:
            dev = _setup_device(args.device)
            from .simulator import Simulator

            sim = Simulator.load(ckpt, device=dev)
        except ValueError as exc:
            _log(f"warp-dem drawdown: error: --resume {args.resume}: {exc}")
            return 2
        meta = sim.checkpoint_meta
        missing = [key for key in ("args", "drawdown", "cli") if not isinstance(meta.get(key), dict)]
        if missing:
            _log(f"warp-dem drawdown: error: --resume {args.resume}: {CHECKPOINT_NAME} is not a warp-dem drawdown "
                 f"checkpoint (its meta has no {', '.join(missing)}: written by Simulator.save or another script); "
                 "load it with warp_dem.Simulator.load")
            return 2
        t_open = (meta.get("drawdown") or {}).get("gate_open_time")
        done = sim.time - t_open if t_open is not None else 0.0
        saved = dict(meta["args"])
        for key in ("quiet",):
            saved[key] = getattr(args, key)
        if args.end_time is not None:
            saved["end_time"] = args.end_time
        saved.update(out=str(args.resume), resume=None, device=str(dev))
        args = argparse.Namespace(**saved, func=run_drawdown, command_line=getattr(args, "command_line", sys.argv))
    try:
        config = make_config(args)
        if resume:
            config = _resumed_geometry(config, meta)
        law = make_law(args)
        if not resume:
            dev = _setup_device(args.device)
    except ValueError as exc:
        _log(f"warp-dem drawdown: error: {_with_option(exc)}")
        return 2
    if resume and config.end_time <= done + 1e-9:
        _log(f"warp-dem drawdown: error: --resume {args.out}: the run has already simulated {done:.4g} s after "
             f"gate opening, its --end-time {config.end_time:g} s; give a later --end-time to extend it")
        return 2
    out = pathlib.Path(args.out)
    if not resume:
        stale = earlier_outputs(out)
        if stale and not args.overwrite:
            _log(f"warp-dem drawdown: error: --out {out} holds the outputs of an earlier run "
                 f"({', '.join(p.name for p in stale[:6])}{', ...' if len(stale) > 6 else ''}): continue it with "
                 f"--resume {out}, choose another --out, or pass --overwrite to replace them")
            return 2
        for path in stale:  # --overwrite: none of the earlier run's files may pass for this run's
            _remove_earlier_output(path)
    for option, folder in (("--out", out), ("--cache-dir", config.cache_dir)):
        try:
            if folder is not None:
                pathlib.Path(folder).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            _log(f"warp-dem drawdown: error: cannot create {option} {folder}: {exc}")
            return 2

    from . import metrics
    from .checkpoint import PeriodicCheckpoint
    from .io import results
    from .scenes import Drawdown, build_drawdown

    n = config.effective_particle_count
    _log(f"drawdown: {args.model} law, {n} particles (coarse graining {config.coarse_graining:g}), "
         f"dt {config.time_step:.3g} s, device {dev}, {args.precision}" + (f"; resuming from {ckpt}" if resume else ""))
    if n < FEW_PARTICLES and not resume:
        _log(f"warning: only {n} particles after coarse graining: the surface and heap metrics (SA, AoR, DI, "
             f"n_peak) mean little below {FEW_PARTICLES}; raise --particles or lower --coarse-graining")
    if dev.is_cpu and not resume:
        s, r = estimate_cpu_seconds(config)
        _log(f"running on the CPU (no CUDA device): estimated {format_duration(s)} settling (skipped when the "
             f"packing is cached) + up to {format_duration(r)} run, plus compiling the kernels on a first run")

    quiet = args.quiet
    if resume:
        dd = Drawdown.restore(config, sim, meta["drawdown"])
        cli_state = meta["cli"]
    else:
        # At most the settling's time limit (it ends once the packing rests) and the relaxation; a cached packing
        # only relaxes (the bar's stage, from build_drawdown).
        settle_bar = ProgressBar("settle", config.settle_max_time + config.relax_time, enabled=not quiet,
                                 at_most=True)
        try:
            dd = build_drawdown(config, law, device=dev, precision=args.precision, progress=settle_bar)
        except ValueError as exc:
            settle_bar.close()
            hint = " (on the command line: a smaller --dt)" if "time_step_check" in str(exc) else ""
            _log(f"warp-dem drawdown: error: {_with_option(exc)}{hint}")
            return 2
        except (SimulationUnstable, CapacityError) as exc:  # nothing is run yet: no results to keep
            settle_bar.close()
            _log(f"warp-dem drawdown: the packing's settling failed, before the gate opened: {exc}")
            return 1
        settle_bar.close("packing loaded from cache" if dd.from_cache else
                         f"settled in {dd.settle_info.get('time', 0):.3f} s")
        sim = dd.sim
        cli_state = {}
    dt = sim.dt
    rec_every = cli_state.get("rec_every", max(1, round(0.01 / dt)))
    if not resume:
        pad = (-(sim.step_count + 1)) % rec_every  # a sample falls exactly on the gate-opening step
        if pad:
            dd.step(pad)
    width, depth = config.upper_width, config.upper_depth
    bins = cli_state.get("bins", results.profile_bins(width, 2.0 * float(dd.model.radius_host.mean())))
    capacity = int(math.ceil(config.end_time / (rec_every * dt))) + 8
    recorder = metrics.Recorder(sim, every=rec_every, capacity=capacity, regions=dict(upper=dd.upper, lower=dd.lower),
                                profile=dict(x_min=-width / 2, x_max=width / 2, bins=bins, region=dd.surface))
    sim.register_state("recorder", recorder)  # restores the recorded rows on resume
    if not resume:  # the frames then fall on gate opening + whole frame intervals (integral USD time codes)
        dd.step(1)
        dd.open_gate()
    frame_every = max(sim.check_interval, round(args.frame_interval / dt / sim.check_interval) * sim.check_interval)
    if not math.isclose(frame_every * dt, args.frame_interval, rel_tol=1e-6):
        _log(f"note: frames every {frame_every * dt:g} s, the nearest whole number of {sim.check_interval}-step "
             f"intervals to --frame-interval {args.frame_interval:g} s")
    suffix = _resume_suffix(out) if resume else ""
    open_step = round(dd.gate_open_time / dt)  # a resumed run's frames continue the first run's grid
    writers = []
    try:
        from .io.usd import UsdWriter

        writers.append(UsdWriter(out / f"drawdown{suffix}.usd", sim, every=frame_every, regions=[dd.upper, dd.lower],
                                 primvars=("speed", "contact_number", "region"), grid_origin=open_step))
    except ImportError as exc:
        _log(f"warning: USD export skipped ({exc})")
    if args.vtk:
        try:
            from .io.vtk import VtkWriter

            writers.append(VtkWriter(out / f"vtk{suffix}", sim, every=frame_every, regions=[dd.upper, dd.lower],
                                     grid_origin=open_step))
        except ImportError as exc:
            _log(f"warning: VTK export skipped ({exc}); install meshio (pip install 'warp_dem[vtk]')")
    t_open = dd.gate_open_time
    for w in writers:  # frames carry simulator time; metrics.csv counts from gate opening
        if hasattr(w, "metadata"):
            w.metadata["warp_dem:gate_open_time"] = t_open

    slot_edges = (-config.slot_width / 2, config.slot_width / 2)
    radii = dd.model.radius_host
    snap_geometry = dict(upper=dd.upper, lower=dd.lower, slot_edges=slot_edges, profile_x_range=(-width / 2, width / 2),
                         bins=bins, lower_floor_z=-config.lower_drop, device=dev, surface=dd.surface)
    # A resume to a later end time takes the snapshot times the first run's end time left out (one equal to it is
    # taken at once: on_interval runs as the run starts), none that the first run took.
    taken = [t for _, t in cli_state.get("snapshots", [])]
    late = {t for t in SNAPSHOT_TIMES if dd.time - 0.5 * dt < t < config.end_time
            and not any(abs(t - s) < 0.5 * dt for s in taken)}
    pending = sorted(set(cli_state.get("pending", [])) | late)
    snapshots = []
    wall_before = float(cli_state.get("wall_time_s", 0.0))  # the earlier runs', at the checkpoint resumed from

    def add_snapshot(label, t, pos, vel):
        snap = dict(label=label, time=t, positions=pos, velocities=vel, radii=radii)
        snap.update(results.snapshot_angles(pos, radii, vel, **snap_geometry))
        snapshots.append(snap)

    for k, (label, t) in enumerate(cli_state.get("snapshots", [])):
        extra = sim.checkpoint_extra
        add_snapshot(label, t, extra[f"snapshot{k}_positions"], extra[f"snapshot{k}_velocities"])

    def on_interval(d):
        while pending and d.time >= pending[0] - 0.5 * dt:
            pending.pop(0)
            add_snapshot(f"t = {d.time:.2f} s", d.time, sim.positions(), sim.velocities())

    def ckpt_meta(_sim=None):
        return {"args": _saved_args(args), "drawdown": dd.state(),
                "geometry": {k: getattr(config, k) for k in GEOMETRY_FIELDS},
                "cli": {"rec_every": rec_every, "bins": bins, "pending": pending,
                        "snapshots": [(s["label"], s["time"]) for s in snapshots],
                        "wall_time_s": wall_before + time.perf_counter() - t_start}}

    def ckpt_extra(_sim=None):
        extra = {}
        for k, snap in enumerate(snapshots):
            extra[f"snapshot{k}_positions"] = snap["positions"]
            extra[f"snapshot{k}_velocities"] = snap["velocities"]
        return extra

    ckpt_path = out / CHECKPOINT_NAME
    if args.checkpoint_interval > 0:
        every = max(1, round(args.checkpoint_interval / dt))
        # The USD file is saved with each checkpoint: a killed run keeps its frames up to where --resume starts.
        flushes = [w.flush for w in writers if hasattr(w, "flush")]
        sim.monitors.append(PeriodicCheckpoint(ckpt_path, every, meta=ckpt_meta, extra=ckpt_extra, after_save=flushes))

    run_bar = ProgressBar("run   ", config.end_time, enabled=not quiet)
    interrupted = aborted = False
    error = None
    try:
        # Ctrl-C ends the run at the end of an interval, whose state the checkpoint resumes exactly.
        with DeferredInterrupt(log=lambda msg: _log(f"\n{msg}")) as stop:
            info = dd.run(interval=rec_every, on_interval=on_interval, stop_requested=stop,
                          progress=lambda s: run_bar(s, sim_time=s.time - t_open))
        interrupted = info.reason == "interrupted"
    except KeyboardInterrupt:  # a second Ctrl-C: the state is between a step's launches, not saved
        aborted = True
        info = None
    except Exception as exc:  # keep what was recorded, then report
        error = exc
        info = None
    run_bar.close("" if info is None else f"{info.reason} at {info.time:.3f} s")
    for w in writers:
        try:
            w.close(final_frame=error is None and not aborted)  # the end state, when it is a whole step
        except Exception as exc:  # pragma: no cover - export failures must not lose the metrics
            _log(f"warning: closing {type(w).__name__} failed: {exc}")
    if error is None and not aborted:
        sim.save(ckpt_path, meta=ckpt_meta(), extra=ckpt_extra())  # continue later with --resume/--end-time

    raw = recorder.arrays()
    series = results.derive_series(raw, depth=depth, slot_edges=slot_edges, t_open=t_open)
    results.write_csv(out / "metrics.csv", series)
    if error is not None or interrupted or aborted:
        kept = "the last periodic checkpoint is kept" if ckpt_path.exists() else "no checkpoint saved"
        why = ("interrupted (checkpoint saved: continue with --resume)" if interrupted else
               f"aborted ({kept})" if aborted else f"failed: {error}")
        _log(f"warp-dem drawdown: run {why}; metrics.csv holds the series up to t = {series['time'][-1]:.3f} s")
        return 1 if error is not None else 128 + int(stop.signal or signal.SIGINT)  # 130 Ctrl-C, 143 SIGTERM

    def finish():
        add_snapshot(f"final, t = {dd.time:.2f} s", dd.time, sim.positions(), sim.velocities())
        from .scenes.batch import POROSITY_HALF_EXTENT, SUMMARY_MAX_K, drawdown_summary, side_view_geometry

        summary = drawdown_summary(sim, config, upper=dd.upper, lower=dd.lower, series=series,
                                   positions=sim.positions(), velocities=sim.velocities())
        d_max = 2.0 * float(radii.max())
        zf = -config.lower_drop
        hx, hy = POROSITY_HALF_EXTENT
        summary.update({
            "porosity_region": {"lower": (-hx, -hy, zf), "upper": (hx, hy, zf + d_max)},
            "particle_count": dd.model.particle_count,
            "steps": sim.step_count - round(t_open / dt),
            "simulated_time_s": round(info.time, results.TIME_DECIMALS),
            "stop_reason": info.reason,
            **results.run_energies(info, series),
            "wall_time_s": None,  # filled below
            "run_wall_time_s": info.wall_time,
            "build_wall_time_s": dd.build_wall_time,
            "resumed": resume,
            "packing_from_cache": dd.from_cache,
            "packing_path": str(dd.packing_path) if dd.packing_path else None,
            "settle": dd.settle_info,
            "device": str(dev),
            "precision": args.precision,
            "preset": args.preset,
            "model": args.model,
            "law": law_to_dict(dd.law),
            "config": config.to_dict(),
            "command": getattr(args, "command_line", sys.argv),
            "arguments": _given_arguments(args),  # study-scale strengths, contact angle in degrees
        })
        dist = {name: metrics.contact_number_distribution(sim, reg, max_k=SUMMARY_MAX_K)
                for name, reg in (("system", None), ("upper", dd.upper), ("lower", dd.lower))}
        peaks = {"system": summary["n_peak"], "upper": summary["n_peak_upper"], "lower": summary["n_peak_lower"]}
        from .io import plots

        title = f"{args.model.upper()} ({_strength_text(args)}, mu_r {args.rolling_friction:g}), {args.preset} preset"
        plots.plot_losses(out / "losses.png", series, title=title)
        plots.plot_density_contacts(out / "density_contacts.png", series, title=title)
        plots.plot_contact_distribution(out / "contact_distribution.png", dist, peaks)
        if dd.law.has_bridges:
            plots.plot_bridges(out / "bridges.png", series, title=title)
        plots.plot_side_views(out / "side_views.png", snapshots, side_view_geometry(config, dd.upper_height),
                              title=title)
        summary["wall_time_s"] = time.perf_counter() - t_start
        # This run's wall time plus its earlier runs' up to the checkpoint it resumed from.
        summary["wall_time_total_s"] = wall_before + summary["wall_time_s"]
        results.write_summary(out / "summary.json", summary)
        _log(f"mass loss {summary['mass_loss'] * 100:.1f}%, SA {_fmt(summary['shear_angle_deg'])} deg, "
             f"AoR {_fmt(summary['angle_of_repose_deg'])} deg, {_flow_text(summary)}, "
             f"n_peak {_fmt(summary['n_peak'], 2)}, porosity {_fmt(summary['porosity_lower'], 3)}; "
             f"{summary['wall_time_s']:.0f} s wall; results in {out}")

    try:
        finish()
    except Exception as exc:  # the series and the checkpoint are on disk already
        _log(f"warp-dem drawdown: error while computing the final metrics and figures: {exc!r}; metrics.csv and "
             f"{CHECKPOINT_NAME} are in {out}: redo this step with --resume {out}")
        return 1
    return 0


def _given_arguments(args) -> dict:
    """The command's arguments without those its model does not use (filled defaults), the SJKR area rule
    resolved (None given: the law's "intersection")."""
    out = {k: v for k, v in _saved_args(args).items() if args.model in MODEL_OPTIONS.get(k, (args.model,))}
    if args.model == "sjkr":
        out["sjkr_area"] = out.get("sjkr_area") or "intersection"
    return out


def law_to_dict(law):
    """JSON-ready description of a contact law (see :func:`warp_dem.scenes.law_to_dict`)."""
    from .scenes import law_to_dict as _law_to_dict

    return _law_to_dict(law)


def _flow_text(summary) -> str:
    """The flow time for the run's last line, saying why where it has no value: nothing flowed (``flow_time``
    returns 0) or the mass still changed in the record's last window (NaN)."""
    flow = summary["flow_time_s"]
    if flow is None or not math.isfinite(flow):
        return "flow time nan (the upper box's mass had not come to rest within the record: a later --end-time)"
    if flow == 0:
        return "flow time -- (the upper box's mass never changed by 0.1% of it: nothing flowed)"
    return f"flow time {flow:.2f} s"


def _fmt(v, digits=1):
    return "nan" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _strength_text(args):
    if args.model == "elb":
        return f"ST {args.surface_tension:g} N/m"
    if args.model == "sjkr":
        return f"CED {args.ced:g} J/m^3"
    return "no cohesion"


#: Below this many particles (after coarse graining) the drawdown run warns that its metrics mean little.
FEW_PARTICLES = 100
#: ``warp-dem drawdown``'s cohesion strengths when not given (the study's best ELB and SJKR values).
DRAWDOWN_DEFAULTS = {"ced": 18e5, "surface_tension": 1.8}
#: The options (argparse destinations) ``--resume`` may take: the checkpoint supplies all others.
RESUME_OPTIONS = ("resume", "end_time", "device", "quiet")
#: Drawdown options (argparse destinations) and the contact models that use them: given for another model
#: they are refused, and a run's summary leaves them out.
MODEL_OPTIONS = {"ced": ("sjkr",), "sjkr_area": ("sjkr",), "surface_tension": ("elb",), "liquid_fraction": ("elb",),
                 "contact_angle": ("elb",), "cohesion_scaling": ("sjkr", "elb")}


def _option(dest) -> str:
    return "--" + dest.replace("_", "-")


def _subparser(parser, name):
    """The parser of subcommand ``name``."""
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]


def _given_drawdown_options(argv) -> set:
    """The destinations of the ``drawdown`` options given in ``argv``, as argparse reads them (abbreviations
    included): the command parsed again with every default suppressed."""
    parser = build_parser()
    sub = _subparser(parser, "drawdown")
    for action in sub._actions:
        action.default = argparse.SUPPRESS
    sub._defaults.clear()
    return set(vars(parser.parse_args(argv))) - {"command"}


# The library's parameter names in range errors, and the drawdown options that set them.
PARAMETER_OPTIONS = {"energy_density": "--ced", "surface_tension": "--surface-tension",
                     "liquid_fraction": "--liquid-fraction", "contact_angle": "--contact-angle",
                     "rolling_friction": "--rolling-friction", "dt": "--dt", "time_step": "--dt",
                     "particle_count": "--particles", "end_time": "--end-time", "coarse_graining": "--coarse-graining",
                     "seed": "--seed"}


def _with_option(exc) -> str:
    """A library range error ("name=value is out of range; ...") led by the option that set ``name``."""
    text = str(exc)
    match = re.match(r"(\w+)=", text)
    option = PARAMETER_OPTIONS.get(match.group(1)) if match else None
    return f"{option}: {text}" if option else text


def _check_drawdown_options(args, argv) -> str | None:
    """The error of options that would be ignored (a cohesion strength the model does not use; options
    besides those of :data:`RESUME_OPTIONS` with ``--resume``), else None."""
    if args.resume is not None:
        extra = sorted(_given_drawdown_options(sys.argv[1:] if argv is None else argv) - set(RESUME_OPTIONS))
        if extra:
            return (f"--resume reuses the checkpoint's options; only "
                    f"{', '.join(_option(d) for d in RESUME_OPTIONS[1:])} may go with it (got "
                    f"{', '.join(_option(d) for d in extra)})")
    else:
        given = _given_drawdown_options(sys.argv[1:] if argv is None else argv)  # as given (some have defaults)
        unused = {}
        for dest in sorted(given & set(MODEL_OPTIONS)):
            if args.model not in MODEL_OPTIONS[dest]:
                unused.setdefault(MODEL_OPTIONS[dest], []).append(_option(dest))
        for models, options in unused.items():
            verb = "applies" if len(options) == 1 else "apply"
            return f"{', '.join(options)} {verb} to --model {' or '.join(models)} only (got --model {args.model})"
    return None


def _fill_drawdown_defaults(args):
    """Set the cohesion strengths not given to :data:`DRAWDOWN_DEFAULTS` (run_drawdown and make_law call it, so
    arguments straight from the parser work too)."""
    for name, value in DRAWDOWN_DEFAULTS.items():
        if getattr(args, name, None) is None:
            setattr(args, name, value)


def _attach_negative_values(argv) -> list:
    """``--option -1,1`` as ``--option=-1,1``: argparse takes a value that starts with "-" and is not a plain
    number (a list, a range) for an option and fails with "expected one argument", before the range check
    could name the bad value."""
    out = []
    for token in argv:
        if out and re.match(r"-\.?\d", token) and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def _show_warning(message, category, filename, lineno, file=None, line=None):
    _log(f"warning: {_with_option(message)}")


def main(argv=None) -> int:
    """Entry point of the ``warp-dem`` console script."""
    parser = build_parser()
    argv = _attach_negative_values(sys.argv[1:] if argv is None else list(argv))
    args, unknown = parser.parse_known_args(argv)
    args.command_line = ["warp-dem", *argv]  # as parsed, also when called from Python (sys.argv is the caller's)
    if unknown:  # argparse would name the top-level command and show its usage: name the subcommand's
        (_subparser(parser, args.command) if args.command else parser).error(
            f"unrecognized arguments: {' '.join(unknown)}")
    if args.command == "drawdown":
        error = _check_drawdown_options(args, argv)
        if error:
            _log(f"warp-dem drawdown: error: {error}")
            return 2
    # Range errors in the subcommand's name and usage (as argparse's own errors for it).
    command = _subparser(parser, args.command) if args.command else parser
    if getattr(args, "particles", None) is not None and args.particles < 1:
        command.error(f"--particles must be >= 1, got {args.particles}")
    if getattr(args, "coarse_graining", None) is not None and args.coarse_graining < 1:
        command.error(f"--coarse-graining must be >= 1, got {args.coarse_graining}")
    if getattr(args, "contact_angle", 0.0) > 90.0:
        command.error(f"--contact-angle must be in [0, 90] deg, got {args.contact_angle}")
    try:
        with warnings.catch_warnings():  # the library's warnings as one line each, without its source lines
            warnings.showwarning = _show_warning
            return args.func(args)
    except KeyboardInterrupt:  # Ctrl-C while building or settling (the run itself stops at a safe point)
        _log(f"\nwarp-dem {args.command}: interrupted")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
