"""Spatial ordering of particles: neighbours in space become neighbours in memory.

The force kernel gathers each particle's neighbours' state (position, velocity, radius, ...).
When particle indices follow space (a Morton, or Z-order, curve through the cells), the threads
of a warp read nearby addresses and a cache line serves several of them; in random order every
gather is a separate cache miss once the state outgrows the L2 cache (about 1M particles).
"""

import numpy as np

from .errors import require

_BITS = 21  # bits per axis: 3 x 21 = 63 bits of a uint64 key


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of each value (uint64)."""
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def morton_keys(positions, cell_size, origin=None) -> np.ndarray:
    """Z-order key of the cell holding each point.

    Args:
        positions: Points [m], shape [N, 3].
        cell_size: Cell edge [m], > 0 (a particle diameter is a good choice).
        origin: Corner [m] of cell (0, 0, 0), a 3-vector; default the points' lower bounds. With a fixed
            origin, points below it share the lowest cells of their axis and points beyond 2**21 cells
            the highest (the keys only order the points).

    Returns:
        uint64 keys, shape [N]; points in the same cell share a key.
    """
    p = np.asarray(positions, dtype=np.float64)
    require(p.ndim == 2 and p.shape[1] == 3, "positions", p.shape, "an array of shape [N, 3]")
    require(np.isfinite(cell_size) and cell_size > 0, "cell_size", cell_size, "a finite value > 0 m")
    if len(p) == 0:
        return np.zeros(0, dtype=np.uint64)
    require(np.all(np.isfinite(p)), "positions", "non-finite values", "finite coordinates [m]")
    if origin is None:
        c = np.floor((p - p.min(axis=0)) / cell_size).astype(np.int64)
        require(int(c.max()) < (1 << _BITS), "cell_size", cell_size,
                f"large enough that the extent spans fewer than 2**{_BITS} cells per axis")
    else:
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        require(o.shape == (3,) and np.all(np.isfinite(o)), "origin", origin, "a finite 3-vector [m]")
        c = np.clip(np.floor((p - o) / cell_size), 0, (1 << _BITS) - 1).astype(np.int64)
    return _spread_bits(c[:, 0]) | (_spread_bits(c[:, 1]) << np.uint64(1)) | (_spread_bits(c[:, 2]) << np.uint64(2))


def spatial_order(positions, cell_size) -> np.ndarray:
    """The permutation that sorts points along a Z-order curve of cells of ``cell_size``.

    Stable: points of the same cell keep their relative order, so the result is deterministic.

    Args:
        positions: Points [m], shape [N, 3].
        cell_size: Cell edge [m], > 0.

    Returns:
        Indices, shape [N] (int64): ``positions[order]`` is in Z-order.
    """
    return np.argsort(morton_keys(positions, cell_size), kind="stable")


def world_spatial_order(positions, worlds, cell_size, origin) -> np.ndarray:
    """The permutation that sorts points by world, then along a Z-order curve of cells from a fixed origin.

    Each world's points stay together and in the order the same points would take alone (the key of a
    point depends only on its position, ``cell_size`` and ``origin``); stable, so deterministic.

    Args:
        positions: Points [m], shape [N, 3].
        worlds: World index of each point, shape [N].
        cell_size: Cell edge [m], > 0.
        origin: Corner [m] of cell (0, 0, 0), a 3-vector.

    Returns:
        Indices, shape [N] (int64).
    """
    w = np.asarray(worlds).reshape(-1)
    require(w.shape[0] == np.asarray(positions).shape[0], "worlds", w.shape, "one world index per point")
    return np.lexsort((morton_keys(positions, cell_size, origin), w))
