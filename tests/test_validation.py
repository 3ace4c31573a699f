"""Bad input raises ValueError naming the parameter and its valid range."""

import math

import numpy as np
import pytest
from simtools import material, pair_scene

import warp_dem as wd

RIGID_WALL = wd.Material(young_modulus=math.inf)


@pytest.mark.parametrize("radius", [0.0, -0.001, math.nan, math.inf])
def test_radius(radius):
    b = wd.ModelBuilder()
    with pytest.raises(ValueError, match=r"radius=.*valid: > 0 m"):
        b.add_particle((0, 0, 0), radius, material())


@pytest.mark.parametrize("kw, name, valid", [
    (dict(young_modulus=0.0), "young_modulus", "> 0 Pa"),
    (dict(young_modulus=-1e8), "young_modulus", "> 0 Pa"),
    (dict(young_modulus=math.nan), "young_modulus", "> 0 Pa"),
    (dict(poisson_ratio=0.5), "poisson_ratio", r"\(-1, 0.5\)"),
    (dict(poisson_ratio=-1.0), "poisson_ratio", r"\(-1, 0.5\)"),
    (dict(poisson_ratio=0.7), "poisson_ratio", r"\(-1, 0.5\)"),
    (dict(restitution=-0.1), "restitution", r"\[0, 1\]"),
    (dict(restitution=1.01), "restitution", r"\[0, 1\]"),
    (dict(friction=-0.1), "friction", r"\[0, inf\)"),
    (dict(rolling_friction=-0.1), "rolling_friction", r"\[0, inf\)"),
    (dict(density=0.0), "density", "> 0"),
    (dict(friction="0.5"), "friction", "a real number"),
    (dict(density=None), "density", "a real number"),
    (dict(contact_angle="40"), "contact_angle", "a real number or None"),
])
def test_material(kw, name, valid):
    with pytest.raises(ValueError, match=rf"{name}=.*valid: {valid}"):
        material(**kw)


def test_valid_boundaries_accepted():
    """The edges of the valid ranges are accepted (e = 0 and 1, mu = 0, rigid walls)."""
    for kw in (dict(restitution=0.0), dict(restitution=1.0), dict(friction=0.0), dict(young_modulus=math.inf),
               dict(poisson_ratio=-0.99), dict(poisson_ratio=0.49)):
        material(**kw)


def _one_grain():
    b = wd.ModelBuilder()
    b.add_particles([[0.0, 0.0, 0.0]], 0.005, material())
    return b.finalize("cpu")


@pytest.mark.parametrize("make, name, unit", [
    (lambda: wd.Material(density=2.65), "density", "kg/m\\^3"),  # g/cm^3
    (lambda: wd.Material(young_modulus=0.3), "young_modulus", "in Pa"),  # GPa
    (lambda: wd.Material(rolling_friction=5.0), "rolling_friction", "dimensionless"),
    (lambda: wd.EasoBridge(surface_tension=72.8), "surface_tension", "in N/m"),  # mN/m
    (lambda: wd.ModelBuilder().add_particles([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]], [2.0, 1.5], material()), "radius",
     "in m"),  # mm
    (lambda: wd.Simulator(_one_grain(), wd.ContactLaw(), 1e-6, gravity=(0.0, 0.0, -9810.0)), "gravity",
     r"in m/s\^2"),  # mm/s^2
    (lambda: wd.scenes.DrawdownConfig(contact_angle_deg=0.7), "contact_angle_deg",
     r"in degrees \(0.7 rad would be 40.1"),  # radians
])
def test_unit_slips_warn(make, name, unit):
    """Valid values no grain has (the usual unit slips) warn, naming the parameter and the unit."""
    with pytest.warns(wd.PlausibilityWarning, match=rf"{name}=.*usual range.*{unit}"):
        make()


def test_usual_values_do_not_warn():
    """The study's values and the ranges' edges raise no PlausibilityWarning (warnings are errors here)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", wd.PlausibilityWarning)
        for kw in (dict(), dict(density=100.0), dict(density=25000.0), dict(young_modulus=1e4),
                   dict(young_modulus=math.inf), dict(rolling_friction=1.0)):
            wd.Material(**kw)
        wd.EasoBridge(surface_tension=50.0)
        wd.ModelBuilder().add_particles([[0.0, 0.0, 0.0]], 0.5, material())
        for angle in (0.0, 2.0, 90.0):  # perfect wetting, and degrees past pi/2
            wd.scenes.DrawdownConfig(contact_angle_deg=angle)


@pytest.mark.parametrize("preset", ["paper", "quick"])
def test_the_scenes_own_values_do_not_warn(preset):
    """The presets' materials and coarse-grained strengths raise no PlausibilityWarning: a scaled ST (55 N/m: 4.5 N/m
    at coarse graining 3.5 with the bond scaling) is not the user's value, nor the walls' copy of the grains' mu_r."""
    import warnings

    from warp_dem.scenes.drawdown import PRESETS, DrawdownConfig

    with warnings.catch_warnings():
        warnings.simplefilter("error", wd.PlausibilityWarning)
        for kw in (dict(), dict(coarse_graining=3.5, cohesion_scaling="bond")):
            config = DrawdownConfig(**dict(PRESETS[preset], **kw))
            config.particle_material(), config.wall_material()
            for cohesion in (wd.EasoBridge(surface_tension=4.5), wd.SJKR(20e5)):
                config.scaled_law(wd.ContactLaw(cohesion=cohesion, rolling=True))
    with pytest.warns(wd.PlausibilityWarning) as seen:  # once, from the grains' material
        config = DrawdownConfig(**dict(PRESETS[preset], rolling_friction=3.0))
        config.particle_material(), config.wall_material()
    assert len(seen) == 1


@pytest.mark.parametrize("dt", [0.0, -1e-5, math.nan, math.inf])
def test_time_step(dt):
    model = pair_scene(material(), gap=1e-3)
    with pytest.raises(ValueError, match=r"dt=.*valid: .*> 0 s"):
        wd.Simulator(model, wd.ContactLaw(), dt=dt)


@pytest.mark.parametrize("make, name", [
    (lambda: wd.SJKR(energy_density=-1.0), "energy_density"),
    (lambda: wd.SJKR(area="disc"), "area"),
    (lambda: wd.EasoBridge(surface_tension=-0.1), "surface_tension"),
    (lambda: wd.EasoBridge(contact_angle=2.0), "contact_angle"),
    (lambda: wd.EasoBridge(liquid_fraction=0.0), "liquid_fraction"),
    (lambda: wd.EasoBridge(rupture_cap=1.0), "rupture_cap"),
    # Wrong types name the parameter too (a string compared with a bound raised a bare TypeError; a string or
    # a mu_r value passed for rolling switched rolling resistance on).
    (lambda: wd.SJKR(energy_density="1e5"), "energy_density"),
    (lambda: wd.EasoBridge(surface_tension="1.8"), "surface_tension"),
    (lambda: wd.EasoBridge(liquid_fraction="0.05"), "liquid_fraction"),
    (lambda: wd.EasoBridge(viscous="yes"), "viscous"),
    (lambda: wd.EasoBridge(viscosity=float("nan")), "viscosity"),
    (lambda: wd.ContactLaw(rolling="no"), "rolling"),
    (lambda: wd.ContactLaw(rolling=0.2), "rolling"),
    (lambda: wd.ContactLaw(friction_includes_cohesion=1), "friction_includes_cohesion"),
])
def test_cohesion_laws(make, name):
    with pytest.raises(ValueError, match=rf"{name}=.*valid:"):
        make()


def test_rigid_particle_material_is_refused():
    """Young's modulus inf is for walls: two rigid particles would mix to E* = 0 and exert no force."""
    b = wd.ModelBuilder()
    with pytest.raises(ValueError, match=r"material.young_modulus=inf .*finite \[Pa\] for particles"):
        b.add_particles([(0, 0, 0)], 0.001, wd.Material(young_modulus=math.inf))


@pytest.mark.parametrize("vertices, triangles, name", [
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [], "triangles='shape"),  # an empty list (was NumPy's min() error)
    ([[0, 0], [1, 0], [0, 1], [1, 1], [0, 0.5], [0.5, 0]], [[0, 1, 2]], r"vertices='shape \(6, 2\)'"),  # not 4 x 3
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1.9, 2.9]], "triangles='dtype float64'"),  # was truncated to [0, 1, 2]
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1]], r"triangles\[0\]=\[0, 0, 1\]"),  # repeated vertex
    ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], [[0, 1, 3], [0, 1, 2]], r"triangles\[1\].*non-collinear"),
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]], r"triangles='indices in \[0, 3\]'"),
    # A sliver (altitude 1e-6 of its edge) Warp's closest-point query does not see: particles fell through it.
    ([[0, 0, 0], [1, 0, 0], [0.5, 1e-6, 0]], [[0, 1, 2]], r"triangles\[0\]=.*smallest altitude"),
    ([[0, 0, 0], [1e300, 0, 0], [0, 1e300, 0]], [[0, 1, 2]], "vertices=.*within"),  # was "non-collinear"
])
def test_bad_mesh_walls_are_refused(vertices, triangles, name):
    with pytest.raises(ValueError, match=name):
        wd.ModelBuilder().add_mesh_wall(vertices, triangles, wd.Material(young_modulus=math.inf))


def test_a_thin_but_visible_triangle_and_a_bordered_sliver_are_accepted():
    wd.ModelBuilder().add_mesh_wall([[0, 0, 0], [1, 0, 0], [0.5, 2e-5, 0]], [[0, 1, 2]], RIGID_WALL)
    # A CAD mesh's T-junction sliver (altitude 1e-7 of its edge) beside a proper triangle: the query finds that one.
    # Listed as an STL does, each triangle with its own vertices.
    wd.ModelBuilder().add_mesh_wall([[0, 0, 0], [1, 0, 0], [0.5, 1e-7, 0], [0, 0, 0], [0.5, -1.0, 0], [1, 0, 0]],
                                    [[0, 1, 2], [3, 4, 5]], RIGID_WALL)


@pytest.mark.parametrize("add, name", [
    (lambda b: b.add_plane((0, 0, 0), (0, 0, 1), RIGID_WALL, cohesive="no"), "cohesive"),  # finalize's int() error
    (lambda b: b.add_plane((0, 0, 0), (0, 0, 1), RIGID_WALL, name=5), "name"),  # the USD writer's AttributeError
    (lambda b: b.add_rect_wall((0, 0, 0), (1e200, 0, 0), (0, 1e200, 0), RIGID_WALL), "edge_u"),  # a NaN normal
    (lambda b: b.add_plane((0, 0, -1e300), (0, 0, 1), RIGID_WALL), "point"),  # -inf in float32
    (lambda b: b.add_mesh_wall([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], RIGID_WALL, cohesive=None),
     "cohesive"),
])
def test_bad_wall_options_are_refused(add, name):
    with pytest.raises(ValueError, match=f"^{name}="):
        add(wd.ModelBuilder())


def test_every_begun_world_needs_particles():
    """begin_world() after an empty world starts a new one (it returned the same index, merging the next world
    into the empty one and shifting every per-world list); finalize names the empty world."""
    b = wd.ModelBuilder()
    mat = wd.Material()
    assert b.begin_world() == 0
    b.add_particles([(0, 0, 0)], 0.001, mat)
    assert b.begin_world() == 1
    b.add_particles(np.zeros((0, 3)), [], mat)
    assert b.begin_world() == 2
    b.add_particles([(0, 0, 0)], 0.001, mat)
    with pytest.raises(ValueError, match="world='1 has no particles'"):
        b.finalize("cpu")
    # Particles before any begin_world() are world 0; the first begin_world() after them starts world 1.
    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0)], 0.001, mat)
    assert b.begin_world() == 1


@pytest.mark.parametrize("make, what", [
    (lambda b, m: b.add_particles([(1e39, 0, 0)], 0.001, m), "positions"),
    (lambda b, m: b.add_particles([(0, 0, 0)], 1e-20, m), "mass"),
])
def test_values_beyond_float32_are_refused(make, what):
    """Finite in float64 but inf or 0 in float32 (a position of 1e39 m, a mass below float32's range)."""
    b = wd.ModelBuilder()
    make(b, wd.Material())
    with pytest.raises(ValueError, match=f"particle {what}.*float32.*precision='float64'"):
        b.finalize("cpu")
    assert b.finalize("cpu", precision="float64").particle_count == 1


def test_spatial_order_refuses_non_finite_positions():
    with pytest.raises(ValueError, match="positions=.*non-finite"):
        wd.spatial_order([[0, 0, 0], [math.nan, 0, 0]], 0.01)


def test_a_reused_interrupt_guard_starts_unrequested():
    from warp_dem.interrupt import DeferredInterrupt

    guard = DeferredInterrupt()
    guard.requested = True  # the last run's Ctrl-C
    with guard:
        assert guard() is False
