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
* ``dt > T_R`` or ``dt > t_c / 2`` is refused. Velocity Verlet is stable on a linear spring only
  for ``dt < 2 / omega``; the Hertz contact is stiffest at its peak overlap, where
  ``omega_max t_c`` is about 3.6, so an impact is integrated stably only for ``dt < ~0.55 t_c``.
  At the particle level, a step longer than the Rayleigh time lets elastic waves skip a whole
  particle, and in a packing of many contacts the stiffest mode is faster than a single contact.
  Measured (tests/test_extremes.py::test_dt_above_the_stable_limit_is_refused_and_caught_if_forced):
  a 200-sphere column resting on a floor (E = 3e8 Pa, R = 5 mm) runs stably at dt = 1.0 T_R and
  explodes within 50 steps at 1.2 T_R. Head-on pairs (e = 0.5; dt as a multiple of
  min(T_R, t_c/2)): at 0.5x the rebound is within 15% of e at 1, 10 and 100 m/s; at 0.9x the
  10 m/s pair already gains energy (rebound 1.13), and at 1.2x the 10 and 100 m/s pairs blow up.

The impact speed used for t_c is the caller's, or an estimate (:func:`estimate_impact_speed`).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import require
from .materials import effective_young_modulus

RAYLEIGH_WARN = 0.3
RAYLEIGH_LIMIT = 1.0
CONTACT_WARN = 0.1
CONTACT_LIMIT = 0.5
MIN_IMPACT_SPEED = 1.0  # [m/s] floor of the estimated impact speed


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


def _particle_candidates(model):
    """(radius, mass, material) of the smallest and largest particle of every particle material."""
    out = []
    for k in np.unique(model.material_host):
        idx = np.flatnonzero(model.material_host == k)
        for i in {int(idx[np.argmin(model.radius_host[idx])]), int(idx[np.argmax(model.radius_host[idx])])}:
            out.append((float(model.radius_host[i]), float(model.mass_host[i]), int(k), i))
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
    cands = _particle_candidates(model)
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


def time_step_report(model, dt, impact_speed):
    """Compare ``dt`` [s] with the Rayleigh time and the Hertz contact duration at ``impact_speed``.

    Returns:
        dict with ``dt``, ``rayleigh_time``, ``rayleigh_particle``, ``rayleigh_fraction`` (dt/T_R),
        ``impact_speed``, ``contact_time``, ``contact_pair``, ``contact_fraction`` (dt/t_c),
        ``recommended_dt`` (the largest dt without a warning), ``max_dt`` (the refusal limit),
        ``status`` ("ok", "warn" or "unstable") and ``line`` (one printable sentence).
    """
    t_r, i_r = model_rayleigh_time(model)
    t_c, pair = model_contact_time(model, float(impact_speed))
    f_r, f_c = dt / t_r, dt / t_c
    recommended = min(RAYLEIGH_WARN * t_r, CONTACT_WARN * t_c)
    limit = min(RAYLEIGH_LIMIT * t_r, CONTACT_LIMIT * t_c)
    if dt > limit:
        status = "unstable"
    elif dt > recommended:
        status = "warn"
    else:
        status = "ok"
    line = (f"dt = {dt:.3g} s is {100 * f_r:.0f}% of the Rayleigh time {t_r:.3g} s (particle {i_r}) and "
            f"{100 * f_c:.0f}% of the Hertz contact time {t_c:.3g} s at {impact_speed:.3g} m/s ({pair}); "
            f"recommended <= {recommended:.2g} s, stable limit {limit:.2g} s [{status}]")
    return {"dt": float(dt), "rayleigh_time": t_r, "rayleigh_particle": i_r, "rayleigh_fraction": f_r,
            "impact_speed": float(impact_speed), "contact_time": t_c, "contact_pair": pair, "contact_fraction": f_c,
            "recommended_dt": recommended, "max_dt": limit, "status": status, "line": line}


def time_step_hint(report) -> str:
    """A one-sentence hint naming dt as a fraction of the tighter limit and a safe value."""
    frac_r = report["rayleigh_fraction"] / RAYLEIGH_LIMIT
    frac_c = report["contact_fraction"] / CONTACT_LIMIT
    if frac_r >= frac_c:
        what, frac = "the Rayleigh limit", frac_r
    else:
        what, frac = f"the Hertz limit t_c/2 at {report['impact_speed']:.3g} m/s", frac_c
    if report["status"] == "ok":
        return f"dt is {100 * frac:.0f}% of {what}, within the recommended range"
    return f"dt is {100 * frac:.0f}% of {what}; use <= {report['recommended_dt']:.2g} s"
