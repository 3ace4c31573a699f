"""Compile only what a scene requires: the generated kernels and the allocated history per law."""

import math

import numpy as np
import pytest
import warp as wp

import warp_dem as wd
from warp_dem.kernels.forces import make_force_kernel


def generated_source(law, scalar=wp.float32):
    """C++ Warp generates for the force kernel of ``law``.

    Uses Warp's module code generator (a private entry point): the test reads what would be compiled.
    """
    module = make_force_kernel(scalar, law.kernel_key()).module
    return "\n".join(part for part in module._run_codegen(module.options, True) if isinstance(part, str))


@pytest.mark.parametrize("law, present, absent", [
    (wd.ContactLaw(rolling=False), ["tangential_force"], ["rolling_torque", "easo_force", "sphere_intersection_area"]),
    (wd.ContactLaw(rolling=True), ["rolling_torque"], ["easo_force", "sphere_intersection_area"]),
    (wd.ContactLaw(cohesion=wd.SJKR()), ["sphere_intersection_area"], ["easo_force"]),
    (wd.ContactLaw(cohesion=wd.SJKR(area="paper")), [], ["sphere_intersection_area", "easo_force"]),
    (wd.ContactLaw(cohesion=wd.EasoBridge()), ["easo_force", "bridge_rupture_distance", "log_volume_star"],
     ["sphere_intersection_area"]),
])
def test_force_kernel_contains_only_the_terms_of_the_law(law, present, absent):
    src = generated_source(law)
    for name in present:
        assert name in src, name
    for name in absent:
        assert name not in src, name


def test_float64_kernel_is_generated_in_double():
    law = wd.ContactLaw(cohesion=wd.EasoBridge())
    assert "float64" in generated_source(law, wp.float64)
    assert "float64" not in generated_source(law, wp.float32)


def two_spheres():
    b = wd.ModelBuilder()
    mat = wd.Material(rolling_friction=0.2)
    b.add_particle((0, 0, 0), 0.005, mat)
    b.add_particle((0.0099, 0, 0), 0.005, mat)
    b.add_plane((0, 0, -0.005), (0, 0, 1), wd.Material(young_modulus=math.inf))
    return b.finalize("cpu")


@pytest.mark.parametrize("law, rolling, bridges", [
    (wd.ContactLaw(rolling=False), False, False),
    (wd.ContactLaw(rolling=True), True, False),
    (wd.ContactLaw(rolling=True, cohesion=wd.SJKR()), True, False),
    (wd.ContactLaw(rolling=False, cohesion=wd.EasoBridge()), False, True),
])
def test_history_arrays_exist_only_for_enabled_terms(law, rolling, bridges):
    """Disabled terms keep one-element placeholders the kernels never touch."""
    sim = wd.Simulator(two_spheres(), law, dt=1e-6, gravity=(0, 0, 0))
    c = sim.contacts
    assert (c.roll.shape[0] > 1) == rolling and (c.wall_roll.shape[0] > 1) == rolling
    assert (c.bridge.shape[0] > 1) == bridges and (c.wall_bridge.shape[0] > 1) == bridges
    assert (sim.particle_liquid.shape[0] > 1) == bridges
    sim.step(10)
    assert np.all(np.isfinite(sim.positions()))


@pytest.mark.parametrize("kinds, present, absent", [
    ((wd.model.WALL_RECT,), ["rect_distance"], ["mesh_query_point", "mesh_distance"]),
    ((wd.model.WALL_PLANE,), [], ["mesh_query_point", "rect_distance"]),
    (wd.model.WALL_KINDS, ["mesh_query_point", "rect_distance"], []),
])
def test_force_kernels_compile_only_the_wall_kinds_of_the_scene(kinds, present, absent):
    """The drawdown's rectangles need no mesh query (its tree walk and stack cost the wall contacts their
    registers); a model's kinds select what is generated."""
    from warp_dem.kernels.forces import make_force_kernels

    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge())
    module = make_force_kernels(wp.float32, law.kernel_key(), None, kinds)["contact"].module
    src = "\n".join(part for part in module._run_codegen(module.options, True) if isinstance(part, str))
    for name in present:
        assert name in src, name
    for name in absent:
        assert name not in src, name
    assert two_spheres().wall_kinds == (wd.model.WALL_PLANE,)
