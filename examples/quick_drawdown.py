"""Quick drawdown test from Python: build, run, and print the study's four metrics.

Runs the quick preset (the study's box and particle sizes coarse-grained x2.5, 1,728 particles,
surface tension scaled to keep the bulk cohesive stress) with the Easo liquid bridge. A few minutes
on one CPU core; seconds on a GPU. The settled packing is cached, so a second run starts at once.

    python examples/quick_drawdown.py [--device cuda:0] [--surface-tension 1.8]
"""

import argparse

import numpy as np

import warp_dem as wd
from warp_dem.cli_args import nonneg_float, positive_float, quiet_warp


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None)
    parser.add_argument("--surface-tension", type=nonneg_float("--surface-tension"), default=1.8,
                        help="ST at the study's scale [N/m] (default 1.8)")
    parser.add_argument("--end-time", type=positive_float("--end-time"), default=2.5,
                        help="longest run after gate opening [s] (default 2.5)")
    args = parser.parse_args()
    quiet_warp()  # no per-module load messages

    try:
        config = wd.scenes.DrawdownConfig(**dict(wd.scenes.drawdown.PRESETS["quick"], end_time=args.end_time))
    except ValueError as exc:  # an end time shorter than one sample
        parser.error(str(exc).replace("end_time=", "--end-time ", 1))
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=args.surface_tension))
    dd = wd.scenes.build_drawdown(config, law, device=args.device, log=print)
    sim = dd.sim
    mass = dd.model.mass_host
    times, upper_mass = [], []

    def record(d):
        times.append(d.time)
        upper_mass.append(float(mass[d.upper.contains(sim.positions(), sim.model.precision)].sum()))

    info = dd.run(on_interval=record)
    m0 = upper_mass[0]
    width = config.upper_width
    bins = max(8, round(width / (2 * dd.model.radius_host.mean())))
    x = wd.metrics.bin_centres(-width / 2, width / 2, bins)
    h = wd.metrics.surface_profile(sim, -width / 2, width / 2, bins, dd.surface)
    slot = (-config.slot_width / 2, config.slot_width / 2)
    sa = wd.metrics.shear_angle(x, h, slot, 0.0)["chord_deg"]
    aor = wd.metrics.angle_of_repose(sim.x, sim.model.particle_radius, dd.lower, slot_edges=slot,
                                     velocities=sim.v, floor_z=-config.lower_drop)["aor_deg"]
    flow = wd.metrics.flow_time(np.array(times), np.array(upper_mass), m0)
    print(f"{info.reason} after {info.time:.2f} s ({info.wall_time:.0f} s wall): mass loss "
          f"{100 * (1 - upper_mass[-1] / m0):.1f}%, SA {sa:.1f} deg, AoR {aor:.1f} deg, flow time {flow:.2f} s")


if __name__ == "__main__":
    main()
