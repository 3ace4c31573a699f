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
    """{(i, j) in model indices: (spring, rolling spring, bridge state)} over every listed directed pair, the
    springs turned into the direction of the model's lower index (the kernels keep them in the direction of
    the lower device index)."""
    c = sim.contacts
    offs, cnt, nb = c.offset.numpy(), c.count.numpy(), c.neighbor.numpy()
    spring, roll, bridge = c.spring.numpy(), c.roll.numpy(), c.bridge.numpy()
    out = {}
    for d in range(sim.model.particle_count):
        for s in range(offs[d], offs[d] + cnt[d]):
            i, j = sim.model_index(d), sim.model_index(nb[s])
            sign = 1 if (d < nb[s]) == (i < j) else -1
            out[(i, j)] = ((sign * spring[s]).tobytes(), (sign * roll[s]).tobytes(), int(bridge[s]))
    return out


def wall_slots_by_particle(sim):
    c = sim.contacts
    k = c.wall_slots
    wall, spring = c.wall_wall.numpy().reshape(-1, k), c.wall_spring.numpy().reshape(-1, k, 3)
    return {sim.model_index(d): (wall[d].tobytes(), spring[d].tobytes()) for d in range(sim.model.particle_count)}


def assert_same_run(a, b):
    for name in FIELDS:
        assert bitwise_equal(getattr(a, name)(), getattr(b, name)()), name
    for name in ("touch_count", "bridge_count", "force_sum"):  # per-particle sums, also right after a re-sort
        assert bitwise_equal(a.to_model_order(getattr(a, name)), b.to_model_order(getattr(b, name))), name
    assert np.array_equal(a.contact_pairs(), b.contact_pairs())
    assert a.live_bridges == b.live_bridges


@pytest.mark.parametrize("mode", ["particle", "contact", "pair", "balanced"])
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
    # Renamed, re-sorted, rebuilt: each pair keeps its springs (turned where its lower index changed) and bridge.
    flipped = sum(1 for i, j in history if (i < j) != (moved.particle_index.tolist().index(i)
                                                       < moved.particle_index.tolist().index(j)))
    assert flipped > 50
    assert history_by_pair(moved) == history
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


def two_material_box(precision):
    """The settling box with every other grain of a second material (another contact angle and liquid
    fraction): particle_material, particle_theta and particle_liquid all vary along the particles."""
    box = settling_box()
    b = wd.ModelBuilder()
    wet = wd.Material(density=2500.0, young_modulus=1e7, poisson_ratio=0.3, restitution=0.2, friction=0.5,
                      rolling_friction=0.2)
    damp = wd.Material(density=2500.0, young_modulus=1e7, poisson_ratio=0.3, restitution=0.2, friction=0.4,
                       rolling_friction=0.1, liquid_fraction=0.02, contact_angle=0.3)
    for k in range(box.particle_count):
        b.add_particles(box.initial_positions[k:k + 1], box.radius_host[k:k + 1], (wet, damp)[k % 2],
                        velocities=box.initial_velocities[k:k + 1])
    for spec in box.walls:
        b.walls.append(spec)
    return b.finalize("cpu", precision=precision)


def test_periodic_reorder_sorts_and_follows_the_plain_run():
    """Re-sorted every 100 steps, a float64 run follows the plain one to rounding over 600 steps.

    In float64 the re-sorts' other summation order moves velocities by ~1e-16 m/s per step, and the colliding
    grains amplify that to ~1e-12 m/s here (measured: below 1e-11); a contact, history or per-particle
    parameter misplaced, or a spring left pointing the wrong way, changes them by 1e-4 to 1e-1 m/s. Tolerance
    1e-9 m/s (speeds up to 0.9 m/s) sits between. Two materials make every per-particle parameter vary.
    """
    box = two_material_box("float64")
    plain = wd.Simulator(box, LAW, dt=1.5e-5)
    sorted_sim = wd.Simulator(box, LAW, dt=1.5e-5, reorder_interval=100)
    assert sorted_sim.model is not box and sorted_sim.model.particle_radius is not box.particle_radius
    plain.step(650)
    sorted_sim.step(130)  # re-sorts at 100, ..., 600, whatever the step() calls
    sorted_sim.step(520)
    assert not np.array_equal(sorted_sim.particle_index, np.arange(box.particle_count))
    assert np.array_equal(box.particle_radius.numpy(), box.radius_host)  # the model untouched
    assert np.max(np.abs(sorted_sim.velocities() - plain.velocities())) < 1e-9
    assert np.max(np.abs(sorted_sim.angular_velocities() - plain.angular_velocities())) < 1e-6  # w up to 1e3
    assert np.array_equal(sorted_sim.to_model_order(sorted_sim.touch_count), plain.touch_count.numpy())
    assert np.array_equal(sorted_sim.to_model_order(sorted_sim.bridge_count), plain.bridge_count.numpy())
    assert sorted_sim.bridges_formed == plain.bridges_formed and sorted_sim.live_bridges == plain.live_bridges
    # After a re-sort the device order is the Z-order of the positions.
    sorted_sim.reorder()
    keys = morton_keys(sorted_sim.x.numpy(), sorted_sim.reorder_cell_size, box.initial_positions.min(axis=0))
    assert np.all(np.diff(keys.astype(np.float64)) >= 0)


def test_reorder_interval_cuts_the_intervals():
    """Re-sorts fall on the multiples of reorder_interval whatever the step() calls; monitors (frame writers)
    then still run every check_interval steps once the steps are aligned."""
    sim = wd.Simulator(settling_box(), LAW, dt=1.5e-5, check_interval=50, reorder_interval=100)
    calls, ends = [], []
    real = sim.reorder
    sim.reorder = lambda order=None: (calls.append(sim.step_count), real(order))
    sim.monitors.append(lambda s: ends.append(s.step_count))
    sim.step(30)
    sim.step(270)
    assert calls == [100, 200, 300]
    assert ends == [30, 80, 100, 150, 200, 250, 300]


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
    with pytest.raises(wd.SimulationUnstable, match=f"particle {culprit} left the scene bounds .* by ") as err:
        sim.step(200)
    assert err.value.index == culprit


def test_bad_orders_and_intervals_are_refused():
    with pytest.raises(ValueError, match="reorder_interval"):
        wd.Simulator(settling_box(), LAW, dt=1.5e-5, reorder_interval=-1)
    with pytest.raises(ValueError, match="reorder_interval=70 .* multiple of check_interval=50"):
        wd.Simulator(settling_box(), LAW, dt=1.5e-5, reorder_interval=70)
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


def test_a_reordered_model_and_state_read_in_the_model_order(tmp_path):
    """What a re-sort leaves in device order reads back in the model's order wherever it is handed out."""
    box = two_material_box("float32")
    sim = wd.Simulator(box, LAW, dt=1.5e-5)
    plain = wd.Simulator(box, LAW, dt=1.5e-5)
    for s in (sim, plain):
        s.step(300)
    assert np.count_nonzero(plain.x_carry.numpy()) > 100  # float32 position remainders in use
    perm = np.random.default_rng(3).permutation(box.particle_count)
    sim.reorder(perm)
    plain._rebuild()
    # The float32 remainder of each position follows its particle (one left behind moves it by ~1e-8 m).
    assert bitwise_equal(sim.to_model_order(sim.x_carry), plain.x_carry.numpy())
    # The simulator's own model copy says its device order; a simulator built on it starts in the model's order.
    assert np.array_equal(sim.model.device_order, perm) and box.device_order is None
    again, fresh = wd.Simulator(sim.model, LAW, dt=1.5e-5), wd.Simulator(box, LAW, dt=1.5e-5)
    assert np.array_equal(again.model.particle_radius.numpy(), box.particle_radius.numpy())
    for s in (again, fresh):
        s.step(100)
    assert_same_run(again, fresh)
    # Exports: the contact numbers of a frame are per model particle.
    assert np.array_equal(wd.io.capture_frame(sim)["contact_number"], wd.io.capture_frame(plain)["contact_number"])
    # A host copy is a copy, also while the order is the identity (numpy() of a CPU array is a live view).
    snapshot = fresh.to_model_order(fresh.x)
    before = snapshot.copy()
    fresh.step(20)
    assert np.array_equal(snapshot, before)
    # A checkpoint of the re-sorted run restores each grain's own contact angle and liquid (two materials).
    path = sim.save(tmp_path / "sorted.npz")
    loaded = wd.Simulator.load(path, device="cpu")
    for s in (loaded, sim):
        assert bitwise_equal(s.to_model_order(s.particle_theta), plain.particle_theta.numpy())
        assert bitwise_equal(s.to_model_order(s.particle_liquid), plain.particle_liquid.numpy())
    for s in (loaded, sim, plain):
        s.step(200)
    assert_same_run(loaded, sim)


def test_an_overlap_failure_names_both_grains_by_model_index():
    box = settling_box()
    sim = wd.Simulator(box, LAW, dt=1.5e-5, health_interval=1, check_interval=20)
    sim.step(20)
    sim.reorder(np.random.default_rng(4).permutation(box.particle_count))
    x = sim.x.numpy()
    upper, lower = 39, 38  # a column's top two grains (the lattice's z runs fastest)
    d_upper, d_lower = (int(np.flatnonzero(sim.particle_index == k)[0]) for k in (upper, lower))
    assert abs(d_upper - d_lower) != 1
    x[d_upper] = x[d_lower] + (0.0, 0.0, 0.5 * box.radius_host[lower] + 0.5 * box.radius_host[upper])
    sim.x.assign(x)
    with pytest.raises(wd.SimulationUnstable, match=r"particle 3[89] overlaps particle 3[89] by") as err:
        sim.step(20)
    assert err.value.what == "overlap" and err.value.index in (upper, lower)
    with pytest.raises(ValueError, match="device_index"):
        sim.model_index(-2)  # a wall's code, not a particle
