"""Cohesion terms (SJKR, Easo bridge) and the interaction range they add to detection.

``make_cohesion`` specialises on the law's structure: with no cohesion every function returns
zero at compile time, so no cohesion code is generated in the force kernel.
"""

import functools

import warp as wp

from .terms import make_terms

NO_CAP = 1.0e30

#: Pair bridge states (``ContactBuffers.bridge``): none, alive, and none with the springs already zeroed
#: (the pair was apart and unbridged at an evaluation, which zeroed them; the next ones skip rewriting
#: them while it stays apart). Wall slots use none and alive only. Without ELB there is no bridge state.
BRIDGE_NONE = 0
BRIDGE_ALIVE = 1
BRIDGE_CLEARED = 2


@functools.cache
def make_cohesion(scalar, kind: str, area: str | None, viscous: bool, capped: bool):
    """Build cohesion functions.

    Args:
        scalar: wp.float32 or wp.float64.
        kind: "none", "sjkr" or "elb".
        area: SJKR area rule, "intersection" or "paper".
        viscous: Add the viscous bridge force (ELB only).
        capped: Apply the rupture-distance cap (ELB only).
    """
    t = make_terms(scalar)
    zero = scalar(0.0)
    half = scalar(0.5)
    one = scalar(1.0)
    is_sjkr = kind == "sjkr"
    is_elb = kind == "elb"
    paper_area = area == "paper"
    pi = scalar(3.141592653589793)
    six_pi = scalar(6.0 * 3.141592653589793)  # folded in Python: literal arithmetic in a kernel is float32

    @wp.func
    def cap_distance(cap_factor: scalar, r_sum: scalar) -> scalar:
        if wp.static(capped):
            return (cap_factor - one) * r_sum
        return scalar(NO_CAP)

    @wp.func
    def pair_bridge_volume(r_a: scalar, r_b: scalar, liquid_a: scalar, liquid_b: scalar) -> scalar:
        return liquid_a * t.bridge_share(r_a, r_b) + liquid_b * t.bridge_share(r_b, r_a)

    @wp.func
    def pair_range(r_a: scalar, r_b: scalar, liquid_a: scalar, liquid_b: scalar, theta_a: scalar,
                   theta_b: scalar, cap_factor: scalar) -> scalar:
        """Largest surface gap [m] at which the pair still interacts (0 without bridges)."""
        if wp.static(is_elb):
            volume = pair_bridge_volume(r_a, r_b, liquid_a, liquid_b)
            if volume <= zero:
                return zero
            # The force's own rupture distance, bit for bit: a bridge lives to exactly the reach listed.
            r_2 = wp.max(r_a, r_b)
            return t.bridge_rupture_distance(t.log_volume_star(volume, r_2), r_2, half * (theta_a + theta_b),
                                             cap_distance(cap_factor, r_a + r_b))
        return zero

    @wp.func
    def wall_range(r_a: scalar, liquid_a: scalar, theta_a: scalar, theta_w: scalar, cap_factor: scalar) -> scalar:
        """Largest particle-wall gap [m] at which a bridge acts (0 without bridges)."""
        if wp.static(is_elb):
            volume = half * liquid_a
            if volume <= zero:
                return zero
            return t.bridge_rupture_distance(t.log_volume_star(volume, r_a), r_a, half * (theta_a + theta_w),
                                             cap_distance(cap_factor, scalar(2.0) * r_a))
        return zero

    @wp.func
    def bridge_update(bridge_old: wp.int32, delta: scalar, rupture: scalar) -> wp.int32:
        """Bridge state: forms on touch, lives while gap < rupture, then stays broken until a touch."""
        if delta >= zero:
            return BRIDGE_ALIVE
        if bridge_old == BRIDGE_ALIVE and -delta < rupture:
            return BRIDGE_ALIVE
        return BRIDGE_NONE

    @wp.func
    def bridge_force(strength: scalar, ln_v_star: scalar, theta: scalar, r_1: scalar, r_2: scalar, delta: scalar,
                     v_n: scalar, r_eff: scalar, viscosity: scalar) -> scalar:
        f = t.easo_force(strength, ln_v_star, theta, r_1, r_2, -delta)
        if wp.static(viscous):
            gap = wp.max(-delta, scalar(0.01) * r_eff)
            f = f - six_pi * viscosity * r_eff * r_eff * v_n / gap
        return f

    @wp.func
    def pair_attraction(d: scalar, delta: scalar, v_n: scalar, r_a: scalar, r_b: scalar, r_eff: scalar,
                        liquid_a: scalar, liquid_b: scalar, theta_a: scalar, theta_b: scalar, strength: scalar,
                        cap_factor: scalar, viscosity: scalar, bridge_old: wp.int32):
        """Attractive normal force [N] (positive pulls a towards b) and the new bridge state."""
        if wp.static(is_sjkr):
            if delta > zero:
                if wp.static(paper_area):
                    return pi * r_eff * delta * strength, 0
                else:
                    return t.sphere_intersection_area(d, r_a, r_b) * strength, 0
            return zero, 0
        if wp.static(is_elb):
            volume = pair_bridge_volume(r_a, r_b, liquid_a, liquid_b)
            if volume <= zero:  # two dry grains: no bridge (Easo's ln V* is -inf at V = 0)
                return zero, BRIDGE_NONE
            theta = half * (theta_a + theta_b)
            r_2 = wp.max(r_a, r_b)
            ln_v_star = t.log_volume_star(volume, r_2)
            rupture = t.bridge_rupture_distance(ln_v_star, r_2, theta, cap_distance(cap_factor, r_a + r_b))
            bridge = bridge_update(bridge_old, delta, rupture)
            if bridge == BRIDGE_ALIVE:
                return bridge_force(strength, ln_v_star, theta, wp.min(r_a, r_b), r_2, delta, v_n, r_eff,
                                    viscosity), bridge
            return zero, bridge
        return zero, 0

    @wp.func
    def wall_attraction(delta: scalar, v_n: scalar, r_a: scalar, liquid_a: scalar, theta_a: scalar,
                        theta_w: scalar, strength: scalar, cap_factor: scalar, viscosity: scalar,
                        bridge_old: wp.int32):
        """Particle-wall version of :func:`pair_attraction` (R_wall = inf)."""
        if wp.static(is_sjkr):
            if delta > zero:
                if wp.static(paper_area):
                    return pi * r_a * delta * strength, 0
                else:
                    return t.plane_cap_area(delta, r_a) * strength, 0
            return zero, 0
        if wp.static(is_elb):
            volume = half * liquid_a
            if volume <= zero:
                return zero, BRIDGE_NONE
            theta = half * (theta_a + theta_w)
            ln_v_star = t.log_volume_star(volume, r_a)
            rupture = t.bridge_rupture_distance(ln_v_star, r_a, theta, cap_distance(cap_factor, scalar(2.0) * r_a))
            bridge = bridge_update(bridge_old, delta, rupture)
            if bridge == BRIDGE_ALIVE:
                return bridge_force(strength, ln_v_star, theta, r_a, r_a, delta, v_n, r_a, viscosity), bridge
            return zero, bridge
        return zero, 0

    return pair_range, wall_range, pair_attraction, wall_attraction
