"""Integrator checks: free flight, gravity, and the compensated float32 position update."""

import numpy as np

import warp_dem as wd


def free_particle(position, velocity, precision):
    b = wd.ModelBuilder()
    b.add_particle(position, 0.003, wd.Material(), velocity=velocity)
    return b.finalize("cpu", precision=precision)


def test_slow_particle_moves_in_float32():
    """At x = 0.3 m a float32 step of 1e-3 m/s x 1e-5 s (1e-8 m) is below half the float32 spacing
    (3e-8 m): without compensation the particle would not move at all. With it, the distance after
    2000 steps equals v t to within one float32 spacing (tolerance 3e-8 m of 2e-5 m, 0.15%)."""
    sim = wd.Simulator(free_particle((0.3, 0.0, 0.0), (1e-3, 0.0, 0.0), "float32"), wd.ContactLaw(), dt=1e-5,
                       gravity=(0.0, 0.0, 0.0))
    sim.step(2000)
    moved = sim.positions()[0, 0] - np.float32(0.3)
    assert abs(moved - 2e-5) < 3e-8


def test_ballistic_flight_matches_closed_form():
    """Velocity Verlet is exact for constant acceleration: z(t) = z0 + v0 t - g t^2 / 2 up to float64
    round-off, which accumulates to about N_steps x 1e-16 x |z| (tolerance 1e-10 over 10,000 steps)."""
    sim = wd.Simulator(free_particle((0.0, 0.0, 1.0), (0.5, 0.0, 2.0), "float64"), wd.ContactLaw(), dt=1e-5)
    sim.step(10000)
    t = sim.time
    x = sim.positions()[0]
    assert abs(x[2] - (1.0 + 2.0 * t - 0.5 * 9.81 * t * t)) < 1e-10
    assert abs(x[0] - 0.5 * t) < 1e-10
    assert abs(sim.velocities()[0, 2] - (2.0 - 9.81 * t)) < 1e-10
