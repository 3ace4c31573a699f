"""force_mode="contact" (one thread per contact, then a per-particle sum), "balanced" (the per-particle
gather with threads regrouped by work) and "pair" (each pair once) against the default per-particle gather.

Each adds the same per-contact values in the same order for each particle (the particle mode leaves out the
apart slots' signed zeros, and every mode turns an all-zero sum's -0 into +0), so every result must be
bitwise equal (exact comparison, no tolerance): across rebuilds, buffer growth, moving mesh walls,
bridges, and a checkpoint round trip.
"""

import dataclasses

import numpy as np
import pytest
import warp as wp
from simtools import bitwise_equal
from test_determinism import settling_box

import warp_dem as wd

FIELDS = ("positions", "velocities", "angular_velocities", "forces", "torques")


def assert_order_is_current(sim):
    """Balanced mode: the thread order groups each tile by the *current* listed-pair counts (a stale order
    would still give the same forces, so the bitwise tests alone would not see it)."""
    from warp_dem.kernels import balance

    n = sim.model.particle_count
    order = sim.particle_order.numpy()
    counts = np.minimum(sim.contacts.count.numpy()[:n], balance.BUCKETS - 1)
    for start in range(0, n, balance.TILE):
        tile = order[start:start + balance.TILE]
        assert np.array_equal(np.sort(tile), np.arange(start, min(start + balance.TILE, n)))
        assert np.all(np.diff(counts[tile]) <= 0), start


def used_history(sim):
    """The used slots' (neighbour, spring, rolling spring, bridge state), in list order (with the lists' counts)."""
    c, n = sim.contacts, sim.model.particle_count
    offset, count = c.offset.numpy()[:n], c.count.numpy()[:n]
    used = np.concatenate([np.arange(o, o + k) for o, k in zip(offset, count)] + [np.zeros(0, dtype=int)])
    rows = [count, c.neighbor.numpy()[used], c.spring.numpy()[used]]
    rows += [a.numpy()[used] for a, on in ((c.roll, c.rolling), (c.bridge, c.bridges)) if on]
    return rows


def assert_same(a, b):
    for name in FIELDS:
        assert bitwise_equal(getattr(a, name)(), getattr(b, name)()), name
    for name in ("touch_count", "bridge_count", "force_sum"):
        assert bitwise_equal(getattr(a, name).numpy(), getattr(b, name).numpy()), name
    # The history too: a bridge state left NONE instead of CLEARED, say, changes no force until much later.
    for k, (x, y) in enumerate(zip(used_history(a), used_history(b))):
        assert bitwise_equal(x, y), f"history field {k}"
    assert a.rebuild_count == b.rebuild_count and a.bridges_formed == b.bridges_formed
    assert a.bridges_ruptured == b.bridges_ruptured


@pytest.mark.parametrize("law", [wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8)),
                                 wd.ContactLaw(rolling=True, cohesion=wd.SJKR(energy_density=5e5)),
                                 wd.ContactLaw(rolling=False)], ids=["elb", "sjkr", "hertz-no-rolling"])
def test_contact_and_balanced_modes_are_bitwise_the_particle_mode(law):
    # A small initial capacity forces growth during the run as well as at construction.
    sims = [wd.Simulator(settling_box(), law, dt=1.5e-5, pair_capacity=64, force_mode=mode)
            for mode in ("particle", "contact", "balanced", "pair")]
    for sim in sims:
        sim.step(900)
    assert sims[0].rebuild_count > 1 and sims[1].contacts.capacity > 64
    assert sims[0].contacts.owner.shape[0] == 1  # the default allocates no slot buffers
    assert sims[1].contacts.owner.shape[0] == sims[1].contacts.capacity
    assert sims[0].particle_order.shape[0] == 0 and sims[2].particle_order.shape[0] == sims[2].model.particle_count
    assert not np.array_equal(sims[2].particle_order.numpy(), np.arange(sims[2].model.particle_count))  # regrouped
    assert_order_is_current(sims[2])
    assert_mirrors_are_current(sims[3])
    assert sims[3].contacts.capacity > 64 and sims[1].contacts.mirror.shape[0] == 0
    for sim in sims[1:]:
        assert_same(sims[0], sim)


def assert_mirrors_are_current(sim):
    """Pair mode: every used slot (i, j) has a mirror, the slot (j, i) of the same pair, in the current
    lists, and the packed slots are each pair once, from its lower-index particle (stale mirrors or slots
    would give wrong forces, missing mirrors the same forces at twice the work)."""
    c = sim.contacts
    n = sim.model.particle_count
    offset, count = c.offset.numpy()[:n], c.count.numpy()[:n]
    neighbor, owner, mirror = c.neighbor.numpy(), c.owner.numpy(), c.mirror.numpy()
    used = np.concatenate([np.arange(o, o + k) for o, k in zip(offset, count)])
    assert used.size > n  # several contacts per particle
    m = mirror[used]
    assert np.all(m >= 0)
    assert np.array_equal(owner[m], neighbor[used]) and np.array_equal(neighbor[m], owner[used])
    assert np.array_equal(mirror[m], used)
    packed = c.pair_slots.numpy()
    packed = packed[packed >= 0]
    assert np.array_equal(packed, used[owner[used] < neighbor[used]])


@pytest.mark.parametrize("far", [1e30, np.inf])
def test_a_neighbour_blown_far_away(far):
    """A listed neighbour at 1e30 m or inf (a blown-up state): the centre distance overflows to inf. The slot
    modes' apart branch gives NaN torques there (inf x 0), bitwise alike; the particle mode's inner loop passes over
    the slot as apart, so particle 0's force and torque stay finite. The modes are not made to agree here: testing
    the distance for inf in that loop cost 45 % of the flowing 64-world batch's run on an H100 (RESULTS.md, session
    23), and the health checks stop such a run (the non-finite position, or the scene's bounds)."""
    from simtools import evaluate

    results = []
    for mode in ("particle", "contact", "pair"):
        b = wd.ModelBuilder()
        mat = wd.Material(density=2500.0, young_modulus=1e8, poisson_ratio=0.3, restitution=0.5, friction=0.5,
                          rolling_friction=0.2)
        for x in ((0, 0, 0), (0.0105, 0, 0), (-0.0099, 0, 0)):
            b.add_particle(x, 0.005, mat)
        sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=True), dt=1e-6, force_mode=mode, gravity=(0, 0, 0),
                           health_interval=0)
        x = sim.x.numpy().copy()
        x[1] = (far, 0, 0)
        results.append(evaluate(sim, x, rebuild=False))
    assert np.isfinite(results[0][0][0]).all() and np.isfinite(results[0][1][0]).all()
    assert np.isnan(results[1][1][0]).all()  # particle 0's torque, from its slot to the far neighbour
    f, t = results[1]
    assert bitwise_equal(results[2][0], f) and bitwise_equal(results[2][1], t)


def test_a_neighbour_at_infinity_stops_a_particle_mode_run():
    """The particle mode's finite forces beside a neighbour at inf do not let the run go on: the position is
    caught as non-finite at the next check."""
    b = wd.ModelBuilder()
    for x in ((0, 0, 0), (0.0105, 0, 0)):
        b.add_particle(x, 0.005, wd.Material(density=2500.0, young_modulus=1e8))
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=True), dt=1e-6, force_mode="particle",
                       gravity=(0, 0, 0), health_interval=1)
    sim.step(1)
    x = sim.x.numpy().copy()
    x[1] = (np.inf, 0, 0)
    sim.x.assign(x)
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(1)
    assert info.value.what == "non_finite" and info.value.index == 1


def test_pair_mode_without_mirrors_evaluates_both_directions():
    """With the mirrors cleared (-1) every slot is packed and evaluates its own direction: still bitwise
    the default's results, and still the same after the next rebuild restores the mirrors."""
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    ref = wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode="particle")
    sim = wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode="pair")
    for s in (ref, sim):
        s.step(300)
    sim.contacts.mirror.fill_(-1)
    sim._pack_pair_slots()
    used = int(sim.contacts.count.numpy().sum())
    assert int((sim.contacts.pair_slots.numpy() >= 0).sum()) == used  # every directed slot
    rebuilds = sim.rebuild_count
    sim.step(5)
    ref.step(5)
    assert sim.rebuild_count == rebuilds  # the cleared mirrors were used
    assert_same(ref, sim)
    sim.step(600)
    ref.step(600)
    assert sim.rebuild_count > rebuilds
    assert_mirrors_are_current(sim)
    assert_same(ref, sim)


def test_pair_mode_with_a_one_sided_mirror_stays_exact():
    """A slot whose mirror does not name it back (one side cleared, on 10 touching pairs) is evaluated by
    both sides, each for its own direction, and its partner writes nothing into it: still bitwise the
    default's results."""
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    ref = wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode="particle")
    sim = wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode="pair")
    for s in (ref, sim):
        s.step(300)
    c = sim.contacts
    owner, neighbor, mirror = c.owner.numpy(), c.neighbor.numpy(), c.mirror.numpy()
    packed_before = int((c.pair_slots.numpy() >= 0).sum())
    touching = (c.slot_flags.numpy() & 1) == 1
    high = np.flatnonzero((owner >= 0) & (owner > neighbor) & touching)[:10]  # their partners wrote them
    assert high.size == 10 and np.all(mirror[mirror[high]] == high)
    mirror[high] = -1
    c.mirror.assign(mirror)
    sim._pack_pair_slots()
    assert int((c.pair_slots.numpy() >= 0).sum()) == packed_before + 10  # both sides of those 10 pairs
    rebuilds = sim.rebuild_count
    sim.step(5)
    ref.step(5)
    assert sim.rebuild_count == rebuilds  # the one-sided mirrors were used
    assert_same(ref, sim)


def test_balanced_order_groups_each_tile_by_listed_pairs():
    from warp_dem.kernels import balance

    rng = np.random.default_rng(4)
    n = 2 * balance.TILE + 37  # a partial last tile
    counts = rng.integers(0, balance.BUCKETS + 10, n).astype(np.int32)  # some past the last bucket
    order = wp.zeros(n, dtype=wp.int32, device="cpu")
    histogram = wp.zeros(balance.tile_count(n) * balance.BUCKETS, dtype=wp.int32, device="cpu")
    for _ in range(2):  # the histogram is scratch: a second call on it must give a valid order too
        balance.write_particle_order(wp.array(counts, dtype=wp.int32, device="cpu"), histogram, order, "cpu")
    o = order.numpy()
    assert np.array_equal(np.sort(o), np.arange(n))  # a permutation: every particle exactly once
    for start in range(0, n, balance.TILE):
        tile = o[start:start + balance.TILE]
        assert np.all(tile // balance.TILE == start // balance.TILE)  # particles stay in their tile
        c = np.minimum(counts[tile], balance.BUCKETS - 1)
        assert np.all(np.diff(c) <= 0)  # most listed pairs first


def test_contact_mode_in_the_drawdown_with_moving_mesh_walls(tmp_path):
    from warp_dem.scenes import DrawdownConfig, build_drawdown

    config = DrawdownConfig(coarse_graining=2.5, particle_count=9000, settle_max_time=0.2, settle_min_time=0.1,
                            relax_time=0.01, cache_dir=str(tmp_path), settle_law="hertz")
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    runs = []
    for mode in ("particle", "contact", "balanced", "pair"):
        dd = build_drawdown(config, law, device="cpu", sim_options=dict(force_mode=mode))
        dd.sim.set_wall_velocity(dd.gate, (config.gate_speed, 0.0, 0.0))
        dd.sim.step(1500)
        runs.append(dd.sim)
    assert runs[0].model.wall_count == 12 and runs[0].bridges_formed > 0
    for run in runs[1:]:
        assert_same(runs[0], run)
    assert_mirrors_are_current(runs[3])
    assert runs[2].model.particle_count % 256 and runs[2].model.particle_count > 512  # 3 tiles, the last partial
    assert_order_is_current(runs[2])


def test_auto_force_mode_picks_by_particle_count():
    """"auto": the contact mode for scenes that fill a GPU only partly, the particle mode at block 64 from
    AUTO_PARTICLE_MODE_FROM particles on (a block size asked for is kept); other modes pass through."""
    from warp_dem.simulator import AUTO_PARTICLE_MODE_FROM, resolve_force_mode

    assert resolve_force_mode("auto", AUTO_PARTICLE_MODE_FROM - 1) == ("contact", None)
    assert resolve_force_mode("auto", AUTO_PARTICLE_MODE_FROM) == ("particle", 64)
    assert resolve_force_mode("auto", 10**7, 128) == ("particle", 128)
    assert resolve_force_mode("pair", 10**7) == ("pair", None)
    sim = wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, force_mode="auto")
    assert sim.force_mode == "contact" and sim.contacts.slot_buffers


def spy_on_simulators(monkeypatch, option) -> list:
    """The value of keyword ``option`` (None if not given) of every Simulator constructed from now on."""
    seen = []
    original = wd.Simulator.__init__

    def spy(self, *a, **kw):
        seen.append(kw.get(option))
        original(self, *a, **kw)

    monkeypatch.setattr(wd.Simulator, "__init__", spy)
    return seen


def test_drawdown_scenes_default_to_the_contact_mode(tmp_path, monkeypatch):
    """The scenes' "auto" runs one thread per contact at their size unless sim_options says otherwise (the
    single scene, the batch, and the sweep runner that builds batches)."""
    from warp_dem.scenes import DrawdownConfig, build_drawdown, build_drawdown_batch
    from warp_dem.scenes.batch import drawdown_runner
    from warp_dem.sweep import Case

    config = DrawdownConfig(coarse_graining=2.5, particle_count=600, settle_max_time=0.05, settle_min_time=0.02,
                            relax_time=0.005, cache_dir=str(tmp_path), settle_law="hertz", end_time=0.01,
                            stop_min_time=0.005)
    law = wd.ContactLaw(rolling=True)
    assert build_drawdown(config, law, device="cpu").sim.force_mode == "contact"
    assert build_drawdown(config, law, device="cpu", sim_options=dict(force_mode="particle")).sim.force_mode == \
        "particle"
    assert build_drawdown_batch([config, config], [law, law], device="cpu").sim.force_mode == "contact"
    case = Case(model="hertz", rolling_friction=0.2, preset="quick",
                overrides=dict(particle_count=600, settle_max_time=0.05, settle_min_time=0.02, relax_time=0.005,
                               cache_dir=str(tmp_path), settle_law="hertz", end_time=0.01, stop_min_time=0.005))
    seen = spy_on_simulators(monkeypatch, "force_mode")
    results = drawdown_runner([case], "cpu", {"force_mode": "balanced"})
    assert not isinstance(results[0], Exception), results[0]
    assert seen and set(seen) == {"balanced"}


def test_packings_settle_without_fast_math(tmp_path, monkeypatch):
    """A packing is cached by what shapes it, not by the run's options: fast_math (the only option that
    changes bits) must not reach the settling, so a fast-math run and a default one start from the same
    grains whichever settled the cached packing first (single scenes and batches)."""
    from warp_dem.scenes import DrawdownConfig, build_drawdown, build_drawdown_batch

    config = DrawdownConfig(coarse_graining=2.5, particle_count=600, settle_max_time=0.02, settle_min_time=0.01,
                            relax_time=0.005, cache_dir=str(tmp_path), settle_law="hertz")
    seen = spy_on_simulators(monkeypatch, "fast_math")
    law = wd.ContactLaw(rolling=True)
    assert build_drawdown(config, law, device="cpu", sim_options=dict(fast_math=True)).sim.fast_math
    assert seen == [None, True]  # the settling, then the run
    other = dataclasses.replace(config, seed=config.seed + 1)  # not cached yet: the batch settles it
    seen.clear()
    batch = build_drawdown_batch([other, other], [law, law], device="cpu", sim_options=dict(fast_math=True))
    assert batch.sim.fast_math
    assert seen == [None, True]


@pytest.mark.parametrize("mode", ["contact", "balanced", "pair"])
def test_force_mode_checkpoint_round_trip(tmp_path, mode):
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    ref = wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode=mode)
    ref.step(300)
    path = ref.save(tmp_path / "c.npz")
    ref.step(300)
    loaded = wd.Simulator.load(path, device="cpu")
    assert loaded.force_mode == mode
    if mode == "balanced":
        assert_order_is_current(loaded)
    if mode == "pair":
        assert_mirrors_are_current(loaded)
    loaded.step(300)
    assert_same(ref, loaded)


def test_force_mode_is_validated():
    with pytest.raises(ValueError, match="force_mode"):
        wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, force_mode="pairs")


@pytest.mark.parametrize("value", [1, "yes", None])
def test_fast_math_is_validated(value):
    with pytest.raises(ValueError, match=r"fast_math=.*True or False"):
        wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, fast_math=value)


def test_fast_math_travels_with_the_checkpoint_and_the_cpu_ignores_it(tmp_path):
    """fast_math is a CUDA compile option (approximate division and roots): the CPU build ignores it, so
    there the results are the default's bit for bit; it survives save/load, and an override replaces it."""
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    fast, exact = (wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode="contact", fast_math=f)
                   for f in (True, False))
    for sim in (fast, exact):
        sim.step(200)
    assert_same(fast, exact)
    path = fast.save(tmp_path / "c.npz")
    assert wd.Simulator.load(path, device="cpu").fast_math is True
    assert wd.Simulator.load(path, device="cpu", fast_math=False).fast_math is False


@pytest.mark.parametrize("block_dim", [0, 48, 2048, 64.0, "128"])
def test_force_block_dim_is_validated(block_dim):
    with pytest.raises(ValueError, match=r"force_block_dim=.*multiple of 32 in \[32, 1024\]"):
        wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, force_block_dim=block_dim)


def test_force_block_dim_travels_with_the_checkpoint(tmp_path):
    """The block size is a launch setting: it survives save/load, and an override replaces it."""
    sim = wd.Simulator(settling_box(), wd.ContactLaw(), dt=1.5e-5, force_block_dim=64)
    sim.step(20)
    path = sim.save(tmp_path / "c.npz")
    assert wd.Simulator.load(path, device="cpu").force_block_dim == 64
    assert wd.Simulator.load(path, device="cpu", force_block_dim=None).force_block_dim is None


def test_checkpoint_from_before_the_option_loads_in_either_mode(tmp_path):
    """A checkpoint whose config has no force_mode (written before the option) loads with the default or
    with force_mode="contact" given as an override, and both continue bitwise alike."""
    import json

    import numpy as np

    from warp_dem import checkpoint

    law = wd.ContactLaw(rolling=True)
    sim = wd.Simulator(settling_box(), law, dt=1.5e-5)
    sim.step(200)
    path = sim.save(tmp_path / "new.npz")
    header, arrays = checkpoint.read(path)
    del header["config"]["force_mode"]
    old = tmp_path / "old.npz"
    arrays[checkpoint._META_KEY] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(old, **arrays)
    assert "force_mode" not in checkpoint.read(old)[0]["config"]
    a = wd.Simulator.load(old, device="cpu")
    b = wd.Simulator.load(old, device="cpu", force_mode="contact")
    assert (a.force_mode, b.force_mode) == ("particle", "contact")
    a.step(200)
    b.step(200)
    assert_same(a, b)


@pytest.mark.parametrize("mode", ["particle", "contact", "pair"])
def test_fused_step_boundaries_are_bitwise_the_separate_launches(mode):
    """Within an interval the kick that ends one step and the kick and drift that start the next share a
    launch (in the slot modes the sum pass does both and moves the walls on). One-step intervals never
    fuse; the two runs must agree bit for bit, with a wall moving into the packing (a wall contact that
    read an offset already moved on would differ here) and a sampler breaking the intervals."""
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    sims = [wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode=mode, health_interval=70) for _ in range(2)]
    calls = []
    for sim in sims:
        sim.set_wall_velocity(0, (0.0, 0.0, 0.5))  # the floor rises into the bottom layer
        sim.add_sampler(lambda: calls.append(1), every=45)
    sims[0].step(450)
    for _ in range(450):
        sims[1].step(1)
    assert len(calls) == 20 and sims[0].rebuild_count > 1
    assert np.array_equal(sims[0].wall_offset.numpy(), sims[1].wall_offset.numpy())
    assert sims[0].wall_offset.numpy()[0, 2] > 0.003
    assert np.count_nonzero(sims[0].contacts.wall_wall.numpy() == 0) > 10  # particles on the moving floor
    assert_same(sims[0], sims[1])
    assert sims[0].step_counter.numpy()[0] == sims[1].step_counter.numpy()[0] == 450


@pytest.mark.parametrize("registers", [16, 256, 64.5, "64"])
def test_force_max_registers_is_validated(registers):
    with pytest.raises(ValueError, match=r"force_max_registers=.*integer in \[32, 255\]"):
        wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, force_max_registers=registers)


def test_force_max_registers_builds_capped_kernels_and_travels_with_the_checkpoint(tmp_path):
    sim = wd.Simulator(settling_box(), wd.ContactLaw(rolling=True), dt=1.5e-5, force_max_registers=64)
    assert sim._force_kernels["particle"] is not wd.Simulator(settling_box(), wd.ContactLaw(rolling=True),
                                                               dt=1.5e-5)._force_kernels["particle"]
    sim.step(20)
    path = sim.save(tmp_path / "c.npz")
    assert wd.Simulator.load(path, device="cpu").force_max_registers == 64
    assert wd.Simulator.load(path, device="cpu", force_max_registers=None).force_max_registers is None


def test_force_max_registers_must_fit_a_block():
    """CUDA has 65,536 registers a block: 1024 threads of 128 registers cannot launch."""
    with pytest.raises(ValueError, match=r"force_max_registers=128.*at most 64 with 1024 threads"):
        wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, force_block_dim=1024, force_max_registers=128)
    wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, force_block_dim=1024, force_max_registers=64)


@pytest.mark.parametrize("mode", ["particle", "balanced", "contact", "pair"])
def test_wall_pass_lists_the_particles_at_walls_and_ignores_their_order(mode):
    """The particles with a wall slot in use are listed and flagged after every rebuild: the particle and
    balanced modes' wall pass and the slot modes' pair pass run over the list, the gather and the sum pass
    read the flags. Both must name exactly those particles (one left out would lose its wall force), and
    the list's order (set by atomics on a GPU, ascending on the CPU) must not change a bit of the results."""
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    a, b = (wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode=mode) for _ in range(2))
    for sim in (a, b):
        sim.step(600)
    rebuilds = a.rebuild_count
    while a.rebuild_count == rebuilds:  # to just after a rebuild, so that the next window has none
        for sim in (a, b):
            sim.step(1)
    c = b.contacts
    n = b.model.particle_count
    used = (c.wall_wall.numpy().reshape(n, c.wall_slots) >= 0).any(axis=1)
    count = int(c.wall_particle_count.numpy()[0])
    listed = c.wall_particles.numpy()[:count]
    assert 10 < count < n  # the floor and the side walls hold some particles, not all
    assert np.array_equal(np.sort(listed), np.flatnonzero(used))
    assert np.array_equal(c.wall_mark.numpy(), used.astype(np.int32))
    c.wall_particles.assign(wp.array(np.concatenate([listed[::-1], c.wall_particles.numpy()[count:]]),
                                     dtype=wp.int32))
    rebuilds = b.rebuild_count
    for sim in (a, b):
        sim.step(10)
    assert b.rebuild_count == rebuilds  # the reversed list was used throughout (a rebuild rewrites it)
    assert_same(a, b)


@pytest.mark.parametrize("mode", ["particle", "contact", "pair"])
@pytest.mark.parametrize("law", [wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8)),
                                 wd.ContactLaw(rolling=True)], ids=["elb", "hertz"])
def test_history_restarts_after_separation(law, mode):
    """A listed pair that comes apart has its springs zeroed, and the next touch starts from zero history:
    its force equals that of a pair touching for the first time, bit for bit. With ELB the springs are
    zeroed once, at the first evaluation apart without a bridge (bridge state BRIDGE_CLEARED after it), and
    not rewritten while apart (a value planted in them survives); without bridge state they are rewritten
    every evaluation. Forces of the apart pair must be exactly zero in every mode."""
    from simtools import RADIUS, evaluate, material, pair_scene

    from warp_dem.kernels.cohesion import BRIDGE_CLEARED

    def touching_state(delta):
        d = 2 * RADIUS - delta
        x = np.array([[-d / 2, 0, 0], [d / 2, 0, 0]])
        v = np.array([[0, 0.02, 0.01], [0, -0.02, 0]])  # sliding and spinning: both springs load
        w = np.array([[0, 0, 3.0], [1.0, 0, -3.0]])
        return x, v, w

    def new_sim():
        return wd.Simulator(pair_scene(material(rolling_friction=0.3), gap=-1e-5), law, dt=1e-6, gravity=(0, 0, 0),
                            force_mode=mode, skin=0.5 * RADIUS)

    sim = new_sim()
    c = sim.contacts
    for _ in range(3):
        evaluate(sim, *touching_state(1e-5), rebuild=False)
    assert np.all(np.abs(c.spring.numpy()[:2]).max(axis=1) > 0)
    assert np.all(np.abs(c.roll.numpy()[:2]).max(axis=1) > 0)
    # Apart by 0.3 R (beyond the bridge's rupture distance, inside the skin: still listed).
    d = 2.3 * RADIUS
    apart = np.array([[-d / 2, 0, 0], [d / 2, 0, 0]])
    # With ELB the first evaluation apart is a full one (the bridge was alive: it ruptures there), the
    # next ones take the apart path; without bridge state every one does.
    for k in range(3):
        f, t = evaluate(sim, apart, rebuild=False)
        assert np.all(f == 0) and np.all(t == 0), k
        assert np.all(c.spring.numpy()[:2] == 0) and np.all(c.roll.numpy()[:2] == 0), k
        assert c.count.numpy()[:2].tolist() == [1, 1]
        if law.has_bridges:
            assert c.bridge.numpy()[:2].tolist() == [0 if k == 0 else BRIDGE_CLEARED] * 2, k
    assert sim.bridges_ruptured == (1 if law.has_bridges else 0)
    # No stores while cleared: a planted spring survives an evaluation apart (rewritten without bridge state).
    spring = c.spring.numpy()
    spring[:2] = 1e-9
    c.spring.assign(spring)
    evaluate(sim, apart, rebuild=False)
    assert np.all(c.spring.numpy()[:2] == (1e-9 if law.has_bridges else 0.0))
    c.spring.zero_()
    state = touching_state(2e-5)
    f_again, t_again = evaluate(sim, *state, rebuild=False)
    fresh = new_sim()
    f_first, t_first = evaluate(fresh, *state, rebuild=False)
    assert bitwise_equal(f_again, f_first) and bitwise_equal(t_again, t_first)
    assert bitwise_equal(c.spring.numpy()[:2], fresh.contacts.spring.numpy()[:2])
    assert bitwise_equal(c.roll.numpy()[:2], fresh.contacts.roll.numpy()[:2])
    assert sim.bridges_formed == fresh.bridges_formed + 1 if law.has_bridges else sim.bridges_formed == 0


def test_pair_capacity_past_32_bit_slot_indices_raises():
    """The kernels index contact slots with 32-bit integers: a capacity past that raises before anything is
    allocated, at construction and at growth, instead of wrapping."""
    from warp_dem.contacts import MAX_PAIR_CAPACITY

    with pytest.raises(wd.CapacityError, match="2147483647"):
        wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5, pair_capacity=MAX_PAIR_CAPACITY + 1)
    sim = wd.Simulator(settling_box(), wd.ContactLaw(), dt=1e-5)
    capacity = sim.contacts.capacity
    with pytest.raises(wd.CapacityError, match="32-bit"):
        sim.contacts.grow_pairs(MAX_PAIR_CAPACITY + 1)
    assert sim.contacts.capacity == capacity
