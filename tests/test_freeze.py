"""Frozen worlds (Simulator.freeze_world): a frozen world stays exactly as it was, the others run on bit for bit
as if nothing were frozen, and a thawed world goes on as if no time had passed for it (CPU)."""

import numpy as np
import pytest
from simtools import bitwise_equal
from test_checkpoint import _write, scene

import warp_dem as wd
from warp_dem import checkpoint as ck

MODES = ("particle", "contact", "pair", "balanced")
PER_PARTICLE = ("x", "v", "w", "force", "torque", "x_carry", "touch_count", "bridge_count", "force_sum")


def world_state(sim, world):
    """The per-particle state and wall-slot history of ``world``'s particles (device order: no re-sort here)."""
    rows = np.flatnonzero(sim.model.world_host == world)
    c, slots = sim.contacts, sim.contacts.wall_slots
    out = {name: getattr(sim, name).numpy()[rows].copy() for name in PER_PARTICLE}
    for name in ("wall_wall", "wall_spring", "wall_roll"):
        out[name] = getattr(c, name).numpy().reshape(sim.model.particle_count, slots, -1)[rows].copy()
    # Each particle's list with its history (the lists' places in the buffers move as other worlds' change).
    offset, count = c.offset.numpy(), c.count.numpy()
    for name in ("neighbor", "spring", "roll", "bridge"):
        a = getattr(c, name).numpy()
        if a.shape[0] > 1:  # a one-element placeholder: the law has no such term
            out["contact_" + name] = np.concatenate([a[offset[i]:offset[i] + count[i]] for i in rows])
    return out


def assert_same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert bitwise_equal(a[name], b[name]), name


@pytest.mark.parametrize("mode", MODES)
def test_a_frozen_world_stays_and_the_other_runs_on_bitwise(tmp_path, mode):
    """Freeze world 0 of two (same space, the gate moving through both, per-world cohesion): over 600 steps
    with rebuilds its particles and wall histories keep every bit, and world 1 equals a run with none frozen."""
    ref = scene(force_mode=mode)
    ref.step(1500)  # particles of both worlds at walls by then
    sim = wd.Simulator.load(ref.save(tmp_path / "at1500.npz"))
    sim.freeze_world(0)
    assert sim.frozen_worlds == (0,)
    before = world_state(sim, 0)
    rebuilds = sim.rebuild_count
    for s in (ref, sim):
        s.step(600)
    assert sim.rebuild_count > rebuilds  # world 1 and the gate moved on through rebuilds
    assert_same(world_state(sim, 0), before)
    moved = world_state(ref, 0)
    # The test would see a world that kept moving, and one whose wall slots changed (the gate moved on).
    assert not bitwise_equal(moved["x"], before["x"])
    assert not bitwise_equal(moved["wall_wall"], before["wall_wall"])
    assert_same(world_state(sim, 1), world_state(ref, 1))
    # Particle 0 is in the frozen world: the device's step count still counts every step.
    assert int(sim.step_counter.numpy()[0]) == int(ref.step_counter.numpy()[0])


@pytest.mark.parametrize("mode", ["particle", "contact"])
def test_a_thawed_world_goes_on_as_if_no_time_had_passed(mode):
    """With no wall moving, world 1 frozen for 300 steps and thawed is, 400 steps later, world 1 of a run that
    took only those 400 (apart pairs add nothing, so the other lists the frozen spell's rebuilds gave do not
    show), and world 0 is that run's after 700 steps."""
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
