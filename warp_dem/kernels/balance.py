"""Balanced gather: which particle each thread of the per-particle force kernel evaluates.

A warp runs as long as its busiest thread. In a polydisperse packing one particle of a warp may list
three times the pairs of the mean one (``benchmarks/profile_step.py`` prints the spread). After every
change of the lists, each tile of :data:`TILE` consecutive particles (consecutive in space: packings
are Z-ordered) is regrouped by listed-pair count, so that a warp holds particles with about the same
work while the tile's memory stays local.

Every particle is still evaluated by one thread with the same arithmetic, so the forces are bitwise
those of the plain gather, whatever order the atomics below produce within a count.
"""

import warp as wp

#: Particles regrouped together (a multiple of the 32-thread warp).
TILE = 256
#: Listed-pair counts told apart; larger counts share the last bucket.
BUCKETS = 64


@wp.func
def count_bucket(listed: wp.int32):
    """Bucket of a particle listing ``listed`` pairs: 0 for the most, BUCKETS - 1 for none."""
    return BUCKETS - 1 - wp.min(listed, BUCKETS - 1)


@wp.kernel(module="unique", enable_backward=False)
def count_by_tile(contact_count: wp.array(dtype=wp.int32), histogram: wp.array(dtype=wp.int32)):
    """histogram[tile, bucket] += 1 per particle; buckets run from the most listed pairs down."""
    p = wp.tid()
    wp.atomic_add(histogram, (p // TILE) * BUCKETS + count_bucket(contact_count[p]), 1)


@wp.kernel(module="unique", enable_backward=False)
def tile_starts(histogram: wp.array(dtype=wp.int32)):
    """Per tile: the counts become the first thread of each bucket (exclusive prefix from the tile's start)."""
    tile = wp.tid()
    position = tile * TILE
    for b in range(BUCKETS):
        k = tile * BUCKETS + b
        n = histogram[k]
        histogram[k] = position
        position += n


@wp.kernel(module="unique", enable_backward=False)
def place_particles(contact_count: wp.array(dtype=wp.int32), histogram: wp.array(dtype=wp.int32),
                    particle_order: wp.array(dtype=wp.int32)):
    """particle_order[thread] = particle, grouped by bucket within each tile."""
    p = wp.tid()
    slot = wp.atomic_add(histogram, (p // TILE) * BUCKETS + count_bucket(contact_count[p]), 1)
    particle_order[slot] = p


def tile_count(particles: int) -> int:
    """Tiles covering ``particles`` particles."""
    return (particles + TILE - 1) // TILE


def write_particle_order(contact_count, histogram, particle_order, device):
    """Fill ``particle_order`` [P] from the listed-pair counts ``contact_count`` [P] (``histogram``:
    scratch of tile_count(P) * BUCKETS int32)."""
    n = particle_order.shape[0]
    histogram.zero_()
    wp.launch(count_by_tile, n, inputs=[contact_count, histogram], device=device)
    wp.launch(tile_starts, tile_count(n), inputs=[histogram], device=device)
    wp.launch(place_particles, n, inputs=[contact_count, histogram, particle_order], device=device)
