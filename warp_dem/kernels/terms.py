"""One physics term per ``@wp.func``, generated for a scalar type (float32 or float64).

Sign conventions: for a contact between body a and body b, ``n`` is the unit vector from a's
centre towards b, ``delta`` the overlap [m] (> 0 touching), ``v_rel`` the velocity of a's contact
point relative to b's [m/s] (``dot(v_rel, n) > 0`` means approach). Normal scalars are positive
when repulsive; vector outputs are forces and torques on body a.
"""


import functools
import math
from types import SimpleNamespace

import warp as wp

from ..model import vec3_type


@functools.cache
def make_terms(scalar):
    """Build the contact-term functions for ``scalar`` (wp.float32 or wp.float64)."""
    vec3 = vec3_type(scalar)
    # Constants are folded here in Python (float64): inside a kernel, arithmetic on literals such as
    # ``scalar(4.0 / 3.0)`` is evaluated in float32 first, which would cap the float64 variant at
    # float32 accuracy (a 3e-8 relative error in every Hertz force).
    damping_factor = scalar(2.0 * math.sqrt(5.0 / 6.0))
    four_thirds = scalar(4.0 / 3.0)
    one_third = scalar(1.0 / 3.0)
    tiny = scalar(1.0e-30)

    @wp.func
    def rotate_into_plane(history: vec3, n: vec3) -> vec3:
        """Remove the normal component of a history vector and restore its length (rigid rotation)."""
        projected = history - wp.dot(history, n) * n
        length_projected = wp.length(projected)
        if length_projected > tiny:
            return projected * (wp.length(history) / length_projected)
        return vec3(scalar(0.0), scalar(0.0), scalar(0.0))

    @wp.func
    def hertz_normal(delta: scalar, r_eff: scalar, e_eff: scalar) -> scalar:
        """Hertz elastic normal force (4/3) E* sqrt(R* delta) delta [N]."""
        return four_thirds * e_eff * wp.sqrt(r_eff * delta) * delta

    @wp.func
    def damping_coefficient(stiffness: scalar, m_eff: scalar, beta: scalar) -> scalar:
        """-2 sqrt(5/6) beta sqrt(S m*) [kg/s], >= 0; S is the elastic stiffness only."""
        return -damping_factor * beta * wp.sqrt(stiffness * m_eff)

    @wp.func
    def normal_force(delta: scalar, v_n: scalar, r_eff: scalar, m_eff: scalar, e_eff: scalar,
                     beta: scalar) -> scalar:
        """Hertz force plus viscoelastic damping [N] (positive repulsive; not clipped at zero)."""
        s_n = scalar(2.0) * e_eff * wp.sqrt(r_eff * delta)
        return hertz_normal(delta, r_eff, e_eff) + damping_coefficient(s_n, m_eff, beta) * v_n

    @wp.func
    def tangential_force(spring_old: vec3, n: vec3, v_t: vec3, delta: scalar, r_eff: scalar, m_eff: scalar,
                         g_eff: scalar, beta: scalar, limit: scalar, dt: scalar):
        """Mindlin spring with history, truncated at the Coulomb limit.

        Returns (force on a [N], new spring displacement [m], tangential stiffness [N/m]).
        """
        k_t = scalar(8.0) * g_eff * wp.sqrt(r_eff * delta)
        spring = rotate_into_plane(spring_old, n) + v_t * dt
        f_spring = -k_t * spring
        f_spring_len = wp.length(f_spring)
        if f_spring_len > limit:
            # Sliding: spring force at the limit, displacement cut to match, no damping.
            f_t = f_spring * (limit / f_spring_len)
            return f_t, -f_t / wp.max(k_t, tiny), k_t
        f_t = f_spring - damping_coefficient(k_t, m_eff, beta) * v_t
        return f_t, spring, k_t

    @wp.func
    def rolling_torque(spring_old: vec3, n: vec3, w_rel: vec3, k_t: scalar, r_eff: scalar, limit: scalar,
                       dt: scalar):
        """EPSD2 elastic-plastic rolling spring (Eq. 14).

        Returns (torque on a [N m], new rolling spring torque M_r [N m]).
        """
        w_roll = w_rel - wp.dot(w_rel, n) * n
        m_r = rotate_into_plane(spring_old, n) + (k_t * r_eff * r_eff * dt) * w_roll
        m_len = wp.length(m_r)
        if m_len > limit:
            m_r = m_r * (limit / m_len)
        return -m_r, m_r

    @wp.func
    def sphere_intersection_area(d: scalar, r_a: scalar, r_b: scalar) -> scalar:
        """Area pi a^2 of the circle in which two spheres at centre distance d intersect [m^2]."""
        a2 = ((d - r_a - r_b) * (d + r_a - r_b) * (d - r_a + r_b) * (d + r_a + r_b)) / (scalar(4.0) * d * d)
        return scalar(math.pi) * wp.abs(a2)

    @wp.func
    def plane_cap_area(delta: scalar, r: scalar) -> scalar:
        """Area of the circle a plane cuts from a sphere of radius r at overlap delta [m^2]."""
        return scalar(math.pi) * wp.max(scalar(2.0) * r * delta - delta * delta, scalar(0.0))

    @wp.func
    def bridge_share(r_i: scalar, r_j: scalar) -> scalar:
        """phi_i = 0.5 (1 - sqrt(1 - R_j^2/(R_i+R_j)^2)): share of i's liquid in one bridge."""
        s = r_i + r_j
        return scalar(0.5) * (scalar(1.0) - wp.sqrt(scalar(1.0) - r_j * r_j / (s * s)))

    @wp.func
    def log_volume_star(volume: scalar, r_2: scalar) -> scalar:
        """ln V* with V* = V / R_2^3 [-] (volume [m^3], r_2 the larger radius [m]), Easo's variable."""
        return wp.log(volume / (r_2 * r_2 * r_2))

    @wp.func
    def bridge_rupture_distance(ln_v_star: scalar, r_2: scalar, theta: scalar, cap: scalar) -> scalar:
        """(1 + 0.5 theta) V^(1/3) (Eq. 9) from ln V* [m], limited to ``cap`` [m] (pass a huge cap for none):
        V^(1/3) = R_2 exp(ln V* / 3), so that the force law's one logarithm serves both (an exp in place of a
        pow in the step's hot path)."""
        d = (scalar(1.0) + scalar(0.5) * theta) * r_2 * wp.exp(ln_v_star * one_third)
        return wp.min(d, cap)

    @wp.func
    def easo_force(surface_tension: scalar, ln_v_star: scalar, theta: scalar, r_1: scalar, r_2: scalar,
                   gap: scalar) -> scalar:
        """Easo bridge attraction F_L [N] (Eqs. 10-13) from ln V* (:func:`log_volume_star`); r_2 the larger
        radius [m]; gap [m] floored at 0. V*^-0.53 is exp(-0.53 ln V*): no pow."""
        coef_a = scalar(-1.1) * wp.exp(scalar(-0.53) * ln_v_star)
        coef_b = ((scalar(-0.148) * ln_v_star - scalar(0.96)) * theta * theta - scalar(0.0082) * ln_v_star
                  + scalar(0.48))
        coef_c = scalar(0.0018) * ln_v_star + scalar(0.078)
        d = wp.max(gap, scalar(0.0))
        return scalar(math.pi) * surface_tension * wp.sqrt(r_1 * r_2) * (coef_c + wp.exp(coef_a * d / r_2 + coef_b))

    return SimpleNamespace(**{k: v for k, v in locals().items() if type(v).__name__ == "Function"})
