"""GPU correctness check: CUDA graphs vs plain launches (bitwise), and results saved for a CPU comparison.

    python benchmarks/gpu_check.py --out DIR      # on the GPU machine
    python benchmarks/gpu_check.py --compare DIR  # here, on CPU: same scenes, compared with the saved GPU results
"""

import argparse
import os
import pathlib
import sys

import numpy as np
import warp as wp

# Run as a script: the repository's root, after PYTHONPATH (gpu_session.sh puts an older tree first).
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1]))
import warp_dem as wd  # noqa: E402
from benchmarks.bench_engine import LAWS, settling_box  # noqa: E402


def bitwise(a, b) -> bool:
    """Same shape, dtype and bytes (np.array_equal takes -0.0 for +0.0)."""
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def run(device, law_name, graphs, n=3000, steps=600, force_mode="particle", dt=1e-6, block_dim=None, skin=None,
        registers=None, check_interval=50, fast_math=False, with_forces=False, stage_width=None):
    """(positions, velocities, rebuilds, kinetic energy, error text) after ``steps``; ``with_forces``: the last
    forces and torques too; ``stage_width``: Simulator search_stage_width (None: the default)."""
    model = settling_box(n, device, seed=1)
    sim = wd.Simulator(model, LAWS[law_name](), dt=dt, check_interval=check_interval, use_graphs=graphs,
                       force_mode=force_mode, force_block_dim=block_dim, skin=skin, force_max_registers=registers,
                       **({"fast_math": True} if fast_math else {}),
                       **({"search_stage_width": stage_width} if stage_width is not None else {}))
    try:
        sim.step(steps)
        err = ""
    except wd.SimulationUnstable as e:
        err = str(e)
    health = getattr(sim, "health", None)
    if health is not None:
        err += f" energy={health.energy()}"
    out = sim.positions(), sim.velocities(), sim.rebuild_count, sim.kinetic_energy(), err
    return out + (sim.forces(), sim.torques()) if with_forces else out


def fused_against_separate(law_name, force_mode, steps=400, fast_math=False):
    """The fused step boundaries (one interval of ``steps``, in a graph) against one-step intervals, which
    never fuse, with the floor rising into the column: bitwise equal, or a thread read what another moved."""
    runs = []
    for interval in (steps, 1):
        model = settling_box(3000, "cuda:0", seed=1)
        sim = wd.Simulator(model, LAWS[law_name](), dt=1e-6, check_interval=interval, force_mode=force_mode,
                           **({"fast_math": True} if fast_math else {}))
        sim.set_wall_velocity(0, (0.0, 0.0, 0.5))
        sim.step(steps)
        runs.append((sim.positions(), sim.velocities(), sim.wall_offset.numpy()))
    return all(bitwise(a, b) for a, b in zip(*runs))


def fast_math_check(law, long=None, v_exact=None) -> bool:
    """fast_math (approximate division and roots, still no contraction): the force modes bitwise among
    themselves over many in-graph rebuilds; ``v_exact``: the IEEE build's velocities, for the size of the
    difference. (The fused step boundaries under fast math: ``fused_against_separate``.)"""
    long = long or dict(steps=6000, dt=3e-6, skin=2e-5)
    # The forces and torques too: flush-to-zero can leave an all-zero sum at -0, which the kick's gravity term
    # hides from the velocities (canonical_zero in kernels/forces.py).
    xq, vq, rq, _, errq, fq, tq = run("cuda:0", law, True, fast_math=True, with_forces=True, **long)
    ok = "unstable" not in errq
    for mode in ("contact", "pair", "balanced"):
        xc, vc, rc, _, err, fc, tc = run("cuda:0", law, True, force_mode=mode, fast_math=True, with_forces=True,
                                         **long)
        equal = bitwise(xq, xc) and bitwise(vq, vc) and rc == rq and bitwise(fq, fc) and bitwise(tq, tc)
        ok &= equal
        against = "" if v_exact is None else f"; IEEE build's max |dv| {np.abs(vq - v_exact).max():.2e} m/s"
        print(f"{law:6s} fast_math force_mode {mode} == fast_math particle bitwise over {rq} rebuilds: "
              f"{equal}{against}", flush=True)
    return ok


def reorder_check(law_name, n=3000, steps=600, dt=1e-6) -> bool:
    """The periodic re-sort on the GPU: gathered in place, so captured graphs must stay valid; a re-sorting run
    with graphs bitwise the same without them, and a re-sort followed by its inverse bitwise a run without."""
    def sim_of(**options):
        return wd.Simulator(settling_box(n, "cuda:0", seed=1), LAWS[law_name](), dt=dt, check_interval=50, **options)

    runs = []
    for graphs in (True, False):
        sim = sim_of(use_graphs=graphs, reorder_interval=100)
        sim.step(steps)
        runs.append((sim.positions(), sim.velocities(), sim.particle_index.copy()))
    graphs_ok = all(bitwise(a, b) for a, b in zip(*runs)) and not np.array_equal(runs[0][2], np.arange(n))
    plain, there_and_back = sim_of(), sim_of()
    for sim in (plain, there_and_back):
        sim.step(steps // 2)
    perm = np.random.default_rng(5).permutation(n)
    there_and_back.reorder(perm)
    there_and_back.reorder(np.argsort(there_and_back.particle_index))
    plain._rebuild()  # the re-sort ends in a rebuild: the same lists on both sides
    for sim in (plain, there_and_back):
        sim.step(steps - steps // 2)
    inverse_ok = bitwise(plain.positions(), there_and_back.positions()) and bitwise(plain.velocities(),
                                                                                    there_and_back.velocities())
    print(f"{law_name:6s} re-sort every 100 steps: graphs == plain bitwise: {graphs_ok}; a re-sort and its inverse "
          f"== no re-sort bitwise: {inverse_ok}", flush=True)
    return graphs_ok and inverse_ok


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--out", default=None)
    p.add_argument("--compare", default=None)
    p.add_argument("--laws", default="hertz,sjkr,elb", help="comma-separated laws to check (default all three)")
    p.add_argument("--fast-math-only", action="store_true",
                   help="only the fast_math checks (the force modes and step boundaries bitwise among themselves)")
    p.add_argument("--reorder-only", action="store_true", help="only the periodic re-sort's checks")
    args = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    ok = True
    if args.out:
        os.makedirs(args.out, exist_ok=True)
    for law in args.laws.split(","):
        if args.compare:
            ref = np.load(os.path.join(args.compare, f"gpu_{law}.npz"))
            x, v, rb, ke, err = run("cpu", law, False)
            dv = np.abs(v - ref["v"]).max() / max(np.abs(v).max(), 1e-30)
            print(f"{law:6s} cpu vs gpu: max|dv|/max|v| {dv:.2e}; KE cpu {ke:.4e} gpu {float(ref['ke']):.4e}; "
                  f"rebuilds cpu {rb} gpu {int(ref['rebuilds'])}; {err}")
            ok &= dv < 1e-2
            continue
        if args.reorder_only:
            ok &= reorder_check(law)
            continue
        if args.fast_math_only:
            fused = fused_against_separate(law, "contact", fast_math=True)
            print(f"{law:6s} fast_math force_mode contact: fused step boundaries == one-step intervals bitwise: "
                  f"{fused}", flush=True)
            ok &= fast_math_check(law) and fused
            continue
        xg, vg, rg, keg, errg = run("cuda:0", law, True)
        xp, vp, rp, kep, errp = run("cuda:0", law, False)
        same = bitwise(xg, xp) and bitwise(vg, vp)
        # The force modes over many rebuilds inside the captured graph (the lists, owners and thread
        # order are rewritten in the conditional node): 6000 steps of 3 us, the column settling. The thin
        # skin (0.02 R) makes the bridges' column, which barely moves, rebuild too (~60 times; 1 at 0.2 R).
        long = dict(steps=6000, dt=3e-6, skin=2e-5)
        xr, vr, rr, _, errc = run("cuda:0", law, True, **long)
        modes = rr > 3  # else the in-graph rebuilds were not exercised: a failure
        variants = [("contact", None, None, 50), ("balanced", None, None, 50), ("pair", None, None, 50),
                    ("particle", 64, None, 50), ("particle", 64, 64, 50), ("contact", 64, None, 37)]
        for mode, block, registers, interval in variants:
            xc, vc, rc, _, err = run("cuda:0", law, True, force_mode=mode, block_dim=block, registers=registers,
                                     check_interval=interval, **long)
            equal = bitwise(xr, xc) and bitwise(vr, vc) and rc == rr
            modes &= equal
            errc += err
            print(f"{law:6s} force_mode {mode} (block {block or 256}, registers {registers}, interval {interval}) "
                  f"== particle bitwise "
                  f"over {rr} rebuilds: {equal} "
                  f"(max |dv| {np.abs(vc - vr).max():.2e} m/s)", flush=True)
        for mode in ("particle", "contact"):  # the search's stage in the graph's rebuilds: the same lists
            xs, vs, rs, _, err = run("cuda:0", law, True, force_mode=mode, stage_width=24, **long)
            equal = bitwise(xr, xs) and bitwise(vr, vs) and rs == rr
            modes &= equal
            errc += err
            print(f"{law:6s} force_mode {mode} with search_stage_width 24 == particle (two scans) bitwise over {rr} "
                  f"rebuilds: {equal}", flush=True)
        modes &= fast_math_check(law, long, vr)
        modes &= reorder_check(law)
        for mode, fast in (("particle", False), ("contact", False), ("pair", False), ("contact", True)):
            fused = fused_against_separate(law, mode, fast_math=fast)
            modes &= fused
            print(f"{law:6s} force_mode {mode} (fast_math {fast}): fused step boundaries == one-step intervals "
                  f"bitwise: {fused}", flush=True)
        print(f"{law:6s} graphs==plain bitwise: {same}; rebuilds {rg}/{rp}; KE {keg:.4e}/{kep:.4e}; "
              f"max speed {np.linalg.norm(vg, axis=1).max():.3e} m/s; finite {np.isfinite(xg).all()} {errg} {errp}",
              flush=True)
        if args.out:
            np.savez(os.path.join(args.out, f"gpu_{law}.npz"), x=xg, v=vg, ke=keg, rebuilds=rg)
        ok &= same and modes and bool(np.isfinite(xg).all()) and "unstable" not in errg and "unstable" not in errc
    print("GPU CHECK", "PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
