"""Fabric metrics on the device: contact numbers, their distribution and n_peak, porosity.

Porosity uses the exact volume of each sphere inside the box (not centre counting): a sphere
whose horizontal disc lies inside the box's x/y extent contributes the closed-form spherical
segment between the clipped z limits; a sphere cut by a side face contributes the integral over z
of the exact (closed-form) area of its circular section inside the x/y rectangle, integrated by
composite Simpson's rule in the angle phi = asin(z/R) with ``POROSITY_SIMPSON_INTERVALS`` intervals
(the substitution removes the square-root end singularities; the remaining error is from the few
kinks where a section circle starts to touch a rectangle edge, below 1e-5 of such a sphere's
volume). Sums are accumulated per block in float64 in index order (deterministic).
"""

import functools
import math

import numpy as np
import warp as wp

from ..errors import is_finite, is_whole, require
from ..model import vec3_type
from .regions import Q_COUNT, Q_TOUCH, as_region, reduce_blocks, region_stats, spatial_world_range, world_range

#: Simpson intervals (even) over phi for spheres cut by a side face of a porosity box.
POROSITY_SIMPSON_INTERVALS = 256

#: Standard deviation of the Gaussian kernel over k used by :func:`n_peak` [contacts].
N_PEAK_SIGMA = 1.0
#: Largest ``max_k`` of the contact-number histogram (a sphere among equal ones touches at most 12).
MAX_K = 1000


@wp.func
def _antiderivative_chord(x: wp.float64, r: wp.float64):
    """Integral of sqrt(r^2 - x^2) dx from 0 to x, |x| <= r."""
    s = wp.sqrt(wp.max(r * r - x * x, wp.float64(0.0)))
    t = wp.clamp(x / r, wp.float64(-1.0), wp.float64(1.0))
    return wp.float64(0.5) * (x * s + r * r * wp.asin(t))


@wp.func
def disc_quadrant_area(a: wp.float64, b: wp.float64, r: wp.float64):
    """Area of the disc |p| <= r (centred at the origin) with X <= a and Y <= b [m^2]."""
    zero = wp.float64(0.0)
    if r <= zero or b <= -r or a <= -r:
        return zero
    big_a = wp.min(a, r)
    if b >= r:
        return wp.float64(2.0) * (_antiderivative_chord(big_a, r) - _antiderivative_chord(-r, r))
    c = wp.sqrt(r * r - b * b)
    total = zero
    # |x| < c: the chord [-s, s] is cut at y = b -> length b + s.
    hi = wp.min(c, big_a)
    if hi > -c:
        total += b * (hi + c) + _antiderivative_chord(hi, r) - _antiderivative_chord(-c, r)
    if b > zero:
        # |x| > c: the whole chord (length 2 s) lies below y = b.
        hi = wp.min(-c, big_a)
        if hi > -r:
            total += wp.float64(2.0) * (_antiderivative_chord(hi, r) - _antiderivative_chord(-r, r))
        if big_a > c:
            total += wp.float64(2.0) * (_antiderivative_chord(big_a, r) - _antiderivative_chord(c, r))
    return total


#: 1/3 folded in Python: literal arithmetic inside a Warp function is evaluated in float32 first.
ONE_THIRD = wp.constant(wp.float64(1.0 / 3.0))


@wp.func
def disc_rectangle_area(x0: wp.float64, x1: wp.float64, y0: wp.float64, y1: wp.float64, r: wp.float64):
    """Area of the disc |p| <= r inside the rectangle [x0, x1] x [y0, y1] (origin-centred coordinates)."""
    return (disc_quadrant_area(x1, y1, r) - disc_quadrant_area(x0, y1, r) - disc_quadrant_area(x1, y0, r)
            + disc_quadrant_area(x0, y0, r))


@wp.func
def sphere_box_volume(cx: wp.float64, cy: wp.float64, cz: wp.float64, radius: wp.float64,
                      lo_x: wp.float64, lo_y: wp.float64, lo_z: wp.float64,
                      hi_x: wp.float64, hi_y: wp.float64, hi_z: wp.float64, intervals: int):
    """Volume of the sphere (centre c, radius R) inside the box [lo, hi] [m^3]."""
    zero = wp.float64(0.0)
    z_lo = wp.max(lo_z - cz, -radius)
    z_hi = wp.min(hi_z - cz, radius)
    if z_hi <= z_lo:
        return zero
    if cx + radius <= lo_x or cx - radius >= hi_x or cy + radius <= lo_y or cy - radius >= hi_y:
        return zero
    rr = radius * radius
    third = ONE_THIRD
    if cx - radius >= lo_x and cx + radius <= hi_x and cy - radius >= lo_y and cy + radius <= hi_y:
        # Spherical segment between two planes: pi * int (R^2 - z^2) dz.
        return wp.float64(wp.pi) * (rr * (z_hi - z_lo) - third * (z_hi * z_hi * z_hi - z_lo * z_lo * z_lo))
    x0 = lo_x - cx
    x1 = hi_x - cx
    y0 = lo_y - cy
    y1 = hi_y - cy
    p_lo = wp.asin(wp.clamp(z_lo / radius, wp.float64(-1.0), wp.float64(1.0)))
    p_hi = wp.asin(wp.clamp(z_hi / radius, wp.float64(-1.0), wp.float64(1.0)))
    h = (p_hi - p_lo) / wp.float64(intervals)
    total = zero
    for k in range(intervals + 1):
        phi = p_lo + wp.float64(k) * h
        c = radius * wp.cos(phi)
        f = disc_rectangle_area(x0, x1, y0, y1, c) * c
        weight = wp.float64(2.0)
        if k == 0 or k == intervals:
            weight = wp.float64(1.0)
        elif k % 2 == 1:
            weight = wp.float64(4.0)
        total += weight * f
    return total * h / wp.float64(3.0)


@functools.cache
def make_fabric_kernels(scalar):
    """Build (histogram, solid_volume) kernels for ``scalar``."""
    vec3 = vec3_type(scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def contact_histogram(
        region_lower: vec3,
        region_upper: vec3,
        max_k: int,
        particle_start: int,
        x: wp.array(dtype=vec3),
        touch_count: wp.array(dtype=wp.int32),
        hist_out: wp.array(dtype=wp.int32),
    ):
        """hist[min(k, max_k)] += 1 for every particle (from particle_start) in the region (integer atomics)."""
        i = particle_start + wp.tid()
        p = x[i]
        if (p[0] >= region_lower[0] and p[1] >= region_lower[1] and p[2] >= region_lower[2]
                and p[0] < region_upper[0] and p[1] < region_upper[1] and p[2] < region_upper[2]):
            k = wp.clamp(touch_count[i], 0, max_k)
            wp.atomic_add(hist_out, k, 1)

    @wp.kernel(module="unique", enable_backward=False)
    def solid_volume(
        box_lower: wp.vec3d,
        box_upper: wp.vec3d,
        particle_start: int,
        particle_count: int,
        chunk: int,
        intervals: int,
        particle_radius: wp.array(dtype=scalar),
        x: wp.array(dtype=vec3),
        partial_out: wp.array(dtype=wp.float64),
    ):
        """Thread b sums the in-box volumes of particles start + [b*chunk, (b+1)*chunk) in index order."""
        b = wp.tid()
        start = particle_start + b * chunk
        stop = wp.min(start + chunk, particle_start + particle_count)
        total = wp.float64(0.0)
        for i in range(start, stop):
            p = x[i]
            total += sphere_box_volume(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]),
                                       wp.float64(particle_radius[i]), box_lower[0], box_lower[1], box_lower[2],
                                       box_upper[0], box_upper[1], box_upper[2], intervals)
        partial_out[b] = total

    return contact_histogram, solid_volume


def average_contact_number(sim, region=None, *, world=None) -> float:
    """Average contact number n_ca = 2 N_contacts / N_particles, per region by centre.

    For a region, each particle's touching particle-particle contacts (``sim.touch_count``, overlap
    > 0) are summed over the particles whose centre is in the region and divided by their number;
    for the whole system this is exactly 2 N_contacts / N. Bridges at a positive gap are not
    counted (see :func:`warp_dem.metrics.bridge_number`).

    Args:
        sim: :class:`warp_dem.Simulator`.
        region: :class:`Region` or None (every particle).
        world: Only the particles of this world (batched models); None: every particle.

    Returns:
        n_ca [-]; NaN if the region holds no particle.
    """
    s = region_stats(sim, [region], world=world)[0]
    return float(s[Q_TOUCH] / s[Q_COUNT]) if s[Q_COUNT] > 0 else math.nan


def contact_number_histogram(sim, region=None, max_k=20, *, world=None) -> np.ndarray:
    """Particles with k touching contacts, k = 0..max_k (k > max_k counted in the last bin), int64 [max_k+1].

    ``world``: only the particles of this world (batched models); None: every particle.
    """
    require(is_whole(max_k) and 1 <= int(max_k) <= MAX_K, "max_k", max_k, f"a whole number in [1, {MAX_K}]")
    reg = as_region(region)
    scalar, vec3 = sim.model.scalar, sim.model.vec3
    hist = wp.zeros(int(max_k) + 1, dtype=wp.int32, device=sim.device)
    kernel, _ = make_fabric_kernels(scalar)
    start, stop = world_range(sim.model, world)
    wp.launch(kernel, stop - start,
              inputs=[vec3(*reg.lower), vec3(*reg.upper), int(max_k), start, sim.x, sim.touch_count, hist],
              device=sim.device)
    return hist.numpy().astype(np.int64)


def contact_number_distribution(sim, region=None, max_k=20, *, world=None) -> np.ndarray:
    """Fraction of the particles in ``region`` with k touching contacts, k = 0..max_k.

    Args:
        sim: :class:`warp_dem.Simulator`.
        region: :class:`Region` or None.
        max_k: Largest k listed; particles with more contacts are counted at ``max_k``.
        world: Only the particles of this world (batched models); None: every particle.

    Returns:
        float64 array [max_k + 1] summing to 1 (all zeros if the region is empty).
    """
    hist = contact_number_histogram(sim, region, max_k, world=world)
    total = hist.sum()
    return hist / total if total > 0 else np.zeros(len(hist))


def n_peak(distribution, sigma=N_PEAK_SIGMA) -> float:
    """Peak of the smoothed contact-number distribution [contacts].

    The distribution over k = 0, 1, ... is convolved with a Gaussian kernel of standard deviation
    ``sigma`` (in contacts; zero padding at the ends), and the peak is refined to sub-integer
    precision by the vertex of the parabola through the maximum and its two neighbours.

    Args:
        distribution: Fractions (or counts) per k, shape [K].
        sigma: Smoothing width [contacts], >= 0 (0: no smoothing).

    Returns:
        k of the peak (float); NaN for an all-zero distribution.
    """
    from scipy.ndimage import gaussian_filter1d

    require(is_finite(sigma) and sigma >= 0, "sigma", sigma, ">= 0 contacts (0: no smoothing)")
    d = np.asarray(distribution, dtype=np.float64)
    require(d.ndim == 1, "distribution.shape", d.shape, "[K], one fraction (or count) per k")
    require(bool(np.all(np.isfinite(d) & (d >= 0))), "distribution", d.tolist(), "finite values >= 0 per k")
    if d.size == 0 or not np.any(d > 0):
        return math.nan
    s = gaussian_filter1d(d, float(sigma), mode="constant", cval=0.0) if sigma > 0 else d
    k = int(np.argmax(s))
    if 0 < k < len(s) - 1:
        a, b, c = s[k - 1], s[k], s[k + 1]
        denom = a - 2.0 * b + c
        if denom < 0:
            return float(k + 0.5 * (a - c) / denom)
    return float(k)


def solid_volume(sim, region, *, world=None, _what="a solid volume") -> float:
    """Volume of the particles inside the box ``region`` (exact sphere-box intersections) [m^3].

    ``world``: only the particles of this world (batched models); None (one world only): every particle.
    """
    reg = as_region(region)
    start, stop = spatial_world_range(sim.model, world, _what)
    n = stop - start
    blocks, chunk = reduce_blocks(n)
    partial = wp.zeros(blocks, dtype=wp.float64, device=sim.device)
    _, kernel = make_fabric_kernels(sim.model.scalar)
    wp.launch(kernel, blocks,
              inputs=[wp.vec3d(*reg.lower), wp.vec3d(*reg.upper), start, n, chunk, POROSITY_SIMPSON_INTERVALS,
                      sim.model.particle_radius, sim.x, partial], device=sim.device)
    return float(np.sum(partial.numpy()))  # block sums in fixed order: deterministic


def porosity(sim, region, *, world=None) -> float:
    """Porosity of the box ``region``: 1 - (solid volume inside it) / (box volume).

    Solid volume from exact sphere-box intersection volumes (see the module notes). Overlaps
    between touching spheres are counted twice (negligible at DEM overlaps).

    Args:
        sim: :class:`warp_dem.Simulator`.
        region: Finite :class:`Region` (e.g. the heap's bottom layer, one largest diameter thick).
        world: Only the particles of this world (batched models: required there); None: every particle.

    Returns:
        Porosity [-].
    """
    reg = as_region(region)
    require(reg.volume < 1e30, "region", region, "a finite box")
    return 1.0 - solid_volume(sim, reg, world=world, _what="a porosity") / reg.volume
