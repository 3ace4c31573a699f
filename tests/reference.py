"""Independent NumPy/SciPy reference for the contact laws of REFERENCE.md §1.

Written from the equations of the specification only (it imports nothing from ``warp_dem``), so
the tests compare the Warp kernels against a second implementation rather than against themselves.
All quantities in SI units: lengths [m], masses [kg], forces [N], moduli [Pa].
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

# ----------------------------------------------------------------------------- mixing rules


def e_star(e_i, nu_i, e_j, nu_j):
    """Effective Young's modulus E* [Pa]: 1/E* = (1-nu_i^2)/E_i + (1-nu_j^2)/E_j (E = inf: rigid)."""
    c = sum(0.0 if math.isinf(e) else (1.0 - nu * nu) / e for e, nu in ((e_i, nu_i), (e_j, nu_j)))
    return 1.0 / c


def g_star(e_i, nu_i, e_j, nu_j):
    """Effective shear modulus G* [Pa]: 1/G* = 2(2-nu_i)(1+nu_i)/E_i + 2(2-nu_j)(1+nu_j)/E_j."""
    c = sum(0.0 if math.isinf(e) else 2.0 * (2.0 - nu) * (1.0 + nu) / e for e, nu in ((e_i, nu_i), (e_j, nu_j)))
    return 1.0 / c


def r_star(r_i, r_j=math.inf):
    """Effective radius R* = R_i R_j / (R_i + R_j) [m]; a wall has R_j = inf."""
    return r_i if math.isinf(r_j) else r_i * r_j / (r_i + r_j)


def m_star(m_i, m_j=math.inf):
    """Effective mass m* = m_i m_j / (m_i + m_j) [kg]; a wall has m_j = inf."""
    return m_i if math.isinf(m_j) else m_i * m_j / (m_i + m_j)


def sphere_mass(radius, density):
    """Mass of a sphere [kg]."""
    return density * 4.0 / 3.0 * math.pi * radius**3


def beta(e):
    """Damping factor beta = ln(e)/sqrt(ln(e)^2 + pi^2) [-]; the limit -1 at e = 0."""
    if e <= 0.0:
        return -1.0
    return math.log(e) / math.sqrt(math.log(e) ** 2 + math.pi**2)


# ----------------------------------------------------------------------------- Hertz-Mindlin terms


def hertz_force(delta, rs, es):
    """Elastic normal force (4/3) E* sqrt(R* delta) delta [N] (0 for delta <= 0)."""
    delta = np.maximum(delta, 0.0)
    return 4.0 / 3.0 * es * np.sqrt(rs * delta) * delta


def hertz_energy(delta, rs, es):
    """Elastic energy stored in a Hertz contact, (8/15) E* sqrt(R*) delta^(5/2) [J]."""
    delta = np.maximum(delta, 0.0)
    return 8.0 / 15.0 * es * np.sqrt(rs) * delta**2.5


def normal_damping(delta, ms, rs, es, e):
    """Normal damping coefficient 2 sqrt(5/6) (-beta) sqrt(S_n m*), S_n = 2 E* sqrt(R* delta) [kg/s]."""
    s_n = 2.0 * es * math.sqrt(rs * max(delta, 0.0))
    return -2.0 * math.sqrt(5.0 / 6.0) * beta(e) * math.sqrt(s_n * ms)


def tangential_stiffness(delta, rs, gs):
    """Mindlin tangential stiffness k_t = 8 G* sqrt(R* delta) [N/m]."""
    return 8.0 * gs * math.sqrt(rs * max(delta, 0.0))


def tangential_damping(delta, ms, rs, gs, e):
    """Tangential damping coefficient 2 sqrt(5/6) (-beta) sqrt(S_t m*), S_t = k_t [kg/s]."""
    return -2.0 * math.sqrt(5.0 / 6.0) * beta(e) * math.sqrt(tangential_stiffness(delta, rs, gs) * ms)


# ----------------------------------------------------------------------------- cohesion terms


def sjkr_area_intersection(d, r_i, r_j):
    """Area pi a^2 of the circle where two spheres at centre distance d intersect [m^2].

    Uses the textbook chord formula a = sqrt((-d+r-R)(-d-r+R)(-d+r+R)(d+r+R)) / (2d).
    """
    prod = (-d + r_i - r_j) * (-d - r_i + r_j) * (-d + r_i + r_j) * (d + r_i + r_j)
    return math.pi * max(prod, 0.0) / (4.0 * d * d)


def sjkr_area_paper(delta, rs):
    """The paper's Eq. 7 contact area: a = sqrt(R* delta), A = pi R* delta [m^2]."""
    return math.pi * rs * max(delta, 0.0)


def sjkr_area_wall(delta, r):
    """Circle cut by a plane from a sphere of radius r at overlap delta: pi (R^2 - (R-delta)^2) [m^2]."""
    return math.pi * (r * r - (r - delta) ** 2) if delta > 0 else 0.0


def sjkr_attraction(delta, area, ced):
    """SJKR cohesive attraction A * CED [N] while delta > 0, else exactly 0."""
    return area * ced if delta > 0 else 0.0


def bridge_volume(r_i, r_j, f_i, f_j):
    """Liquid-bridge volume V_LB = V_i phi_i + V_j phi_j with V = f (4/3) pi R^3 [m^3]."""
    def phi(ra, rb):
        return 0.5 * (1.0 - math.sqrt(1.0 - rb * rb / (ra + rb) ** 2))

    v_i = f_i * 4.0 / 3.0 * math.pi * r_i**3
    v_j = f_j * 4.0 / 3.0 * math.pi * r_j**3
    return v_i * phi(r_i, r_j) + v_j * phi(r_j, r_i)


def wall_bridge_volume(r, f):
    """Particle-wall bridge volume: half the particle's liquid, 0.5 f (4/3) pi R^3 [m^3]."""
    return 0.5 * f * 4.0 / 3.0 * math.pi * r**3


def rupture_distance(volume, theta, r_sum, s_max=1.1):
    """Eq. 9: (1 + theta/2) V^(1/3), capped at (s_max - 1)(R_i + R_j) unless s_max is None [m]."""
    d = (1.0 + 0.5 * theta) * volume ** (1.0 / 3.0)
    return d if s_max is None else min(d, (s_max - 1.0) * r_sum)


def easo_force(st, volume, theta, r_i, r_j, gap):
    """Easo bridge force F_L [N] at surface gap ``gap`` [m] (Eqs. 10-13), D = max(gap, 0)."""
    r1, r2 = min(r_i, r_j), max(r_i, r_j)
    vs = volume / r2**3
    lv = math.log(vs)
    a = -1.1 * vs ** (-0.53)
    b = (-0.148 * lv - 0.96) * theta**2 - 0.0082 * lv + 0.48
    c = 0.0018 * lv + 0.078
    return math.pi * st * math.sqrt(r1 * r2) * (c + math.exp(a * max(gap, 0.0) / r2 + b))


# ----------------------------------------------------------------------------- one contact evaluation


def contact_step(x_a, x_b, v_a, v_b, w_a, w_b, r_a, r_b, m_a, m_b, es, gs, e, mu, mu_r, dt, *,
                 spring=None, roll=None, attraction=0.0, rolling=True, friction_includes_cohesion=False):
    """One evaluation of the full pair law of REFERENCE.md §1 for bodies a and b (NumPy, float64).

    A wall is body b with ``r_b = m_b = inf``, ``w_b = 0`` and ``x_b`` the closest point of the
    wall to a's centre (then n points to that point and delta = r_a - |x_b - x_a|).

    Args:
        attraction: Cohesive attraction [N] (positive pulls a towards b), from the cohesion law.
        spring, roll: Tangential displacement [m] and rolling spring torque [N m] before the step
            (zero for a new contact).

    Returns:
        (force on a [N], torque on a [N m], torque on b [N m], new spring, new rolling spring,
        sliding: whether the Coulomb limit cut the spring).
    """
    x_a, x_b, v_a, v_b, w_a, w_b = (np.asarray(q, dtype=np.float64) for q in (x_a, x_b, v_a, v_b, w_a, w_b))
    spring = np.zeros(3) if spring is None else np.asarray(spring, dtype=np.float64)
    roll = np.zeros(3) if roll is None else np.asarray(roll, dtype=np.float64)
    d_vec = x_b - x_a
    d = np.linalg.norm(d_vec)
    n = d_vec / d
    wall = math.isinf(r_b)
    delta = r_a - d if wall else r_a + r_b - d
    rs, ms = r_star(r_a, r_b), m_star(m_a, m_b)
    zero = np.zeros(3)
    if delta <= 0.0:
        return attraction * n, zero, zero, zero, zero, False
    l_a = r_a - 0.5 * delta
    l_b = 0.0 if wall else r_b - 0.5 * delta
    v_rel = v_a - v_b + np.cross(w_a, l_a * n) + np.cross(w_b, l_b * n)
    v_n = float(v_rel @ n)
    v_t = v_rel - v_n * n
    f_n = float(hertz_force(delta, rs, es)) + normal_damping(delta, ms, rs, es, e) * v_n
    f_cap = abs(f_n - attraction) if friction_includes_cohesion else abs(f_n)
    # Tangential spring: rotate the old displacement into the tangent plane keeping its length.
    proj = spring - (spring @ n) * n
    s = proj * (np.linalg.norm(spring) / np.linalg.norm(proj)) if np.linalg.norm(proj) > 0 else zero
    s = s + v_t * dt
    k_t = tangential_stiffness(delta, rs, gs)
    f_spring = -k_t * s
    sliding = bool(np.linalg.norm(f_spring) > mu * f_cap)
    if sliding:
        f_t = f_spring * (mu * f_cap / np.linalg.norm(f_spring))
        s = -f_t / k_t
    else:
        f_t = f_spring - tangential_damping(delta, ms, rs, gs, e) * v_t
    force_a = (attraction - f_n) * n + f_t
    torque_a = np.cross(l_a * n, f_t)
    torque_b = np.cross(l_b * n, f_t)
    new_roll = zero
    if rolling:
        w_rel = w_a - w_b
        w_roll = w_rel - (w_rel @ n) * n
        proj = roll - (roll @ n) * n
        m_r = proj * (np.linalg.norm(roll) / np.linalg.norm(proj)) if np.linalg.norm(proj) > 0 else zero
        m_r = m_r + k_t * rs * rs * dt * w_roll
        limit = mu_r * rs * f_cap
        if np.linalg.norm(m_r) > limit:
            m_r = m_r * (limit / np.linalg.norm(m_r))
        torque_a = torque_a - m_r
        torque_b = torque_b + m_r
        new_roll = m_r
    return force_a, torque_a, torque_b, s, new_roll, sliding


# ----------------------------------------------------------------------------- Hertz impact


def hertz_max_overlap(ms, rs, es, v):
    """Closed-form maximum overlap of an elastic Hertz impact at speed v: (15 m* v^2/(16 E* sqrt(R*)))^(2/5) [m]."""
    return (15.0 * ms * v * v / (16.0 * es * math.sqrt(rs))) ** 0.4


def hertz_peak_force(ms, rs, es, v):
    """Closed-form peak force of an elastic Hertz impact, (4/3) E* sqrt(R*) delta_max^(3/2) [N]."""
    return 4.0 / 3.0 * es * math.sqrt(rs) * hertz_max_overlap(ms, rs, es, v) ** 1.5


def hertz_contact_time(ms, rs, es, v):
    """Closed-form duration of an elastic Hertz impact, 2.87 (m*^2/(R* E*^2 v))^(1/5) [s]."""
    return 2.87 * (ms * ms / (rs * es * es * v)) ** 0.2


def impact_ivp(ms, rs, es, e, v, rtol=1e-10):
    """Integrate a head-on impact m* delta'' = -F_n(delta, delta') with SciPy (RK45, tight tolerances).

    The normal force is the Hertz force plus the viscoelastic damping of REFERENCE.md §1 (not
    clipped at zero). Integration starts at first touch with approach speed v and stops when the
    overlap returns to zero.

    Returns:
        dict with delta_max [m], force_max [N], duration [s] and restitution (rebound/impact speed).
    """
    def rhs(_t, y):
        delta, rate = y
        dpos = max(delta, 0.0)
        f = 4.0 / 3.0 * es * math.sqrt(rs * dpos) * dpos + normal_damping(dpos, ms, rs, es, e) * rate
        return [rate, -f / ms]

    def separated(_t, y):
        return y[0]

    separated.terminal = True
    separated.direction = -1
    t_guess = 50.0 * hertz_contact_time(ms, rs, es, v)  # e -> 0 separates slowly
    # Start a hair after touch so the event (delta = 0, falling) is not triggered at t = 0.
    t0 = 1e-6 * t_guess
    sol = solve_ivp(rhs, (t0, t_guess), [v * t0, v], rtol=rtol, atol=1e-16, events=separated, dense_output=True,
                    max_step=t_guess / 50000)
    if len(sol.t_events[0]) == 0:
        # e = 0 (beta = -1) is over-damped near delta = 0: delta' ~ -delta^(5/4), so the overlap only
        # tends to zero and the continuous model never separates (restitution 0).
        ts = np.linspace(t0, t_guess, 20001)
        ys = sol.sol(ts)
        return {"delta_max": float(ys[0].max()), "force_max": math.nan, "duration": math.inf, "restitution": 0.0}
    t_end = sol.t_events[0][0]
    ts = np.linspace(t0, t_end, 20001)
    ys = sol.sol(ts)
    forces = [4.0 / 3.0 * es * math.sqrt(rs * max(d, 0)) * max(d, 0) + normal_damping(d, ms, rs, es, e) * r
              for d, r in ys.T]
    return {
        "delta_max": float(ys[0].max()),
        "force_max": float(max(forces)),
        "duration": float(t_end),
        "restitution": float(-sol.y_events[0][0][1] / v),
    }
