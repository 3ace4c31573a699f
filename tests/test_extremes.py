"""Robust at the extremes: every case stays finite with bounded energy or raises the documented error.

"Bounded energy" is the health check's own criterion (warp_dem.health): the energy gained since the
start stays below twice everything the run had available. Without cohesion the tests also check,
independently, that the mechanical energy summed on the host does not grow (assert_healthy).
Particle counts <= 200 and a few thousand steps keep the suite fast on the CPU.
"""

import math

import numpy as np
import pytest

import warp_dem as wd
from warp_dem import timestep
from warp_dem.model import WALL_PLANE

RIGID = wd.Material(young_modulus=math.inf, friction=0.35)
NO_GRAVITY = (0.0, 0.0, 0.0)


def lattice(n=(5, 5, 4), r=0.005, gap=1.02, origin=(0.0, 0.0, 0.0)):
    g = np.stack(np.meshgrid(*(np.arange(k) for k in n), indexing="ij"), -1).reshape(-1, 3)
    return g * (2 * r * gap) + r + np.asarray(origin)


def packing(mat, *, r=0.005, n=(5, 5, 4), law=None, speed=0.2, dt=None, seed=0, dt_fraction=0.5, gap=1.02,
            **sim_kw):
    """A jittered lattice (spacing gap x 2r) with random velocities above a floor.

    dt defaults to ``dt_fraction`` of the recommended step of the time-step report.
    """
    rng = np.random.default_rng(seed)
    pos = lattice(n, r, gap=gap)
    if gap > 1.01:
        pos += rng.uniform(-0.005 * r, 0.005 * r, pos.shape)
    b = wd.ModelBuilder()
    b.add_particles(pos, r, mat, velocities=rng.normal(0, speed, pos.shape))
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    model = b.finalize("cpu")
    law = law or wd.ContactLaw(rolling=True)
    if dt is None:
        dt = dt_fraction * _recommended(model, law, **sim_kw)
    margin = 10 * float(np.ptp(pos, axis=0).max()) + 0.5  # [m]: generous, spreading is not escaping
    sim_kw.setdefault("bounds", (pos.min(0) - margin, pos.max(0) + margin))
    return wd.Simulator(model, law, dt, **sim_kw)


def _recommended(model, law, **sim_kw):
    kw = {k: v for k, v in sim_kw.items() if k in ("impact_speed", "gravity")}
    probe = wd.Simulator(model, law, 1e-12, initial_overlap_limit=None, health_interval=0, **kw)
    return probe.time_step_report()["recommended_dt"]


def mechanical_energy(sim, x, v, w):
    """Kinetic (translation + rotation) plus gravitational energy [J] of a state, summed on the host from the
    model's masses and radii: independent of the health monitor's device sums."""
    m, r = sim.model.mass_host, sim.model.radius_host
    g = np.asarray(sim.gravity, dtype=np.float64)
    return float(0.5 * np.sum(m * np.sum(v**2, axis=1)) + 0.5 * np.sum(0.4 * m * r**2 * np.sum(w**2, axis=1))
                 - np.sum(m * (x @ g)))


def initial_elastic_energy(model):
    """Hertz energy (8/15) E* sqrt(R*) delta^(5/2) [J] stored in the start's overlaps, particle pairs (brute force)
    and planes, from the materials on the host (a packing built overlapping releases it as motion)."""
    x, r = model.initial_positions, model.radius_host
    mats = [model.materials[k] for k in model.material_host]

    def e_star(a, b):
        return 1.0 / sum((1 - m.poisson_ratio**2) / m.young_modulus for m in (a, b))  # 1/inf = 0: a rigid wall

    total = 0.0
    for i in range(len(x)):
        d = np.linalg.norm(x[i + 1:] - x[i], axis=1)
        for k in np.flatnonzero(d < r[i] + r[i + 1:]):
            j = i + 1 + k
            delta, rs = r[i] + r[j] - d[k], r[i] * r[j] / (r[i] + r[j])
            total += 8.0 / 15.0 * e_star(mats[i], mats[j]) * math.sqrt(rs) * delta**2.5
        for wall in model.walls:
            delta = r[i] - float((x[i] - wall.point) @ wall.normal) if wall.kind == WALL_PLANE else 0.0
            if delta > 0:
                total += 8.0 / 15.0 * e_star(mats[i], model.materials[wall.material]) * math.sqrt(r[i]) * delta**2.5
    return total


def assert_healthy(sim):
    """Finite everywhere; the run passed the health monitor's energy criterion; and, where nothing adds energy
    (no cohesion), the mechanical energy summed on the host from the state is no more than at the start (its
    kinetic, gravitational and overlap energy).

    The last check is the independent one: the contacts only dissipate (or store, e = 1) energy, so kinetic +
    gravitational energy cannot grow beyond the integrator's error; 1% of the start's kinetic energy plus its
    gravitational span covers Verlet's error at the step sizes used here (about 0.1% per contact at 50 steps)."""
    for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
        assert np.all(np.isfinite(getattr(sim, name)())), name
    e = sim.health.energy()
    assert e["gain"] <= 2.0 * e["budget"]  # the monitor's own criterion (it would have raised): a restatement
    if sim.law.cohesion is None:
        model = sim.model
        start = mechanical_energy(sim, model.initial_positions, model.initial_velocities,
                                  model.initial_angular_velocities) + initial_elastic_energy(model)
        end = mechanical_energy(sim, sim.positions(), sim.velocities(), sim.angular_velocities())
        kinetic0 = mechanical_energy(sim, 0.0 * model.initial_positions, model.initial_velocities,
                                     model.initial_angular_velocities)
        span = float(np.sum(model.mass_host) * np.linalg.norm(sim.gravity)
                     * (np.ptp(model.initial_positions, axis=0).max() + 2 * model.radius_host.max()))
        assert end <= start + 0.01 * (kinetic0 + span) + 1e-15, (end, start)


def pair(mat, v, *, r_a=0.005, r_b=0.005, gap=1e-5, dt_per_contact=50, **sim_kw):
    """Two spheres approaching head-on at relative speed v [m/s], dt = t_c / dt_per_contact."""
    b = wd.ModelBuilder()
    b.add_particle((-r_a - gap / 2, 0, 0), r_a, mat, velocity=(v / 2, 0, 0))
    b.add_particle((r_b + gap / 2, 0, 0), r_b, mat, velocity=(-v / 2, 0, 0))
    model = b.finalize("cpu")
    t_c = timestep.model_contact_time(model, v)[0]
    sim = wd.Simulator(model, wd.ContactLaw(rolling=False), t_c / dt_per_contact, gravity=NO_GRAVITY,
                       impact_speed=v, check_interval=20, health_interval=1, **sim_kw)
    return sim, t_c


def rebound(sim, v, steps):
    sim.step(steps)
    vel = sim.velocities()
    return (vel[1, 0] - vel[0, 0]) / v


# ---------------------------------------------------------------------- restitution, friction
@pytest.mark.parametrize("e", [0.0, 1.0])
def test_restitution_limits(e):
    sim, t_c = pair(wd.Material(restitution=e), 1.0)
    ratio = rebound(sim, 1.0, 3 * 50)
    # e = 1: elastic, restitution 1 within 1% (50 steps per contact: Verlet's error is ~0.1%).
    # e = 0: beta = -1 (critical damping), no NaN; the pair separates at under 5% of the impact speed.
    assert ratio == pytest.approx(e, abs=0.01 if e == 1.0 else 0.05)
    assert_healthy(sim)
    sim = packing(wd.Material(restitution=e, rolling_friction=0.2))
    sim.step(1500)
    assert_healthy(sim)


@pytest.mark.parametrize("mu, mu_r", [(0.0, 0.0), (1.0, 1.0), (0.0, 1.0), (1.0, 0.0)])
def test_friction_limits(mu, mu_r):
    sim = packing(wd.Material(friction=mu, rolling_friction=mu_r))
    sim.step(1500)
    assert_healthy(sim)


# ---------------------------------------------------------------------- stiffness and time step
@pytest.mark.parametrize("young", [1e5, 1e11])
def test_young_modulus_extremes_with_matching_dt(young):
    sim = packing(wd.Material(young_modulus=young, rolling_friction=0.2))
    assert sim.time_step_report()["status"] == "ok"
    sim.step(2000)
    assert_healthy(sim)


def test_dt_above_the_stable_limit_is_refused_and_caught_if_forced(tmp_path):
    """dt > T_R is refused; forced through, the blow-up it causes is caught (never NaN in the output).

    This is the evidence for the refusal threshold: the same settling packing runs stably at
    dt = 1.0 T_R and explodes (energy x1e8 within 50 steps) at 1.2 T_R.
    """
    mat = wd.Material(restitution=0.5)
    # A column resting in contact (0.5% overlaps); impact_speed 1 m/s: the Rayleigh limit governs.
    kw = dict(n=(5, 5, 8), gap=0.995, speed=0.0, impact_speed=1.0)
    probe = packing(mat, dt=1e-7, **kw)
    t_r = probe.time_step_report()["rayleigh_time"]
    with pytest.raises(ValueError, match=r"dt=.* above the stability limit"):
        packing(mat, dt=1.2 * t_r, **kw)
    stable = packing(mat, dt=1.0 * t_r, time_step_check="off", **kw)
    stable.step(1500)
    assert_healthy(stable)
    path = tmp_path / "fail.npz"
    forced = packing(mat, dt=1.2 * t_r, time_step_check="off", failure_checkpoint=path, **kw)
    with pytest.raises(wd.SimulationUnstable) as info:
        forced.step(1500)
    err = info.value
    assert err.what in ("energy", "non_finite", "overlap", "bounds") and "Rayleigh" in err.hint
    assert "use <=" in err.hint
    saved = wd.Simulator.load(path)
    assert np.all(np.isfinite(saved.positions())) and np.all(np.isfinite(saved.velocities()))


def test_damping_factor_closed_form():
    """D = sqrt(1 + zeta^2) - zeta with zeta = sqrt(5/6) |beta(e)|: 1 without damping, sqrt(11/6) - sqrt(5/6) at
    e = 0 (beta = -1); the lowest restitution of a model's contacts (walls included) sets it."""
    assert timestep.damping_factor(1.0) == pytest.approx(1.0, abs=1e-15)
    assert timestep.damping_factor(0.0) == pytest.approx(math.sqrt(11 / 6) - math.sqrt(5 / 6), rel=1e-12)
    beta = math.log(0.2) / math.sqrt(math.log(0.2) ** 2 + math.pi**2)
    zeta = math.sqrt(5 / 6) * abs(beta)
    assert timestep.damping_factor(0.2) == pytest.approx(math.sqrt(1 + zeta**2) - zeta, rel=1e-12)
    b = wd.ModelBuilder()
    b.add_particles(lattice((2, 1, 1)), 0.005, wd.Material(restitution=0.6))
    b.add_plane((0, 0, 0), (0, 0, 1), wd.Material(restitution=0.1))
    assert timestep.model_min_restitution(b.finalize("cpu")) == 0.1


@pytest.mark.parametrize("e", [0.0, 0.2, 0.5, 1.0])
def test_stable_limit_follows_the_damping(e):
    """Head-on pairs (float64, 10 m/s): just below the refusal limit D min(0.65 T_R, 0.36 t_c) the rebound stays
    bounded; at 1.8x its Hertz term the pair gains energy (rebound > 1). The former limit min(T_R, t_c/2) let
    e = 0 run there: this is the evidence for the dashpot's factor D (0.44 at e = 0). Tolerances: below the limit the
    rebound within 0.2 of e and at most 1.1 (a stable but coarse step: 0.65 for e = 0.5 at 0.31 t_c, 1.05 for
    e = 1 at 0.35 t_c; accuracy is the warning's business, from t_c / 10), any gain above it."""
    v = 10.0
    for factor, check in ((0.95, lambda r: abs(r - e) <= 0.2 and r <= 1.1), (1.8, lambda r: r > 1.0)):
        b = wd.ModelBuilder()
        mat = wd.Material(restitution=e)
        b.add_particle((-0.005 - 5e-6, 0, 0), 0.005, mat, velocity=(v / 2, 0, 0))
        b.add_particle((0.005 + 5e-6, 0, 0), 0.005, mat, velocity=(-v / 2, 0, 0))
        model = b.finalize("cpu", precision="float64")
        report = timestep.time_step_report(model, 1e-9, v)
        hertz = next(bound for name, bound in report["limits"].items() if name.startswith("Hertz"))
        dt = factor * (report["max_dt"] if factor < 1 else hertz)
        if factor > 1:
            with pytest.raises(ValueError, match="above the stability limit"):
                wd.Simulator(model, wd.ContactLaw(rolling=False), dt, gravity=NO_GRAVITY, impact_speed=v)
        sim = wd.Simulator(model, wd.ContactLaw(rolling=False), dt, gravity=NO_GRAVITY, impact_speed=v,
                           time_step_check="off", health_interval=0, check_interval=5)
        sim.step(int(3 * report["contact_time"] / dt) + 20)
        vel = sim.velocities()
        assert check((vel[1, 0] - vel[0, 0]) / v), (e, factor)


def test_fully_damped_column_runs_at_its_refusal_limit():
    """The resting 200-sphere column with e = 0 (D = 0.44): accepted at its refusal limit 0.65 D T_R (0.29 T_R),
    it runs 1500 steps healthy; it fails from 0.32-0.33 T_R, inside the former limit's T_R (session 18)."""
    mat = wd.Material(restitution=0.0)
    kw = dict(n=(5, 5, 8), gap=0.995, speed=0.0, impact_speed=1.0)
    limit = packing(mat, dt=1e-7, **kw).time_step_report()["max_dt"]
    sim = packing(mat, dt=limit, time_step_check="warn", **kw)
    sim.step(1500)
    assert_healthy(sim)


def test_viscous_bridge_bounds_the_time_step():
    """The viscous bridge's dashpot c = 600 pi eta R* at touch: dt above half of 2 m*/c is refused by name (eta
    100 Pa s at dt = 1e-5 s threw grains out of the scene), and the limit is the hand value."""
    b = wd.ModelBuilder()
    b.add_particles(lattice((3, 3, 1)), 0.005, wd.Material())
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    model = b.finalize("cpu")
    m = model.mass_host[0]
    for eta in (10.0, 100.0):
        law = wd.ContactLaw(cohesion=wd.EasoBridge(viscous=True, viscosity=eta))
        expected = 0.5 * 2 * (m / 0.005) / (600 * math.pi * eta)
        if eta == 100.0:
            with pytest.raises(ValueError, match="viscous bridge"):
                wd.Simulator(model, law, 1e-5)
        sim = wd.Simulator(model, law, 1e-7)
        assert sim.time_step_report()["limits"]["viscous bridge"] == pytest.approx(expected, rel=1e-12)
    assert math.isinf(wd.Simulator(model, wd.ContactLaw(), 1e-7).time_step_report()["viscous_time"])


# ---------------------------------------------------------------------- sizes
@pytest.mark.parametrize("diameter", [1e-4, 0.1])
def test_particle_size_extremes(diameter):
    r = diameter / 2
    law = wd.ContactLaw(rolling=True, cohesion=wd.SJKR(18e5))
    sim = packing(wd.Material(rolling_friction=0.2), r=r, law=law, speed=0.05)
    sim.step(2000)
    assert_healthy(sim)


def test_size_ratio_20_to_1():
    """100 small spheres (r = 1 mm) rained at 1 m/s onto a resting 20 mm sphere."""
    big, small = 0.02, 0.001
    b = wd.ModelBuilder()
    mat = wd.Material(rolling_friction=0.2, restitution=0.0)  # the rain stays on the sphere
    b.add_particle((0, 0, big), big, mat)
    grid = lattice((10, 10, 1), small, gap=1.5, origin=(-0.0145, -0.0145, 2 * big + 0.5 * small))
    b.add_particles(grid, small, mat, velocities=np.tile((0.0, 0.0, -1.0), (len(grid), 1)))
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    model = b.finalize("cpu")
    law = wd.ContactLaw(rolling=True, cohesion=wd.SJKR(10e5))
    dt = 0.5 * _recommended(model, law)
    sim = wd.Simulator(model, law, dt, bounds=((-0.1, -0.1, -0.01), (0.1, 0.1, 0.2)))
    steps = int(0.004 / dt)  # 4 ms: the rain has landed on the big sphere
    sim.step(steps)
    assert_healthy(sim)
    assert sim.touch_count.numpy()[0] >= 5  # the big sphere carries many small ones
    ratio = sim.health.ratio.numpy()
    assert np.nanmax(ratio) < 0.5


def test_coincident_centres_are_refused():
    b = wd.ModelBuilder()
    pos = lattice((3, 3, 3))
    pos[13] = pos[4]
    b.add_particles(pos, 0.005, wd.Material())
    with pytest.raises(ValueError, match="particles 4 and 13 have coincident centres"):
        wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-6)


# ---------------------------------------------------------------------- fast impacts
@pytest.mark.parametrize("e", [0.2, 0.9])
def test_head_on_50_m_s_soft_spheres(e):
    """Two 3e8 Pa spheres meeting at 2 x 50 m/s.

    Undamped Hertz would peak at 0.73 R. With the study's e = 0.2 the damping keeps the peak at
    0.46 R: the run stays finite and rebounds with e (within 0.02: the damping model at such
    overlaps is only approximately e). With e = 0.9 the overlap passes overlap_limit = 0.5 and
    the documented overlap error is raised, naming the pair and the remedy.
    """
    sim, t_c = pair(wd.Material(young_modulus=3e8, restitution=e), 100.0, gap=1e-4)
    if e == 0.2:
        assert rebound(sim, 100.0, 200) == pytest.approx(e, abs=0.02)
        assert_healthy(sim)
        return
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(200)
    err = info.value
    assert err.what == "overlap" and err.index in (0, 1) and 0.5 < err.value < 0.8
    assert "overlap_limit" in str(err) and "within the recommended range" in err.hint


@pytest.mark.parametrize("target", ["pair", "wall"])
def test_head_on_50_m_s_stiff_spheres_rebound(target):
    """At 1e10 Pa the same impact peaks at ~0.16 R and rebounds with e within 3%."""
    mat = wd.Material(young_modulus=1e10, restitution=0.5)
    if target == "pair":
        sim, t_c = pair(mat, 100.0, gap=1e-4)
        ratio = rebound(sim, 100.0, 200)
        assert ratio == pytest.approx(0.5, abs=0.015)
    else:
        b = wd.ModelBuilder()
        b.add_particle((0, 0, 0.005 + 1e-4), 0.005, mat, velocity=(0, 0, -50.0))
        b.add_plane((0, 0, 0), (0, 0, 1), wd.Material(young_modulus=1e10, restitution=0.5))
        model = b.finalize("cpu")
        t_c = timestep.model_contact_time(model, 50.0)[0]
        sim = wd.Simulator(model, wd.ContactLaw(rolling=False), t_c / 50, gravity=NO_GRAVITY, impact_speed=50.0,
                           health_interval=1)
        sim.step(200)
        assert sim.velocities()[0, 2] / 50.0 == pytest.approx(0.5, abs=0.015)
    assert_healthy(sim)


# ---------------------------------------------------------------------- strong cohesion
@pytest.mark.parametrize("law", [wd.SJKR(18e5), wd.SJKR(30e5), wd.SJKR(30e5, area="paper"),
                                 wd.EasoBridge(surface_tension=1.8), wd.EasoBridge(surface_tension=3.0)],
                         ids=["ced18e5", "ced30e5", "ced30e5-paper", "st1.8", "st3"])
def test_strong_cohesion_stays_bounded(law):
    sim = packing(wd.Material(rolling_friction=0.2), law=wd.ContactLaw(rolling=True, cohesion=law))
    sim.step(2000)
    assert_healthy(sim)
    if isinstance(law, wd.EasoBridge):
        assert sim.bridges_formed > 0
