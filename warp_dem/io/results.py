"""Drawdown results: derived time series, final metrics, and the files a run writes.

The raw series come from a :class:`warp_dem.metrics.Recorder` (region reductions and the
upper-box surface profile sampled on the device); everything here post-processes small host arrays.
"""

from __future__ import annotations

import csv
import io
import json
import math
import pathlib

import numpy as np

from .. import metrics
from ..errors import checked_slot_edges, require
from . import atomic_write

#: Times since gate opening are rounded to 1e-12 s (far below any time step), so that a sample at 0.11 s reads
#: 0.11, not 0.10999999999999999 (step count x dt - the opening's time).
TIME_DECIMALS = 12

#: Column order of ``metrics.csv`` (name -> meaning, SI units).
CSV_COLUMNS = {
    "time": "time since gate opening [s]",
    "mass_loss": "1 - m_upper(t)/m_upper(0) [-]",
    "volume_loss": "1 - V(t)/V_0, V under the upper-box surface profile [-]",
    "loss_difference": "mass_loss - volume_loss [-]",
    "loss_ratio": "mass_loss / volume_loss [-]",
    "deformation_index": "settlement above the slot / initial height H_0 [-]",
    "bulk_density_upper": "m_upper / V [kg/m^3]",
    "surface_height_slot": "mean surface height above the slot [m]",
    "upper_volume": "volume under the upper-box surface profile [m^3]",
    "mass_upper": "mass in the upper box [kg]",
    "mass_lower": "mass in the lower box [kg]",
    "count_upper": "particles in the upper box [-]",
    "count_lower": "particles in the lower box [-]",
    "n_ca_all": "average contact number, whole system [-]",
    "n_ca_upper": "average contact number, upper box [-]",
    "n_ca_lower": "average contact number, lower box [-]",
    "mean_contact_force_all": "mean per-particle sum of |contact force|, system [N]",
    "mean_contact_force_upper": "same, upper box [N]",
    "mean_contact_force_lower": "same, lower box [N]",
    "bridge_number_all": "liquid bridges at a positive gap per particle, system [-]",
    "bridge_number_upper": "same, upper box [-]",
    "bridge_number_lower": "same, lower box [-]",
    "kinetic_energy": "system kinetic energy (translational + rotational) [J]",
    "kinetic_energy_upper": "kinetic energy, upper box [J]",
    "kinetic_energy_lower": "kinetic energy, lower box [J]",
}

def profile_bins(width, mean_diameter) -> int:
    """Surface-profile bins across the upper box: about one mean diameter wide (at least 8)."""
    return max(8, int(round(width / mean_diameter)))


def run_energies(info, series) -> dict:
    """``peak_kinetic_energy_j`` and ``final_kinetic_energy_j`` [J] of a finished run (``info``: its
    :class:`~warp_dem.scenes.drawdown.RunInfo`; ``series``: :func:`derive_series`). The stop criterion's peak is
    taken from host sums at its checks, the series from the recorder's device sums, which round otherwise: the
    peak reported is the larger of the two, so it is never below a recorded energy, the final one included."""
    ke = np.asarray(series["kinetic_energy"], dtype=np.float64)
    recorded = float(np.nanmax(ke)) if np.any(np.isfinite(ke)) else -math.inf
    return {"peak_kinetic_energy_j": max(float(info.peak_kinetic_energy), recorded),
            "final_kinetic_energy_j": float(ke[-1])}


def derive_series(raw: dict, *, depth, slot_edges, t_open=0.0, floor_z=0.0) -> dict:
    """Derived drawdown series from a recorder's arrays.

    Args:
        raw: :meth:`Recorder.arrays` with regions ``system``, ``upper``, ``lower`` and an upper-box profile.
        depth: Upper-box depth [m] (volume = profile area x depth).
        slot_edges: (x_left, x_right) of the slot [m]; its strip defines the deformation index.
        t_open: Simulator time of gate opening [s]; rows before it are dropped and time starts at 0.
        floor_z: Upper-box floor height [m].

    Returns:
        dict of float64 arrays [T] keyed by :data:`CSV_COLUMNS`, plus ``profile`` [T, B] and
        ``profile_x`` [B] [m], and scalars ``H0`` [m], ``V0`` [m^3], ``m0`` [kg], ``t_open`` [s].
    """
    t_all = np.asarray(raw["time"], dtype=np.float64)
    require(len(t_all) and float(t_all[-1]) >= t_open - 1e-9, "t_open", t_open,
            f"at or before the last sample ({float(t_all[-1]) if len(t_all) else 'none'} s)")
    uneven = [k for k in ("profile", "mass_upper") if len(np.asarray(raw[k])) != len(t_all)]
    require(not uneven, "raw", f"{', '.join(uneven)} not as long as time", f"{len(t_all)} samples each")
    slot_edges = checked_slot_edges(slot_edges)
    keep = t_all >= t_open - 1e-9
    t = np.round(t_all[keep] - t_open, TIME_DECIMALS)
    prof = np.asarray(raw["profile"])[keep]
    px = np.asarray(raw["profile_x"])
    require(len(px) >= 2, "profile_x", f"{len(px)} bins", ">= 2 bins (their spacing is the bin width)")
    bin_width = float(px[1] - px[0])
    m_up = np.asarray(raw["mass_upper"])[keep]
    m0 = float(m_up[0])
    vol = np.array([metrics.profile_volume(h, bin_width, floor_z, depth) for h in prof])
    v0 = float(vol[0])
    strip = metrics.slot_strip(px, slot_edges)
    h_slot = metrics.strip_height(prof, strip, floor_z)
    h0 = float(h_slot[0])
    # Undefined (NaN) when the upper box held nothing at gate opening.
    ml = metrics.mass_loss(m_up, m0) if m0 > 0 else np.full(len(t), np.nan)
    vl = metrics.volumetric_loss(vol, v0) if v0 > 0 else np.full(len(t), np.nan)
    out = {
        "time": t,
        "mass_loss": ml,
        "volume_loss": vl,
        "loss_difference": metrics.loss_difference(ml, vl),
        "loss_ratio": metrics.loss_ratio(ml, vl),
        # Undefined (NaN) when no grain stood over the slot at gate opening (a scene of a few grains).
        "deformation_index": np.array([metrics.deformation_index(h, h0, strip, floor_z=floor_z) if h0 > 0 else np.nan
                                       for h in prof]),
        "bulk_density_upper": metrics.bulk_density_upper(m_up, vol),
        "surface_height_slot": h_slot,
        "upper_volume": vol,
        "mass_upper": m_up,
        "mass_lower": np.asarray(raw["mass_lower"])[keep],
        "count_upper": np.asarray(raw["count_upper"])[keep],
        "count_lower": np.asarray(raw["count_lower"])[keep],
        "n_ca_all": np.asarray(raw["n_ca_system"])[keep],
        "n_ca_upper": np.asarray(raw["n_ca_upper"])[keep],
        "n_ca_lower": np.asarray(raw["n_ca_lower"])[keep],
        "mean_contact_force_all": np.asarray(raw["contact_force_system"])[keep],
        "mean_contact_force_upper": np.asarray(raw["contact_force_upper"])[keep],
        "mean_contact_force_lower": np.asarray(raw["contact_force_lower"])[keep],
        "bridge_number_all": np.asarray(raw["bridge_number_system"])[keep],
        "bridge_number_upper": np.asarray(raw["bridge_number_upper"])[keep],
        "bridge_number_lower": np.asarray(raw["bridge_number_lower"])[keep],
        "kinetic_energy": np.asarray(raw["kinetic_energy_system"])[keep],
        "kinetic_energy_upper": np.asarray(raw["kinetic_energy_upper"])[keep],
        "kinetic_energy_lower": np.asarray(raw["kinetic_energy_lower"])[keep],
        "profile": prof,
        "profile_x": px,
        "H0": h0,
        "V0": v0,
        "m0": m0,
        "t_open": float(t_open),
    }
    return out


def write_csv(path, series: dict) -> pathlib.Path:
    """Write the :data:`CSV_COLUMNS` of ``series`` to ``path`` (one row per sample, full precision: each value
    reads back exactly), and their meanings and units beside it (``<name>_columns.csv``: column, meaning)."""
    path = pathlib.Path(path)
    require("time" in series, "series", sorted(series), "a dict with a 'time' column [s]")
    cols = [c for c in CSV_COLUMNS if c in series]
    values = {c: np.asarray(series[c], dtype=np.float64).reshape(-1) for c in cols}
    rows = len(values["time"])
    uneven = [f"{c} ({len(v)})" for c, v in values.items() if len(v) != rows]
    require(not uneven, "series", ", ".join(uneven), f"columns as long as 'time' ({rows} samples)")
    text = io.StringIO(newline="")
    w = csv.writer(text)
    w.writerow(cols)
    w.writerows([repr(float(values[c][i])) for c in cols] for i in range(rows))
    meanings = io.StringIO(newline="")
    w = csv.writer(meanings)
    w.writerow(["column", "meaning [SI units]"])
    w.writerows([c, CSV_COLUMNS[c]] for c in cols)
    atomic_write(path, text.getvalue())  # a reader never sees a half-written series
    atomic_write(path.with_name(path.stem + "_columns.csv"), meanings.getvalue())
    return path


def read_csv(path) -> dict:
    """Read a ``metrics.csv`` back as float64 arrays by column.

    Raises:
        ValueError: naming the file, where it is not such a CSV (empty, not text, a row of another length or
            a value that is not a number).
    """
    valid = "a metrics CSV (a header row, then rows of numbers as many as its columns)"
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except UnicodeDecodeError as exc:
        raise ValueError(f"path={str(path)!r} is out of range; valid: {valid} (it is not text: {exc.reason})") from None
    require(len(rows) >= 1 and len(rows[0]) >= 1, "path", str(path), f"{valid} (the file is empty)")
    header = rows[0]
    for line, row in enumerate(rows[1:], start=2):
        require(len(row) == len(header), "path", str(path), f"{valid} (line {line} has {len(row)} values for "
                f"{len(header)} columns)")
    try:
        body = np.array(rows[1:], dtype=np.float64).reshape(-1, len(header))
    except ValueError as exc:
        raise ValueError(f"path={str(path)!r} is out of range; valid: {valid} ({exc})") from None
    return {name: body[:, k] for k, name in enumerate(header)}


#: The surface profile (DI, volumetric loss, SA) leaves out the grains within this many largest
#: diameters of the upper box's front and back walls: cohesive grains (SJKR at CED >= 15e5 J/m^3 in
#: the paper-scale study) can stay stuck to those walls after the bulk has drained, and the highest
#: grain per bin would then read that layer instead of the bulk's surface.
SURFACE_WALL_MARGIN = 1.0


def surface_region(upper, d_max):
    """The part of the upper-box region whose grains define the surface profile.

    Args:
        upper: Upper-box :class:`~warp_dem.metrics.Region` (y spans the box depth).
        d_max: Largest particle diameter [m], >= 0.

    Returns:
        ``upper`` less a layer of :data:`SURFACE_WALL_MARGIN` x ``d_max`` at each of its y faces (the
        whole region if the box is too shallow for that).
    """
    m = SURFACE_WALL_MARGIN * float(d_max)
    lo, hi = upper.lower, upper.upper
    if hi[1] - lo[1] <= 4.0 * m:
        return upper
    return metrics.Region((lo[0], lo[1] + m, lo[2]), (hi[0], hi[1] - m, hi[2]))


def snapshot_angles(positions, radii, velocities, *, upper, lower, slot_edges, profile_x_range, bins,
                    lower_floor_z, device=None, surface=None) -> dict:
    """SA (upper-box profile) and AoR (lower-box heap) of one particle snapshot.

    Args:
        positions: Centres [m], shape [N, 3]; radii [m], shape [N]; velocities [m/s], shape [N, 3].
        upper, lower: Regions of the two boxes.
        surface: Region whose grains define the upper-box profile (default ``upper``; the drawdown
            scenes pass :func:`surface_region`).
        slot_edges: (x_left, x_right) of the slot [m].
        profile_x_range: (x_min, x_max) of the upper-box profile [m]; bins: its bin count.
        lower_floor_z: Height of the lower-box floor [m].

    Returns:
        dict with ``shear`` (see :func:`warp_dem.metrics.shear_angle`), ``repose`` (see
        :func:`warp_dem.metrics.angle_of_repose`), ``profile_x``, ``profile_h``.
    """
    x0, x1 = profile_x_range
    px = metrics.bin_centres(x0, x1, bins)
    ph = metrics.binned_top_heights(np.asarray(positions, dtype=np.float64), np.asarray(radii, dtype=np.float64),
                                    upper if surface is None else surface, x0, x1, bins, device=device)
    shear = metrics.shear_angle(px, ph, slot_edges, float(upper.lower[2]))
    pos = np.asarray(positions, dtype=np.float64)
    rad = np.asarray(radii, dtype=np.float64)
    # The heap is the lower box below two largest diameters under its top (the upper floor): cohesion
    # holds some particles at rest at the slot edges and under the floor plates, which would read as a
    # heap top.
    r_max = float(rad.max()) if len(rad) else 0.0
    lower = metrics.Region(lower.lower, (lower.upper[0], lower.upper[1], lower.upper[2] - 4.0 * r_max))
    repose = metrics.angle_of_repose(pos, rad, lower, slot_edges=slot_edges, velocities=velocities,
                                     floor_z=float(lower_floor_z), device=device)
    # The flank fit starts at AOR_LOW (10%) of the heap height, but never below one largest diameter:
    # lower down the "profile" is single particles rolled away on the floor, not the flank.
    # (For the study's particles and heap the two coincide; coarse-grained particles need the latter.)
    height = repose.get("heap_height", math.nan)
    d_max = 2.0 * float(rad.max()) if len(rad) else 0.0
    if math.isfinite(height) and height > 0 and d_max / height > metrics.AOR_LOW:
        low = min(d_max / height, 0.5)
        repose = metrics.angle_of_repose(pos, rad, lower, slot_edges=slot_edges, velocities=velocities,
                                         floor_z=float(lower_floor_z), device=device, low=low)
        repose["fit_low"] = low
    else:
        repose["fit_low"] = metrics.AOR_LOW
    return {"shear": shear, "repose": repose, "profile_x": px, "profile_h": ph}


def finite_or_none(value):
    """JSON-safe float: NaN/inf -> None."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return value
    return v if math.isfinite(v) else None


def jsonable(obj):
    """``obj`` with NumPy scalars/arrays as Python values and NaN/inf as None (strict JSON)."""
    if isinstance(obj, dict):
        keys = [str(k) for k in obj]
        if len(set(keys)) != len(keys):  # {1: "a", "1": "b"} would keep one of them
            clash = sorted({k for k in keys if keys.count(k) > 1})
            raise ValueError(f"obj has keys {clash} more than once as strings; valid: keys distinct as JSON strings")
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist()) if obj.ndim else jsonable(obj.item())  # a 0-d array's tolist() is a scalar
    if isinstance(obj, (np.floating, float)):
        return finite_or_none(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return repr(obj)


def write_summary(path, summary: dict) -> pathlib.Path:
    """Write ``summary`` as JSON (NaN/inf become null)."""
    path = pathlib.Path(path)
    path.write_text(json.dumps(jsonable(summary), indent=2, sort_keys=False) + "\n")
    return path
