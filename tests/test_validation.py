"""Bad input raises ValueError naming the parameter and its valid range."""

import math

import pytest
from simtools import material, pair_scene

import warp_dem as wd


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
