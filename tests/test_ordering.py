"""Spatial ordering (warp_dem.ordering): Z-order keys against a bit-by-bit reference, and its use by scenes."""

import numpy as np
import pytest

import warp_dem as wd
from warp_dem.ordering import morton_keys


def reference_key(ix, iy, iz):
    key = 0
    for b in range(21):
        key |= ((ix >> b) & 1) << (3 * b) | ((iy >> b) & 1) << (3 * b + 1) | ((iz >> b) & 1) << (3 * b + 2)
    return key


def test_morton_keys_match_bitwise_interleave():
    rng = np.random.default_rng(3)
    cells = rng.integers(0, 1 << 21, size=(200, 3))
    cells[0] = 0  # the minimum corner sets the origin
    cells[1] = (1 << 21) - 1
    keys = morton_keys(cells + 0.5, 1.0)
    expected = [reference_key(*map(int, c)) for c in cells]
    assert [int(k) for k in keys] == expected


def test_spatial_order_is_a_stable_permutation_that_groups_cells():
    rng = np.random.default_rng(0)
    pos = rng.random((5000, 3))
    order = wd.spatial_order(pos, 0.05)
    assert sorted(order.tolist()) == list(range(5000))
    keys = morton_keys(pos, 0.05)[order]
    assert np.all(np.diff(keys.astype(np.float64)) >= 0)
    # Neighbours in space become close in memory: mean index distance to the nearest neighbour
    # drops from ~N/3 (random order) to a small fraction of N.
    def mean_gap(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        return np.abs(np.argmin(d, axis=1) - np.arange(len(p))).mean()
    sub = pos[:800]
    assert mean_gap(sub[wd.spatial_order(sub, 0.05)]) < 0.2 * mean_gap(sub)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_spatial_order_rejects_bad_cell_size(bad):
    with pytest.raises(ValueError, match="cell_size"):
        wd.spatial_order(np.zeros((3, 3)), bad)


def test_spatial_order_rejects_bad_shape():
    with pytest.raises(ValueError, match="positions"):
        wd.spatial_order(np.zeros((3, 2)), 1.0)


def test_settled_packings_are_stored_in_z_order(tmp_path):
    """A packing is sorted again after its settling (which moves grains far from their inserted places): the
    stored order, which every run and batch starts from, is the Z-order of the settled centres."""
    from warp_dem.scenes import DrawdownConfig, build_drawdown
    from warp_dem.scenes.packing import load_packing

    cfg = DrawdownConfig(coarse_graining=2.25, particle_count=1700, upper_width=0.2, upper_depth=0.08,
                         upper_height=0.17, slot_width=0.07, lower_width=0.3, lower_depth=0.12, lower_drop=0.12,
                         settle_max_time=0.12, settle_min_time=0.05, relax_time=0.0, cache_dir=str(tmp_path))
    dd = build_drawdown(cfg, device="cpu")
    stored = load_packing(dd.packing_path)
    keys = morton_keys(stored["positions"], cfg.diameter_range[1])
    assert np.all(np.diff(keys.astype(np.float64)) >= 0)
    again = build_drawdown(cfg, device="cpu")  # from the cache: the same grains in the same order
    assert again.from_cache and np.array_equal(again.sim.positions(), dd.sim.positions())


def test_world_spatial_order_keeps_worlds_and_a_fixed_origin():
    from warp_dem.ordering import world_spatial_order

    rng = np.random.default_rng(1)
    pos = rng.random((300, 3))
    worlds = np.repeat([0, 1, 2], 100)
    order = world_spatial_order(pos, worlds, 0.1, (0.0, 0.0, 0.0))
    assert np.array_equal(worlds[order], worlds)  # each world keeps its index range
    # A world's order is the one it takes alone (the key depends on the position, the cell and the origin).
    alone = world_spatial_order(pos[100:200], worlds[100:200], 0.1, (0.0, 0.0, 0.0))
    assert np.array_equal(order[100:200] - 100, alone)
    # Points below the origin take the lowest cells instead of failing.
    assert sorted(world_spatial_order(pos - 0.5, worlds, 0.1, (0.0, 0.0, 0.0)).tolist()) == list(range(300))
