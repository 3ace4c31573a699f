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

from ..errors import require

# Bump when the stored content or the settling procedure changes (3: walls summed first; 4: rectangle walls;
# 5: stored in the Z-order of the settled positions).
PACKING_FORMAT = 5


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
    always succeeds; the actual top is returned.

    Args:
        radii: Sphere radii [m], shape [N].
        lower: Lower corner of the box the sphere *centres* may reach after subtracting the radius
            [m], 3-vector (the sphere must lie fully inside [lower, upper]).
        upper: Upper corner [m], 3-vector.
        rng: ``numpy.random.Generator``.
        gap: Minimum surface gap between spheres [m], >= 0.
        max_tries: Attempts per sphere before the box grows.
        grow: Height [m] added to the box top when a sphere does not fit.

    Returns:
        (centres [m] shape [N, 3] in the order of ``radii``, final box top z [m]).
    """
    r = np.asarray(radii, dtype=np.float64)
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64).copy()
    n = len(r)
    require(n == 0 or np.all(2 * r.max() <= hi[:2] - lo[:2]), "box", (lo.tolist(), hi.tolist()),
            "wider than the largest diameter")
    grow = 2.0 * float(r.max()) if grow is None and n else (grow or 0.0)
    cell = 2.0 * float(r.max()) + gap if n else 1.0
    cells: dict[tuple, list] = {}
    pos = np.zeros((n, 3))
    order = np.argsort(-r, kind="stable")
    placed_pos = np.zeros((n, 3))
    placed_r = np.zeros(n)
    count = 0
    for i in order:
        ri = r[i]
        while True:
            ok = False
            for _ in range(max_tries):
                p = lo + ri + rng.random(3) * np.maximum(hi - lo - 2 * ri, 0.0)
                c = tuple((p // cell).astype(np.int64))
                near = []
                for dx in (-1, 0, 1):
                    for dy in (-1, 0, 1):
                        for dz in (-1, 0, 1):
                            near.extend(cells.get((c[0] + dx, c[1] + dy, c[2] + dz), ()))
                if near:
                    idx = np.fromiter(near, dtype=np.int64, count=len(near))
                    d2 = np.sum((placed_pos[idx] - p) ** 2, axis=1)
                    if np.any(d2 < (placed_r[idx] + ri + gap) ** 2):
                        continue
                ok = True
                break
            if ok:
                break
            hi[2] += grow
        pos[i] = p
        placed_pos[count] = p
        placed_r[count] = ri
        cells.setdefault(c, []).append(count)
        count += 1
    return pos, float(hi[2])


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
