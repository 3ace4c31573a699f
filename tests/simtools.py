"""Small helpers the tests share: building two-body scenes, stepping impacts, evaluating forces.

``evaluate`` drives the simulator at prescribed states: it assigns positions and velocities,
rebuilds the contact list (history is carried, exactly as in a run) and evaluates the force
kernel once, advancing the contact history by ``sim.dt``. This is how the force-separation
pathways and the single-evaluation checks against ``reference.contact_step`` are made.
"""

from __future__ import annotations

import math

import numpy as np

import warp_dem as wd

DEVICE = "cpu"
RADIUS = 0.005  # [m], a 10 mm sphere like the study's coarse-grained bauxite


def bitwise_equal(a, b) -> bool:
    """Same shape, dtype and bytes: unlike ``np.array_equal`` it tells -0.0 from +0.0 (and compares NaNs)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def material(**kw) -> wd.Material:
    """The study's particle material (Table 1) with overrides."""
    base = dict(density=2750.0, young_modulus=3e8, poisson_ratio=0.3, restitution=0.2, friction=0.5)
    base.update(kw)
    return wd.Material(**base)


def evaluate(sim, x, v=None, w=None, *, rebuild=True):
    """Set the state, rebuild the list (carrying history) and evaluate contact forces once.

    Args:
        sim: Simulator.
        x: Positions [m], shape [N, 3].
        v: Velocities [m/s], shape [N, 3] (default rest).
        w: Angular velocities [rad/s], shape [N, 3] (default none).
        rebuild: Rebuild the neighbour list at ``x`` first.

    Returns:
        (forces [N], torques [N m]), float64 arrays of shape [N, 3].
    """
    n = sim.model.particle_count
    dtype = np.float64 if sim.model.precision == "float64" else np.float32
    sim.x.assign(np.asarray(x, dtype=dtype).reshape(n, 3))
    sim.v.assign(np.zeros((n, 3), dtype) if v is None else np.asarray(v, dtype=dtype).reshape(n, 3))
    sim.w.assign(np.zeros((n, 3), dtype) if w is None else np.asarray(w, dtype=dtype).reshape(n, 3))
    if rebuild:
        sim._rebuild()
    sim._compute_forces()
    return sim.forces(), sim.torques()


def pair_scene(mat, *, r_a=RADIUS, r_b=RADIUS, gap=0.0, v_rel=0.0, precision="float32", mat_b=None):
    """Two spheres on the x axis, symmetric about the origin, ``gap`` [m] apart, approaching at v_rel [m/s]."""
    b = wd.ModelBuilder()
    d = r_a + r_b + gap
    m_a = r_a**3
    m_b = r_b**3
    # Centre of mass at the origin keeps both coordinates small (best float32 resolution of the gap).
    x_a = -d * m_b / (m_a + m_b)
    b.add_particle((x_a, 0.0, 0.0), r_a, mat, velocity=(0.5 * v_rel, 0.0, 0.0))
    b.add_particle((x_a + d, 0.0, 0.0), r_b, mat if mat_b is None else mat_b, velocity=(-0.5 * v_rel, 0.0, 0.0))
    return b.finalize(DEVICE, precision=precision)


def plane_scene(mat, wall_mat=None, *, radius=RADIUS, gap=0.0, velocity=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0),
                mesh=False, wall_velocity=(0.0, 0.0, 0.0), cohesive=True, precision="float32"):
    """One sphere above the wall z = 0: a plane, or a 1 m square (``mesh`` True: of two triangles;
    ``mesh="rect"``: a rectangle wall)."""
    b = wd.ModelBuilder()
    b.add_particle((0.0, 0.0, radius + gap), radius, mat, velocity=velocity, angular_velocity=omega)
    wall_mat = mat if wall_mat is None else wall_mat
    if mesh == "rect":
        b.add_rect_wall((-0.5, -0.5, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), wall_mat, velocity=wall_velocity,
                        cohesive=cohesive)
    elif mesh:
        verts = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
        b.add_mesh_wall(verts, [[0, 1, 2], [0, 2, 3]], wall_mat, velocity=wall_velocity, cohesive=cohesive)
    else:
        b.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), wall_mat, velocity=wall_velocity, cohesive=cohesive)
    return b.finalize(DEVICE, precision=precision)


def run_impact(sim, gap_fn, max_steps):
    """Step one step at a time while recording the overlap and the contact force.

    Args:
        sim: Simulator.
        gap_fn: ``gap_fn(positions) -> surface gap [m]`` of the contact under study.
        max_steps: Stop after this many steps at the latest.

    Returns:
        dict of arrays: t [s], delta [m] (overlap), force [N] (norm of the contact force on
        particle 0), and the velocities [m/s] at the end (``v_end``).
    """
    ts, deltas, forces = [], [], []
    touched = False
    for _ in range(max_steps):
        sim.step(1)
        delta = -gap_fn(sim.positions())
        ts.append(sim.time)
        deltas.append(delta)
        forces.append(float(np.linalg.norm(sim.forces()[0])))
        touched = touched or delta > 0
        if touched and delta < 0 and deltas[-2] < 0:
            break
    return {"t": np.array(ts), "delta": np.array(deltas), "force": np.array(forces), "v_end": sim.velocities()}


def contact_duration(t, delta):
    """Duration of the (single) contact in a sampled overlap history, crossings linearly interpolated [s]."""
    inside = np.nonzero(delta > 0)[0]
    first, last = inside[0], inside[-1]

    def crossing(k0, k1):
        return t[k0] + (t[k1] - t[k0]) * (0.0 - delta[k0]) / (delta[k1] - delta[k0])

    return crossing(last, last + 1) - crossing(first - 1, first)


def rayleigh_dt(radius, mat):
    """Rayleigh time step pi R sqrt(rho/G) / (0.1631 nu + 0.8766) [s]."""
    return math.pi * radius * math.sqrt(mat.density / mat.shear_modulus) / (0.1631 * mat.poisson_ratio + 0.8766)
