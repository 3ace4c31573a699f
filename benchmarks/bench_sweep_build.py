"""The host side of a sweep batch's build: from the cases to the first settling step, packings not cached.

A paper-scale sweep batch (27 ELB cases: ST 0-2 N/m by 0.25, mu_r 0.1, 0.2, 0.3) once spent minutes on
the host before its first step (session 15: 27 identical loose insertions, 247 s on a 2-core VM). This
times the same build in a fresh packing cache and stops it at the settle's first step: the loose
insertions (how many, how long), the batch model, the simulator (kernel loads included: warm the kernel
cache with a first run), and the total. The device only matters for the simulator's setup.

    python benchmarks/bench_sweep_build.py --device cpu                       # the issue's 27 cases, paper scale
    python benchmarks/bench_sweep_build.py --device cpu --preset quick --st 0,1 --mu 0.2   # a smoke test
"""

import argparse
import dataclasses
import pathlib
import sys
import tempfile
import time

# Run as a script: the repository's root, after PYTHONPATH.
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1]))
import warp_dem.scenes.batch as batch  # noqa: E402
import warp_dem.scenes.drawdown as drawdown  # noqa: E402
from warp_dem.simulator import Simulator  # noqa: E402
from warp_dem.sweep import Case, parse_values  # noqa: E402


class _FirstStep(Exception):
    """Raised by the first Simulator.step: the build is over."""


def _timed(module, name, log):
    """Wrap ``module.name`` so that each call's wall time [s] is appended to ``log``."""
    original = getattr(module, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            log.append(time.perf_counter() - t0)

    setattr(module, name, wrapper)
    return original


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--preset", default="paper", choices=sorted(drawdown.PRESETS))
    p.add_argument("--st", default="0:2:0.25", help="surface tensions [N/m] (sweep syntax: list or start:stop:step)")
    p.add_argument("--mu", default="0.1,0.2,0.3", help="rolling frictions (sweep syntax)")
    args = p.parse_args(argv)
    cases = [Case(model="elb", surface_tension=st, rolling_friction=mu, preset=args.preset)
             for mu in parse_values(args.mu, "--mu") for st in parse_values(args.st, "--st")]
    with tempfile.TemporaryDirectory() as cache:
        scenes = [batch.case_scene(c) for c in cases]
        configs = [dataclasses.replace(s[0], cache_dir=cache) for s in scenes]
        insertions, models, sims = [], [], []
        if hasattr(drawdown, "_loose_packing"):  # absent from trees before session 15 (each case inserted anew)
            drawdown._loose_packing.cache_clear()
        originals = [(drawdown, "random_sequential_insertion", _timed(drawdown, "random_sequential_insertion",
                                                                        insertions)),
                     (batch, "_batch_model", _timed(batch, "_batch_model", models)),
                     (batch, "_batch_sim", _timed(batch, "_batch_sim", sims))]
        step = Simulator.step
        Simulator.step = lambda self, *a, **k: (_ for _ in ()).throw(_FirstStep())
        t0 = time.perf_counter()
        try:
            batch.build_drawdown_batch(configs, [s[1] for s in scenes], device=args.device)
        except _FirstStep:
            pass
        finally:
            total = time.perf_counter() - t0
            Simulator.step = step
            for module, name, original in originals:
                setattr(module, name, original)
    n = configs[0].effective_particle_count
    print(f"sweep batch build, {len(cases)} ELB cases of {n:,} particles ({args.preset}), device {args.device}:")
    print(f"  loose insertions   {len(insertions):3d} x  {sum(insertions):8.2f} s")
    print(f"  batch model        {len(models):3d} x  {sum(models):8.2f} s")
    print(f"  simulator setup    {len(sims):3d} x  {sum(sims):8.2f} s")
    print(f"  to the first step        {total:8.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
