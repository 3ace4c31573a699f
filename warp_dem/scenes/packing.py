"""Particle size distributions, loose random insertion, and the settled-packing cache.

Everything here runs on the host (NumPy): it prepares initial conditions for a scene and
stores settled packings so a parameter sweep settles once.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pathlib

import numpy as np

from ..errors import is_real, require

# Bump when the stored content or the settling procedure changes (3: walls summed first; 4: rectangle walls;
# 5: stored in the Z-order of the settled positions).
PACKING_FORMAT = 5


#: Largest |exponent| of the size draw: beyond it d**(exponent + 1) leaves float64's range for grain sizes.
PSD_EXPONENT_LIMIT = 30.0


def sample_power_law_diameters(count, d_min, d_max, exponent, rng):
    """Draw diameters with number density proportional to d**exponent on [d_min, d_max].

    Args:
        count: Number of diameters, >= 0.
        d_min: Smallest diameter [m], > 0.
        d_max: Largest diameter [m], >= d_min.
        exponent: Power of the number density p(d) ~ d**exponent (-6 for the drawdown default).
        rng: ``numpy.random.Generator``.

    Returns:
        Diameters [m], shape [count], float64.
    """
    require(int(count) >= 0, "count", count, ">= 0")
    require(d_min > 0 and d_max >= d_min, "diameter range", (d_min, d_max), "0 < d_min <= d_max [m]")
    require(is_real(exponent) and abs(exponent) <= PSD_EXPONENT_LIMIT, "exponent", exponent,
            f"[-{PSD_EXPONENT_LIMIT:g}, {PSD_EXPONENT_LIMIT:g}] (d**(exponent + 1) leaves float64's range beyond)")
    u = rng.random(int(count))
    if d_max == d_min:
        return np.full(int(count), float(d_min))
    k = exponent + 1.0
    if abs(k) < 1e-12:  # p ~ 1/d: log-uniform
        return d_min * (d_max / d_min) ** u
    lo, hi = d_min**k, d_max**k
    return (lo + u * (hi - lo)) ** (1.0 / k)


def random_sequential_insertion(radii, lower, upper, rng, *, gap=0.0, max_tries=300, grow=None):
    """Place non-overlapping spheres at random in an axis-aligned box (random sequential addition).

    Spheres are placed largest first. A sphere that finds no free spot in ``max_tries`` attempts
    raises the box top by ``grow`` (default one largest diameter) and tries again, so the insertion
    always succeeds; the actual top is returned. Each attempt takes the next three uniforms of ``rng``;
    they are drawn in blocks, and ``rng`` is left just after the last one used where its bit generator
    can be rewound (NumPy's PCG64 can), as if they had been drawn one attempt at a time.

    Args:
        radii: Sphere radii [m], shape [N].
        lower: Lower corner of the box the sphere *centres* may reach after subtracting the radius
            [m], 3-vector (the sphere must lie fully inside [lower, upper]).
        upper: Upper corner [m], 3-vector.
        rng: ``numpy.random.Generator``.
        gap: Minimum surface gap between spheres [m], >= 0.
        max_tries: Attempts per sphere before the box grows, >= 1.
        grow: Height [m] added to the box top when a sphere does not fit.

    Returns:
        (centres [m] shape [N, 3] in the order of ``radii``, final box top z [m]).
    """
    r = np.asarray(radii, dtype=np.float64)
    lo = [float(v) for v in np.asarray(lower, dtype=np.float64)]
    hi = [float(v) for v in np.asarray(upper, dtype=np.float64)]
    n = len(r)
    require(n == 0 or (2 * r.max() <= hi[0] - lo[0] and 2 * r.max() <= hi[1] - lo[1]), "box", (lo, hi),
            "wider than the largest diameter")
    require(int(max_tries) >= 1, "max_tries", max_tries, ">= 1")
    pos = np.zeros((n, 3))
    if n == 0:
        return pos, hi[2]
    grow = 2.0 * float(r.max()) if grow is None else float(grow)
    gap = float(gap)
    cell = 2.0 * float(r.max()) + gap  # no two spheres farther apart than this can conflict
    # Cells keyed by one integer; a neighbour cell is the key plus a constant.
    stride_y = 1 << 21
    stride_x = stride_y << 21
    neighbours = [dx * stride_x + dy * stride_y + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
    cells: dict[int, list] = {}
    uniforms = _UniformStream(rng)
    for i in np.argsort(-r, kind="stable").tolist():
        ri = float(r[i])
        x0, y0, z0 = lo[0] + ri, lo[1] + ri, lo[2] + ri
        while True:
            sx, sy, sz = (max(hi[k] - lo[k] - 2 * ri, 0.0) for k in range(3))
            found = None
            for _ in range(max_tries):
                ux, uy, uz = uniforms.three()
                px, py, pz = x0 + ux * sx, y0 + uy * sy, z0 + uz * sz
                key = int(px // cell) * stride_x + int(py // cell) * stride_y + int(pz // cell)
                if not _conflicts(cells, key, neighbours, px, py, pz, ri, gap):
                    found = (px, py, pz)
                    break
            if found is not None:
                break
            hi[2] += grow
        pos[i] = found
        cells.setdefault(key, []).append((*found, ri))
    uniforms.rewind()
    return pos, hi[2]


def _conflicts(cells, key, neighbours, px, py, pz, radius, gap):
    """Whether a placed sphere (x, y, z, r) in the cells around ``key`` is closer than r + ``radius`` + ``gap`` [m]
    (summed in that order, as one attempt at a time with NumPy does: the same boundary cases)."""
    for offset in neighbours:
        for x, y, z, rj in cells.get(key + offset, ()):
            dx, dy, dz = x - px, y - py, z - pz
            limit = rj + radius + gap
            if dx * dx + dy * dy + dz * dz < limit * limit:
                return True
    return False


class _UniformStream:
    """Uniforms of ``rng`` three at a time, drawn in blocks where the bit generator's ``advance`` counts one
    64-bit output a double (PCG64, PCG64DXSM; Philox counts blocks of four, MT19937 and SFC64 cannot advance:
    those draw three at a time); :meth:`rewind` then leaves ``rng`` just after the last one handed out, as one
    draw at a time would, its buffered 32-bit half included."""

    BLOCK = 3 * 4096
    REWINDABLE = (np.random.PCG64, np.random.PCG64DXSM)

    def __init__(self, rng):
        self.rng = rng
        self.bitgen = rng.bit_generator
        self.block = self.BLOCK if type(self.bitgen) in self.REWINDABLE else 3
        self.values, self.used, self.state = [], 0, None

    def three(self):
        if self.used == len(self.values):
            self.state = self.bitgen.state
            self.values, self.used = self.rng.random(self.block).tolist(), 0
        k = self.used
        self.used = k + 3
        return self.values[k], self.values[k + 1], self.values[k + 2]

    def rewind(self):
        if self.state is not None and self.used < len(self.values):
            self.bitgen.state = self.state
            self.bitgen.advance(self.used)
            state = self.bitgen.state  # advance drops the buffered 32-bit half, which doubles never touch
            state.update(has_uint32=self.state["has_uint32"], uinteger=self.state["uinteger"])
            self.bitgen.state = state


def packing_key(payload: dict) -> str:
    """A stable hash (hex, 20 characters) of a JSON-serialisable description of a packing."""
    text = json.dumps({"format": PACKING_FORMAT, **payload}, sort_keys=True, default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _json_default(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and math.isinf(obj):
        return "inf"
    return repr(obj)


def default_cache_dir() -> pathlib.Path:
    """The packing cache directory: ``$WARP_DEM_CACHE`` or ``~/.cache/warp_dem/packings``."""
    env = os.environ.get("WARP_DEM_CACHE")
    if env:
        return pathlib.Path(env)
    return pathlib.Path.home() / ".cache" / "warp_dem" / "packings"


def save_packing(path, *, positions, radii, key, info=None):
    """Write a settled packing (npz) atomically.

    Args:
        path: Target file.
        positions: Particle centres [m], shape [N, 3].
        radii: Particle radii [m], shape [N].
        key: The cache key it was stored under.
        info: Extra JSON-serialisable metadata (settling time [s], steps, ...).
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez(tmp, positions=np.asarray(positions, dtype=np.float64), radii=np.asarray(radii, dtype=np.float64),
             key=np.array(key), info=np.array(json.dumps(info or {}, default=_json_default)))
    os.replace(tmp, path)


def load_packing(path, key=None):
    """Read a packing written by :func:`save_packing`.

    Returns:
        dict with ``positions`` [m] shape [N, 3], ``radii`` [m] shape [N], ``key``, ``info``;
        None if the file is missing, unreadable, or stored under another key.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            out = {"positions": data["positions"], "radii": data["radii"], "key": str(data["key"]),
                   "info": json.loads(str(data["info"]))}
    except (OSError, ValueError, KeyError):
        return None
    if key is not None and out["key"] != key:
        return None
    return out
