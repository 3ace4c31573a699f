"""The drawdown (DD) test: an upper box with a gated central slot above a lower box.

Coordinates: x along the width (the gate slides in +x), y front-to-back (depth), z vertical.
The upper-box floor is the plane z = 0 with the slot centred at x = 0; the lower-box floor is at
z = -lower_drop. See REFERENCE.md section 3 for the inferred dimensions.

The scene is built from one rectangle wall per planar face (``ModelBuilder.add_rect_wall``: the mesh
wall of its two triangles in closed form; a particle makes at most one contact per wall):

* upper box: ``upper_floor_left``, ``upper_floor_right`` (either side of the slot), ``upper_left``,
  ``upper_right`` (x faces), ``upper_front``, ``upper_back`` (y faces);
* ``gate``: a plate ``gate_gap`` below the floor, covering the slot and ``gate_overlap`` beyond
  each slot edge; it slides out in +x at ``gate_speed`` and stops once it has cleared the slot;
* lower box: ``lower_floor``, ``lower_left``, ``lower_right``, ``lower_front``, ``lower_back``.

Typical use::

    dd = wd.scenes.build_drawdown(wd.scenes.DrawdownConfig(), law, device="cuda:0")
    info = dd.run(on_interval=callback)          # opens the gate, runs until at rest

Building fills the upper box by random sequential insertion in a taller column (no compaction),
settles under gravity until the kinetic energy is negligible, and stores the settled packing in
a cache keyed by everything that influences it; a later build with the same key loads it.
Every run (fresh or cached) then starts from the stored positions at rest and relaxes for
``relax_time`` with the gate closed, so fresh and cached runs are identical.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import pathlib
import time as _time
from dataclasses import dataclass, field

import numpy as np

from ..builder import ModelBuilder
from ..errors import SimulationUnstable, is_finite, is_real, is_whole, require, values_checked_already, warn_unless
from ..laws import SJKR, ContactLaw, EasoBridge
from ..materials import Material
from ..metrics import Region
from ..ordering import spatial_order
from ..simulator import Simulator
from .packing import (
    PSD_EXPONENT_LIMIT,
    default_cache_dir,
    load_packing,
    packing_key,
    random_sequential_insertion,
    sample_power_law_diameters,
    save_packing,
)

#: Simulated time between the run's metric samples [s] (one falls on the gate-opening step).
RECORD_PERIOD = 0.01

#: Scene presets (``warp-dem drawdown --preset``, the sweep runner): DrawdownConfig overrides.
#: quick: 27,000 / 2.5^3 = 1,728 particles in the same box, a few minutes on one CPU core. Its slot
#: stays at the 120 mm of REFERENCE.md section 3: coarse grained x2.5, that width reproduces the study's
#: behaviour (CPU sweep 80-140 mm), while full-size grains need 110 mm (GPU sweep; docs/validation_checks.md).
PRESETS = {"paper": {}, "quick": {"coarse_graining": 2.5, "end_time": 2.5, "slot_width": 0.12}}
#: The most particles a drawdown may hold: the kernels index particles and their contacts with 32-bit integers.
MAX_PARTICLES = 2**31 - 1


@dataclass(frozen=True)
class DrawdownConfig:
    """Geometry, particles, materials and procedure of the drawdown test (SI units).

    Geometry [m] (REFERENCE.md section 3):
        upper_width: Inner width of the upper box (x).
        upper_depth: Inner depth of the upper box (y).
        upper_height: Height of the upper-box walls; None: the insertion column height plus margin.
        fill_height: Nominal fill height H_0 (used to size the particle count when
            ``particle_count`` is None, and reported; the metrics use the measured settled height).
        slot_width: Width of the central slot (x), spanning the full depth. Default 110 mm: of the
            widths swept at 27,000 particles (100-120 mm, docs/validation_checks.md) the one closest,
            in sum, to what the study reports: cohesionless material loses ~75% of its mass (77.7%),
            ELB ST 1.8 N/m drains to ~45% (45.5%) and ST 2.0 N/m arches (8.6%). REFERENCE.md
            section 3 inferred 120 mm.
        gate_gap: Distance of the gate plate below the upper floor.
        gate_overlap: How far the gate extends under the floor beyond each slot edge.
        gate_speed: Gate opening speed along +x [m/s].
        lower_width, lower_depth: Inner size of the lower box.
        lower_drop: Depth of the lower floor below the upper floor.
    Particles:
        diameter_min, diameter_max: Size range before coarse graining [m].
        psd_exponent: Number density ~ d**psd_exponent.
        particle_count: Number of particles before coarse graining (None: enough to fill
            ``fill_height`` at ``fill_solid_fraction``).
        fill_solid_fraction: Assumed settled solid fraction, used only when particle_count is None.
        coarse_graining: Factor c >= 1: diameters x c, particle count / c^3, time step x c, and
            cohesion scaled per ``cohesion_scaling``.
        cohesion_scaling: How cohesion strength follows coarse graining. ``"stress"`` (default):
            the bulk cohesive stress F_coh/d^2 is unchanged (ELB ST x c, SJKR CED x 1), which keeps
            the macroscopic strength against the fixed box (slope, arching) unchanged.
            ``"bond"``: the granular Bond number F_coh/(m g) is unchanged (ELB ST x c^2, SJKR CED x c).
        seed: Seed of the size draw and the insertion.
    Materials:
        density [kg/m^3], young_modulus [Pa], poisson_ratio, restitution, friction (particle-particle),
        wall_friction, rolling_friction (particle-particle and particle-wall), wall_young_modulus [Pa]
        (default: the particle modulus), wall_cohesion (cohesion acts on walls),
        liquid_fraction (ELB liquid per solid volume), contact_angle_deg (ELB, degrees).
    Procedure:
        dt: Time step [s]; None: 1e-5 x coarse_graining.
        skin_factor: Verlet skin of the neighbour lists as a multiple of the mean particle radius
            (> 0); None: the Simulator's default, 0.2. A performance setting only: the results do not
            depend on it (a listed pair that is apart and unbridged adds nothing, tested bitwise); a wider
            skin lists more such pairs and rebuilds less often. Default 0.6: on an H200 the paper-scale
            case ran in 12.7 s against 14.0 s at 0.2 (2,785 rebuilds against 8,211; 13.97 s at 1.0), and
            a 64-world batch's flow 11% faster (benchmarks/RESULTS.md, session 6).
        insertion_solid_fraction: Solid fraction of the loose insertion column.
        settle_law: ``"run"``: settle with the run's law; ``"hertz"``: settle without cohesion (the
            same packing then serves every cohesion strength of a sweep; the relaxation with the run
            law before the gate opens lets bridges form).
        settle_ke_ratio: Settling stops when KE < ratio x peak KE of the settling phase (in [0, 1); 0: only
            at ``settle_max_time``)...
        settle_min_time, settle_max_time: ...after at least / at most this long [s] (a minimum
            above the maximum settles for the maximum).
        relax_time: Relaxation with the gate closed after loading the packing [s]. :meth:`Drawdown.run` opens
            the gate then; ``warp-dem drawdown``, the sweep and :class:`~warp_dem.scenes.DrawdownBatch` relax on
            to the step after the next 0.01 s metrics sample, so that a sample falls on the gate-opening step:
            with the default 0.03 s, a whole number of sample periods, the gate opens at 0.04 s (summaries
            record it as ``gate_open_time_s``).
        end_time: Longest run after the gate opens [s].
        stop_ke_ratio: The run stops when KE stays below ratio x its peak after gate opening (in [0, 1); 0: only
            at ``end_time``)...
        stop_hold_time: ...for this long [s]...
        stop_min_time: ...and at least this long after gate opening [s] (above ``end_time``: the run ends at
            ``end_time``, reported so).
        cache_dir: Packing cache directory (None: :func:`default_cache_dir`); ``use_cache=False``
            always settles and does not write.
    """

    upper_width: float = 0.45
    upper_depth: float = 0.10
    upper_height: float | None = None
    fill_height: float = 0.25
    slot_width: float = 0.11
    gate_gap: float = 0.001
    gate_overlap: float = 0.02
    gate_speed: float = 1.6
    lower_width: float = 0.60
    lower_depth: float = 0.18
    lower_drop: float = 0.30
    diameter_min: float = 0.006
    diameter_max: float = 0.0135
    psd_exponent: float = -6.0
    particle_count: int | None = 27000
    fill_solid_fraction: float = 0.53
    coarse_graining: float = 1.0
    cohesion_scaling: str = "stress"
    seed: int = 0
    density: float = 2750.0
    young_modulus: float = 3e8
    poisson_ratio: float = 0.3
    restitution: float = 0.2
    friction: float = 0.5
    wall_friction: float = 0.35
    rolling_friction: float = 0.2
    wall_young_modulus: float | None = None
    wall_cohesion: bool = True
    liquid_fraction: float = 0.05
    contact_angle_deg: float = 40.0
    dt: float | None = None
    skin_factor: float | None = 0.6
    insertion_solid_fraction: float = 0.25
    settle_law: str = "run"
    settle_ke_ratio: float = 1e-4
    settle_min_time: float = 0.15
    settle_max_time: float = 1.5
    relax_time: float = 0.03
    end_time: float = 3.0
    stop_ke_ratio: float = 1e-3
    stop_hold_time: float = 0.1
    stop_min_time: float = 0.5
    cache_dir: str | None = None
    use_cache: bool = True

    def __post_init__(self):
        for name in ("upper_width", "upper_depth", "fill_height", "slot_width", "gate_gap", "gate_speed",
                     "lower_width", "lower_depth", "lower_drop", "diameter_min", "diameter_max", "density",
                     "young_modulus", "coarse_graining", "insertion_solid_fraction", "fill_solid_fraction",
                     "settle_max_time", "end_time", "stop_hold_time"):
            v = getattr(self, name)
            require(is_finite(v) and v > 0, name, v, "a finite value > 0")
        for name in ("gate_overlap", "friction", "wall_friction", "rolling_friction", "relax_time",
                     "settle_min_time", "stop_min_time"):
            v = getattr(self, name)
            require(is_finite(v) and v >= 0, name, v, "a finite value >= 0")
        for name in ("settle_ke_ratio", "stop_ke_ratio"):  # >= 1 holds at once: "at rest" mid-flow
            v = getattr(self, name)
            require(is_finite(v) and 0 <= v < 1, name, v,
                    "[0, 1): a fraction of the phase's peak kinetic energy (0: never stop early)")
        for name in ("psd_exponent", "liquid_fraction", "contact_angle_deg", "poisson_ratio", "restitution"):
            require(is_finite(getattr(self, name)), name, getattr(self, name), "a finite number")
        for name in ("wall_cohesion", "use_cache"):  # the string 'no' would count as true
            require(isinstance(getattr(self, name), (bool, np.bool_)), name, getattr(self, name), "True or False")
            object.__setattr__(self, name, bool(getattr(self, name)))
        for f in dataclasses.fields(self):  # 2 and 2.0 are one configuration (and one packing-cache key)
            v = getattr(self, f.name)  # f.type is the annotation's text (from __future__ import annotations)
            if f.type in ("float", "float | None") and is_real(v):
                object.__setattr__(self, f.name, float(v))
        for name in ("upper_height", "wall_young_modulus", "dt"):
            v = getattr(self, name)
            rigid = name == "wall_young_modulus"  # inf: rigid walls
            require(v is None or (is_real(v) and v > 0 and (math.isfinite(v) or rigid)), name, v,
                    "None or a finite value > 0" + (" (or inf: rigid walls)" if rigid else ""))
        for name in ("insertion_solid_fraction", "fill_solid_fraction"):
            v = getattr(self, name)
            require(v < 0.74, name, v, "(0, 0.74): below the densest sphere packing")
        require(abs(self.psd_exponent) <= PSD_EXPONENT_LIMIT, "psd_exponent", self.psd_exponent,
                f"[-{PSD_EXPONENT_LIMIT:g}, {PSD_EXPONENT_LIMIT:g}] (d**(exponent + 1) of the size draw leaves "
                "float64's range beyond)")
        require(self.end_time >= RECORD_PERIOD, "end_time", self.end_time,
                f">= {RECORD_PERIOD} s, the metrics' sample period (a record needs a sample after gate opening)")
        require(self.diameter_max >= self.diameter_min, "diameter_max", self.diameter_max,
                f">= diameter_min={self.diameter_min}")
        require(self.coarse_graining >= 1.0, "coarse_graining", self.coarse_graining, ">= 1")
        require(self.slot_width < self.upper_width, "slot_width", self.slot_width, f"< upper_width={self.upper_width}")
        require(self.slot_width > self.diameter_max * self.coarse_graining, "slot_width", self.slot_width,
                "> the largest (coarse-grained) diameter")
        require(self.upper_depth > 2 * self.diameter_max * self.coarse_graining, "upper_depth", self.upper_depth,
                "> 2 x the largest (coarse-grained) diameter")
        require(self.lower_width >= self.upper_width and self.lower_depth >= self.upper_depth, "lower box",
                (self.lower_width, self.lower_depth), "at least as wide and deep as the upper box")
        require(self.gate_gap < self.diameter_min * self.coarse_graining / 2, "gate_gap", self.gate_gap,
                "< the smallest radius (particles must not slip between gate and floor)")
        require(self.gate_overlap <= (self.upper_width - self.slot_width) / 2, "gate_overlap", self.gate_overlap,
                f"<= {(self.upper_width - self.slot_width) / 2:g} m, the floor plate beside the slot")
        require(self.lower_drop > self.gate_gap + self.diameter_max * self.coarse_graining, "lower_drop",
                self.lower_drop, f"> gate_gap + the largest diameter = "
                f"{self.gate_gap + self.diameter_max * self.coarse_graining:g} m (the lower floor below the gate)")
        count = self.particle_count
        require(count is None or (is_whole(count) and 1 <= count <= MAX_PARTICLES), "particle_count", count,
                f"an integer in [1, {MAX_PARTICLES:,}] (32-bit particle indices) or None")
        if count is not None:
            object.__setattr__(self, "particle_count", int(count))  # 2e3 from a --set grid is 2000
        require(is_whole(self.seed) and self.seed >= 0, "seed", self.seed, "an integer >= 0")
        object.__setattr__(self, "seed", int(self.seed))
        require(self.cohesion_scaling in ("stress", "bond"), "cohesion_scaling", self.cohesion_scaling,
                "'stress' or 'bond'")
        require(self.settle_law in ("run", "hertz"), "settle_law", self.settle_law, "'run' or 'hertz'")
        require(0.0 <= self.liquid_fraction <= 1.0, "liquid_fraction", self.liquid_fraction, "[0, 1]")
        require(0.0 <= self.contact_angle_deg <= 90.0, "contact_angle_deg", self.contact_angle_deg, "[0, 90] deg")
        warn_unless(not 0.0 < self.contact_angle_deg <= math.pi / 2, "contact_angle_deg", self.contact_angle_deg,
                    "0 or above pi/2 deg", f"contact_angle_deg is in degrees ({self.contact_angle_deg:g} rad would be "
                    f"{math.degrees(self.contact_angle_deg):.1f} deg)")
        require(-1.0 < self.poisson_ratio < 0.5, "poisson_ratio", self.poisson_ratio, "(-1, 0.5)")
        require(0.0 <= self.restitution <= 1.0, "restitution", self.restitution, "[0, 1]")
        require(self.skin_factor is None or (is_finite(self.skin_factor) and self.skin_factor > 0), "skin_factor",
                self.skin_factor, "None or a finite value > 0")

    # ------------------------------------------------------------------ derived quantities
    @property
    def diameter_range(self) -> tuple[float, float]:
        """(d_min, d_max) after coarse graining [m]."""
        return self.diameter_min * self.coarse_graining, self.diameter_max * self.coarse_graining

    @property
    def time_step(self) -> float:
        """The time step used [s]."""
        return self.dt if self.dt is not None else 1e-5 * self.coarse_graining

    def mean_particle_volume(self) -> float:
        """Expected volume of one particle of the (coarse-grained) distribution [m^3]."""
        d0, d1 = self.diameter_range
        d = np.linspace(d0, d1, 4001)
        p = d**self.psd_exponent
        return float(np.trapezoid(p * math.pi / 6 * d**3, d) / np.trapezoid(p, d))

    @property
    def effective_particle_count(self) -> int:
        """Particles in the scene (after coarse graining)."""
        if self.particle_count is None:
            vol = self.fill_solid_fraction * self.upper_width * self.upper_depth * self.fill_height
            return max(1, round(vol / self.mean_particle_volume()))
        return max(1, round(self.particle_count / self.coarse_graining**3))

    @property
    def gate_travel(self) -> float:
        """Distance [m] the gate moves before it stops: its trailing edge clears the slot by d_max."""
        return self.slot_width + self.gate_overlap + self.diameter_range[1]

    def particle_material(self) -> Material:
        """Particle :class:`Material`."""
        return Material(density=self.density, young_modulus=self.young_modulus, poisson_ratio=self.poisson_ratio,
                        restitution=self.restitution, friction=self.friction,
                        rolling_friction=self.rolling_friction, liquid_fraction=self.liquid_fraction,
                        contact_angle=math.radians(self.contact_angle_deg))

    def wall_material(self) -> Material:
        """Wall :class:`Material` (friction and rolling friction of particle-wall contacts)."""
        e = self.wall_young_modulus if self.wall_young_modulus is not None else self.young_modulus
        with values_checked_already():  # the grains' values: particle_material warns about them
            return Material(density=self.density, young_modulus=e, poisson_ratio=self.poisson_ratio,
                            restitution=self.restitution, friction=self.wall_friction,
                            rolling_friction=self.rolling_friction, liquid_fraction=self.liquid_fraction,
                            contact_angle=math.radians(self.contact_angle_deg))

    def scaled_law(self, law: ContactLaw) -> ContactLaw:
        """``law`` with its cohesion strength scaled for coarse graining (see ``cohesion_scaling``)."""
        c = self.coarse_graining
        coh = law.cohesion
        if c == 1.0 or coh is None:
            return law
        with values_checked_already():  # the scaled strength is not the user's: theirs was checked
            return self._scaled(law, coh, c)

    def _scaled(self, law, coh, c):
        if isinstance(coh, EasoBridge):
            p = 1.0 if self.cohesion_scaling == "stress" else 2.0
            coh = dataclasses.replace(coh, surface_tension=coh.surface_tension * c**p)
        elif isinstance(coh, SJKR):
            p = 0.0 if self.cohesion_scaling == "stress" else 1.0
            coh = dataclasses.replace(coh, energy_density=coh.energy_density * c**p)
        return dataclasses.replace(law, cohesion=coh)

    def to_dict(self) -> dict:
        """All fields plus the derived ones (JSON-ready)."""
        out = dataclasses.asdict(self)
        out.update(effective_particle_count=self.effective_particle_count, time_step=self.time_step,
                   diameter_range=list(self.diameter_range), gate_travel=self.gate_travel)
        return out


def law_to_dict(law: ContactLaw) -> dict:
    """A JSON-ready description of a :class:`ContactLaw`."""
    coh = law.cohesion
    return {"rolling": law.rolling, "friction_includes_cohesion": law.friction_includes_cohesion,
            "cohesion": law.cohesion_kind, "cohesion_params": dataclasses.asdict(coh) if coh is not None else None}


def _rect(origin, u, v):
    """Two triangles spanning origin + a u + b v, a, b in [0, 1]."""
    o, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
    verts = np.array([o, o + u, o + u + v, o + v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def drawdown_faces(config: DrawdownConfig, upper_height: float) -> list[tuple[str, tuple, tuple, tuple]]:
    """The scene's walls as rectangles: (name, corner [m], edge u [m], edge v [m]), edges perpendicular."""
    hw, hd = config.upper_width / 2, config.upper_depth / 2
    hs = config.slot_width / 2
    lw, ld, zl = config.lower_width / 2, config.lower_depth / 2, -config.lower_drop
    h = upper_height
    gx0 = -hs - config.gate_overlap
    gy = hd + config.diameter_range[1]
    faces = [
        ("upper_floor_left", (-hw, -hd, 0.0), (hw - hs, 0, 0), (0, 2 * hd, 0)),
        ("upper_floor_right", (hs, -hd, 0.0), (hw - hs, 0, 0), (0, 2 * hd, 0)),
        ("upper_left", (-hw, -hd, 0.0), (0, 2 * hd, 0), (0, 0, h)),
        ("upper_right", (hw, -hd, 0.0), (0, 2 * hd, 0), (0, 0, h)),
        ("upper_front", (-hw, -hd, 0.0), (2 * hw, 0, 0), (0, 0, h)),
        ("upper_back", (-hw, hd, 0.0), (2 * hw, 0, 0), (0, 0, h)),
        ("gate", (gx0, -gy, -config.gate_gap), (2 * (hs + config.gate_overlap), 0, 0), (0, 2 * gy, 0)),
        ("lower_floor", (-lw, -ld, zl), (2 * lw, 0, 0), (0, 2 * ld, 0)),
        ("lower_left", (-lw, -ld, zl), (0, 2 * ld, 0), (0, 0, -zl)),
        ("lower_right", (lw, -ld, zl), (0, 2 * ld, 0), (0, 0, -zl)),
        ("lower_front", (-lw, -ld, zl), (2 * lw, 0, 0), (0, 0, -zl)),
        ("lower_back", (-lw, ld, zl), (2 * lw, 0, 0), (0, 0, -zl)),
    ]
    return faces


def drawdown_walls(config: DrawdownConfig, upper_height: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The planar faces of the scene as (name, vertices [m] shape [4, 3], triangles shape [2, 3])."""
    return [(name, *_rect(o, u, v)) for name, o, u, v in drawdown_faces(config, upper_height)]


def add_drawdown_walls(builder, config: DrawdownConfig, upper_height: float) -> dict:
    """Add the scene's walls to ``builder`` as rectangle walls (closed-form contacts; the same geometry as
    :func:`drawdown_walls`' meshes) of ``config``'s wall material: returns {name: wall index}."""
    wall_mat = config.wall_material()
    return {name: builder.add_rect_wall(o, u, v, wall_mat, cohesive=config.wall_cohesion, name=name)
            for name, o, u, v in drawdown_faces(config, upper_height)}


@dataclass
class RunInfo:
    """How a drawdown run ended.

    Attributes:
        reason: ``"at_rest"`` (kinetic-energy criterion), ``"end_time"`` or ``"interrupted"`` (``stop_requested``).
        time: Time since gate opening at the end [s].
        steps: Steps since gate opening.
        peak_kinetic_energy: Peak system kinetic energy after gate opening [J].
        wall_time: Wall-clock time of the run [s].
    """

    reason: str
    time: float
    steps: int
    peak_kinetic_energy: float
    wall_time: float


@dataclass
class Drawdown:
    """A built drawdown scene, settled, gate closed, ready to :meth:`run`.

    Attributes:
        config: The :class:`DrawdownConfig`.
        law: The contact law used by the run (cohesion already scaled for coarse graining).
        model, sim: The :class:`~warp_dem.Model` and :class:`~warp_dem.Simulator`.
        walls: Wall index by name (see the module docstring).
        gate: Index of the gate wall.
        upper, lower: Regions (``warp_dem.metrics.Region``) of the upper box (z >= 0) and the lower
            box (z < 0). ``surface`` (property): the part of ``upper`` whose grains define the surface
            profile (:func:`warp_dem.io.results.surface_region`).
        upper_height: Height of the upper-box walls [m].
        packing_path: Cache file of the settled packing (None if caching is off).
        from_cache: True when the packing was loaded instead of settled.
        settle_info: Settling statistics (time [s], steps, wall time [s], final/peak KE [J]).
        build_wall_time: Wall-clock time of :func:`build_drawdown` [s].
        gate_open_time: Simulator time at which the gate opened [s] (None before :meth:`open_gate`).
        peak_kinetic_energy: Peak system kinetic energy since gate opening [J].
        quiet_since: Time since gate opening [s] from which KE has stayed below the stop threshold, or None.
        stop_reason: How the last :meth:`run` ended (see :class:`RunInfo`).
    """

    config: DrawdownConfig
    law: ContactLaw
    model: object
    sim: Simulator
    walls: dict
    gate: int
    upper: Region
    lower: Region
    upper_height: float
    packing_path: pathlib.Path | None
    from_cache: bool
    settle_info: dict = field(default_factory=dict)
    build_wall_time: float = 0.0
    gate_open_time: float | None = None
    peak_kinetic_energy: float = 0.0
    quiet_since: float | None = None
    stop_reason: str = ""
    _gate_stop_step: int | None = None
    _checked_step: int | None = None  # the step of the last energy check of run()

    @property
    def surface(self):
        """Region of the grains that define the upper-box surface profile (front/back wall layers left out)."""
        from ..io.results import surface_region

        return surface_region(self.upper, self.config.diameter_range[1])

    @property
    def time(self) -> float:
        """Time since gate opening [s] (0 before it opens)."""
        if self.gate_open_time is None:
            return 0.0
        return self.sim.time - self.gate_open_time

    @property
    def gate_open(self) -> bool:
        """True once the gate has started to open."""
        return self.gate_open_time is not None

    def open_gate(self):
        """Start the gate moving along +x at ``gate_speed``; it stops once it has cleared the slot."""
        require(self.gate_open_time is None, "open_gate", "called twice", "once per run")
        self.sim.set_wall_velocity(self.gate, (self.config.gate_speed, 0.0, 0.0))
        self.gate_open_time = self.sim.time
        steps = math.ceil(self.config.gate_travel / (self.config.gate_speed * self.sim.dt))
        self._gate_stop_step = self.sim.step_count + steps
        self._checked_step = self.sim.step_count  # no check is owed before the first interval (None: an older run)

    @property
    def gate_moving(self) -> bool:
        """True from :meth:`open_gate` until the gate has cleared the slot (and :meth:`step` stopped it)."""
        return self._gate_stop_step is not None

    def step(self, steps, progress=None):
        """Advance ``steps`` steps, stopping the gate at the step it has cleared the slot."""
        self._gate_stop_step = step_with_gate(self.sim, self.gate, self._gate_stop_step, steps, progress)

    def run(self, end_time=None, *, interval=None, on_interval=None, progress=None, stop_requested=None) -> RunInfo:
        """Open the gate (if not yet open) and run until the system is at rest or ``end_time``.

        The run stops when the kinetic energy has stayed below ``stop_ke_ratio`` x its peak since
        gate opening for ``stop_hold_time``, no earlier than ``stop_min_time`` and not while the gate
        moves. Calling it again (or on a scene restored with :meth:`restore`) continues the run.

        Args:
            end_time: Longest time after gate opening [s] (default ``config.end_time``).
            interval: Steps between energy checks and ``on_interval`` calls (default: 0.01 s of steps).
            on_interval: Optional ``on_interval(dd)`` called at the start and after every interval.
            progress: Optional ``progress(sim)`` passed to :meth:`Simulator.step`.
            stop_requested: Optional ``stop_requested() -> bool`` polled after every interval's checks: True
                ends the run there with reason ``"interrupted"`` (e.g. :class:`warp_dem.interrupt.DeferredInterrupt`
                after Ctrl-C), a state that a checkpoint resumes exactly.
        """
        cfg = self.config
        end_time = cfg.end_time if end_time is None else float(end_time)
        require(math.isfinite(end_time) and end_time > 0, "end_time", end_time, "> 0 s")
        dt = self.sim.dt
        if interval is None:
            interval = max(1, round(0.01 / dt))
        require(is_whole(interval) and interval >= 1, "interval", interval, "a whole number of steps >= 1")
        interval = int(interval)
        if not self.gate_open:
            self.open_gate()
        open_step = round(self.gate_open_time / dt)
        end_step = open_step + math.ceil(end_time / dt - 1e-9)
        t0 = _time.perf_counter()
        self.stop_reason = "end_time"
        if on_interval is not None:
            on_interval(self)

        def info():
            return RunInfo(self.stop_reason, self.time, self.sim.step_count - open_step, self.peak_kinetic_energy,
                           _time.perf_counter() - t0)

        # The checks fall on whole intervals from gate opening, so a run resumed from a checkpoint saved
        # between them (a periodic one) checks the same steps; one saved at a check step before its check
        # ran (a monitor saves inside the step) makes that check first.
        at_check = self.sim.step_count > open_step and (self.sim.step_count - open_step) % interval == 0
        if at_check and self._checked_step is not None and self._checked_step < self.sim.step_count:
            if self._check_energy(stop_requested):
                return info()
        while self.sim.step_count < end_step:
            to_check = interval - (self.sim.step_count - open_step) % interval
            self.step(min(to_check, end_step - self.sim.step_count), progress=progress)
            if on_interval is not None:
                on_interval(self)
            if self._check_energy(stop_requested):
                break
        return info()

    def _check_energy(self, stop_requested) -> bool:
        """One check of :meth:`run` at the current step; True ends the run (``stop_reason`` says why)."""
        cfg = self.config
        self._checked_step = self.sim.step_count
        ke = self.sim.kinetic_energy()
        if not math.isfinite(ke):
            raise SimulationUnstable("kinetic energy is not finite", step=self.sim.step_count,
                                     time=self.sim.time, what="non_finite",
                                     hint="reduce dt (--dt) or check the contact parameters")
        self.peak_kinetic_energy = max(self.peak_kinetic_energy, ke)
        t = self.time
        if ke < cfg.stop_ke_ratio * self.peak_kinetic_energy and not self.gate_moving:
            if self.quiet_since is None:
                self.quiet_since = t
            if t - self.quiet_since >= cfg.stop_hold_time - 1e-12 and t >= cfg.stop_min_time - 1e-12:
                self.stop_reason = "at_rest"
                return True
        else:
            self.quiet_since = None
        if stop_requested is not None and stop_requested():
            self.stop_reason = "interrupted"
            return True
        return False

    def state(self) -> dict:
        """The scene's run state (JSON-ready), to store with a checkpoint (see :meth:`restore`)."""
        return {"gate_open_time": self.gate_open_time, "gate_stop_step": self._gate_stop_step,
                "peak_kinetic_energy": self.peak_kinetic_energy, "quiet_since": self.quiet_since,
                "checked_step": self._checked_step, "dt": self.sim.dt,
                "upper_height": self.upper_height, "from_cache": self.from_cache,
                "packing_path": str(self.packing_path) if self.packing_path else None,
                "settle_info": self.settle_info, "build_wall_time": self.build_wall_time}

    @classmethod
    def restore(cls, config: DrawdownConfig, sim: Simulator, state: dict) -> Drawdown:
        """Wrap a simulator loaded from a checkpoint (:meth:`Simulator.load`) with its scene state.

        Args:
            config: The configuration the run was built with.
            sim: The loaded simulator (its model holds the named walls).
            state: :meth:`state` as saved with the checkpoint.
        """
        walls = {w.name: k for k, w in enumerate(sim.model.walls)}
        require("gate" in walls, "sim", "no wall named 'gate'", "a simulator of a drawdown scene")
        saved_dt = state.get("dt", sim.dt)  # absent from checkpoints written before it was stored
        require(sim.dt == saved_dt, "sim.dt", sim.dt,
                f"the saved run's dt = {saved_dt!r} s (the gate's stop and the energy checks count in its steps)")
        upper, lower = _regions(config, float(state["upper_height"]))
        path = state.get("packing_path")
        dd = cls(config=config, law=sim.law, model=sim.model, sim=sim, walls=walls, gate=walls["gate"], upper=upper,
                 lower=lower, upper_height=float(state["upper_height"]), packing_path=pathlib.Path(path) if path
                 else None, from_cache=bool(state.get("from_cache", False)),
                 settle_info=dict(state.get("settle_info") or {}),
                 build_wall_time=float(state.get("build_wall_time", 0.0)))
        dd.gate_open_time = state.get("gate_open_time")
        dd._gate_stop_step = state.get("gate_stop_step")
        dd.peak_kinetic_energy = float(state.get("peak_kinetic_energy", 0.0))
        dd.quiet_since = state.get("quiet_since")
        dd._checked_step = state.get("checked_step")  # None (older checkpoints): no check is owed
        return dd


def step_with_gate(sim, gate, stop_step, steps, progress=None):
    """Advance ``steps`` steps, stopping wall ``gate`` on the step ``stop_step`` (None: it is not moving).

    Returns the stop step still pending (None once the gate has stopped).
    """
    def stop_if_due(stop_step):
        if stop_step is not None and sim.step_count >= stop_step:
            sim.set_wall_velocity(gate, (0.0, 0.0, 0.0))
            return None
        return stop_step

    # Also before stepping: a state saved at the stop step by a monitor (a periodic checkpoint, inside
    # sim.step) still has the gate moving, and a run resumed from it must stop the gate first.
    stop_step = stop_if_due(stop_step)
    remaining = int(steps)
    while remaining > 0:
        n = remaining
        if stop_step is not None:
            n = min(n, stop_step - sim.step_count)
        sim.step(n, progress=progress)
        remaining -= n
        stop_step = stop_if_due(stop_step)
    return stop_step


def _regions(config, upper_height):
    d1 = config.diameter_range[1]
    upper = Region((-config.upper_width / 2, -config.upper_depth / 2, 0.0),
                   (config.upper_width / 2, config.upper_depth / 2, upper_height + d1))
    lower = Region((-config.lower_width / 2, -config.lower_depth / 2, -config.lower_drop - d1),
                   (config.lower_width / 2, config.lower_depth / 2, 0.0))
    return upper, lower


#: Simulator options of the drawdown scenes (``sim_options`` entries replace them). ``force_mode="auto"``:
#: one thread per contact for one scene (in the flowing paper-scale drawdown its force step took 67 us
#: against 136 us for the per-particle gather on an H100, whose warps wait for their busiest thread in a
#: polydisperse packing), the per-particle gather for batches of 262,144 particles and more, where the
#: GPU is full either way and the gather moves fewer bytes (benchmarks/RESULTS.md); bitwise the same.
SCENE_SIM_OPTIONS = {"check_interval": 100, "force_mode": "auto"}


def scene_sim_options(config, radii, sim_options=None, bounds=None) -> dict:
    """Simulator keyword arguments of a drawdown scene: :data:`SCENE_SIM_OPTIONS`, the health check's
    ``bounds``, the skin from ``config.skin_factor`` x the mean of ``radii`` [m], then ``sim_options``."""
    opts = dict(SCENE_SIM_OPTIONS, bounds=bounds)
    if config.skin_factor is not None:
        opts["skin"] = float(config.skin_factor) * float(np.mean(radii))
    opts.update(sim_options or {})
    if opts.get("reorder_interval") and opts.get("reorder_cell_size") is None:
        # The configured largest diameter, not the packing's: a world re-sorts alike alone and in a batch.
        opts["reorder_cell_size"] = float(config.diameter_range[1])
    return opts


#: Simulator options a packing's settling leaves out: they change a run's bits, and a packing is cached
#: without them (fast math: other arithmetic; the re-sort: another summation order).
NOT_IN_SETTLING = ("fast_math", "reorder_interval", "reorder_cell_size")


def settle_sim_options(sim_options) -> dict:
    """The run's Simulator options for settling its packing: all but :data:`NOT_IN_SETTLING`. A packing is
    cached by what shapes it (geometry, particles, settling law, precision), not by the run's options, which
    are otherwise bitwise neutral; settled with the IEEE arithmetic and no re-sort, it is the same whichever
    the run then uses, so a fast-math run and a default one start from the same grains."""
    return {k: v for k, v in (sim_options or {}).items() if k not in NOT_IN_SETTLING}


@contextlib.contextmanager
def settled_packing_checked(configs):
    """Name the cause of an initial-overlap refusal of a settled packing: settled under a cohesion too strong for
    it (the library's own settling made the overlaps, so the refusal's hint, a packing with a gap, cannot help)."""
    try:
        yield
    except ValueError as exc:
        if str(exc).startswith("initial packing") and any(c.settle_law == "run" for c in configs):
            raise ValueError(f"{exc} Here the packing was settled under the run's own cohesion (settle_law='run'), "
                             "which pulled its grains this deep: settle it without cohesion (settle_law='hertz', "
                             "the sweep's --settle-law hertz) or lower the cohesion") from exc
        raise


def _make_sim(config, law, positions, radii, upper_height, device, precision, sim_options):
    builder = ModelBuilder()
    builder.add_particles(positions, radii, config.particle_material())
    walls = add_drawdown_walls(builder, config, upper_height)
    model = builder.finalize(device=device, precision=precision)
    opts = scene_sim_options(config, radii, sim_options, scene_bounds(config, upper_height))
    sim = Simulator(model, law, config.time_step, (0.0, 0.0, -9.81), **opts)
    return sim.model, sim, walls  # the simulator's (its own copy where it re-sorts the particles)


def scene_bounds(config, upper_height, margin=0.1):
    """Box [m] the particle centres must stay in (the health check stops a run whose particles escape).

    The walls' extent plus the gate's travel along x, enlarged by ``margin`` [m] on every side.
    """
    half_x = 0.5 * max(config.upper_width, config.lower_width) + config.gate_travel + margin
    half_y = 0.5 * max(config.upper_depth, config.lower_depth) + margin
    return ((-half_x, -half_y, -config.lower_drop - margin), (half_x, half_y, upper_height + margin))


def _cohesionless(law: ContactLaw) -> ContactLaw:
    return dataclasses.replace(law, cohesion=None)


def _settle(sim, config, *, progress=None, log=None):
    """Run until KE < settle_ke_ratio x peak KE (after settle_min_time) or settle_max_time."""
    dt = sim.dt
    interval = max(1, round(0.005 / dt))
    max_steps = math.ceil(config.settle_max_time / dt)
    min_steps = math.ceil(config.settle_min_time / dt)
    peak = 0.0
    ke = 0.0
    t0 = _time.perf_counter()
    while sim.step_count < max_steps:
        sim.step(min(interval, max_steps - sim.step_count), progress=progress)
        ke = sim.kinetic_energy()
        peak = max(peak, ke)
        if sim.step_count >= min_steps and ke < config.settle_ke_ratio * peak:
            break
    info = {"time": sim.time, "steps": sim.step_count, "wall_time": _time.perf_counter() - t0,
            "kinetic_energy": ke, "peak_kinetic_energy": peak,
            "converged": bool(ke < config.settle_ke_ratio * peak)}
    if log is not None:
        log(f"settled in {sim.time:.3f} s simulated ({info['wall_time']:.1f} s wall), KE {ke:.3g} J "
            f"(peak {peak:.3g} J){'' if info['converged'] else ' - max settle time reached'}")
    return info


def settled_order(positions, radii, cell_size):
    """A settled packing put back in spatial order (Z-order of cells of ``cell_size`` [m], the largest diameter).

    Settling from the tall insertion column moves the particles far from the places their Z-order index was
    given at, so the packing is sorted again before it is stored: each warp's neighbour gathers then touch fewer
    cache sectors (a 1,728-particle settled packing: 0.107 instead of 0.125 per neighbour; random order 0.59).

    Args:
        positions: Settled centres [m], shape [N, 3].
        radii: Their radii [m], shape [N].
        cell_size: Z-order cell edge [m], > 0.

    Returns:
        ``(positions, radii)`` permuted alike.
    """
    order = spatial_order(positions, cell_size)
    return np.asarray(positions)[order], np.asarray(radii)[order]


@functools.lru_cache(maxsize=4)
def _loose_packing(seed, count, d_min, d_max, exponent, lower, upper, gap):
    """The inserted, not yet settled packing: ``(positions [m] [N, 3], radii [m] [N], column top [m])``, particle
    indices in the Z-order of d_max cells (coalesced neighbour gathers). It depends on the geometry, the size
    distribution and the seed alone, so a sweep's cases, which settle under their own laws, share one insertion
    (a paper-scale one takes seconds on the host); kept for the last few (treat the arrays as read-only)."""
    rng = np.random.default_rng(seed)
    radii = 0.5 * sample_power_law_diameters(count, d_min, d_max, exponent, rng)
    pos, top = random_sequential_insertion(radii, lower, upper, rng, gap=gap)
    order = spatial_order(pos, d_max)
    return pos[order], radii[order], top


def _check_liquid(config, law):
    """The scene's particles and walls carry the config's liquid fraction and contact angle (materials override a
    law's defaults): an Easo law asking for others would be ignored, so it is refused."""
    coh = law.cohesion
    if not isinstance(coh, EasoBridge):
        return
    require(math.isclose(coh.liquid_fraction, config.liquid_fraction, rel_tol=1e-12), "EasoBridge.liquid_fraction",
            coh.liquid_fraction, f"the scene's DrawdownConfig.liquid_fraction={config.liquid_fraction} (set it there)")
    require(math.isclose(coh.contact_angle, math.radians(config.contact_angle_deg), rel_tol=1e-12, abs_tol=1e-15),
            "EasoBridge.contact_angle", coh.contact_angle,
            f"the scene's DrawdownConfig.contact_angle_deg={config.contact_angle_deg} in radians (set it there)")


def settled_packing(config: DrawdownConfig, law: ContactLaw, *, device=None, precision="float32", sim_options=None,
                    progress=None, log=None, settle=True):
    """The settled packing of ``config`` under ``law``: loaded from the cache, or filled and settled (and stored).

    Shared by :func:`build_drawdown` and :func:`warp_dem.scenes.build_drawdown_batch`.

    Args:
        config: Scene configuration.
        law: Contact law at the study's particle scale (scaled for coarse graining here).
        device, precision, sim_options, progress, log: As for :func:`build_drawdown`.
        settle: If False and the packing is not cached, return the loose inserted packing with
            ``settle_info = {"pending": True, "key": <cache key>, "upper_height": ...}`` instead of
            settling it (the batch settles such packings together, see :mod:`warp_dem.scenes.batch`).

    Returns:
        ``(positions [m] shape [N, 3], radii [m] shape [N], upper_height [m], cache path or None,
        from_cache, settle_info)``.
    """
    _check_liquid(config, law)
    run_law = config.scaled_law(law)
    settle_law = run_law if config.settle_law == "run" else _cohesionless(run_law)
    rng = np.random.default_rng(config.seed)
    n = config.effective_particle_count
    d0, d1 = config.diameter_range
    radii = 0.5 * sample_power_law_diameters(n, d0, d1, config.psd_exponent, rng)

    solid = float(np.sum(math.pi / 6 * (2 * radii) ** 3))
    base = config.upper_width * config.upper_depth
    column = solid / (config.insertion_solid_fraction * base)
    settle_params = {k: getattr(config, k) for k in ("settle_ke_ratio", "settle_min_time", "settle_max_time",
                                                    "insertion_solid_fraction")}
    geometry = {k: getattr(config, k) for k in ("upper_width", "upper_depth", "upper_height", "slot_width",
                                               "gate_gap", "gate_overlap", "lower_width", "lower_depth",
                                               "lower_drop")}
    psd = {k: getattr(config, k) for k in ("diameter_min", "diameter_max", "psd_exponent", "coarse_graining")}
    key_payload = {"geometry": geometry, "psd": psd, "count": n, "seed": config.seed,
                   "particle": dataclasses.asdict(config.particle_material()),
                   "wall": dataclasses.asdict(config.wall_material()), "wall_cohesion": config.wall_cohesion,
                   "law": law_to_dict(settle_law), "settle": settle_params, "dt": config.time_step,
                   "precision": precision}
    key = packing_key(key_payload)
    cache_dir = pathlib.Path(config.cache_dir) if config.cache_dir else default_cache_dir()
    path = cache_dir / f"drawdown_{key}.npz" if config.use_cache else None
    stored = load_packing(path, key) if path is not None else None

    require(config.upper_height is None or config.upper_height >= column, "upper_height", config.upper_height,
            f"None or >= {column:.4g} m, the loose insertion column the box is filled from")
    if stored is None:
        lo = (-config.upper_width / 2, -config.upper_depth / 2, config.gate_gap)
        hi = (config.upper_width / 2, config.upper_depth / 2, column)
        pos, radii, top = _loose_packing(config.seed, n, d0, d1, config.psd_exponent, lo, hi, 0.02 * d0)
        pos, radii = pos.copy(), radii.copy()
        upper_height = config.upper_height or top + 2 * d1
        if not settle:
            return pos, radii, upper_height, path, False, {"pending": True, "key": key, "upper_height": upper_height}
        if log is not None:
            log(f"inserted {n} particles in a {top:.3f} m column; settling "
                f"({'run law' if config.settle_law == 'run' else 'cohesionless'}) ...")
        _, sim, _ = _make_sim(config, settle_law, pos, radii, upper_height, device, precision,
                              settle_sim_options(sim_options))
        settle_info = _settle(sim, config, progress=progress, log=log)
        settle_info["upper_height"] = upper_height
        positions, radii = settled_order(sim.positions(), radii, d1)
        if path is not None:
            save_packing(path, positions=positions, radii=radii, key=key, info=settle_info)
        from_cache = False
        del sim
    else:
        positions = stored["positions"]
        # The stored order is the Z-order of the settled positions: the same radii, permuted.
        require(stored["radii"].shape == radii.shape and np.allclose(np.sort(stored["radii"]), np.sort(radii)),
                "packing cache", str(path), "radii matching the config")
        radii = np.asarray(stored["radii"], dtype=radii.dtype)
        settle_info = dict(stored["info"])
        upper_height = float(settle_info.get("upper_height", config.upper_height or column + 2 * d1))
        from_cache = True
        if log is not None:
            log(f"loaded settled packing {path}")

    return positions, radii, upper_height, path, from_cache, settle_info


def build_drawdown(config: DrawdownConfig | None = None, law: ContactLaw | None = None, *, device=None,
                   precision="float32", sim_options=None, progress=None, log=None) -> Drawdown:
    """Build the drawdown scene: fill and settle (or load the cached packing), relax, gate closed.

    Args:
        config: Scene configuration (default :class:`DrawdownConfig`).
        law: Contact law at the study's particle scale (default: Easo bridge, ST 1.8 N/m, rolling);
            cohesion is scaled for ``config.coarse_graining``.
        device: Warp device ("cpu", "cuda:0"); None: Warp's default.
        precision: "float32" or "float64".
        sim_options: Extra keyword arguments for :class:`~warp_dem.Simulator` (skin, check_interval, ...).
        progress: Optional ``progress(sim)`` during settling and relaxation; if it has a ``stage(label,
            duration)`` method (the CLI's progress bar), that is called with ("relax", ``relax_time`` [s]) as
            the relaxation starts.
        log: Optional ``log(str)`` for one-line status messages.

    Returns:
        A :class:`Drawdown` with the gate closed, at simulator time ``relax_time``.
    """
    t_build = _time.perf_counter()
    config = config or DrawdownConfig()
    law = law or ContactLaw(rolling=True, cohesion=EasoBridge(surface_tension=1.8))
    require(isinstance(config, DrawdownConfig), "config", type(config).__name__, "a DrawdownConfig")
    require(isinstance(law, ContactLaw), "law", type(law).__name__, "a warp_dem.ContactLaw")
    run_law = config.scaled_law(law)
    positions, radii, upper_height, path, from_cache, settle_info = settled_packing(
        config, law, device=device, precision=precision, sim_options=sim_options, progress=progress, log=log)

    with settled_packing_checked([config]):
        model, sim, walls = _make_sim(config, run_law, positions, radii, upper_height, device, precision,
                                      sim_options)
    if config.relax_time > 0:
        if callable(getattr(progress, "stage", None)):
            progress.stage("relax", config.relax_time)
        sim.step(math.ceil(config.relax_time / sim.dt), progress=progress)
    upper, lower = _regions(config, upper_height)
    return Drawdown(config=config, law=run_law, model=model, sim=sim, walls=walls, gate=walls["gate"],
                    upper=upper, lower=lower, upper_height=upper_height, packing_path=path, from_cache=from_cache,
                    settle_info=settle_info, build_wall_time=_time.perf_counter() - t_build)
