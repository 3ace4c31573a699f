"""Speed versus accuracy: run time against the error in what users report, per numerical setting.

A reference run (float64, time step 2.5% of the Rayleigh time, full stiffness, no coarse graining,
default skin 0.2 x mean radius) and one-factor-at-a-time variants along each axis: time step
(5, 10, 20, 40% of the Rayleigh time), precision (float32), Young's modulus x0.1 and x0.01 (with the
time step the softer material allows, dt ~ 1/sqrt(E)), coarse graining 1.5 and 2.0 (drawdown level
only, same fill), neighbour skin 0.05, 0.1, 0.4 x mean radius, plus float32 at 10% and 20% (what
production runs combine; at the drawdown level also float32 at 20% with fast math, which the CPU
ignores: there it repeats float32 at 20%) and, at the drawdown level, the reference with its initial positions
jittered by 1e-6 R_min (the chaotic noise floor of the flow).

Levels:
    two-body   head-on sphere-sphere and sphere-wall impacts: restitution, contact duration and
               peak force against the exact Hertz values and the reference run.
    drawdown   the drawdown scene (warp_dem.scenes): final mass loss, shear angle, angle of repose,
               flow time, and the L2 error of the deformation-index and mass-loss curves against the
               reference run.

    python benchmarks/speed_accuracy.py --level all --device cpu --preset quick --out results/sa_cpu
    python benchmarks/speed_accuracy.py --level all --device cuda --preset paper --out results/sa_gpu

Run time is the process CPU time on the CPU device (Warp's CPU kernels run single-threaded on
the calling thread, so this is unaffected by other load; relative comparisons only) and the
wall-clock time, with device synchronisation, on CUDA. Each level writes ``results.json``,
``table.md`` and ``pareto.png`` (error against run time, log-log, one marker per axis, the Pareto
front highlighted) under ``OUT/two_body/`` and ``OUT/drawdown/``. Drawdown variants are stored one file each under
``OUT/drawdown/variants/`` as they finish, and a rerun with the same settings reuses them
(``--fresh`` recomputes), so a long GPU study can be split over several invocations (``--only``);
a run with other settings (another card, preset, end time...) into the same ``--out`` is refused
rather than replacing the stored runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import sys
import time

import numpy as np

PRESETS = {
    # CPU-sized: a 0.10 m x 0.04 m box filled 0.04 m high (469 particles of 6-9 mm) over a 0.04 m
    # slot, ELB with ST 0.6 N/m (at 1.8 N/m this narrow slot arches at once): about 30% drains in
    # 0.25 s with intermittent arching. Two-body: the study's material at 1 m/s.
    "quick": dict(
        two_body=dict(radius=3e-3, speed=1.0),
        drawdown=dict(
            config=dict(upper_width=0.10, upper_depth=0.04, fill_height=0.04, slot_width=0.04, gate_overlap=0.01,
                        lower_width=0.14, lower_depth=0.06, lower_drop=0.08, diameter_min=0.006,
                        diameter_max=0.009, particle_count=None, relax_time=0.02, settle_law="hertz"),
            end_time=0.25, law="elb", strength=0.6, sample_period=0.01),
    ),
    # The study's scene (REFERENCE.md section 3): 27,000 particles, ELB ST 1.8 N/m, 2 s of discharge, in the
    # inferred 120 mm slot the GPU figures of docs/speed_accuracy.md were measured in (the scene's default
    # became 110 mm afterwards; the numerics compared here do not depend on it).
    "paper": dict(
        two_body=dict(radius=3e-3, speed=1.0),
        drawdown=dict(config=dict(slot_width=0.12), end_time=2.0, law="elb", strength=None, sample_period=0.01),
    ),
}


def make_law(name, strength=None):
    """Contact law by name: "hertz" (rolling, no cohesion), "elb" (ST [N/m]) or "sjkr" (CED [J/m^3])."""
    import warp_dem as wd

    if name == "hertz":
        if strength is not None:
            raise SystemExit("--strength applies to --law elb (ST [N/m]) or sjkr (CED [J/m^3]), not hertz")
        return wd.ContactLaw(rolling=True)
    if name == "elb":
        return wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8 if strength is None
                                                                   else float(strength)))
    if name == "sjkr":
        return wd.ContactLaw(rolling=True, cohesion=wd.SJKR(energy_density=18e5 if strength is None
                                                            else float(strength)))
    raise ValueError(f"unknown law {name!r}: use hertz, elb or sjkr")


def _log(msg):
    print(msg, flush=True)


def _json_default(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    return str(obj)


def _write_json(path, data, strict=False):
    """Write ``data`` whole or not at all (a killed run leaves the previous file, never half of one).

    ``strict``: NaN and inf become null, so that any JSON reader takes the file (the results users read); the
    stored variants keep NaN, which this script reads back as the float it wrote.
    """
    from warp_dem.io import atomic_write
    from warp_dem.io.results import jsonable

    text = json.dumps(data, default=_json_default)
    if strict:
        data = jsonable(json.loads(text))
    atomic_write(path, json.dumps(data, indent=1, default=_json_default, allow_nan=not strict))


def _read_stored(path):
    """A stored variant's JSON, or None (with a warning) when it cannot be read."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        _log(f"warning: ignoring unreadable {path} ({exc}); that variant is run again")
        return None


def _select(variants, only, skip, level=None):
    """The variants to run of one level; ``level``: its name where --level names only it (then an --only name of
    the other level is refused: it would run the reference alone), None under --level all."""
    from warp_dem import tradeoff as to

    names = {v.name for v in to.build_variants(level="drawdown")} | {v.name for v in variants}  # either level
    for group in (only, skip):
        unknown = [n for n in group if n not in names]
        if unknown:
            raise SystemExit(f"unknown variant(s) {unknown}; known: {sorted(names)}")
    here = {v.name for v in variants}
    elsewhere = [n for n in only if n not in here]
    if level is not None and elsewhere:
        raise SystemExit(f"--only {elsewhere}: not variants of --level {level} (its: {sorted(here)})")
    reference = [v.name for v in variants if v.axis == "reference"]
    if any(name in skip for name in reference):
        raise SystemExit("--skip: the reference cannot be skipped (every row's speed-up and errors are against it)")
    keep = [v for v in variants if (not only or v.name in only or v.axis == "reference") and v.name not in skip]
    return keep


def _stored_variants(d, variants, keys):
    """Rows already stored under ``d/variants`` with matching keys (results of split invocations)."""
    rows = {}
    for v in variants:
        path = d / "variants" / f"{_slug(v.name)}.json"
        stored = _read_stored(path) if path.exists() else None
        if stored is not None and stored.get("key") == keys[v.name]:
            rows[v.name] = stored["row"]
    return rows


def _slug(name):
    return "".join(c if c.isalnum() else "_" for c in name)


def _sim_options(args):
    import inspect

    import warp_dem as wd

    opts = {}
    if args.no_health and "health_interval" in inspect.signature(wd.Simulator.__init__).parameters:
        opts["health_interval"] = 0
    return opts


def code_version() -> str:
    """``git describe`` of the checkout (with ``-dirty`` for local changes), or "unknown"."""
    import subprocess

    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True, timeout=10,
                             cwd=pathlib.Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def compact_table(rows, columns) -> str:
    """Fixed-width text table for the terminal."""
    from warp_dem.tradeoff import _fmt

    cells = [[h for _, h, _ in columns]]
    for r in rows:
        cells.append([spec(r.get(k)) if callable(spec) else _fmt(r.get(k), spec) for k, _, spec in columns])
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    lines = ["  ".join(c[i].rjust(widths[i]) if i else c[i].ljust(widths[i]) for i in range(len(columns)))
             for c in cells]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- two-body


def run_two_body(args, preset, out):
    import warp_dem as wd
    from warp_dem import tradeoff as to

    p = preset["two_body"]
    material = wd.Material(density=2750.0, young_modulus=3e8, poisson_ratio=0.3, restitution=args.restitution,
                           friction=0.5)
    variants = _select(to.build_variants(level="two-body"), args.only, args.skip,
                       None if args.level == "all" else "two-body")
    _log(f"two-body level: {len(variants)} variants, R = {p['radius']} m, v = {p['speed']} m/s, "
         f"e = {args.restitution}, T_R = {to.material_rayleigh_time(material, p['radius']):.4g} s")
    rows = to.run_two_body_level(variants, material, radius=p["radius"], speed=p["speed"], device=args.device,
                                 log=_log)
    d = out / "two_body"
    d.mkdir(parents=True, exist_ok=True)
    meta = dict(level="two-body", preset=args.preset, device=args.device_name, code=code_version(),
                radius=p["radius"], speed=p["speed"],
                material=dataclasses.asdict(material), variants=[dataclasses.asdict(v) for v in variants])
    _write_json(d / "results.json", dict(meta=meta, rows=rows), strict=True)
    table = to.markdown_table(rows, to.TWO_BODY_COLUMNS)
    (d / "table.md").write_text(table + "\n")
    to.plot_pareto(rows, to.TWO_BODY_PANELS, d / "pareto.png",
                   title=f"two-body impacts ({args.device_name}): error against run time")
    _log("\ntwo-body level (errors are relative, max over sphere-sphere and sphere-wall):")
    _log(compact_table(rows, to.TWO_BODY_COLUMNS))
    return rows


# ---------------------------------------------------------------------------------------------- drawdown


def _variant_key(payload):
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=_json_default).encode()).hexdigest()[:16]


def run_drawdown(args, preset, out):
    import warp as wp

    import warp_dem as wd
    from warp_dem import tradeoff as to

    p = preset["drawdown"]
    end_time = args.end_time if args.end_time is not None else p["end_time"]
    law_name = args.law or p["law"]
    law = make_law(law_name, args.strength if args.strength is not None else p["strength"])
    overrides = dict(p["config"])
    if args.particles is not None:
        overrides["particle_count"] = int(args.particles)
    base = wd.scenes.DrawdownConfig(**overrides)
    material = base.particle_material()
    all_variants = to.build_variants(level="drawdown")
    variants = _select(all_variants, args.only, args.skip, None if args.level == "all" else "drawdown")
    sim_options = _sim_options(args)
    d = out / "drawdown"
    (d / "variants").mkdir(parents=True, exist_ok=True)
    _log(f"drawdown level: {len(variants)} variants, {base.effective_particle_count} particles, law {law_name}, "
         f"{end_time} s after gate opening, T_R = {to.material_rayleigh_time(material, base.diameter_min / 2):.4g} s")

    def payload_of(v):
        # The study sets each variant's skin itself (Variant.skin_factor): the config's skin field changes no run.
        config = {k: val for k, val in dataclasses.asdict(base).items() if k != "skin_factor"}
        # measure: how run_drawdown_variant measures (2: H0 over the slot's strip, SA and AoR as the summaries,
        # session 26), so that rows measured otherwise are not reused beside new ones.
        return dict(config=config, law=wd.scenes.law_to_dict(law), variant=dataclasses.asdict(v),
                    end_time=end_time, sample_period=p["sample_period"], device=args.device_name,
                    sim_options=sim_options, settle_fraction=args.settle_fraction, measure=2)

    if args.tabulate_only:  # tabulate what another machine stored: its device name is part of the keys
        ref_path = d / "variants" / "reference.json"
        if not ref_path.exists():
            raise SystemExit(f"--tabulate-only: no stored reference run at {ref_path}")
        stored = (_read_stored(ref_path) or {}).get("payload")
        if stored is None:
            raise SystemExit(f"--tabulate-only: the stored reference run at {ref_path} cannot be read")
        args.device_name = stored["device"]
        wanted = json.loads(json.dumps(payload_of(all_variants[0]), default=_json_default))
        differ = sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k))
        if differ:  # else every key misses and nothing would be tabulated
            raise SystemExit(f"--tabulate-only: the stored reference was run with other settings ({', '.join(differ)}"
                             "); give the same --preset, --end-time, --particles, --law, --strength, --no-health, "
                             "--settle-fraction")
        variants = []
    keys = {v.name: _variant_key(payload_of(v)) for v in all_variants}
    if not args.fresh:  # before any work: stored results of other settings are never replaced
        for v in all_variants:
            path = d / "variants" / f"{_slug(v.name)}.json"
            stored = _read_stored(path) if path.exists() else None
            if stored is not None and stored.get("key") != keys[v.name]:
                raise SystemExit(f"{path} holds a run of {v.name!r} with other settings (card, preset, --end-time, "
                                 "--particles, --law, --strength, --no-health or --settle-fraction) or from an older "
                                 "version of this script; give another --out, or --fresh to replace the stored runs")
    packings = {}
    for v in variants:
        payload = payload_of(v)
        key = keys[v.name]
        path = d / "variants" / f"{_slug(v.name)}.json"
        stored = _read_stored(path) if path.exists() and not args.fresh else None
        if stored is not None and stored.get("key") == key:
            _log(f"  {v.name:<14} reused {path}")
            continue
        cg = v.coarse_graining
        if cg not in packings:
            settle_cfg = dataclasses.replace(base, coarse_graining=base.coarse_graining * cg,
                                             dt=args.settle_fraction * to.material_rayleigh_time(
                                                 material, base.diameter_min / 2 * base.coarse_graining * cg))
            t0 = time.perf_counter()
            packings[cg] = to.settle_drawdown(settle_cfg, law, device=args.device, precision="float64",
                                              sim_options=sim_options, log=lambda m: _log("    " + m))
            _log(f"  packing CG {cg:g}: {len(packings[cg]['radii'])} particles "
                 f"({'cached' if packings[cg]['from_cache'] else f'settled in {time.perf_counter() - t0:.1f} s'})")
        dd = to.build_variant_drawdown(base, law, packings[cg], v, device=args.device, sim_options=sim_options)
        t0 = time.perf_counter()
        res = to.run_drawdown_variant(dd, end_time=end_time, sample_period=p["sample_period"])
        np.savez_compressed(d / "variants" / f"{_slug(v.name)}_final.npz", **res.pop("final_state"))
        row = dict(name=v.name, axis=v.axis, settings=v.describe(), dt_fraction=v.dt_fraction, precision=v.precision,
                   young_scale=v.young_scale, coarse_graining=v.coarse_graining, skin_factor=v.skin_factor,
                   rebuilds=dd.sim.rebuild_count, total_wall_time=time.perf_counter() - t0, code=code_version(),
                   **res)
        _write_json(path, dict(key=key, payload=payload, row=row))
        _log(f"  {v.name:<14} dt {row['dt']:.3e} s  N {row['particles']}  run {row['run_time']:.1f} s "
             f"(wall {row['wall_time']:.1f} s)  "
             f"mass loss {row['mass_loss']:.3f}  SA {row['shear_angle_deg']:.1f}  AoR {row['angle_of_repose_deg']:.1f}"
             f"  flow {row['flow_time_s']:.3f} s  rebuilds {row['rebuilds']}")
        del dd
        wp.synchronize()

    # Every stored variant of these settings (this invocation's and earlier or parallel ones).
    stored = _stored_variants(d, all_variants, keys)
    if "reference" not in stored:
        _log("the reference run is not stored yet: variants saved; rerun (or run the reference) to tabulate")
        return list(stored.values())
    rows = [stored[v.name] for v in all_variants if v.name in stored]
    missing = [v.name for v in all_variants if v.name not in stored]
    if missing:
        _log(f"not run yet (tabulating the others): {', '.join(missing)}")
    ref = rows[0]
    for row in rows:
        row.update(to.drawdown_errors(row, ref))
    meta = dict(level="drawdown", preset=args.preset, device=args.device_name, code=code_version(), law=law_name,
                law_params=wd.scenes.law_to_dict(law), end_time=end_time, config=base.to_dict(),
                sim_options=sim_options, settle_fraction=args.settle_fraction)
    _write_json(d / "results.json", dict(meta=meta, rows=rows), strict=True)
    table = to.markdown_table(rows, to.DRAWDOWN_COLUMNS)
    (d / "table.md").write_text(table + "\n")
    to.plot_pareto(rows, to.DRAWDOWN_PANELS, d / "pareto.png",
                   title=f"drawdown ({base.effective_particle_count} particles, {law_name}, {args.device_name}): "
                         "error vs reference against run time")
    plot_curves(rows, d / "curves.png")
    _log("\ndrawdown level (errors against the reference run):")
    _log(compact_table(rows, to.DRAWDOWN_COLUMNS))
    return rows


def plot_curves(rows, path):
    """Mass-loss and DI curves of every variant over the reference's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from warp_dem.tradeoff import AXIS_MARKERS

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    styles = ("-", "--", ":", "-.")
    seen = {}
    for r in rows:
        _, color = AXIS_MARKERS.get(r["axis"], ("x", "gray"))
        style = styles[seen.get(r["axis"], 0) % len(styles)]
        seen[r["axis"]] = seen.get(r["axis"], 0) + 1
        lw, alpha = (2.5, 1.0) if r["axis"] == "reference" else (1.1, 0.8)
        for ax, key in zip(axes, ("mass_loss_series", "di_series")):
            ax.plot(r["times"], r[key], color=color, ls=style, lw=lw, alpha=alpha, label=r["name"])
    axes[0].set_ylabel("mass loss [-]")
    axes[1].set_ylabel("deformation index DI [-]")
    for ax in axes:
        ax.set_xlabel("time after gate opening [s]")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- main


def main(argv=None):
    from warp_dem.cli_args import fraction_float, nonneg_float, positive_float, positive_int

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", choices=("two-body", "drawdown", "all"), default="all")
    ap.add_argument("--device", default="cpu", help="Warp device: cpu, cuda, cuda:0, ...")
    ap.add_argument("--preset", choices=tuple(PRESETS), default="quick")
    ap.add_argument("--out", default="results/speed_accuracy", help="output directory")
    ap.add_argument("--only", default="", help="comma-separated variant names to run (the reference always runs)")
    ap.add_argument("--skip", default="", help="comma-separated variant names to leave out")
    ap.add_argument("--fresh", action="store_true", help="recompute drawdown variants even if stored")
    ap.add_argument("--law", choices=("hertz", "elb", "sjkr"), default=None, help="drawdown law (preset default)")
    ap.add_argument("--strength", type=nonneg_float("--strength"), default=None,
                    help="ST [N/m] (elb) or CED [J/m^3] (sjkr)")
    ap.add_argument("--end-time", type=positive_float("--end-time"), default=None,
                    help="drawdown: simulated time after gate opening [s]")
    ap.add_argument("--particles", type=positive_int("--particles"), default=None,
                    help="drawdown: particle count (before CG)")
    ap.add_argument("--settle-fraction", type=fraction_float("--settle-fraction"), default=0.2,
                    help="drawdown: settling time step as a fraction of the Rayleigh time (shared packing)")
    ap.add_argument("--restitution", type=fraction_float("--restitution", " (at 0 the spheres never separate)"),
                    default=0.2,
                    help="two-body: coefficient of restitution")
    ap.add_argument("--tabulate-only", action="store_true",
                    help="drawdown: run nothing; tabulate and plot the variants stored under --out (from any device)")
    ap.add_argument("--no-health", action="store_true",
                    help="drawdown level: disable the simulator's periodic health checks (the two-body impacts "
                         "keep theirs)")
    args = ap.parse_args(argv)
    args.only = [s.strip() for s in args.only.split(",") if s.strip()]
    args.skip = [s.strip() for s in args.skip.split(",") if s.strip()]

    import warp as wp

    wp.config.quiet = True
    wp.init()
    dev = wp.get_device(args.device)
    args.device = str(dev)
    args.device_name = f"{dev} ({dev.name})" if dev.name.lower() != str(dev).lower() else str(dev)  # not "cpu (CPU)"
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    preset = PRESETS[args.preset]
    _log(f"speed vs accuracy: preset {args.preset}, device {args.device_name}, out {out}")
    if not dev.is_cuda:
        _log("note: Warp's CPU backend runs each kernel on one thread; run time = process CPU time, for relative "
             "comparison only")
    t0 = time.perf_counter()
    summary = {}
    if args.tabulate_only:
        args.level = "drawdown"  # the two-body level stores nothing to tabulate
    if args.level in ("two-body", "all"):
        summary["two_body"] = run_two_body(args, preset, out)
    if args.level in ("drawdown", "all"):
        summary["drawdown"] = run_drawdown(args, preset, out)
    _log(f"\ndone in {time.perf_counter() - t0:.1f} s; results under {out}/")
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)
