"""GPU correctness check: CUDA graphs vs plain launches (bitwise) and CUDA vs CPU (tolerance).

    python benchmarks/gpu_check.py
"""

import sys

import numpy as np
import warp as wp

import warp_dem as wd
from benchmarks.bench_engine import LAWS, settling_box


def run(device, law_name, graphs, n=3000, steps=600):
    model = settling_box(n, device, seed=1)
    sim = wd.Simulator(model, LAWS[law_name](), dt=1e-6, check_interval=50, use_graphs=graphs)
    sim.step(steps)
    return sim.positions(), sim.velocities(), sim.rebuild_count


def main():
    wp.config.quiet = True
    wp.init()
    ok = True
    for law in ("hertz", "sjkr", "elb"):
        xg, vg, rg = run("cuda:0", law, True)
        xp, vp, rp = run("cuda:0", law, False)
        xc, vc, rc = run("cpu", law, False)
        same = np.array_equal(xg, xp) and np.array_equal(vg, vp)
        scale = np.abs(vc).max()
        err = np.abs(vg - vc).max() / scale
        print(f"{law:6s} graphs==plain bitwise: {same}; rebuilds gpu {rg}/{rp} cpu {rc}; "
              f"max |v_gpu - v_cpu| / max|v| = {err:.2e}; finite {np.isfinite(xg).all()}", flush=True)
        ok &= same and np.isfinite(xg).all() and err < 1e-2
    print("GPU CHECK", "PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
