"""Simulator: detect (when the skin is exceeded) -> forces -> integrate, on one device.

The stepping loop never synchronises with the host inside an interval of ``check_interval``
steps: rebuilds are conditional on a device flag (``wp.capture_if``) and on CUDA each interval
runs as one CUDA graph. After each interval one small status array is read to catch capacity
overflow (buffers grow ahead of need; an overflow within one interval raises CapacityError) and failed
health checks.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
import weakref

import numpy as np
import warp as wp

from . import checkpoint as _checkpoint
from . import timestep as _timestep
from .contacts import ContactBuffers
from .errors import CapacityError, SimulationUnstable, is_finite, is_real, is_whole, require, warn_unless
from .health import (
    DEFAULT_ENERGY_FACTOR,
    DEFAULT_INITIAL_OVERLAP_LIMIT,
    DEFAULT_OVERLAP_LIMIT,
    FAIL_BOUNDS,
    HealthMonitor,
    check_initial_overlaps,
    check_sjkr_strength,
)
from .kernels.balance import BUCKETS as ORDER_BUCKETS
from .kernels.balance import tile_count, write_particle_order
from .kernels.cells import CellList, ExclusiveScan
from .kernels.detection import (
    CARRY_LANES,
    LIST_ROWS,
    STATUS_HEALTH,
    STATUS_HEALTH_STEP,
    STATUS_OVERFLOW_STEP,
    STATUS_PAIR_NEEDED,
    STATUS_PAIR_OVERFLOW,
    STATUS_PAIR_PEAK,
    STATUS_REBUILDS,
    STATUS_SIZE,
    STATUS_WALL_OVERFLOW,
    make_detection_kernels,
)
from .kernels.forces import block_register_limit, make_force_kernels
from .kernels.integrate import make_integrators
from .laws import ContactLaw, EasoBridge, bridge_volume, rupture_distance
from .model import MODEL_PARTICLE_ARRAYS, NUMPY_TYPES, Model
from .ordering import world_spatial_order

EVENT_FORMED = 0
EVENT_RUPTURED = 1

#: Simulator(force_mode=...): how the force kernels map threads to work (see the Simulator's docstring).
FORCE_MODES = ("particle", "contact", "balanced", "pair")
#: Simulator(force_mode="auto"): the contact mode below this many particles, the particle mode (block 64)
#: from it on. Measured at the two ends only (H200, ELB, session 7): at 27,000 the contact mode is 1.6x the
#: particle mode's speed, at 1M 0.68x; a 64-world batch (1.73M) took 8.5% less time in the particle mode.
AUTO_PARTICLE_MODE_FROM = 262_144


#: The neighbour search's register cap that Simulator(search_max_registers="auto") applies: below
#: AUTO_PARTICLE_MODE_FROM particles, from it on. Uncapped it takes 69 with ELB in float32 (90 in the tree
#: measured, b14827c), and fewer lets more of its threads wait on their loads at once. Measured on the
#: flowing drawdown (H200, session 9, µs for the two search launches of a rebuild): at 27,000 particles 427
#: uncapped, 340 at 40, 318 at 48, 299 at 56, 298 at 64, 351 at 72; in a 64-world batch (1.73M) 30,694
#: uncapped, 16,461 at 40, 17,177 at 48, 18,185 at 56.
SEARCH_REGISTERS_AUTO = (56, 40)

#: Simulator(search_stage_width=...)'s default: neighbours per particle the search's counting pass keeps, so
#: that its fill pass copies them instead of scanning the cells a second time. A flowing paper-scale drawdown
#: lists 9.0 a particle, at most 22 (1.3% above 16); a particle with more than the width is scanned twice. On an
#: H100 (benchmarks/RESULTS.md, session 25) 24 made its search 8% faster (227 -> 209 us a rebuild at 27,000
#: particles, the lists equal; 16 was slower, 290 us, 32 the same as 24) and changed nothing measurable in the
#: 64-world batch (its search at the cap of 40 registers 12.28 -> 12.20 ms, the batch to 0.05 s 15.0 s both).
SEARCH_STAGE_WIDTH = 24


def resolve_search_registers(search_max_registers, particle_count, precision="float32"):
    """The search's register cap that ``search_max_registers`` names for ``particle_count`` particles:
    ``"auto"`` caps only in float32 (where it was measured; float64 values take two registers each)."""
    if search_max_registers != "auto":
        return search_max_registers
    if precision != "float32":
        return None
    return SEARCH_REGISTERS_AUTO[particle_count >= AUTO_PARTICLE_MODE_FROM]


#: What Simulator(force_mode=...) accepts.
FORCE_MODE_CHOICES = (*FORCE_MODES, "auto")


def resolve_force_mode(force_mode, particle_count, force_block_dim=None):
    """The (force mode, force-kernel block size) that ``force_mode`` names for ``particle_count``
    particles: ``"auto"`` picks by :data:`AUTO_PARTICLE_MODE_FROM`; any other mode is returned as is."""
    if force_mode != "auto":
        return force_mode, force_block_dim
    if particle_count >= AUTO_PARTICLE_MODE_FROM:
        return "particle", 64 if force_block_dim is None else force_block_dim
    return "contact", force_block_dim


#: The force modes that evaluate contacts into per-slot buffers, then sum them per particle.
SLOT_MODES = ("contact", "pair")


class Sampler:
    """A device callback run every ``every`` steps inside the stepping loop (no host sync)."""

    def __init__(self, callback, every):
        require(callable(callback), "callback", callback, "a callable (device launches only)")
        require(is_real(every) and every >= 1 and every == int(every), "every", every, "an integer >= 1 step")
        self.callback = callback
        self.every = int(every)


class Simulator:
    """Advances a :class:`Model` under a :class:`ContactLaw`.

    Args:
        model: The scene (from :meth:`ModelBuilder.finalize`).
        law: Contact law.
        dt: Time step [s], > 0.
        gravity: Gravitational acceleration [m/s^2], 3-vector (z is vertical).
        skin: Verlet skin [m]: neighbours are listed up to cutoff + skin (the cutoff: contact, or for a
            pair with a liquid bridge its rupture distance) and the list is rebuilt when any particle (or
            wall) has moved more than skin/2. Default 0.2 x mean radius.
        check_interval: Steps between host status checks (one CUDA graph per interval).
        pair_capacity: Initial directed-contact capacity (default 8 per particle); the buffers grow to twice
            the need at construction and whenever they are 3/4 full between intervals.
        wall_slots: Wall contacts per particle (default 6).
        world_strength: Per-world cohesion strength, shape [world_count]: CED [J/m^3] for SJKR,
            ST [N/m] for ELB. Default: the law's value in every world. An SJKR CED that leaves a world's
            contacts no equilibrium within min(overlap_limit, 0.5) of the smaller radius is refused
            (``ValueError``; :func:`warp_dem.health.sjkr_strength_limit`), the law's own value too.
        use_graphs: Capture intervals as CUDA graphs on CUDA devices (default True).
        force_mode: ``"particle"`` (default): one thread per particle gathers all its pair contacts,
            after a launch over the particles at a wall sums their wall contacts (the gather without the
            wall loop needs 77 registers instead of 102: 2.12e9 against 1.95e9 particle-steps/s at 1M on
            an H200).
            ``"contact"``: one launch with a thread per particle at a wall (its wall contacts) and one
            per directed contact (it evaluates the contact), then one thread per particle adds its slots
            in list order to its wall sums, applies the step's second half kick and, inside an interval,
            the next step's kick and drift (two kernels a step) — bitwise the same forces, more threads
            in flight, 32 B more per contact slot (float32). It is the mode of small scenes, where a
            launch fills the GPU only partly: on an H200 the flowing paper-scale drawdown's step took
            47.0 us against twice that in the particle mode (the gather's warps wait for their busiest
            thread in a polydisperse packing; 41 us since session 8) and a 27,000-sphere lattice's 32.6
            against 51.6 us; at 1M the particle mode is 1.5x faster (benchmarks/RESULTS.md, session 7).
            ``"balanced"``: the default's gather, with the particles of each tile of 256 regrouped by
            listed-pair count after every rebuild, so a warp's threads have about the same work
            (:mod:`warp_dem.kernels.balance`) — bitwise the same forces, 5 B more per particle; 14%
            faster than the default on the flowing drawdown, slower than the contact mode.
            ``"pair"``: the contact mode with each pair evaluated once, by the slot in its lower-index
            particle's list, which also fills the pair's slot in the other list (found by binary
            search after each rebuild) — bitwise the same forces, half the contact arithmetic and
            gathers, 8 B more per contact slot than the contact mode; 1.5x faster force evaluation
            than the contact mode on the CPU (one thread), but slower on a GPU, where its mirror writes
            are scattered stores (H200: 75.8 against 62.0 us per flowing-drawdown step, 926 against 663
            us at 1M particles).
            ``"auto"``: the contact mode below :data:`AUTO_PARTICLE_MODE_FROM` particles (262,144), the
            particle mode at block 64 (unless ``force_block_dim`` says otherwise) from there on; the
            drawdown scenes and their batches use it. ``force_mode`` then holds the mode chosen.
        force_block_dim: Threads per block of the force kernels, a multiple of 32 in [32, 1024], or
            None (default: Warp's 256). Each thread's arithmetic is unchanged, so the forces are bitwise
            the same. 64 makes the particle mode 2-4% faster at 1M particles on an H200 (471.5 against
            480.6 us per ELB step); it changes nothing at 27,000 (nor does 64 for the contact mode's sum
            pass alone: benchmarks/RESULTS.md, session 11).
        force_max_registers: Registers per thread the force kernels may use on CUDA, an integer in
            [32, 255], or None (default: the compiler's choice, 77 for the ELB + rolling gather, except
            the slot modes' pair pass in float32, capped at 80: it carries the wall contacts and would
            take 86, leaving a third fewer warps resident; above 256 threads a block every force kernel is
            capped at what the block holds, 64 registers at 1024, or it might not launch). A lower cap lets
            more warps run at once but may spill to local memory (H200, ELB at 1M particles, block 64: 72
            registers 2% slower, 64
            registers 11% slower; before the walls left the gather, at 102 registers, 80 was 5% faster
            on an H100); the arithmetic, and so every bit of the results, is unchanged.
        search_max_registers: Registers per thread the neighbour search may use on CUDA: an integer
            in [32, 255], None (the compiler's choice, 69 for ELB in float32), or ``"auto"`` (default: in
            float32 56 below :data:`AUTO_PARTICLE_MODE_FROM` particles, 40 from there on,
            :data:`SEARCH_REGISTERS_AUTO`: a rebuild's search 30% faster at 27,000 particles and 46% in a
            64-world batch on an H200; in float64 no cap).
            The lists, and so every bit of the results, are unchanged.
        search_stage_width: Neighbours per particle that a rebuild's counting pass keeps, an integer in
            [0, 1024] (default :data:`SEARCH_STAGE_WIDTH`, 24; 0: the cells are scanned twice, count and
            fill): its fill pass then copies them instead of scanning the cells
            again, for every particle with at most that many (24 covers a drawdown's). They are kept in the
            scratch half of the contact history (no memory of its own), so the width is at most what that holds
            a particle: 24 at the default capacity of 8 contacts a particle in float32. The lists and the
            trajectories are bitwise unchanged; only the history arrays past the lists' end (unused, but saved
            whole in checkpoints) hold zeros where the stage was instead of older values.
        fast_math: Compile the step's force and integration kernels on CUDA with approximate division,
            square root, exp, log and pow, and subnormals flushed to zero (``True``), instead of IEEE-rounded
            ones (``False``, the default). Still no floating-point contraction, so the force modes and the
            fused step boundaries keep their bitwise agreement on the device, and a run is still
            reproducible on one device; but its bits differ from the default's (each such operation within
            a few ulp) and so from the CPU's, which ignores the option. For speed where exact agreement with
            the CPU does not matter: on an H100 the paper-scale drawdown steps in 7.4 s instead of 9.0 and
            a 64-world batch in 85 s instead of 113; at 1M particles the particle mode gains nothing
            (benchmarks/RESULTS.md, session 10).
        reorder_interval: Steps between spatial re-sorts of the particles (:meth:`reorder`): 0 (default, never)
            or a multiple of ``check_interval``. A flowing scene scatters the Z-order its packing was stored
            in (a quick-preset drawdown's neighbour gathers touch 0.109 cache sectors a neighbour at gate
            opening, 0.168 after 1 s; random order 0.59), and once the state outgrows the L2 cache every
            sector is a DRAM read.
            The re-sort falls on the multiples of ``reorder_interval`` (the intervals are cut there). A world
            re-sorts at the same steps and into the same order alone and in a batch where the origin and the
            cell are the same in both: with ``bounds`` and ``reorder_cell_size`` given, as the drawdown scenes
            do (by default both come from the whole model). Re-sorting changes the order in which each
            particle's contacts are summed, so the bits differ from a run without it (not the physics).
        reorder_cell_size: Z-order cell edge [m] of the re-sort, > 0; default the largest diameter. The order
            is taken from the lower corner of ``bounds`` (else of the initial positions).
        health_interval: Steps between device health checks (non-finite state, overlaps,
            bounds, energy; see :mod:`warp_dem.health`), >= 1; default ``check_interval``;
            0 disables them. Checks run inside the captured interval, with no host sync; a
            failure is reported at the end of the interval in which it was detected.
        overlap_limit: Largest overlap during the run, as a ratio of the smaller radius of the
            pair (walls: of the particle radius) [-], > 0 (default 0.5).
        energy_factor: Allowed energy gain without a source, in multiples of the energy budget
            [-], > 0 (default 2); None disables the energy check (use it when walls do sustained
            work, e.g. a piston).
        bounds: ``(lo, hi)`` corners [m] of the box the particle centres must stay in, or None.
        initial_overlap_limit: Largest overlap of the initial packing, as a ratio of the smaller
            radius [-], >= 0 (default 0.05; 0 allows none); deeper overlaps or coincident centres raise
            ``ValueError`` here, before they explode. None disables the check.
        failure_checkpoint: Path [str or os.PathLike] of the checkpoint written when a health
            check fails: the latest interval start that a health check passed (with it set, an
            interval that starts off the checks' grid ends on a check; the initial or loaded state
            counts as checked), loadable with :meth:`Simulator.load` (for instance with a smaller
            ``dt``). Keeping it costs one device copy of the state per interval. None: no checkpoint.
        time_step_check: ``"refuse"`` (default): ``ValueError`` when dt exceeds the stability limit
            D min(0.65 T_R, 0.36 t_c) (D: the dashpot's factor at the lowest restitution; with the viscous bridge
            also half its dashpot's 2 m*/c) and a warning above min(0.3 T_R, t_c/10) (see
            :mod:`warp_dem.timestep`); ``"warn"``: warn in both cases; ``"off"``: no check.
        impact_speed: Relative impact speed [m/s] for the Hertz contact-time criterion, > 0;
            default: :func:`warp_dem.timestep.estimate_impact_speed` (twice the fastest of the
            initial speeds plus the free fall over the scene height, the walls, and 1 m/s).

    Attributes:
        on_failure: Callables ``callback(sim, error)`` run before a :class:`SimulationUnstable`
            is raised (after the failure checkpoint is written): flush recorders here.
        monitors: Host callables ``monitor(sim)`` run after every interval.
        failure_checkpoint: See Args (may be set after construction).
    """

    def __init__(self, model: Model, law: ContactLaw, dt: float, gravity=(0.0, 0.0, -9.81), *, skin=None,
                 check_interval=50, pair_capacity=None, wall_slots=6, world_strength=None, use_graphs=True,
                 force_mode="particle", force_block_dim=None, force_max_registers=None, search_max_registers="auto",
                 search_stage_width=SEARCH_STAGE_WIDTH, fast_math=False, reorder_interval=0, reorder_cell_size=None,
                 health_interval=None, overlap_limit=DEFAULT_OVERLAP_LIMIT, energy_factor=DEFAULT_ENERGY_FACTOR,
                 bounds=None, initial_overlap_limit=DEFAULT_INITIAL_OVERLAP_LIMIT, failure_checkpoint=None,
                 time_step_check="refuse", impact_speed=None):
        require(isinstance(model, Model), "model", type(model).__name__, "a warp_dem.Model")
        require(isinstance(law, ContactLaw), "law", type(law).__name__, "a warp_dem.ContactLaw")
        require(is_finite(dt) and dt > 0, "dt", dt, "a finite number > 0 s")
        try:
            g = np.array(gravity, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            g = np.full(1, np.nan)
        require(g.shape == (3,) and np.all(np.isfinite(g)), "gravity", gravity, "a finite 3-vector [m/s^2]")
        warn_unless(float(np.linalg.norm(g)) <= 1000.0, "gravity", gravity, "|g| <= 1000 m/s^2",
                    "gravity is in m/s^2 (Earth: 9.81; 9810 is mm/s^2)", stacklevel=3)
        require(_is_int(check_interval) and check_interval >= 1, "check_interval", check_interval,
                "an integer >= 1 step")
        require(_is_int(wall_slots) and wall_slots >= 1, "wall_slots", wall_slots, "an integer >= 1")
        require(pair_capacity is None or (_is_int(pair_capacity) and pair_capacity >= 1), "pair_capacity",
                pair_capacity, "None or an integer >= 1")
        require(skin is None or (is_finite(skin) and skin > 0), "skin", skin, "None or > 0 m")
        require(health_interval is None or (_is_int(health_interval) and health_interval >= 0), "health_interval",
                health_interval, "None or an integer >= 0 steps (0 disables)")
        # inf would turn a check off silently: None does that where it may be off
        require(is_finite(overlap_limit) and overlap_limit > 0, "overlap_limit", overlap_limit,
                "finite and > 0 (ratio of the smaller radius)")
        require(energy_factor is None or (is_finite(energy_factor) and energy_factor > 0), "energy_factor",
                energy_factor, "None (no energy check) or finite and > 0")
        require(initial_overlap_limit is None or (is_finite(initial_overlap_limit) and initial_overlap_limit >= 0),
                "initial_overlap_limit", initial_overlap_limit,
                "None (no check) or finite and >= 0 (ratio of the smaller radius)")
        require(time_step_check in ("refuse", "warn", "off"), "time_step_check", time_step_check,
                "'refuse', 'warn' or 'off'")
        require(impact_speed is None or (is_finite(impact_speed) and impact_speed > 0),
                "impact_speed", impact_speed, "None or a finite number > 0 m/s")
        require(_is_int(reorder_interval) and reorder_interval >= 0 and reorder_interval % check_interval == 0,
                "reorder_interval", reorder_interval,
                f"0 (never) or a multiple of check_interval={check_interval} steps (re-sorts fall on interval ends, "
                "so monitors and frame writers keep their spacing)")
        require(reorder_cell_size is None or (is_finite(reorder_cell_size)
                                              and reorder_cell_size > 0), "reorder_cell_size", reorder_cell_size,
                "None or a finite number > 0 m")
        bounds = _check_bounds(bounds)
        require(failure_checkpoint is None or (isinstance(failure_checkpoint, (str, os.PathLike)) and os.path.isdir(
            os.path.dirname(os.path.abspath(failure_checkpoint))) and not os.path.isdir(failure_checkpoint)),
            "failure_checkpoint", failure_checkpoint, "None or a file path in an existing directory (not a directory)")
        # Another simulator's re-sorted copy (a scene's ``model`` after a re-sort) holds its per-particle device
        # arrays in that simulator's order: back into the model's, which this simulator's state starts in.
        model = model.in_model_order()
        self.model = model
        self.reorder_interval = int(reorder_interval)
        self.reorder_cell_size = float(2.0 * model.radius_host.max() if reorder_cell_size is None
                                       else reorder_cell_size)
        #: Original (model) index of the particle at each device index, shape [N] int64 (see :meth:`reorder`).
        self.particle_index = np.arange(model.particle_count)
        self._device_index = None  # inverse of particle_index (None while it is the identity)
        self._owns_model_arrays = False
        if self.reorder_interval > 0:
            self._own_model_arrays()
        self.law = law
        self.dt = float(dt)
        self.gravity = g
        self.device = model.device
        self.check_interval = int(check_interval)
        self.health_interval = self.check_interval if health_interval is None else int(health_interval)
        self.bounds = bounds
        self.initial_overlap_limit = initial_overlap_limit
        self.time_step_check = time_step_check
        self.impact_speed = None if impact_speed is None else float(impact_speed)
        self.failure_checkpoint = failure_checkpoint
        self.on_failure = []  # callback(sim, error) before SimulationUnstable is raised
        self._registered = {}  # name -> object with state_arrays() (see register_state)
        self._pending_state = {}  # registered-object state read from a checkpoint, waiting for register_state
        self._pending_warned = False  # step() has said that some of it is unclaimed
        self._expected_state = weakref.WeakSet()  # objects whose state belongs in checkpoints (expect_state)
        self.checkpoint_meta = {}  # user metadata of the checkpoint this simulator was loaded from
        self.checkpoint_extra = {}  # extra arrays of that checkpoint
        self._good = None  # device copy of the last healthy state (with failure_checkpoint)
        self._good_step = 0
        self._check_time_step()
        require(isinstance(use_graphs, (bool, np.bool_)), "use_graphs", use_graphs, "True or False")
        self.use_graphs = bool(use_graphs) and self.device.is_cuda
        require(force_mode in FORCE_MODE_CHOICES, "force_mode", force_mode,
                " or ".join(map(repr, FORCE_MODE_CHOICES)))
        require(force_block_dim is None or (_is_int(force_block_dim) and 32 <= force_block_dim <= 1024
                                            and force_block_dim % 32 == 0), "force_block_dim", force_block_dim,
                "None or a multiple of 32 in [32, 1024] threads")
        force_mode, force_block_dim = resolve_force_mode(force_mode, model.particle_count, force_block_dim)
        self.force_mode = force_mode
        self.force_block_dim = None if force_block_dim is None else int(force_block_dim)
        require(force_max_registers is None or (_is_int(force_max_registers) and 32 <= force_max_registers <= 255),
                "force_max_registers", force_max_registers, "None or an integer in [32, 255]")
        self.force_max_registers = None if force_max_registers is None else int(force_max_registers)
        require(search_max_registers is None or search_max_registers == "auto"
                or (_is_int(search_max_registers) and 32 <= search_max_registers <= 255),
                "search_max_registers", search_max_registers, "'auto', None or an integer in [32, 255]")
        search_max_registers = resolve_search_registers(search_max_registers, model.particle_count, model.precision)
        self.search_max_registers = None if search_max_registers is None else int(search_max_registers)
        require(_is_int(search_stage_width) and 0 <= search_stage_width <= 1024, "search_stage_width",
                search_stage_width, "an integer in [0, 1024] neighbours per particle (0: the search scans twice)")
        self.search_stage_width = int(search_stage_width)
        require(isinstance(fast_math, (bool, np.bool_)), "fast_math", fast_math, "True or False")
        self.fast_math = bool(fast_math)
        threads = 256 if self.force_block_dim is None else self.force_block_dim
        require(self.force_max_registers is None or threads * self.force_max_registers <= 65536,
                "force_max_registers", force_max_registers,
                f"at most {65536 // threads} with {threads} threads per block (CUDA's 65,536 registers a block)")
        self.step_count = 0
        self.samplers: list[Sampler] = []
        self.monitors = []  # host callables run after every interval: monitor(sim)
        self._graphs = {}
        n = model.particle_count
        scalar = model.scalar
        vec3 = model.vec3
        np_t = NUMPY_TYPES[model.precision]
        self._scalar = scalar
        self._vec3 = vec3
        dev = self.device
        r = model.radius_host

        if skin is None:
            skin = 0.2 * float(np.mean(r))
        self.skin = float(skin)

        # Cohesion inputs.
        coh = law.cohesion
        self.cap_factor = 1.1
        self.viscosity = 0.0
        liquid = np.zeros(1)
        theta = np.zeros(1)
        wall_theta = np.zeros(max(model.wall_count, 1))
        max_reach = 0.0
        if isinstance(coh, EasoBridge):
            f = np.array([m.liquid_fraction if m.liquid_fraction is not None else coh.liquid_fraction
                          for m in model.materials])
            th = np.array([m.contact_angle if m.contact_angle is not None else coh.contact_angle
                           for m in model.materials])
            liquid = f[model.material_host] * (4.0 / 3.0) * math.pi * r**3
            theta = th[model.material_host]
            wall_theta = np.array([th[w.material] for w in model.walls] or [coh.contact_angle])
            self.cap_factor = coh.rupture_cap if coh.rupture_cap is not None else 1.1
            self.viscosity = coh.viscosity
            k = int(np.argmax(r))
            if np.ptp(f[model.material_host]) == 0.0:
                # One liquid fraction: a pair's bridge volume is largest for two largest particles.
                v_max = bridge_volume(r[k], r[k], float(liquid.max()), float(liquid.max()))
            else:
                # Several: a small wet particle gives up to half its liquid to a large neighbour
                # (phi -> 0.5), so only V_LB <= 0.5 (V_i + V_j) <= max V_liq bounds every pair.
                v_max = float(liquid.max())
            max_reach = rupture_distance(v_max, float(theta.max()), r[k], r[k], coh.rupture_cap)
        strength = np.full(model.world_count, coh.strength if coh is not None else 0.0)
        if world_strength is not None:
            ws = np.array(world_strength, dtype=np.float64).reshape(-1)
            require(ws.shape == (model.world_count,) and np.all(np.isfinite(ws)) and np.all(ws >= 0),
                    "world_strength", world_strength, f"{model.world_count} finite values >= 0")
            require(coh is not None or not np.any(ws), "world_strength", world_strength,
                    "None (or zeros) for a law without cohesion: there is no CED or ST to set per world")
            strength = ws
        check_sjkr_strength(model, law, strength, overlap_limit, per_world=world_strength is not None)
        self.max_reach = float(max_reach)
        # Bound for the list kernel's cheap reject: a relative margin covers the rounding of the
        # per-pair reach in the kernel's precision.
        self.max_reach_bound = self.max_reach * (1.0 + 1e-4)
        self.max_radius = float(r.max())
        # The cell edge: the widest pair the cell scan lists (kernels/detection.py touch_cutoff; the scan reads its
        # cutoff from this edge); bridged pairs beyond come from the old lists (ELB: 2 r + 1.01 skin, not 2 r +
        # reach + skin).
        scan_reach = min(1.01 * self.skin, self.max_reach_bound + self.skin) if law.has_bridges else self.skin
        self.query_radius = 2.0 * self.max_radius + scan_reach
        self.particle_liquid = wp.array(liquid.astype(np_t), dtype=scalar, device=dev)
        self.particle_theta = wp.array(theta.astype(np_t), dtype=scalar, device=dev)
        self.wall_theta = wp.array(wall_theta.astype(np_t), dtype=scalar, device=dev)
        self.world_strength = wp.array(strength.astype(np_t), dtype=scalar, device=dev)

        # State.
        self.x = wp.array(model.initial_positions.astype(np_t), dtype=vec3, device=dev)
        self.v = wp.array(model.initial_velocities.astype(np_t), dtype=vec3, device=dev)
        self.w = wp.array(model.initial_angular_velocities.astype(np_t), dtype=vec3, device=dev)
        self.force = wp.zeros(n, dtype=vec3, device=dev)
        self.torque = wp.zeros(n, dtype=vec3, device=dev)
        self.x_ref = wp.zeros(n, dtype=vec3, device=dev)
        # Compensated-summation remainder of the float32 position update (unused in float64).
        self.x_carry = wp.zeros(n if model.precision == "float32" else 1, dtype=vec3, device=dev)
        walls = max(model.wall_count, 1)
        wall_v = np.array([w.velocity for w in model.walls] or [np.zeros(3)])
        self.wall_velocity = wp.array(wall_v.astype(np_t), dtype=vec3, device=dev)
        self.wall_offset = wp.zeros(walls, dtype=vec3, device=dev)
        self.wall_offset_ref = wp.zeros(walls, dtype=vec3, device=dev)
        self.touch_count = wp.zeros(n, dtype=wp.int32, device=dev)
        self.bridge_count = wp.zeros(n, dtype=wp.int32, device=dev)
        self.force_sum = wp.zeros(n, dtype=scalar, device=dev)
        self.bridge_events = wp.zeros(2, dtype=wp.int32, device=dev)
        self.status = wp.zeros(STATUS_SIZE, dtype=wp.int32, device=dev)
        self.rebuild_flag = wp.ones(1, dtype=wp.int32, device=dev)
        self.step_counter = wp.zeros(1, dtype=wp.int32, device=dev)
        # A flag a world (freeze_world); empty for a model of one world, whose kernels never test it.
        freezable = model.world_count > 1
        self.world_frozen = wp.zeros(model.world_count if freezable else 0, dtype=wp.int32, device=dev)
        self.contacts = ContactBuffers(n, pair_capacity or 8 * n, wall_slots, vec3, rolling=law.rolling,
                                       bridges=law.has_bridges, device=dev, slot_buffers=force_mode in SLOT_MODES,
                                       pair_slots=force_mode == "pair", walls=model.wall_count > 0)
        self._pair_count = wp.zeros(n if force_mode == "pair" else 0, dtype=wp.int32, device=dev)
        self._pair_offset = wp.zeros(n if force_mode == "pair" else 0, dtype=wp.int32, device=dev)
        self._pair_scan = ExclusiveScan(n, dev) if force_mode == "pair" else None
        balanced = force_mode == "balanced"
        self.particle_order = wp.zeros(n if balanced else 0, dtype=wp.int32, device=dev)  # empty: thread = particle
        self._order_histogram = wp.zeros(tile_count(n) * ORDER_BUCKETS if balanced else 1, dtype=wp.int32, device=dev)
        self.cells = CellList(n, self.query_radius, scalar, dev)
        # The neighbour search's per-row counts and offsets (LIST_ROWS threads per particle).
        self._row_count = wp.zeros(n * LIST_ROWS, dtype=wp.int32, device=dev)
        self._row_offset = wp.zeros(n * LIST_ROWS, dtype=wp.int32, device=dev)
        self.pair_scan = ExclusiveScan(n * LIST_ROWS, dev)
        self._stage = (None, None)  # ((address, length) of the scratch spring memory it views, the view): _search_stage

        key = law.kernel_key()
        # The block size shapes the kernels only where it limits their registers (above 256 threads).
        block = self.force_block_dim if block_register_limit(self.force_block_dim) is not None else None
        self._force_kernels = make_force_kernels(scalar, key, self.force_max_registers, model.wall_kinds, block,
                                                 self.fast_math, freezable)
        self._list_kernel, self._finish_lists, self._carry_kernel, self._wall_kernel = make_detection_kernels(
            scalar, key, model.wall_kinds, self.search_max_registers, self.search_stage_width > 0, freezable)
        self._kick_drift, self._kick = make_integrators(scalar, self.fast_math, freezable)
        self._last_status = np.zeros(STATUS_SIZE, dtype=np.int32)

        self._rebuild()
        self._check_status(first=True)  # grows the lists before any contact history exists
        # Forces at t = 0 for the first half kick. dt = 0: evaluating them must not advance the
        # tangential and rolling springs (s(0) = 0 for every contact), otherwise every initial
        # contact would carry one extra v_t dt increment.
        self._compute_forces(dt=0.0)

        # Health: the initial packing is checked here (deep overlaps, coincident centres), then on
        # device every health_interval steps.
        self.health = HealthMonitor(self, overlap_limit=overlap_limit, energy_factor=energy_factor, bounds=bounds)
        ratio, partner, code, sums = self.health.measure()
        check_initial_overlaps(self, ratio, partner, initial_overlap_limit)
        outside = np.flatnonzero(code & FAIL_BOUNDS)
        require(outside.size == 0, "bounds", bounds,
                f"a box holding every initial particle centre (particle {outside[:1].tolist()} is outside)")
        self.health.initialise(sums)
        if self.health_interval > 0:
            self.add_sampler(self.health.launch, every=self.health_interval)

    # ------------------------------------------------------------------ physics steps
    @property
    def time(self) -> float:
        """Simulated time [s] (step count x dt)."""
        return self.step_count * self.dt

    def _rebuild(self):
        m, c = self.model, self.contacts
        n = m.particle_count
        cells = self.cells
        cells.build(self.x, m.particle_world, m.particle_radius)
        listing = [cells.bucket_start, cells.bucket_count, cells.sorted_index, cells.sorted_x, cells.sorted_radius,
                   cells.sorted_coord, cells.sorted_world, cells.mask, self.x, m.particle_radius,
                   self.particle_liquid, self.particle_theta,
                   self._scalar(self.cap_factor), self._scalar(self.skin), self._scalar(self.max_reach_bound),
                   self._scalar(cells.cell_size), self._scalar(self.max_radius),
                   c.offset, c.count, c.neighbor, c.bridge]
        stage_width, stage = self._search_stage()
        rows = [self._row_offset, c.capacity, stage_width, c.scratch_count, stage, self._row_count, c.scratch_neighbor]
        if stage_width:
            c.scratch_count.zero_()
        wp.launch(self._list_kernel, n * LIST_ROWS, inputs=[*listing, 0, *rows], device=self.device)
        self.pair_scan(self._row_count, self._row_offset)
        wp.launch(self._list_kernel, n * LIST_ROWS, inputs=[*listing, 1, *rows], device=self.device)
        wp.launch(self._finish_lists, n, inputs=[self._row_offset, self._row_count, self.pair_scan.total, c.capacity,
                                                 c.scratch_offset, c.scratch_count, c.scratch_neighbor, self.status,
                                                 self.step_counter], device=self.device)
        wp.launch(self._carry_kernel, n * CARRY_LANES,
                  inputs=[c.offset, c.count, c.neighbor, c.spring, c.roll, c.bridge,
                          c.scratch_offset, c.scratch_count, c.scratch_neighbor, c.capacity,
                          c.scratch_spring, c.scratch_roll, c.scratch_bridge], device=self.device)
        wp.launch(self._wall_kernel, n,
                  inputs=[self.x, m.particle_radius, self.particle_liquid, self.particle_theta, m.wall_count,
                          m.wall_kind, m.wall_mesh, m.wall_point, m.wall_normal, m.wall_edges, self.wall_offset,
                          m.wall_cohesive, self.wall_theta, self._scalar(self.cap_factor), self._scalar(self.skin),
                          c.wall_slots, c.wall_wall, c.wall_spring, c.wall_roll, c.wall_bridge, self.status,
                          self.step_counter, m.particle_world, self.world_frozen], device=self.device)
        c.commit_scratch()
        self._write_thread_maps()
        wp.copy(self.x_ref, self.x)
        wp.copy(self.wall_offset_ref, self.wall_offset)
        self.rebuild_flag.zero_()
        wp.launch(_increment, 1, inputs=[self.status, STATUS_REBUILDS], device=self.device)

    def _search_stage(self):
        """(stage width, stage) of the next rebuild: the counting pass keeps each particle's first neighbours in
        the scratch half of the spring history, viewed as int32, which the rebuild writes only after the fill pass
        has copied them out (its counter is the scratch list count, written by finish_lists after that too), so
        the stage takes no memory of its own; the width is ``search_stage_width``, or what that array holds a
        particle (24 at the default capacity of 8 slots a particle in float32, 12 B each)."""
        spring = self.contacts.scratch_spring
        n = self.model.particle_count
        # int32 indices (i * width + k in the kernel) and Warp's largest shape bound the view.
        width = min(self.search_stage_width, spring.capacity // 4 // n, (2**31 - 1) // n)
        if width == 0:
            return 0, self._row_count  # a placeholder the kernel never touches at width 0
        key = (spring.ptr, n * width)
        if self._stage[0] != key:
            self._stage = (key, wp.array(ptr=spring.ptr, dtype=wp.int32, shape=(n * width,), capacity=4 * n * width,
                                         device=self.device))
        return width, self._stage[1]

    def _write_thread_maps(self):
        """After the lists changed (rebuild, growth, checkpoint load): which thread handles what. Walls: the
        particles with a wall slot in use, listed and flagged; contact and pair modes: every used contact slot's
        particle; pair mode also each slot's mirror and the packed slots evaluated; balanced mode: the
        particle of every thread."""
        c, n = self.contacts, self.model.particle_count
        if c.walls:
            c.wall_particle_count.zero_()
            wp.launch(self._force_kernels["wall_list"], n, inputs=[c.wall_slots, c.wall_wall, c.wall_particle_count,
                                                                  c.wall_particles, c.wall_mark], device=self.device)
        if self.force_mode == "balanced":
            write_particle_order(self.contacts.count, self._order_histogram, self.particle_order, self.device)
        if self.force_mode not in SLOT_MODES:
            return
        c.owner.fill_(-1)
        wp.launch(self._force_kernels["owners"], n, inputs=[c.offset, c.count, c.neighbor, c.owner, c.mirror],
                  device=self.device)
        if self.force_mode == "pair":
            self._pack_pair_slots()

    def _pack_pair_slots(self):
        """Pair mode: the slots to evaluate, from the current mirrors, packed (count, scan, write)."""
        c, n = self.contacts, self.model.particle_count
        pack = self._force_kernels["pair_slots"]
        common = [c.offset, c.count, c.neighbor, c.mirror]
        wp.launch(pack, n, inputs=[*common, 0, self._pair_count, self._pair_offset, c.pair_slots], device=self.device)
        self._pair_scan(self._pair_count, self._pair_offset)
        c.pair_slots.fill_(-1)
        wp.launch(pack, n, inputs=[*common, 1, self._pair_count, self._pair_offset, c.pair_slots], device=self.device)

    def _compute_forces(self, dt=None, kick=False, drift=False):
        """Contact forces and torques at the current state; history advances by ``dt`` (default self.dt).

        With ``kick`` the slot modes also apply the step's second half kick in their sum pass, and with
        ``drift`` the next step's first half kick and drift as well; the other modes ignore both (the
        caller launches the kick, or leaves it to the next kick_drift).
        """
        m, c = self.model, self.contacts
        dt = self._scalar(self.dt if dt is None else dt)
        particles = [m.particle_radius, m.particle_mass, m.particle_material, m.particle_world, self.particle_liquid,
                     self.particle_theta]
        cohesion = [self.world_strength, self._scalar(self.cap_factor), self._scalar(self.viscosity)]
        laws = [*cohesion, dt]
        state = [self.x, self.v, self.w]
        sums = [self.force, self.torque, self.touch_count, self.bridge_count, self.force_sum]
        wall_geometry = [m.wall_table, m.wall_count, m.wall_kind, m.wall_mesh, m.wall_point, m.wall_normal,
                         m.wall_edges, m.wall_cohesive, self.wall_theta]
        wall_state = [self.wall_offset, self.wall_velocity, c.wall_slots, c.wall_wall, c.wall_spring, c.wall_roll,
                      c.wall_bridge]
        if self.force_mode in SLOT_MODES:
            slots = [c.slot_force, c.slot_torque, c.slot_flags]
            # Wall-list threads first, then one per slot (see the kernel).
            wp.launch(self._force_kernels["contact"], c.wall_particles.shape[0] + c.capacity, inputs=[
                *particles, m.pair_table, m.material_count, *laws, *state, c.owner, c.pair_slots, c.mirror,
                c.neighbor, c.spring, c.roll, c.bridge, self.bridge_events, *slots, *wall_geometry, *wall_state,
                c.wall_particle_count, c.wall_particles, self.force, self.torque, self.world_frozen],
                device=self.device, block_dim=self.force_block_dim)
            wp.launch(self._force_kernels["sum"], max(m.particle_count, m.wall_count), inputs=[
                c.offset, c.count, *slots, c.wall_mark, *sums, int(kick), dt, m.particle_inv_mass,
                m.particle_inv_inertia, self._vec3(*self.gravity), *state, self.step_counter, int(kick and drift),
                self._scalar(0.5 * self.skin), self.x_ref, self.x_carry, m.wall_count, self.wall_velocity,
                self.wall_offset, self.wall_offset_ref, self.rebuild_flag, m.particle_world, self.world_frozen],
                device=self.device, block_dim=self.force_block_dim)
            return
        if c.walls:
            wp.launch(self._force_kernels["walls"], m.particle_count, inputs=[
                *particles, *wall_geometry, *laws, *state, *wall_state, c.wall_particle_count, c.wall_particles,
                self.bridge_events, self.force, self.torque, self.world_frozen],
                device=self.device, block_dim=self.force_block_dim)
        wp.launch(self._force_kernels["particle"], m.particle_count, inputs=[
            *particles, m.pair_table, m.material_count, *laws, *state, c.offset, c.count, c.neighbor, c.spring,
            c.roll, c.bridge, c.wall_mark, *sums, self.bridge_events, self.particle_order, self.world_frozen],
            device=self.device, block_dim=self.force_block_dim)

    def _run_steps(self, schedule):
        """Velocity-Verlet steps, one per entry of ``schedule`` (the samplers due after that step; device
        work only).

        Where no sampler runs between two steps, the first one's second half kick and the next one's
        first half kick and drift share a launch: in the slot modes the sum pass does both (its thread
        reads and writes only its own particle), in the others the next kick_drift first completes the
        kick. Both kicks use the same force and the step's kernels round every operation once (no
        contraction: ``STEP_KERNEL``), so the bits are those of separate launches; the state at the end of
        the schedule and before every sampler is whole (full-step velocities).
        """
        m = self.model
        g = self._vec3(*self.gravity)
        dt = self._scalar(self.dt)
        half_skin = self._scalar(0.5 * self.skin)
        slot = self.force_mode in SLOT_MODES
        kick_pending = False  # the previous step's second half kick was left to this step's kick_drift
        drifted = False  # the previous step's sum pass has already done this step's kick_drift
        for k, due in enumerate(schedule):
            if not drifted:
                wp.launch(self._kick_drift, max(m.particle_count, m.wall_count),
                          inputs=[m.particle_inv_mass, m.particle_inv_inertia, g, dt, half_skin, self.x, self.v,
                                  self.w, self.force, self.torque, self.x_ref, self.x_carry, m.wall_count,
                                  self.wall_velocity, self.wall_offset, self.wall_offset_ref, self.rebuild_flag,
                                  int(kick_pending), self.step_counter, m.particle_world, self.world_frozen],
                          device=self.device)
            wp.capture_if(self.rebuild_flag, on_true=self._rebuild)
            fuse = k + 1 < len(schedule) and not due
            self._compute_forces(kick=True, drift=fuse)
            if not slot and not fuse:
                wp.launch(self._kick, m.particle_count,
                          inputs=[m.particle_inv_mass, m.particle_inv_inertia, g, dt, self.v, self.w, self.force,
                                  self.torque, self.step_counter, m.particle_world, self.world_frozen],
                          device=self.device)
            drifted = slot and fuse
            kick_pending = not slot and fuse
            for sampler in due:
                sampler.callback()

    def _sampler_schedule(self, steps):
        """For each step of the next interval, the samplers due after it.

        The schedule is known on the host (the step count at the start of the interval), so a
        captured interval holds exactly the sampler work it needs: no per-step flag kernels or
        conditional nodes.
        """
        s0 = self.step_count
        return tuple(tuple(smp for smp in self.samplers if (s0 + k + 1) % smp.every == 0) for k in range(steps))

    def _run_interval(self, steps):
        schedule = self._sampler_schedule(steps)
        if not self.use_graphs:
            self._run_steps(schedule)
            return
        key = (steps, tuple(tuple(id(smp) for smp in due) for due in schedule))
        graph = self._graphs.get(key)
        if graph is None:
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                self._run_steps(schedule)
            graph = self._graphs[key] = capture.graph
        wp.capture_launch(graph)

    # ------------------------------------------------------------------ public stepping
    def add_sampler(self, callback, every) -> Sampler:
        """Run ``callback()`` (device work only, no host sync) after every ``every``-th step."""
        sampler = Sampler(callback, every)
        self.samplers.append(sampler)
        self._graphs.clear()
        return sampler

    def step(self, steps=1, *, progress=None):
        """Advance ``steps`` time steps.

        Args:
            steps: Number of steps, an integer >= 0 (an integral float is accepted).
            progress: Optional callable ``progress(sim)`` invoked after every interval.

        Raises:
            SimulationUnstable: A health check failed (see :mod:`warp_dem.health`). The failure
                checkpoint is written and the ``on_failure`` callbacks have run; the simulator
                stays failed (its device state is that at the end of the failed interval, and
                ``step_count`` counts that interval), so further steps raise again.
            CapacityError: The contact lists or wall slots overflowed within one interval (their contacts
                would be lost); ``step_count`` counts that interval, as above, and the failure checkpoint
                holds the last checked state.
            ValueError: ``steps``, ``progress`` or a monitor out of range (before any step).
        """
        require(is_finite(steps) and steps >= 0 and steps == int(steps), "steps", steps,
                "an integer >= 0")
        require(progress is None or callable(progress), "progress", progress, "None or a callable progress(sim)")
        for k, monitor in enumerate(self.monitors):  # checked before any step: not after an interval has run
            require(callable(monitor), f"monitors[{k}]", monitor, "a callable monitor(sim)")
        if self._pending_state and not self._pending_warned and int(steps) > 0:
            self._pending_warned = True
            warnings.warn(f"Simulator.step: the checkpoint this simulator was loaded from holds the state of "
                          f"{sorted(self._pending_state)} (register_state), which nothing has claimed; "
                          "register_state(name, obj) before stepping restores it (a recorder's rows)", stacklevel=2)
        remaining = int(steps)
        while remaining > 0:
            chunk = min(self.check_interval, remaining)
            if self.reorder_interval:
                chunk = min(chunk, self.reorder_interval - self.step_count % self.reorder_interval)
            if self.failure_checkpoint is not None and not self._state_was_checked():
                # Off the checks' grid (a step count that is no multiple of health_interval): end this
                # interval on a check, so that the snapshot of the next start is a checked state.
                chunk = min(chunk, self.health_interval - self.step_count % self.health_interval)
            if self.failure_checkpoint is not None and not self._failed() and (
                    self._good is None or self._state_was_checked()):
                self._keep_good()
            self._run_interval(chunk)
            self._check_status(chunk=chunk)
            self.step_count += chunk
            remaining -= chunk
            if self.reorder_interval and self.step_count % self.reorder_interval == 0:
                self.reorder()
            for monitor in self.monitors:
                monitor(self)
            if progress is not None:
                progress(self)

    def _check_status(self, chunk=0, first=False):
        """Read the status after an interval: overflow, health; grow the pair buffers ahead of need.

        At construction (``first``) an overflow grows the buffers and rebuilds. During a run the
        buffers are grown whenever they are 3/4 full, so an overflow means the contacts jumped by more
        than a third within one interval: that raises CapacityError (nothing is dropped silently).
        """
        status = self.status.numpy()
        self._last_status = status
        overflowed = status[STATUS_PAIR_OVERFLOW] or status[STATUS_WALL_OVERFLOW]
        overflow_first = overflowed and status[STATUS_OVERFLOW_STEP] < status[STATUS_HEALTH_STEP]
        if status[STATUS_HEALTH] and not overflow_first:
            # A collapse overflows the lists in the step it is found: the instability is reported, the
            # overflow noted. An overflow found earlier (its lost contacts may cause the failure) is raised
            # below, with the failure as a note.
            overflow = []
            if status[STATUS_PAIR_OVERFLOW]:
                overflow.append(f"the contact list also overflowed ({int(status[STATUS_PAIR_PEAK])} contacts "
                                f"needed, capacity {self.contacts.capacity}): if the packing is sound, "
                                f"pass pair_capacity={2 * int(status[STATUS_PAIR_PEAK]) + 64}")
            if status[STATUS_WALL_OVERFLOW]:
                overflow.append(f"a particle also touched more than wall_slots={self.contacts.wall_slots} walls")
            self._fail(status, chunk, notes=overflow)
        notes = []
        if status[STATUS_HEALTH]:
            detail = self.health.failure(status, self.time_step_report())["message"]
            notes.append(f"a health check failed later in the interval (possibly from the contacts left out): "
                         f"{detail}")
        if status[STATUS_WALL_OVERFLOW]:
            when = "in the initial contact detection" if first else f"at step {int(status[STATUS_OVERFLOW_STEP])}"
            self._raise_capacity(f"a particle touches more than wall_slots={self.contacts.wall_slots} walls {when}; "
                                 "create the Simulator with more wall_slots (one per wall a particle can be within "
                                 f"the skin of; try wall_slots={2 * self.contacts.wall_slots})", status, notes, chunk)
        if not status[STATUS_PAIR_OVERFLOW]:
            self._grow_ahead(int(status[STATUS_PAIR_PEAK]))
            return True
        needed = int(max(status[STATUS_PAIR_NEEDED], status[STATUS_PAIR_PEAK]))
        new_capacity = 2 * needed + 64
        if first:
            self.contacts.grow_pairs(new_capacity)
            self._reset_status_flags()
            self.rebuild_flag.fill_(1)
            self._rebuild()
            return self._check_status(first=True)
        self._raise_capacity(f"contact list overflow at step {int(status[STATUS_OVERFLOW_STEP])}: {needed} contacts "
                             f"needed, capacity {self.contacts.capacity} (a jump past 4/3 of the capacity within one "
                             f"interval cannot be repeated with grown buffers); pass pair_capacity={new_capacity}. A "
                             "sudden jump usually means particles collapsed onto each other: check dt "
                             "(sim.time_step_report()) and the initial packing", status, notes, chunk)

    def _raise_capacity(self, message, status, notes, chunk=0):
        """Raise CapacityError(``message``) with ``notes``, after saving the last checked state as the failure
        checkpoint (if set); ``step_count`` then counts the ``chunk`` steps of the interval that overflowed (the
        device state is at its end, as after a health failure)."""
        self.step_count += chunk
        path = self._save_failure(message, int(status[STATUS_OVERFLOW_STEP]), notes)
        if path is not None:
            notes.append(f"the last checked state before the overflow is saved in {path}")
        error = CapacityError(message)
        for note in notes:
            error.add_note(note)
        raise error

    def _grow_ahead(self, needed):
        """Grow the pair buffers between intervals once they are 3/4 full (the list is kept)."""
        if needed > 0.75 * self.contacts.capacity:
            self.contacts.grow_pairs(2 * needed + 64)
            self._write_thread_maps()
            self._graphs.clear()

    def _reset_status_flags(self):
        s = self.status.numpy()
        s[STATUS_PAIR_OVERFLOW] = 0
        s[STATUS_OVERFLOW_STEP] = 0
        self.status.assign(s)
        self._last_status = s

    def state_arrays(self) -> dict:
        """Every device array that evolves during a run, by name (checkpoints, snapshots)."""
        arrays = {"x": self.x, "v": self.v, "w": self.w, "force": self.force, "torque": self.torque,
                  "x_ref": self.x_ref, "x_carry": self.x_carry, "wall_velocity": self.wall_velocity,
                  "wall_offset": self.wall_offset,
                  "wall_offset_ref": self.wall_offset_ref, "bridge_events": self.bridge_events,
                  "status": self.status, "rebuild_flag": self.rebuild_flag, "step_counter": self.step_counter,
                  "touch_count": self.touch_count, "bridge_count": self.bridge_count, "force_sum": self.force_sum,
                  "world_frozen": self.world_frozen}
        arrays.update({"contact_" + k: v for k, v in self.contacts.arrays().items()})
        if getattr(self, "health", None) is not None:
            arrays.update(self.health.arrays())
        return arrays

    # ------------------------------------------------------------------ health, time step, checkpoints
    def _check_time_step(self, cause="", worse_than="ok"):
        """Refuse (``time_step_check="refuse"``) or warn about an unstable dt; warn about a dt above the
        recommended one. ``cause``: what changed, for the message; ``worse_than="warn"``: stay silent on a
        dt that only warns (a re-check after a change need not repeat the construction's warning)."""
        if self.time_step_check == "off":
            return
        report = self.time_step_report()
        if report["status"] == "unstable" and self.time_step_check == "refuse":
            raise ValueError(f"dt={self.dt!r} s is above the stability limit {report['max_dt']:.3g} s{cause} "
                             f"(the least of {', '.join(report['limits'])}): {report['line']}. "
                             f"Use dt <= {report['recommended_dt']:.2g} s, or time_step_check='warn' to run anyway")
        if report["status"] not in ("ok", worse_than):
            warnings.warn(f"time step{cause}: {report['line']}", stacklevel=3)

    def time_step_report(self, impact_speed=None) -> dict:
        """dt against the Rayleigh time and the Hertz contact duration (see :mod:`warp_dem.timestep`).

        Args:
            impact_speed: Relative impact speed [m/s], > 0; default the simulator's
                ``impact_speed`` or its estimate.

        Returns:
            The dict of :func:`warp_dem.timestep.time_step_report`; ``report["line"]`` prints it.
        """
        if impact_speed is None:
            impact_speed = self.impact_speed
        if impact_speed is None:
            # The walls' speeds now (set_wall_velocity may have changed them), else the model's.
            wall_v = (self.wall_velocity.numpy()[: self.model.wall_count].astype(np.float64)
                      if getattr(self, "wall_velocity", None) is not None and self.model.wall_count else
                      np.array([w.velocity for w in self.model.walls] or [np.zeros(3)]))
            height = None
            if self.bounds is not None:
                g = self.gravity / max(np.linalg.norm(self.gravity), 1e-300)
                height = float(abs(np.dot(self.bounds[1] - self.bounds[0], g)))
            impact_speed = _timestep.estimate_impact_speed(
                self.model, self.gravity, height=height, wall_speed=float(np.linalg.norm(wall_v, axis=1).max()))
        coh = self.law.cohesion
        viscosity = coh.viscosity if isinstance(coh, EasoBridge) and coh.viscous else 0.0
        return _timestep.time_step_report(self.model, self.dt, float(impact_speed), viscosity)

    def _failed(self) -> bool:
        """Whether a health check or an overflow has failed and stays latched (the state is not a good one to keep:
        a retried step() would otherwise snapshot the failed state over the last good one)."""
        s = self._last_status
        return bool(s[STATUS_HEALTH] or s[STATUS_PAIR_OVERFLOW] or s[STATUS_WALL_OVERFLOW])

    def _state_was_checked(self) -> bool:
        """Whether the state now has passed a health check (one ran after this step, or none run at all)."""
        return self.health_interval == 0 or self.step_count % self.health_interval == 0

    def _keep_good(self):
        """Device copy of the state (and registered objects) at the start of an interval."""
        arrays = self._checkpoint_arrays()
        if self._good is None or any(k not in self._good or self._good[k].shape != a.shape for k, a in arrays.items()):
            self._good = {k: wp.clone(a) for k, a in arrays.items()}
        else:
            for k, a in arrays.items():
                wp.copy(self._good[k], a)
        self._good_step = self.step_count
        self._good_index = self.particle_index.copy()  # its device order: a re-sort may follow

    def _checkpoint_arrays(self) -> dict:
        arrays = dict(self.state_arrays())
        for name, obj in self._registered.items():
            for key, arr in obj.state_arrays().items():
                if isinstance(arr, wp.array):
                    arrays[f"{name}/{key}"] = arr
        return arrays

    def _fail(self, status, chunk=0, notes=()):
        """Write the failure checkpoint, run on_failure callbacks, raise SimulationUnstable (with ``notes``)."""
        self.step_count += chunk  # the device state is at the end of the failed interval
        info = self.health.failure(status, self.time_step_report())
        notes = list(notes)
        path = self._save_failure(info["message"], info["step"], notes)
        error = SimulationUnstable(info.pop("message"), checkpoint=path, **info)
        for callback in self.on_failure:
            try:
                callback(self, error)
            except Exception as exc:
                notes.append(f"on_failure callback {callback!r} failed: {exc!r}")
        for note in notes:
            error.add_note(note)
        raise error

    def _save_failure(self, message, step, notes):
        """Write the last checked state to ``failure_checkpoint`` (if set); its path or None (a failed write is
        added to ``notes``: the report of the failure matters more than its checkpoint)."""
        if self.failure_checkpoint is None or self._good is None:
            return None
        if not all(np.all(np.isfinite(self._good[k].numpy())) for k in ("x", "v", "w")):
            # Changed between step() calls after its check (e.g. a NaN written into sim.v): no good state to keep.
            notes.append(f"no failure checkpoint written: the last snapshot (step {self._good_step}) is not finite "
                         "either (the state was changed between step() calls after it was last checked)")
            return None
        try:
            return _checkpoint.save(self, self.failure_checkpoint, arrays=self._good, step_count=self._good_step,
                                    particle_index=self._good_index,
                                    meta={"failure": message, "failed_at_step": int(step)})
        except Exception as exc:
            notes.append(f"writing the failure checkpoint {self.failure_checkpoint} failed: {exc!r}")
            return None

    def register_state(self, name, obj):
        """Include ``obj.state_arrays()`` (a dict of device arrays) in checkpoints under ``name``.

        Recorders and other objects whose device buffers must survive a restart register here.
        If this simulator was loaded from a checkpoint holding state for ``name``, that state is
        copied into ``obj``'s arrays now (shapes must match). Objects may also define
        ``host_state() -> dict`` (JSON-serialisable) and ``load_host_state(dict)``.
        """
        require(isinstance(name, str) and name and "/" not in name, "name", name, "a non-empty string without '/'")
        require(callable(getattr(obj, "state_arrays", None)), "obj", type(obj).__name__,
                "an object with a state_arrays() method")
        self._registered[name] = obj
        pending = self._pending_state.pop(name, None)
        if pending is not None:
            _checkpoint.restore_object(name, obj, *pending)
        self._good = None

    def expect_state(self, obj, expected=True):
        """Note that ``obj`` holds run state a checkpoint should carry (an attached
        :class:`warp_dem.metrics.Recorder` does this itself): :meth:`save` warns while it is not given to
        :meth:`register_state`. ``expected=False`` withdraws the note (a detached recorder)."""
        if expected:
            self._expected_state.add(obj)
        else:
            self._expected_state.discard(obj)

    def save(self, path, *, extra=None, meta=None) -> str:
        """Write a checkpoint of the whole run to one ``.npz`` file (atomically: temp file + rename).

        Args:
            path: File path [str or os.PathLike].
            extra: Optional dict of extra NumPy arrays to store (read back as ``checkpoint_extra``).
            meta: Optional JSON-serialisable dict (read back as ``checkpoint_meta``), e.g. the phase
                of a scene script.

        Returns:
            The path written.

        An object of :meth:`expect_state` (an attached :class:`warp_dem.metrics.Recorder`) not given to
        :meth:`register_state` is not in the file (its rows would be lost on a restart): a warning says so.
        """
        registered = {id(obj) for obj in self._registered.values()}
        loose = [obj for obj in self._expected_state if id(obj) not in registered]
        if loose:
            names = ", ".join(sorted({type(obj).__name__ for obj in loose}))
            warnings.warn(f"Simulator.save: {len(loose)} object(s) ({names}) whose state belongs in checkpoints not "
                          "given to register_state: their state (a recorder's rows) is not in the checkpoint; "
                          "sim.register_state('recorder', rec) before saving (and again on the loaded simulator) "
                          "keeps and restores it", stacklevel=2)
        return _checkpoint.save(self, path, extra=extra, meta=meta)

    @classmethod
    def load(cls, path, *, device=None, **overrides) -> Simulator:
        """Rebuild a simulator (model, law, state, history, time) from :meth:`save`'s file.

        Stepping the result gives bitwise the same trajectory as the run that saved it, on the same
        device. ``overrides`` replace constructor options (e.g. ``dt``, ``failure_checkpoint``,
        ``check_interval``); changing ``dt`` naturally changes the trajectory. A new ``dt`` must
        divide the saved time (the steps are renumbered so that :attr:`time` stays the saved one),
        and a checkpoint with registered objects' state (a recorder) resumes only at its own dt.

        Args:
            path: Checkpoint path.
            device: Warp device (default Warp's default device).
        """
        return _checkpoint.load(path, device=device, **overrides)

    def load_state(self, path):
        """Restore the evolving state of this simulator from a checkpoint of the same scene.

        Raises:
            warp_dem.checkpoint.CheckpointError: on a corrupt file or one of another scene (particle
                count, law, precision, walls or time step differ).
        """
        _checkpoint.load_state(self, path)


    # ------------------------------------------------------------------ spatial re-sort
    def _own_model_arrays(self):
        """Give this simulator its own copies of the model's per-particle device arrays (a re-sort permutes
        them; the model, which other simulators may share, keeps its order)."""
        if self._owns_model_arrays:
            return
        m = self.model
        self.model = dataclasses.replace(m, **{name: wp.clone(getattr(m, name)) for name in MODEL_PARTICLE_ARRAYS})
        self._owns_model_arrays = True
        getattr(self, "_graphs", {}).clear()  # graphs captured so far read the model's arrays

    def _particle_arrays(self):
        """``(array, stride)`` of every device array with ``stride`` entries per particle that a re-sort moves
        (one-element placeholders of unused terms left out). The transient ones (slot buffers, thread maps,
        health measures) are rewritten by the rebuild or the next check."""
        m, c, n = self.model, self.contacts, self.model.particle_count
        ones = [getattr(m, name) for name in MODEL_PARTICLE_ARRAYS]
        ones += [self.x, self.v, self.w, self.force, self.torque, self.x_ref, self.x_carry, self.touch_count,
                 self.bridge_count, self.force_sum, self.particle_liquid, self.particle_theta, c.offset, c.count]
        walls = [c.wall_wall, c.wall_spring, c.wall_roll, c.wall_bridge]
        out = [(a, 1) for a in ones if a.shape[0] == n]
        return out + [(a, c.wall_slots) for a in walls if a.shape[0] == n * c.wall_slots]

    def reorder(self, order=None):
        """Re-sort the particles on the device so that neighbours in space are neighbours in memory.

        The order is taken on the host (a copy of the positions and a stable sort); every per-particle array,
        the contact lists (neighbours renamed, each list re-sorted by the new index, its history moving along,
        springs turned where a pair's lower index changes) and the wall slots are then permuted on the device,
        in place, and the lists rebuilt in the new order. The host accessors (:meth:`positions`,
        :meth:`velocities`, :meth:`forces`, :meth:`contact_pairs`, ...), diagnostics and exports keep the
        model's particle order; device arrays (``sim.x``, ``sim.model.particle_radius``, ...) are in the new
        order, given by :attr:`particle_index`. Checkpoints store the state arrays in the device order with
        ``sim/particle_index`` beside them (the model's arrays in its own order). Per-particle arrays of
        objects given to :meth:`register_state` are not permuted. Per-world index ranges stay valid:
        particles never leave their world's range.

        Args:
            order: Permutation of the current device indices, shape [N] (new index k takes the particle at
                current index ``order[k]``), keeping each world's range; default the Z-order of cells of
                ``reorder_cell_size`` by world (:func:`warp_dem.ordering.world_spatial_order`).
        """
        from .kernels.permute import gather_blocks, make_list_remap

        m, c, n = self.model, self.contacts, self.model.particle_count
        world = m.world_host[self.particle_index]
        if order is None:
            x = self.x.numpy()
            if not np.all(np.isfinite(x)):
                return  # no order to take: the health check reports the non-finite state
            origin = self.bounds[0] if self.bounds is not None else m.initial_positions.min(axis=0)
            order = world_spatial_order(x, world, self.reorder_cell_size, origin)  # a permutation by construction
        else:
            order = np.asarray(order)
            require(order.shape == (n,) and np.issubdtype(order.dtype, np.integer)
                    and np.array_equal(np.sort(order), np.arange(n)), "order", f"array of shape {order.shape}",
                    f"a permutation of 0..{n - 1}")
            require(np.array_equal(world[order], world), "order", "a permutation moving particles between worlds",
                    "one that keeps each world's index range")
        if np.array_equal(order, np.arange(n)):
            return
        self._own_model_arrays()
        new_index = np.empty(n, dtype=np.int32)
        new_index[order] = np.arange(n, dtype=np.int32)
        order_dev = wp.array(order.astype(np.int32), dtype=wp.int32, device=self.device)
        new_index_dev = wp.array(new_index, dtype=wp.int32, device=self.device)
        for arr, stride in self._particle_arrays():
            moved = wp.empty_like(arr)
            wp.launch(gather_blocks, arr.shape[0], inputs=[arr, order_dev, stride, moved], device=self.device)
            wp.copy(arr, moved)  # in place: captured graphs keep their pointers
        remap = make_list_remap(self._scalar, self.law.rolling, self.law.has_bridges)
        wp.launch(remap, n, inputs=[c.offset, c.count, order_dev, new_index_dev, c.neighbor, c.spring, c.roll,
                                    c.bridge], device=self.device)
        self.particle_index = self.particle_index[order]
        identity = np.array_equal(self.particle_index, np.arange(n))
        self._device_index = None if identity else np.argsort(self.particle_index)
        self.model.device_order = None if identity else self.particle_index.copy()
        self._rebuild()

    def _in_model_order(self, values) -> np.ndarray:
        """``values`` (per-particle device data, first axis N) in the model's particle order: while that is the
        device's, ``numpy()`` itself, on the CPU a view of device memory that the next step overwrites."""
        a = values.numpy() if isinstance(values, wp.array) else np.asarray(values)
        return a if self._device_index is None else a[self._device_index]

    def to_model_order(self, values) -> np.ndarray:
        """Host copy of per-particle device data (``values[k]`` for device index k, first axis N) in the
        model's particle order."""
        a = self._in_model_order(values)
        return a.copy() if self._device_index is None else a  # the gather copies already

    def model_index(self, device_index) -> int:
        """The model's index of the particle at device index ``device_index`` (diagnostics), 0 <= it < N."""
        require(is_whole(device_index), "device_index", device_index, "a whole number")
        k = int(device_index)
        require(0 <= k < len(self.particle_index), "device_index", device_index,
                f"0 <= index < {len(self.particle_index)} (wall codes -2 - w are not particles)")
        return int(self.particle_index[k])

    # ------------------------------------------------------------------ host access
    def positions(self) -> np.ndarray:
        """Particle centres [m], shape [N, 3] (the model's particle order)."""
        return self._in_model_order(self.x).astype(np.float64)  # astype copies

    def velocities(self) -> np.ndarray:
        """Particle velocities [m/s], shape [N, 3]."""
        return self._in_model_order(self.v).astype(np.float64)

    def angular_velocities(self) -> np.ndarray:
        """Particle angular velocities [rad/s], shape [N, 3]."""
        return self._in_model_order(self.w).astype(np.float64)

    def forces(self) -> np.ndarray:
        """Contact forces on each particle at the current time [N], shape [N, 3] (gravity excluded)."""
        return self._in_model_order(self.force).astype(np.float64)

    def torques(self) -> np.ndarray:
        """Contact torques on each particle [N m], shape [N, 3]."""
        return self._in_model_order(self.torque).astype(np.float64)

    def set_wall_velocity(self, wall, velocity):
        """Set the translation velocity [m/s] of wall index ``wall``.

        Unless ``impact_speed`` was given, the time step is checked again with the wall's speed in the impact
        estimate: a speed that makes dt unstable is refused (``time_step_check="refuse"``) or warned about.
        """
        count = self.model.wall_count
        require(is_whole(wall) and 0 <= int(wall) < count, "wall", wall,
                f"a wall index in [0, {count - 1}]" if count else "none: the model has no walls")
        v = np.asarray(velocity, dtype=np.float64).reshape(-1)
        top = float(np.finfo(self.model.precision).max)
        require(v.shape == (3,) and np.all(np.isfinite(v)) and np.all(np.abs(v) < top), "velocity", velocity,
                f"a finite 3-vector [m/s] ({self.model.precision}: |components| < {top:.3g})")
        host = self.wall_velocity.numpy()
        before = host.copy()
        host[int(wall)] = v
        self.wall_velocity.assign(host)
        if self.impact_speed is None:  # a faster wall raises the estimated impact speed
            try:
                self._check_time_step(f" with wall {int(wall)} at velocity={velocity!r} m/s", worse_than="warn")
            except ValueError:
                self.wall_velocity.assign(before)
                raise

    def freeze_world(self, world, frozen=True):
        """Freeze (or, with ``frozen=False``, thaw) world ``world`` of a model of several worlds.

        From the next step the step's force and integration kernels and the rebuild's wall slots pass over a
        frozen world's particles: their positions, velocities, forces, wall slots and the history of their
        touching and bridged pairs stay as they are (the neighbour search still lists them, so apart pairs
        may come and go in their lists, which adds nothing), and whole warps of frozen particles end at
        once. A batch whose worlds finish at different times thus spends its force and integration work on
        the worlds still running; the search, the history carry and the samplers (recorders, health checks)
        still cover every particle. No contact crosses worlds, so the other worlds' results are those they
        would have had, bit for bit. The walls still move, and a frozen particle feels none (nor do the
        health checks count a wall's overlap with it). A thawed world goes on from the state it was frozen
        in, as if no time had passed for it, bitwise so where no wall moved meanwhile; thawing asks for a
        rebuild before the next step, so that a wall that has come near meanwhile takes a slot at once.
        The flags are part of the state (checkpoints, :meth:`state_arrays`).

        Args:
            world: World index, 0 <= world < ``model.world_count``.
            frozen: True to freeze, False to thaw.

        Raises:
            ValueError: ``world`` out of range, ``frozen`` not a bool, or a model of one world (to stop it,
                stop stepping).
        """
        count = self.model.world_count
        require(count > 1, "world", world, "a world of a model of several worlds (this model has one: stop "
                                           "stepping instead)")
        require(is_whole(world) and 0 <= int(world) < count, "world", world, f"a world index in [0, {count - 1}]")
        require(isinstance(frozen, (bool, np.bool_)), "frozen", frozen, "True or False")
        flags = self.world_frozen.numpy()
        thaw = flags[int(world)] != 0 and not frozen
        flags[int(world)] = int(bool(frozen))
        self.world_frozen.assign(flags)
        if thaw:
            self.rebuild_flag.fill_(1)  # the wall slots were kept while the walls moved on

    @property
    def frozen_worlds(self) -> tuple:
        """The indices of the frozen worlds (:meth:`freeze_world`), ascending."""
        return tuple(int(k) for k in np.flatnonzero(self.world_frozen.numpy()))

    def wall_offsets(self) -> np.ndarray:
        """Rigid translation of each wall since the start [m], shape [W, 3]."""
        return self.wall_offset.numpy()[: self.model.wall_count].astype(np.float64)

    @property
    def rebuild_count(self) -> int:
        """Neighbour-list rebuilds so far (the initial build counts)."""
        return int(self.status.numpy()[STATUS_REBUILDS])

    @property
    def bridges_formed(self) -> int:
        """Liquid bridges formed so far (pairs and walls)."""
        return int(self.bridge_events.numpy()[EVENT_FORMED])

    @property
    def bridges_ruptured(self) -> int:
        """Liquid bridges ruptured so far."""
        return int(self.bridge_events.numpy()[EVENT_RUPTURED])

    @property
    def live_bridges(self) -> int:
        """Liquid bridges alive now (pairs once each, plus wall bridges); 0 without ELB."""
        if not self.law.has_bridges:
            return 0
        c = self.contacts
        offs, cnt = c.offset.numpy(), c.count.numpy()
        nb, br = c.neighbor.numpy(), c.bridge.numpy()
        total = 0
        for i in range(self.model.particle_count):
            s = slice(offs[i], offs[i] + cnt[i])
            total += int(np.sum((br[s] == 1) & (nb[s] > i)))
        return total + int(np.sum(c.wall_bridge.numpy() == 1))

    def contact_pairs(self) -> np.ndarray:
        """Listed neighbour pairs (i < j), shape [P, 2] int: within contact + skin, and with ELB the pairs
        bridged at the last rebuild within their rupture distance + skin."""
        c = self.contacts
        offs, cnt, nb = c.offset.numpy(), c.count.numpy(), c.neighbor.numpy()
        i = np.repeat(np.arange(self.model.particle_count), cnt)
        j = np.concatenate([nb[o:o + k] for o, k in zip(offs, cnt)]) if cnt.sum() else np.zeros(0, int)
        if self._device_index is not None:  # in the model's indices, ordered as without a re-sort
            i, j = self.particle_index[i], self.particle_index[j]
            rows = np.lexsort((j, i))
            i, j = i[rows], j[rows]
        keep = i < j
        return np.stack([i[keep], j[keep]], axis=1)

    def memory_report(self) -> dict:
        """Device bytes held by this simulator and its model, by group, and per particle.

        Counts every Warp array reachable from the model, the state, the contact buffers (both
        halves of the double buffer), the cell list and the health monitor; mesh BVHs and the
        memory pool's slack are not included.

        Returns:
            dict: ``{"model": B, "state": B, "contacts": B, "cells": B, "other": B, "total": B,
            "per_particle": B / N}`` in bytes.
        """
        seen = set()

        def size(obj):
            total = 0
            for value in vars(obj).values():
                if isinstance(value, wp.array) and id(value) not in seen:
                    seen.add(id(value))
                    total += value.capacity
            return total

        seen.update((id(self._row_count), id(self._row_offset)))  # the search's rows belong with the cells
        rows = self._row_count.capacity + self._row_offset.capacity
        groups = {"model": size(self.model), "contacts": size(self.contacts),
                  "cells": rows + size(self.cells) + size(self.cells._scan) + size(self.pair_scan)
                  + (size(self._pair_scan) if self._pair_scan is not None else 0)}
        groups["state"] = size(self)
        groups["other"] = size(self.health) if getattr(self, "health", None) is not None else 0
        groups["total"] = sum(groups.values())
        groups["per_particle"] = groups["total"] / self.model.particle_count
        return groups

    def kinetic_energy(self) -> float:
        """Translational plus rotational kinetic energy [J] (host reduction; metrics has a device one)."""
        m = self.model.mass_host
        v = self.velocities()
        w = self.angular_velocities()
        inertia = 0.4 * m * self.model.radius_host**2
        return float(0.5 * np.sum(m * np.sum(v * v, 1)) + 0.5 * np.sum(inertia * np.sum(w * w, 1)))


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _check_bounds(bounds):
    """Validate ``bounds=(lo, hi)`` [m]; returns float64 arrays or None."""
    if bounds is None:
        return None
    try:
        lo, hi = (np.array(b, dtype=np.float64).reshape(-1) for b in bounds)
    except (TypeError, ValueError):
        lo = hi = np.full(1, np.nan)
    ok = lo.shape == (3,) and hi.shape == (3,) and np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    require(ok and np.all(lo < hi), "bounds", bounds, "None or (lo, hi): two finite 3-vectors [m] with lo < hi")
    return lo, hi


@wp.kernel
def _increment(counter: wp.array(dtype=wp.int32), index: int):
    counter[index] = counter[index] + 1




