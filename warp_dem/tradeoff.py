"""Speed versus accuracy: variant definitions, two-body measurements, error metrics, Pareto fronts.

A *variant* changes one setting of a reference run (float64, time step 2.5% of the Rayleigh time,
full stiffness, no coarse graining, default skin): the time step as a fraction of the Rayleigh
time, the floating-point precision, a scaled-down Young's modulus with the larger time step it
allows, the coarse-graining factor or the neighbour skin. For each variant we measure the wall
time and the error in what users report, then keep the variants no other variant beats on both
(the Pareto front).

Two-body level: a head-on sphere-sphere impact and a sphere-wall impact, measured with the
variant's settings and compared with the closed-form Hertz values (restitution = input e,
contact duration t_c and peak force; for e < 1 the Hertz values carry a damping correction
obtained once by integrating the same force law with a high-accuracy ODE solver) and with the
reference run.

Formulae:
    Rayleigh time T_R = pi R_min sqrt(rho / G) / (0.1631 nu + 0.8766).
    Hertz (elastic) contact time t_c = 2.87 (m*^2 / (R* E*^2 v))^(1/5),
    peak overlap delta_max = (15 m* v^2 / (16 E* sqrt(R*)))^(2/5),
    peak force F_max = (4/3) E* sqrt(R*) delta_max^(3/2).

The Rayleigh time and the contact time come from ``warp_dem.timestep`` (the robustness module)
when it is importable; the same formulae are implemented here as a fallback (the module did not
exist when this one was written), and a test checks that both agree.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np

from .errors import is_finite, require
from .materials import Material, damping_beta, effective_young_modulus

try:  # the robustness module's implementation, when present
    from . import timestep as _timestep
except ImportError:  # pragma: no cover - only without warp_dem.timestep
    _timestep = None

REFERENCE_DT_FRACTION = 0.025
DEFAULT_SKIN_FACTOR = 0.2  # Simulator's default skin, x mean radius

# ---------------------------------------------------------------------------------------------- time scales


def rayleigh_time(radius, density, young_modulus, poisson_ratio) -> float:
    """Rayleigh time step T_R = pi R sqrt(rho/G) / (0.1631 nu + 0.8766) [s].

    Args:
        radius: Smallest particle radius R_min [m].
        density: Particle density rho [kg/m^3].
        young_modulus: Young's modulus E [Pa].
        poisson_ratio: Poisson ratio nu [-].
    """
    if _timestep is not None and hasattr(_timestep, "rayleigh_time"):
        return float(_timestep.rayleigh_time(radius, density, young_modulus, poisson_ratio))
    return _rayleigh_time_formula(radius, density, young_modulus, poisson_ratio)


def _rayleigh_time_formula(radius, density, young_modulus, poisson_ratio) -> float:
    shear = young_modulus / (2.0 * (1.0 + poisson_ratio))
    return math.pi * radius * math.sqrt(density / shear) / (0.1631 * poisson_ratio + 0.8766)


def material_rayleigh_time(material: Material, radius_min: float) -> float:
    """Rayleigh time [s] of ``material`` for the smallest radius ``radius_min`` [m]."""
    return rayleigh_time(radius_min, material.density, material.young_modulus, material.poisson_ratio)


def hertz_contact_time(m_eff, r_eff, e_eff, speed) -> float:
    """Elastic Hertz contact duration t_c = 2.87 (m*^2 / (R* E*^2 v))^(1/5) [s].

    Args:
        m_eff: Effective mass m* [kg].
        r_eff: Effective radius R* [m].
        e_eff: Effective Young's modulus E* [Pa].
        speed: Normal approach speed v [m/s], > 0.
    """
    _require_impact(m_eff=m_eff, r_eff=r_eff, e_eff=e_eff, speed=speed)
    return 2.87 * (m_eff**2 / (r_eff * e_eff**2 * speed)) ** 0.2


def _require_impact(**values):
    """Each named impact quantity (mass [kg], radius [m], modulus [Pa], speed [m/s]) finite and > 0."""
    for name, value in values.items():
        require(is_finite(value) and value > 0, name, value, "a finite number > 0")


def hertz_peak_overlap(m_eff, r_eff, e_eff, speed) -> float:
    """Elastic Hertz peak overlap (15 m* v^2 / (16 E* sqrt(R*)))^(2/5) [m]."""
    _require_impact(m_eff=m_eff, r_eff=r_eff, e_eff=e_eff, speed=speed)
    return (15.0 * m_eff * speed**2 / (16.0 * e_eff * math.sqrt(r_eff))) ** 0.4


def hertz_peak_force(m_eff, r_eff, e_eff, speed) -> float:
    """Elastic Hertz peak normal force (4/3) E* sqrt(R*) delta_max^(3/2) [N]."""
    d = hertz_peak_overlap(m_eff, r_eff, e_eff, speed)
    return 4.0 / 3.0 * e_eff * math.sqrt(r_eff) * d**1.5



def run_clock(device):
    """The clock that measures cost on ``device`` [s]: process CPU time on the CPU, wall-clock on CUDA.

    Warp's CPU backend runs each kernel on the calling thread, so the process CPU time is the
    compute the run needed and is unaffected by other load on a shared machine; on a GPU the host
    waits for the device, so the wall-clock time (with a device synchronisation) is the cost.
    """
    import warp as wp

    return time.perf_counter if wp.get_device(device).is_cuda else time.process_time


@contextlib.contextmanager
def quiet_time_step_warnings():
    """Silence the simulator's time-step advice: the study runs large steps on purpose."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"time step.*", category=UserWarning)
        yield


# ---------------------------------------------------------------------------------------------- variants


@dataclass(frozen=True)
class Variant:
    """One point of the trade study: the reference with one (or a few) settings changed.

    Args:
        name: Short label used in tables and figures.
        axis: Which axis it belongs to ("reference", "dt", "precision", "stiffness",
            "coarse_graining", "skin", "combined").
        dt_fraction: Time step as a fraction of the variant's own Rayleigh time [-] (the
            Rayleigh time of the scaled modulus and coarse-grained smallest radius).
        precision: "float32" or "float64".
        young_scale: Factor on the Young's modulus of the particles and of the walls [-] (a rigid wall stays
            rigid).
        coarse_graining: Particle size factor with the same fill [-] (drawdown level only).
        skin_factor: Neighbour skin as a multiple of the mean radius [-].
        jitter: Random displacement of every initial position [x smallest radius] (0: none). The
            "noise floor" variant perturbs the reference by 1e-6 R_min: its difference from the
            reference is the chaotic sensitivity of the flow, the floor below which no setting's
            error can be resolved.
        fast_math: ``Simulator(fast_math=True)``: CUDA's approximate division, roots and
            transcendentals in the step (drawdown level; the CPU ignores it, so there it equals the
            same variant without it).
    """

    name: str
    axis: str
    dt_fraction: float = REFERENCE_DT_FRACTION
    precision: str = "float64"
    young_scale: float = 1.0
    coarse_graining: float = 1.0
    skin_factor: float = DEFAULT_SKIN_FACTOR
    jitter: float = 0.0
    fast_math: bool = False

    def __post_init__(self):
        require(is_finite(self.dt_fraction) and self.dt_fraction > 0, "dt_fraction", self.dt_fraction,
                "finite and > 0 (a fraction of the Rayleigh time)")
        require(self.precision in ("float32", "float64"), "precision", self.precision, "'float32' or 'float64'")
        require(is_finite(self.young_scale) and self.young_scale > 0, "young_scale", self.young_scale, "finite and > 0")
        require(is_finite(self.coarse_graining) and self.coarse_graining >= 1, "coarse_graining", self.coarse_graining,
                "finite and >= 1")
        require(is_finite(self.skin_factor) and self.skin_factor > 0, "skin_factor", self.skin_factor,
                "finite and > 0 (mean radii)")
        require(is_finite(self.jitter) and self.jitter >= 0, "jitter", self.jitter, "finite and >= 0 (smallest radii)")

    def material(self, material: Material) -> Material:
        """``material`` with its Young's modulus scaled by :attr:`young_scale` (rigid stays rigid)."""
        if math.isinf(material.young_modulus) or self.young_scale == 1.0:
            return material
        return dataclasses.replace(material, young_modulus=material.young_modulus * self.young_scale)

    def time_step(self, material: Material, radius_min: float) -> float:
        """Time step [s]: ``dt_fraction`` x the Rayleigh time of the scaled material.

        Args:
            material: Unscaled particle material.
            radius_min: Smallest particle radius before this variant's coarse graining [m].
        """
        return self.dt_fraction * material_rayleigh_time(self.material(material), radius_min * self.coarse_graining)

    def describe(self) -> str:
        """Settings in words, e.g. ``dt=10% T_R, float32, E x1, CG 1, skin 0.2 R``."""
        text = (f"dt={100 * self.dt_fraction:g}% T_R, {self.precision}, E x{self.young_scale:g}, "
                f"CG {self.coarse_graining:g}, skin {self.skin_factor:g} R")
        text += f", jitter {self.jitter:g} R_min" if self.jitter else ""
        return text + (", fast math" if self.fast_math else "")


REFERENCE = Variant("reference", "reference")


def build_variants(*, level="two-body", dt_fractions=(0.05, 0.1, 0.2, 0.4), precisions=("float32",),
                   young_scales=(0.1, 0.01), coarse_grainings=(1.5, 2.0), skin_factors=(0.05, 0.1, 0.4),
                   combined=True, noise_floor=None, reference=REFERENCE) -> list[Variant]:
    """The reference followed by one-factor-at-a-time variants along each axis.

    Args:
        level: "two-body" (no coarse-graining axis) or "drawdown".
        dt_fractions: Time steps as fractions of the Rayleigh time [-].
        precisions: Precisions other than the reference's.
        young_scales: Factors on the Young's modulus; the time step stays ``reference.dt_fraction``
            of the (longer) Rayleigh time of the softened material, i.e. grows as 1/sqrt(scale).
        coarse_grainings: Coarse-graining factors other than 1 (drawdown level only).
        skin_factors: Skins [x mean radius]; the reference's own value is skipped.
        combined: Add the settings production runs use together: float32 at 10% and 20% T_R
            (the study's 1e-5 s is about 20%), at the drawdown level also with fast math at 20%.
        noise_floor: Add the reference with initial positions jittered by 1e-6 R_min (default: at
            the drawdown level only; a binary impact is not chaotic).
        reference: The reference variant.

    Returns:
        Variants, the reference first; names are unique.
    """
    if level not in ("two-body", "drawdown"):
        raise ValueError(f"level must be 'two-body' or 'drawdown', got {level!r}")
    ref = reference
    out = [ref]
    if noise_floor is None:
        noise_floor = level == "drawdown"
    if noise_floor:
        out.append(dataclasses.replace(ref, name="ref jitter", axis="noise", jitter=1e-6))
    for f in dt_fractions:
        if f != ref.dt_fraction:
            out.append(dataclasses.replace(ref, name=f"dt {100 * f:g}%", axis="dt", dt_fraction=float(f)))
    for p in precisions:
        if p != ref.precision:
            out.append(dataclasses.replace(ref, name=p, axis="precision", precision=p))
    for s in young_scales:
        if s != ref.young_scale:
            out.append(dataclasses.replace(ref, name=f"E x{s:g}", axis="stiffness", young_scale=float(s)))
    if level == "drawdown":
        for c in coarse_grainings:
            if c != ref.coarse_graining:
                out.append(dataclasses.replace(ref, name=f"CG {c:g}", axis="coarse_graining",
                                               coarse_graining=float(c)))
    for k in skin_factors:
        if k != ref.skin_factor:
            out.append(dataclasses.replace(ref, name=f"skin {k:g}R", axis="skin", skin_factor=float(k)))
    if combined:
        for f in (0.1, 0.2):
            out.append(dataclasses.replace(ref, name=f"f32 dt {100 * f:g}%", axis="combined", precision="float32",
                                           dt_fraction=f))
        if level == "drawdown":
            out.append(dataclasses.replace(ref, name="f32 dt 20% fast", axis="combined", precision="float32",
                                           dt_fraction=0.2, fast_math=True))
    names = [v.name for v in out]
    if len(set(names)) != len(names):
        raise ValueError(f"variant names are not unique: {names}")
    return out


# ---------------------------------------------------------------------------------------------- two-body level


@dataclass
class ImpactResult:
    """What a user reads from one binary impact.

    Attributes:
        restitution: Normal rebound speed / approach speed [-].
        contact_time: Contact duration (first touch to separation) [s].
        peak_force: Largest normal contact force magnitude [N].
        peak_overlap: Largest overlap [m].
        steps: Time steps in the measurement window (NaN for the theory).
        run_time: Cost of simulating the window [s] (:func:`run_clock`; NaN for the theory).
    """

    restitution: float
    contact_time: float
    peak_force: float
    peak_overlap: float
    steps: float = float("nan")
    run_time: float = float("nan")


IMPACT_QUANTITIES = ("restitution", "contact_time", "peak_force")


def impact_effective(material: Material, radius: float, kind: str):
    """(m*, R*, E*, beta) of a head-on impact of two equal spheres ("pair") or a sphere on a rigid wall ("wall").

    Args:
        material: Particle material (the wall, when present, is rigid with the same restitution).
        radius: Sphere radius [m].
        kind: "pair" or "wall".

    Returns:
        Effective mass [kg], effective radius [m], effective modulus [Pa], damping beta [-].
    """
    mass = material.density * 4.0 / 3.0 * math.pi * radius**3
    if kind == "pair":
        return 0.5 * mass, 0.5 * radius, effective_young_modulus(material, material), damping_beta(material.restitution)
    if kind == "wall":
        rigid = Material(young_modulus=math.inf, restitution=material.restitution)
        return mass, radius, effective_young_modulus(material, rigid), damping_beta(material.restitution)
    raise ValueError(f"kind must be 'pair' or 'wall', got {kind!r}")


def impact_theory(material: Material, radius: float, speed: float, kind: str = "pair") -> ImpactResult:
    """Exact impact of the library's normal law (Hertz + viscoelastic damping), no discretisation.

    The contact duration and peak force follow from integrating
    m* delta'' = -(k delta^(3/2) + c delta^(1/4) delta') with a high-order ODE solver (relative
    tolerance 1e-11); the restitution is the input e. For e = 1 (c = 0) this is the elastic Hertz
    impact: peak force (4/3) E* sqrt(R*) delta_max^(3/2) and duration 2.9432 delta_max / v (the
    textbook 2.87 (m*^2 / (R* E*^2 v))^(1/5) rounds this constant, 6e-4 high).

    Args:
        material: Particle material.
        radius: Sphere radius [m].
        speed: Normal approach speed [m/s], > 0.
        kind: "pair" or "wall".
    """
    from scipy.integrate import solve_ivp

    _require_impact(radius=radius, speed=speed)
    require(material.restitution > 0, "material.restitution", material.restitution,
            "> 0 for an impact (at 0 the spheres never separate)")
    m, r, e_star, beta = impact_effective(material, radius, kind)
    t_hertz = hertz_contact_time(m, r, e_star, speed)
    d_hertz = hertz_peak_overlap(m, r, e_star, speed)
    k = 4.0 / 3.0 * e_star * math.sqrt(r)
    c = -2.0 * math.sqrt(5.0 / 6.0) * beta * math.sqrt(2.0 * e_star * math.sqrt(r) * m)

    def force(d, v):
        d = max(d, 0.0)
        return k * d**1.5 + c * d**0.25 * v

    def rhs(_t, y):
        return [y[1], -force(y[0], y[1]) / m]

    def separated(_t, y):
        return y[0]

    separated.terminal = True
    separated.direction = -1
    sol = solve_ivp(rhs, (0.0, 10.0 * t_hertz), [0.0, speed], method="DOP853", rtol=1e-11,
                    atol=[1e-13 * d_hertz, 1e-13 * speed], events=separated, dense_output=True)
    t_end = float(sol.t_events[0][0])
    e_out = -float(sol.y_events[0][0][1]) / speed
    ts = np.linspace(0.0, t_end, 20001)
    ys = sol.sol(ts)
    f = np.array([force(a, b) for a, b in zip(ys[0], ys[1])])
    i = int(np.argmax(f))
    from scipy.optimize import minimize_scalar

    lo, hi = ts[max(i - 1, 0)], ts[min(i + 1, len(ts) - 1)]
    res = minimize_scalar(lambda t: -force(*sol.sol(t)), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-6 * t_end})
    return ImpactResult(e_out, t_end, float(-res.fun), float(np.max(ys[0])))


def _crossing(t0, d0, t1, d1):
    """Time at which a linear interpolant from (t0, d0) to (t1, d1) crosses zero."""
    return t0 + (t1 - t0) * (0.0 - d0) / (d1 - d0)


def simulate_impact(material: Material, radius: float, speed: float, *, kind="pair", dt, precision="float64",
                    device="cpu", skin_factor=DEFAULT_SKIN_FACTOR, origin=(0.25, 0.05, 0.25), gap_factor=0.01,
                    time_window=None, timing_repeats=7) -> ImpactResult:
    """Simulate one head-on impact with the library and measure restitution, duration and peak force.

    The overlap is sampled every step and the touch and separation times are found by linear
    interpolation between steps, so the measured duration reflects the integrator, not the
    sampling; the peak force is the largest sampled force (what a user's output would show).
    The run time (:func:`run_clock`) is measured separately, without per-step host reads, for a fixed physical
    window (``time_window``), so variants with different time steps are compared at equal
    simulated time.

    Args:
        material: Particle material (the wall is rigid, same restitution and friction).
        radius: Sphere radius [m].
        speed: Normal approach speed [m/s], > 0.
        kind: "pair" (two equal spheres, each at speed/2) or "wall" (sphere onto a plane).
        dt: Time step [s].
        precision: "float32" or "float64".
        device: Warp device.
        skin_factor: Neighbour skin [x radius].
        origin: Where the impact happens [m]: away from 0 so float32 rounding of positions is as in
            a real scene (the drawdown box spans about 0.6 m).
        gap_factor: Initial surface gap [x radius].
        time_window: Physical time simulated for the run-time measurement [s]; default the
            initial gap's flight time plus twice the exact contact duration.
        timing_repeats: Timed repeats (the fastest is reported: least disturbed by other load); 0 skips
            timing.
    """
    import warp as wp

    from .builder import ModelBuilder
    from .laws import ContactLaw
    from .simulator import Simulator

    _require_impact(radius=radius, speed=speed)
    origin = np.asarray(origin, dtype=np.float64)
    gap = gap_factor * radius
    law = ContactLaw(rolling=False)
    wall_material = Material(young_modulus=math.inf, restitution=material.restitution, friction=material.friction)

    def build():
        b = ModelBuilder()
        if kind == "pair":
            ex = np.array([1.0, 0.0, 0.0])
            b.add_particle(origin - (radius + 0.5 * gap) * ex, radius, material, velocity=0.5 * speed * ex)
            b.add_particle(origin + (radius + 0.5 * gap) * ex, radius, material, velocity=-0.5 * speed * ex)
        elif kind == "wall":
            ez = np.array([0.0, 0.0, 1.0])
            b.add_particle(origin + (radius + gap) * ez, radius, material, velocity=-speed * ez)
            b.add_plane(origin, ez, wall_material)
        else:
            raise ValueError(f"kind must be 'pair' or 'wall', got {kind!r}")
        return b.finalize(device=device, precision=precision)

    def overlap_and_normal_velocity(x, v):
        if kind == "pair":
            return 2.0 * radius - float(np.linalg.norm(x[1] - x[0])), float(v[1, 0] - v[0, 0])
        return radius - float(x[0, 2] - origin[2]), float(v[0, 2])

    exact = impact_theory(material, radius, speed, kind)
    if time_window is None:
        time_window = gap / speed + 2.0 * exact.contact_time
    skin = skin_factor * radius

    with quiet_time_step_warnings():
        sim = Simulator(build(), law, dt, gravity=(0.0, 0.0, 0.0), skin=skin, check_interval=1)
    x, v = sim.positions(), sim.velocities()
    d_prev, _ = overlap_and_normal_velocity(x, v)
    t_prev = 0.0
    t_start = t_end = None
    peak_f = peak_d = 0.0
    max_steps = int(math.ceil((gap / speed + 20.0 * exact.contact_time) / dt)) + 10
    after = 0
    for _ in range(max_steps):
        sim.step(1)
        x, v = sim.positions(), sim.velocities()
        d, _ = overlap_and_normal_velocity(x, v)
        t = sim.time
        if d > 0.0:
            peak_f = max(peak_f, float(np.linalg.norm(sim.forces()[0])))
            peak_d = max(peak_d, d)
            if t_start is None:
                t_start = _crossing(t_prev, d_prev, t, d)
        elif t_start is not None and t_end is None:
            t_end = _crossing(t_prev, d_prev, t, d)
        if t_end is not None:
            after += 1
            if after >= 2:
                break
        d_prev, t_prev = d, t
    if t_start is None or t_end is None:
        raise RuntimeError(f"{kind} impact did not complete in {max_steps} steps of {dt:.3g} s")
    _, vn = overlap_and_normal_velocity(x, v)
    restitution = vn / speed  # rebound speed over approach speed (both signs point apart)

    steps = int(math.ceil(time_window / dt))
    wall = float("nan")
    if timing_repeats > 0:
        with quiet_time_step_warnings():
            timed = Simulator(build(), law, dt, gravity=(0.0, 0.0, 0.0), skin=skin)
        # Every repeat times the same window from the start (approach, contact, rebound): the state is
        # rewound to the initial one; a first pass over the window captures its graphs untimed.
        start = {k: wp.clone(a) for k, a in timed.state_arrays().items()}
        clock = run_clock(timed.device)
        samples = []
        for k in range(int(timing_repeats) + 1):
            for name, a in timed.state_arrays().items():
                if a.shape != start[name].shape:
                    raise RuntimeError(f"impact timing: the state array {name!r} changed shape during the window")
                wp.copy(a, start[name])
            timed.step_count = 0
            wp.synchronize_device(timed.device)
            t0 = clock()
            timed.step(steps)
            wp.synchronize_device(timed.device)
            if k > 0:
                samples.append(clock() - t0)
        wall = float(np.min(samples))
    return ImpactResult(float(restitution), float(t_end - t_start), peak_f, peak_d, steps, wall)


# ---------------------------------------------------------------------------------------------- error metrics


def relative_error(value, reference) -> float:
    """|value - reference| / |reference| [-] (NaN if either is not finite or the reference is 0)."""
    value, reference = float(value), float(reference)
    if not (math.isfinite(value) and math.isfinite(reference)) or reference == 0.0:
        return float("nan")
    return abs(value - reference) / abs(reference)


def absolute_error(value, reference) -> float:
    """|value - reference| (NaN if either is not finite)."""
    value, reference = float(value), float(reference)
    if not (math.isfinite(value) and math.isfinite(reference)):
        return float("nan")
    return abs(value - reference)


def curve_l2(t_a, y_a, t_b, y_b, samples=256) -> float:
    """RMS difference of two time series on common times (same units as y).

    Both series are linearly interpolated onto ``samples`` uniform times spanning the overlap of
    their time ranges; the result is sqrt(mean((y_a - y_b)^2)), the L2 norm normalised by the
    interval length.

    Args:
        t_a: Times of series a [s], increasing.
        y_a: Values of series a.
        t_b: Times of series b [s], increasing.
        y_b: Values of series b.
        samples: Number of common times.
    """
    t_a, y_a = np.asarray(t_a, dtype=np.float64), np.asarray(y_a, dtype=np.float64)
    t_b, y_b = np.asarray(t_b, dtype=np.float64), np.asarray(y_b, dtype=np.float64)
    if len(t_a) < 2 or len(t_b) < 2:
        return float("nan")
    lo, hi = max(t_a[0], t_b[0]), min(t_a[-1], t_b[-1])
    if not hi > lo:
        return float("nan")
    t = np.linspace(lo, hi, int(samples))
    diff = np.interp(t, t_a, y_a) - np.interp(t, t_b, y_b)
    return float(np.sqrt(np.mean(diff * diff)))


def pareto_front(cost, error) -> np.ndarray:
    """Mask of the points no other point beats: lower-or-equal cost and error, one strictly lower.

    Args:
        cost: Cost of each point (run time [s]), shape [P].
        error: Error of each point, shape [P]; NaN points are never on the front.

    Returns:
        Boolean mask, shape [P].
    """
    c = np.asarray(cost, dtype=np.float64)
    e = np.asarray(error, dtype=np.float64)
    ok = np.isfinite(c) & np.isfinite(e)
    mask = np.zeros(len(c), dtype=bool)
    for i in np.flatnonzero(ok):
        dominated = ok & (c <= c[i]) & (e <= e[i]) & ((c < c[i]) | (e < e[i]))
        mask[i] = not dominated.any()
    return mask


# ---------------------------------------------------------------------------------------------- tables, plots

AXIS_MARKERS = {"reference": ("*", "black"), "noise": ("X", "gray"), "dt": ("o", "tab:blue"),
                "precision": ("s", "tab:orange"),
                "stiffness": ("^", "tab:green"), "coarse_graining": ("D", "tab:red"), "skin": ("v", "tab:purple"),
                "combined": ("P", "tab:brown")}


def _fmt(x, spec=".3g"):
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    if not math.isfinite(float(x)):
        return "-"
    if spec == "d":
        return str(int(x))
    return format(float(x), spec)


def markdown_table(rows, columns) -> str:
    """A markdown table.

    Args:
        rows: List of dicts.
        columns: List of (key, header, format spec or callable).
    """
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    lines = [head, sep]
    for r in rows:
        cells = []
        for key, _, spec in columns:
            val = r.get(key)
            cells.append((spec(val) if callable(spec) else _fmt(val, spec)).replace("|", "\\|"))  # a cell, not a column
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_pareto(rows, panels, path, *, cost_key="run_time", title="", floor=None,
                cost_label="run time [s]"):
    """Error against run time (log-log), one marker per axis, Pareto front highlighted.

    Args:
        rows: List of dicts with "name", "axis", ``cost_key`` and each panel's error key.
        panels: List of (error key, axis label); panels without any finite error are left out.
        path: Output PNG path.
        cost_key: Key of the cost (run time [s]).
        title: Figure title.
        floor: Errors below this (e.g. exactly 0: bit-identical to the reference) are drawn at it,
            with an open marker; default a tenth of the panel's smallest positive error. The
            reference's zero error against itself is not drawn.
        cost_label: Label of the cost axis.

    The reference's run time is drawn as a dotted vertical line where its own error is not
    defined (errors against itself), and a "noise" row's error as a dashed horizontal line: the
    chaotic noise floor below which differences are not resolved. Returns ``path`` (None if no
    panel had data).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    def errors(key):
        err = np.array([float(r.get(key, np.nan)) if r.get(key) is not None else np.nan for r in rows])
        for i, r in enumerate(rows):
            if r["axis"] == "reference" and err[i] == 0.0:
                err[i] = np.nan  # the reference against itself
        return err

    cost = np.array([float(r.get(cost_key, np.nan)) for r in rows])
    panels = [p for p in panels if np.any(np.isfinite(errors(p[0])) & np.isfinite(cost))]
    if not panels:
        return None
    ncol = min(3, len(panels))
    nrow = int(math.ceil(len(panels) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.8 * nrow), squeeze=False)
    for k, (key, label) in enumerate(panels):
        ax = axes[k // ncol][k % ncol]
        err = errors(key)
        for i, r in enumerate(rows):
            if r["axis"] == "reference" and np.isnan(err[i]) and np.isfinite(cost[i]):
                ax.axvline(cost[i], color="black", ls=":", lw=1.0, label="reference run time")
            if r["axis"] == "noise" and np.isfinite(err[i]) and err[i] > 0:
                ax.axhline(err[i], color="gray", ls="--", lw=1.0, label="noise floor (ref jitter)")
        positive = err[np.isfinite(err) & (err > 0)]
        low = floor if floor is not None else (0.1 * float(positive.min()) if len(positive) else 1e-12)
        shown = np.where(np.isfinite(err), np.maximum(err, low), np.nan)
        choice = np.array([r["axis"] != "noise" for r in rows])  # the noise floor is no setting to pick
        front = pareto_front(np.where(choice, cost, np.nan), err)
        seen = set()
        crowd = {}  # labels already at about this place (a tenth of a decade on both axes): stacked below
        for i, r in enumerate(rows):
            if not (np.isfinite(shown[i]) and np.isfinite(cost[i])):
                continue
            marker, color = AXIS_MARKERS.get(r["axis"], ("x", "gray"))
            lab = r["axis"] if r["axis"] not in seen else None
            seen.add(r["axis"])
            face = color if err[i] >= low else "none"
            ax.scatter(cost[i], shown[i], marker=marker, s=70 if marker == "*" else 40, facecolors=face,
                       edgecolors=color, label=lab, zorder=3)
            text = r["name"] + (" (= ref)" if err[i] < low else "")
            place = (round(math.log10(cost[i]), 1), round(math.log10(shown[i]), 1)) if cost[i] > 0 else None
            stacked = crowd.get(place, 0)
            crowd[place] = stacked + 1
            ax.annotate(text, (cost[i], shown[i]), fontsize=6, xytext=(3, 3 - 7 * stacked), textcoords="offset points")
        idx = np.flatnonzero(front)
        if len(idx):
            idx = idx[np.argsort(cost[idx])]
            ax.step(cost[idx], shown[idx], where="post", color="crimson", lw=1.5, alpha=0.7, zorder=2,
                    label="Pareto front")
            ax.scatter(cost[idx], shown[idx], s=160, facecolors="none", edgecolors="crimson", lw=1.2, zorder=2)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # the minor labels ran together
        ax.set_xlabel(cost_label)
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        if k == 0:
            ax.legend(fontsize=6, loc="best")
    for k in range(len(panels), nrow * ncol):
        axes[k // ncol][k % ncol].axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------- level runners

TWO_BODY_KINDS = ("pair", "wall")


def run_two_body_level(variants, material: Material, *, radius=3e-3, speed=1.0, device="cpu", timing_repeats=7,
                       log=None) -> list[dict]:
    """Measure every variant on a head-on sphere-sphere and a sphere-wall impact.

    Errors are relative: ``err_theory_<q>`` against the exact impact of the *unscaled* material
    (so a softened modulus shows the contact duration and peak force it really changes), and
    ``err_ref_<q>`` against the reference variant (the first), each the larger of the pair and
    wall impacts; ``err_theory_max`` is the largest of the three quantities. Wall times are for
    the same physical window (the unscaled material's exact impact: the gap's flight plus twice the
    contact duration), so they compare like a bulk run would.

    Args:
        variants: From :func:`build_variants` (``level="two-body"``), the reference first.
        material: Particle material (the study's: E 3e8 Pa, nu 0.3, e 0.2, rho 2750 kg/m^3).
        radius: Sphere radius [m]; also the smallest radius the Rayleigh time uses.
        speed: Normal approach speed [m/s].
        device: Warp device.
        timing_repeats: Timed repeats per impact (the fastest counts).
        log: Optional ``log(str)``.

    Returns:
        One dict per variant (JSON-ready).
    """
    require(len(variants) > 0 and variants[0].axis == "reference", "variants", [v.name for v in variants][:3],
            "a list whose first entry is the reference variant (speed-ups and errors are against it)")
    theory = {k: impact_theory(material, radius, speed, k) for k in TWO_BODY_KINDS}
    windows = {k: 0.01 * radius / speed + 2.0 * theory[k].contact_time for k in TWO_BODY_KINDS}
    rows = []
    for v in variants:
        mat = v.material(material)
        dt = v.time_step(material, radius)
        row = dict(name=v.name, axis=v.axis, settings=v.describe(), dt=dt, dt_fraction=v.dt_fraction,
                   precision=v.precision, young_scale=v.young_scale, skin_factor=v.skin_factor)
        wall = 0.0
        for k in TWO_BODY_KINDS:
            r = simulate_impact(mat, radius, speed, kind=k, dt=dt, precision=v.precision, device=device,
                                skin_factor=v.skin_factor, time_window=windows[k], timing_repeats=timing_repeats)
            wall += r.run_time
            row[f"{k}_restitution"] = r.restitution
            row[f"{k}_contact_time"] = r.contact_time
            row[f"{k}_peak_force"] = r.peak_force
            row[f"{k}_steps_per_contact"] = r.contact_time / dt
            row[f"{k}_steps"] = r.steps
            row[f"{k}_run_time"] = r.run_time
        row["run_time"] = wall
        row["steps_per_contact"] = min(row[f"{k}_steps_per_contact"] for k in TWO_BODY_KINDS)
        rows.append(row)
        if log is not None:
            log(f"  {v.name:<14} dt {dt:.3e} s  e {row['pair_restitution']:.4f}/{row['wall_restitution']:.4f}  "
                f"t_c {row['pair_contact_time']:.4e}/{row['wall_contact_time']:.4e} s  "
                f"F {row['pair_peak_force']:.4f}/{row['wall_peak_force']:.4f} N  run {wall:.3f} s")
    ref = rows[0]
    for row in rows:
        row["speedup"] = ref["run_time"] / row["run_time"] if row["run_time"] > 0 else float("nan")
        for q in IMPACT_QUANTITIES:
            row[f"err_theory_{q}"] = max(relative_error(row[f"{k}_{q}"], getattr(theory[k], q))
                                         for k in TWO_BODY_KINDS)
            row[f"err_ref_{q}"] = max(relative_error(row[f"{k}_{q}"], ref[f"{k}_{q}"]) for k in TWO_BODY_KINDS)
        row["err_theory_max"] = max(row[f"err_theory_{q}"] for q in IMPACT_QUANTITIES)
        row["err_ref_max"] = max(row[f"err_ref_{q}"] for q in IMPACT_QUANTITIES)
    for k in TWO_BODY_KINDS:
        ref[f"theory_{k}"] = dataclasses.asdict(theory[k])
    return rows


TWO_BODY_COLUMNS = [
    ("name", "variant", str), ("dt", "dt [s]", ".3g"), ("steps_per_contact", "steps/contact", ".0f"),
    ("run_time", "run time [s]", ".3g"), ("speedup", "speed-up", ".2f"),
    ("err_theory_restitution", "e err vs Hertz", ".2e"), ("err_theory_contact_time", "t_c err vs Hertz", ".2e"),
    ("err_theory_peak_force", "F_max err vs Hertz", ".2e"),
    ("err_ref_restitution", "e err vs ref", ".2e"), ("err_ref_contact_time", "t_c err vs ref", ".2e"),
    ("err_ref_peak_force", "F_max err vs ref", ".2e"),
]

TWO_BODY_PANELS = [
    ("err_theory_max", "max rel. error vs Hertz [-]"), ("err_theory_restitution", "restitution rel. error [-]"),
    ("err_theory_contact_time", "contact-time rel. error [-]"), ("err_theory_peak_force", "peak-force rel. error [-]"),
    ("err_ref_max", "max rel. error vs reference [-]"),
]


# ---------------------------------------------------------------------------------------------- drawdown level


def _drawdown_regions(config, upper_height):
    from .scenes.drawdown import _regions

    return _regions(config, upper_height)


def settle_drawdown(config, law, *, device="cpu", precision="float64", sim_options=None, log=None):
    """Fill and settle the drawdown box once (cached by the scene), to start every variant from.

    Args:
        config: :class:`warp_dem.scenes.DrawdownConfig` (its ``dt`` is the settling step).
        law: Contact law at the study's particle scale.
        device: Warp device.
        precision: Settling precision.
        sim_options: Extra :class:`~warp_dem.Simulator` keyword arguments.
        log: Optional ``log(str)``.

    Returns:
        dict with ``positions`` [m] shape [N, 3], ``radii`` [m] shape [N], ``upper_height`` [m],
        ``settle_info``, ``from_cache``.
    """
    from .scenes import build_drawdown

    cfg = dataclasses.replace(config, relax_time=0.0)
    dd = build_drawdown(cfg, law, device=device, precision=precision, sim_options=sim_options, log=log)
    return dict(positions=dd.sim.positions(), radii=dd.model.radius_host.copy(), upper_height=dd.upper_height,
                settle_info=dict(dd.settle_info), from_cache=dd.from_cache)


def variant_drawdown_config(config, variant: Variant):
    """The drawdown config of ``variant``: scaled modulus (particles and walls), coarse graining (the variant's
    factor times the config's own), time step."""
    material = config.particle_material()
    radius_min = 0.5 * config.diameter_min * config.coarse_graining
    young = config.young_modulus * variant.young_scale
    wall_young = None if config.wall_young_modulus is None else config.wall_young_modulus * variant.young_scale
    return dataclasses.replace(config, young_modulus=young, wall_young_modulus=wall_young,
                               coarse_graining=config.coarse_graining * variant.coarse_graining,
                               dt=variant.time_step(material, radius_min))


def build_variant_drawdown(config, law, packing, variant: Variant, *, device="cpu", sim_options=None):
    """A :class:`warp_dem.scenes.Drawdown` of ``variant`` starting from a settled ``packing``.

    The walls and regions are the scene's own (``add_drawdown_walls``); the packing comes from
    :func:`settle_drawdown` for the variant's coarse-graining factor, so every variant of one
    factor starts from the same positions. The caller relaxes it (gate closed) before opening.
    """
    from .builder import ModelBuilder
    from .scenes import Drawdown
    from .scenes.drawdown import add_drawdown_walls
    from .simulator import Simulator

    cfg = variant_drawdown_config(config, variant)
    b = ModelBuilder()
    positions = np.asarray(packing["positions"], dtype=np.float64)
    if variant.jitter:
        rng = np.random.default_rng(12345)
        r_min = 0.5 * config.diameter_range[0]  # the coarse-grained smallest radius, as the label's R_min
        positions = positions + rng.uniform(-1.0, 1.0, positions.shape) * variant.jitter * r_min
    b.add_particles(positions, packing["radii"], cfg.particle_material())
    walls = add_drawdown_walls(b, cfg, packing["upper_height"])
    model = b.finalize(device=device, precision=variant.precision)
    # The particle force mode, as when the stored speed-accuracy rows were timed (the scenes run "auto"
    # since; every mode gives the same bits, so only the run times would change). The stored rows predate
    # the scenes' rectangle walls (session 7): rerun now, a variant differs from them at the rounding of
    # the walls, within the noise floor that the study measures.
    opts = dict(check_interval=100, force_mode="particle")
    opts.update(sim_options or {})
    opts["skin"] = variant.skin_factor * float(np.mean(packing["radii"]))
    if variant.fast_math:
        opts["fast_math"] = True
    run_law = cfg.scaled_law(law)
    with quiet_time_step_warnings():
        sim = Simulator(model, run_law, cfg.time_step, (0.0, 0.0, -9.81), **opts)
    upper, lower = _drawdown_regions(cfg, packing["upper_height"])
    return Drawdown(config=cfg, law=run_law, model=sim.model, sim=sim, walls=walls, gate=walls["gate"], upper=upper,
                    lower=lower, upper_height=packing["upper_height"], packing_path=None, from_cache=True)


def run_drawdown_variant(dd, *, end_time, sample_period=0.01, relax_time=None) -> dict:
    """Relax, open the gate, run for ``end_time`` and measure what users report.

    The run always lasts ``end_time`` after gate opening (the at-rest stop is disabled) so every
    variant simulates the same physical time. The run time (:func:`run_clock`) counts the stepping
    only (the relax phase, which also compiles the kernels, and the host-side metric sampling are
    excluded); ``wall_time`` is the elapsed wall-clock time of the same span.

    Args:
        dd: From :func:`build_variant_drawdown`.
        end_time: Simulated time after gate opening [s].
        sample_period: Time between metric samples [s].
        relax_time: Relaxation with the gate closed [s] (default the config's).

    Returns:
        dict: ``mass_loss`` [-], ``shear_angle_deg``, ``shear_angle_fit_deg``, ``angle_of_repose_deg``,
        ``flow_time_s`` (NaN if still flowing), ``run_time`` [s], ``wall_time`` [s], ``steps``,
        ``particles``, the series ``times`` [s], ``mass_loss_series`` [-], ``di_series`` [-], and
        ``final_state`` (host arrays ``positions`` [m] and ``velocities`` [m/s], shape [N, 3], and
        ``radii`` [m], shape [N], for re-analysis).
    """
    import warp as wp

    from .io.results import profile_bins
    from .metrics import (
        bin_centres,
        deformation_index,
        flow_time,
        region_mass,
        slot_strip,
        strip_height,
        surface_profile,
    )
    from .scenes.batch import final_angles

    cfg, sim = dd.config, dd.sim
    relax = cfg.relax_time if relax_time is None else float(relax_time)
    if relax > 0:
        sim.step(math.ceil(relax / sim.dt))
    wp.synchronize_device(sim.device)
    hw = cfg.upper_width / 2
    mean_d = 2.0 * float(np.mean(dd.model.radius_host))
    bins = profile_bins(cfg.upper_width, mean_d)  # the summaries' bins (scenes.batch.final_angles)
    px = bin_centres(-hw, hw, bins)
    slot = (-cfg.slot_width / 2, cfg.slot_width / 2)
    strip = slot_strip(px, slot)
    m0 = region_mass(sim, dd.upper)
    # H0 as the drawdown summaries take it (io.results.derive_series): the strip over the slot at gate opening.
    h0 = float(strip_height(surface_profile(sim, -hw, hw, bins, dd.surface), strip))
    require(h0 > 0, "dd", f"an upper-box surface at {h0} m over the slot at gate opening", "grains over the slot")
    times, masses, dis = [], [], []
    clock = run_clock(sim.device)
    spent = [0.0, 0.0]

    def sample(d):
        t0, c0 = time.perf_counter(), clock()
        times.append(d.time)
        masses.append(region_mass(d.sim, d.upper))
        h = surface_profile(d.sim, -hw, hw, bins, d.surface)
        dis.append(deformation_index(h, h0, strip))
        spent[0] += time.perf_counter() - t0
        spent[1] += clock() - c0

    run_cfg = dataclasses.replace(cfg, stop_min_time=float(end_time) + 1.0)
    dd.config = run_cfg
    try:
        interval = max(1, round(sample_period / sim.dt))
        t0, c0 = time.perf_counter(), clock()
        info = dd.run(end_time=float(end_time), interval=interval, on_interval=sample)
        wp.synchronize_device(sim.device)
        wall = time.perf_counter() - t0 - spent[0]
        cost = clock() - c0 - spent[1]
    finally:
        dd.config = cfg
    # SA and AoR as the drawdown summaries measure them (the heap's floor and the cut under the upper floor).
    radii = dd.model.radius_host
    positions, velocities = sim.positions(), sim.velocities()
    angles = final_angles(cfg, dd.upper, dd.lower, positions, radii, velocities, device=sim.device)
    sa, aor = angles["shear"], angles["repose"]
    t = np.asarray(times)
    m = np.asarray(masses)
    return dict(mass_loss=float(1.0 - m[-1] / m0), shear_angle_deg=float(sa["chord_deg"]),
                shear_angle_fit_deg=float(sa["fit_deg"]), angle_of_repose_deg=float(aor["aor_deg"]),
                flow_time_s=float(flow_time(t, m, m0)), run_time=float(cost), wall_time=float(wall),
                steps=int(info.steps),
                particles=int(dd.model.particle_count), fill_height=h0, dt=float(sim.dt),
                times=t.tolist(), mass_loss_series=(1.0 - m / m0).tolist(), di_series=list(map(float, dis)),
                final_state=dict(positions=positions, velocities=velocities, radii=radii.copy()))


def time_to_fraction(times, values, fraction=0.9) -> float:
    """First time [s] at which a rising series reaches ``fraction`` of its final value (interpolated).

    A flow-time substitute that exists even when the record ends before the flow stops: t90 of
    the mass-loss curve is when 90% of the mass that will have left by the end has left.

    Args:
        times: Sample times [s], increasing.
        values: The series (e.g. mass loss [-]).
        fraction: Fraction of the final value, in (0, 1].

    Returns:
        The time [s], NaN if the final value is not positive.
    """
    require(is_finite(fraction) and 0 < fraction <= 1, "fraction", fraction, "in (0, 1]")
    t = np.asarray(times, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    if len(y) == 0 or not y[-1] > 0:
        return float("nan")
    target = fraction * y[-1]
    k = int(np.argmax(y >= target))
    if k == 0:
        return float(t[0])
    return float(_crossing(t[k - 1], y[k - 1] - target, t[k], y[k] - target))


DRAWDOWN_SCALARS = (("mass_loss", "abs"), ("shear_angle_deg", "abs"), ("angle_of_repose_deg", "abs"),
                    ("flow_time_s", "rel"), ("t90_s", "rel"))


def drawdown_errors(row: dict, ref: dict) -> dict:
    """Errors of one drawdown variant against the reference run.

    Returns:
        dict: ``err_mass_loss`` (absolute, fraction of the initial mass), ``err_shear_angle_deg`` and
        ``err_angle_of_repose_deg`` (absolute [deg]), ``err_flow_time_s`` and ``err_t90_s``
        (relative [-]; t90: :func:`time_to_fraction` of the mass-loss curve, also stored as ``t90_s``),
        ``err_mass_loss_curve`` and ``err_di_curve`` (RMS differences of the series on common times
        [-]), ``speedup`` (reference run time / variant run time).
    """
    out = {}
    for r in (row, ref):
        if "t90_s" not in r:
            r["t90_s"] = time_to_fraction(r["times"], r["mass_loss_series"])
    out["t90_s"] = row["t90_s"]
    for key, kind in DRAWDOWN_SCALARS:
        f = absolute_error if kind == "abs" else relative_error
        out[f"err_{key}"] = f(row[key], ref[key])
    out["err_mass_loss_curve"] = curve_l2(row["times"], row["mass_loss_series"], ref["times"], ref["mass_loss_series"])
    out["err_di_curve"] = curve_l2(row["times"], row["di_series"], ref["times"], ref["di_series"])
    out["speedup"] = ref["run_time"] / row["run_time"] if row["run_time"] > 0 else float("nan")
    return out


DRAWDOWN_COLUMNS = [
    ("name", "variant", str), ("dt", "dt [s]", ".3g"), ("particles", "N", ".0f"), ("run_time", "run time [s]", ".3g"),
    ("speedup", "speed-up", ".2f"), ("mass_loss", "mass loss", ".3f"), ("shear_angle_deg", "SA [deg]", ".1f"),
    ("angle_of_repose_deg", "AoR [deg]", ".1f"), ("flow_time_s", "flow [s]", ".3f"), ("t90_s", "t90 [s]", ".3f"),
    ("err_mass_loss", "d mass loss", ".3f"), ("err_shear_angle_deg", "d SA [deg]", ".1f"),
    ("err_angle_of_repose_deg", "d AoR [deg]", ".1f"), ("err_flow_time_s", "flow rel err", ".2f"),
    ("err_t90_s", "t90 rel err", ".2f"),
    ("err_mass_loss_curve", "L2 mass-loss curve", ".3g"), ("err_di_curve", "L2 DI curve", ".3g"),
]

DRAWDOWN_PANELS = [
    ("err_mass_loss_curve", "L2 error, mass-loss curve [-]"), ("err_di_curve", "L2 error, DI curve [-]"),
    ("err_mass_loss", "|d final mass loss| [-]"), ("err_shear_angle_deg", "|d SA| [deg]"),
    ("err_angle_of_repose_deg", "|d AoR| [deg]"), ("err_flow_time_s", "flow time rel. error [-]"),
    ("err_t90_s", "t90 (90% of final mass loss) rel. error [-]"),
]
