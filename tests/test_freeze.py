"""Frozen worlds (Simulator.freeze_world): a frozen world stays exactly as it was, the others run on bit for bit
as if nothing were frozen, and a thawed world goes on as if no time had passed for it (CPU)."""

import numpy as np
import pytest
from simtools import bitwise_equal
from test_checkpoint import _write, scene

import warp_dem as wd
from warp_dem import checkpoint as ck
from warp_dem.kernels.cohesion import BRIDGE_ALIVE

MODES = ("particle", "contact", "pair", "balanced")
PER_PARTICLE = ("x", "v", "w", "force", "torque", "x_carry", "touch_count", "bridge_count", "force_sum")


def grains_on_the_gate(law, precision="float32", force_mode="particle"):
    """The checkpoint tests' two worlds, lowered so that grains of both press on the sliding gate when frozen."""
    return scene(law, precision=precision, lift=0.001, gate_height=0.0018, force_mode=force_mode)


def world_state(sim, world):
    """The state of ``world``'s particles in the model's order: per-particle arrays, wall slots with their
    history, and each particle's pairs with a history (touching or bridged: the lists also hold apart pairs,
    which add nothing and come and go with the rebuilds' timing)."""
    n, c = sim.model.particle_count, sim.contacts
    rows = np.flatnonzero(sim.model.world_host[sim.particle_index] == world)  # device rows, in model order
    rows = rows[np.argsort(sim.particle_index[rows])]
    out = {name: getattr(sim, name).numpy()[rows] for name in PER_PARTICLE if getattr(sim, name).shape[0] == n}
    for name in ("wall_wall", "wall_spring", "wall_roll", "wall_bridge"):
        a = getattr(c, name).numpy()
        if a.shape[0] == n * c.wall_slots:
            out[name] = a.reshape(n, c.wall_slots, -1)[rows]
    offset, count = c.offset.numpy(), c.count.numpy()
    history = {name: getattr(c, name).numpy() for name in ("spring", "roll", "bridge")
               if getattr(c, name).shape[0] > 1}  # a one-element placeholder: the law has no such term
    neighbor = sim.particle_index[c.neighbor.numpy()]  # model indices: a re-sort renames the device ones
    pairs = []
    for i in rows:
        seg = slice(offset[i], offset[i] + count[i])
        kept = np.zeros(count[i], dtype=bool)
        for name, a in history.items():
            if name == "bridge":  # BRIDGE_CLEARED marks an apart pair whose history is zero: no history
                kept |= a[seg] == BRIDGE_ALIVE
            else:
                kept |= np.any(a[seg] != 0, axis=1)
        # A pair's springs are kept for its lower index (turned by a re-sort that swaps which is lower): read
        # them for the lower model index.
        j = c.neighbor.numpy()[seg][kept]
        turn = np.where((i < j) == (sim.particle_index[i] < sim.particle_index[j]), 1, -1)
        values = [a[seg][kept] * (turn[:, None] if name != "bridge" else 1) for name, a in history.items()]
        order = np.argsort(neighbor[seg][kept])  # the lists' order is the device's
        pairs.append((sim.particle_index[i], neighbor[seg][kept][order], *(v[order] for v in values)))
    out["pairs"] = pairs
    return out


def assert_same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        if name == "pairs":
            assert len(a[name]) == len(b[name])
            for pa, pb in zip(a[name], b[name]):
                assert all(bitwise_equal(u, v) for u, v in zip(pa, pb)), f"pairs of particle {pa[0]}"
        else:
            assert bitwise_equal(a[name], b[name]), name


LAWS = {"elb-float32": (wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8)), "float32"),
        "sjkr-float64": (wd.ContactLaw(rolling=True, cohesion=wd.SJKR(5e5)), "float64")}


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", LAWS)
def test_a_frozen_world_stays_and_the_other_runs_on_bitwise(tmp_path, mode, case):
    """Freeze world 0 of two (same space, per-world cohesion, the gate sliding under grains of both): over 600
    steps with rebuilds its particles, wall contacts and pair histories keep every bit, and world 1 equals a
    run with none frozen."""
    law, precision = LAWS[case]
    ref = grains_on_the_gate(law, precision, mode)
    ref.step(1500)
    sim = wd.Simulator.load(ref.save(tmp_path / "at1500.npz"))
    sim.freeze_world(0)
    assert sim.frozen_worlds == (0,)
    before = world_state(sim, 0)
    assert np.any(before["wall_spring"] != 0) and any(p[1].size for p in before["pairs"])  # things to keep
    rebuilds = sim.rebuild_count
    for s in (ref, sim):
        s.step(600)
    assert sim.rebuild_count > rebuilds  # world 1 and the gate moved on through rebuilds
    assert_same(world_state(sim, 0), before)
    moved = world_state(ref, 0)
    # The test would see a world that kept moving, and one whose wall contacts went on (the gate slid on).
    assert not bitwise_equal(moved["x"], before["x"])
    assert not bitwise_equal(moved["wall_spring"], before["wall_spring"])
    assert_same(world_state(sim, 1), world_state(ref, 1))
    # Particle 0 is in the frozen world: the device's step count still counts every step.
    assert int(sim.step_counter.numpy()[0]) == int(ref.step_counter.numpy()[0])


def test_a_frozen_world_stays_through_resorts(tmp_path):
    law, _ = LAWS["elb-float32"]
    ref = grains_on_the_gate(law, force_mode="contact")
    ref.step(1500)
    sim = wd.Simulator.load(ref.save(tmp_path / "at1500.npz"))
    sim.freeze_world(0)
    before = world_state(sim, 0)
    for _ in range(3):
        for s in (ref, sim):
            s.step(150)
            s.reorder()
    assert not np.array_equal(sim.particle_index, np.arange(sim.model.particle_count))
    assert_same(world_state(sim, 0), before)
    assert_same(world_state(sim, 1), world_state(ref, 1))


def sphere_a_world_over_a_rising_floor(floor_height, speed, **sim_kw):
    """Two worlds of one 5 mm sphere each at z = 20 mm, without gravity, over a plane floor at ``floor_height``
    [m] rising at ``speed`` [m/s]."""
    b = wd.ModelBuilder()
    for _ in range(2):
        b.begin_world()
        b.add_particles(np.array([[0.0, 0.0, 0.02]]), np.array([0.005]), wd.Material())
    b.add_plane((0, 0, floor_height), (0, 0, 1), wd.Material(), velocity=(0, 0, speed), name="floor")
    return wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5, gravity=(0, 0, 0), skin=0.001,
                        time_step_check="off", **sim_kw)


@pytest.mark.parametrize("mode", ["particle", "contact"])
def test_a_thawed_world_goes_on_as_if_no_time_had_passed(mode):
    """With no wall moving, world 1 frozen for 300 steps and thawed is, 400 steps later, world 1 of a run that
    took only those 400, and world 0 is that run's after 700 steps."""
    def still_scene():
        s = scene(force_mode=mode)
        s.set_wall_velocity(1, (0.0, 0.0, 0.0))
        return s

    ref, sim = still_scene(), still_scene()
    sim.step(100)
    ref.step(100)
    sim.freeze_world(1)
    sim.step(300)
    sim.freeze_world(1, frozen=False)
    assert sim.frozen_worlds == ()
    sim.step(400)
    ref.step(400)
    assert_same(world_state(sim, 1), world_state(ref, 1))
    ref.step(300)
    assert_same(world_state(sim, 0), world_state(ref, 0))


def test_a_thawed_world_meets_a_wall_that_came_near_while_it_was_frozen():
    """A floor rises to 0.1 mm below two spheres (one a world) while world 1 is frozen, then both drift down
    onto it: the thaw's rebuild gives world 1 the floor's slot at once, so both land alike (without it, world 1
    sank half the skin into the floor before the next rebuild and was thrown off at 1.8 m/s)."""
    sim = sphere_a_world_over_a_rising_floor(0.0, 1.0, energy_factor=None)
    sim.freeze_world(1)
    sim.step(1490)  # the floor at 14.9 mm, the spheres' undersides at 15 mm
    sim.set_wall_velocity(0, (0.0, 0.0, 0.0))
    sim.freeze_world(1, frozen=False)
    sim.v.assign(np.array([[0.0, 0.0, -0.02]] * 2, dtype=np.float32))
    lowest = np.full(2, np.inf)
    for _ in range(100):
        sim.step(10)
        lowest = np.minimum(lowest, sim.positions()[:, 2])
    assert bitwise_equal(sim.positions()[0], sim.positions()[1])
    assert bitwise_equal(sim.velocities()[0], sim.velocities()[1])
    assert lowest[1] > 0.0149 + 0.005 - 1e-5  # an overlap of microns, not the skin's 0.5 mm


def test_health_checks_pass_over_a_wall_moving_into_a_frozen_world():
    """A frozen particle feels no wall, so a wall moving into it is no overlap or energy of its state: the
    run goes on (with the walls counted, the energy check stopped it within 150 steps)."""
    sim = sphere_a_world_over_a_rising_floor(0.0145, 0.5, health_interval=10)
    sim.freeze_world(1)
    sim.step(2000)  # the floor 9.5 mm into the frozen sphere; world 0's sphere is pushed ahead of it
    z = sim.positions()[:, 2]
    assert z[1] == float(np.float32(0.02)) and z[0] > 0.025


def test_freezing_is_checked_and_kept_by_checkpoints(tmp_path):
    run = scene()
    with pytest.raises(ValueError, match=r"world=2 .*\[0, 1\]"):
        run.freeze_world(2)
    with pytest.raises(ValueError, match=r"world=-1 "):
        run.freeze_world(-1)
    with pytest.raises(ValueError, match=r"frozen=1 .*True or False"):
        run.freeze_world(0, frozen=1)
    b = wd.ModelBuilder()
    b.add_particles(np.array([[0.0, 0.0, 0.01]]), np.array([0.005]), wd.Material())
    alone = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5)
    with pytest.raises(ValueError, match="model of several worlds"):
        alone.freeze_world(0)
    assert alone.frozen_worlds == () and alone.world_frozen.shape == (0,)
    run.step(100)
    run.freeze_world(1)
    path = run.save(tmp_path / "f.npz")
    loaded = wd.Simulator.load(path)
    assert loaded.frozen_worlds == (1,)
    loaded.step(200)
    run.step(200)
    assert_same(world_state(loaded, 1), world_state(run, 1))
    assert_same(world_state(loaded, 0), world_state(run, 0))
    # A checkpoint written before frozen worlds existed loads with none frozen.
    header, arrays = ck.read(path)
    del arrays["state/world_frozen"]
    del header["manifest"]["state/world_frozen"]
    header["checksum"] = ck._checksum(arrays)
    _write(tmp_path / "old.npz", header, arrays)
    assert wd.Simulator.load(tmp_path / "old.npz").frozen_worlds == ()
