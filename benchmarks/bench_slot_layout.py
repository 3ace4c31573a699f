"""Per-slot buffers in list order (CSR) against a particle-minor layout (ELL), on synthetic lists.

The contact mode's pair pass writes one force, torque and flag record per list slot, and its sum pass
has each particle's thread add its own slots in list order. In CSR order a warp's 32 threads read 32
separate list segments in each round of that loop (82% of the sectors in excess on an H100, RESULTS.md,
session 10). In an ELL order (slot k of particle i at ``k * N + i``) the same round reads 32 consecutive
records; the pair pass's threads, one per CSR slot, then write to scattered places instead. This times
both passes' memory traffic alone (the pair pass's arithmetic left out: a thread writes values of its
slot index), so it bounds what the layout can give the engine before the engine is changed.

Also timed: the particle mode's gather of a list (neighbour index, spring, rolling spring and bridge
state per slot, then the neighbour's position) in both layouts.

    python benchmarks/bench_slot_layout.py --device cuda:0 --sizes 27000,1000000 --mean-count 9.5

Counts are Poisson with the given mean, capped at ``--max-count``; µs per launch from CUDA events (the
mean over ``--repeats`` launches after a warm-up). Exit status 1 if the layouts' sums or gathers differ (they
add the same values in the same order, so they must be bitwise equal).
"""

import argparse
import json
import sys
import time

import numpy as np
import warp as wp


@wp.kernel
def write_slots(owner: wp.array(dtype=wp.int32), home: wp.array(dtype=wp.int32), slot_force: wp.array(dtype=wp.vec3),
                slot_torque: wp.array(dtype=wp.vec3), slot_flags: wp.array(dtype=wp.int32)):
    """One thread a CSR slot: write its record at ``home[c]`` (CSR: home is empty and the slot itself)."""
    c = wp.tid()
    if owner[c] < 0:
        return
    k = c
    if home.shape[0] > 0:
        k = home[c]
    f = wp.vec3(float(c & 1023), float(c & 255), 1.0)
    slot_force[k] = f
    slot_torque[k] = 0.5 * f
    slot_flags[k] = c & 3


@wp.kernel
def sum_slots(offset: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), stride: wp.int32,
              slot_force: wp.array(dtype=wp.vec3), slot_torque: wp.array(dtype=wp.vec3),
              slot_flags: wp.array(dtype=wp.int32), force_out: wp.array(dtype=wp.vec3),
              torque_out: wp.array(dtype=wp.vec3), touch_out: wp.array(dtype=wp.int32)):
    """One thread a particle: add its slots in list order; slot k at ``start + k * stride`` (CSR:
    start = offset[i], stride 1; ELL: start = i, stride N)."""
    i = wp.tid()
    start = i
    if stride == 1:
        start = offset[i]
    force = wp.vec3()
    torque = wp.vec3()
    touching = int(0)
    for k in range(count[i]):
        c = start + k * stride
        force += slot_force[c]
        torque += slot_torque[c]
        touching += slot_flags[c] & 1
    force_out[i] = force
    torque_out[i] = torque
    touch_out[i] = touching


@wp.kernel
def gather_lists(offset: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), stride: wp.int32,
                 neighbor: wp.array(dtype=wp.int32), spring: wp.array(dtype=wp.vec3), roll: wp.array(dtype=wp.vec3),
                 bridge: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3), force_out: wp.array(dtype=wp.vec3)):
    """The particle mode's loads: per slot the neighbour, its position and the slot's history."""
    i = wp.tid()
    start = i
    if stride == 1:
        start = offset[i]
    x_i = x[i]
    acc = wp.vec3()
    for k in range(count[i]):
        c = start + k * stride
        j = neighbor[c]
        d = x[j] - x_i
        acc += d + spring[c] + roll[c] * float(bridge[c])
    force_out[i] = acc


def synthetic_lists(n, mean_count, max_count, seed=0):
    """Counts [n] (Poisson, capped), CSR offsets [n], and neighbours [sum(counts)] near each particle's index
    (a Z-ordered packing's neighbours are mostly close in index)."""
    rng = np.random.default_rng(seed)
    count = np.minimum(rng.poisson(mean_count, n), max_count).astype(np.int32)
    offset = np.zeros(n, dtype=np.int32)
    offset[1:] = np.cumsum(count)[:-1]
    owner = np.repeat(np.arange(n, dtype=np.int32), count)
    rank = np.arange(owner.size, dtype=np.int64) - offset[owner]
    neighbor = np.clip(owner + rng.integers(-64, 65, owner.size), 0, n - 1).astype(np.int32)
    home = (rank * n + owner).astype(np.int32)
    return count, offset, owner, neighbor, home


def time_launch(kernel, dim, inputs, repeats, device):
    """Mean GPU time [µs] of a launch of ``kernel`` (CUDA activity timing; CPU: wall time)."""
    def fn():
        wp.launch(kernel, dim, inputs=inputs, device=device)

    fn()
    wp.synchronize_device(device)
    if not device.is_cuda:
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        return (time.perf_counter() - start) / repeats * 1e6
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(repeats):
        fn()
    results = wp.timing_end(synchronize=True)
    return sum(r.elapsed for r in results) * 1e3 / repeats


def run_size(n, args, device):
    count, offset, owner_np, neighbor_np, home_np = synthetic_lists(n, args.mean_count, args.max_count)
    used = int(count.sum())
    capacity = 2 * used  # the engine's lists keep about twice the used slots (unused owners are -1)
    owner = np.full(capacity, -1, dtype=np.int32)
    owner[:used] = owner_np
    home = np.full(capacity, 0, dtype=np.int32)
    home[:used] = home_np
    ell_size = n * int(count.max())
    arr = lambda a, dt=wp.int32: wp.array(a, dtype=dt, device=device)  # noqa: E731
    d_count, d_offset, d_owner, d_home = arr(count), arr(offset), arr(owner), arr(home)
    empty = wp.zeros(0, dtype=wp.int32, device=device)
    x = arr(np.random.default_rng(1).random((n, 3)).astype(np.float32), wp.vec3)
    rows = {}
    results = {}
    for layout, size, home_arg, stride in (("csr", capacity, empty, 1), ("ell", ell_size, d_home, n)):
        sf = wp.zeros(size, dtype=wp.vec3, device=device)
        st = wp.zeros(size, dtype=wp.vec3, device=device)
        fl = wp.zeros(size, dtype=wp.int32, device=device)
        fo = wp.zeros(n, dtype=wp.vec3, device=device)
        to = wp.zeros(n, dtype=wp.vec3, device=device)
        tc = wp.zeros(n, dtype=wp.int32, device=device)
        rows[f"{layout}_write_us"] = time_launch(write_slots, capacity, [d_owner, home_arg, sf, st, fl],
                                                 args.repeats, device)
        rows[f"{layout}_sum_us"] = time_launch(sum_slots, n, [d_offset, d_count, stride, sf, st, fl, fo, to, tc],
                                               args.repeats, device)
        results[layout] = [fo.numpy().copy(), to.numpy().copy(), tc.numpy().copy()]
        # The particle mode's gather in this layout.
        nb = np.zeros(size, dtype=np.int32)
        index = np.arange(used) if layout == "csr" else home_np
        nb[index] = neighbor_np
        d_nb = arr(nb)
        sp = wp.ones(size, dtype=wp.vec3, device=device)
        rl = wp.ones(size, dtype=wp.vec3, device=device)
        br = wp.ones(size, dtype=wp.int32, device=device)
        gathered = wp.zeros(n, dtype=wp.vec3, device=device)
        rows[f"{layout}_gather_us"] = time_launch(gather_lists, n, [d_offset, d_count, stride, d_nb, sp, rl, br, x,
                                                                    gathered], args.repeats, device)
        results[layout].append(gathered.numpy())
    # Bitwise (np.array_equal would take -0.0 for +0.0).
    same = all(a.tobytes() == b.tobytes() for a, b in zip(results["csr"], results["ell"]))
    rows.update(particles=n, used_slots=used, max_count=int(count.max()), ell_slots=ell_size, sums_equal=same)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None)
    p.add_argument("--sizes", default="27000,1000000")
    p.add_argument("--mean-count", type=float, default=9.5, help="mean listed slots per particle")
    p.add_argument("--max-count", type=int, default=32, help="cap on a particle's listed slots")
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if not args.mean_count > 0:
        p.error(f"--mean-count must be > 0, got {args.mean_count}")
    for name, value in (("--max-count", args.max_count), ("--repeats", args.repeats)):
        if value < 1:
            p.error(f"{name} must be >= 1, got {value}")
    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    rows = [run_size(int(s), args, device) for s in args.sizes.split(",")]
    print(f"{device.name}  mean count {args.mean_count}  (µs per launch)")
    print(f"{'particles':>10} {'csr write':>10} {'ell write':>10} {'csr sum':>9} {'ell sum':>9} "
          f"{'csr gather':>11} {'ell gather':>11}  equal")
    for r in rows:
        print(f"{r['particles']:>10} {r['csr_write_us']:>10.2f} {r['ell_write_us']:>10.2f} {r['csr_sum_us']:>9.2f} "
              f"{r['ell_sum_us']:>9.2f} {r['csr_gather_us']:>11.2f} {r['ell_gather_us']:>11.2f}  {r['sums_equal']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device.name, "args": vars(args), "rows": rows}, f, indent=1)
    return 0 if all(r["sums_equal"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
