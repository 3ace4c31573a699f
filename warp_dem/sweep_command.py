"""``warp-dem sweep``: a drawdown calibration sweep, each batch of cases run as worlds of one model.

Example (the study's ELB sweep, 27 cases)::

    warp-dem sweep --model elb --surface-tension 0:2:0.25 --rolling-friction 0.1,0.2,0.3 --out results/sweep

Writes in ``--out``: ``summary.csv`` (one row per case: the case fields, then the final metrics
of :func:`warp_dem.scenes.batch.drawdown_summary`, run facts and timing), per-case JSON records and
time series (see :class:`warp_dem.sweep.ResultStore`), and ``sweep_summary.png``: the shear angle,
the angle of repose and the mass loss against cohesion (CED or ST), one line per rolling friction (and
per preset or ``--set`` value where the cases differ in those; seeds are averaged). Finished cases are
skipped, so rerunning the same command resumes a sweep.

Execution: with ``--scheduler`` or ``--workers N`` the batches go to a Dask cluster
(:func:`warp_dem.distributed.run_sweep`); without them, on a machine with at most one GPU, the
batches run in this process (each batch is one model of ``--batch-size`` worlds, default 64).
This module imports neither Warp nor Dask at import time.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

from .cli_args import positive_float, positive_int, quiet_warp

BATCH_RUNNER = "warp_dem.scenes.batch:drawdown_runner"
"""The batched drawdown runner (:func:`warp_dem.scenes.batch.drawdown_runner`)."""
FAST_MATH_RUNNER = "warp_dem.scenes.batch:drawdown_runner_fast_math"
"""The same with ``Simulator(fast_math=True)`` (``--fast-math``)."""

FIGURE_NAME = "sweep_summary.png"

#: Cohesion axis per model: (summary column, axis label, scale of the plotted value).
COHESION_AXES = {"sjkr": ("ced", "CED [10^5 J/m^3]", 1e-5), "elb": ("surface_tension", "ST [N/m]", 1.0),
                 "hertz": (None, "cohesion (none)", 1.0)}


def add_sweep_command(subparsers, formatter_class=None) -> argparse.ArgumentParser:
    """Add the ``sweep`` subcommand to ``subparsers`` (from ``ArgumentParser.add_subparsers``); returns its parser."""
    kw = {"formatter_class": formatter_class} if formatter_class is not None else {}
    p = subparsers.add_parser(
        "sweep", help="drawdown calibration sweep: cases batched as worlds of one model",
        description="Run a grid of drawdown cases (cartesian product of the grid options), each batch of cases as "
                    "independent worlds of one model on one device; write summary.csv (one row per case) and "
                    f"{FIGURE_NAME} (SA, AoR and mass loss against cohesion, one line per mu_r and variant). Rerun to "
                    "resume.",
        **kw)
    from .sweep import add_sweep_arguments

    add_sweep_arguments(p)
    p.add_argument("--precision", choices=("float32", "float64"), default="float32",
                   help="floating-point precision of the runs (default: float32)")
    p.add_argument("--end-time", type=positive_float("--end-time"), default=None,
                   help="longest run after gate opening [s] (default: the preset's, paper 3.0, quick 2.5)")
    p.add_argument("--particles", type=positive_int("--particles"), default=None,
                   help="particle count before coarse graining (default: the preset's; as --set particle_count=N)")
    p.add_argument("--settle-law", choices=("run", "hertz"), default=None,
                   help="how each case's packing settles: run (default: under the case's own law, so each cohesion "
                        "strength starts from its own packing) or hertz (without cohesion: one packing per mu_r, "
                        "shared by every cohesion strength, as in the validation study; far fewer to settle)")
    p.add_argument("--fast-math", action="store_true",
                   help="CUDA's approximate division, square root and transcendentals in the step (Simulator "
                        "fast_math=True): a 64-case batch in 25%% less time on an H100, results within the runs' "
                        "chaotic spread but not bitwise the default's; the CPU ignores it. Each row records it")
    p.set_defaults(func=run_sweep_command, runner=BATCH_RUNNER)
    return p


def _figure_device(device):
    """The device of the side views' angle fits: the sweep's (``--device``, else Warp's preferred one), or the
    CPU where this machine lacks it (a --scheduler's workers may have devices this client has not)."""
    import warp as wp

    if device in (None, "", "auto"):
        return str(wp.get_preferred_device())
    try:
        return str(wp.get_device(device))
    except (RuntimeError, ValueError):
        return "cpu"


def _single_device(args) -> bool:
    if args.device not in (None, "auto"):
        return True
    try:
        import warp as wp

        wp.config.quiet = True
        return wp.get_cuda_device_count() <= 1
    except Exception:  # no usable Warp: the runner will report it
        return True


def run_sweep_command(args) -> int:
    """Run ``warp-dem sweep`` (see the module notes); returns the exit status of :func:`warp_dem.sweep.sweep_main`."""
    from .sweep import sweep_main

    quiet_warp()
    args.overrides = list(args.overrides or [])
    if getattr(args, "fast_math", False):
        if args.runner != BATCH_RUNNER:
            print(f"warp-dem sweep: --fast-math applies to the drawdown runner ({BATCH_RUNNER}), not {args.runner}",
                  file=sys.stderr)
            return 2
        args.runner = FAST_MATH_RUNNER
    from .sweep import recorded_runner

    earlier = recorded_runner(args.out)
    if {earlier, args.runner} == {BATCH_RUNNER, FAST_MATH_RUNNER}:
        # A resumed sweep skips finished cases: it would mix the two arithmetics in one summary.
        print(f"warp-dem sweep: {args.out} holds cases run {'with' if earlier == FAST_MATH_RUNNER else 'without'} "
              f"--fast-math; rerun {'with' if earlier == FAST_MATH_RUNNER else 'without'} it, or use another --out",
              file=sys.stderr)
        return 2
    for option, name, value in (("--precision", "precision", None if args.precision == "float32" else args.precision),
                                ("--end-time", "end_time", None if args.end_time is None else repr(args.end_time)),
                                ("--particles", "particle_count", getattr(args, "particles", None)),
                                # "run" is the config's default: no override, so the case ids stay those without it.
                                ("--settle-law", "settle_law",
                                 None if getattr(args, "settle_law", None) in (None, "run") else args.settle_law)):
        if value is None:
            continue
        if any(item.partition("=")[0].strip() == name for item in args.overrides):
            print(f"warp-dem sweep: error: {option} and --set {name} exclude each other; give one", file=sys.stderr)
            return 2
        args.overrides.append(f"{name}={value}")
    if args.scheduler is None and args.workers is None and _single_device(args):
        args.workers = 0  # one device: batched worlds in this process, no cluster needed
    status = sweep_main(args)
    summary = pathlib.Path(args.out) / "summary.csv"
    # Status 2: refused (bad options, or the folder is another sweep's while it runs): its folder is not ours to draw.
    # Status 130: interrupted (Ctrl-C): exit at once; the figures come with the run that finishes the sweep.
    if status not in (2, 130) and not args.dry_run and summary.is_file():
        from .sweep import ResultStore

        store = ResultStore(args.out, lock=False)  # the finished records, read once for the figures
        try:
            path = plot_sweep_summary(pathlib.Path(args.out) / FIGURE_NAME, figure_rows(args.out, store=store))
            if path is not None:
                print(f"warp-dem sweep: figure {path}", file=sys.stderr)
        except Exception as exc:  # the results are written; a figure failure must not hide them
            print(f"warp-dem sweep: warning: {FIGURE_NAME} not written: {exc}", file=sys.stderr)
        if args.runner in (BATCH_RUNNER, FAST_MATH_RUNNER):
            try:
                written = plot_case_side_views(args.out, store=store, device=_figure_device(args.device))
                if written:
                    print(f"warp-dem sweep: {written} side view(s) in {pathlib.Path(args.out) / SIDE_VIEWS_DIR}",
                          file=sys.stderr)
            except Exception as exc:
                print(f"warp-dem sweep: warning: side views not written: {exc}", file=sys.stderr)
    return status


#: Folder of a sweep's per-case side views (``<case_id>.png``: the final grains with the fitted SA and AoR).
SIDE_VIEWS_DIR = "side_views"


def plot_case(out_dir, case_id, path=None, *, store=None, device=None):
    """Side view of one finished drawdown case of a sweep: its final grains (x-z) with the fitted shear-angle
    and angle-of-repose lines, to check the fits behind its summary row.

    Args:
        out_dir: The sweep folder.
        case_id: The case (``summary.csv``'s ``case_id``).
        path: PNG path (default ``out_dir/side_views/<case_id>.png``).
        store: The folder's :class:`~warp_dem.sweep.ResultStore` if open already (read-only is enough).
        device: Warp device of the angle fits (default "cpu"; the sweep passes the device it ran on, which
            then needs no CPU kernels compiled).

    Returns:
        The path written, or None when the case has no final grains on record (not finished, failed, or
        run by another runner or an older version).
    """
    view = _case_side_view(out_dir, case_id, path, store=store, device=device)
    return None if view is None else _draw_side_view(view)


def _case_side_view(out_dir, case_id, path=None, *, store=None, device=None):
    """What :func:`plot_case` draws: (path, [snapshot], geometry, title), or None (no final grains on record)."""
    import numpy as np

    from .scenes.batch import case_scene, final_angles, side_view_geometry
    from .scenes.drawdown import _regions
    from .sweep import Case, ResultStore

    store = ResultStore(out_dir, lock=False) if store is None else store
    rec = store.records.get(case_id)
    if rec is None or rec.get("status") != "ok":
        return None
    series, summary = store.load_series(case_id), rec.get("summary") or {}
    if "final_positions" not in series or "upper_height_m" not in summary:
        return None
    case = Case.from_dict(rec["case"])
    config, _, _ = case_scene(case)
    upper_height = float(summary["upper_height_m"])
    upper, lower = _regions(config, upper_height)
    pos, vel = series["final_positions"].astype(np.float64), series["final_velocities"].astype(np.float64)
    radii = series["radii"].astype(np.float64)
    snap = dict(label=f"t = {_num(summary.get('simulated_time_s')):.2f} s, {summary.get('stop_reason', '')}",
                positions=pos, radii=radii, **final_angles(config, upper, lower, pos, radii, vel, device=device))
    path = pathlib.Path(out_dir) / SIDE_VIEWS_DIR / f"{case_id}.png" if path is None else pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    title = (f"{case.label()}: mass loss {100 * _num(summary.get('mass_loss')):.1f}%, "
             f"SA {_num(summary.get('shear_angle_deg')):.1f}, AoR {_num(summary.get('angle_of_repose_deg')):.1f} deg")
    return path, [snap], side_view_geometry(config, upper_height), title


#: Side views drawn in this many processes at most (the angle fits stay in this one, on the sweep's device);
#: fewer than PARALLEL_SIDE_VIEWS_FROM are drawn here (a process costs about 1.5 s to start).
SIDE_VIEW_PROCESSES = 8
PARALLEL_SIDE_VIEWS_FROM = 8


def _draw_side_view(view):
    from .io import plots

    return plots.plot_side_views(*view[:3], title=view[3])


def plot_case_side_views(out_dir, *, store=None, device=None, processes=None) -> int:
    """:func:`plot_case` for every finished case of a sweep folder without a side view yet; returns how many
    were written (``store``, ``device``: as for :func:`plot_case`). The PNGs are drawn in up to ``processes``
    processes (default: :data:`SIDE_VIEW_PROCESSES`, at most the CPUs; 1: here): at 27,000 grains a figure takes
    about 0.4-0.8 s (this CPU: 0.6-0.8 s), and the study's 66-case sweep spent 26 s of its 430 s outside its
    batches (H100 host, session 23), the 66 side views drawn in turn among them."""
    import os

    from .sweep import ResultStore

    done = pathlib.Path(out_dir) / SIDE_VIEWS_DIR
    store = ResultStore(out_dir, lock=False) if store is None else store
    todo = [c for c in sorted(store.records) if not (done / f"{c}.png").is_file()]
    if processes is None:
        processes = min(SIDE_VIEW_PROCESSES, os.cpu_count() or 1) if len(todo) >= PARALLEL_SIDE_VIEWS_FROM else 1
    views = (_case_side_view(out_dir, case_id, store=store, device=device) for case_id in todo)
    if processes <= 1:
        return sum(_draw_side_view(view) is not None for view in views if view is not None)
    import concurrent.futures
    import multiprocessing
    from concurrent.futures.process import BrokenProcessPool

    # spawn: the workers draw only; a forked copy of this process would carry its CUDA context.
    try:
        with concurrent.futures.ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_draw_side_view, view) for view in views if view is not None]
            return sum(f.result() is not None for f in futures)
    except (OSError, BrokenProcessPool) as exc:  # no processes here: draw the rest here
        print(f"warp-dem sweep: note: side views drawn in this process ({type(exc).__name__}: {exc})", file=sys.stderr)
        drawn = len(todo) - sum(not (done / f"{c}.png").is_file() for c in todo)
        return drawn + plot_case_side_views(out_dir, store=store, device=device, processes=1)


def read_rows(path) -> list[dict]:
    """Rows of a ``summary.csv`` as dicts of strings."""
    import csv

    with open(path, encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def figure_rows(out_dir, *, store=None) -> list[dict]:
    """The finished cases of a sweep folder as rows for :func:`sweep_curves`: the case's fields, its shear angle
    and angle of repose, and ``variant``, what else sets the case apart (preset and ``--set`` values; seeds
    are averaged over).

    Read from the case records (``cases/*.json``), which hold each case's options as given (``store``: the
    folder's :class:`~warp_dem.sweep.ResultStore` if open already).
    """
    from .sweep import ResultStore

    store = ResultStore(out_dir, lock=False) if store is None else store
    rows = []
    for rec in store.records.values():
        case, summary = rec.get("case") or {}, rec.get("summary") or {}
        extra = sorted((case.get("overrides") or {}).items())
        variant = ", ".join([str(case.get("preset", ""))] + [f"{k}={v}" for k, v in extra])
        # A parameter the case left to the runner is drawn at the value the runner used (if it says).
        used = {k: summary.get(f"{k}_used", case.get(k)) for k in ("ced", "surface_tension", "rolling_friction")}
        rows.append({"model": case.get("model"), **used,
                     "status": rec.get("status"), "variant": variant,
                     **{k: summary.get(k) for k, _, _ in FIGURE_METRICS}})
    return rows


def _num(text):
    try:
        v = float(text)
    except (TypeError, ValueError):
        return math.nan
    return v


#: The figure's rows: summary key, axis label, what an empty panel lacks.
FIGURE_METRICS = (("shear_angle_deg", "shear angle SA [deg]", "shear angle"),
                  ("angle_of_repose_deg", "angle of repose AoR [deg]", "angle of repose"),
                  ("mass_loss", "mass loss [-]", "mass loss"))


def sweep_curves(rows) -> dict:
    """Mean SA, AoR and mass loss over seeds per (model, variant, mu_r) and cohesion value.

    Args:
        rows: Dicts with ``status``, ``model``, the cohesion column of :data:`COHESION_AXES`,
            ``rolling_friction``, the summary keys of :data:`FIGURE_METRICS` and optionally ``variant``
            (cases of different variants are never averaged together; see :func:`figure_rows`).

    Returns:
        ``{model: {(variant, mu_r): (cohesion [axis units], SA [deg], AoR [deg], mass loss [-])}}``, each an
        array sorted by cohesion.
    """
    return {model: {key: (x, *means) for key, (x, means, _, _, _) in by_key.items()}
            for model, by_key in seed_statistics(rows).items()}


def seed_statistics(rows) -> dict:
    """Per (model, variant, mu_r) and cohesion value, the seeds' mean, least and greatest of each figure metric.

    Returns:
        ``{model: {(variant, mu_r): (cohesion [axis units], means, lows, highs, seeds)}}``: means, lows and highs
        one array per :data:`FIGURE_METRICS` entry, seeds the number of finished cases per cohesion value.
    """
    import numpy as np

    acc: dict = {}
    for row in rows:
        if row.get("status") != "ok":
            continue
        model = row.get("model", "")
        column, _, scale = COHESION_AXES.get(model, (None, "", 1.0))
        x = _num(row.get(column)) * scale if column else 0.0
        mu_r = _num(row.get("rolling_friction"))
        cell = acc.setdefault(model, {}).setdefault((row.get("variant", ""), mu_r), {}).setdefault(
            x, tuple([] for _ in FIGURE_METRICS))
        for values, (key, _, _) in zip(cell, FIGURE_METRICS):
            values.append(_num(row.get(key)))

    def reduce(fn, values):
        finite = [v for v in values if math.isfinite(v)]
        return fn(finite) if finite else np.nan

    out = {}
    for model, by_mu in acc.items():
        out[model] = {}
        for key, by_x in by_mu.items():
            xs = sorted(by_x)
            stats = [[np.array([reduce(fn, by_x[x][m]) for x in xs]) for m in range(len(FIGURE_METRICS))]
                     for fn in (np.mean, min, max)]
            out[model][key] = (np.array(xs), *stats, np.array([len(by_x[x][0]) for x in xs]))
    return out


def plot_sweep_summary(path, rows):
    """One figure: shear angle, angle of repose and mass loss (rows, :data:`FIGURE_METRICS`) against
    cohesion, one column per model and one line per mu_r (and variant, where the cases of a model differ
    in preset or ``--set`` values).

    Args:
        path: PNG path.
        rows: Rows of :func:`figure_rows` (``summary.csv`` rows, see :func:`read_rows`, lack the variant);
            failed cases are left out.

    Returns:
        The path written, or None when no case succeeded.
    """
    curves = seed_statistics(rows)
    if not curves:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = sorted(curves)
    count = len(FIGURE_METRICS)
    fig, axes = plt.subplots(count, len(models), figsize=(5.2 * len(models), 3.2 * count), squeeze=False,
                             sharex="col")
    for c, model in enumerate(models):
        label = COHESION_AXES.get(model, (None, "cohesion", 1.0))[1]
        several = len({variant for variant, _ in curves[model]}) > 1
        for variant, mu_r in sorted(curves[model], key=lambda k: (k[0], -math.inf if math.isnan(k[1]) else k[1])):
            x, means, lows, highs, seeds = curves[model][(variant, mu_r)]
            name = f"mu_r = {mu_r:g}" if math.isfinite(mu_r) else "mu_r default"
            name += f" ({variant})" if several else ""
            for row, (y, style) in enumerate(zip(means, ("o-", "s--", "^:"))):
                line = axes[row, c].plot(x, y, style, label=name)[0]
                if seeds.max() > 1:  # the seeds' range about their mean
                    axes[row, c].errorbar(x, y, yerr=[y - lows[row], highs[row] - y], fmt="none",
                                          ecolor=line.get_color(), capsize=3, alpha=0.7)
        for row, (_, ylabel, what) in enumerate(FIGURE_METRICS):
            ax = axes[row, c]
            if not any(math.isfinite(v) for curve in curves[model].values() for v in curve[1][row]):
                why = ("\n(e.g. the runs ended before the\nflow had formed the slope it is measured on)"
                       if "angle" in what else "")
                ax.text(0.5, 0.5, f"no finite {what} in any case{why}", ha="center", va="center",
                        transform=ax.transAxes, fontsize=9, color="0.35")
            ax.set_ylabel(ylabel)
            ax.ticklabel_format(axis="y", useOffset=False)  # values close together: no "+8.5e1" offset
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[0, c].set_title(model.upper())
        axes[-1, c].set_xlabel(label)
    most = max(int(stat[4].max()) for by_key in curves.values() for stat in by_key.values())
    seeds = f"; each point the mean of up to {most} seeds, bars their range" if most > 1 else ""
    fig.suptitle(f"drawdown sweep: {sum(r.get('status') == 'ok' for r in rows)} cases{seeds}")
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
