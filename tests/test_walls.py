"""Walls: mesh and rectangle walls equal planes and each other, rigid walls, moving walls, friction and
restitution of the wall material."""

import math
import warnings

import numpy as np
import pytest
import reference as ref
from simtools import RADIUS, bitwise_equal, contact_duration, evaluate, material, plane_scene, run_impact

import warp_dem as wd

E, NU, RHO, G = 3e8, 0.3, 2750.0, 9.81
NO_GRAVITY = (0.0, 0.0, 0.0)


def plane_gap(x):
    return float(x[0, 2] - RADIUS)


def sphere_run(mesh, *, velocity, omega=(0, 0, 0), mat=None, wall_mat=None, dt=1e-5, steps=1000, gravity=True,
               gap=1e-5):
    mat = mat or material(restitution=0.5, friction=0.4, rolling_friction=0.1)
    model = plane_scene(mat, wall_mat, gap=gap, velocity=velocity, omega=omega, mesh=mesh)
    sim = wd.Simulator(model, wd.ContactLaw(rolling=True), dt=dt, gravity=(0, 0, -G) if gravity else NO_GRAVITY)
    sim.step(steps)
    return sim


@pytest.mark.parametrize("mesh", [False, True])
@pytest.mark.parametrize("wall_modulus", [2e8, math.inf])
def test_wall_evaluations_match_reference(wall_modulus, mesh):
    """Forces and torques of six successive particle-wall evaluations equal reference.contact_step with the
    wall as body b of infinite radius and mass: Hertz and damping with the wall's E*, the tangential spring
    with G* (a rigid wall's included), its damping and Coulomb cut, the EPSD2 rolling spring and limit, the
    wall material's e, mu and mu_r, history carried. float64: the 1e-9 tolerance of the pair version
    (reordered arithmetic only), far below any wrong factor, sign or lost history."""
    rng = np.random.default_rng(11)
    mat = material(restitution=0.3, friction=0.4, rolling_friction=0.2)
    wall_mat = material(young_modulus=wall_modulus, poisson_ratio=0.25, restitution=0.5, friction=0.35,
                        rolling_friction=0.1)
    es, gs = ref.e_star(E, NU, wall_modulus, 0.25), ref.g_star(E, NU, wall_modulus, 0.25)
    sim = wd.Simulator(plane_scene(mat, wall_mat, gap=-1e-5, mesh=mesh, precision="float64"),
                       wd.ContactLaw(rolling=True), dt=1e-5, gravity=NO_GRAVITY)
    m = ref.sphere_mass(RADIUS, RHO)
    spring = roll = None
    sliding = []
    for _ in range(6):
        delta = 10 ** rng.uniform(-6.0, -4.5)
        x = np.array([[0.01 * rng.uniform(-1, 1), 0.01 * rng.uniform(-1, 1), RADIUS - delta]])
        v = rng.normal(scale=rng.choice([1e-3, 0.3]), size=(1, 3))
        w = rng.normal(scale=30.0, size=(1, 3))
        f, tq = evaluate(sim, x, v, w)
        f_a, t_a, _, spring, roll, slid = ref.contact_step(
            x[0], [x[0, 0], x[0, 1], 0.0], v[0], np.zeros(3), w[0], np.zeros(3), RADIUS, math.inf, m, math.inf,
            es, gs, 0.5, 0.35, 0.1, sim.dt, spring=spring, roll=roll)
        sliding.append(slid)
        np.testing.assert_allclose(f[0], f_a, rtol=0, atol=1e-9 * np.linalg.norm(f_a))
        np.testing.assert_allclose(tq[0], t_a, rtol=0, atol=1e-9 * np.linalg.norm(t_a))
    assert any(sliding) and not all(sliding)  # both branches of the tangential law


@pytest.mark.parametrize("wall", ["mesh", "rect"])
@pytest.mark.parametrize("case", ["bounce", "slide"])
def test_mesh_wall_equals_plane(case, wall):
    """A sphere on a flat two-triangle mesh, or on a rectangle wall, behaves as on the equivalent plane."""
    if case == "bounce":
        kw = dict(velocity=(0.0, 0.0, -0.5), dt=2e-6, steps=600, gravity=False)
    else:
        kw = dict(velocity=(0.3, 0.1, 0.0), omega=(0, 0, 5.0), gap=-1e-6, dt=2e-5, steps=1500)
    plane = sphere_run(False, **kw)
    mesh = sphere_run(True if wall == "mesh" else "rect", **kw)
    if wall == "rect":
        # Inside the rectangle the distance is the plane's dot product with the same unit normal (the
        # in-plane terms are multiplied by exact zeros): the same bits.
        assert bitwise_equal(mesh.velocities(), plane.velocities())
        assert bitwise_equal(mesh.positions(), plane.positions())
    # Inside a face the mesh distance is the projection onto the face plane, the same arithmetic
    # as the plane's signed distance (measured: bit-identical here). 1e-7 of the speed fails for
    # the float32 barycentric closest point (which tilted the normal: 2e-5 measured before the fix
    # in kernels/walls.py), a wrong normal or a lost contact history.
    scale = np.abs(plane.velocities()).max()
    np.testing.assert_allclose(mesh.velocities(), plane.velocities(), rtol=0, atol=1e-7 * scale)
    np.testing.assert_allclose(mesh.angular_velocities(), plane.angular_velocities(), rtol=0,
                               atol=1e-7 * np.abs(plane.angular_velocities()).max() + 1e-12)
    np.testing.assert_allclose(mesh.positions(), plane.positions(), rtol=0, atol=1e-10)
    if case == "bounce":
        assert plane.velocities()[0, 2] == pytest.approx(0.25, rel=6e-3)  # e = 0.5 rebound (first order in dt)
    else:
        assert plane.velocities()[0, 0] < 0.3  # friction acted


def test_rigid_wall():
    """young_modulus = inf: E* = E_p/(1 - nu_p^2), and the impact matches closed-form Hertz."""
    rigid = material(young_modulus=math.inf, restitution=1.0, friction=0.0)
    mat = material(restitution=1.0, friction=0.0)
    m = ref.sphere_mass(RADIUS, RHO)
    es = ref.e_star(E, NU, math.inf, 0.3)
    assert es == pytest.approx(E / (1 - NU**2))
    t_c = ref.hertz_contact_time(m, RADIUS, es, 1.0)
    dt = t_c / 200
    model = plane_scene(mat, rigid, gap=2 * dt, velocity=(0.0, 0.0, -1.0))
    sim = wd.Simulator(model, wd.ContactLaw(rolling=False), dt=dt, gravity=NO_GRAVITY)
    out = run_impact(sim, plane_gap, 4000)
    # Same tolerances as the sphere-sphere Hertz checks (200 steps per contact, see test_contact_laws).
    assert out["delta"].max() == pytest.approx(ref.hertz_max_overlap(m, RADIUS, es, 1.0), rel=1e-3)
    assert out["force"].max() == pytest.approx(ref.hertz_peak_force(m, RADIUS, es, 1.0), rel=1e-3)
    assert contact_duration(out["t"], out["delta"]) == pytest.approx(t_c, rel=3e-3)
    assert out["v_end"][0, 2] == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("e", [0.5, 1.0])
def test_moving_wall_pushes_particle(e):
    """A wall moving at U hits a resting sphere: it leaves at (1 + e) U (infinite wall mass)."""
    u = 0.2
    mat = material(restitution=e, friction=0.3)
    b = wd.ModelBuilder()
    b.add_particle((0.0, 0.0, 0.0), RADIUS, mat)
    b.add_plane((-RADIUS - 2e-6, 0, 0), (1, 0, 0), mat, velocity=(u, 0, 0))
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), dt=1e-6, gravity=NO_GRAVITY)
    sim.step(1500)
    v = sim.velocities()[0]
    # In the wall frame this is a restitution-e impact at speed U; the half-step damping error at
    # ~300 steps per contact is < 0.1% for e >= 0.5 (test_contact_laws): 0.5% tolerance.
    assert v[0] == pytest.approx((1 + e) * u, rel=5e-3)
    assert abs(v[1]) < 1e-9 and abs(v[2]) < 1e-9
    assert sim.wall_offsets()[0, 0] == pytest.approx(u * sim.time, rel=1e-5)


@pytest.mark.parametrize("force_mode", ["particle", "contact"])
def test_every_wall_moves_when_walls_outnumber_particles(force_mode):
    """The walls move in the integrator's launch (one thread per particle or wall, whichever is more):
    with one particle and four moving walls each wall is displaced by its own u t (float64 sums of
    1000 equal increments: 1e-9 relative)."""
    mat = material()
    b = wd.ModelBuilder()
    b.add_particle((0.0, 0.0, 0.0), RADIUS, mat)
    speeds = [0.1, 0.2, 0.3, 0.4]
    for k, u in enumerate(speeds):
        b.add_plane((0, 0, -10 * RADIUS - k * 1e-3), (0, 0, 1), mat, velocity=(u, 0, 0))
    sim = wd.Simulator(b.finalize("cpu", precision="float64"), wd.ContactLaw(), dt=1e-6, gravity=NO_GRAVITY,
                       force_mode=force_mode)
    sim.step(1000)
    assert sim.model.wall_count == 4 > sim.model.particle_count
    np.testing.assert_allclose(sim.wall_offsets()[:, 0], np.array(speeds) * sim.time, rtol=1e-9)
    assert sim.step_count == int(sim.step_counter.numpy()[0]) == 1000  # the device step count (recorders)


def test_wall_friction_and_restitution_from_wall_material():
    """Particle-wall contacts use the wall material's friction and restitution. The wall's friction is the
    larger, so a min() rule fails the slide; a mean of the two fails both parts."""
    particle = material(friction=0.3, restitution=0.9)
    wall = material(friction=0.5, restitution=0.3)
    m, rs = ref.sphere_mass(RADIUS, RHO), RADIUS
    es = ref.e_star(E, NU, E, NU)
    delta0 = (3.0 * m * G / (4.0 * es * math.sqrt(rs))) ** (2.0 / 3.0)
    v0 = 0.2
    model = plane_scene(particle, wall, gap=-delta0, velocity=(v0, 0, 0))
    sim = wd.Simulator(model, wd.ContactLaw(rolling=False), dt=2e-5)
    t_slide = 2 * v0 / (7 * 0.5 * G)
    ts, vs = [], []
    while sim.time < 0.9 * t_slide:
        sim.step(10)
        ts.append(sim.time)
        vs.append(sim.velocities()[0, 0])
    slope = np.polyfit(np.array(ts)[5:], np.array(vs)[5:], 1)[0]
    # Deceleration mu_wall g = 0.5 g (the particle's 0.3 would give 0.3 g, the mean 0.4 g); 2e-3 as in the
    # Coulomb test of test_contact_laws.
    assert slope == pytest.approx(-0.5 * G, rel=2e-3)
    # Restitution: a vertical bounce on the same wall rebounds with e_wall = 0.3, not 0.9.
    t_c = ref.hertz_contact_time(m, rs, es, 1.0)
    model = plane_scene(particle, wall, gap=2 * t_c / 400, velocity=(0.0, 0.0, -1.0))
    sim = wd.Simulator(model, wd.ContactLaw(rolling=False), dt=t_c / 400, gravity=NO_GRAVITY)
    out = run_impact(sim, plane_gap, 8000)
    # First-order half-step damping error at 400 steps per contact: ~0.2% at e = 0.3 (see test_restitution).
    assert out["v_end"][0, 2] == pytest.approx(0.3, rel=6e-3)


RECT_CORNER, RECT_U, RECT_V = (0.0, 0.0, 0.0), (0.1, 0.0, 0.0), (0.0, 0.06, 0.0)
# Sphere centres [m] around the 0.1 x 0.06 m rectangle z = 0 (radius 1 mm): above and below a face, on the
# mesh's diagonal, beyond an edge, beyond a corner, beyond the reach; spaced so that no two touch.
RECT_PROBES = [(0.02, 0.03, 0.97e-3), (0.08, 0.03, -0.96e-3), (0.05, 0.03, 0.98e-3), (0.1006, 0.02, 0.75e-3),
               (0.0, 0.045, -0.97e-3), (0.1005, 0.0605, 0.65e-3), (-0.0005, -0.0005, -0.66e-3), (0.05, 0.01, 5e-3),
               (0.05, 0.0613, 0.0)]


def rect_probe_run(wall, steps=40, precision="float32"):
    mat = material(restitution=0.5, friction=0.4, rolling_friction=0.1)
    b = wd.ModelBuilder()
    for k, x in enumerate(RECT_PROBES):
        b.add_particle(x, 1e-3, mat, velocity=(0.01 * (k % 3 - 1), 0.02, -0.01), angular_velocity=(0.0, 3.0, 1.0))
    if wall == "rect":
        b.add_rect_wall(RECT_CORNER, RECT_U, RECT_V, mat)
    else:
        o, u, v = (np.array(a) for a in (RECT_CORNER, RECT_U, RECT_V))
        b.add_mesh_wall([o, o + u, o + u + v, o + v], [[0, 1, 2], [0, 2, 3]], mat)
    sim = wd.Simulator(b.finalize(precision=precision), wd.ContactLaw(rolling=True), dt=2e-6, gravity=NO_GRAVITY)
    sim.step(steps)
    return sim


def test_rectangle_wall_equals_the_mesh_of_its_two_triangles_at_faces_edges_and_corners():
    """The closed-form rectangle against the mesh query, probes in every region, after 40 steps.

    Tolerances, of the largest change of speed and of spin: 2e-4 and 1e-2 (measured 4.2e-5 and 2.5e-3,
    on the mesh's diagonal and at its edge: the mesh is queried in float32, and its closest points off
    the face interior are barycentric, which tilts the normal and with it the friction); a wrong region,
    normal side or reach is off by O(1). Against float64 rectangles, the float32 rectangle is the closer
    of the two (measured 5.5e-6 against 2.5e-3 of the spin change on the diagonal)."""
    mesh, rect = rect_probe_run("mesh"), rect_probe_run("rect")
    rect64 = rect_probe_run("rect", precision="float64")
    v0 = np.array([[0.01 * (k % 3 - 1), 0.02, -0.01] for k in range(len(RECT_PROBES))])
    change = np.abs(mesh.velocities() - v0)
    spin = np.abs(mesh.angular_velocities() - (0.0, 3.0, 1.0)).max()
    assert change[:7].max(axis=1).min() > 0.1  # every probe near the rectangle was pushed
    assert change[7:].max() < 1e-8  # beyond the reach, and beside the long edge but 0.3 mm too far: nothing
    for other in (mesh, rect64):
        np.testing.assert_allclose(rect.velocities(), other.velocities(), rtol=0, atol=2e-4 * change.max())
        np.testing.assert_allclose(rect.angular_velocities(), other.angular_velocities(), rtol=0, atol=1e-2 * spin)
    w64 = rect64.angular_velocities()
    assert np.abs(rect.angular_velocities() - w64).sum() < 0.5 * np.abs(mesh.angular_velocities() - w64).sum()


@pytest.mark.parametrize("edges, bad", [(((0.1, 0, 0), (0.01, 0.06, 0)), "edge_v"),
                                        (((0, 0, 0), (0, 0.06, 0)), "edge_u"), (((0.1, 0, 0), (0, 0, 0)), "edge_v"),
                                        (((0.1, 0, 0), (0, np.nan, 0)), "edge_v")])
def test_rectangle_wall_is_validated(edges, bad):
    b = wd.ModelBuilder()
    with pytest.raises(ValueError, match=bad):
        b.add_rect_wall((0, 0, 0), *edges, material())


def test_rectangle_wall_resumes_bitwise_from_a_checkpoint(tmp_path):
    """Its edges travel with the checkpoint (a resumed run would otherwise meet a zero rectangle)."""
    a = rect_probe_run("rect", steps=20)
    a.save(tmp_path / "rect.npz")
    b = wd.Simulator.load(tmp_path / "rect.npz")
    assert b.model.walls[0].kind == wd.model.WALL_RECT
    for sim in (a, b):
        sim.step(30)
    assert bitwise_equal(a.velocities(), b.velocities())
    assert bitwise_equal(a.angular_velocities(), b.angular_velocities())


def test_a_wall_speed_that_makes_dt_unstable_is_refused():
    """set_wall_velocity checks dt again with the wall's speed in the impact estimate (t_c ~ v^-1/5): 1000 m/s
    at the recommended dt of a scene at rest is refused by name and the old speed kept; 'warn' warns; a usual
    speed passes silently."""
    model = plane_scene(material(), gap=1e-3)
    probe = wd.Simulator(model, wd.ContactLaw(), dt=1e-9)
    dt = probe.time_step_report()["recommended_dt"]
    sim = wd.Simulator(model, wd.ContactLaw(), dt=dt)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sim.set_wall_velocity(0, (0.0, 0.0, 0.5))
    with pytest.raises(ValueError, match=r"above the stability limit .* with wall 0 at velocity=\(0.0, 0.0, 1000.0\)"):
        sim.set_wall_velocity(0, (0.0, 0.0, 1000.0))
    np.testing.assert_array_equal(sim.wall_velocity.numpy()[0], [0.0, 0.0, 0.5])
    loose = wd.Simulator(model, wd.ContactLaw(), dt=dt, time_step_check="warn")
    with pytest.warns(UserWarning, match="with wall 0 at velocity"):
        loose.set_wall_velocity(0, (0.0, 0.0, 1000.0))


def test_wall_index_out_of_range_names_the_walls_there_are():
    b = wd.ModelBuilder()
    b.add_particles([[0.0, 0.0, 0.01]], 0.005, wd.Material())
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=False), 1e-5)
    with pytest.raises(ValueError, match="wall=99 .*none: the model has no walls"):
        sim.set_wall_velocity(99, (0.0, 0.0, 1.0))
    b.add_plane((0, 0, 0), (0, 0, 1), wd.Material(young_modulus=math.inf))
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=False), 1e-5)
    with pytest.raises(ValueError, match=r"wall=99 .*\[0, 0\]"):
        sim.set_wall_velocity(99, (0.0, 0.0, 1.0))
    for bad in (0.5, True, "0", math.nan, None):  # were taken as wall 0 or raised errors naming nothing
        with pytest.raises(ValueError, match="^wall="):
            sim.set_wall_velocity(bad, (0.0, 0.0, 1.0))


def test_a_wall_speed_beyond_the_precision_is_refused_by_name():
    """1e40 m/s in float32 is inf on the device: it was refused as impact_speed=inf, an option never passed."""
    sim = wd.Simulator(plane_scene(material(), gap=1e-3), wd.ContactLaw(), dt=1e-9)
    with pytest.raises(ValueError, match=r"^velocity=.*float32: \|components\| < 3.4e\+38"):
        sim.set_wall_velocity(0, (1e40, 0.0, 0.0))
    np.testing.assert_array_equal(sim.wall_velocity.numpy()[0], [0.0, 0.0, 0.0])
