"""Cohesion (issue 3): SJKR and the Easo liquid bridge against their closed forms (REFERENCE.md §1).

The force-separation pathways of the study's Fig. 2 are driven at prescribed positions (zero
velocity, so only the elastic and cohesive terms act) with ``simtools.evaluate``: positions are
set, the list is rebuilt (history carried as in a run) and the force kernel evaluated once.
Pathway checks run in float64 so that they test the law, not float32 rounding.
"""

import math

import numpy as np
import pytest
import reference as ref
from scipy.optimize import brentq
from simtools import RADIUS, evaluate, material, pair_scene, plane_scene

import warp_dem as wd

E, NU, RHO = 3e8, 0.3, 2750.0
NO_GRAVITY = (0.0, 0.0, 0.0)
ES = ref.e_star(E, NU, E, NU)
THETA = math.radians(40.0)


def pair_positions(gap, r_a=RADIUS, r_b=RADIUS):
    d = r_a + r_b + gap
    return np.array([[-0.5 * d, 0.0, 0.0], [0.5 * d, 0.0, 0.0]])


def expected_pair_force(gap, r_a, r_b, attraction):
    """x-force on particle 0 (left) [N]: attraction pulls it towards +x, Hertz pushes it to -x."""
    rs = ref.r_star(r_a, r_b)
    return attraction - float(ref.hertz_force(-gap, rs, ES))


# float64 kernel vs float64 reference: 1e-9 relative (plus 1e-15 N absolute for exact zeros) is
# ~1e6 ulp of slack for reordered arithmetic, and far below any error in a factor or exponent.
def assert_force(actual, expected):
    assert actual == pytest.approx(expected, rel=1e-9, abs=1e-15)


# ----------------------------------------------------------------------------- SJKR


@pytest.mark.parametrize("area", ["intersection", "paper"])
def test_sjkr_pathway(area):
    """SJKR: F = k_n delta - A CED while overlapping, exactly zero at and beyond zero overlap."""
    ced = 18e5
    r_a, r_b = RADIUS, 0.7 * RADIUS
    law = wd.ContactLaw(cohesion=wd.SJKR(energy_density=ced, area=area))
    sim = wd.Simulator(pair_scene(material(), r_a=r_a, r_b=r_b, gap=1e-4, precision="float64"), law, dt=1e-6,
                       gravity=NO_GRAVITY)
    rs = ref.r_star(r_a, r_b)
    small = -np.geomspace(1e-9, 2e-5, 10)  # the net-attractive range lies below delta_eq ~ 2e-6..7e-6 m
    gaps = np.concatenate([np.linspace(1e-4, -5e-5, 16), small, np.linspace(-5e-5, 1e-4, 16), [0.0, 1e-9]])
    attractive = 0
    for gap in gaps:
        f, _ = evaluate(sim, pair_positions(gap, r_a, r_b))
        delta = -gap
        if area == "paper":
            a = ref.sjkr_area_paper(delta, rs)
        else:
            a = ref.sjkr_area_intersection(r_a + r_b + gap, r_a, r_b)
        coh = ref.sjkr_attraction(delta, a, ced)
        assert_force(f[0, 0], expected_pair_force(gap, r_a, r_b, coh))
        assert f[1, 0] == -f[0, 0]
        if gap >= 0:
            assert f[0, 0] == 0.0  # the bond breaks at zero overlap, no force outside contact
        attractive += int(f[0, 0] > 0)
    assert attractive >= 4  # the pathway crossed the net-attractive range of small overlaps
    # The intersection circle is ~2 pi R* delta, twice the paper's pi R* delta (REFERENCE §1).
    delta = 1e-6
    ratio = ref.sjkr_area_intersection(r_a + r_b - delta, r_a, r_b) / ref.sjkr_area_paper(delta, rs)
    assert ratio == pytest.approx(2.0, rel=1e-3)


# ----------------------------------------------------------------------------- Easo bridge


def elb_setup(liquid_fraction, *, rupture_cap=1.1, st=1.8, r_a=RADIUS, r_b=RADIUS):
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=st, liquid_fraction=liquid_fraction,
                                               contact_angle=THETA, rupture_cap=rupture_cap))
    volume = ref.bridge_volume(r_a, r_b, liquid_fraction, liquid_fraction)
    d_rup = ref.rupture_distance(volume, THETA, r_a + r_b, rupture_cap)
    model = pair_scene(material(), r_a=r_a, r_b=r_b, gap=0.5 * d_rup, precision="float64")
    sim = wd.Simulator(model, law, dt=1e-6, gravity=NO_GRAVITY)
    return sim, volume, d_rup


@pytest.mark.parametrize("liquid_fraction, rupture_cap, governs", [
    (0.05, 1.1, "cap"),  # the study's default: 0.1 (R_i + R_j) caps Eq. 9
    (0.001, 1.1, "eq9"),  # little liquid: Eq. 9 is below the cap
    (0.05, None, "eq9"),  # cap disabled
])
def test_elb_pathway(liquid_fraction, rupture_cap, governs):
    """ELB: no force before the first touch; F_max at touch and while overlapping; attraction
    continuous across the gap up to D_rupture; zero beyond; re-forms only on a new touch."""
    r_a, r_b = RADIUS, 0.6 * RADIUS
    st = 1.8
    sim, volume, d_rup = elb_setup(liquid_fraction, rupture_cap=rupture_cap, st=st, r_a=r_a, r_b=r_b)
    eq9 = (1 + 0.5 * THETA) * volume ** (1 / 3)
    cap = (1.1 - 1) * (r_a + r_b)
    assert (d_rup == cap) if governs == "cap" else (d_rup == eq9 and (rupture_cap is None or eq9 < cap))
    f_max = ref.easo_force(st, volume, THETA, r_a, r_b, 0.0)

    def check(gap, bridged):
        f, _ = evaluate(sim, pair_positions(gap, r_a, r_b))
        coh = ref.easo_force(st, volume, THETA, r_a, r_b, gap) if bridged else 0.0
        assert_force(f[0, 0], expected_pair_force(gap, r_a, r_b, coh))
        assert f[1, 0] == -f[0, 0]
        return f[0, 0]

    # Approach from 0.5 D_rupture: never touched, so no bridge and no force.
    for gap in np.linspace(0.5, 0.01, 6) * d_rup:
        assert check(gap, False) == 0.0
    assert sim.bridges_formed == 0 and sim.live_bridges == 0
    # First touch (delta = 0): the bridge forms at F_max.
    assert check(0.0, True) == pytest.approx(f_max, rel=1e-9)
    assert sim.bridges_formed == 1 and sim.live_bridges == 1
    # Penetration: F_L stays at its D = 0 value, Hertz repulsion grows.
    for gap in np.linspace(0.0, -4e-5, 5):
        check(gap, True)
    # Separation: attraction decays continuously with D and acts up to D_rupture.
    previous = math.inf
    for frac in (0.0, 0.001, 0.1, 0.3, 0.6, 0.9, 0.999):
        value = check(frac * d_rup, True)
        assert 0 < value <= previous
        previous = value
    assert sim.live_bridges == 1 and sim.bridges_ruptured == 0
    # Continuity at the touch point: from the touching side (delta -> 0+) and the gap side.
    assert check(1e-12, True) == pytest.approx(f_max, rel=1e-6)
    # Rupture at D >= D_rupture.
    assert check(1.0001 * d_rup, False) == 0.0
    assert sim.bridges_ruptured == 1 and sim.live_bridges == 0
    # Coming back without touching: a ruptured bridge does not re-form.
    for frac in (0.9, 0.5, 0.01):
        assert check(frac * d_rup, False) == 0.0
    assert sim.bridges_formed == 1
    # A new touch re-forms it.
    check(-1e-6, True)
    assert sim.bridges_formed == 2 and sim.live_bridges == 1
    check(0.5 * d_rup, True)
    assert sim.live_bridges == 1


@pytest.mark.parametrize("cohesion", ["sjkr_intersection", "sjkr_paper", "elb"])
def test_cohesive_contacts_damp_with_the_elastic_stiffness_only(cohesion):
    """REFERENCE.md section 1: the dashpots use the Hertz stiffness alone, never one that includes the cohesive
    pull. A moving cohesive contact (approach 0.1 m/s, e = 0.3, a tangential stick and a spin) against
    reference.contact_step with the law's attraction: force and torque to 1e-9 (float64; see assert_force). The
    static cohesion tests hold the pair still or use e = 1, where any damping rule passes."""
    r_a, r_b, delta = RADIUS, 0.7 * RADIUS, 3e-6
    mat = material(restitution=0.3, friction=0.5)
    if cohesion == "elb":
        law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=1.8, liquid_fraction=0.05, contact_angle=THETA),
                            rolling=False)
        attraction = ref.easo_force(1.8, ref.bridge_volume(r_a, r_b, 0.05, 0.05), THETA, r_a, r_b, 0.0)
    else:
        area = cohesion.split("_")[1]
        law = wd.ContactLaw(cohesion=wd.SJKR(energy_density=18e5, area=area), rolling=False)
        d = r_a + r_b - delta
        attraction = 18e5 * (ref.sjkr_area_paper(delta, ref.r_star(r_a, r_b)) if area == "paper"
                             else ref.sjkr_area_intersection(d, r_a, r_b))
    sim = wd.Simulator(pair_scene(mat, r_a=r_a, r_b=r_b, gap=-delta, precision="float64"), law, dt=1e-6,
                       gravity=NO_GRAVITY)
    x = pair_positions(-delta, r_a, r_b)
    v = np.array([[0.05, 1e-3, 0.0], [-0.05, -1e-3, 0.0]])  # v_n = 0.1 m/s closing, a small slip (stick)
    w = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -1.0]])
    f, t = evaluate(sim, x, v, w)
    if cohesion == "elb":
        assert sim.live_bridges == 1  # formed at this first touch: its pull is F_max
    gs = ref.g_star(E, NU, E, NU)
    m_a, m_b = ref.sphere_mass(r_a, RHO), ref.sphere_mass(r_b, RHO)
    f_ref, t_ref = ref.contact_step(x[0], x[1], v[0], v[1], w[0], w[1], r_a, r_b, m_a, m_b, ES, gs, 0.3, 0.5, 0.0,
                                    sim.dt, attraction=attraction, rolling=False)[:2]
    undamped = ref.contact_step(x[0], x[1], np.zeros(3), np.zeros(3), w[0], w[1], r_a, r_b, m_a, m_b, ES, gs, 0.3,
                                0.5, 0.0, sim.dt, attraction=attraction, rolling=False)[0]
    assert abs(f_ref[0] - undamped[0]) > 0.1 * abs(f_ref[0])  # the dashpot matters here: the check has teeth
    np.testing.assert_allclose(f[0], f_ref, rtol=0, atol=1e-9 * np.linalg.norm(f_ref))
    np.testing.assert_allclose(t[0], t_ref, rtol=0, atol=1e-9 * np.linalg.norm(t_ref) + 1e-18)


def test_a_bridge_across_a_gap_pulls_along_the_normal_only():
    """REFERENCE.md section 1: at negative overlap only the attractive normal force acts. A bridged pair pulled
    apart to a gap, moving tangentially and spinning: the force is F_L along the line of centres (no tangential,
    damping or rolling part) and there is no torque; float64, 1e-9 as in assert_force."""
    r_a, r_b = RADIUS, 0.6 * RADIUS
    sim, volume, d_rup = elb_setup(0.05, r_a=r_a, r_b=r_b)
    evaluate(sim, pair_positions(-1e-6, r_a, r_b))  # the first touch forms the bridge
    gap = 0.4 * d_rup
    v = np.array([[0.02, 0.3, -0.1], [-0.01, -0.2, 0.4]])
    w = np.array([[5.0, -3.0, 8.0], [-2.0, 6.0, 1.0]])
    f, t = evaluate(sim, pair_positions(gap, r_a, r_b), v, w)
    pull = ref.easo_force(1.8, volume, THETA, r_a, r_b, gap)
    assert sim.live_bridges == 1 and pull > 0
    np.testing.assert_allclose(f[0], [pull, 0.0, 0.0], rtol=0, atol=1e-9 * pull)
    np.testing.assert_allclose(f[1], [-pull, 0.0, 0.0], rtol=0, atol=1e-9 * pull)
    assert np.all(t == 0.0)


def test_elb_friction_includes_cohesion_option():
    """friction_includes_cohesion: the Coulomb limit uses |F_hertz + damping - F_L| instead of |F_hertz + damping|."""
    st, f_liq = 1.8, 0.05
    delta, v_t = 2e-6, 0.3  # small overlap and fast sliding: the Coulomb limit acts
    r = RADIUS
    volume = ref.bridge_volume(r, r, f_liq, f_liq)
    f_l = ref.easo_force(st, volume, THETA, r, r, 0.0)
    mat = material(friction=0.5, restitution=1.0)
    m = ref.sphere_mass(r, RHO)
    gs = ref.g_star(E, NU, E, NU)
    x = pair_positions(-delta)
    v = np.array([[0.0, 0.5 * v_t, 0.0], [0.0, -0.5 * v_t, 0.0]])
    for includes in (False, True):
        law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=st, liquid_fraction=f_liq, contact_angle=THETA),
                            friction_includes_cohesion=includes, rolling=False)
        sim = wd.Simulator(pair_scene(mat, gap=-delta, precision="float64"), law, dt=1e-5, gravity=NO_GRAVITY)
        f, _ = evaluate(sim, x, v)
        f_ref, _, _, _, _, sliding = ref.contact_step(x[0], x[1], v[0], v[1], np.zeros(3), np.zeros(3), r, r, m, m,
                                                      ES, gs, 1.0, 0.5, 0.0, sim.dt, attraction=f_l, rolling=False,
                                                      friction_includes_cohesion=includes)
        assert sliding
        np.testing.assert_allclose(f[0], f_ref, rtol=1e-9)
        hertz = float(ref.hertz_force(delta, ref.r_star(r, r), ES))
        expected_limit = 0.5 * (abs(hertz - f_l) if includes else hertz)
        assert abs(f[0, 1]) == pytest.approx(expected_limit, rel=1e-9)


# ----------------------------------------------------------------------------- walls


@pytest.mark.parametrize("cohesion", ["sjkr-intersection", "sjkr-paper", "elb"])
def test_wall_cohesion(cohesion):
    """Particle-wall cohesion (R_wall = inf) follows the wall formulas; cohesive=False disables it."""
    r = RADIUS
    ced, st, f_liq, theta_w = 12e5, 1.5, 0.02, math.radians(20.0)
    if cohesion.startswith("sjkr"):
        law = wd.ContactLaw(cohesion=wd.SJKR(energy_density=ced, area=cohesion.split("-")[1]))
        reach = 0.0
    else:
        law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=st, liquid_fraction=f_liq, contact_angle=THETA))
        volume = ref.wall_bridge_volume(r, f_liq)
        theta = 0.5 * (THETA + theta_w)
        # The wall bridge holds half the particle's liquid; the cap uses 2 R (R_1 = R_2 = R_i).
        reach = ref.rupture_distance(volume, theta, 2 * r)
    wall_mat = material(contact_angle=theta_w)
    gaps = [0.5 * reach + 1e-5, 0.0, -1e-5, -4e-5, 0.0, 0.3 * reach, 0.95 * reach, 1.01 * reach]
    for cohesive in (True, False):
        sim = wd.Simulator(plane_scene(material(), wall_mat, gap=gaps[0], cohesive=cohesive, precision="float64"),
                           law, dt=1e-6, gravity=NO_GRAVITY)
        bridged = False
        for gap in gaps:
            f, _ = evaluate(sim, [[0.0, 0.0, r + gap]])
            delta = -gap
            coh = 0.0
            if cohesive and cohesion == "sjkr-intersection":
                coh = ref.sjkr_attraction(delta, ref.sjkr_area_wall(delta, r), ced)
            elif cohesive and cohesion == "sjkr-paper":
                coh = ref.sjkr_attraction(delta, ref.sjkr_area_paper(delta, r), ced)
            elif cohesive:
                bridged = delta >= 0 or (bridged and gap < reach)
                coh = ref.easo_force(st, volume, theta, r, r, gap) if bridged else 0.0
            # z-force on the particle: Hertz pushes up, attraction pulls down to the wall.
            expected = float(ref.hertz_force(delta, r, ES)) - coh
            assert f[0, 2] == pytest.approx(expected, rel=1e-9, abs=1e-15)
            if not cohesive:
                assert f[0, 2] >= 0.0
        if cohesion == "elb":
            assert sim.bridges_formed == (1 if cohesive else 0)
            assert sim.bridges_ruptured == (1 if cohesive else 0)


def test_elb_dry_grains():
    """A material without liquid (liquid_fraction 0, a valid input) forms no bridge: two dry grains and a dry
    grain on a wall feel Hertz alone, finite (Easo's ln V* is -inf at V = 0); a dry grain beside a wet one
    shares the wet one's liquid only. Same float64 tolerance as the pathways above."""
    st = 1.8
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=st, liquid_fraction=0.05, contact_angle=THETA))
    dry, wet = material(liquid_fraction=0.0), material(liquid_fraction=0.05)
    gaps = [1e-4, -1e-5, 0.0, 1e-5, 4e-5]
    sim = wd.Simulator(pair_scene(dry, gap=gaps[0], precision="float64"), law, dt=1e-6, gravity=NO_GRAVITY)
    for gap in gaps:
        f, _ = evaluate(sim, pair_positions(gap))
        assert_force(f[0, 0], expected_pair_force(gap, RADIUS, RADIUS, 0.0))
    assert sim.bridges_formed == 0
    sim = wd.Simulator(plane_scene(dry, material(contact_angle=THETA), gap=gaps[0], precision="float64"), law,
                       dt=1e-6, gravity=NO_GRAVITY)
    for gap in gaps:
        f, _ = evaluate(sim, [[0.0, 0.0, RADIUS + gap]])
        assert f[0, 2] == pytest.approx(float(ref.hertz_force(-gap, RADIUS, ES)), rel=1e-9, abs=1e-15)
    assert sim.bridges_formed == 0
    sim = wd.Simulator(pair_scene(dry, mat_b=wet, gap=gaps[0], precision="float64"), law, dt=1e-6,
                       gravity=NO_GRAVITY)
    volume = ref.bridge_volume(RADIUS, RADIUS, 0.0, 0.05)
    assert volume > 0.0
    bridged = [False, True, True, True, True]  # none before the first touch (gaps[1]), then held to rupture
    for gap, held in zip(gaps, bridged, strict=True):
        f, _ = evaluate(sim, pair_positions(gap))
        pull = ref.easo_force(st, volume, THETA, RADIUS, RADIUS, gap) if held else 0.0
        assert_force(f[0, 0], expected_pair_force(gap, RADIUS, RADIUS, pull))
        assert sim.live_bridges == int(held)
    assert sim.bridges_formed == 1


# ----------------------------------------------------------------------------- equilibrium


@pytest.mark.parametrize("cohesion", ["sjkr-intersection", "sjkr-paper", "elb"])
def test_equilibrium_overlap(cohesion):
    """Two spheres without gravity, damped to rest: Hertz repulsion balances the cohesive pull."""
    r = RADIUS
    rs = ref.r_star(r, r)
    ced, st, f_liq = 18e5, 1.8, 0.05
    if cohesion.startswith("sjkr"):
        area = cohesion.split("-")[1]
        law = wd.ContactLaw(cohesion=wd.SJKR(energy_density=ced, area=area))

        def pull(delta):
            a = ref.sjkr_area_paper(delta, rs) if area == "paper" else ref.sjkr_area_intersection(2 * r - delta, r, r)
            return a * ced
    else:
        law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=st, liquid_fraction=f_liq, contact_angle=THETA))
        volume = ref.bridge_volume(r, r, f_liq, f_liq)

        def pull(delta):
            return ref.easo_force(st, volume, THETA, r, r, -delta)

    def balance(delta):
        return float(ref.hertz_force(delta, rs, ES)) - pull(delta)

    delta_eq = brentq(balance, 1e-12, 1e-3, xtol=1e-16)
    mat = material(restitution=0.2, friction=0.5)
    # float64: in float32 the approach to rest stalls once |v| dt < ulp(x)/2 (positions at
    # 0.005 m stop moving for |v| < 1e-4 m/s at this dt), which would test rounding, not the law.
    sim = wd.Simulator(pair_scene(mat, gap=-1e-7, precision="float64"), law, dt=2e-6, gravity=NO_GRAVITY)
    sim.step(3000)
    x = sim.positions()
    delta = 2 * r - np.linalg.norm(x[1] - x[0])
    # The damping ratio at equilibrium is ~0.4 (e = 0.2): after 6 ms (~40 periods) the residual
    # motion is < 1e-9 m/s and the overlap sits at the balance point to ~1e-7 relative; 1e-4
    # leaves room for the residual and still fails for a factor-2 area or a wrong exponent.
    assert np.abs(sim.velocities()).max() < 1e-6
    assert delta == pytest.approx(delta_eq, rel=1e-4)


# ----------------------------------------------------------------------------- extremes


def extreme_scene(mat, small_ratio=1.0):
    """A large sphere on a plane with 6 touching neighbours (radius ratio ``small_ratio``), thrown in."""
    b = wd.ModelBuilder()
    r_big, r_small = RADIUS, RADIUS * small_ratio
    b.add_particle((0, 0, r_big + 1e-5), r_big, mat)
    rng = np.random.default_rng(5)
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, 1]], dtype=float)
    pos = dirs * (r_big + r_small) * 1.02
    pos[:4, 2] = r_small + 1e-5  # four around the large one on the floor
    pos[4, 2] = 2 * r_big + r_small + 2e-5  # a stack of two on top
    pos[5, 2] = 2 * r_big + 3 * r_small + 4e-5
    b.add_particles(pos, r_small, mat, velocities=-dirs * 0.5 + rng.normal(scale=0.1, size=(6, 3)))
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    return b.finalize("cpu")


EXTREMES = [
    ("sjkr", dict(energy_density=0.0), {}, 1.0),
    ("sjkr", dict(energy_density=30e5), {}, 1.0),
    ("sjkr", dict(energy_density=30e5), {}, 0.1),  # size ratio 10:1
    ("sjkr", dict(energy_density=18e5), dict(restitution=0.0), 1.0),
    ("sjkr", dict(energy_density=18e5), dict(restitution=1.0), 1.0),
    ("elb", dict(surface_tension=0.0), {}, 1.0),
    ("elb", dict(surface_tension=3.0), {}, 1.0),
    ("elb", dict(liquid_fraction=1e-6), {}, 1.0),
    ("elb", dict(liquid_fraction=0.5), {}, 1.0),
    ("elb", dict(contact_angle=0.0), {}, 1.0),
    ("elb", dict(contact_angle=math.pi / 2), {}, 1.0),
    ("elb", dict(surface_tension=1.8), {}, 0.1),  # size ratio 10:1
    ("elb", dict(surface_tension=3.0), dict(restitution=0.0), 1.0),
    ("elb", dict(surface_tension=3.0), dict(restitution=1.0), 1.0),
]


@pytest.mark.parametrize("kind, law_kw, mat_kw, ratio", EXTREMES)
def test_extremes_stay_finite(kind, law_kw, mat_kw, ratio):
    """Parameter extremes stay finite, with kinetic energy bounded by the energy put in."""
    mat = material(rolling_friction=0.2, **mat_kw)
    cohesion = wd.SJKR(**law_kw) if kind == "sjkr" else wd.EasoBridge(**law_kw)
    model = extreme_scene(mat, ratio)
    r_min = RADIUS * ratio
    dt = 0.1 * math.pi * r_min * math.sqrt(mat.density / mat.shear_modulus) / (0.1631 * NU + 0.8766)
    sim = wd.Simulator(model, wd.ContactLaw(cohesion=cohesion), dt=dt)
    m = model.mass_host
    # Budget: initial kinetic energy + all potential energy + the work cohesion can do, bounded per pair by its
    # largest force (SJKR: the area at a 20% overlap of the smaller radius; ELB: F at touch) times its range
    # (0.1 of the smaller radius, plus the rupture distance for ELB), from the pair's own radii; each wall contact
    # as a pair with a sphere of the particle's size, doubled (a plane's bridge is the stronger).
    r = model.radius_host

    def pair_work(r_i, r_j):
        r_min = min(r_i, r_j)
        if kind == "sjkr":
            return cohesion.energy_density * math.pi * (0.2 * r_min) ** 2 * 0.1 * r_min
        v_lb = max(ref.bridge_volume(r_i, r_j, cohesion.liquid_fraction, cohesion.liquid_fraction), 1e-30)
        f_max = ref.easo_force(cohesion.surface_tension, v_lb, cohesion.contact_angle, r_i, r_j, 0.0)
        return f_max * (ref.rupture_distance(v_lb, cohesion.contact_angle, r_i + r_j) + 0.1 * r_min)

    work = sum(pair_work(r[i], r[j]) for i in range(len(r)) for j in range(i + 1, len(r)))
    work += sum(2.0 * pair_work(r_i, r_i) for r_i in r)
    budget = sim.kinetic_energy() + float(np.sum(m * 9.81 * model.initial_positions[:, 2])) + work
    for _ in range(8):
        sim.step(100)
        x, v = sim.positions(), sim.velocities()
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(v)) and np.all(np.isfinite(sim.angular_velocities()))
        assert sim.kinetic_energy() <= budget
    assert np.all(x[:, 2] > -RADIUS)  # nothing tunnelled through the floor


# ----------------------------------------------------------------------------- zero strength


def settling_scene(seed=2):
    rng = np.random.default_rng(seed)
    n = 30
    pos = np.stack(np.meshgrid(np.arange(5), np.arange(3), np.arange(2), indexing="ij"), -1).reshape(-1, 3) * 0.011
    pos = pos[:n] + rng.uniform(-5e-4, 5e-4, (n, 3)) + np.array([0, 0, 0.006])
    mat = material(restitution=0.3, friction=0.5, rolling_friction=0.2)
    b = wd.ModelBuilder()
    vel = rng.normal(scale=0.2, size=(n, 3)) - np.array([0, 0, 0.3])
    b.add_particles(pos, rng.uniform(0.0045, 0.0055, n), mat, velocities=vel)
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    b.add_plane((-0.006, 0, 0), (1, 0, 0), mat)
    return b.finalize("cpu")


def test_zero_strength_is_bitwise_noncohesive():
    """CED = 0 (SJKR) and ST = 0 (ELB) reproduce the non-cohesive run bit for bit."""
    results = {}
    for name, cohesion in (("none", None), ("sjkr", wd.SJKR(energy_density=0.0)),
                           ("elb", wd.EasoBridge(surface_tension=0.0))):
        sim = wd.Simulator(settling_scene(), wd.ContactLaw(cohesion=cohesion), dt=2e-5, skin=1e-3)
        sim.step(3000)
        results[name] = (sim.positions(), sim.velocities(), sim.angular_velocities())
        assert sim.touch_count.numpy().sum() > 10  # a settled pile, not a free flight
    for name in ("sjkr", "elb"):
        for a, b in zip(results["none"], results[name]):
            assert np.array_equal(a, b)
    # And a non-zero strength does change the result (the comparison can fail).
    sim = wd.Simulator(settling_scene(), wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=1.8)), dt=2e-5,
                       skin=1e-3)
    sim.step(3000)
    assert not np.array_equal(sim.positions(), results["none"][0])
