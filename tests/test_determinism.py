"""Same inputs on the same device give bit-identical results."""

import numpy as np
from simtools import bitwise_equal, material

import warp_dem as wd


def settling_box(seed=17, n=200):
    """200 polydisperse spheres on a jittered lattice settling in an open box of five planes."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.arange(5), np.arange(5), np.arange(8), indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = grid * 0.0115 + rng.uniform(-2e-4, 2e-4, grid.shape) + 0.006
    mat = material(restitution=0.2, friction=0.5, rolling_friction=0.2)
    wall = material(restitution=0.2, friction=0.35, rolling_friction=0.2)
    b = wd.ModelBuilder()
    b.add_particles(pos, rng.uniform(0.0045, 0.0055, n), mat, velocities=rng.normal(scale=0.3, size=(n, 3)))
    b.add_plane((0, 0, 0), (0, 0, 1), wall)
    for axis in (0, 1):
        normal = np.zeros(3)
        normal[axis] = 1.0
        b.add_plane(np.zeros(3), normal, wall)
        b.add_plane(normal * 0.064, -normal, wall)
    return b.finalize("cpu")


def run_once():
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    sim = wd.Simulator(settling_box(), law, dt=1.5e-5)
    sim.step(1200)
    return sim


def test_two_runs_bit_identical():
    """Two runs of a 200-particle settling box with ELB + rolling agree bit for bit."""
    a = run_once()
    b = run_once()
    assert a.bridges_formed > 50 and a.rebuild_count > 1  # a run with contacts, bridges and rebuilds
    for name in ("positions", "velocities", "angular_velocities", "forces", "torques"):
        assert bitwise_equal(getattr(a, name)(), getattr(b, name)()), name
    assert a.bridges_formed == b.bridges_formed and a.bridges_ruptured == b.bridges_ruptured
    assert bitwise_equal(a.contacts.spring.numpy(), b.contacts.spring.numpy())
