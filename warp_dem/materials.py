"""Materials (SI units) and the rules that mix two of them into one contact."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import is_real, require, warn_unless


@dataclass(frozen=True)
class Material:
    """Elastic and frictional properties of a particle or wall material.

    Args:
        density: Solid density [kg/m^3], > 0. Ignored for walls.
        young_modulus: Young's modulus E [Pa], > 0; ``math.inf`` makes a rigid wall.
        poisson_ratio: Poisson ratio nu [-], in (-1, 0.5).
        restitution: Normal coefficient of restitution e [-], in [0, 1].
        friction: Sliding (Coulomb) friction coefficient mu [-], >= 0.
        rolling_friction: Rolling friction coefficient mu_r [-], >= 0 (EPSD2).
        liquid_fraction: Liquid volume per solid volume for the Easo bridge [-], in [0, 1];
            None uses the law's value.
        contact_angle: Liquid contact angle [rad], in [0, pi/2]; None uses the law's value.
    """

    density: float = 2750.0
    young_modulus: float = 3e8
    poisson_ratio: float = 0.3
    restitution: float = 0.2
    friction: float = 0.5
    rolling_friction: float = 0.0
    liquid_fraction: float | None = None
    contact_angle: float | None = None

    def __post_init__(self):
        for name in ("density", "young_modulus", "poisson_ratio", "restitution", "friction", "rolling_friction",
                     "liquid_fraction", "contact_angle"):
            value = getattr(self, name)
            require(value is None and name in ("liquid_fraction", "contact_angle")
                    or is_real(value), name, value,
                    "a real number" + (" or None" if name in ("liquid_fraction", "contact_angle") else ""))
        require(math.isfinite(self.density) and self.density > 0, "density", self.density, "> 0 kg/m^3")
        require(self.young_modulus > 0 and not math.isnan(self.young_modulus), "young_modulus",
                self.young_modulus, "> 0 Pa (math.inf for a rigid wall)")
        require(-1.0 < self.poisson_ratio < 0.5, "poisson_ratio", self.poisson_ratio, "(-1, 0.5)")
        require(0.0 <= self.restitution <= 1.0, "restitution", self.restitution, "[0, 1]")
        require(0.0 <= self.friction < math.inf, "friction", self.friction, "[0, inf)")
        require(0.0 <= self.rolling_friction < math.inf, "rolling_friction", self.rolling_friction, "[0, inf)")
        if self.liquid_fraction is not None:
            require(0.0 <= self.liquid_fraction <= 1.0, "liquid_fraction", self.liquid_fraction, "[0, 1]")
        if self.contact_angle is not None:
            require(0.0 <= self.contact_angle <= math.pi / 2, "contact_angle", self.contact_angle,
                    "[0, pi/2] rad")
        self._warn_implausible()

    def _warn_implausible(self):
        """Valid values no granular material has: most often a unit slip (see PlausibilityWarning)."""
        warn_unless(100.0 <= self.density <= 25000.0, "density", self.density, "100-25000 kg/m^3",
                    "density is in kg/m^3 (2.65 g/cm^3 = 2650 kg/m^3)", stacklevel=5)
        warn_unless(self.young_modulus >= 1e4, "young_modulus", self.young_modulus, ">= 1e4 Pa",
                    "young_modulus is in Pa (0.3 GPa = 3e8 Pa)", stacklevel=5)
        warn_unless(self.rolling_friction <= 1.0, "rolling_friction", self.rolling_friction, "[0, 1]",
                    "mu_r is EPSD2's dimensionless coefficient (limit torque mu_r R* F_n; grains about 0.01-0.5)",
                    stacklevel=5)

    @property
    def shear_modulus(self) -> float:
        """Shear modulus G = E / (2 (1 + nu)) [Pa]."""
        return self.young_modulus / (2.0 * (1.0 + self.poisson_ratio))


def _compliance(mat: Material) -> float:
    return 0.0 if math.isinf(mat.young_modulus) else (1.0 - mat.poisson_ratio**2) / mat.young_modulus


def _shear_compliance(mat: Material) -> float:
    if math.isinf(mat.young_modulus):
        return 0.0
    return 2.0 * (2.0 - mat.poisson_ratio) * (1.0 + mat.poisson_ratio) / mat.young_modulus


def effective_young_modulus(a: Material, b: Material) -> float:
    """E* with 1/E* = (1-nu_a^2)/E_a + (1-nu_b^2)/E_b [Pa]."""
    c = _compliance(a) + _compliance(b)
    require(c > 0.0, "young_modulus", "inf/inf", "at least one finite modulus per contact")
    return 1.0 / c


def effective_shear_modulus(a: Material, b: Material) -> float:
    """G* with 1/G* = 2(2-nu_a)(1+nu_a)/E_a + 2(2-nu_b)(1+nu_b)/E_b [Pa]."""
    return 1.0 / (_shear_compliance(a) + _shear_compliance(b))


def damping_beta(restitution: float) -> float:
    """beta = ln(e) / sqrt(ln(e)^2 + pi^2), in [-1, 0]; e = 0 gives the limit -1."""
    if restitution <= 0.0:
        return -1.0
    ln_e = math.log(restitution)
    return ln_e / math.sqrt(ln_e * ln_e + math.pi * math.pi)


@dataclass(frozen=True)
class PairProperties:
    """Mixed properties of one material pair, as the kernels use them."""

    young_modulus: float  # E* [Pa]
    shear_modulus: float  # G* [Pa]
    beta: float  # damping factor from restitution [-]
    friction: float  # mu [-]
    rolling_friction: float  # mu_r [-]


def mix_particles(a: Material, b: Material) -> PairProperties:
    """Particle-particle mixing rule.

    E* and G* follow Hertz-Mindlin; restitution, friction and rolling friction are the
    arithmetic means of the two materials (identical materials give their own values).
    """
    e = 0.5 * (a.restitution + b.restitution)
    return PairProperties(effective_young_modulus(a, b), effective_shear_modulus(a, b), damping_beta(e),
                          0.5 * (a.friction + b.friction), 0.5 * (a.rolling_friction + b.rolling_friction))


def mix_wall(particle: Material, wall: Material) -> PairProperties:
    """Particle-wall rule: E*, G* mixed; restitution, friction and rolling friction of the wall."""
    return PairProperties(effective_young_modulus(particle, wall), effective_shear_modulus(particle, wall),
                          damping_beta(wall.restitution), wall.friction, wall.rolling_friction)
