"""Contact-law selection: frozen, hashable descriptions of which sub-models a scene uses.

A law's *structure* (rolling on/off, which cohesion model, area rule, ...) selects the compiled
kernel; its numeric parameters are passed to the kernel at launch, so a parameter sweep never
recompiles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import is_real, require, warn_unless


def _as_floats(law, *names):
    """Real fields stored as floats, so that 1800000 and 1.8e6 make equal (and equally hashed) laws."""
    for name in names:
        value = getattr(law, name)
        if is_real(value):
            object.__setattr__(law, name, float(value))


def _require_flag(law, name):
    """A True/False field of a frozen law (NumPy's bool taken as Python's, so that equal laws hash alike)."""
    value = getattr(law, name)
    require(isinstance(value, (bool, np.bool_)), name, value, "True or False")
    object.__setattr__(law, name, bool(value))


@dataclass(frozen=True)
class SJKR:
    """Simplified JKR cohesion: F_n = k_n delta - A * CED while delta > 0 (Eq. 7).

    Args:
        energy_density: Cohesion energy density CED [J/m^3], >= 0.
        area: Contact-area rule. ``"intersection"`` (default): the exact circle in which two
            spheres intersect, about 2 pi R* delta; ``"paper"``: a = sqrt(R* delta), A = pi a^2.
    """

    energy_density: float = 18e5
    area: str = "intersection"

    def __post_init__(self):
        require(is_real(self.energy_density) and 0.0 <= self.energy_density < math.inf, "energy_density",
                self.energy_density, "[0, inf) J/m^3")
        require(self.area in ("intersection", "paper"), "area", self.area, "'intersection' or 'paper'")
        _as_floats(self, "energy_density")

    @property
    def strength(self) -> float:
        """The value a per-world override replaces (CED [J/m^3])."""
        return self.energy_density


@dataclass(frozen=True)
class EasoBridge:
    """Easo liquid bridge (Eqs. 8-13) with per-contact bridge (rupture) state.

    Args:
        surface_tension: Liquid surface tension ST [N/m], >= 0.
        contact_angle: Default contact angle theta [rad], in [0, pi/2] (materials may override).
        liquid_fraction: Default liquid volume per solid volume f [-], in [1e-9, 1].
        viscous: Add the viscous bridge force 6 pi eta R*^2 v_n / max(D, 0.01 R*) (off by default).
        viscosity: Liquid dynamic viscosity eta [Pa s], used only when ``viscous``.
        rupture_cap: s_max: D_rupture <= (s_max - 1)(R_i + R_j); None disables the cap.
    """

    surface_tension: float = 1.8
    contact_angle: float = math.radians(40.0)
    liquid_fraction: float = 0.05
    viscous: bool = False
    viscosity: float = 1e-3
    rupture_cap: float | None = 1.1

    def __post_init__(self):
        require(is_real(self.surface_tension) and 0.0 <= self.surface_tension < math.inf, "surface_tension",
                self.surface_tension, "[0, inf) N/m")
        require(is_real(self.contact_angle) and 0.0 <= self.contact_angle <= math.pi / 2, "contact_angle",
                self.contact_angle, "[0, pi/2] rad")
        require(is_real(self.liquid_fraction) and 1e-9 <= self.liquid_fraction <= 1.0, "liquid_fraction",
                self.liquid_fraction, "[1e-9, 1]")
        _require_flag(self, "viscous")
        require(is_real(self.viscosity) and 0.0 <= self.viscosity < math.inf, "viscosity", self.viscosity,
                "[0, inf) Pa s")
        if self.rupture_cap is not None:
            require(is_real(self.rupture_cap) and 1.0 < self.rupture_cap < math.inf, "rupture_cap", self.rupture_cap,
                    "> 1 (or None)")
        _as_floats(self, "surface_tension", "contact_angle", "liquid_fraction", "viscosity", "rupture_cap")
        warn_unless(self.surface_tension <= 50.0, "surface_tension", self.surface_tension, "<= 50 N/m",
                    "surface_tension is in N/m (water: 72.8 mN/m = 0.0728 N/m)")

    @property
    def strength(self) -> float:
        """The value a per-world override replaces (ST [N/m])."""
        return self.surface_tension


@dataclass(frozen=True)
class ContactLaw:
    """Which contact sub-models act, and how they combine.

    Args:
        rolling: EPSD2 rolling resistance with history (Eq. 14).
        cohesion: None, an :class:`SJKR` or an :class:`EasoBridge`.
        friction_includes_cohesion: If False (default, the convention of the engine the study
            used), the Coulomb limit mu |F_n| and the rolling limit mu_r R* |F_n| use the Hertz
            normal force with damping and without cohesion. If True, |F_n| includes the cohesive
            term, so attraction lowers the friction limit.
    """

    rolling: bool = True
    cohesion: SJKR | EasoBridge | None = None
    friction_includes_cohesion: bool = False

    def __post_init__(self):
        _require_flag(self, "rolling")
        _require_flag(self, "friction_includes_cohesion")
        require(self.cohesion is None or isinstance(self.cohesion, (SJKR, EasoBridge)), "cohesion",
                self.cohesion, "None, warp_dem.SJKR(...) or warp_dem.EasoBridge(...)")

    @property
    def cohesion_kind(self) -> str:
        """'none', 'sjkr' or 'elb'."""
        if isinstance(self.cohesion, SJKR):
            return "sjkr"
        if isinstance(self.cohesion, EasoBridge):
            return "elb"
        return "none"

    @property
    def has_bridges(self) -> bool:
        """True when contacts carry bridge state and act beyond touch."""
        return self.cohesion_kind == "elb"

    def kernel_key(self) -> tuple:
        """The structural part of the law: what the compiled kernel depends on."""
        c = self.cohesion
        return (
            self.rolling,
            self.cohesion_kind,
            c.area if isinstance(c, SJKR) else None,
            bool(c.viscous) if isinstance(c, EasoBridge) else False,
            (c.rupture_cap is not None) if isinstance(c, EasoBridge) else False,
            self.friction_includes_cohesion,
        )


def bridge_liquid_share(r_i, r_j):
    """phi_i = 0.5 (1 - sqrt(1 - R_j^2 / (R_i + R_j)^2)): share of particle i's liquid in one bridge."""
    return 0.5 * (1.0 - math.sqrt(1.0 - r_j * r_j / (r_i + r_j) ** 2))


def bridge_volume(r_i, r_j, liquid_i, liquid_j):
    """Bridge liquid volume V_LB = V_liq,i phi_i + V_liq,j phi_j [m^3] (radii in m, volumes in m^3)."""
    return liquid_i * bridge_liquid_share(r_i, r_j) + liquid_j * bridge_liquid_share(r_j, r_i)


def rupture_distance(volume, theta, r_i, r_j, rupture_cap):
    """D_rupture = (1 + 0.5 theta) V_LB^(1/3) (Eq. 9), capped at (s_max - 1)(R_i + R_j) [m]."""
    d = (1.0 + 0.5 * theta) * volume ** (1.0 / 3.0)
    if rupture_cap is not None:
        d = min(d, (rupture_cap - 1.0) * (r_i + r_j))
    return d


def easo_force(surface_tension, volume, theta, r_i, r_j, gap):
    """Easo bridge force F_L [N] at surface gap D = max(gap, 0) [m] (Eqs. 10-13), NumPy/scalar reference."""
    r1, r2 = min(r_i, r_j), max(r_i, r_j)
    v_star = volume / r2**3
    ln_v = math.log(v_star)
    a = -1.1 * v_star ** (-0.53)
    b = (-0.148 * ln_v - 0.96) * theta * theta - 0.0082 * ln_v + 0.48
    c = 0.0018 * ln_v + 0.078
    d = max(gap, 0.0)
    return math.pi * surface_tension * math.sqrt(r1 * r2) * (c + math.exp(a * d / r2 + b))


def sjkr_area(r_i, r_j, overlap, area="intersection"):
    """SJKR contact area A [m^2] of particle radius r_i [m] at ``overlap`` [m] against r_j [m] (inf: a wall).

    ``"intersection"``: the circle in which the two spheres (or the sphere and the wall plane) intersect;
    ``"paper"``: pi R* delta. Host reference of the force kernels' area (kernels/terms.py).
    """
    r_eff = r_i if math.isinf(r_j) else r_i * r_j / (r_i + r_j)
    if area == "paper":
        return math.pi * r_eff * overlap
    if math.isinf(r_j):
        return math.pi * max(2.0 * r_i * overlap - overlap * overlap, 0.0)
    d = r_i + r_j - overlap
    return math.pi * abs((d - r_i - r_j) * (d + r_i - r_j) * (d - r_i + r_j) * (d + r_i + r_j) / (4.0 * d * d))
