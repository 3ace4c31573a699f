"""Surface profiles (device), deformation index, volumes and losses, shear angle and angle of repose.

The profile h(x) is the height of the highest particle top (z + R) among the particles whose
centre is in a region, in equal bins along x; it is computed on the device with a float atomic
max (max is exact and order independent, so the result is deterministic). Empty bins are NaN.
The angle fits are host NumPy on that small profile.
"""

import functools
import math

import numpy as np
import warp as wp

from ..errors import checked_points, checked_radii, checked_slot_edges, is_finite, is_real, is_whole, require
from ..model import vec3_type
from .regions import as_region, spatial_world_range

#: Shear angle: the chord ends where the surface first reaches this fraction of its highest level.
SA_LEVEL = 0.95

#: Angle of repose: flank points between these fractions of the heap height are fitted.
AOR_LOW = 0.10
AOR_HIGH = 0.90

#: Angle of repose: a flank whose straight line explains less of its bins' height variance than this (r^2)
#: is no flank, and gives NaN: e.g. the toe of a young heap, whose slopes are still inside the stream window
#: (three bumpy bins of coarse grains fitted at 6 deg beside a 35 deg heap).
AOR_MIN_R2 = 0.5

#: Angle of repose: particles faster than this are treated as the falling stream and ignored
#: (only when velocities are given) [m/s].
AOR_STREAM_SPEED = 0.5

#: Angle of repose: bins whose centre is within the slot's x-range widened on each side by this many
#: largest particle diameters are excluded (the falling stream over the slot, whose particles reach
#: up to a radius past the slot edges).
AOR_STREAM_MARGIN = 1.0

_EMPTY = -1.0e30


@functools.cache
def make_profile_kernels(scalar):
    """Build (fill_row, profile_max) kernels for ``scalar``."""
    vec3 = vec3_type(scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def fill_row(step_counter: wp.array(dtype=wp.int32), every: int, row_base: int, value: scalar,
                 heights_out: wp.array2d(dtype=scalar)):
        """Set row ``step_counter // every - row_base`` (row 0 if row_base < 0) to ``value``."""
        k = wp.tid()
        row = int(0)
        if row_base >= 0:
            row = step_counter[0] // every - row_base
        if row >= 0 and row < heights_out.shape[0]:
            heights_out[row, k] = value

    @wp.kernel(module="unique", enable_backward=False)
    def profile_max(
        region_lower: vec3,
        region_upper: vec3,
        x_min: scalar,
        bin_width: scalar,
        bins: int,
        particle_start: int,
        particle_radius: wp.array(dtype=scalar),
        x: wp.array(dtype=vec3),
        step_counter: wp.array(dtype=wp.int32),
        every: int,
        row_base: int,
        heights_out: wp.array2d(dtype=scalar),
    ):
        """heights[row, bin(x)] = max(z + R) over the particles (from particle_start) whose centre is in the region."""
        i = particle_start + wp.tid()
        row = int(0)
        if row_base >= 0:
            row = step_counter[0] // every - row_base
        if row < 0 or row >= heights_out.shape[0]:
            return
        p = x[i]
        if (p[0] >= region_lower[0] and p[1] >= region_lower[1] and p[2] >= region_lower[2]
                and p[0] < region_upper[0] and p[1] < region_upper[1] and p[2] < region_upper[2]):
            k = int(wp.floor((p[0] - x_min) / bin_width))
            # The quotient's rounding can move a centre on an edge into the bin below (or above): the bins
            # are half open, [x_min + k w, x_min + (k + 1) w), as the regions are.
            if x_min + scalar(k + 1) * bin_width <= p[0]:
                k = k + 1
            elif x_min + scalar(k) * bin_width > p[0]:
                k = k - 1
            if k >= 0 and k < bins:
                wp.atomic_max(heights_out, row, k, p[2] + particle_radius[i])

    return fill_row, profile_max


def bin_centres(x_min, x_max, bins) -> np.ndarray:
    """Centres of ``bins`` equal bins over [x_min, x_max) [m], shape [bins]."""
    edges = np.linspace(float(x_min), float(x_max), int(bins) + 1)
    return 0.5 * (edges[:-1] + edges[1:])


def launch_profile(positions, radii, region, x_min, x_max, bins, heights, *, step_counter=None, every=1,
                   row_base=-1, device=None, particle_range=None):
    """Launch the profile kernels into ``heights`` (device work only; see :func:`binned_top_heights`).

    ``particle_range``: (start, stop) index range of the particles that count (a world of a batched
    model, see :func:`warp_dem.metrics.regions.world_range`); None: all of them.
    """
    reg = as_region(region)
    scalar = radii.dtype
    vec3 = vec3_type(scalar)
    fill_row, profile_max = make_profile_kernels(scalar)
    if step_counter is None:
        step_counter = wp.zeros(1, dtype=wp.int32, device=device)
    width = (float(x_max) - float(x_min)) / int(bins)
    wp.launch(fill_row, int(bins), inputs=[step_counter, int(every), int(row_base), scalar(_EMPTY), heights],
              device=device)
    n = positions.shape[0]
    start, stop = (0, n) if particle_range is None else (int(v) for v in particle_range)
    require(0 <= start <= stop <= n, "particle_range", particle_range, f"(start, stop) with 0 <= start <= stop <= {n}")
    wp.launch(profile_max, max(stop - start, 0),
              inputs=[vec3(*reg.lower), vec3(*reg.upper), scalar(x_min), scalar(width), int(bins), start, radii,
                      positions,
                      step_counter, int(every), int(row_base), heights], device=device)


def _device_arrays(positions, radii, device):
    if isinstance(positions, wp.array):
        scalar = getattr(positions.dtype, "_wp_scalar_type_", None)
        require(positions.ndim == 1 and getattr(positions.dtype, "_length_", 0) == 3 and scalar in (wp.float32,
                wp.float64), "positions", f"a Warp array of {positions.dtype.__name__}, shape {positions.shape}",
                "a 1-d Warp array of vec3f or vec3d (sim.x), or host values of shape [N, 3] [m]")
        device = positions.device
        if not isinstance(radii, wp.array):
            radii = wp.array(np.ascontiguousarray(checked_radii(radii, positions.shape[0])), dtype=scalar,
                             device=device)
        else:
            require(radii.shape == (positions.shape[0],), "radii.shape", radii.shape,
                    f"({positions.shape[0]},), one radius per position (a Warp array)")
            require(radii.dtype == scalar, "radii", f"a Warp array of {radii.dtype.__name__}",
                    f"{scalar.__name__}, the positions' precision")
        return positions, radii, device
    pos = checked_points(positions, "positions")
    rad = checked_radii(radii.numpy() if isinstance(radii, wp.array) else radii, len(pos))
    device = wp.get_device(device if device is not None else "cpu")
    return (wp.array(pos, dtype=wp.vec3d, device=device), wp.array(np.ascontiguousarray(rad), dtype=wp.float64,
                                                                   device=device), device)


def binned_top_heights(positions, radii, region, x_min, x_max, bins, *, device=None,
                       particle_range=None) -> np.ndarray:
    """Height of the highest particle top per x bin, computed on the device.

    Args:
        positions: Centres [m], shape [N, 3]: a Warp vec3 array, or host values (copied to ``device``).
        radii: Radii [m], shape [N], in the order of ``positions`` (Warp array of the same scalar type, or host values).
        region: :class:`Region` (membership by centre) or None.
        x_min: Left edge of the first bin [m].
        x_max: Right edge of the last bin [m], > x_min.
        bins: Number of bins, >= 1.
        device: Device for host inputs (default "cpu").
        particle_range: (start, stop) index range of the particles that count; None: all.

    Returns:
        float64 heights [m], shape [bins]; NaN in empty bins.
    """
    require(is_whole(bins) and int(bins) >= 1, "bins", bins, "a whole number >= 1")
    require(is_finite(x_min), "x_min", x_min, "a finite number [m]")
    require(is_finite(x_max) and float(x_max) > float(x_min), "x_max", x_max, f"finite and > x_min={x_min} [m]")
    pos, rad, dev = _device_arrays(positions, radii, device)
    heights = wp.zeros((1, int(bins)), dtype=rad.dtype, device=dev)
    launch_profile(pos, rad, region, x_min, x_max, bins, heights, device=dev, particle_range=particle_range)
    h = heights.numpy()[0].astype(np.float64)
    h[h < 0.5 * _EMPTY] = np.nan
    return h


def surface_profile(sim, x_min, x_max, bins, region=None, *, world=None) -> np.ndarray:
    """Surface profile h(x) of the material in ``region`` (e.g. the upper box) [m].

    Args:
        sim: :class:`warp_dem.Simulator`.
        x_min: Left edge of the first bin [m].
        x_max: Right edge of the last bin [m].
        bins: Number of bins (about one mean diameter wide is the study's choice).
        region: :class:`Region` whose particles (by centre) make the surface, or None.
        world: Only the particles of this world (batched models: required there); None: every particle.

    Returns:
        float64 heights of the highest particle top per bin [m], shape [bins]; NaN where empty.
        Bin centres: :func:`bin_centres` (x_min, x_max, bins).
    """
    return binned_top_heights(sim.x, sim.model.particle_radius, region, x_min, x_max, bins,
                              particle_range=spatial_world_range(sim.model, world, "a surface profile"))


# ---------------------------------------------------------------------- profile scalars (host)
def _filled(profile_h, floor_z):
    h = np.asarray(profile_h, dtype=np.float64)
    return np.maximum(np.where(np.isnan(h), floor_z, h), floor_z)


def slot_strip(profile_x, slot_edges):
    """Boolean mask [B] of the bins whose centres ``profile_x`` [m] lie in ``slot_edges`` (x_lo, x_hi) [m]: the
    strip over the slot that :func:`deformation_index` and its H0 use. A slot narrower than a bin gets the bin over
    its centre (an empty strip would make DI undefined)."""
    px = np.asarray(profile_x, dtype=np.float64)
    lo, hi = slot_edges
    strip = (px >= lo) & (px <= hi)
    if not strip.any() and len(px):
        strip[np.argmin(np.abs(px - 0.5 * (lo + hi)))] = True
    return strip


def strip_height(profile_h, strip, floor_z=0.0):
    """Mean surface height above the floor over ``strip`` (a :func:`slot_strip` mask) [m]: empty bins (NaN) and
    heights below the floor count as the floor. ``profile_h`` [m] has shape [B] or [T, B]; the result is a float
    or shape [T]; H0 of :func:`deformation_index` is its value at gate opening."""
    h = _filled(profile_h, floor_z)
    return h[..., strip].mean(axis=-1) - float(floor_z)


def deformation_index(profile_h, H0, strip, *, profile_x=None, floor_z=0.0) -> float:
    """Deformation index DI = H_L / H_0: settlement of the surface above the slot over the fill height.

    Args:
        profile_h: Surface heights [m], shape [B] (NaN = empty bin = floor).
        H0: Initial fill height above the floor [m], > 0.
        strip: The centre strip: with ``profile_x`` an (x_lo, x_hi) range [m] of bin centres;
            otherwise a slice, index array or boolean mask over the bins.
        profile_x: Bin centres [m], shape [B], or None.
        floor_z: Height of the upper-box floor [m].

    Returns:
        DI in [0, 1] (0: no settlement, 1: the strip is empty down to the floor).
    """
    require(_positive(H0), "H0", H0, "finite and > 0 m")
    h = _filled(profile_h, floor_z)
    if profile_x is not None:
        x = np.asarray(profile_x, dtype=np.float64)
        require(x.shape == h.shape, "profile_x.shape", x.shape, f"{h.shape}, one centre per bin of profile_h")
        lo, hi = strip
        sel = (x >= lo) & (x <= hi)
    else:
        sel = strip
    values = h[sel]
    require(np.size(values) > 0, "strip", strip, "a non-empty set of bins")
    height = float(np.mean(values)) - float(floor_z)
    return float(np.clip((float(H0) - height) / float(H0), 0.0, 1.0))


def _positive(value) -> bool:
    """A finite number > 0 (a 0-d or one-element array too), not a bool or a string."""
    if isinstance(value, (bool, str)):
        return False
    try:
        return math.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
        return False


def profile_volume(profile_h, bin_width, floor_z, depth) -> float:
    """Volume under the surface profile: sum((h - floor) * bin_width) * depth [m^3] (NaN bins = floor).

    ``bin_width`` [m] and ``depth`` [m] (the box's extent across the profile) are > 0.
    """
    require(_positive(bin_width), "bin_width", bin_width, "> 0 m")
    require(_positive(depth), "depth", depth, "> 0 m")
    h = _filled(profile_h, floor_z)
    return float(np.sum(h - float(floor_z)) * float(bin_width) * float(depth))


def mass_loss(mass, mass0):
    """Mass loss 1 - m(t)/m(0) [-] (float or array); ``mass0`` [kg] > 0."""
    require(_positive(mass0), "mass0", mass0, "> 0 kg (the upper box's mass at gate opening)")
    return 1.0 - np.asarray(mass, dtype=np.float64) / float(mass0) if np.ndim(mass) else 1.0 - float(mass) / mass0


def volumetric_loss(volume, volume0):
    """Volumetric loss 1 - V(t)/V_0 [-] (float or array); ``volume0`` [m^3] > 0."""
    require(_positive(volume0), "volume0", volume0,
            "> 0 m^3 (the upper box's volume at gate opening)")
    return (1.0 - np.asarray(volume, dtype=np.float64) / float(volume0) if np.ndim(volume)
            else 1.0 - float(volume) / volume0)


def loss_difference(mass_loss_value, volumetric_loss_value):
    """Mass loss minus volumetric loss [-] (float, or an array where either is one)."""
    if np.ndim(mass_loss_value) or np.ndim(volumetric_loss_value):
        return np.subtract(np.asarray(mass_loss_value, dtype=np.float64),
                           np.asarray(volumetric_loss_value, dtype=np.float64))
    return float(mass_loss_value) - float(volumetric_loss_value)


def loss_ratio(mass_loss_value, volumetric_loss_value):
    """Mass loss over volumetric loss [-] (NaN where the volumetric loss is 0)."""
    ml = np.asarray(mass_loss_value, dtype=np.float64)
    vl = np.asarray(volumetric_loss_value, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(vl != 0, ml / np.where(vl != 0, vl, 1.0), np.nan)
    return r if np.ndim(r) else float(r)


def bulk_density_upper(mass_upper, volume):
    """Bulk density of the upper box m_upper / V [kg/m^3] (NaN for V = 0)."""
    m = np.asarray(mass_upper, dtype=np.float64)
    v = np.asarray(volume, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(v > 0, m / np.where(v > 0, v, 1.0), np.nan)
    return r if np.ndim(r) else float(r)


def _line_fit(x, h):
    """Least squares h = a + b x -> (slope b, r2, rms residual)."""
    if len(x) < 2 or np.ptp(x) == 0:
        return math.nan, math.nan, math.nan
    b, a = np.polyfit(x, h, 1)
    res = h - (a + b * x)
    ss_tot = float(np.sum((h - h.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res**2)) / ss_tot if ss_tot > 0 else 1.0
    return float(b), r2, float(np.sqrt(np.mean(res**2)))


def _shear_side(x, h, edge, floor_z, level, fit_includes_edge):
    """One side: x ordered outward from the slot edge."""
    out = dict(chord_deg=math.nan, fit_deg=math.nan, r2=math.nan, rms=math.nan, x_top=math.nan, h_top=math.nan,
               span=math.nan, n_points=0)
    if len(x) == 0:
        return out
    rise = h - floor_z
    top = float(np.max(rise))
    if top <= 0:
        return out
    k = int(np.argmax(rise >= level * top))
    run = abs(float(x[k]) - edge)
    out["x_top"], out["h_top"], out["span"] = float(x[k]), float(h[k]), run
    out["chord_deg"] = math.degrees(math.atan2(float(rise[k]), run))
    fx, fh = x[: k + 1], h[: k + 1]
    if fit_includes_edge:
        fx, fh = np.concatenate([[edge], fx]), np.concatenate([[floor_z], fh])
    slope, r2, rms = _line_fit(fx, fh)
    out["n_points"] = len(fx)
    if not math.isnan(slope):
        out["fit_deg"] = math.degrees(math.atan(abs(slope)))
        out["r2"], out["rms"] = r2, rms
    return out


def shear_angle(profile_x, profile_h, slot_edges, floor_z, *, level=SA_LEVEL, fit_includes_edge=True) -> dict:
    """Shear angle of the slopes left in the upper box, per side of the slot (REFERENCE section 4).

    Chord rule: on each side, the chord from the slot edge at floor level to the first bin (going
    outward from the slot, over the bins that lie wholly outside it; ``profile_x`` are equal bins'
    centres) where the remaining surface reaches ``level`` (95%) of its highest level on that side.
    A least-squares line over the same span is reported too: the bins from the slot edge to that point
    plus (``fit_includes_edge``, default) the chord's start, the slot edge at floor level, where the
    remaining surface meets the floor. A surface that has not dropped by the slot (a run stopped before the
    flow formed its slopes, or an arch) gives the chord to the first bin outside the slot, near 90 deg: the
    value the study reports for arching cases, not an undefined one.

    Args:
        profile_x: Bin centres [m], shape [B].
        profile_h: Surface heights [m], shape [B] (NaN = empty = floor).
        slot_edges: (x_left, x_right) of the slot [m].
        floor_z: Height of the upper-box floor [m].
        level: Fraction of the side's highest level that ends the chord.
        fit_includes_edge: Include the point (slot edge, floor_z) in the least-squares fit.

    Returns:
        dict with ``left`` and ``right`` (each: chord_deg, fit_deg, r2, rms, x_top, h_top, span [m],
        n_points) and the two-side means ``chord_deg`` (the SA), ``fit_deg``; sides without
        material give NaN and are left out of the means.
    """
    x = np.asarray(profile_x, dtype=np.float64)
    h = _filled(profile_h, floor_z)
    require(x.ndim == 1 and x.shape == h.shape, "profile_x.shape", x.shape,
            f"{h.shape}, one centre per bin of profile_h")
    x_l, x_r = checked_slot_edges(slot_edges)
    require(is_real(level) and 0 < float(level) <= 1, "level", level, "0 < level <= 1 (of the highest level)")
    # A side's bins lie wholly outside the slot: a bin over the slot's edge has a run of less than half a bin
    # (0 when its centre is on the edge, a vertical chord) and part of its top over the emptied slot.
    half_bin = 0.5 * (x[-1] - x[0]) / (len(x) - 1) if len(x) > 1 else 0.0
    slack = 1e-9 * max(half_bin, abs(x_l), abs(x_r))
    left = x + half_bin <= x_l + slack
    right = x - half_bin >= x_r - slack
    order_l = np.argsort(-x[left])
    order_r = np.argsort(x[right])
    sides = {"left": _shear_side(x[left][order_l], h[left][order_l], x_l, floor_z, level, fit_includes_edge),
             "right": _shear_side(x[right][order_r], h[right][order_r], x_r, floor_z, level, fit_includes_edge)}
    result = dict(sides)
    for key in ("chord_deg", "fit_deg"):
        vals = [s[key] for s in sides.values() if not math.isnan(s[key])]
        result[key] = float(np.mean(vals)) if vals else math.nan
    return result


def _flank(h, use, h_low, h_high, outward):
    """Bins of one heap flank: walking away from the peak (``outward`` = +1 right, -1 left) over the
    usable bins, those between ``h_low`` and ``h_high`` up to the heap's foot, the first usable bin below
    ``h_low``. Particles that rolled out beyond the foot (a gap, then isolated grains on the floor) are
    not part of the flank and would flatten the fit."""
    sel = np.zeros(len(h), dtype=bool)
    idx = np.flatnonzero(use)
    for k in (idx if outward > 0 else idx[::-1]):
        if h[k] < h_low:
            break
        sel[k] = h[k] <= h_high
    return sel


def angle_of_repose(positions, radii, region, *, x_min=None, x_max=None, bins=None, slot_edges=None,
                    floor_z=None, velocities=None, stream_speed=AOR_STREAM_SPEED, stream_margin=AOR_STREAM_MARGIN,
                    exclude_slot=None, low=AOR_LOW, high=AOR_HIGH, min_r2=AOR_MIN_R2, device=None) -> dict:
    """Angle of repose of the heap in the lower box: straight-line fits of both flanks.

    The heap profile (highest particle top per bin, on the device) is taken over the particles whose
    centre is in ``region``. The falling stream is ignored twice over: with ``velocities``, particles
    faster than ``stream_speed`` are dropped, and with ``slot_edges`` the bins within the slot's x-range
    widened by ``stream_margin`` largest diameters are excluded. The heap height H is the highest
    remaining bin above the floor; the peak is the slot centre (or the highest bin without a slot). On
    each side of the peak the bins with height between ``low`` H and ``high`` H, from the peak out to the
    heap's foot (the first bin below ``low`` H), are fitted by least squares, and the angle is
    atan(|slope|). Both flanks are averaged; a side without two such bins, or whose fit is no flank
    (r^2 below ``min_r2``, or rising away from the peak), gives NaN (e.g. early in the discharge, before a
    heap wider than the stream window has formed).

    Args:
        positions: Centres [m], shape [N, 3] (Warp array or host values).
        radii: Radii [m], shape [N], in the order of ``positions``: from a simulator, pass ``sim.x`` with
            ``sim.model.particle_radius`` (a simulator that re-sorts its particles keeps both in its own order;
            the scene's model keeps the original one).
        region: The lower box, a :class:`Region`.
        x_min, x_max: Profile range [m]; default the region's x extent.
        bins: Number of bins; default about one mean diameter wide.
        slot_edges: (x_left, x_right) of the slot [m] (the stream window), or None.
        floor_z: Lower-box floor height [m]; default the region's lower z.
        velocities: Velocities [m/s], shape [N, 3], in the order of ``positions`` (``sim.v``), to drop the
            stream, or None.
        stream_speed: Speed above which a particle is part of the stream [m/s].
        stream_margin: Widening of the excluded slot window on each side [largest particle diameters].
        exclude_slot: Exclude the bins over the slot (default True when ``slot_edges`` is given).
        low, high: Fitting window as fractions of the heap height.
        min_r2: Least r^2 of a flank's fit, in [0, 1] (0: every fit is taken).
        device: Device for host inputs.

    Returns:
        dict: ``aor_deg`` (mean of the flanks), ``left`` / ``right`` (angle_deg, r2, rms, n_points, and
        where fitted ``x_fit`` [m] / ``z_fit`` [m]: the fitted line at the fitted bins of least and greatest x;
        ``rejected``: why a fit of two or more bins gave NaN),
        ``heap_height`` [m] (of the highest bin outside the excluded stream window, so below the peak
        a heap has under the slot), ``peak_x`` [m], ``profile_x``, ``profile_h``.
    """
    require(is_real(low) and is_real(high) and 0 <= float(low) < float(high) <= 1, "low, high", (low, high),
            "0 <= low < high <= 1 (fractions of the heap's height)")
    require(is_real(min_r2) and 0 <= float(min_r2) <= 1, "min_r2", min_r2, "0 <= min_r2 <= 1")
    require(is_finite(stream_speed) and stream_speed > 0, "stream_speed", stream_speed, "finite and > 0 m/s")
    require(is_finite(stream_margin) and stream_margin >= 0, "stream_margin", stream_margin,
            "finite and >= 0 (largest particle diameters)")
    slot_edges = None if slot_edges is None else checked_slot_edges(slot_edges)
    reg = as_region(region)
    x_min = reg.lower[0] if x_min is None else float(x_min)
    x_max = reg.upper[0] if x_max is None else float(x_max)
    floor_z = reg.lower[2] if floor_z is None else float(floor_z)
    r_host = radii.numpy() if isinstance(radii, wp.array) else np.asarray(radii, dtype=np.float64)
    margin = float(stream_margin) * 2.0 * float(np.max(r_host)) if np.size(r_host) else 0.0
    if bins is None:
        bins = max(3, int(round((x_max - x_min) / (2.0 * float(np.mean(r_host)))))) if np.size(r_host) else 3
    if velocities is not None:
        pos = checked_points(positions.numpy() if isinstance(positions, wp.array) else positions, "positions")
        vel = velocities.numpy() if isinstance(velocities, wp.array) else np.asarray(velocities, dtype=np.float64)
        require(vel.shape == pos.shape, "velocities.shape", vel.shape, f"{pos.shape}, one velocity per position [m/s]")
        keep = np.linalg.norm(vel.reshape(-1, 3), axis=1) <= stream_speed
        dev = positions.device if isinstance(positions, wp.array) else device
        positions = pos.reshape(-1, 3)[keep].astype(np.float64)
        radii = np.broadcast_to(r_host, (len(keep),))[keep].astype(np.float64)
        device = dev
    x = bin_centres(x_min, x_max, bins)
    h = _filled(binned_top_heights(positions, radii, reg, x_min, x_max, bins, device=device), floor_z) - floor_z
    use = np.ones(len(x), dtype=bool)
    exclude_slot = (True if exclude_slot is None else bool(exclude_slot)) and slot_edges is not None
    if exclude_slot:
        use &= ~((x >= float(slot_edges[0]) - margin) & (x <= float(slot_edges[1]) + margin))
    result = dict(aor_deg=math.nan, heap_height=math.nan, peak_x=math.nan, profile_x=x, profile_h=h + floor_z,
                  left=dict(angle_deg=math.nan, r2=math.nan, rms=math.nan, n_points=0),
                  right=dict(angle_deg=math.nan, r2=math.nan, rms=math.nan, n_points=0))
    if not np.any(use & (h > 0)):
        return result
    hh = np.where(use, h, -np.inf)
    k_peak = int(np.argmax(hh))
    height = float(hh[k_peak])
    peak_x = float(x[k_peak])
    if exclude_slot:
        peak_x = 0.5 * (float(slot_edges[0]) + float(slot_edges[1]))
    result["heap_height"], result["peak_x"] = height, peak_x
    angles = []
    for name, side in (("left", x < peak_x), ("right", x > peak_x)):
        sel = _flank(h, use & side, low * height, high * height, outward=-1 if name == "left" else 1)
        slope, r2, rms = _line_fit(x[sel], h[sel])
        rising = not math.isnan(slope) and slope * (1 if name == "left" else -1) < 0
        if rising or r2 < float(min_r2):
            why = "rises away from the peak" if rising else f"r2 {r2:.2f} < min_r2 {float(min_r2):g}"
            result[name] = dict(angle_deg=math.nan, r2=r2, rms=rms, n_points=int(sel.sum()), rejected=why)
        elif not math.isnan(slope):
            angle = math.degrees(math.atan(abs(slope)))
            angles.append(angle)
            # The fitted line over the fitted bins (x [m], absolute z [m]), to draw what was fitted.
            xs, hs = x[sel], h[sel]
            ends = np.array([xs.min(), xs.max()])
            z_ends = floor_z + float(hs.mean()) + slope * (ends - float(xs.mean()))
            result[name] = dict(angle_deg=angle, r2=r2, rms=rms, n_points=int(sel.sum()), x_fit=tuple(ends.tolist()),
                                z_fit=tuple(z_ends.tolist()))
    result["aor_deg"] = float(np.mean(angles)) if angles else math.nan
    return result


def flow_time(times, upper_mass, m0, *, t_open=0.0, tol=1e-3, window=0.05) -> float:
    """Flow time: from gate opening until the upper-box mass stops changing.

    The mass has stopped when it changes by less than ``tol`` (0.1%) of the initial mass over every
    later ``window`` (0.05 s) of the record. The flow ends at the start of the first window of that
    final still stretch (found by interpolating m(t + window) on the samples).

    Args:
        times: Sample times [s], increasing, shape [T].
        upper_mass: Upper-box mass at those times [kg], shape [T].
        m0: Initial upper-box mass [kg], > 0.
        t_open: Time the gate opened [s].
        tol: Change threshold as a fraction of ``m0``.
        window: Window length [s].

    Returns:
        Flow time [s]; 0 if the mass never changed after ``t_open``; NaN if it is still changing at
        the end of the record (the last full window).
    """
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    m = np.asarray(upper_mass, dtype=np.float64).reshape(-1)
    require(len(t) == len(m) and len(t) >= 2, "times", f"{len(t)} samples", ">= 2, as many as upper_mass")
    require(_positive(m0), "m0", m0, "finite and > 0 kg")
    require(is_finite(tol) and float(tol) > 0, "tol", tol, "finite and > 0 (a fraction of m0)")
    require(is_finite(window) and float(window) > 0, "window", window, "finite and > 0 s")
    require(bool(np.all(np.isfinite(t))), "times", "non-finite values", "finite sample times [s]")
    require(bool(np.all(np.isfinite(m))), "upper_mass", "non-finite values", "finite masses [kg]")
    require(bool(np.all(np.diff(t) >= 0)), "times", "decreasing somewhere", "non-decreasing sample times [s]")
    sel = t >= t_open - 1e-12
    require(int(sel.sum()) >= 2, "t_open", t_open, f"two samples at or after it (the last at {t[-1]:.6g} s)")
    t, m = t[sel], m[sel]
    evaluable = t + window <= t[-1] + 1e-12
    if not np.any(evaluable):
        return math.nan
    change = np.abs(m[evaluable] - np.interp(t[evaluable] + window, t, m))
    moving = change >= tol * float(m0)
    if not np.any(moving):
        return 0.0
    last = int(np.nonzero(moving)[0][-1])
    if last + 1 >= int(evaluable.sum()):
        return math.nan
    return float(t[last + 1] - t_open)
