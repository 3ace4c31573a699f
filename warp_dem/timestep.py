"""Time-step limits of a scene: the Rayleigh time and the Hertz contact duration.

Two standard DEM criteria bound the step of an explicit integrator:

* Rayleigh time, the time a Rayleigh surface wave needs to cross a particle
  (Li, Xu & Thornton 2005; Thornton 2015):
  ``T_R = pi R sqrt(rho / G) / (0.1631 nu + 0.8766)``, the minimum over the particles' materials
  at each material's smallest radius (T_R is proportional to R).
* Hertz contact duration of an impact at relative normal speed ``v`` (Johnson 1985):
  ``t_c = 2.87 (m*^2 / (R* E*^2 v))^(1/5)``, the minimum over the candidate contacts (smallest and
  largest particle of every material against each other and against every wall).

Thresholds (fractions of each time) and why:

* ``dt > 0.3 T_R`` or ``dt > t_c / 10`` warns: the common practice range for dense granular
  flows is 0.1-0.3 T_R (the study used about 0.2 T_R), and fewer than ten steps per contact
  makes the restitution and the peak force inaccurate by more than a few per cent.
* ``dt > 0.65 D T_R`` or ``dt > 0.36 D t_c`` is refused, with ``D = sqrt(1 + zeta^2) - zeta`` the damping
  factor of the lowest restitution e of the model's contacts (``zeta = sqrt(5/6) |beta(e)|``, the damping
  ratio of the contact's dashpot: D = 1 at e = 1, 0.82 at 0.5, 0.67 at 0.2, 0.44 at 0). Velocity Verlet
  with the damping on the half-step velocity is stable on a damped linear spring only for
  ``dt omega < 2 D``; the Hertz contact is stiffest at its peak overlap. At the particle level, a step
  longer than the Rayleigh time lets elastic waves skip a whole particle, and in a packing of many contacts
  the stiffest mode is faster than a single contact. Measured (session 18, float64, head-on pairs of
  R = 5 mm, E = 3e8 Pa at 10 and 100 m/s; dt in units of t_c): the pair gains energy (rebound > 1) from
  about 0.425 t_c at e = 1, 0.375 at e = 0.5, 0.325 at e = 0.2 and 0.25 at e = 0, against refusal limits
  of 0.36, 0.30, 0.24 and 0.16 t_c; below them the rebound is bounded but not exact (0.65 for e = 0.5 at
  0.31 t_c: the warning starts at t_c / 10).
  tests/test_extremes.py::test_dt_above_the_stable_limit_is_refused_and_caught_if_forced: a 200-sphere
  column resting on a floor (E = 3e8 Pa, R = 5 mm, e = 0.5) runs stably at dt = 1.0 T_R and explodes
  within 50 steps at 1.2 T_R; with e = 0 it fails from 0.32-0.33 T_R (the limit: 0.29 T_R), and with
  e = 0.2 it runs at 0.7 T_R (limit 0.43 T_R): the Rayleigh term keeps a margin for packings of many contacts.
* With the viscous liquid bridge (``EasoBridge(viscous=True)``) its dashpot 6 pi eta R*^2 / (0.01 R*) at
  touch is stable only for ``dt < 2 m* / c``; ``dt`` above half that is refused (eta of 100 Pa s at
  dt = 1e-5 s, R = 5 mm, threw grains out of the scene otherwise).

The impact speed used for t_c is the caller's, or an estimate (:func:`estimate_impact_speed`).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import require
from .materials import damping_beta, effective_young_modulus

RAYLEIGH_WARN = 0.3
RAYLEIGH_LIMIT = 0.65
CONTACT_WARN = 0.1
CONTACT_LIMIT = 0.36
VISCOUS_LIMIT = 0.5  # of 2 m*/c, the explicit bound of the bridge's dashpot alone
MIN_IMPACT_SPEED = 1.0  # [m/s] floor of the estimated impact speed


def damping_factor(restitution) -> float:
    """D = sqrt(1 + zeta^2) - zeta, zeta = sqrt(5/6) |beta(e)|: the factor by which the contact's dashpot lowers
    the stable step of an explicit integrator (1 at e = 1, 0.44 at e = 0)."""
    zeta = math.sqrt(5.0 / 6.0) * abs(damping_beta(float(restitution)))
    return math.sqrt(1.0 + zeta * zeta) - zeta


def rayleigh_limit(rayleigh, restitution) -> float:
    """The refusal limit of the Rayleigh criterion [s]: ``RAYLEIGH_LIMIT`` D T_R for a Rayleigh time ``rayleigh``
    [s] and the damping factor D of ``restitution`` [-]."""
    return RAYLEIGH_LIMIT * damping_factor(restitution) * float(rayleigh)


def model_min_restitution(model) -> float:
    """The lowest restitution of the model's contacts: a pair takes the mean of its materials', a particle-wall
    contact its wall's (the lowest particle material's and the walls' bound both)."""
    values = [model.materials[int(k)].restitution for k in np.unique(model.material_host)]
    values += [model.materials[spec.material].restitution for spec in model.walls]
    return float(min(values))


def viscous_time(model, viscosity) -> float:
    """2 m*/c [s] of the viscous bridge's dashpot c = 600 pi eta R* at touch, for the particle of the lowest m/R
    (two of them, or it against a wall, give the same ratio); inf when eta is 0."""
    if viscosity <= 0:
        return math.inf
    ratio = float(np.min(model.mass_host / model.radius_host))
    return 2.0 * ratio / (600.0 * math.pi * float(viscosity))


def rayleigh_time(radius, density, young_modulus, poisson_ratio):
    """Rayleigh time T_R = pi R sqrt(rho/G) / (0.1631 nu + 0.8766) [s].

    Args:
        radius: Particle radius R [m] (scalar or array).
        density: Solid density rho [kg/m^3].
        young_modulus: Young's modulus E [Pa].
        poisson_ratio: Poisson ratio nu [-].
    """
    shear = np.asarray(young_modulus, dtype=np.float64) / (2.0 * (1.0 + np.asarray(poisson_ratio)))
    return math.pi * np.asarray(radius) * np.sqrt(density / shear) / (0.1631 * np.asarray(poisson_ratio) + 0.8766)


def hertz_contact_time(m_eff, r_eff, e_eff, impact_speed):
    """Hertz contact duration t_c = 2.87 (m*^2 / (R* E*^2 v))^(1/5) [s].

    Args:
        m_eff: Effective mass m* [kg].
        r_eff: Effective radius R* [m].
        e_eff: Effective Young's modulus E* [Pa].
        impact_speed: Relative normal speed at impact v [m/s], > 0.
    """
    return 2.87 * (m_eff * m_eff / (r_eff * e_eff * e_eff * impact_speed)) ** 0.2


def particle_candidates(model, start=0, stop=None):
    """(radius [m], mass [kg], material, index) of the smallest and largest particle of every particle material
    among the particles [start, stop) (default all): the contacts that bound a limit over the model."""
    stop = model.particle_count if stop is None else stop
    radius, material = model.radius_host[start:stop], model.material_host[start:stop]
    out = []
    for k in np.unique(material):
        idx = np.flatnonzero(material == k)
        for i in {int(idx[np.argmin(radius[idx])]), int(idx[np.argmax(radius[idx])])}:
            out.append((float(radius[i]), float(model.mass_host[start + i]), int(k), start + i))
    return out


def model_rayleigh_time(model):
    """Smallest Rayleigh time over the model's particles: (T_R [s], particle index)."""
    best = (math.inf, -1)
    for k in np.unique(model.material_host):
        mat = model.materials[int(k)]
        idx = np.flatnonzero(model.material_host == k)
        i = int(idx[np.argmin(model.radius_host[idx])])
        t = float(rayleigh_time(model.radius_host[i], mat.density, mat.young_modulus, mat.poisson_ratio))
        best = min(best, (t, i))
    return best


def model_contact_time(model, impact_speed):
    """Shortest Hertz contact duration among the candidate contacts at ``impact_speed`` [m/s].

    Returns (t_c [s], description of the contact).
    """
    require(isinstance(impact_speed, (int, float)) and math.isfinite(impact_speed) and impact_speed > 0,
            "impact_speed", impact_speed, "> 0 m/s")
    cands = particle_candidates(model)
    best = (math.inf, "")
    for a, (r_a, m_a, k_a, i_a) in enumerate(cands):
        for r_b, m_b, k_b, i_b in cands[a:]:
            e_eff = effective_young_modulus(model.materials[k_a], model.materials[k_b])
            t = hertz_contact_time(m_a * m_b / (m_a + m_b), r_a * r_b / (r_a + r_b), e_eff, impact_speed)
            pair = f"particles {i_a} and {i_b}" if i_a != i_b else f"two particles the size of particle {i_a}"
            best = min(best, (float(t), pair))
        for w, spec in enumerate(model.walls):
            e_eff = effective_young_modulus(model.materials[k_a], model.materials[spec.material])
            t = hertz_contact_time(m_a, r_a, e_eff, impact_speed)
            best = min(best, (float(t), f"particle {i_a} and wall {w}"))
    return best


def estimate_impact_speed(model, gravity, *, height=None, wall_speed=0.0):
    """A generous estimate of the fastest relative normal impact speed of a scene [m/s].

    Twice the largest of: the fastest initial particle speed plus the free-fall speed over the
    scene height, sqrt(2 |g| H) (H: ``height`` or the vertical extent of the initial particle
    positions plus their largest diameter), the fastest wall, and 1 m/s (so a scene at rest is
    still checked at a realistic speed). The factor two covers two particles meeting head-on.
    """
    g = float(np.linalg.norm(gravity))
    if height is None:
        z = model.initial_positions @ (np.asarray(gravity) / g) if g > 0 else np.zeros(1)
        height = float(np.ptp(z)) + 2.0 * float(model.radius_host.max())
    speed0 = float(np.sqrt(np.sum(model.initial_velocities**2, axis=1)).max())
    return 2.0 * max(speed0 + math.sqrt(2.0 * g * height), float(wall_speed), MIN_IMPACT_SPEED)


def time_step_report(model, dt, impact_speed, viscosity=0.0):
    """Compare ``dt`` [s] with the Rayleigh time and the Hertz contact duration at ``impact_speed`` [m/s], both
    scaled by the damping factor of the lowest restitution, and with the viscous bridge's dashpot (``viscosity``
    [Pa s]: the law's, when its viscous term is on; 0 without).

    Returns:
        dict with ``dt``, ``rayleigh_time``, ``rayleigh_particle``, ``rayleigh_fraction`` (dt/T_R),
        ``impact_speed``, ``contact_time``, ``contact_pair``, ``contact_fraction`` (dt/t_c),
        ``min_restitution``, ``damping_factor`` (D), ``viscous_time`` (2 m*/c, inf without),
        ``recommended_dt`` (the largest dt without a warning), ``max_dt`` (the refusal limit),
        ``limits`` ({name: refusal limit [s]}; "viscous bridge" only with a viscous law),
        ``status`` ("ok", "warn" or "unstable") and ``line`` (one printable sentence).
    """
    t_r, i_r = model_rayleigh_time(model)
    t_c, pair = model_contact_time(model, float(impact_speed))
    e_min = model_min_restitution(model)
    damping = damping_factor(e_min)
    t_v = viscous_time(model, viscosity)
    f_r, f_c = dt / t_r, dt / t_c
    limits = {f"Rayleigh {RAYLEIGH_LIMIT:g} D T_R": rayleigh_limit(t_r, e_min),
              f"Hertz {CONTACT_LIMIT:g} D t_c at {impact_speed:.3g} m/s": CONTACT_LIMIT * damping * t_c}
    if math.isfinite(t_v):
        limits["viscous bridge"] = VISCOUS_LIMIT * t_v
    limit = min(limits.values())
    recommended = min(RAYLEIGH_WARN * t_r, CONTACT_WARN * t_c, limit)
    if dt > limit:
        status = "unstable"
    elif dt > recommended:
        status = "warn"
    else:
        status = "ok"
    viscous = f"; the viscous bridge's dashpot allows {VISCOUS_LIMIT * t_v:.2g} s" if math.isfinite(t_v) else ""
    line = (f"dt = {dt:.3g} s is {100 * f_r:.0f}% of the Rayleigh time {t_r:.3g} s (particle {i_r}) and "
            f"{100 * f_c:.0f}% of the Hertz contact time {t_c:.3g} s at {impact_speed:.3g} m/s ({pair}); damping "
            f"at e = {e_min:.2g} scales the limits by D = {damping:.2f}{viscous}; recommended <= {recommended:.2g} s, "
            f"stable limit {limit:.2g} s [{status}]")
    return {"dt": float(dt), "rayleigh_time": t_r, "rayleigh_particle": i_r, "rayleigh_fraction": f_r,
            "impact_speed": float(impact_speed), "contact_time": t_c, "contact_pair": pair, "contact_fraction": f_c,
            "min_restitution": e_min, "damping_factor": damping, "viscous_time": t_v, "limits": limits,
            "recommended_dt": recommended, "max_dt": limit, "status": status, "line": line}


def time_step_hint(report) -> str:
    """A one-sentence hint naming dt as a fraction of the tighter limit and a safe value."""
    name, bound = min(report["limits"].items(), key=lambda item: item[1])
    what, frac = f"the {name} limit", report["dt"] / bound
    if report["status"] == "ok":
        return f"dt is {100 * frac:.0f}% of {what}, within the recommended range"
    return f"dt is {100 * frac:.0f}% of {what}; use <= {report['recommended_dt']:.2g} s"
