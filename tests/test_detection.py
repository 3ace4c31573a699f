"""Neighbour lists: brute-force agreement, history across rebuilds, capacity growth, worlds."""

import math
import re

import numpy as np
import pytest
import reference as ref
from simtools import RADIUS, bitwise_equal, evaluate, material, pair_scene

import warp_dem as wd
from warp_dem.kernels.cohesion import BRIDGE_ALIVE, BRIDGE_CLEARED, BRIDGE_NONE
from warp_dem.kernels.detection import STATUS_OVERFLOW_STEP, STATUS_REBUILDS

NO_GRAVITY = (0.0, 0.0, 0.0)


def random_packing(rng, n=200, box=0.06, r_lo=0.002, r_hi=0.006):
    """Random polydisperse centres (overlaps allowed) in a cube [m]."""
    return rng.uniform(0, box, (n, 3)), rng.uniform(r_lo, r_hi, n)


def brute_force_pairs(x, r, reach):
    """All pairs (i < j) with centre distance below R_i + R_j + reach_ij, by O(N^2) NumPy."""
    d = np.linalg.norm(x[:, None] - x[None, :], axis=-1)
    i, j = np.triu_indices(len(x), 1)
    keep = d[i, j] < r[i] + r[j] + reach[i, j]
    return {(int(a), int(b)) for a, b in zip(i[keep], j[keep])}


def directed_pairs(c, n):
    offs, cnt, nb = c.offset.numpy(), c.count.numpy(), c.neighbor.numpy()
    return {(i, int(j)) for i in range(n) for j in nb[offs[i]:offs[i] + cnt[i]]}


@pytest.mark.parametrize("stage_width", [24, 3, 0])
@pytest.mark.parametrize("kind", ["none", "elb"])
def test_neighbour_list_matches_brute_force(kind, stage_width):
    """Every pair that can interact before the next rebuild is listed, and nothing beyond: pairs within
    contact + skin, and with ELB the pairs that had a bridge in the lists being replaced within rupture
    distance + skin (a bridge forms only on touch, so an unbridged pair beyond contact + skin adds nothing).
    The same whether the fill pass copies the counting pass's neighbours (``search_stage_width``: 3 copies
    some particles' and scans the others again) or scans the cells twice (0)."""
    rng = np.random.default_rng(21)
    x, r = random_packing(rng)
    b = wd.ModelBuilder()
    b.add_particles(x, r, material())
    skin = 1e-4  # smaller than the bridge reach (0.4-1.2 mm), so a list without the reach fails
    f_liq, theta = 0.05, math.radians(40.0)
    law = wd.ContactLaw(cohesion=wd.EasoBridge(liquid_fraction=f_liq, contact_angle=theta) if kind == "elb" else None)
    # Random centres overlap deeply: accept them (no steps are taken).
    sim = wd.Simulator(b.finalize("cpu"), law, dt=1e-7, gravity=NO_GRAVITY, skin=skin, initial_overlap_limit=None,
                       time_step_check="off", pair_capacity=40_000, search_stage_width=stage_width)
    x32 = sim.positions()  # the float32 positions the kernels saw
    n = len(r)
    reach = np.zeros((n, n))
    if kind == "elb":
        for i in range(n):
            for j in range(i + 1, n):
                reach[i, j] = ref.rupture_distance(ref.bridge_volume(r[i], r[j], f_liq, f_liq), theta, r[i] + r[j])
    zero = np.zeros((n, n))
    # float32 distances: pairs within 1e-7 m of a threshold may fall either way; none are here.
    # With ELB an unbridged pair is listed to 1.01 x skin (a margin against rounding: see touch_cutoff).
    margin = 1.01 if kind == "elb" else 1.0
    touching = brute_force_pairs(x32, r, zero + skin)
    touching_may = brute_force_pairs(x32, r, zero + margin * skin + 1e-7)
    assert len(touching) > 100  # a dense packing with many contacts
    c = sim.contacts
    bridged = set()
    if kind == "elb":
        # Lists to replace: every pair within reach + skin, a random half of them bridged (both copies), the
        # others without a bridge, half of those with their springs cleared (BRIDGE_CLEARED: no bridge either).
        old = sorted(brute_force_pairs(x32, r, reach + skin + 1e-7))
        bridged = {p for p in old if rng.random() < 0.5}
        states = {p: BRIDGE_ALIVE if p in bridged else rng.choice([BRIDGE_NONE, BRIDGE_CLEARED]) for p in old}
        lists = [[] for _ in range(n)]
        for a, b_ in old:
            lists[a].append((b_, states[a, b_]))
            lists[b_].append((a, states[a, b_]))
        count = np.array([len(lst) for lst in lists], dtype=np.int32)
        offset = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int32)
        flat = [e for lst in lists for e in sorted(lst)]
        pad = c.capacity - len(flat)
        c.offset.assign(offset)
        c.count.assign(count)
        c.neighbor.assign(np.array([e[0] for e in flat] + [0] * pad, dtype=np.int32))
        c.bridge.assign(np.array([e[1] for e in flat] + [0] * pad, dtype=np.int32))
        sim._rebuild()
    must = touching | brute_force_pairs(x32, r, reach) & bridged
    may = touching_may | brute_force_pairs(x32, r, reach + skin + 1e-7) & bridged
    listed = {tuple(p) for p in sim.contact_pairs().tolist()}
    assert must <= listed, f"missing pairs: {sorted(must - listed)[:5]}"
    assert listed <= may, f"pairs beyond cutoff + skin: {sorted(listed - may)[:5]}"
    if kind == "elb":
        assert len(must - touching) > 15  # bridged pairs beyond contact + skin: the reach matters
        unbridged_reach = brute_force_pairs(x32, r, reach) - touching_may - bridged
        assert len(unbridged_reach) > 15 and not (listed & unbridged_reach)  # left out
        assert sim.live_bridges == len(listed & bridged)  # the carried history kept their bridges
    # And the list is symmetric: each pair sits in both particles' lists.
    directed = directed_pairs(c, n)
    assert all((j, i) in directed for i, j in directed)
    # Each list is contiguous after the previous one and sorted by neighbour index (the nine search
    # threads of a particle write their rows in turn; binary searches on the lists rely on the order).
    offs, cnt, nb = c.offset.numpy(), c.count.numpy(), c.neighbor.numpy()
    assert np.array_equal(offs[1:n], offs[:n - 1] + cnt[:n - 1])
    assert all(np.all(np.diff(nb[offs[i]:offs[i] + cnt[i]]) > 0) for i in range(n))
    if stage_width == 3:  # both of the fill pass's paths ran
        assert np.any(cnt <= 3) and np.any(cnt > 3)


@pytest.mark.parametrize("length", [1, 31, 1024, 1025, 2048, 8193, 1024 * 1024, 1024 * 1024 + 3, 1200001])
def test_exclusive_scan_matches_numpy(length, monkeypatch):
    """The three-launch scan (tile scans and sums, one block scanning the sums a tile at a time, the tiles'
    offsets added) against NumPy's cumulative sum: one partial tile, exactly and just past one tile, whole
    tiles, exactly 1024 tiles (one tile of sums) and just past (two), 1,172 tiles. With Warp's CPU blocks on,
    so that the tile operations run with the GPU's 256 and 1024 threads a block, not one."""
    import warp as wp

    from warp_dem.kernels.cells import ExclusiveScan

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    values = np.random.default_rng(length).integers(0, 40, length).astype(np.int32)
    out = wp.full(length, -7, dtype=wp.int32, device="cpu")
    scan = ExclusiveScan(length, "cpu")
    for _ in range(2):  # the tile sums are scratch: a second call must give the same
        scan(wp.array(values, dtype=wp.int32, device="cpu"), out)
        assert np.array_equal(out.numpy(), np.concatenate([[0], np.cumsum(values)[:-1]]))
        assert int(scan.total.numpy()[0]) == int(values.sum())


@pytest.mark.parametrize("precision, shift, worlds, law", [("float32", 0.0, 1, "hertz"), ("float64", 0.0, 1, "hertz"),
                                                           ("float32", -1000.0, 1, "hertz"),
                                                           ("float32", 0.0, 2, "hertz"), ("float64", 2e4, 1, "hertz"),
                                                           ("float32", 0.0, 1, "elb"), ("float64", 0.0, 1, "elb")])
def test_pairs_across_cell_corners_are_listed(precision, shift, worlds, law):
    """The search skips neighbouring cells beyond a particle's largest cutoff: pairs placed across the faces,
    edges and corners of cells, at distances just inside and just outside contact + skin, are listed exactly
    when they are within it (no cell that holds a neighbour is skipped). The largest radius sets the cells;
    a third of the pairs have it (their cutoff is the search's bound, without slack), the others less. Also
    in float64, 1 km from the origin (the culling's margin grows with the coordinates), with a second
    world in the same place (its copies pair only among themselves), and 20 km out in float64, past the
    cell coordinates' clamp (CELL_LIMIT cells), where every particle shares one clamped cell.
    With ELB the cells are 2 r_max + 1.01 skin (the scan's reach for pairs without a bridge; bridged ones
    beyond come from the old lists), not 2 r_max + the bridges' reach + skin, and the lists hold the pairs
    within contact + 1.01 skin."""
    rng = np.random.default_rng(8)
    r_max, skin = 0.004, 4e-4
    reach = 1.01 * skin if law == "elb" else skin
    cell = 2 * r_max + reach  # the simulator's cell edge
    placed = [((-0.5, -0.5, -0.5), r_max)]  # sets the largest radius, far from the pairs
    for k in range(150):
        # Each pair across a random corner (or edge, or face) of a cell, ten cells from any other: the one
        # particle deep in its cell, just under a pair distance from the corner, the other just past it.
        corner = (np.array([k % 5, (k // 5) % 5, k // 25]) * 10 + 1) * cell + shift
        r_a, r_b = rng.uniform(0.3, 1.0, 2) * r_max if k % 3 else (r_max, r_max)  # largest: no slack
        direction = np.abs(rng.normal(size=3)) * rng.choice([-1, 1], 3)
        direction[rng.permutation(3)[: k % 3]] = 0.0  # 0, 1 or 2 axes flat: corner, edge, face
        direction /= np.linalg.norm(direction)
        distance = r_a + r_b + rng.uniform(0.7, 1.3) * skin
        past = rng.uniform(0.0, 0.05) * distance
        placed += [(corner - direction * (distance - past), r_a), (corner + direction * past, r_b)]
    b = wd.ModelBuilder()
    for _ in range(worlds):
        b.begin_world()
        for position, radius in placed:
            b.add_particle(position, radius, material())
    contact_law = wd.ContactLaw(cohesion=wd.EasoBridge() if law == "elb" else None)
    sim = wd.Simulator(b.finalize("cpu", precision=precision), contact_law, dt=1e-7, gravity=NO_GRAVITY,
                       skin=skin, initial_overlap_limit=None, time_step_check="off")
    assert sim.cells.cell_size == pytest.approx(cell)
    assert law == "hertz" or sim.max_reach > skin  # the bridges reach farther than the cells
    x, r = sim.positions(), sim.model.particle_radius.numpy().astype(np.float64)
    listed = {tuple(p) for p in sim.contact_pairs().tolist()}
    near, either = 0, set()
    for world in range(worlds):
        for k in range(150):
            a = world * len(placed) + 1 + 2 * k
            margin = np.linalg.norm(x[a] - x[a + 1]) - (r[a] + r[a + 1] + reach)
            if abs(margin) < 1e-7:
                either.add((a, a + 1))  # rounding may decide either way
                continue
            assert ((a, a + 1) in listed) == (margin < 0), (a, margin)
            near += margin < 0
    assert 50 * worlds < near < 110 * worlds and len(listed - either) == near  # about half of the 150 pairs


def test_cell_list_copies_follow_the_bucket_order():
    """The search reads the candidates' positions, radii, cells and worlds from copies in bucket order:
    each entry must be its particle's (exactly: the copies are bitwise those of the particle arrays), each
    bucket must hold only particles that hash to it, and every particle must appear once."""
    import warp as wp

    from warp_dem.kernels.cells import CellList

    rng = np.random.default_rng(5)
    n, cell = 500, 0.01
    x = rng.uniform(-0.05, 0.05, (n, 3)).astype(np.float32)
    r = rng.uniform(0.001, 0.004, n).astype(np.float32)
    world = rng.integers(0, 3, n).astype(np.int32)
    cells = CellList(n, cell, wp.float32, "cpu")
    cells.build(wp.array(x, dtype=wp.vec3, device="cpu"), wp.array(world, dtype=wp.int32, device="cpu"),
                wp.array(r, dtype=wp.float32, device="cpu"))
    order = cells.sorted_index.numpy()
    assert np.array_equal(np.sort(order), np.arange(n))
    assert bitwise_equal(cells.sorted_x.numpy(), x[order])
    assert bitwise_equal(cells.sorted_radius.numpy(), r[order])
    assert np.array_equal(cells.sorted_world.numpy(), world[order])
    coord = cells.sorted_coord.numpy()
    assert np.array_equal(coord, np.floor(x[order] * np.float32(1.0 / cell)).astype(np.int32))
    start, count = cells.bucket_start.numpy(), cells.bucket_count.numpy()
    u32 = [np.asarray(v).astype(np.int64).astype(np.uint32) for v in (*coord.T, world[order])]
    primes = [np.uint32(p) for p in (73856093, 19349663, 83492791, 2654435761)]  # cells.cell_hash
    bucket = ((u32[0] * primes[0]) ^ (u32[1] * primes[1]) ^ (u32[2] * primes[2]) ^ (u32[3] * primes[3])) & cells.mask
    q = np.arange(n)
    assert np.all((start[bucket] <= q) & (q < start[bucket] + count[bucket]))


def sliding_pair(rebuild_every_step, steps=300):
    """Two spheres pressed together and sheared (no gravity); optionally rebuilt every step."""
    mat = material(restitution=0.5, friction=0.5)
    b = wd.ModelBuilder()
    b.add_particle((-RADIUS + 1e-6, 0, 0), RADIUS, mat, velocity=(0.01, 0.05, 0.0))
    b.add_particle((RADIUS - 1e-6, 0, 0), RADIUS, mat, velocity=(-0.01, -0.05, 0.0))
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=True), dt=1e-6, gravity=NO_GRAVITY, skin=0.01)
    springs = []
    for _ in range(steps):
        if rebuild_every_step:
            sim.rebuild_flag.fill_(1)
        sim.step(1)
        springs.append(sim.contacts.spring.numpy()[:2].copy())
    return sim, np.array(springs)


def test_history_survives_rebuild():
    """Rebuilding the list every step changes nothing: the tangential spring is carried exactly."""
    sim_a, springs_a = sliding_pair(False)
    sim_b, springs_b = sliding_pair(True)
    assert sim_a.rebuild_count == 1  # the large skin: no rebuild after the initial one
    assert sim_b.rebuild_count > 300
    assert np.abs(springs_a).max() > 1e-8  # the spring was loaded (a sheared contact)
    assert bitwise_equal(springs_a, springs_b)
    assert bitwise_equal(sim_a.positions(), sim_b.positions())
    assert bitwise_equal(sim_a.angular_velocities(), sim_b.angular_velocities())
    # The spring value right before and after one forced rebuild, with no step between.
    before = sim_b.contacts.spring.numpy()[:2].copy()
    sim_b._rebuild()
    assert bitwise_equal(before, sim_b.contacts.spring.numpy()[:2])


def test_bridge_survives_rebuild():
    """A liquid bridge at a positive gap is never dropped by a rebuild."""
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=1.8, liquid_fraction=0.05))
    sim = wd.Simulator(pair_scene(material(), gap=-1e-6), law, dt=1e-6, gravity=NO_GRAVITY, skin=1e-4)
    d_rup = 0.1 * 2 * RADIUS  # the cap governs at f = 0.05
    x = np.array([[-RADIUS - 0.4 * d_rup, 0, 0], [RADIUS + 0.4 * d_rup, 0, 0]])  # gap 0.8 D_rupture >> skin
    f1, _ = evaluate(sim, x)
    assert sim.live_bridges == 1 and f1[0, 0] > 0
    for _ in range(3):
        sim._rebuild()
        assert sim.live_bridges == 1
    f2, _ = evaluate(sim, x, rebuild=True)
    assert bitwise_equal(f1, f2)


def dense_packing(seed=4, n=150, isolated=0):
    """``n`` moving spheres on a jittered lattice on a floor; ``isolated``: that many more at rest on the floor
    beside it, 30 mm apart (no neighbours), indexed before the lattice's."""
    rng = np.random.default_rng(seed)
    side = int(math.ceil(n ** (1 / 3)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n] * 0.0098
    pos = grid + rng.uniform(-2e-4, 2e-4, grid.shape)
    b = wd.ModelBuilder()
    mat = material(restitution=0.3, friction=0.5, rolling_friction=0.2)
    if isolated:
        row = int(math.ceil(math.sqrt(isolated)))
        k = np.arange(isolated)
        b.add_particles(np.stack([0.1 + 0.03 * (k % row), 0.03 * (k // row), np.full(isolated, -0.001)], 1), 0.005,
                        mat)
    b.add_particles(pos, rng.uniform(0.0049, 0.00505, n), mat, velocities=rng.normal(scale=0.3, size=(n, 3)))
    b.add_plane((0, 0, -0.006), (0, 0, 1), mat)
    return b.finalize("cpu")


def run_dense(pair_capacity, steps=400, stage_width=0):
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=1.8))
    sim = wd.Simulator(dense_packing(), law, dt=1e-5, pair_capacity=pair_capacity, initial_overlap_limit=None,
                       search_stage_width=stage_width)
    sim.step(steps)
    return sim


@pytest.mark.parametrize("capacity, stage_width", [(4, 0), (150, 24)])
def test_capacity_overflow_grows(capacity, stage_width):
    """A tiny pair capacity grows at construction and gives the large-capacity result bit for bit (150 with the
    stage: one slot a particle holds a stage of 3, which the first rebuild overflows; 24 after the growth)."""
    assert wd.Simulator(dense_packing(), wd.ContactLaw(), dt=1e-5, pair_capacity=1_000_000, initial_overlap_limit=None,
                        search_stage_width=stage_width)._search_stage()[0] == stage_width
    small = run_dense(capacity, stage_width=stage_width)
    assert small._search_stage()[0] == stage_width
    large = run_dense(100_000)
    assert small.contacts.capacity > capacity
    assert small.contacts.capacity >= int(small.contacts.count.numpy().sum())
    assert int(large.contacts.count.numpy().sum()) > 150  # a dense packing: far above the capacity of 4
    assert bitwise_equal(small.positions(), large.positions())
    assert bitwise_equal(small.velocities(), large.velocities())
    assert small.bridges_formed == large.bridges_formed > 0


@pytest.mark.parametrize("stage_width", [2, 0])
def test_search_stage_width_changes_no_bit(stage_width):
    """Keeping the counting pass's neighbours (width 24, every particle copied; 2, most scanned again)
    or not (0) gives the same run bit for bit: the lists are the same, only the work to fill them differs."""
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=1.8))
    runs = []
    for width in (24, stage_width):
        sim = wd.Simulator(dense_packing(), law, dt=1e-5, initial_overlap_limit=None, search_stage_width=width)
        sim.step(400)
        runs.append(sim)
    staged, other = runs
    assert int(staged.status.numpy()[STATUS_REBUILDS]) > 3  # rebuilt during the run
    used = int(staged.contacts.count.numpy().sum())
    for name in ("offset", "count"):
        assert bitwise_equal(getattr(staged.contacts, name).numpy(), getattr(other.contacts, name).numpy()), name
    for name in ("neighbor", "spring", "roll", "bridge"):  # past the lists' end the stage's memory is zeroed
        assert bitwise_equal(getattr(staged.contacts, name).numpy()[:used],
                             getattr(other.contacts, name).numpy()[:used]), name
    assert bitwise_equal(staged.positions(), other.positions())
    assert bitwise_equal(staged.angular_velocities(), other.angular_velocities())
    count = staged.contacts.count.numpy()
    assert count.max() > stage_width  # with width 2 some particles took the second scan


def test_search_stage_width_is_checked_and_takes_no_memory():
    with pytest.raises(ValueError, match="search_stage_width"):
        wd.Simulator(dense_packing(), wd.ContactLaw(), dt=1e-5, initial_overlap_limit=None, search_stage_width=-1)
    with pytest.raises(ValueError, match="search_stage_width"):
        wd.Simulator(dense_packing(), wd.ContactLaw(), dt=1e-5, initial_overlap_limit=None, search_stage_width=2.5)
    sims = [wd.Simulator(dense_packing(), wd.ContactLaw(), dt=1e-5, initial_overlap_limit=None, search_stage_width=w)
            for w in (0, 24, 1000)]
    # The stage is the scratch spring array (12 B a slot in float32): the width is what it holds a particle.
    n, capacity = sims[1].model.particle_count, sims[1].contacts.capacity
    assert capacity >= 8 * n and sims[1]._search_stage()[0] == 24  # the default capacity holds the default width
    assert sims[2]._search_stage()[0] == 3 * capacity // n < 1000 and sims[0]._search_stage()[0] == 0
    for sim in sims[1:]:
        width, stage = sim._search_stage()
        assert stage.ptr == sim.contacts.scratch_spring.ptr and stage.shape[0] == n * width


def test_the_stage_is_zeroed_after_use():
    """The stage's words are zeroed once copied: after a rebuild the history's slots past the lists' end hold zeros
    where the stage was (each particle's first min(its neighbours, width) words) and what they held elsewhere, so
    the arrays a checkpoint saves whole do not hold the order of the atomics."""
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    # Width 4: the cluster's particles with 5 or 6 neighbours are scanned again, the others copied; the isolated
    # particles (no neighbours), indexed first, put the cluster's stage words past the lists' end.
    sim = wd.Simulator(dense_packing(isolated=900), law, dt=1e-5, initial_overlap_limit=None, search_stage_width=4)
    sim.step(50)
    spring = sim.contacts.scratch_spring
    marker = np.full((spring.shape[0], 3), 7.0, dtype=np.float32)
    spring.assign(marker)
    sim._rebuild()
    count = sim.contacts.count.numpy()
    used, n = int(count.sum()), len(count)
    assert sim._search_stage()[0] == 4 and np.any((count > 0) & (count <= 4)) and np.any(count > 4)
    words = sim.contacts.spring.numpy().view(np.int32).reshape(-1)  # the committed copy of the scratch half
    expect = marker.view(np.int32).reshape(-1).copy()
    for i in range(n):
        expect[4 * i:4 * i + min(int(count[i]), 4)] = 0
    assert 3 * used < 4 * 900  # the cluster's stage lies past the lists' end, where nothing else writes
    assert np.array_equal(words[3 * used:], expect[3 * used:])


def converging_column(spacing_xy):
    """80 spheres on a 4x4x5 lattice, thrown towards the column axis and falling on a floor."""
    mat = material(restitution=0.3, friction=0.5)
    b = wd.ModelBuilder()
    grid = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(5), indexing="ij"), -1).reshape(-1, 3)
    pos = grid * [spacing_xy, spacing_xy, 0.0109] + [0, 0, 0.0055]
    inward = -(grid - 1.5) * [1, 1, 0] * 0.2
    b.add_particles(pos, 0.005, mat, velocities=inward + [0, 0, -0.3])
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    return b.finalize("cpu")


def test_capacity_overflow_mid_run():
    """Overflow during a run: the interval is repeated with larger buffers, the result unchanged.

    The capacity is set just above the initial need (vertical neighbours only), so the run starts
    tight; as the column converges new pairs appear and the buffers must grow mid-run.
    """
    probe = wd.Simulator(converging_column(0.013), wd.ContactLaw(), dt=1e-5, skin=1e-3)
    initial_need = int(probe.contacts.count.numpy().sum())
    assert initial_need >= 60  # vertical neighbours are listed from the start
    grown = wd.Simulator(converging_column(0.013), wd.ContactLaw(), dt=1e-5, skin=1e-3, pair_capacity=initial_need + 4)
    grown.step(1500)
    large = wd.Simulator(converging_column(0.013), wd.ContactLaw(), dt=1e-5, skin=1e-3, pair_capacity=100_000)
    large.step(1500)
    final_need = int(large.contacts.count.numpy().sum())
    assert final_need > initial_need + 4  # the run really needed more than the initial capacity
    assert grown.contacts.capacity >= final_need
    assert bitwise_equal(grown.positions(), large.positions())
    assert bitwise_equal(grown.velocities(), large.velocities())


def test_capacity_overflow_is_never_silent(tmp_path):
    """A sudden overflow that cannot be repeated raises CapacityError naming pair_capacity."""
    # Spacing 12 mm: nothing listed at first, so the simulator keeps no snapshot and does not grow
    # ahead; the pairs formed in the collapse overflow a capacity of 8 within one (long) interval.
    # The contacts left out then let particles pass into each other: that later health failure, the overflow's
    # own step and the last checked state (the failure checkpoint) come with the error.
    path = tmp_path / "failure.npz"
    sim = wd.Simulator(converging_column(0.012), wd.ContactLaw(), dt=1e-5, skin=1e-3, pair_capacity=8,
                       check_interval=1500, failure_checkpoint=path)
    with pytest.raises(wd.CapacityError, match="pair_capacity") as info:
        sim.step(1500)
    step = int(re.search(r"overflow at step (\d+)", str(info.value)).group(1))
    assert 0 < step < 1500 and step == int(sim.status.numpy()[STATUS_OVERFLOW_STEP])
    notes = "\n".join(info.value.__notes__)
    assert "a health check failed later" in notes and str(path) in notes
    saved = wd.Simulator.load(path, device="cpu")
    assert saved.step_count == 0 and saved.checkpoint_meta["failed_at_step"] == step
    # The simulator's count and time are those of its device state, the end of the interval that overflowed
    # (they stayed one interval behind).
    assert sim.step_count == 1500 == int(sim.step_counter.numpy()[0]) and sim.time == pytest.approx(1500e-5)


def test_worlds_do_not_interact():
    """Particles of different worlds at the same coordinates never interact."""
    mat = material(restitution=0.5)
    b = wd.ModelBuilder()
    for _ in range(3):
        b.begin_world()
        b.add_particle((0, 0, RADIUS), RADIUS, mat, velocity=(0.3, 0, 0))
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), dt=1e-5)
    assert sim.model.world_count == 3
    assert len(sim.contact_pairs()) == 0  # coincident centres, yet no pair
    sim.step(200)
    v = sim.velocities()
    assert bitwise_equal(v[0], v[1]) and bitwise_equal(v[1], v[2])
    assert np.all(np.isfinite(v)) and abs(v[0, 0] - 0.3) < 0.1  # no explosive overlap force


def small_world(b, mat, seed, n=20):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 0.025, (n, 3)) + [0, 0, 0.0055]
    keep = [0]
    for k in range(1, n):  # reject initial overlaps
        if np.all(np.linalg.norm(pos[keep] - pos[k], axis=1) > 0.0102):
            keep.append(k)
    vel = rng.normal(scale=0.3, size=(len(keep), 3)) - [0, 0, 0.5]
    b.add_particles(pos[keep], 0.005, mat, velocities=vel)
    return len(keep)


def test_world_in_batch_equals_world_alone():
    """One world inside a batch of three gives bit-identical results to the same world alone."""
    mat = material(restitution=0.3, friction=0.5, rolling_friction=0.2)
    law = wd.ContactLaw(cohesion=wd.SJKR(energy_density=18e5))
    b = wd.ModelBuilder()
    counts = []
    for seed in (1, 2, 3):
        b.begin_world()
        counts.append(small_world(b, mat, seed))
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    batch = wd.Simulator(b.finalize("cpu"), law, dt=1e-5, world_strength=[18e5, 5e5, 0.0], skin=1e-3)
    batch.step(2000)
    alone_b = wd.ModelBuilder()
    small_world(alone_b, mat, 2)
    alone_b.add_plane((0, 0, 0), (0, 0, 1), mat)
    alone = wd.Simulator(alone_b.finalize("cpu"), wd.ContactLaw(cohesion=wd.SJKR(energy_density=5e5)), dt=1e-5,
                         skin=1e-3)
    touched = 0.0
    for _ in range(20):
        alone.step(100)
        touched = max(touched, float(np.abs(alone.forces()).max()))
    s = slice(counts[0], counts[0] + counts[1])
    assert touched > 0  # contacts (floor or pairs) acted during the run
    assert alone.rebuild_count > 1 and batch.rebuild_count > 1
    assert bitwise_equal(batch.positions()[s], alone.positions())
    assert bitwise_equal(batch.velocities()[s], alone.velocities())


def test_bridge_reach_bound_covers_a_small_wet_particle_beside_a_large_dry_one():
    """Two materials: a large dry sphere (R = 1 mm) and a small wet one (r = 0.1 mm, liquid fraction 1).
    The small one gives almost half its liquid to the bridge (phi -> 0.5), more than the equal-radii
    pair the single-fraction bound assumes; a gap just inside that pair's rupture distance must be listed."""
    import math

    from warp_dem.laws import bridge_volume, rupture_distance

    R, r = 1.0e-3, 1.0e-4
    theta = math.radians(40.0)
    wet = wd.Material(young_modulus=3e8, liquid_fraction=1.0, contact_angle=theta)
    dry = wd.Material(young_modulus=3e8, liquid_fraction=0.0, contact_angle=theta)
    v_wet = 4.0 / 3.0 * math.pi * r**3
    # Uncapped rupture distance: with the default cap (0.1 (R_i + R_j)) the cap would govern here.
    reach = rupture_distance(bridge_volume(r, R, v_wet, 0.0), theta, r, R, None)
    equal_pair = rupture_distance(bridge_volume(R, R, v_wet, v_wet), theta, R, R, None)
    assert reach > equal_pair  # the case the old bound missed
    gap = 0.5 * (reach + equal_pair)
    b = wd.ModelBuilder()
    b.add_particles([[0.0, 0.0, 0.0]], [R], dry)
    b.add_particles([[R + r - 1e-7, 0.0, 0.0]], [r], wet)  # touching: the bridge forms
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=0.07, rupture_cap=None))
    sim = wd.Simulator(b.finalize(device="cpu"), law, dt=1e-7, gravity=(0.0, 0.0, 0.0), skin=1e-6)
    assert sim.max_reach >= reach
    evaluate(sim, [[0.0, 0.0, 0.0], [R + r - 1e-7, 0.0, 0.0]], rebuild=False)
    assert sim.live_bridges == 1
    f, _ = evaluate(sim, [[0.0, 0.0, 0.0], [R + r + gap, 0.0, 0.0]])  # rebuilt at the gap
    assert sim.contacts.count.numpy().tolist() == [1, 1] and sim.live_bridges == 1 and f[0, 0] > 0


def test_skin_changes_the_work_not_the_results():
    """A wider skin lists more pairs and rebuilds less often; a listed pair that is apart and unbridged adds
    nothing, and a pair enters the lists before it can interact, so the results are bitwise those of the
    default skin (ELB with bridges and walls; the DrawdownConfig's skin_factor relies on this)."""
    from test_determinism import settling_box

    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    r = settling_box().radius_host.mean()
    sims = [wd.Simulator(settling_box(), law, dt=1.5e-5, skin=f * r) for f in (0.2, 0.6, 1.0)]
    for sim in sims:
        sim.step(1500)
    rebuilds = [sim.rebuild_count for sim in sims]
    listed = [int(sim.contacts.count.numpy().sum()) for sim in sims]
    assert rebuilds[0] > rebuilds[1] > rebuilds[2] and listed[0] < listed[1] < listed[2]
    for sim in sims[1:]:
        for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
            assert bitwise_equal(getattr(sims[0], name)(), getattr(sim, name)()), name
        assert sim.bridges_formed == sims[0].bridges_formed and sim.bridges_ruptured == sims[0].bridges_ruptured


def test_wall_sums_do_not_depend_on_when_walls_entered_the_skin():
    """Three tilted planes meet one sphere: which slot a wall takes depends on when it entered the skin
    shell (so on the skin), but the slots are kept in wall order, so the three wall forces add up in the
    same order and give the same bits at any skin and in any force mode (float sums are not associative:
    before the sort, skins 0.2 R and 1.0 R differed in the last bits of F_z)."""
    import numpy as np

    r = 0.005
    normals = np.array([[0.9, 0.3, 0.2], [0.25, 0.85, 0.35], [0.3, 0.2, 0.95]])
    normals /= np.linalg.norm(normals, axis=1)[:, None]

    def at_gaps(gaps):  # the centre at these surface gaps [radii] from the three planes (through the origin)
        return np.linalg.solve(normals, r + np.asarray(gaps, dtype=float) * r)[None]

    results = []
    for mode in ("particle", "contact"):
        for factor in (0.2, 1.0):
            b = wd.ModelBuilder()
            mat = material(rolling_friction=0.2)
            b.add_particle(at_gaps([0.1, 2, 2])[0], r, mat)
            for normal in normals:
                b.add_plane((0.0, 0.0, 0.0), tuple(normal), mat)
            sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=True), dt=1e-6, gravity=(0, 0, 0),
                               skin=factor * r, force_mode=mode, time_step_check="off")
            for gaps in ([0.1, 2, 2], [0.5, 0.1, 2], [0.5, 0.1, 0.1]):  # the walls come into reach one by one
                evaluate(sim, at_gaps(gaps))
            force, torque = evaluate(sim, at_gaps([-0.02, -0.03, -0.01]), v=[[0.3, -0.2, 0.1]], w=[[5.0, -3.0, 2.0]])
            assert sim.contacts.wall_wall.numpy()[:3].tolist() == [0, 1, 2]
            assert np.all(np.abs(force) > 0) and np.all(np.abs(torque) > 0)  # all three walls act
            results.append((force.tobytes(), torque.tobytes()))
    assert all(res == results[0] for res in results[1:])


def test_cell_hash_is_the_documented_formula():
    """The bucket hash is (73856093 x ^ 19349663 y ^ 83492791 z ^ 2654435761 world) mod 2^32, masked: the last
    multiplier is written as its int32 bits in the kernel (a C++ int32 literal), which must not change it."""
    import warp as wp

    from warp_dem.kernels.cells import cell_hash

    @wp.kernel
    def hashes(out: wp.array(dtype=wp.int32)):
        i = wp.tid()
        out[i] = cell_hash(i * 7 - 300, i * 3, -i, i * 131, 1048575)

    out = wp.zeros(2000, dtype=wp.int32, device="cpu")
    wp.launch(hashes, 2000, outputs=[out], device="cpu")
    i = np.arange(2000, dtype=np.int64)

    def term(value, multiplier):
        return (value % (1 << 32)) * multiplier % (1 << 32)

    expected = term(i * 7 - 300, 73856093) ^ term(i * 3, 19349663) ^ term(-i, 83492791) ^ term(i * 131, 2654435761)
    assert np.array_equal(out.numpy(), (expected & 1048575).astype(np.int32))
