"""Health checks, time-step limits, initial-packing checks and input validation of the Simulator."""

import math
import warnings

import numpy as np
import pytest
import warp as wp
from simtools import material, pair_scene, plane_scene

import warp_dem as wd
from warp_dem import timestep
from warp_dem.health import sjkr_strength_limit

R = 0.005  # [m]
RIGID = wd.Material(young_modulus=math.inf, friction=0.35)
NO_GRAVITY = (0.0, 0.0, 0.0)


def lattice(nx=5, ny=5, nz=4, r=R, gap=1.05, origin=(0.0, 0.0, 0.0)):
    """Simple cubic lattice of centres with spacing gap * 2r [m], shape [nx*ny*nz, 3]."""
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    return g * (2 * r * gap) + r + np.asarray(origin)


def box_scene(law=None, *, n=(5, 5, 4), mat=None, velocities=None, precision="float32", **sim_kw):
    """A lattice above a floor plane inside a bounds box; returns the Simulator."""
    mat = mat or wd.Material(rolling_friction=0.2)
    b = wd.ModelBuilder()
    pos = lattice(*n)
    b.add_particles(pos, R, mat, velocities=velocities)
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    sim_kw.setdefault("bounds", ((-0.2, -0.2, -0.01), (0.2, 0.2, 0.3)))
    return wd.Simulator(b.finalize("cpu", precision=precision), law or wd.ContactLaw(), 1e-5, **sim_kw)


@wp.kernel
def _poison(v: wp.array(dtype=wp.vec3), index: int):
    v[index] = wp.vec3(wp.nan, 0.0, 0.0)


def set_row(arr, index, value):
    host = arr.numpy().copy()
    host[index] = value
    arr.assign(host)


# ---------------------------------------------------------------------- failures during a run
def test_non_finite_is_caught_with_checkpoint_and_callbacks(tmp_path):
    path = tmp_path / "failure.npz"
    sim = box_scene(failure_checkpoint=path, health_interval=1, check_interval=50)
    seen = []

    def flush(s, error):  # runs after the checkpoint is written, before the raise
        seen.append((error.what, path.exists()))

    sim.on_failure.append(flush)
    sim.step(100)
    # A NaN appears inside the interval [100, 150), at step 120 (a device sampler, like a real blow-up).
    sim.add_sampler(lambda: wp.launch(_poison, 1, inputs=[sim.v, 17], device=sim.device), every=120)
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(100)
    err = info.value
    assert err.what == "non_finite" and err.index == 17
    # Checked every step: caught at the next one, before the NaN spreads past the listed neighbours.
    assert err.step == 121 and err.time == pytest.approx(121 * 1e-5)
    limits = sim.time_step_report()["limits"]
    assert "velocity" in str(err) and min(limits, key=limits.get) in err.hint  # the governing limit, named
    assert seen == [("non_finite", True)]
    assert err.checkpoint == str(path) and str(path) in str(err)
    # The failure checkpoint holds the last healthy state (start of the failed interval).
    back = wd.Simulator.load(path, device="cpu")
    assert back.step_count == 100 and np.all(np.isfinite(back.velocities()))
    assert "non-finite" in back.checkpoint_meta["failure"]
    # The simulator stays failed: stepping again re-raises instead of integrating NaNs.
    with pytest.raises(wd.SimulationUnstable):
        sim.step(10)


def test_failure_checkpoint_holds_a_checked_state_when_intervals_miss_the_checks(tmp_path):
    # Checks every 30 steps, intervals of 40 + 10 + 50: the state at step 50 was never checked, and a
    # NaN put in at step 40 is still in it. The checkpoint must go back to a state a check passed.
    path = tmp_path / "failure.npz"
    sim = box_scene(failure_checkpoint=path, health_interval=30, check_interval=50)
    sim.step(40)
    set_row(sim.v, 17, (np.nan, 0, 0))
    sim.step(10)
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(50)
    assert info.value.what == "non_finite" and info.value.step == 60
    back = wd.Simulator.load(path, device="cpu")
    assert back.step_count % 30 == 0 and back.step_count < 40
    assert np.all(np.isfinite(back.velocities())) and np.all(np.isfinite(back.positions()))


def test_a_retried_step_after_a_failure_keeps_the_good_checkpoint(tmp_path):
    """Stepping again after a failure raises again and leaves the failure checkpoint at the last good state (the
    retry snapshot the failed state, on the checks' grid after the failed interval, over it)."""
    path = tmp_path / "failure.npz"
    sim = box_scene(failure_checkpoint=path, health_interval=50, check_interval=50)
    sim.step(100)
    sim.add_sampler(lambda: wp.launch(_poison, 1, inputs=[sim.v, 17], device=sim.device), every=120)
    for _ in range(2):
        with pytest.raises(wd.SimulationUnstable):
            sim.step(100)
        back = wd.Simulator.load(path, device="cpu")
        assert back.step_count == 100 and np.all(np.isfinite(back.velocities()))


def test_a_state_broken_between_steps_on_the_grid_writes_no_checkpoint(tmp_path):
    """A NaN written into sim.v between step() calls, at a step on the checks' grid: the next interval's start is no
    checked state, so no checkpoint holds it (it was written, NaN and all, as the last good state); the error says
    why none was written."""
    path = tmp_path / "failure.npz"
    sim = box_scene(failure_checkpoint=path, health_interval=50, check_interval=50)
    sim.step(150)
    set_row(sim.v, 17, (np.nan, 0, 0))
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(50)
    assert info.value.checkpoint is None and not path.exists()
    assert any("last snapshot (step 150) is not finite" in note for note in info.value.__notes__)


@wp.kernel
def _squeeze(x: wp.array(dtype=wp.vec3), centre: wp.vec3):
    i = wp.tid()
    x[i] = centre + (x[i] - centre) * 0.5


def _collapse_at_step_60(sim):
    """Halve every distance to the centre after step 60 (a device sampler, like a real collapse)."""
    centre = wp.vec3(*sim.positions().mean(axis=0).astype(np.float32))
    sim.add_sampler(lambda: wp.launch(_squeeze, sim.model.particle_count, inputs=[sim.x, centre],
                                      device=sim.device), every=60)


def test_collapse_that_also_overflows_the_contact_list_is_reported_as_the_instability(tmp_path):
    # Halving every distance at once latches an overlap failure and overflows the pair list in one
    # interval: the instability (with its checkpoint and callbacks) must win over the CapacityError.
    path = tmp_path / "failure.npz"
    sim = box_scene(gravity=NO_GRAVITY, n=(6, 6, 6), failure_checkpoint=path, health_interval=1, check_interval=50)
    called = []
    sim.on_failure.append(lambda s, error: called.append(error.what))
    sim.step(50)
    _collapse_at_step_60(sim)
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(50)
    assert info.value.what == "overlap" and info.value.step == 61
    assert called == ["overlap"] and path.exists()
    assert any("contact list also overflowed" in note for note in info.value.__notes__)


def test_contact_overflow_advice_covers_the_peak_need():
    # The list's need is tracked as a peak over rebuilds: the advised capacity exceeds the current one.
    sim = box_scene(gravity=NO_GRAVITY, n=(6, 6, 6), health_interval=0, check_interval=50)
    sim.step(50)
    _collapse_at_step_60(sim)
    with pytest.raises(wd.CapacityError) as info:
        sim.step(50)
    advised = int(str(info.value).split("pair_capacity=")[1].split(".")[0])
    assert advised > sim.contacts.capacity


def test_energy_factor_given_on_load_replaces_the_saved_one(tmp_path):
    sim = box_scene(gravity=NO_GRAVITY, velocities=np.full((100, 3), 0.01), health_interval=10)
    sim.step(50)
    path = sim.save(tmp_path / "run.npz")
    off = wd.Simulator.load(path, device="cpu", energy_factor=None)
    off.v.assign(np.full((100, 3), 5.0, dtype=np.float32))  # the energy source the user switched the check off for
    off.step(50)
    strict = wd.Simulator.load(path, device="cpu", energy_factor=3.0)
    strict.v.assign(np.full((100, 3), 5.0, dtype=np.float32))
    with pytest.raises(wd.SimulationUnstable) as info:
        strict.step(50)
    assert info.value.what == "energy" and "limit 3 x" in str(info.value)


def test_deep_overlap_is_caught_with_pair_indices():
    sim = box_scene(health_interval=1, check_interval=20)
    sim.step(20)
    x = sim.positions()
    # Push particle 1 down into particle 0 below it: an overlap of 0.8 of the radius.
    set_row(sim.x, 1, x[0] + (0, 0, 2 * R - 0.8 * R))
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(20)
    err = info.value
    assert err.what == "overlap" and err.index in (0, 1)
    assert err.value == pytest.approx(0.8, abs=0.05)  # checked at the next step: barely moved yet
    assert "particle 0" in str(err) and "particle 1" in str(err)


def test_escape_from_bounds_is_caught():
    # Particle 3 tops its column; shot up at 100 m/s it leaves the 0.3 m high box after ~270 steps.
    # (energy_factor=None: the kick itself is an energy source the energy check would report first.)
    sim = box_scene(health_interval=10, check_interval=400, energy_factor=None)
    set_row(sim.v, 3, (0.0, 0.0, 100.0))
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(400)
    assert info.value.what == "bounds" and info.value.index == 3
    assert 260 <= info.value.step <= 280
    # The excess is the one at detection: at most the 10 steps since the last check at ~100 m/s
    # (1e-2 m; gravity's 2.6 m/s loss leaves a margin), not where the interval's end left it.
    assert 0.0 < info.value.value <= 100.0 * 10 * 1e-5
    assert f"by {info.value.value:.3g} m" in str(info.value)


def test_energy_gain_without_source_is_caught():
    sim = box_scene(gravity=NO_GRAVITY, velocities=np.full((100, 3), 0.01), health_interval=10)
    sim.step(50)
    # An impossible source: every particle is kicked to 5 m/s without NaN or overlap.
    sim.v.assign(np.full((100, 3), 5.0, dtype=np.float32))
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(50)
    assert info.value.what == "energy" and info.value.value > 2.0


def test_health_interval_zero_disables_checks_and_interval_sets_detection_step():
    sim = box_scene(health_interval=0)
    set_row(sim.v, 5, (np.nan, 0, 0))
    sim.step(100)  # no check, no raise
    assert np.isnan(sim.velocities()[5, 0])
    sim = box_scene(health_interval=7, check_interval=50)
    sim.step(30)
    set_row(sim.v, 5, (np.nan, 0, 0))
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(50)
    assert info.value.step == 35  # the first multiple of 7 after step 30


@pytest.mark.parametrize("law", [wd.ContactLaw(rolling=True, cohesion=wd.SJKR(30e5)),
                                 wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=3.0))],
                         ids=["sjkr", "elb"])
def test_healthy_cohesive_settling_with_moving_wall_raises_nothing(law):
    b = wd.ModelBuilder()
    b.add_particles(lattice(4, 4, 4), R, wd.Material(rolling_friction=0.2))
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    b.add_plane((-0.001, 0, 0), (1, 0, 0), RIGID, velocity=(0.2, 0, 0))  # a pusher doing work
    sim = wd.Simulator(b.finalize("cpu"), law, 1e-5, bounds=((-0.1, -0.1, -0.01), (0.2, 0.2, 0.2)),
                       health_interval=10)
    sim.step(3000)
    e = sim.health.energy()
    assert np.all(np.isfinite(sim.positions()))
    assert e["gain"] < 2.0 * e["budget"]


# ---------------------------------------------------------------------- initial packing
def test_initial_deep_overlap_is_refused_with_pair():
    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0.1), (0.04, 0, 0.1), (0.04 + 2 * R - 0.2 * R, 0, 0.1)], R, wd.Material())
    with pytest.raises(ValueError, match=r"particle [12] overlaps particle [12] by .* = 0\.2 of the smaller"):
        wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5)
    # Accepted when the user opts out, and mild overlaps (1% of the radius) pass by default.
    wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-6, initial_overlap_limit=None)
    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0.1), (2 * R - 0.01 * R, 0, 0.1)], R, wd.Material())
    wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5)


def test_coincident_centres_and_wall_overlap_are_refused():
    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0.1), (0.05, 0, 0.1), (0.05, 0, 0.1)], [R, R, 0.5 * R], wd.Material())
    with pytest.raises(ValueError, match="particles 1 and 2 have coincident centres"):
        wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-6)
    b = wd.ModelBuilder()
    b.add_particle((0, 0, 0.5 * R), R, wd.Material())
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    with pytest.raises(ValueError, match="particle 0 overlaps wall 0"):
        wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-6)


def _plane_law_limit(mat, area):
    """Closed form for one sphere of radius R on a wall of its material at delta = 0.5 R (the default limit):
    Hertz push (4/3) E* sqrt(R) delta^1.5 over the plane-cut circle pi (2 R delta - delta^2) or pi R delta."""
    e_eff = mat.young_modulus / (2.0 * (1.0 - mat.poisson_ratio**2))
    delta = 0.5 * R
    push = 4.0 / 3.0 * e_eff * math.sqrt(R) * delta**1.5
    return push, push / (math.pi * (2 * R * delta - delta**2) if area == "intersection" else math.pi * R * delta)


@pytest.mark.parametrize("area", ["intersection", "paper"])
def test_sjkr_cohesion_with_no_equilibrium_is_refused(area):
    mat = wd.Material(young_modulus=5e7, poisson_ratio=0.3, restitution=0.5, friction=0.0)
    model = plane_scene(mat, radius=R, gap=-0.5 * R)
    push, expected = _plane_law_limit(mat, area)
    limit, pair = sjkr_strength_limit(model, area, 0.5)
    assert pair == "particle 0 and wall 0"  # the plane cuts a larger circle than a sphere of the same size
    assert limit == pytest.approx(expected, rel=1e-6)  # E* comes from the kernels' float32 table (6e-8)
    # The kernel agrees: just below the limit the sphere held at 0.5 R is still pushed out, by the 1e-3 of the
    # Hertz force that the pull leaves (float32 rounding of the two terms is ~1e-7 of push: 1e-4 of the net).
    sim = wd.Simulator(model, wd.ContactLaw(cohesion=wd.SJKR((1 - 1e-3) * limit, area=area), rolling=False), 1e-7,
                       gravity=NO_GRAVITY, initial_overlap_limit=None)
    assert sim.forces()[0, 2] == pytest.approx(1e-3 * push, rel=1e-3)
    with pytest.raises(ValueError, match=r"energy_density=.* valid: < .* J/m\^3 .*particle 0 and wall 0"):
        wd.Simulator(model, wd.ContactLaw(cohesion=wd.SJKR(1.001 * limit, area=area)), 1e-7, gravity=NO_GRAVITY,
                     initial_overlap_limit=None)
    with pytest.raises(ValueError, match=r"world_strength\[0\]="):  # named as the user passed it
        wd.Simulator(model, wd.ContactLaw(cohesion=wd.SJKR(1e3, area=area)), 1e-7, gravity=NO_GRAVITY,
                     initial_overlap_limit=None, world_strength=[1.001 * limit])


def test_sjkr_strength_limit_names_the_pair_world_and_spares_the_study():
    soft = wd.Material(young_modulus=5e7, poisson_ratio=0.3)
    limit_pair, pair = sjkr_strength_limit(plane_scene(soft, radius=R, cohesive=False), "intersection", 0.5)
    assert pair == "two particles the size of particle 0"  # a non-cohesive wall does not count
    # Two equal spheres at delta = 0.5 R: R* = R/2, centre distance 1.5 R, a^2 = 0.5*1.5*1.5*3.5 R^2 / 9.
    push = 4 / 3 * 5e7 / (2 * (1 - 0.09)) * math.sqrt(0.5 * R) * (0.5 * R) ** 1.5
    assert limit_pair == pytest.approx(push / (math.pi * 3.9375 / 9 * R * R), rel=1e-6)  # float32 E*, as above
    # The study's material and largest CED (20e5 J/m^3) are more than ten times inside the bound.
    assert sjkr_strength_limit(plane_scene(material(), radius=R), "intersection", 0.5)[0] > 10 * 20e5
    # A batch's per-world CED is checked world by world, and the refusal names the world.
    b = wd.ModelBuilder()
    for k in range(3):
        b.begin_world()
        b.add_particle((0.1 * k, 0, 0.02), R, soft)
    model = b.finalize("cpu")
    law = wd.ContactLaw(cohesion=wd.SJKR(1e5))
    wd.Simulator(model, law, 1e-6, world_strength=[1e5, 2e5, 3e5])
    with pytest.raises(ValueError, match=r"world_strength\[1\]="):
        wd.Simulator(model, law, 1e-6, world_strength=[1e5, 2 * limit_pair, 3e5])


def test_sjkr_bound_matches_the_kernel_for_unequal_spheres():
    # A sphere of radius R against one of 3 R, held at 0.5 R: the limiting pair (R* = 0.75 R), and the kernel's
    # exact intersection circle leaves 1e-3 of the Hertz push at 0.999 of the bound, as for the plane.
    mat = wd.Material(young_modulus=5e7, poisson_ratio=0.3, restitution=0.5, friction=0.0)
    model = pair_scene(mat, r_a=R, r_b=3 * R, gap=-0.5 * R)
    limit, pair = sjkr_strength_limit(model, "intersection")
    assert pair == "particles 0 and 1"
    r_eff, delta = 0.75 * R, 0.5 * R
    push = 4 / 3 * 5e7 / (2 * (1 - 0.09)) * math.sqrt(r_eff) * delta**1.5
    sim = wd.Simulator(model, wd.ContactLaw(cohesion=wd.SJKR((1 - 1e-3) * limit), rolling=False), 1e-7,
                       gravity=NO_GRAVITY, initial_overlap_limit=None)
    assert -sim.forces()[0, 0] == pytest.approx(1e-3 * push, rel=1e-3)  # particle 0 is pushed towards -x


def test_sjkr_bound_per_world_reads_each_worlds_materials_and_walls():
    soft, stiff = wd.Material(young_modulus=1e7), wd.Material(young_modulus=3e8)
    b = wd.ModelBuilder()
    for k, mat in enumerate((soft, stiff)):
        b.begin_world()
        b.add_particle((0.1 * k, 0, 0.02), R, mat)
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    model = b.finalize("cpu")
    law = wd.ContactLaw(cohesion=wd.SJKR(1e5))
    soft_limit = sjkr_strength_limit(model, "intersection", world=0)[0]
    stiff_limit = sjkr_strength_limit(model, "intersection", world=1)[0]
    assert stiff_limit == pytest.approx(30 * soft_limit, rel=1e-6)  # the bound is proportional to E*
    wd.Simulator(model, law, 1e-6, world_strength=[0.9 * soft_limit, 0.9 * stiff_limit])  # each within its own
    with pytest.raises(ValueError, match=r"world_strength\[0\]=.*two particles the size of particle 0"):
        wd.Simulator(model, law, 1e-6, world_strength=[1.1 * soft_limit, 1e5])
    with pytest.raises(ValueError, match=r"world_strength\[1\]="):
        wd.Simulator(model, law, 1e-6, world_strength=[0.5 * soft_limit, 1.1 * stiff_limit])
    # A batch gives each world its own wall material in the kernels' wall table; the bound reads it there.
    table = model.wall_table.numpy().reshape(len(model.materials), 1, -1)  # [material, wall, column]
    table[1, 0, 0] = table[0, 0, 0]  # world 1's grains meet the wall with the soft grain's E* on a rigid wall
    model.wall_table.assign(table.reshape(-1))
    e_wall, delta = 1e7 / (1 - 0.09), 0.5 * R  # the plane cuts pi (2 R delta - delta^2) = 0.75 pi R^2
    expected = 4 / 3 * e_wall * math.sqrt(R) * delta**1.5 / (0.75 * math.pi * R * R)
    assert sjkr_strength_limit(model, "intersection", world=1) == (pytest.approx(expected, rel=1e-6),
                                                                    "particle 1 and wall 0")


def test_sjkr_bound_stops_at_half_the_radius():
    mat = wd.Material(young_modulus=5e7, poisson_ratio=0.3)
    model = plane_scene(mat, radius=R)
    at_half = sjkr_strength_limit(model, "intersection", 0.5)[0]
    assert sjkr_strength_limit(model, "intersection", 2.0)[0] == at_half  # Hertz means nothing deeper
    assert sjkr_strength_limit(model, "intersection", 0.25)[0] < at_half
    wd.Simulator(model, wd.ContactLaw(cohesion=wd.SJKR(1e5)), 1e-6, overlap_limit=2.0)  # no division by zero


def test_sjkr_collapse_below_the_static_bound_names_the_cohesion():
    # At 0.9 of the bound the static equilibrium is inside the limit (about 0.4 R), but a sphere pulled in from
    # rest with little damping (e = 0.9) overshoots it (undamped about 1.6 x) past 0.5 R: the overlap check
    # fires, and its hint names the cohesion and the bound.
    mat = wd.Material(young_modulus=5e7, poisson_ratio=0.3, restitution=0.9, friction=0.0)
    model = plane_scene(mat, radius=R, gap=-1e-3 * R)
    limit, _ = sjkr_strength_limit(model, "intersection", 0.5)
    sim = wd.Simulator(model, wd.ContactLaw(cohesion=wd.SJKR(0.9 * limit), rolling=False), 1e-6, gravity=NO_GRAVITY,
                       health_interval=1)
    with pytest.raises(wd.SimulationUnstable, match="overlaps wall 0") as info:
        sim.step(3000)
    assert info.value.what == "overlap"
    assert f"contacts settle within overlap_limit only below CED {limit:.3g}" in info.value.hint


# ---------------------------------------------------------------------- time step
def test_rayleigh_and_hertz_times_match_hand_values():
    mat = wd.Material(density=2750, young_modulus=3e8, poisson_ratio=0.3)
    g = 3e8 / 2.6
    expected = math.pi * R * math.sqrt(2750 / g) / (0.1631 * 0.3 + 0.8766)
    assert timestep.rayleigh_time(R, 2750, 3e8, 0.3) == pytest.approx(expected, rel=1e-12)
    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0.1), (0.05, 0, 0.1)], [R, 2 * R], mat)
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-6, impact_speed=2.0)
    rep = sim.time_step_report()
    assert rep["rayleigh_time"] == pytest.approx(expected, rel=1e-12) and rep["rayleigh_particle"] == 0
    m = 2750 * 4 / 3 * math.pi * R**3
    e_eff = 3e8 / (2 * (1 - 0.09))
    t_c = 2.87 * ((m / 2) ** 2 / (R / 2 * e_eff**2 * 2.0)) ** 0.2  # shortest: two of the small spheres
    assert rep["contact_time"] == pytest.approx(t_c, rel=1e-12)
    assert rep["rayleigh_fraction"] == pytest.approx(1e-6 / expected)
    assert rep["status"] == "ok" and "Rayleigh" in rep["line"] and "%" in rep["line"]


def test_hertz_contact_time_matches_simulated_impact():
    """An elastic (e = 1) head-on impact lasts t_c = 2.87 (m*^2/(R* E*^2 v))^(1/5).

    Tolerance 2%: the step (t_c/200) resolves the duration to 0.5%, float32 overlap adds less.
    """
    v = 2.0
    mat = wd.Material(restitution=1.0)
    b = wd.ModelBuilder()
    b.add_particle((-R - 1e-5, 0, 0), R, mat, velocity=(v / 2, 0, 0))
    b.add_particle((R + 1e-5, 0, 0), R, mat, velocity=(-v / 2, 0, 0))
    probe = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=False), 1e-9, gravity=NO_GRAVITY, impact_speed=v)
    t_c = probe.time_step_report()["contact_time"]
    dt = t_c / 200
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=False), dt, gravity=NO_GRAVITY, impact_speed=v,
                       check_interval=1)
    touching = 0
    for _ in range(400):
        sim.step(1)
        touching += int(sim.touch_count.numpy()[0] > 0)
    assert touching * dt == pytest.approx(t_c, rel=0.02)


def test_time_step_warns_and_refuses_with_named_limit():
    b = wd.ModelBuilder()
    b.add_particles(lattice(3, 3, 2), R, wd.Material())
    model = b.finalize("cpu")
    t_r = timestep.model_rayleigh_time(model)[0]
    with pytest.warns(UserWarning, match="Rayleigh"):
        wd.Simulator(model, wd.ContactLaw(), 0.35 * t_r, impact_speed=1.0)  # above 0.3 T_R, below 0.65 D T_R
    with pytest.raises(ValueError, match=r"dt=.* is above the stability limit .*Use dt <="):
        wd.Simulator(model, wd.ContactLaw(), 1.5 * t_r, impact_speed=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        wd.Simulator(model, wd.ContactLaw(), 0.1 * t_r, impact_speed=1.0)  # no warning
        wd.Simulator(model, wd.ContactLaw(), 1.5 * t_r, impact_speed=1.0, time_step_check="off")
    with pytest.warns(UserWarning, match="unstable"):
        wd.Simulator(model, wd.ContactLaw(), 1.5 * t_r, impact_speed=1.0, time_step_check="warn")


# ---------------------------------------------------------------------- input validation
@pytest.mark.parametrize("kw, name", [
    (dict(dt=-1.0), "dt"), (dict(dt=float("nan")), "dt"), (dict(dt="1e-5"), "dt"),
    (dict(gravity=(0, 0)), "gravity"), (dict(gravity=(0, 0, np.inf)), "gravity"),
    (dict(skin=0.0), "skin"), (dict(skin="big"), "skin"), (dict(check_interval=0), "check_interval"),
    (dict(check_interval=2.5), "check_interval"), (dict(pair_capacity=0), "pair_capacity"),
    (dict(wall_slots=0), "wall_slots"), (dict(world_strength=[1.0, 2.0]), "world_strength"),
    (dict(health_interval=-1), "health_interval"), (dict(overlap_limit=0.0), "overlap_limit"),
    (dict(energy_factor=-2.0), "energy_factor"), (dict(initial_overlap_limit=-0.1), "initial_overlap_limit"),
    (dict(bounds=((0, 0, 0), (1, 1))), "bounds"), (dict(bounds=((1, 1, 1), (0, 0, 0))), "bounds"),
    (dict(time_step_check="maybe"), "time_step_check"), (dict(impact_speed=0.0), "impact_speed"),
    (dict(failure_checkpoint=3), "failure_checkpoint"), (dict(failure_checkpoint="/no/such/dir/f.npz"),
                                                         "failure_checkpoint"),
    (dict(bounds=((0.1, 0.1, 0.1), (1, 1, 1))), "bounds"),  # the particle starts outside
    (dict(world_strength=[1.0]), "world_strength"),  # a law without cohesion: it was stored and ignored
])
def test_bad_simulator_arguments_name_the_parameter(kw, name):
    b = wd.ModelBuilder()
    b.add_particle((0, 0, 0.1), R, wd.Material())
    args = dict(dt=1e-5)
    args.update(kw)
    dt = args.pop("dt")
    with pytest.raises(ValueError, match=rf"^{name}=.* is out of range; valid: "):
        wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), dt, **args)



@pytest.mark.parametrize("call, match", [
    (lambda b: b.add_particles(np.zeros((3, 3)), np.full(2, R), wd.Material()),
     r"^radii.shape=\(2,\) .* \(\) or \(3,\)"),
    (lambda b: b.add_particles(np.zeros((3, 2)), R, wd.Material()), r"^positions.shape=\(3, 2\) .* \[N, 3\] \[m\]"),
    (lambda b: b.add_particles(np.zeros((3, 3)), R, wd.Material(), velocities=np.zeros((2, 3))),
     r"^velocities.shape=\(2, 3\) .* \(3, 3\)"),
    (lambda b: b.add_particles(np.zeros((3, 3)), R, wd.Material(), angular_velocities=np.zeros(9)),
     r"^angular_velocities.shape=\(9,\)"),
])
def test_bad_builder_shapes_name_the_array(call, match):
    with pytest.raises(ValueError, match=match):
        call(wd.ModelBuilder())


def test_unknown_device_lists_the_valid_ones():
    b = wd.ModelBuilder()
    b.add_particle((0, 0, 0.1), R, wd.Material())
    with pytest.raises(ValueError, match=r"^device 'gpu' is not available .*; valid: .*cpu"):
        b.finalize("gpu")


@pytest.mark.parametrize("steps", [-1, 2.5, "10", float("inf")])
def test_bad_step_counts_name_the_parameter(steps):
    sim = box_scene(n=(2, 2, 1))
    with pytest.raises(ValueError, match=r"^steps=.* is out of range"):
        sim.step(steps)
    sim.step(10.0)  # an integral float is fine
    with pytest.raises(ValueError, match=r"^every="):
        sim.add_sampler(lambda: None, every=0)


def test_bad_step_callbacks_and_switches_are_refused_before_any_step():
    """A progress or monitor that is not callable fails before the state moves (it failed after an interval);
    use_graphs must be a bool; inf is no way to turn a health check off (None is, where it may be off)."""
    sim = box_scene(n=(2, 2, 1))
    with pytest.raises(ValueError, match=r"^progress=5 is out of range"):
        sim.step(100, progress=5)
    sim.monitors.append("not callable")
    with pytest.raises(ValueError, match=r"^monitors\[0\]='not callable'"):
        sim.step(100)
    assert sim.step_count == 0
    for name, value in (("use_graphs", "no"), ("overlap_limit", math.inf), ("energy_factor", math.inf),
                        ("initial_overlap_limit", math.inf)):
        with pytest.raises(ValueError, match=f"^{name}="):
            wd.Simulator(sim.model, sim.law, sim.dt, **{name: value})


def test_energy_budget_is_per_world():
    """A world that gains energy with no source fails even when another world of the batch is losing far
    more potential energy: budgets are not pooled across worlds. World 0 is a falling lattice (its
    potential-energy drop, about m g x 5 mm per particle, would hide a small gain elsewhere); world 1 is one
    sphere at rest on the floor that is given 0.05 m/s by hand (1.25e-3 m J against a budget of about
    5e-7 m J: a 2500 x gain, far past the 2 x limit)."""
    mat = wd.Material(rolling_friction=0.2)
    b = wd.ModelBuilder()
    b.add_particles(lattice(5, 5, 4, origin=(0.0, 0.0, 0.005)), R, mat)
    b.begin_world()
    lone = b.add_particle((0.05, 0.05, R), R, mat)
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5, check_interval=20,
                       bounds=((-0.2, -0.2, -0.01), (0.2, 0.2, 0.3)))
    sim.step(20)
    v = sim.v.numpy()
    v[lone] = (0.05, 0.0, 0.0)
    sim.v.assign(v)
    with pytest.raises(wd.SimulationUnstable, match="world 1") as err:
        sim.step(200)
    assert err.value.what == "energy"


def test_one_check_latches_every_world_and_every_particle_failure_together():
    """World 0 gets a NaN and world 1 an energy gain before the same check: both are latched at that
    check's step (each world's verdict is written first, then one thread latches them all; before, the
    first world to fail latched alone and hid the others' failures)."""
    mat = wd.Material(rolling_friction=0.2)
    b = wd.ModelBuilder()
    b.add_particles(lattice(3, 3, 2), R, mat)
    b.begin_world()
    lone = b.add_particle((0.05, 0.05, R), R, mat)
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5, check_interval=20, health_interval=10,
                       bounds=((-0.2, -0.2, -0.01), (0.2, 0.2, 0.3)))
    sim.step(20)
    v = sim.v.numpy()
    v[lone] = (0.05, 0.0, 0.0)
    v[4] = (np.nan, 0.0, 0.0)
    sim.v.assign(v)
    with pytest.raises(wd.SimulationUnstable) as info:
        sim.step(20)
    assert info.value.what == "non_finite" and info.value.step == 30
    assert "non_finite" in str(info.value) and "energy" in str(info.value)


def test_failure_checkpoint_taken_before_a_re_sort_loads_in_its_own_order(tmp_path):
    """The snapshot is in the device order of its step; a re-sort after it must not relabel its particles
    (it was saved with the order of the failure's step: positions 40 mm off)."""
    rng = np.random.default_rng(1)
    path = tmp_path / "failure.npz"
    sim = box_scene(gravity=NO_GRAVITY, energy_factor=None, velocities=rng.uniform(-1, 1, (100, 3)),
                    check_interval=50, health_interval=30, failure_checkpoint=path)
    sim.step(180)
    at_180 = sim.positions().copy()
    sim.step(10)  # off the checks' grid: the snapshot stays the one of step 180
    sim.reorder(np.random.default_rng(2).permutation(100))
    set_row(sim.v, 17, (np.nan, 0, 0))
    with pytest.raises(wd.SimulationUnstable):
        sim.step(50)
    back = wd.Simulator.load(path, device="cpu")
    assert back.step_count == 180
    np.testing.assert_array_equal(back.positions(), at_180)


def test_a_loaded_state_off_the_checks_grid_still_gets_a_failure_checkpoint(tmp_path):
    sim = box_scene(check_interval=50, health_interval=50)
    sim.step(30)
    saved = sim.save(tmp_path / "run.npz")
    path = tmp_path / "failure.npz"
    back = wd.Simulator.load(saved, device="cpu", failure_checkpoint=path)
    back.add_sampler(lambda: wp.launch(_poison, 1, inputs=[back.v, 17], device=back.device), every=40)  # after 40
    with pytest.raises(wd.SimulationUnstable) as info:
        back.step(100)
    assert info.value.checkpoint == str(path)
    assert wd.Simulator.load(path, device="cpu").step_count == 30


def test_energy_sums_are_float64_to_rounding():
    """The health monitor's elastic energy of two float64 spheres overlapping by 1e-5 m equals (8/15) E* sqrt(R*)
    delta^2.5 to 1e-12 (a factor 8/15 folded in float32 inside the kernel left 5.2e-8)."""
    r, delta = 0.005, 1e-5
    mat = wd.Material()
    b = wd.ModelBuilder()
    b.add_particles([(0.0, 0.0, 0.0), (2 * r - delta, 0.0, 0.0)], r, mat)
    sim = wd.Simulator(b.finalize("cpu", precision="float64"), wd.ContactLaw(), 1e-7, gravity=(0.0, 0.0, 0.0),
                       initial_overlap_limit=None)
    sums = sim.health.measure()[3]
    e_star = mat.young_modulus / (2 * (1 - mat.poisson_ratio**2))
    expected = 8 / 15 * e_star * math.sqrt(r / 2) * delta**2.5
    assert sums[2] == pytest.approx(expected, rel=1e-12, abs=0)  # SUM_EL of the one world (no abs: it is ~1e-9 J)


def test_input_arrays_are_copied_when_taken_in():
    # A float64 array passed to the builder or the Simulator and changed afterwards must not move the scene.
    b = wd.ModelBuilder()
    pos = np.array([[0.0, 0.0, 0.02]])
    vel = np.array([[0.0, 0.0, -1.0]])
    b.add_particles(pos, R, wd.Material(), velocities=vel)
    pos[:, 2] += 0.05
    vel[:] = 0.0
    point = np.zeros(3)
    b.add_plane(point, (0, 0, 1), RIGID)
    point[2] = 0.5
    origin = np.array([-0.1, -0.1, 0.1])
    b.add_rect_wall(origin, (0.2, 0, 0), (0, 0.2, 0), RIGID)
    origin[2] = 0.0
    verts = np.array([[-0.1, -0.1, 0.2], [0.1, -0.1, 0.2], [0.0, 0.1, 0.2]])
    b.add_mesh_wall(verts, [[0, 1, 2]], RIGID)
    verts[:, 2] = 0.01
    model = b.finalize("cpu")
    assert model.initial_positions[0, 2] == pytest.approx(0.02, abs=1e-9)
    assert model.initial_velocities[0, 2] == pytest.approx(-1.0, abs=1e-9)
    assert [w.point[2] for w in model.walls[:2]] == [0.0, 0.1]
    assert np.all(model.walls[2].vertices[:, 2] == 0.2)
    gravity = np.array([0.0, 0.0, -9.81])
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.ones(3)
    sim = wd.Simulator(model, wd.ContactLaw(), 1e-5, gravity=gravity, bounds=(lo, hi), health_interval=1)
    gravity[:] = 0.0
    lo[2] = 0.5  # would put the particle outside at the next health check
    sim.step(10)
    # 10 float32 kicks round to ~1e-6; the gravity the changed array would give (none) is 1e-3 away.
    assert sim.velocities()[0, 2] == pytest.approx(-1.0 - 9.81 * 1e-4, abs=1e-5)
