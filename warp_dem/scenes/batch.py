"""Batched drawdown: many drawdown configurations as independent worlds of one model, on one device.

A calibration sweep (the study's 66 cases of cohesion strength x rolling friction) runs as one
GPU job: every configuration becomes a world (its own settled packing, contact-law strength and
rolling friction), the walls and the gate are shared, and all gates open at the same step.
Worlds never interact, and the engine is built so that a world's trajectory does not depend on
the other worlds (grouped cells, per-particle sorted neighbour lists, deterministic gathers); the
metrics reduce each world over its own contiguous index range, chunked as for that world alone.
So a world of a batch gives bitwise the results of the same world run alone, on the same device
and in the same precision (tests/test_batch.py checks it on the CPU).

What a batch shares, and therefore requires to be equal in every configuration (else
``ValueError`` naming the field): the geometry and the gate motion (:data:`SHARED_FIELDS`), the
time step, the relaxation time, and the structure of the contact law (rolling on/off, cohesion
model, area rule, every cohesion parameter except the strength). What may differ per world: the
cohesion strength (CED for SJKR, ST for ELB, through the simulator's ``world_strength``), the
particle material (rolling friction, friction, restitution, liquid fraction, ...), the particle-wall
properties (each world's particles meet the walls with that world's wall material, e.g. its
rolling friction), the seed, the particle count and the PSD exponent (each world settles its own
packing, through the same cache as :func:`~warp_dem.scenes.build_drawdown`; equal packings are
settled or loaded once), the stop criteria and ``end_time``.

Wall height: with ``upper_height=None`` every packing proposes its own height for the upper-box
walls (insertion column + margin; equal for equal seeds and sizes), and the batch uses the
largest. The walls then reach higher than in a single run of a world with a lower proposal; they
end far above the settled material and, in the checks made (tests and a 3-seed batch), the results
stayed bitwise those of the single runs, but that is not guaranteed by construction: give
``upper_height`` explicitly for worlds of different seeds when bitwise equality matters.

Typical use::

    grid = [(st, mu) for st in (0.0, 0.6, 1.2, 1.8) for mu in (0.1, 0.2, 0.3)]
    configs = [dataclasses.replace(base, rolling_friction=mu) for st, mu in grid]
    laws = [wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=st)) for st, mu in grid]
    batch = wd.scenes.build_drawdown_batch(configs, laws, device="cuda:0")
    for r in batch.run():          # one BatchWorldResult per config
        print(r.world, r.summary["shear_angle_deg"], r.summary["angle_of_repose_deg"])

The command line: ``warp-dem sweep`` (:mod:`warp_dem.sweep_command`), whose runner is
:func:`drawdown_runner`.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .. import metrics, timestep
from ..builder import ModelBuilder
from ..errors import SimulationUnstable, require
from ..health import SJKR_BOUND_OVERLAP, sjkr_strength_limit
from ..laws import SJKR, ContactLaw, EasoBridge
from ..materials import mix_wall
from ..model import NUMPY_TYPES, PAIR_COLUMNS
from ..simulator import Simulator
from .batch_report import BatchReporter
from .drawdown import (
    PRESETS,
    RECORD_PERIOD,
    DrawdownConfig,
    RunInfo,
    _regions,
    add_drawdown_walls,
    scene_bounds,
    scene_sim_options,
    settle_sim_options,
    settled_order,
    settled_packing,
    settled_packing_checked,
    step_with_gate,
)

#: DrawdownConfig fields every world of a batch shares (walls, gate motion, time step, relaxation).
SHARED_FIELDS = ("upper_width", "upper_depth", "upper_height", "slot_width", "gate_gap", "gate_overlap",
                 "gate_speed", "lower_width", "lower_depth", "lower_drop", "time_step", "gate_travel",
                 "diameter_range", "wall_cohesion", "contact_angle_deg", "relax_time", "skin_factor")

#: Contact-number distributions of the summary go up to this many contacts (as the CLI's).
SUMMARY_MAX_K = 16

#: Porosity box of the heap's bottom layer: half extents in x and y [m] (the study's 190 x 168 mm).
POROSITY_HALF_EXTENT = (0.095, 0.084)

def default_law() -> ContactLaw:
    """The default drawdown law: Easo bridge, ST 1.8 N/m, with rolling resistance."""
    return ContactLaw(rolling=True, cohesion=EasoBridge(surface_tension=1.8))


def _strength_field(coh):
    return "energy_density" if isinstance(coh, SJKR) else "surface_tension"


def law_structure(law: ContactLaw) -> tuple:
    """Everything of ``law`` a batch shares: the law with its cohesion strength set to zero, as a hashable key."""
    coh = law.cohesion
    if coh is not None:
        coh = dataclasses.replace(coh, **{_strength_field(coh): 0.0})
    return (law.rolling, law.friction_includes_cohesion, law.cohesion_kind, coh)


def check_batch(configs, laws) -> None:
    """Raise ``ValueError`` unless ``configs`` and ``laws`` can share one model (see the module notes)."""
    require(len(configs) >= 1, "configs", "an empty list", "at least one DrawdownConfig")
    first = configs[0]
    for k, cfg in enumerate(configs):
        require(isinstance(cfg, DrawdownConfig), f"configs[{k}]", type(cfg).__name__, "a DrawdownConfig")
        for name in SHARED_FIELDS:
            a, b = getattr(first, name), getattr(cfg, name)
            if a != b:
                raise ValueError(f"configs[{k}].{name}={b!r} differs from configs[0].{name}={a!r}: every world of a "
                                 f"batch shares the walls, the gate motion, the time step and the relaxation; run "
                                 f"configurations with another {name} in another batch")
    for k, law in enumerate(laws):
        require(isinstance(law, ContactLaw), f"laws[{k}]", type(law).__name__, "a warp_dem.ContactLaw")
    key0 = law_structure(laws[0])
    for k, law in enumerate(laws):
        key = law_structure(law)
        if key != key0:
            names = ("rolling", "friction_includes_cohesion", "cohesion kind", "cohesion parameters")
            what = next(n for n, a, b in zip(names, key0, key) if a != b)
            raise ValueError(f"laws[{k}] differs from laws[0] in its {what} ({key[names.index(what)]!r} vs "
                             f"{key0[names.index(what)]!r}): the worlds of a batch share the law structure and "
                             "differ only in the cohesion strength (CED or ST); run it in another batch")


@dataclass
class BatchWorldResult:
    """The outcome of one world of a :class:`DrawdownBatch` run.

    Attributes:
        world: World index.
        config: Its :class:`~warp_dem.scenes.DrawdownConfig`.
        law: Its contact law (cohesion scaled for coarse graining).
        info: How its run ended (:class:`~warp_dem.scenes.RunInfo`; wall time is the batch's up to then).
        summary: Final metrics (see :func:`drawdown_summary`) plus run facts.
        series: Time series from gate opening (see :func:`warp_dem.io.results.derive_series`).
        positions: Final particle centres [m], shape [n, 3]; velocities [m/s], shape [n, 3].
        radii: Particle radii [m], shape [n] (the model's order, as ``positions``).
    """

    world: int
    config: DrawdownConfig
    law: ContactLaw
    info: RunInfo
    summary: dict
    series: dict
    positions: np.ndarray
    velocities: np.ndarray
    radii: np.ndarray | None = None


def kinetic_energy(mass, radius, velocities, angular_velocities) -> float:
    """Translational plus rotational kinetic energy [J] of spheres (host; the same sums as the Simulator's).

    Args:
        mass: Masses [kg], shape [n]; radius: radii [m], shape [n].
        velocities: [m/s], shape [n, 3]; angular_velocities: [rad/s], shape [n, 3].
    """
    m, v, w = mass, velocities, angular_velocities
    inertia = 0.4 * m * radius**2
    return float(0.5 * np.sum(m * np.sum(v * v, 1)) + 0.5 * np.sum(inertia * np.sum(w * w, 1)))


def final_angles(config, upper, lower, positions, radii, velocities, device=None) -> dict:
    """SA and AoR of a drawdown state as the summaries measure them: :func:`warp_dem.io.results.snapshot_angles`
    with the scene's slot, a profile of bins about one mean diameter wide, the surface region of the upper box
    and the lower floor (``positions``, ``velocities`` [N, 3] and ``radii`` [N] of one world, SI units)."""
    from ..io import results

    width = config.upper_width
    return results.snapshot_angles(positions, radii, velocities, upper=upper, lower=lower,
                                   slot_edges=(-config.slot_width / 2, config.slot_width / 2),
                                   profile_x_range=(-width / 2, width / 2),
                                   bins=results.profile_bins(width, 2.0 * float(np.mean(radii))),
                                   lower_floor_z=-config.lower_drop, device=device,
                                   surface=results.surface_region(upper, config.diameter_range[1]))


def side_view_geometry(config, upper_height) -> dict:
    """The box dimensions [m] :func:`warp_dem.io.plots.plot_side_views` draws, of a scene with walls
    ``upper_height`` [m] high."""
    return dict(upper_width=config.upper_width, slot_width=config.slot_width, upper_height=float(upper_height),
                lower_width=config.lower_width, lower_drop=config.lower_drop, fill_height=config.fill_height)


def drawdown_summary(sim, config, *, upper, lower, series, positions, velocities, world=None) -> dict:
    """Final drawdown metrics of one world (or of a whole single-world model), as the CLI reports them.

    Uses the same functions as ``warp-dem drawdown``: the angles of the final snapshot
    (:func:`warp_dem.io.results.snapshot_angles`), the contact-number distributions and n_peak,
    the porosity of the heap's bottom layer, and the flow time of the recorded upper-box mass.

    Args:
        sim: The :class:`~warp_dem.Simulator` at the final state.
        config: The world's :class:`~warp_dem.scenes.DrawdownConfig`.
        upper, lower: Regions of the two boxes.
        series: :func:`warp_dem.io.results.derive_series` of the world's recorder.
        positions, velocities: The world's final centres [m] and velocities [m/s], shape [n, 3].
        world: World index, or None for every particle of ``sim``.

    Returns:
        dict of floats: shear_angle_deg (chord rule, two-side mean), shear_angle_fit_deg and the two
        sides, angle_of_repose_deg and sides, heap_height_m, flow_time_s, mass_loss, volume_loss,
        deformation_index, bulk_density_upper_initial [kg/m^3], n_peak (system, upper, lower),
        n_ca_all, porosity_lower (NaN while no grain centre is in the heap's bottom layer),
        initial_fill_height_m, initial_upper_mass_kg, slot_width_m, gate_open_time_s (simulator time of
        gate opening [s]); NaN where undefined. mass_loss, volume_loss, deformation_index and n_ca_all are the
        series' last sample (taken every 0.01 s); the angles, n_peak and porosity are of the final state, up to
        one sample period later when a run ends at its end time (a world that stops at rest has stopped moving).
    """
    start, stop = metrics.regions.world_range(sim.model, world)
    radii = sim.model.radius_host[start:stop]
    final = final_angles(config, upper, lower, positions, radii, velocities, device=sim.device)
    dist = {name: metrics.contact_number_distribution(sim, reg, max_k=SUMMARY_MAX_K, world=world)
            for name, reg in (("system", None), ("upper", upper), ("lower", lower))}
    peaks = {name: metrics.n_peak(d) for name, d in dist.items()}
    d_max = 2.0 * float(radii.max())
    zf = -config.lower_drop
    hx, hy = POROSITY_HALF_EXTENT
    por_region = metrics.Region((-hx, -hy, zf), (hx, hy, zf + d_max))
    shear, repose = final["shear"], final["repose"]
    return {
        "shear_angle_deg": shear["chord_deg"],
        "shear_angle_fit_deg": shear["fit_deg"],
        "shear_angle_left_deg": shear["left"]["chord_deg"],
        "shear_angle_right_deg": shear["right"]["chord_deg"],
        "angle_of_repose_deg": repose["aor_deg"],
        "angle_of_repose_left_deg": repose["left"]["angle_deg"],
        "angle_of_repose_right_deg": repose["right"]["angle_deg"],
        "heap_height_m": repose["heap_height"],
        "flow_time_s": metrics.flow_time(series["time"], series["mass_upper"], series["m0"]),
        "mass_loss": float(series["mass_loss"][-1]),
        "volume_loss": float(series["volume_loss"][-1]),
        "deformation_index": float(series["deformation_index"][-1]),
        "bulk_density_upper_initial": float(series["bulk_density_upper"][0]),
        "n_peak": peaks["system"],
        "n_peak_upper": peaks["upper"],
        "n_peak_lower": peaks["lower"],
        "n_ca_all": float(series["n_ca_all"][-1]),
        # NaN while the heap has not reached the bottom layer (an empty box would read 1.0).
        "porosity_lower": (metrics.porosity(sim, por_region, world=world)
                           if metrics.region_count(sim, por_region, world=world) > 0 else math.nan),
        "initial_fill_height_m": series["H0"],
        "initial_upper_mass_kg": series["m0"],
        "slot_width_m": config.slot_width,  # the records say which geometry they ran in
        # The runners relax until the step after the next 0.01 s sample, which can be longer than relax_time.
        "gate_open_time_s": series["t_open"],
    }


def run_drawdown_case(dd, *, capacity=None):
    """Run one built :class:`~warp_dem.scenes.Drawdown` with the procedure of ``warp-dem drawdown``.

    A device recorder samples every :data:`RECORD_PERIOD` of simulated time with one sample on the
    gate-opening step; the gate opens; the run goes until rest or ``end_time``; the final metrics
    come from :func:`drawdown_summary`. The batch runs each world the same way, so a world of a
    batch and the same scene run alone give the same numbers.

    Args:
        dd: The scene from :func:`~warp_dem.scenes.build_drawdown` (gate closed).
        capacity: Recorder rows (default: enough for ``end_time``).

    Returns:
        (info, series, summary): the :class:`~warp_dem.scenes.RunInfo`, the derived time series and
        the summary dict.
    """
    from ..io import results

    sim, config = dd.sim, dd.config
    every = max(1, round(RECORD_PERIOD / sim.dt))
    pad = (-(sim.step_count + 1)) % every
    if pad:
        dd.step(pad)
    if capacity is None:
        capacity = int(math.ceil(config.end_time / (every * sim.dt))) + 8
    bins = results.profile_bins(config.upper_width, 2.0 * float(dd.model.radius_host.mean()))
    rec = metrics.Recorder(sim, every=every, capacity=capacity, regions=dict(upper=dd.upper, lower=dd.lower),
                           profile=dict(x_min=-config.upper_width / 2, x_max=config.upper_width / 2, bins=bins,
                                        region=dd.surface))
    dd.step(1)
    dd.open_gate()
    info = dd.run(interval=every)
    series = results.derive_series(rec.arrays(), depth=config.upper_depth,
                                   slot_edges=(-config.slot_width / 2, config.slot_width / 2),
                                   t_open=dd.gate_open_time)
    summary = drawdown_summary(sim, config, upper=dd.upper, lower=dd.lower, series=series,
                               positions=sim.positions(), velocities=sim.velocities())
    return info, series, summary


@dataclass
class DrawdownBatch:
    """Drawdown worlds in one model, settled, gates closed, ready to :meth:`run`.

    Attributes:
        configs: One :class:`~warp_dem.scenes.DrawdownConfig` per world.
        laws: One contact law per world (cohesion scaled for coarse graining).
        model, sim: The batched :class:`~warp_dem.Model` and its :class:`~warp_dem.Simulator`.
        walls: Wall index by name; gate: index of the gate wall.
        upper, lower: Regions of the two boxes (shared by every world).
        upper_height: Height of the upper-box walls [m] (shared; see the module notes).
        world_slices: Particle index range [start, stop) of each world.
        packing_paths, from_cache, settle_infos: Per world: cache file, whether loaded, settling stats.
        build_wall_time: Wall-clock time of :func:`build_drawdown_batch` [s].
        gate_open_time: Simulator time of gate opening [s] (None before :meth:`run`).
    """

    configs: list
    laws: list
    model: object
    sim: Simulator
    walls: dict
    gate: int
    upper: object
    lower: object
    upper_height: float
    world_slices: list
    packing_paths: list
    from_cache: list
    settle_infos: list
    build_wall_time: float = 0.0
    gate_open_time: float | None = None
    _gate_stop_step: int | None = None
    recorders: list = field(default_factory=list)

    @property
    def surface(self):
        """Region of the grains that define the upper-box surface profile (front/back wall layers left out)."""
        from ..io.results import surface_region

        return surface_region(self.upper, self.configs[0].diameter_range[1])

    @property
    def world_count(self) -> int:
        """Number of worlds (configurations)."""
        return len(self.configs)

    @property
    def gate_moving(self) -> bool:
        """True from :meth:`open_gate` until the gate has cleared the slot (and :meth:`step` stopped it)."""
        return self._gate_stop_step is not None

    def open_gate(self):
        """Start the shared gate along +x at ``gate_speed``; it stops once it has cleared the slot."""
        require(self.gate_open_time is None, "open_gate", "called twice", "once per run")
        cfg = self.configs[0]
        self.sim.set_wall_velocity(self.gate, (cfg.gate_speed, 0.0, 0.0))
        self.gate_open_time = self.sim.time
        self._gate_stop_step = self.sim.step_count + math.ceil(cfg.gate_travel / (cfg.gate_speed * self.sim.dt))

    def step(self, steps, progress=None):
        """Advance ``steps`` steps, stopping the gate at the step it has cleared the slot."""
        self._gate_stop_step = step_with_gate(self.sim, self.gate, self._gate_stop_step, steps, progress)

    def _attach_recorders(self, every):
        from ..io import results

        sim = self.sim
        dt = sim.dt
        width = self.configs[0].upper_width
        self.recorders = []
        for k, (start, stop) in enumerate(self.world_slices):
            cfg = self.configs[k]
            bins = results.profile_bins(width, 2.0 * float(self.model.radius_host[start:stop].mean()))
            capacity = int(math.ceil(cfg.end_time / (every * dt))) + 8
            self.recorders.append(metrics.Recorder(
                sim, every=every, capacity=capacity, regions=dict(upper=self.upper, lower=self.lower),
                profile=dict(x_min=-width / 2, x_max=width / 2, bins=bins, region=self.surface), world=k,
                attach=False))
        recorders = list(self.recorders)

        def sample():
            for rec in recorders:
                rec.sample()

        def after_interval(s):
            for rec in recorders:
                rec.after_interval(s)

        sim.add_sampler(sample, every)
        sim.monitors.append(after_interval)

    def run(self, *, interval=None, progress=None, log=None, freeze_finished=True) -> list[BatchWorldResult]:
        """Open the gate for every world at once and run until every world is at rest or at its ``end_time``.

        The procedure of ``warp-dem drawdown`` per world: a recorder sample every 0.01 s with one on
        the gate-opening step; after every ``interval`` steps each running world's kinetic energy is
        checked, and a world stops (its final metrics are taken at that step) once its energy has
        stayed below ``stop_ke_ratio`` x its peak since gate opening for ``stop_hold_time``, no
        earlier than ``stop_min_time`` and not while the gate moves, or at its ``end_time``. The
        simulation goes on while any world runs; a finished world is frozen there
        (:meth:`Simulator.freeze_world`: its particles keep the state its results were taken from, and the
        force and integration kernels pass over them; the neighbour search and the recorders still cover
        them), which leaves the running worlds' results as they were, bit for bit.

        Args:
            interval: Steps between energy checks (default: the recorder period, 0.01 s of steps).
            progress: Optional ``progress(sim)`` passed to :meth:`Simulator.step`.
            log: Optional ``log(str)``: one line per world that finishes.
            freeze_finished: Freeze each world that finishes while others run (default True); False keeps
                it stepping (at rest), as before the option existed.

        Returns:
            One :class:`BatchWorldResult` per world, in world order.
        """
        from ..io import results

        require(self.gate_open_time is None, "run", "called twice", "once per batch")
        sim = self.sim
        dt = sim.dt
        every = max(1, round(RECORD_PERIOD / dt))
        interval = every if interval is None else int(interval)
        require(interval >= 1, "interval", interval, ">= 1 step")
        require(isinstance(freeze_finished, (bool, np.bool_)), "freeze_finished", freeze_finished, "True or False")
        pad = (-(sim.step_count + 1)) % every  # a sample falls exactly on the gate-opening step
        if pad:
            self.step(pad)
        self._attach_recorders(every)
        self.step(1)
        self.open_gate()
        t_open = self.gate_open_time
        open_step = round(t_open / dt)
        w_count = self.world_count
        end_step = [open_step + math.ceil(cfg.end_time / dt - 1e-9) for cfg in self.configs]
        next_check = [min(sim.step_count + interval, end_step[k]) for k in range(w_count)]
        peak = [0.0] * w_count
        quiet = [None] * w_count
        done: dict[int, BatchWorldResult] = {}
        t0 = _time.perf_counter()
        mass, radius = self.model.mass_host, self.model.radius_host
        while len(done) < w_count:
            target = min(next_check[k] for k in range(w_count) if k not in done)
            self.step(target - sim.step_count, progress=progress)
            due = [k for k in range(w_count) if k not in done and next_check[k] == sim.step_count]
            v_all, w_all = sim.velocities(), sim.angular_velocities()
            for k in due:
                cfg = self.configs[k]
                s, e = self.world_slices[k]
                ke = kinetic_energy(mass[s:e], radius[s:e], v_all[s:e], w_all[s:e])
                if not math.isfinite(ke):
                    raise SimulationUnstable(f"kinetic energy of world {k} is not finite", step=sim.step_count,
                                             time=sim.time, what="non_finite", world=k,
                                             hint="reduce dt or check the contact parameters")
                peak[k] = max(peak[k], ke)
                t = sim.time - t_open
                reason = None
                if ke < cfg.stop_ke_ratio * peak[k] and not self.gate_moving:
                    if quiet[k] is None:
                        quiet[k] = t
                    if t - quiet[k] >= cfg.stop_hold_time - 1e-12 and t >= cfg.stop_min_time - 1e-12:
                        reason = "at_rest"
                else:
                    quiet[k] = None
                if reason is None and sim.step_count >= end_step[k]:
                    reason = "end_time"
                if reason is None:
                    next_check[k] = min(sim.step_count + interval, end_step[k])
                    continue
                info = RunInfo(reason, t, sim.step_count - open_step, peak[k], _time.perf_counter() - t0)
                done[k] = self._finish_world(k, info, results, t_open, v_all)
                if freeze_finished and len(done) < w_count:
                    sim.freeze_world(k)
                if log is not None:
                    sm = done[k].summary
                    log(f"world {k}: {reason} at {t:.3f} s, mass loss {100 * sm['mass_loss']:.1f}%, "
                        f"SA {sm['shear_angle_deg']:.1f} deg, AoR {sm['angle_of_repose_deg']:.1f} deg")
        return [done[k] for k in range(w_count)]

    def _finish_world(self, k, info, results, t_open, v_all):
        sim, cfg = self.sim, self.configs[k]
        s, e = self.world_slices[k]
        raw = self.recorders[k].arrays()
        series = results.derive_series(raw, depth=cfg.upper_depth, slot_edges=(-cfg.slot_width / 2,
                                                                               cfg.slot_width / 2), t_open=t_open)
        positions = sim.positions()[s:e]
        velocities = v_all[s:e]
        summary = drawdown_summary(sim, cfg, upper=self.upper, lower=self.lower, series=series, positions=positions,
                                   velocities=velocities, world=k)
        summary.update({
            "particle_count": e - s,
            "steps": info.steps,
            "simulated_time_s": round(info.time, results.TIME_DECIMALS),
            "stop_reason": info.reason,
            **results.run_energies(info, series),
            "run_wall_time_s": info.wall_time,
            "packing_from_cache": bool(self.from_cache[k]),
            "world": k,
            "world_count": self.world_count,
            "upper_height_m": self.upper_height,
        })
        return BatchWorldResult(world=k, config=cfg, law=self.laws[k], info=info, summary=summary, series=series,
                                positions=positions, velocities=velocities, radii=self.model.radius_host[s:e].copy())


def _wall_table(builder, model, configs, world_of_material):
    """Particle-wall table with each particle material row mixed with its world's wall material (``world_of_material``:
    row -> a world whose grains use it)."""
    m_count, w_count = len(builder.materials), len(builder.walls)
    table = model.wall_table.numpy().astype(np.float64).reshape(m_count, max(w_count, 1), PAIR_COLUMNS)
    for a, k in world_of_material.items():
        wall_mat = configs[k].wall_material()
        for w in range(w_count):
            p = mix_wall(builder.materials[a], wall_mat)
            table[a, w] = (p.young_modulus, p.shear_modulus, p.beta, p.friction, p.rolling_friction)
    return wp.array(table.reshape(-1).astype(NUMPY_TYPES[model.precision]), dtype=model.scalar, device=model.device)


def _batch_model(configs, positions, radii, upper_height, device, precision):
    """One model: world k holds ``positions[k]``/``radii[k]`` with ``configs[k]``'s particle material; shared walls."""
    first = configs[0]
    builder = ModelBuilder()
    rows = []  # (particle material, its particle-wall properties, table row)
    world_of_material = {}
    for k, cfg in enumerate(configs):
        builder.begin_world()
        mat = cfg.particle_material()
        key = (mat, mix_wall(mat, cfg.wall_material()))
        row = next((r for m, w, r in rows if (m, w) == key), None)
        if row is None:
            # Equal grains that meet other walls (a wall_friction sweep) need a row of their own: the
            # particle-wall table has one row per particle material.
            row = builder.add_material_row(mat) if any(m == mat for m, _, _ in rows) else builder.material_index(mat)
            rows.append((*key, row))
            world_of_material[row] = k  # the first world of the row: its walls are the row's
        builder.add_particles(positions[k], radii[k], row)
    walls = add_drawdown_walls(builder, first, upper_height)
    model = builder.finalize(device=device, precision=precision)
    model.wall_table = _wall_table(builder, model, configs, world_of_material)
    return model, walls


def _batch_sim(model, laws, config, sim_options, bounds=None):
    """The simulator of a batched model: ``laws[0]``'s structure, each world's cohesion strength, ``config``'s
    time step and skin."""
    strength = None
    if laws[0].cohesion is not None:
        strength = np.array([law.cohesion.strength for law in laws], dtype=np.float64)
    opts = scene_sim_options(config, model.radius_host, sim_options, bounds)
    return Simulator(model, laws[0], config.time_step, (0.0, 0.0, -9.81), world_strength=strength, **opts)


def settle_worlds(items, *, device=None, precision="float32", sim_options=None, progress=None, log=None) -> list:
    """Settle loose packings together, as worlds of one model, each exactly as it would settle alone.

    Each world follows the settling of :func:`~warp_dem.scenes.build_drawdown` (its config's settle
    law and criteria, checked every 0.005 s): its packing is taken at the step its own criterion is
    met, so it is bitwise the packing a single build would settle; the world is then frozen
    (:meth:`Simulator.freeze_world`) while the others settle on. Settled packings are stored in the
    cache under the single build's key. Packings with the same cache key are settled once. Worlds
    are grouped by settle-law structure (``settle_law="hertz"`` settles cohesionless).

    Args:
        items: Sequence of ``(config, law, packing)``, ``packing`` as returned by
            :func:`~warp_dem.scenes.drawdown.settled_packing` with ``settle=False`` (pending).
        device, precision, sim_options, progress, log: As for :func:`build_drawdown_batch`.

    Returns:
        One settled packing tuple ``(positions, radii, upper_height, path, False, settle_info)`` per item.
    """
    from .drawdown import _cohesionless
    from .packing import save_packing

    out = [None] * len(items)
    by_key = {}
    for i, (_, _, packing) in enumerate(items):
        by_key.setdefault(packing[5]["key"], []).append(i)
    groups = {}
    for key, members in by_key.items():
        cfg, law, _ = items[members[0]]
        run_law = cfg.scaled_law(law)
        settle_law = run_law if cfg.settle_law == "run" else _cohesionless(run_law)
        groups.setdefault(law_structure(settle_law), []).append((key, members, settle_law))
    for group in groups.values():
        first = [items[members[0]] for _, members, _ in group]
        configs = [cfg for cfg, _, _ in first]
        heights = [packing[2] for _, _, packing in first]
        if log is not None:
            log(f"settling {len(group)} packing(s) of {sum(len(p[1]) for *_, p in first)} particles as worlds of "
                f"one model ...")
        model, _ = _batch_model(configs, [p[0] for *_, p in first], [p[1] for *_, p in first], max(heights), device,
                                precision)
        sim = _batch_sim(model, [law for *_, law in group], configs[0], settle_sim_options(sim_options),
                         scene_bounds(configs[0], max(heights)))
        dt = sim.dt
        interval = max(1, round(0.005 / dt))  # as drawdown._settle
        w_count = len(group)
        max_steps = [math.ceil(c.settle_max_time / dt) for c in configs]
        min_steps = [math.ceil(c.settle_min_time / dt) for c in configs]
        next_check = [min(interval, max_steps[k]) for k in range(w_count)]
        peak = [0.0] * w_count
        done = {}
        slices = model.world_slices()
        mass, radius = model.mass_host, model.radius_host
        t0 = _time.perf_counter()
        while len(done) < w_count:
            target = min(next_check[k] for k in range(w_count) if k not in done)
            try:
                sim.step(target - sim.step_count, progress=progress)
            except SimulationUnstable as exc:  # the items of the packing that failed (its world here is the settling's)
                world = 0 if w_count == 1 else exc.world  # a model of one world names none
                exc.failed_items = list(group[world][1]) if 0 <= world < w_count else []
                raise
            v_all, w_all, x_all = sim.velocities(), sim.angular_velocities(), None
            for k in [k for k in range(w_count) if k not in done and next_check[k] == sim.step_count]:
                s, e = slices[k]
                ke = kinetic_energy(mass[s:e], radius[s:e], v_all[s:e], w_all[s:e])
                peak[k] = max(peak[k], ke)
                ratio = configs[k].settle_ke_ratio
                if not ((sim.step_count >= min_steps[k] and ke < ratio * peak[k]) or sim.step_count >= max_steps[k]):
                    next_check[k] = min(sim.step_count + interval, max_steps[k])
                    continue
                x_all = sim.positions() if x_all is None else x_all
                info = {"time": sim.time, "steps": sim.step_count, "wall_time": _time.perf_counter() - t0,
                        "kinetic_energy": ke, "peak_kinetic_energy": peak[k], "converged": bool(ke < ratio * peak[k]),
                        "upper_height": heights[k], "batch_worlds": w_count}
                # Stored at once: a batch stopped later (Ctrl-C, a job's time limit) keeps what has settled.
                _, loose_radii, _, path, _, _ = first[k][2]
                positions, radii = settled_order(x_all[s:e].copy(), loose_radii, configs[k].diameter_range[1])
                if path is not None:
                    save_packing(path, positions=positions, radii=radii, key=group[k][0], info=info)
                done[k] = positions, radii, path, info
                if len(done) < w_count:
                    sim.freeze_world(k)  # taken: its further steps would change nothing returned
                if log is not None:
                    log(f"  packing {k}: settled in {sim.time:.3f} s simulated, KE {ke:.3g} J (peak {peak[k]:.3g} J)"
                        f"{'' if info['converged'] else ' - max settle time reached'}")
        for k, (_, members, _) in enumerate(group):
            positions, radii, path, info = done[k]
            for i in members:
                out[i] = (positions, radii, heights[k], path, False, info)
    return out


def build_drawdown_batch(configs, laws=None, *, device=None, precision="float32", sim_options=None, progress=None,
                         log=None) -> DrawdownBatch:
    """Build one model with one drawdown world per configuration (settled packings, gates closed, relaxed).

    Packings come from the cache of :func:`~warp_dem.scenes.build_drawdown` (the same keys); the
    missing ones are settled together as worlds of one model (:func:`settle_worlds`), each bitwise
    as it would settle alone, and stored.

    Args:
        configs: Sequence of :class:`~warp_dem.scenes.DrawdownConfig`, one per world; they must agree
            on :data:`SHARED_FIELDS` (else ``ValueError`` naming the field).
        laws: None (the default law, :func:`default_law`, in every world), one
            :class:`~warp_dem.ContactLaw` for every world, or a sequence with one law per config, at
            the study's particle scale (scaled per config for coarse graining). They must share the
            law structure (:func:`law_structure`); only the cohesion strength (CED [J/m^3] or
            ST [N/m]) may differ.
        device: Warp device ("cpu", "cuda:0"); None: Warp's default.
        precision: "float32" or "float64".
        sim_options: Extra keyword arguments for :class:`~warp_dem.Simulator` (as for
            :func:`~warp_dem.scenes.build_drawdown`; ``world_strength`` is set here).
        progress: Optional ``progress(sim)`` during settling and relaxation.
        log: Optional ``log(str)`` for status lines.

    Returns:
        A :class:`DrawdownBatch` at simulator time ``relax_time``, gates closed.
    """
    t_build = _time.perf_counter()
    configs = list(configs)
    if laws is None:
        laws = [default_law()] * len(configs)
    elif isinstance(laws, ContactLaw):
        laws = [laws] * len(configs)
    else:
        laws = list(laws)
    require(len(laws) == len(configs), "laws", f"{len(laws)} laws", f"None, one law or {len(configs)} laws")
    check_batch(configs, laws)
    require("world_strength" not in (sim_options or {}), "sim_options", "world_strength",
            "not set (the batch sets it per world)")

    packings = {}  # identical (config, law) -> one packing, settled or loaded once
    for cfg, law in zip(configs, laws):
        if (cfg, law) not in packings:
            packings[(cfg, law)] = settled_packing(cfg, law, device=device, precision=precision,
                                                   sim_options=sim_options, progress=progress, log=log, settle=False)
    pending = [key for key, w in packings.items() if w[5].get("pending")]
    if pending:
        try:
            settled = settle_worlds([(cfg, law, packings[(cfg, law)]) for cfg, law in pending], device=device,
                                    precision=precision, sim_options=sim_options, progress=progress, log=log)
        except SimulationUnstable as exc:  # name the batch's worlds whose packing failed
            failed = {pending[i] for i in getattr(exc, "failed_items", [])}
            exc.failed_worlds = [w for w, key in enumerate(zip(configs, laws)) if key in failed]
            raise
        packings.update(zip(pending, settled))
    worlds = [packings[(cfg, law)] for cfg, law in zip(configs, laws)]
    first = configs[0]
    upper_height = first.upper_height if first.upper_height is not None else max(w[2] for w in worlds)
    model, walls = _batch_model(configs, [w[0] for w in worlds], [w[1] for w in worlds], upper_height, device,
                                precision)

    run_laws = [cfg.scaled_law(law) for cfg, law in zip(configs, laws)]
    with settled_packing_checked(configs):
        sim = _batch_sim(model, run_laws, first, sim_options, scene_bounds(first, upper_height))
    if first.relax_time > 0:
        sim.step(math.ceil(first.relax_time / sim.dt), progress=progress)
    upper, lower = _regions(first, upper_height)
    return DrawdownBatch(configs=configs, laws=run_laws, model=sim.model, sim=sim, walls=walls, gate=walls["gate"],
                         upper=upper, lower=lower, upper_height=float(upper_height), world_slices=model.world_slices(),
                         packing_paths=[w[3] for w in worlds], from_cache=[w[4] for w in worlds],
                         settle_infos=[w[5] for w in worlds], build_wall_time=_time.perf_counter() - t_build)


# ---------------------------------------------------------------------------------------------- sweep runner

#: Defaults of the case fields the runner uses when a case leaves them unset (the study's best values).
CASE_DEFAULTS = {"ced": 18e5, "surface_tension": 1.8, "rolling_friction": 0.2}

_CONFIG_FIELDS = {f.name for f in dataclasses.fields(DrawdownConfig)}
_RUNNER_OPTIONS = ("precision", "area", "friction_includes_cohesion", "viscous", "rupture_cap")
#: Overrides only some contact models use: set for another model they would change nothing but the case id.
MODEL_ONLY_OVERRIDES = {"area": ("sjkr",), "viscous": ("elb",), "rupture_cap": ("elb",),
                        "liquid_fraction": ("elb",), "contact_angle_deg": ("elb",),
                        "friction_includes_cohesion": ("sjkr", "elb"), "cohesion_scaling": ("sjkr", "elb")}

#: Time series a runner result carries (the rest of derive_series stays out of the sweep store).
SERIES_KEYS = ("time", "mass_loss", "volume_loss", "deformation_index", "bulk_density_upper", "mass_upper",
               "mass_lower", "n_ca_all", "n_ca_upper", "n_ca_lower", "kinetic_energy", "bridge_number_all")


def case_scene(case):
    """The (DrawdownConfig, ContactLaw, precision) of a sweep case (:class:`warp_dem.sweep.Case`).

    Case fields: ``model`` (hertz, sjkr, elb), ``ced`` [J/m^3], ``surface_tension`` [N/m],
    ``rolling_friction`` [-] (unset: :data:`CASE_DEFAULTS`; mu_r = 0 turns rolling resistance off),
    ``preset`` (:data:`PRESETS`), ``seed``. Overrides: any :class:`DrawdownConfig` field (e.g.
    ``end_time`` [s], ``settle_law``, ``particle_count``, ``cache_dir``, ``liquid_fraction``,
    ``contact_angle_deg``), plus ``precision`` ("float32"/"float64"), ``area`` (SJKR),
    ``friction_includes_cohesion``, ``viscous`` and ``rupture_cap`` (ELB).

    Raises:
        ValueError: An unknown preset or override, or one the case's model does not use
            (:data:`MODEL_ONLY_OVERRIDES`, or a ``ced`` for another model than sjkr, a ``surface_tension`` for
            another than elb).
    """
    params = case.params
    unknown = [k for k in params if k not in _CONFIG_FIELDS and k not in _RUNNER_OPTIONS]
    if unknown:
        raise ValueError(f"override {unknown[0]!r} is neither a DrawdownConfig field nor a runner option; valid: "
                         f"{', '.join(sorted(_CONFIG_FIELDS))}, {', '.join(_RUNNER_OPTIONS)}")
    for name, models in MODEL_ONLY_OVERRIDES.items():
        if name in params and case.model not in models:
            raise ValueError(f"override {name!r} applies to model {' or '.join(models)} only (got model "
                             f"{case.model!r}): it would change nothing but the case id")
    for name, model in (("ced", "sjkr"), ("surface_tension", "elb")):
        if getattr(case, name, None) is not None and case.model != model:
            raise ValueError(f"{name}={getattr(case, name)!r} applies to model {model!r} only (got model "
                             f"{case.model!r}): the case would run without it and list it as run")
    require(case.preset in PRESETS, "preset", case.preset, f"one of {', '.join(PRESETS)}")
    mu_r = float(case.get("rolling_friction", CASE_DEFAULTS["rolling_friction"]))
    kw = dict(PRESETS[case.preset], seed=case.seed, rolling_friction=mu_r)
    kw.update({k: v for k, v in params.items() if k in _CONFIG_FIELDS})
    config = DrawdownConfig(**kw)
    _check_gross_time_step(config)
    rolling = mu_r > 0
    fic = _flag(params, "friction_includes_cohesion")
    if case.model == "sjkr":
        coh = SJKR(energy_density=float(case.get("ced", CASE_DEFAULTS["ced"])),
                   area=str(params.get("area", "intersection")))
    elif case.model == "elb":
        cap = params.get("rupture_cap", 1.1)
        coh = EasoBridge(surface_tension=float(case.get("surface_tension", CASE_DEFAULTS["surface_tension"])),
                         contact_angle=math.radians(config.contact_angle_deg), liquid_fraction=config.liquid_fraction,
                         viscous=_flag(params, "viscous"), rupture_cap=None if cap is None else float(cap))
    else:
        coh = None
    precision = str(params.get("precision", "float32"))
    require(precision in ("float32", "float64"), "precision", precision, "'float32' or 'float64'")
    if isinstance(coh, SJKR):
        _check_sjkr_bound(config, coh)
    return config, ContactLaw(rolling=rolling, cohesion=coh, friction_includes_cohesion=fic), precision


def _check_sjkr_bound(config, sjkr):
    """Refuse a CED above the simulator's SJKR bound (:func:`warp_dem.health.sjkr_strength_limit`) before any case
    runs: a probe of the scene's smallest and largest grain and one wall of its material (cohesive as the scene's)."""
    d_min, d_max = config.diameter_range
    probe = ModelBuilder()
    probe.add_particles([(0.0, 0.0, 0.0), (4.0 * d_max, 0.0, 0.0)], [0.5 * d_min, 0.5 * d_max],
                        config.particle_material())
    probe.add_plane((0.0, 0.0, -d_max), (0.0, 0.0, 1.0), config.wall_material(), cohesive=config.wall_cohesion)
    limit, _ = sjkr_strength_limit(probe.finalize(device="cpu", precision="float64"), sjkr.area)
    require(sjkr.energy_density < limit, "ced", sjkr.energy_density,
            f"< {limit:.4g} J/m^3 for this scene's grains and walls: above it the SJKR pull exceeds the Hertz push at "
            f"every overlap up to {SJKR_BOUND_OVERLAP:g} of the smaller radius, so touching contacts collapse")


def _check_gross_time_step(config):
    """Refuse a ``dt`` override above the simulator's Rayleigh limit, 0.65 D T_R of the smallest grain, before any
    case runs (the sweep's up-front check); its Hertz-contact limit, 0.36 D t_c at the scene's impact speed, can
    be lower still and refuses the rest when a case builds."""
    if config.dt is None:
        return
    radius = 0.5 * config.diameter_range[0]
    limit = timestep.rayleigh_limit(timestep.rayleigh_time(radius, config.density, config.young_modulus,
                                                          config.poisson_ratio), config.restitution)
    require(config.dt <= limit, "dt", config.dt,
            f"<= {limit:.3g} s, {timestep.RAYLEIGH_LIMIT:g} D T_R of the smallest grain (the simulator's Rayleigh "
            f"limit; its contact-time limit, {timestep.CONTACT_LIMIT:g} D t_c, is checked as each case builds)")


def case_values_used(case) -> dict:
    """The study parameters a case ran with, defaults filled in: ``rolling_friction_used`` [-] and, for
    its model, ``ced_used`` [J/m^3] or ``surface_tension_used`` [N/m] (before coarse-graining scaling)."""
    names = ["rolling_friction"] + {"sjkr": ["ced"], "elb": ["surface_tension"]}.get(case.model, [])
    return {f"{name}_used": float(case.get(name, CASE_DEFAULTS[name])) for name in names}


def _flag(params, name) -> bool:
    """A true/false override: a bool, 0/1, "true"/"false"/"1"/"0", or None for the default False
    (``bool("no")`` would read True)."""
    value = params.get(name)
    if value is None:
        return False
    words = {"true": True, "false": False, "1": True, "0": False}
    if isinstance(value, str) and value.strip().lower() in words:
        return words[value.strip().lower()]
    require(isinstance(value, (bool, int)) and value in (0, 1), name, value, "true or false (or 1 or 0)")
    return bool(value)


def _group_key(config, law, precision):
    shared = tuple(getattr(config, name) for name in SHARED_FIELDS)
    return shared, law_structure(law), precision


def _result_dict(res: BatchWorldResult, law, config, build_s, batch_wall_s, precision="float32") -> dict:
    out = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in res.summary.items()}
    out["particles"] = out.pop("particle_count")  # "particle_count" is a DrawdownConfig override column
    out.update(cohesion=law.cohesion_kind, cohesion_strength_scaled=law.cohesion.strength if law.cohesion else 0.0,
               coarse_graining=config.coarse_graining, build_wall_time_s=build_s, batch_wall_time_s=batch_wall_s)
    out["series"] = {k: np.asarray(res.series[k]) for k in SERIES_KEYS if k in res.series}
    # The final grains, so that a case's SA and AoR can be drawn and checked later (sweep_command.plot_case).
    # In the run's precision (float32 halves the store; a float64 case keeps its bits).
    dtype = NUMPY_TYPES[precision]
    out["series"].update(final_positions=np.asarray(res.positions, dtype=dtype),
                         final_velocities=np.asarray(res.velocities, dtype=dtype),
                         radii=np.asarray(res.radii, dtype=dtype))
    return out


def drawdown_runner(cases, device, sim_options=None, report=None) -> list:
    """Sweep runner (``runner(cases, device) -> list``, see :mod:`warp_dem.sweep`): cases as worlds of one model.
    ``sim_options``: as for :func:`build_drawdown_batch` (e.g. ``{"force_mode": "particle"}``). ``report``:
    optional ``report(text)`` (the sweep passes one), called with a line on each batch's progress every few
    seconds and whenever a world finishes (:class:`~warp_dem.scenes.batch_report.BatchReporter`).

    The cases are grouped by what a batch must share (geometry, time step, law structure,
    precision; see :func:`check_batch`); each group is one :func:`build_drawdown_batch` and one
    :meth:`DrawdownBatch.run`. See :func:`case_scene` for the case fields and overrides.

    Returns:
        Per case, in order: a dict with the summary scalars of :func:`drawdown_summary` and the run
        (particles, stop_reason, simulated_time_s, steps, wall times [s], the batch's rebuilds and force
        mode, ...) and ``series`` (time [s] from
        gate opening, mass_loss, volume_loss, ... as arrays); or the exception of a case whose
        configuration is invalid or whose run failed. A group whose batch fails does not touch the other
        groups' results: a world that goes unstable while settling or running gets its exception and the
        group's other cases run again as one batch; any other failure of a group runs its cases again one at a
        time, so that only the case at fault gets an exception.
    """
    out: list = [None] * len(cases)
    groups: dict = {}
    for i, case in enumerate(cases):
        try:
            config, law, precision = case_scene(case)
        except (ValueError, TypeError) as exc:
            out[i] = exc
            continue
        groups.setdefault(_group_key(config, law, precision), []).append((i, config, law))
    for g, ((_, _, precision), members) in enumerate(groups.items()):
        worlds = f"{len(members)} world" + ("s" if len(members) != 1 else "")
        reporter = BatchReporter(report, f"batch {g + 1}/{len(groups)} ({worlds})", len(members))
        t0 = _time.perf_counter()
        try:
            batch = build_drawdown_batch([m[1] for m in members], [m[2] for m in members], device=device,
                                         precision=precision, sim_options=sim_options, progress=reporter.building,
                                         log=reporter.build_log)
            build_s = _time.perf_counter() - t0
            reporter.start(batch)
            results = batch.run(progress=reporter.running, log=reporter.world_finished)
        except Exception as exc:  # this group only: the groups already run keep their results
            _recover_group(exc, cases, [m[0] for m in members], out, device, sim_options, report)
            continue
        batch_s = _time.perf_counter() - t0
        for (i, config, _), res in zip(members, results):
            out[i] = _result_dict(res, batch.laws[res.world], config, build_s, batch_s, precision)
            out[i].update(case_values_used(cases[i]))
            out[i]["precision"] = precision
            # Rebuilds of the batch's model (shared by its worlds, so not a per-world result), and the force
            # mode it ran ("auto" picks by the batch's size; every mode gives the same bits).
            out[i]["batch_rebuilds"] = int(batch.sim.rebuild_count)
            out[i]["force_mode"] = batch.sim.force_mode
            out[i]["fast_math"] = batch.sim.fast_math
    return out


def _recover_group(exc, cases, indices, out, device, sim_options, report):
    """A group's batch raised ``exc``: fill ``out[i]`` for its cases ``indices``. A lone case gets ``exc``; worlds
    that went unstable (``exc.failed_worlds`` or ``exc.world``) get ``exc`` and the group's others run again as
    one batch; any other failure runs the group's cases again one at a time, so that only the case at fault is
    recorded as failed."""
    if len(indices) == 1:
        out[indices[0]] = exc
        return
    failed = set()
    if isinstance(exc, SimulationUnstable):
        worlds = getattr(exc, "failed_worlds", [exc.world])  # the batch's worlds (settling sets its own)
        failed = {w for w in worlds if 0 <= w < len(indices)}
    if failed:
        for w in failed:
            out[indices[w]] = exc
        rest = [i for w, i in enumerate(indices) if w not in failed]
        again = drawdown_runner([cases[i] for i in rest], device, sim_options, report) if rest else []
    else:
        rest = indices
        again = [res for i in rest for res in drawdown_runner([cases[i]], device, sim_options, report)]
    for i, res in zip(rest, again):
        out[i] = res


drawdown_runner.batch_size = 64  # cases per call: one GPU job for the study's sweep (66 cases: two calls)


# warp-dem sweep checks every case still to run with this before any runs: case_scene raises ValueError for a case
# the runner cannot build (unknown preset or override, a bad value), and runs nothing.
drawdown_runner.check_case = case_scene


def drawdown_runner_fast_math(cases, device, report=None) -> list:
    """:func:`drawdown_runner` with ``Simulator(fast_math=True)``: CUDA's approximate division, roots and
    transcendentals in the step (``warp-dem sweep --fast-math``; the CPU ignores it). Each row records it."""
    return drawdown_runner(cases, device, {"fast_math": True}, report=report)


drawdown_runner_fast_math.batch_size = drawdown_runner.batch_size
drawdown_runner_fast_math.check_case = case_scene


__all__ = ["SHARED_FIELDS", "BatchWorldResult", "DrawdownBatch", "build_drawdown_batch", "case_scene", "check_batch",
           "drawdown_runner", "drawdown_runner_fast_math", "drawdown_summary", "kinetic_energy", "law_structure",
           "run_drawdown_case", "settle_worlds"]
