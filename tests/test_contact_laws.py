"""Hertz-Mindlin, damping, Coulomb friction and EPSD2 rolling against closed forms (REFERENCE.md §1).

Scenes are small (1-100 particles) and time steps are chosen so that one contact takes about
200-400 steps; each test states its tolerance and why.
"""

import math

import numpy as np
import pytest
import reference as ref
from simtools import RADIUS, contact_duration, evaluate, material, pair_scene, plane_scene, run_impact

import warp_dem as wd

E, NU, RHO = 3e8, 0.3, 2750.0
G = 9.81
NO_GRAVITY = (0.0, 0.0, 0.0)


def pair_gap(x):
    return float(np.linalg.norm(x[1] - x[0]) - 2 * RADIUS)


def plane_gap(x):
    return float(x[0, 2] - RADIUS)


def pair_effective():
    m = ref.sphere_mass(RADIUS, RHO)
    return ref.m_star(m, m), ref.r_star(RADIUS, RADIUS), ref.e_star(E, NU, E, NU)


def plane_effective():
    return ref.sphere_mass(RADIUS, RHO), RADIUS, ref.e_star(E, NU, E, NU)


def impact(scene, effective, gap_fn, e, steps_per_contact, v=1.0, rolling=False):
    ms, rs, es = effective
    dt = ref.hertz_contact_time(ms, rs, es, v) / steps_per_contact
    mat = material(restitution=e, friction=0.0)
    if scene == "pair":
        model = pair_scene(mat, gap=2 * dt * v, v_rel=v)
    else:
        model = plane_scene(mat, gap=2 * dt * v, velocity=(0.0, 0.0, -v))
    sim = wd.Simulator(model, wd.ContactLaw(rolling=rolling), dt=dt, gravity=NO_GRAVITY)
    return run_impact(sim, gap_fn, 20 * steps_per_contact), dt


@pytest.mark.parametrize("scene", ["pair", "plane"])
def test_hertz_elastic_impact(scene):
    """e = 1: peak overlap, peak force and contact duration against the closed-form Hertz solution."""
    effective = pair_effective() if scene == "pair" else plane_effective()
    gap_fn = pair_gap if scene == "pair" else plane_gap
    ms, rs, es = effective
    out, dt = impact(scene, effective, gap_fn, 1.0, 200)
    delta_max = ref.hertz_max_overlap(ms, rs, es, 1.0)
    f_max = ref.hertz_peak_force(ms, rs, es, 1.0)
    t_c = ref.hertz_contact_time(ms, rs, es, 1.0)
    # 200 steps per contact: sampling the peak misses it by < (pi/200)^2/8 ~ 3e-5 and velocity
    # Verlet's O(dt^2) error is of the same order; float32 positions resolve the overlap to ~1e-5.
    # Measured errors are ~1.5e-5, so 1e-3 fails for any wrong factor in the force law.
    assert out["delta"].max() == pytest.approx(delta_max, rel=1e-3)
    assert out["force"].max() == pytest.approx(f_max, rel=1e-3)
    # The closed form's constant 2.87 is rounded (the exact value is 2.8683, -0.06%); crossings are
    # interpolated linearly within one step (dt/t_c = 0.5%): 3e-3 allows both, not a wrong law.
    assert contact_duration(out["t"], out["delta"]) == pytest.approx(t_c, rel=3e-3)
    v = out["v_end"]
    rebound = v[1, 0] - v[0, 0] if scene == "pair" else v[0, 2]
    # No damping at e = 1: the rebound speed equals the impact speed up to O(dt^2) (measured 2e-5).
    assert rebound == pytest.approx(1.0, abs=1e-3)


def test_reference_impact_agrees_with_closed_form():
    """The SciPy integration of the ODE reproduces the closed forms (guards the reference itself)."""
    ms, rs, es = pair_effective()
    sol = ref.impact_ivp(ms, rs, es, 1.0, 1.0)
    # Tight ODE tolerances; the closed-form 2.87 is rounded (-0.06%), the others are exact.
    assert sol["delta_max"] == pytest.approx(ref.hertz_max_overlap(ms, rs, es, 1.0), rel=1e-5)
    assert sol["force_max"] == pytest.approx(ref.hertz_peak_force(ms, rs, es, 1.0), rel=1e-5)
    assert sol["duration"] == pytest.approx(ref.hertz_contact_time(ms, rs, es, 1.0), rel=1e-3)
    # And the damping law of §1 gives the input restitution exactly in continuous time.
    assert ref.impact_ivp(ms, rs, es, 0.3, 1.0)["restitution"] == pytest.approx(0.3, rel=1e-4)


@pytest.mark.parametrize("e", [0.1, 0.2, 0.5, 0.9, 1.0])
def test_restitution(e):
    """Rebound speed / impact speed reproduces the input e (two equal spheres, head on)."""
    out, _ = impact("pair", pair_effective(), pair_gap, e, 400)
    v = out["v_end"]
    e_measured = (v[1, 0] - v[0, 0]) / 1.0
    # The damping force uses the half-step velocity of velocity Verlet (as LAMMPS/LIGGGHTS do),
    # which is first order in dt: measured errors at 400 steps per elastic contact time are
    # -0.47% (e=0.1), -0.21% (0.2), -0.005% (0.5), +3e-5 (0.9); they halve when dt halves.
    # 0.6% of e bounds them; a wrong beta (e.g. without the sqrt(5/6) factor) is off by > 5%.
    assert e_measured == pytest.approx(e, rel=6e-3)


def test_restitution_zero_is_finite():
    """e = 0 (beta = -1) must not produce NaN; the rebound is (almost) nothing."""
    out, _ = impact("pair", pair_effective(), pair_gap, 0.0, 200)
    v = out["v_end"]
    assert np.all(np.isfinite(v))
    # The continuous model never separates at beta = -1 (over-damped as delta -> 0); the discrete
    # one leaves a rebound of ~5e-4 of the impact speed. 0.05 is the bound the brief sets.
    assert -1e-3 < (v[1, 0] - v[0, 0]) < 0.05


def settle_overlap(mass, r_eff, e_eff):
    """Static overlap of a sphere resting on a plane under gravity: hertz(delta) = m g."""
    return (3.0 * mass * G / (4.0 * e_eff * math.sqrt(r_eff))) ** (2.0 / 3.0)


def test_coulomb_slide():
    """A sphere launched without spin slides at -mu g until it rolls at 5/7 of its initial speed."""
    mu, v0 = 0.3, 0.2
    mat = material(friction=mu, restitution=0.5)
    m, rs, es = plane_effective()
    delta0 = settle_overlap(m, rs, es)
    sim = wd.Simulator(plane_scene(mat, gap=-delta0, velocity=(v0, 0, 0)), wd.ContactLaw(rolling=False), dt=2e-5)
    t_slide = 2.0 * v0 / (7.0 * mu * G)  # closed form: sliding ends when v = R omega
    ts, vs = [], []
    while sim.time < 1.5 * t_slide:
        sim.step(10)
        ts.append(sim.time)
        vs.append(sim.velocities()[0, 0])
    ts, vs = np.array(ts), np.array(vs)
    window = (ts > 0.1 * t_slide) & (ts < 0.9 * t_slide)
    slope = np.polyfit(ts[window], vs[window], 1)[0]
    # The normal force equals m g up to a tiny residual oscillation of the settled contact; the
    # fit over ~80 samples is exact for a constant deceleration (measured error 7e-6): 2e-3.
    assert slope == pytest.approx(-mu * G, rel=2e-3)
    w = sim.angular_velocities()[0, 1]
    # Rolling without slip at the end: v = 5/7 v0 (angular momentum about the contact point).
    # Measured 6e-5; the lever arm R - delta/2 differs from R by 1e-4: 1e-3 covers both.
    assert vs[-1] == pytest.approx(5.0 / 7.0 * v0, rel=1e-3)
    assert w * (RADIUS - delta0 / 2) == pytest.approx(vs[-1], rel=1e-3)


def test_tangential_stiffness_static():
    """F_t = -k_t s with k_t = 8 G* sqrt(R* delta) for a small tangential displacement (no damping)."""
    mat = material(restitution=1.0, friction=0.5)
    sim = wd.Simulator(pair_scene(mat), wd.ContactLaw(rolling=False), dt=1e-6, gravity=NO_GRAVITY)
    delta, s = 2e-5, 1e-7  # overlap [m], tangential displacement [m]
    d = 2 * RADIUS - delta
    x = np.array([[-d / 2, 0, 0], [d / 2, 0, 0]])
    # One evaluation with relative tangential velocity s/dt moves the spring by exactly s.
    v = np.array([[0, s / sim.dt / 2, 0], [0, -s / sim.dt / 2, 0]])
    f, _ = evaluate(sim, x, v)
    rs, gs = ref.r_star(RADIUS, RADIUS), ref.g_star(E, NU, E, NU)
    k_t = ref.tangential_stiffness(delta, rs, gs)
    # float32: the overlap (2e-5) is resolved to ~5e-10 / 2e-5 = 2.5e-5, k_t ~ sqrt(delta): 1e-4.
    assert f[0, 1] == pytest.approx(-k_t * s, rel=1e-4)
    assert f[1, 1] == pytest.approx(k_t * s, rel=1e-4)
    assert k_t * s < 0.5 * float(ref.hertz_force(delta, rs, ref.e_star(E, NU, E, NU)))  # really in stick
    # A second evaluation at rest keeps the spring: same force (history, not velocity, gives it).
    f2, _ = evaluate(sim, x, None, rebuild=False)
    assert f2[0, 1] == pytest.approx(-k_t * s, rel=1e-4)


def test_history_starts_at_zero():
    """A contact present at t = 0 starts with s = 0: after one step s = v_t dt, not 2 v_t dt.

    (The force evaluation at construction must not advance the spring: it used to.)
    """
    mat = material(restitution=1.0, friction=0.5)
    v_t = 0.01  # relative tangential speed [m/s], far below sliding at this overlap
    b = wd.ModelBuilder()
    b.add_particle((-RADIUS + 5e-6, 0, 0), RADIUS, mat, velocity=(0, 0.5 * v_t, 0))
    b.add_particle((RADIUS - 5e-6, 0, 0), RADIUS, mat, velocity=(0, -0.5 * v_t, 0))
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=False), dt=1e-6, gravity=NO_GRAVITY)
    assert np.all(sim.contacts.spring.numpy()[:2] == 0.0)
    sim.step(1)
    s = sim.contacts.spring.numpy()[:2, 1]
    # The tangential speed changes by < 1e-4 relative in one step (the spring force is tiny).
    assert s[0] == pytest.approx(v_t * sim.dt, rel=1e-4)
    assert s[1] == s[0]  # both copies of the pair hold the same history


def random_pair_states(rng, count):
    """Random touching pair states: overlaps 1e-6..1e-4 m, random velocities (some sliding) and spins."""
    for _ in range(count):
        r_a, r_b = rng.uniform(0.003, 0.007, 2)
        delta = 10 ** rng.uniform(-6, -4)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        x_a = rng.uniform(-0.01, 0.01, 3)
        x_b = x_a + (r_a + r_b - delta) * n
        v = rng.normal(scale=rng.choice([1e-4, 1e-2, 0.5]), size=(2, 3))
        w = rng.normal(scale=rng.choice([0.1, 10.0, 100.0, 3000.0]), size=(2, 3))  # 3000: the rolling limit
        yield r_a, r_b, np.array([x_a, x_b]), v, w


@pytest.mark.parametrize("rolling", [True, False])
def test_evaluations_match_reference(rolling):
    """Forces and torques of three successive evaluations equal reference.contact_step.

    Covers normal Hertz + damping, the tangential spring + damping (stick) and the Coulomb cut
    (slip), history carried and rotated into a tilted tangent plane, the lever arm R - delta/2,
    and the EPSD2 rolling spring and limit; float64, so that the comparison is limited only by
    rounding. Materials differ, so the mixing rules are covered too.
    """
    rng = np.random.default_rng(7)
    mat_a = material(restitution=0.3, friction=0.4, rolling_friction=0.2)
    mat_b = material(young_modulus=2e8, poisson_ratio=0.25, restitution=0.5, friction=0.6, rolling_friction=0.1)
    es, gs = ref.e_star(3e8, 0.3, 2e8, 0.25), ref.g_star(3e8, 0.3, 2e8, 0.25)
    e, mu, mu_r = 0.4, 0.5, 0.15  # arithmetic means of the two materials (REFERENCE mixing rule)
    sliding, rolled_to_limit = [], []
    for r_a, r_b, x, v, w in random_pair_states(rng, 10):
        model = pair_scene(mat_a, r_a=r_a, r_b=r_b, mat_b=mat_b, precision="float64")
        sim = wd.Simulator(model, wd.ContactLaw(rolling=rolling), dt=1e-5, gravity=NO_GRAVITY)
        m_a, m_b = ref.sphere_mass(r_a, RHO), ref.sphere_mass(r_b, RHO)
        spring = roll = None
        for _ in range(3):
            previous_spring, previous_roll = spring, roll
            f, tq = evaluate(sim, x, v, w)
            f_a, t_a, t_b, spring, roll, slid = ref.contact_step(
                x[0], x[1], v[0], v[1], w[0], w[1], r_a, r_b, m_a, m_b, es, gs, e, mu, mu_r, sim.dt,
                spring=spring, roll=roll, rolling=rolling)
            sliding.append(slid)
            assert np.linalg.norm(f_a) > 0  # still in contact (the tilt below keeps the overlap)
            if rolling:  # the same step without a rolling limit: a different torque means the limit cut it
                free_roll = ref.contact_step(x[0], x[1], v[0], v[1], w[0], w[1], r_a, r_b, m_a, m_b, es, gs, e, mu,
                                             1e12, sim.dt, spring=previous_spring, roll=previous_roll)[4]
                rolled_to_limit.append(not np.allclose(free_roll, roll, rtol=1e-12, atol=0))
            # float64 kernel vs float64 reference, same formulas in another order: 1e-9 of the
            # magnitude is ~1e6 ulp of slack, yet any wrong factor, sign or lost history fails.
            scale = np.linalg.norm(f_a)
            np.testing.assert_allclose(f[0], f_a, rtol=0, atol=1e-9 * scale)
            np.testing.assert_allclose(f[1], -f_a, rtol=0, atol=1e-9 * scale)
            tscale = np.linalg.norm(t_a) + np.linalg.norm(t_b)
            np.testing.assert_allclose(tq[0], t_a, rtol=0, atol=1e-9 * tscale)
            np.testing.assert_allclose(tq[1], t_b, rtol=0, atol=1e-9 * tscale)
            # Tilt the pair by ~0.01 rad for the next evaluation, keeping the overlap: the history must be rotated.
            d = x[1] - x[0]
            kick = rng.normal(scale=1e-4, size=3)
            tilted = d + kick - (kick @ d) / (d @ d) * d
            x = x.copy()
            x[1] = x[0] + tilted * (np.linalg.norm(d) / np.linalg.norm(tilted))
    # The random states exercise both branches of the tangential law (stick and Coulomb slip) and, with
    # rolling, of the rolling spring (below and at its limit).
    assert 3 <= sum(sliding) <= len(sliding) - 3
    if rolling:
        assert 3 <= sum(rolled_to_limit) <= len(rolled_to_limit) - 3


def rolling_run(rolling, mu_r, v0, t_end):
    mat = material(friction=0.5, restitution=0.5, rolling_friction=mu_r)
    m, rs, es = plane_effective()
    delta0 = settle_overlap(m, rs, es)
    lever = RADIUS - delta0 / 2
    model = plane_scene(mat, gap=-delta0, velocity=(v0, 0, 0), omega=(0, v0 / lever, 0))
    sim = wd.Simulator(model, wd.ContactLaw(rolling=rolling), dt=2e-5)
    ts, vs = [], []
    while sim.time < t_end:
        sim.step(10)
        ts.append(sim.time)
        vs.append(sim.velocities()[0, 0])
    return np.array(ts), np.array(vs)


def test_rolling_resistance_stops_sphere():
    """EPSD2: a rolling sphere decelerates at 5/7 mu_r g (torque mu_r R m g) and comes to rest."""
    mu_r, v0 = 0.4, 0.05
    decel = 5.0 / 7.0 * mu_r * G  # closed form for rolling without slip under torque mu_r R m g
    t_stop = v0 / decel
    ts, vs = rolling_run(True, mu_r, v0, 1.5 * t_stop)
    window = (ts > 0.2 * t_stop) & (ts < 0.8 * t_stop)
    slope = np.polyfit(ts[window], vs[window], 1)[0]
    # The limit torque uses R* = R (not the lever R - delta/2, 1e-4 apart) and |F_n| ~ m g; the
    # elastic loading of the rolling spring ends before the fit window. Measured 2e-5: 2e-3.
    assert slope == pytest.approx(-decel, rel=2e-3)
    # At rest the elastic rolling spring keeps a small undamped oscillation (no rolling damping
    # in EPSD2) of amplitude ~1.4% of v0 (measured); 5% of v0 is at rest, 100% is not.
    assert np.max(np.abs(vs[ts > 1.2 * t_stop])) < 0.05 * v0


def test_without_rolling_resistance_keeps_rolling():
    """With rolling=False the same sphere keeps rolling at its initial speed."""
    v0 = 0.05
    t_stop = v0 / (5.0 / 7.0 * 0.4 * G)
    ts, vs = rolling_run(False, 0.4, v0, 1.5 * t_stop)
    # Pure rolling on a plane has no dissipation: the speed stays v0 up to the settling ripple
    # of the normal contact (measured 1.5e-8): 1e-3 is far from the 100% loss with resistance.
    assert vs[-1] == pytest.approx(v0, rel=1e-3)


def box_scene(rng, n_side=4, restitution=1.0, friction=0.0, rolling_friction=0.0, speed=1.0):
    """Polydisperse spheres on a jittered lattice in a closed box of six planes, random velocities."""
    mat = material(restitution=restitution, friction=friction, rolling_friction=rolling_friction)
    b = wd.ModelBuilder()
    spacing = 0.0125
    grid = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3) * spacing
    pos = grid + rng.uniform(-0.001, 0.001, grid.shape)
    radii = rng.uniform(0.004, 0.006, len(pos))
    vel = rng.normal(scale=speed, size=pos.shape)
    b.add_particles(pos, radii, mat, velocities=vel)
    lo, hi = -0.007, (n_side - 1) * spacing + 0.007
    for axis in range(3):
        normal = np.zeros(3)
        normal[axis] = 1.0
        b.add_plane(normal * lo, normal, mat)
        b.add_plane(normal * hi, -normal, mat)
    return b.finalize("cpu"), (lo, hi), mat


def total_energy(sim, bounds, es_pair, es_wall):
    """Kinetic plus Hertz elastic energy (pairs and walls) [J], from the host state (reference formulas)."""
    x = sim.positions()
    r = sim.model.radius_host
    energy = sim.kinetic_energy()
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    iu = np.triu_indices(len(x), 1)
    delta = (r[:, None] + r[None, :])[iu] - d[iu]
    rs = (r[:, None] * r[None, :] / (r[:, None] + r[None, :]))[iu]
    energy += float(np.sum(ref.hertz_energy(delta, rs, es_pair)))
    lo, hi = bounds
    wall_delta = np.concatenate([r[:, None] - (x - lo), r[:, None] - (hi - x)], axis=1)
    energy += float(np.sum(ref.hertz_energy(wall_delta, r[:, None], es_wall)))
    return energy


def test_energy_conserved_elastic_frictionless():
    """e = 1, mu = 0, mu_r = 0: 64 particles in a closed box conserve kinetic + elastic energy."""
    rng = np.random.default_rng(3)
    model, bounds, _ = box_scene(rng)
    es = ref.e_star(E, NU, E, NU)
    # Smallest contact time at the largest relative speed (~2 m/s) is ~2e-4 s: dt = 2e-6 gives ~100 steps.
    sim = wd.Simulator(model, wd.ContactLaw(rolling=True), dt=2e-6, gravity=NO_GRAVITY)
    e0 = total_energy(sim, bounds, es, es)
    energies = []
    collisions = 0
    for _ in range(40):
        sim.step(50)
        energies.append(total_energy(sim, bounds, es, es))
        collisions += int(sim.touch_count.numpy().sum()) // 2  # touching pairs at this sample
    # Velocity Verlet is symplectic: no drift, only an O((dt/t_c)^2) fluctuation during contacts,
    # and the float32 overlap of the elastic term adds ~1e-5 (measured max deviation ~1e-5).
    # Any damping or friction left on removes percents over the dozens of collisions here.
    assert np.max(np.abs(np.array(energies) / e0 - 1.0)) < 2e-4
    assert collisions >= 10
    assert sim.rebuild_count > 1  # the run crossed neighbour-list rebuilds
    # mu = 0 and mu_r = 0: no tangential force or torque can act, spins stay exactly zero.
    assert np.all(sim.angular_velocities() == 0.0)


def test_newton_third_law():
    """Random overlapping cluster, no walls or gravity: the contact forces sum to zero."""
    rng = np.random.default_rng(11)
    mat = material(restitution=0.3, friction=0.5, rolling_friction=0.2)
    n = 120
    pos = rng.uniform(0, 0.04, (n, 3))
    b = wd.ModelBuilder()
    b.add_particles(pos, rng.uniform(0.003, 0.006, n), mat, velocities=rng.normal(scale=0.3, size=(n, 3)),
                    angular_velocities=rng.normal(scale=30, size=(n, 3)))
    model = b.finalize("cpu")
    # Deep random overlaps push hard: a small dt keeps it a cluster, not an explosion, for 20 steps.
    sim = wd.Simulator(model, wd.ContactLaw(rolling=True), dt=1e-7, gravity=NO_GRAVITY, initial_overlap_limit=None,
                       energy_factor=None)
    sim.step(20)  # springs and rolling springs are loaded
    f = sim.forces()
    tq = sim.torques()
    x = sim.positions() - sim.positions().mean(0)
    assert np.sum(np.linalg.norm(f, axis=1) > 0) > n // 2  # most particles are in contact
    # Each pair force enters two sums with opposite sign from identical bits, so only the float32
    # summation order differs: |sum F| ~ eps32 * sum |F| (~1e-7). 1e-5 fails for any asymmetry.
    assert np.linalg.norm(f.sum(0)) < 1e-5 * np.linalg.norm(f, axis=1).sum()
    # Angular momentum: contact torques plus moments of the forces cancel because the two lever
    # arms add up to the centre distance, R_a + R_b - delta. Same rounding argument, more terms.
    moment = tq + np.cross(x, f)
    scale = np.linalg.norm(tq, axis=1).sum() + np.linalg.norm(np.cross(x, f), axis=1).sum()
    assert np.linalg.norm(moment.sum(0)) < 1e-5 * scale


def test_float64_matches_float32():
    """The float64 kernel variant gives the float32 result to float32 accuracy (oblique impact)."""
    mat = material(restitution=0.5, friction=0.4, rolling_friction=0.2)
    results = {}
    for precision in ("float32", "float64"):
        b = wd.ModelBuilder()
        b.add_particle((-0.0051, 0.0, 0.0), RADIUS, mat, velocity=(0.5, 0.2, 0.0), angular_velocity=(0, 0, 20))
        b.add_particle((0.0051, 0.003, 0.0), 0.004, mat, velocity=(-0.5, 0.0, 0.1))
        b.add_plane((0, 0, -0.005), (0, 0, 1), mat)
        sim = wd.Simulator(b.finalize("cpu", precision=precision), wd.ContactLaw(rolling=True), dt=1e-6)
        sim.step(1500)
        results[precision] = (sim.positions(), sim.velocities(), sim.angular_velocities())
        assert sim.x.numpy().dtype == np.dtype(precision)
    for a, b in zip(results["float32"], results["float64"]):
        # One collision with friction and rolling, 1500 steps: float32 rounding (1e-7 per step)
        # accumulates to ~1e-5 relative; 1e-4 of the largest component is float32 agreement.
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * np.abs(b).max())
    assert not np.array_equal(results["float32"][1], results["float64"][1])  # truly two precisions
