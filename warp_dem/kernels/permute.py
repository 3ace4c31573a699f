"""Kernels of the spatial re-sort (:meth:`warp_dem.Simulator.reorder`): per-particle data moved to new indices.

Only compiled when a simulator re-sorts its particles.
"""

import functools
from typing import Any

import warp as wp


@wp.kernel(enable_backward=False)
def gather_blocks(src: wp.array(dtype=Any), order: wp.array(dtype=wp.int32), stride: wp.int32,
                  dst: wp.array(dtype=Any)):
    """``dst`` block k = ``src`` block ``order[k]``, blocks of ``stride`` entries (1: one entry a particle)."""
    t = wp.tid()
    dst[t] = src[order[t // stride] * stride + t % stride]


@functools.cache
def make_list_remap(scalar, rolling: bool, has_bridges: bool):
    """The kernel that renames the neighbours of every list after a re-sort and restores each list's order.

    Launch over the particles with the rows already moved (``offset``, ``count`` gathered): each thread
    renames its row's neighbours through ``new_index`` (old index -> new) and insertion-sorts the row by the
    new index, its history moving along. Rows are disjoint, so threads never share a slot.

    A pair's springs are kept in its canonical direction, from its lower index to its higher (the force
    kernels' ``a = min(i, j)``): where the re-sort swaps which of the two is lower, the tangential and rolling
    springs change sign (the bridge state has no direction).
    """
    vec3 = wp.types.vector(3, scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def remap_lists(offset: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                    old_index: wp.array(dtype=wp.int32), new_index: wp.array(dtype=wp.int32),
                    neighbor: wp.array(dtype=wp.int32), spring: wp.array(dtype=vec3), roll: wp.array(dtype=vec3),
                    bridge: wp.array(dtype=wp.int32)):
        i = wp.tid()
        i_old = old_index[i]
        start = offset[i]
        end = start + count[i]
        for s in range(start, end):
            j_old = neighbor[s]
            j = new_index[j_old]
            neighbor[s] = j
            if (i_old < j_old) != (i < j):
                spring[s] = -spring[s]
                if wp.static(rolling):
                    roll[s] = -roll[s]
        for s in range(start + 1, end):
            key = neighbor[s]
            key_spring = spring[s]
            key_roll = vec3()
            key_bridge = int(0)
            if wp.static(rolling):
                key_roll = roll[s]
            if wp.static(has_bridges):
                key_bridge = bridge[s]
            k = s - 1
            while k >= start and neighbor[k] > key:
                neighbor[k + 1] = neighbor[k]
                spring[k + 1] = spring[k]
                if wp.static(rolling):
                    roll[k + 1] = roll[k]
                if wp.static(has_bridges):
                    bridge[k + 1] = bridge[k]
                k -= 1
            neighbor[k + 1] = key
            spring[k + 1] = key_spring
            if wp.static(rolling):
                roll[k + 1] = key_roll
            if wp.static(has_bridges):
                bridge[k + 1] = key_bridge

    return remap_lists
