"""Simulator.reorder: the particles re-sorted on the device (state, contact history, wall slots moved).

A permutation of the data is exact, so a re-sort and its inverse must leave every bit of a run unchanged, and
each contact must keep its history through a re-sort. A run that re-sorts sums each particle's contacts in
another order, so it matches a plain run only to rounding (the tolerance there is stated per test).
"""

import numpy as np
import pytest
from simtools import bitwise_equal
from test_determinism import settling_box

import warp_dem as wd
from warp_dem.ordering import morton_keys

LAW = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
FIELDS = ("positions", "velocities", "angular_velocities", "forces", "torques")


def history_by_pair(sim):
    """{(i, j) in model indices: (spring, rolling spring, bridge state)} over every listed directed pair."""
    c = sim.contacts
    offs, cnt, nb = c.offset.numpy(), c.count.numpy(), c.neighbor.numpy()
    spring, roll, bridge = c.spring.numpy(), c.roll.numpy(), c.bridge.numpy()
    out = {}
    for d in range(sim.model.particle_count):
        for s in range(offs[d], offs[d] + cnt[d]):
            key = (sim.model_index(d), sim.model_index(nb[s]))
            out[key] = (spring[s].tobytes(), roll[s].tobytes(), int(bridge[s]))
    return out


def wall_slots_by_particle(sim):
    c = sim.contacts
    k = c.wall_slots
    wall, spring = c.wall_wall.numpy().reshape(-1, k), c.wall_spring.numpy().reshape(-1, k, 3)
    return {sim.model_index(d): (wall[d].tobytes(), spring[d].tobytes()) for d in range(sim.model.particle_count)}


def assert_same_run(a, b):
    for name in FIELDS:
        assert bitwise_equal(getattr(a, name)(), getattr(b, name)()), name
    assert np.array_equal(a.contact_pairs(), b.contact_pairs())
    assert a.live_bridges == b.live_bridges


@pytest.mark.parametrize("mode", ["particle", "contact"])
def test_reorder_keeps_every_contact_history_and_its_inverse_is_exact(mode):
    plain = wd.Simulator(settling_box(), LAW, dt=1.5e-5, force_mode=mode)
    moved = wd.Simulator(settling_box(), LAW, dt=1.5e-5, force_mode=mode)
    for sim in (plain, moved):
        sim.step(600)
    plain._rebuild()
    history, walls = history_by_pair(plain), wall_slots_by_particle(plain)
    assert sum(1 for h in history.values() if h[2] == 1) > 50 and any(w[0] != walls[0][0] for w in walls.values())
    n = plain.model.particle_count
    perm = np.random.default_rng(5).permutation(n)
    moved.reorder(perm)
    # The re-sort ends in a rebuild, which lists the skin shell anew; the same rebuild in the plain run keeps the
    # lists comparable (forces do not depend on when lists are rebuilt).
    plain._rebuild()
    assert np.array_equal(moved.particle_index, perm)
    assert_same_run(plain, moved)  # the host accessors keep the model's order
    assert history_by_pair(moved) == history  # renamed, re-sorted, rebuilt: each pair keeps its springs, bridge
    assert wall_slots_by_particle(moved) == walls
    nb, offs, cnt = (getattr(moved.contacts, k).numpy() for k in ("neighbor", "offset", "count"))
    assert all(np.all(np.diff(nb[o:o + k]) > 0) for o, k in zip(offs, cnt))  # lists sorted by the new index
    assert np.array_equal(moved.model.particle_radius.numpy(), plain.model.radius_host[perm].astype(np.float32))
    moved.reorder(np.argsort(moved.particle_index))  # back to the model's order
    plain._rebuild()
    assert np.array_equal(moved.particle_index, np.arange(n))
    for sim in (plain, moved):
        sim.step(600)
    assert_same_run(plain, moved)


def test_periodic_reorder_sorts_and_follows_the_plain_run():
    """Every 100 steps the device order is the Z-order; the physics is that of a run without re-sorts.

    Tolerance: velocities within 1e-6 m/s (speeds up to 0.9 m/s) and positions within 1e-8 m after 300 steps.
    A re-sort changes only the order in which each particle's contact terms are summed (float32 rounding,
    measured: 6e-8 m/s); a lost or misplaced contact or history would change velocities by far more. Over
    longer runs the colliding grains amplify the rounding differences chaotically (1e-3 m/s after 900 steps,
    as does any last-bit change), so the comparison is short.
    """
    box = settling_box()
    plain = wd.Simulator(box, LAW, dt=1.5e-5)
    sorted_sim = wd.Simulator(box, LAW, dt=1.5e-5, reorder_interval=100)
    assert sorted_sim.model is not box and sorted_sim.model.particle_radius is not box.particle_radius
    plain.step(300)
    sorted_sim.step(130)  # re-sorts at 100, 200 and 300, whatever the step() calls
    sorted_sim.step(170)
    assert not np.array_equal(sorted_sim.particle_index, np.arange(box.particle_count))
    assert np.array_equal(box.particle_radius.numpy(), box.radius_host.astype(np.float32))  # the model untouched
    assert np.max(np.abs(sorted_sim.velocities() - plain.velocities())) < 1e-6
    assert np.max(np.abs(sorted_sim.positions() - plain.positions())) < 1e-8
    assert sorted_sim.bridges_formed == plain.bridges_formed and sorted_sim.live_bridges == plain.live_bridges
    # The device order is the Z-order of the positions at step 300, when it was taken.
    keys = morton_keys(sorted_sim.x.numpy(), sorted_sim.reorder_cell_size, box.initial_positions.min(axis=0))
    assert np.all(np.diff(keys.astype(np.float64)) >= 0)


def test_reorder_interval_cuts_the_intervals():
    sim = wd.Simulator(settling_box(), LAW, dt=1.5e-5, check_interval=50, reorder_interval=70)
    calls = []
    real = sim.reorder
    sim.reorder = lambda order=None: (calls.append(sim.step_count), real(order))
    sim.step(40)
    sim.step(180)
    assert calls == [70, 140, 210]


def test_checkpoint_of_a_reordered_run_continues_bitwise(tmp_path):
    ref = wd.Simulator(settling_box(), LAW, dt=1.5e-5, reorder_interval=100)
    ref.step(250)
    path = ref.save(tmp_path / "sorted.npz")
    loaded = wd.Simulator.load(path, device="cpu")
    assert np.array_equal(loaded.particle_index, ref.particle_index)
    fresh = wd.Simulator(settling_box(), LAW, dt=1.5e-5, reorder_interval=100)  # never re-sorted
    fresh.load_state(path)
    for sim in (ref, loaded, fresh):
        sim.step(300)
    assert_same_run(ref, loaded)
    assert_same_run(ref, fresh)


def test_failure_names_the_model_index():
    box = settling_box()
    sim = wd.Simulator(box, LAW, dt=1.5e-5, bounds=((-0.01, -0.01, -0.01), (0.075, 0.075, 0.2)))
    sim.reorder(np.random.default_rng(2).permutation(box.particle_count))
    v = sim.v.numpy()
    culprit = 39  # a grain of the top layer: nothing above it
    device_index = int(np.flatnonzero(sim.particle_index == culprit)[0])
    assert device_index != culprit
    v[device_index] = (0.0, 0.0, 400.0)
    sim.v.assign(v)
    with pytest.raises(wd.SimulationUnstable, match=f"particle {culprit} at .* left the scene bounds") as err:
        sim.step(200)
    assert err.value.index == culprit


def test_bad_orders_and_intervals_are_refused():
    with pytest.raises(ValueError, match="reorder_interval"):
        wd.Simulator(settling_box(), LAW, dt=1.5e-5, reorder_interval=-1)
    with pytest.raises(ValueError, match="reorder_cell_size"):
        wd.Simulator(settling_box(), LAW, dt=1.5e-5, reorder_cell_size=0.0)
    sim = wd.Simulator(settling_box(), LAW, dt=1.5e-5)
    n = sim.model.particle_count
    with pytest.raises(ValueError, match="order=.*permutation of 0"):
        sim.reorder(np.zeros(n, dtype=int))
    b = wd.ModelBuilder()
    mat = wd.Material(density=2500.0, young_modulus=1e7, poisson_ratio=0.3, restitution=0.5, friction=0.5)
    b.add_particles(np.array([[0.0, 0.0, 0.01], [0.05, 0.0, 0.01]]), np.full(2, 0.005), mat)
    b.begin_world()
    b.add_particles(np.array([[0.0, 0.0, 0.01]]), np.full(1, 0.005), mat)
    two_worlds = wd.Simulator(b.finalize("cpu"), LAW, dt=1e-5)
    with pytest.raises(ValueError, match="keeps each world's index range"):
        two_worlds.reorder(np.array([2, 1, 0]))
