"""Region reductions on the device: mass, counts, kinetic energy, contacts, forces, bridges.

A :class:`Region` is an axis-aligned box; a particle belongs to it by its centre, half-open
``lower <= x < upper`` in every axis so that adjacent regions never count a particle twice.

All sums are deterministic: a first kernel launches a fixed number of threads (``REDUCE_BLOCKS``
or fewer), each adding a contiguous chunk of particles in index order (integers in int32, floats
in float64), and a one-thread kernel adds the partial sums in block order. No float atomics, so the
same state gives bitwise the same result on the same device. Only the small result table
(regions x quantities, float64) is copied to the host.

Batched models: every reduction takes ``world=`` and then sums only that world's particles, a
contiguous index range chunked relative to its start, so a world of a batch gives bitwise the
numbers of the same world simulated alone.
"""

import functools
import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..errors import require
from ..model import vec3_type

#: Upper bound on the threads of the first reduction stage (each sums a contiguous chunk).
REDUCE_BLOCKS = 1024

#: Columns of a region statistics row (see :func:`region_stats`).
Q_COUNT, Q_MASS, Q_KE_TRANS, Q_KE_ROT, Q_TOUCH, Q_BRIDGE, Q_FORCE = range(7)
Q_SIZE = 7

_BIG = 1.0e30  # "unbounded" box extent [m] (representable in float32)


def _corner(value, name) -> tuple:
    try:
        return tuple(float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1))
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is out of range; valid: a 3-vector [m]") from None


@dataclass(frozen=True)
class Region:
    """Axis-aligned box; a particle belongs to it by its centre (``lower <= x < upper``).

    Args:
        lower: Lower corner [m], 3-vector.
        upper: Upper corner [m], 3-vector, > lower in every axis.
    """

    lower: tuple
    upper: tuple

    def __post_init__(self):
        lo, hi = _corner(self.lower, "lower"), _corner(self.upper, "upper")
        require(len(lo) == 3 and all(math.isfinite(v) for v in lo), "lower", self.lower,
                "a 3-vector [m]")
        require(len(hi) == 3 and all(b > a for a, b in zip(lo, hi)), "upper", self.upper,
                "a 3-vector [m] > lower in every axis")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @classmethod
    def everything(cls) -> "Region":
        """A region holding every particle."""
        return cls((-_BIG,) * 3, (_BIG,) * 3)

    @property
    def size(self) -> np.ndarray:
        """Edge lengths [m], shape [3]."""
        return np.asarray(self.upper) - np.asarray(self.lower)

    @property
    def volume(self) -> float:
        """Box volume [m^3]."""
        return float(np.prod(self.size))

    def contains(self, points, precision="float64") -> np.ndarray:
        """Host membership test of centres ``points`` [m], shape [n, 3] -> bool [n].

        ``precision``: the simulation's ("float32" or "float64"; ``sim.model.precision``). The device kernels
        compare against the bounds rounded to it, so a centre on a rounded bound is placed as the device places
        it; a float32 simulation checked with the default float64 can disagree with the device at the bounds."""
        require(precision in ("float32", "float64"), "precision", precision, "'float32' or 'float64'")
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lower, upper = (np.asarray(b, dtype=precision).astype(np.float64) for b in (self.lower, self.upper))
        return np.all((p >= lower) & (p < upper), axis=1)


def as_region(region) -> Region:
    """``None`` -> :meth:`Region.everything`; a Region passes; a (lower, upper) pair is converted."""
    if region is None:
        return Region.everything()
    if isinstance(region, Region):
        return region
    require(isinstance(region, (tuple, list, np.ndarray)) and len(region) == 2, "region", region,
            "None, a Region, or a (lower, upper) pair of 3-vectors [m]")
    lower, upper = region
    return Region(lower, upper)


def region_bounds(regions, scalar, device):
    """Device arrays (lower, upper) of vec3 for a list of regions, shape [R] each."""
    vec3 = vec3_type(scalar)
    np_t = np.float64 if scalar == wp.float64 else np.float32
    lo = np.array([as_region(r).lower for r in regions], dtype=np.float64).astype(np_t)
    hi = np.array([as_region(r).upper for r in regions], dtype=np.float64).astype(np_t)
    return wp.array(lo, dtype=vec3, device=device), wp.array(hi, dtype=vec3, device=device)


def reduce_blocks(n: int) -> tuple:
    """(threads, chunk) of the first reduction stage for ``n`` particles."""
    blocks = max(1, min(REDUCE_BLOCKS, n))
    chunk = (n + blocks - 1) // blocks
    blocks = (n + chunk - 1) // chunk if n > 0 else 1
    return blocks, chunk


@functools.cache
def make_region_kernels(scalar):
    """Build (partial_sums, finish_sums) region-reduction kernels for ``scalar``."""
    vec3 = vec3_type(scalar)

    @wp.func
    def inside(p: vec3, lo: vec3, hi: vec3):
        return (p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2]
                and p[0] < hi[0] and p[1] < hi[1] and p[2] < hi[2])

    @wp.kernel(module="unique", enable_backward=False)
    def partial_sums(
        # Model:
        particle_radius: wp.array(dtype=scalar),
        particle_mass: wp.array(dtype=scalar),
        region_lower: wp.array(dtype=vec3),
        region_upper: wp.array(dtype=vec3),
        particle_start: int,
        particle_count: int,
        chunk: int,
        # State in:
        x: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        w: wp.array(dtype=vec3),
        touch_count: wp.array(dtype=wp.int32),
        bridge_count: wp.array(dtype=wp.int32),
        force_sum: wp.array(dtype=scalar),
        # Out:
        partial_out: wp.array3d(dtype=wp.float64),
    ):
        """Thread b sums particles start + [b*chunk, (b+1)*chunk) for every region, in index order."""
        b = wp.tid()
        start = particle_start + b * chunk
        stop = wp.min(start + chunk, particle_start + particle_count)
        for r in range(region_lower.shape[0]):
            lo = region_lower[r]
            hi = region_upper[r]
            count = int(0)
            touch = int(0)
            bridge = int(0)
            mass = wp.float64(0.0)
            ke_t = wp.float64(0.0)
            ke_r = wp.float64(0.0)
            force = wp.float64(0.0)
            for i in range(start, stop):
                if inside(x[i], lo, hi):
                    m = wp.float64(particle_mass[i])
                    rad = wp.float64(particle_radius[i])
                    vi = v[i]
                    wi = w[i]
                    count += 1
                    touch += touch_count[i]
                    bridge += bridge_count[i]
                    mass += m
                    ke_t += wp.float64(0.5) * m * wp.float64(wp.dot(vi, vi))
                    ke_r += wp.float64(0.2) * m * rad * rad * wp.float64(wp.dot(wi, wi))
                    force += wp.float64(force_sum[i])
            partial_out[b, r, 0] = wp.float64(count)
            partial_out[b, r, 1] = mass
            partial_out[b, r, 2] = ke_t
            partial_out[b, r, 3] = ke_r
            partial_out[b, r, 4] = wp.float64(touch)
            partial_out[b, r, 5] = wp.float64(bridge)
            partial_out[b, r, 6] = force

    @wp.kernel(module="unique", enable_backward=False)
    def finish_sums(
        partial_in: wp.array3d(dtype=wp.float64),
        blocks: int,
        # Row selection (recorder): row = step_counter // every - row_base; -1 base writes row 0.
        step_counter: wp.array(dtype=wp.int32),
        every: int,
        row_base: int,
        dt: wp.float64,
        # Out:
        stats_out: wp.array3d(dtype=wp.float64),
        time_out: wp.array(dtype=wp.float64),
        rows_out: wp.array(dtype=wp.int32),
        overflow_out: wp.array(dtype=wp.int32),
    ):
        """Thread (r, q) adds the partial sums in block order and stores them in the selected row."""
        r, q = wp.tid()
        row = int(0)
        if row_base >= 0:
            row = step_counter[0] // every - row_base
        if row < 0 or row >= stats_out.shape[0]:
            overflow_out[0] = 1
            return
        total = wp.float64(0.0)
        for b in range(blocks):
            total += partial_in[b, r, q]
        stats_out[row, r, q] = total
        if r == 0 and q == 0:
            time_out[row] = wp.float64(step_counter[0]) * wp.float64(dt)
            rows_out[0] = row + 1

    return partial_sums, finish_sums


def world_range(model, world=None) -> tuple[int, int]:
    """Index range [start, stop) of the particles of ``world`` (None: every particle).

    Worlds are contiguous (see :meth:`warp_dem.Model.world_slices`), so a per-world reduction is a
    reduction over an index range. Chunked the same way relative to its start, it adds the same
    numbers in the same order as the reduction of that world alone in its own model: bitwise equal.

    Args:
        model: :class:`warp_dem.Model` (or anything with a ``model`` attribute, e.g. a Simulator).
        world: World index in [0, world_count), or None.
    """
    model = getattr(model, "model", model)
    if world is None:
        return 0, int(model.particle_count)
    require(isinstance(world, (int, np.integer)) and not isinstance(world, bool)
            and 0 <= int(world) < model.world_count, "world", world, f"None or an integer in [0, {model.world_count})")
    return tuple(int(v) for v in model.world_slices()[int(world)])


def spatial_world_range(model, world, what) -> tuple[int, int]:
    """:func:`world_range` for a measure of space (a porosity, a profile): ``world=None`` on a model of several
    worlds is refused, since worlds may share space (a batch's do) and their grains would fill one box together."""
    model = getattr(model, "model", model)
    require(world is not None or model.world_count == 1, "world", world,
            f"an integer in [0, {model.world_count}) for {what} of a model of {model.world_count} worlds (they may "
            "share space, as a batch's do: their grains together would make one wrong number)")
    return world_range(model, world)


class RegionReducer:
    """Preallocated two-stage reduction of one simulator over a fixed list of regions.

    Args:
        sim: :class:`warp_dem.Simulator`.
        regions: Sequence of :class:`Region` (or None for everything), length R.
        world: Reduce over the particles of this world only (None: every particle).
    """

    def __init__(self, sim, regions, *, world=None):
        self.sim = sim
        self.regions = [as_region(r) for r in regions]
        model = sim.model
        self.scalar = model.scalar
        self.device = sim.device
        self.world = world
        self.particle_start, stop = world_range(model, world)
        self.particle_count = stop - self.particle_start
        self.lower, self.upper = region_bounds(self.regions, self.scalar, self.device)
        self.blocks, self.chunk = reduce_blocks(self.particle_count)
        self.partial = wp.zeros((self.blocks, len(self.regions), Q_SIZE), dtype=wp.float64, device=self.device)
        self._partial_kernel, self._finish_kernel = make_region_kernels(self.scalar)

    def launch_partial(self):
        """Launch the first stage (device work only)."""
        sim, m = self.sim, self.sim.model
        wp.launch(self._partial_kernel, self.blocks,
                  inputs=[m.particle_radius, m.particle_mass, self.lower, self.upper, self.particle_start,
                          self.particle_count, self.chunk,
                          sim.x, sim.v, sim.w, sim.touch_count, sim.bridge_count, sim.force_sum, self.partial],
                  device=self.device)

    def launch_finish(self, stats_out, time_out, rows_out, overflow_out, *, every=1, row_base=-1):
        """Launch the second stage into row ``step_counter // every - row_base`` (row 0 if row_base < 0)."""
        wp.launch(self._finish_kernel, (len(self.regions), Q_SIZE),
                  inputs=[self.partial, self.blocks, self.sim.step_counter, int(every), int(row_base),
                          float(self.sim.dt), stats_out, time_out, rows_out, overflow_out], device=self.device)

    def compute(self) -> np.ndarray:
        """Reduce now and return the table [R, Q_SIZE] (float64) on the host."""
        dev = self.device
        stats = wp.zeros((1, len(self.regions), Q_SIZE), dtype=wp.float64, device=dev)
        time = wp.zeros(1, dtype=wp.float64, device=dev)
        rows = wp.zeros(1, dtype=wp.int32, device=dev)
        overflow = wp.zeros(1, dtype=wp.int32, device=dev)
        self.launch_partial()
        self.launch_finish(stats, time, rows, overflow)
        return stats.numpy()[0]


def region_stats(sim, regions, *, world=None) -> np.ndarray:
    """Sums over the particles of each region, computed on the device.

    Args:
        sim: :class:`warp_dem.Simulator`.
        regions: Sequence of :class:`Region` (None = every particle), length R; one Region is a sequence of one.
        world: Only the particles of this world (batched models); None: every particle of every world (the totals
            over the worlds).

    Returns:
        float64 array [R, 7]; columns ``Q_COUNT`` (particles), ``Q_MASS`` [kg], ``Q_KE_TRANS`` and
        ``Q_KE_ROT`` [J], ``Q_TOUCH`` (sum of touching contacts per particle), ``Q_BRIDGE`` (sum of
        bridges at a positive gap per particle), ``Q_FORCE`` (sum of ``force_sum`` [N]).
    """
    if regions is None or isinstance(regions, Region):
        regions = [regions]
    require(isinstance(regions, (list, tuple)), "regions", type(regions).__name__,
            "a list of Region (or None for every particle), or one Region")
    return RegionReducer(sim, regions, world=world).compute()


def _one(sim, region, column, world=None) -> float:
    return float(region_stats(sim, [region], world=world)[0, column])


def region_count(sim, region=None, *, world=None) -> int:
    """Number of particles whose centre is in ``region`` (None: all)."""
    return int(round(_one(sim, region, Q_COUNT, world)))


def region_mass(sim, region=None, *, world=None) -> float:
    """Mass of the particles whose centre is in ``region`` [kg]."""
    return _one(sim, region, Q_MASS, world)


def region_kinetic_energy(sim, region=None, *, rotational=True, world=None) -> float:
    """Kinetic energy of the particles in ``region`` [J]: translational plus (default) rotational."""
    s = region_stats(sim, [region], world=world)[0]
    return float(s[Q_KE_TRANS] + (s[Q_KE_ROT] if rotational else 0.0))


def region_contacts(sim, region=None, *, world=None) -> int:
    """Sum over the particles in ``region`` of their touching particle-particle contacts.

    A contact between two particles of the region counts twice (once per particle), one with a
    particle outside counts once: the numerator of the per-region contact number.
    """
    return int(round(_one(sim, region, Q_TOUCH, world)))


def region_mean_contact_force(sim, region=None, *, world=None) -> float:
    """Mean over the particles in ``region`` of the sum of |contact force| on each [N] (NaN if empty).

    The sum is over the particle's touching particle-particle contacts (Hertz, damping, friction and the
    cohesion acting there); wall contacts and liquid bridges at a gap are not in it, as in the contact number.
    """
    s = region_stats(sim, [region], world=world)[0]
    return float(s[Q_FORCE] / s[Q_COUNT]) if s[Q_COUNT] > 0 else math.nan


def bridge_number(sim, region=None, *, world=None) -> float:
    """Liquid bridges at a positive gap per particle in ``region`` (ELB; 0 otherwise; NaN if empty)."""
    s = region_stats(sim, [region], world=world)[0]
    return float(s[Q_BRIDGE] / s[Q_COUNT]) if s[Q_COUNT] > 0 else math.nan
