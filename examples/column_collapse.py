"""A scene of your own: a column of wet grains collapses onto a floor when its sleeve is lifted.

The Python API without the drawdown scene: a random loose packing inside a square sleeve of four
rectangle walls on a floor plane, settled under gravity; the sleeve is then lifted and the grains spread
into a heap. Reported: the heap's height and run-out (the half-width along x that holds 99% of the
grains), its angle of repose (both flanks along x), the average contact number and the contact-number
distribution, the porosity in a core box, and the live liquid bridges (ELB). Cohesion keeps a taller,
narrower heap with steeper flanks; a strong enough one keeps the column standing, with vertical sides and
no flank to fit an angle to (reported as such). ``--law hertz`` is the dry reference.

    python examples/column_collapse.py                        # ELB, ST 1.8 N/m, mu_r 0.2, on the CPU (~30 s)
    python examples/column_collapse.py --law sjkr --ced 18e5 --device cuda:0 --usd collapse.usd
"""

import argparse
import math

import numpy as np

import warp_dem as wd
from warp_dem.cli import ProgressBar
from warp_dem.cli_args import positive_int, quiet_warp

SIDE = 0.03  # sleeve's inner width [m]
SLEEVE_HEIGHT = 0.2  # [m]
SETTLE_TIME = 0.15  # [s] under gravity inside the sleeve
LIFT_SPEED = 0.3  # [m/s] of the sleeve's walls
SPREAD_TIME = 0.35  # [s] after the lift starts
DT = 1e-5  # time step [s]
DEFAULTS = {"surface_tension": 1.8, "ced": 18e5}  # ELB ST [N/m], SJKR CED [J/m^3]
LAW_OPTIONS = {"surface_tension": "elb", "ced": "sjkr"}


def make_law(name, *, surface_tension, ced):
    cohesion = {"hertz": None, "sjkr": wd.SJKR(ced), "elb": wd.EasoBridge(surface_tension=surface_tension)}[name]
    return wd.ContactLaw(cohesion=cohesion, rolling=True)


def build(count, device, precision, seed):
    """The settled-to-be packing, the floor (wall 0) and the sleeve (walls 1-4). Returns (model, sleeve walls)."""
    rng = np.random.default_rng(seed)
    radii = rng.uniform(1.6e-3, 2.4e-3, count)  # [m]
    centres, _ = wd.scenes.packing.random_sequential_insertion(
        radii, (-SIDE / 2, -SIDE / 2, 0.0), (SIDE / 2, SIDE / 2, 0.08), rng, gap=1e-4, grow=0.01)
    top = float(np.max(centres[:, 2] + radii))  # the insertion grows its box upwards until every grain fits
    if top > SLEEVE_HEIGHT:
        raise ValueError(f"--count {count}: the loose column would be {top:.3f} m tall, above the sleeve's "
                         f"{SLEEVE_HEIGHT:g} m; at most about {int(count * SLEEVE_HEIGHT / top)} grains fit")
    grain = wd.Material(density=2650.0, young_modulus=5e7, poisson_ratio=0.3, restitution=0.3, friction=0.5,
                        rolling_friction=0.2, liquid_fraction=0.05)
    rigid = wd.Material(young_modulus=math.inf, friction=0.5, rolling_friction=0.2)
    b = wd.ModelBuilder()
    b.add_particles(centres, radii, grain)
    b.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), rigid, name="floor")
    h, s = SLEEVE_HEIGHT, SIDE / 2  # half width [m] (rectangle walls are two-sided)
    # A dry sleeve (no cohesion on it): wet grains bridged to it would ride up with it when it is lifted.
    sleeve = [b.add_rect_wall(o, u, (0.0, 0.0, h), rigid, cohesive=False, name=name) for o, u, name in (
        ((-s, -s, 0.0), (0.0, 2 * s, 0.0), "sleeve_x-"), ((s, s, 0.0), (0.0, -2 * s, 0.0), "sleeve_x+"),
        ((s, -s, 0.0), (-2 * s, 0.0, 0.0), "sleeve_y-"), ((-s, s, 0.0), (2 * s, 0.0, 0.0), "sleeve_y+"))]
    return b.finalize(device=device, precision=precision), sleeve


def run(sim, duration, label, quiet):
    bar = ProgressBar(label, duration, enabled=not quiet)
    sim.step(round(duration / sim.dt), progress=bar)
    bar.close()


def main(argv=None) -> dict:
    """Run the example; returns the heap's height [m], run-out [m], whether the column stood (run-out within two
    diameters of the sleeve), the angle of repose [deg] (NaN where it stood or no flank could be fitted), the
    contact-number distribution [fraction per k] and the live bridges."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--law", choices=("hertz", "sjkr", "elb"), default="elb")
    p.add_argument("--surface-tension", type=float, default=None, help="ELB surface tension [N/m] (default 1.8)")
    p.add_argument("--ced", type=float, default=None, help="SJKR cohesion energy density [J/m^3] (default 18e5)")
    p.add_argument("--count", type=positive_int("--count"), default=400, help="grains (default 400)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=("float32", "float64"), default="float32")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--settle-time", type=float, default=SETTLE_TIME, help=f"settling in the sleeve [s] (default "
                   f"{SETTLE_TIME:g}, at least one step of {DT:g} s)")
    p.add_argument("--collapse-time", type=float, default=SPREAD_TIME, help=f"time after the lift starts [s] "
                   f"(default {SPREAD_TIME:g}, at least one step of {DT:g} s)")
    p.add_argument("--usd", help="write the collapse to this USD file (frames every 5 ms)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    for name, law_name in LAW_OPTIONS.items():
        if getattr(args, name) is not None and args.law != law_name:
            p.error(f"--{name.replace('_', '-')} applies to --law {law_name} only (got --law {args.law})")
    for option in ("settle_time", "collapse_time"):
        value = getattr(args, option)
        if not (math.isfinite(value) and value >= DT):
            p.error(f"--{option.replace('_', '-')} must be at least one step ({DT:g} s), got {value:g}")
    if args.usd and not args.usd.lower().endswith((".usd", ".usdc")):  # known before the settling, not after it
        p.error(f"--usd must name a .usd or .usdc file, got {args.usd}")
    quiet_warp()  # no module-load lines between the results
    strengths = {name: DEFAULTS[name] if getattr(args, name) is None else getattr(args, name) for name in DEFAULTS}
    try:
        model, sleeve = build(args.count, args.device, args.precision, args.seed)
        law = make_law(args.law, **strengths)
        sim = wd.Simulator(model, law, dt=DT, bounds=((-0.3, -0.3, -0.01), (0.3, 0.3, 0.3)))
    except ValueError as exc:  # a count that does not fit the sleeve, a strength out of range or past its bound
        p.error(str(exc))
    print(sim.time_step_report()["line"])
    run(sim, args.settle_time, "settle", args.quiet)
    writer = None
    if args.usd:
        writer = wd.io.UsdWriter(args.usd, sim, every=round(5e-3 / sim.dt))
    for wall in sleeve:
        sim.set_wall_velocity(wall, (0.0, 0.0, LIFT_SPEED))
    run(sim, args.collapse_time, "collapse", args.quiet)
    if writer is not None:
        print(f"wrote {writer.close()}")

    heap = wd.metrics.Region((-0.15, -SIDE / 2, 0.0), (0.15, SIDE / 2, 0.2))  # the band the x flanks are read in
    core = wd.metrics.Region((-0.006, -0.006, 0.002), (0.006, 0.006, 0.008))
    aor = wd.metrics.angle_of_repose(sim.x, sim.model.particle_radius, heap, velocities=sim.v, floor_z=0.0)
    dist = wd.metrics.contact_number_distribution(sim, heap, max_k=12)
    x = sim.positions()  # in the model's order, as its radii
    top = float(np.max(x[:, 2] + model.radius_host))
    runout = float(np.percentile(np.abs(x[:, 0]) + model.radius_host, 99))
    # A column that kept its sleeve's footprint (within two diameters) has vertical sides, not flanks.
    stood = runout < SIDE / 2 + 4 * float(model.radius_host.max())
    lifted = LIFT_SPEED * args.collapse_time  # [m] the sleeve's bottom above the floor
    if lifted < top:
        angle = f"none (the sleeve, lifted {1e3 * lifted:.0f} mm, has not cleared the column: a longer --collapse-time)"
    elif stood:
        angle = f"none (the column stood: run-out within two diameters of the sleeve's {1e3 * SIDE / 2:g} mm)"
    elif math.isnan(aor["aor_deg"]):
        angle = (f"none (no flank of two bins between {wd.metrics.surface.AOR_LOW:.0%} and "
                 f"{wd.metrics.surface.AOR_HIGH:.0%} of the height)")
    else:
        angle = f"{aor['aor_deg']:.1f} deg"
    print(f"{args.law}: heap {1e3 * top:.1f} mm tall, run-out {1e3 * runout:.1f} mm, angle of repose {angle}, "
          f"n_ca {wd.metrics.average_contact_number(sim, heap):.2f}, "
          f"porosity (core) {wd.metrics.porosity(sim, core):.3f}, live bridges {sim.live_bridges}")
    print("contact-number distribution (k: fraction): " +
          ", ".join(f"{k}: {f:.2f}" for k, f in enumerate(dist) if f >= 0.005))
    cleared = lifted >= top
    aor_deg = aor["aor_deg"] if cleared and not stood else math.nan
    return {"height": top, "runout": runout, "stood": cleared and stood, "aor_deg": aor_deg,
            "distribution": dist, "live_bridges": sim.live_bridges}


if __name__ == "__main__":
    main()
