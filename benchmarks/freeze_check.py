"""Frozen worlds on a device with CUDA graphs: world 0 frozen between graph launches stays bit for bit, world 1
runs on bitwise as with none frozen (every force mode), and a thaw resumes it. The scene is the checkpoint tests'
(tests/test_checkpoint.py ``scene``, grains lowered onto the sliding gate), as tests/test_freeze.py runs it on the CPU.

    python benchmarks/freeze_check.py --device cuda:0
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import warp as wp  # noqa: E402
from test_checkpoint import scene  # noqa: E402

import warp_dem as wd  # noqa: E402


def rows_of(sim, world):
    return np.flatnonzero(sim.model.world_host == world)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--modes", default="particle,contact,pair,balanced", help="force modes, comma-separated")
    args = p.parse_args(argv)
    wp.init()
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    ok = True
    for mode in args.modes.split(","):
        ref, sim = (scene(law, device=args.device, lift=0.001, gate_height=0.0018, force_mode=mode) for _ in range(2))
        for s in (ref, sim):
            s.step(1500)
        sim.freeze_world(0)
        r0, r1 = rows_of(sim, 0), rows_of(sim, 1)
        x0, v0 = sim.x.numpy()[r0].copy(), sim.v.numpy()[r0].copy()
        for s in (ref, sim):
            s.step(600)
        stayed = np.array_equal(sim.x.numpy()[r0], x0) and np.array_equal(sim.v.numpy()[r0], v0)
        same = all(np.array_equal(getattr(sim, a).numpy()[r1], getattr(ref, a).numpy()[r1])
                   for a in ("x", "v", "w", "force", "torque"))
        counted = int(sim.step_counter.numpy()[0]) == int(ref.step_counter.numpy()[0])
        sim.freeze_world(0, frozen=False)
        sim.step(300)
        moved = not np.array_equal(sim.x.numpy()[r0], x0) and np.all(np.isfinite(sim.x.numpy()))
        print(f"{mode:9s} graphs {sim.use_graphs}: frozen world stayed {stayed}, other world bitwise {same}, "
              f"steps counted {counted}, thawed world moves on {moved}")
        ok &= stayed and same and counted and moved
    print("FREEZE CHECK " + ("PASS" if ok else "FAIL"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
