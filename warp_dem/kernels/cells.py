"""Allocation-free spatial hashing: a cell list built by counting sort, and an exclusive scan.

Warp's HashGrid and array_scan allocate temporary memory, which CUDA forbids inside the
conditional graph node that runs a rebuild only when the skin is exceeded. These kernels use
only preallocated buffers. Order inside a cell depends on atomics; the neighbour lists built
from it are sorted afterwards, so results stay deterministic.
"""

import functools
import math

import warp as wp

from ..model import vec3_type

CELL_LIMIT = 1 << 20  # cell coordinates are clamped to +-CELL_LIMIT so far-away particles cannot overflow


@wp.func
def cell_hash(cx: wp.int32, cy: wp.int32, cz: wp.int32, world: wp.int32, mask: wp.int32) -> wp.int32:
    """Bucket of cell (cx, cy, cz) of a world in a power-of-two table (mask = size - 1)."""
    h = (wp.uint32(cx) * wp.uint32(73856093)) ^ (wp.uint32(cy) * wp.uint32(19349663))
    # -1640531535 is 2654435761 (Knuth's multiplier) as int32 bits: Warp writes an integer literal as a C++
    # int32, where 2654435761 would overflow (a compiler warning); the uint32 value and the hash are the same.
    h = h ^ (wp.uint32(cz) * wp.uint32(83492791)) ^ (wp.uint32(world) * wp.uint32(-1640531535))
    return wp.int32(h & wp.uint32(mask))


@functools.cache
def make_cell_kernels(scalar):
    """Build (assign_cells, scatter_cells) for ``scalar``."""
    vec3 = vec3_type(scalar)

    @wp.func
    def cell_coord(value: scalar, inv_cell: scalar) -> wp.int32:
        c = wp.floor(value * inv_cell)
        return wp.int32(wp.clamp(c, scalar(-CELL_LIMIT), scalar(CELL_LIMIT)))

    @wp.func
    def cell_of_point(p: vec3, inv_cell: scalar) -> wp.vec3i:
        return wp.vec3i(cell_coord(p[0], inv_cell), cell_coord(p[1], inv_cell), cell_coord(p[2], inv_cell))

    @wp.kernel(module="unique", enable_backward=False)
    def assign_cells(
        x_in: wp.array(dtype=vec3),
        particle_world: wp.array(dtype=wp.int32),
        inv_cell: scalar,
        mask: wp.int32,
        cell_of_out: wp.array(dtype=wp.int32),
        bucket_count: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        c = cell_of_point(x_in[i], inv_cell)
        h = cell_hash(c[0], c[1], c[2], particle_world[i], mask)
        cell_of_out[i] = h
        wp.atomic_add(bucket_count, h, 1)

    @wp.kernel(module="unique", enable_backward=False)
    def scatter_cells(
        x_in: wp.array(dtype=vec3),
        particle_radius: wp.array(dtype=scalar),
        particle_world: wp.array(dtype=wp.int32),
        inv_cell: scalar,
        cell_of: wp.array(dtype=wp.int32),
        bucket_start: wp.array(dtype=wp.int32),
        bucket_fill: wp.array(dtype=wp.int32),
        sorted_out: wp.array(dtype=wp.int32),
        sorted_x_out: wp.array(dtype=vec3),
        sorted_radius_out: wp.array(dtype=scalar),
        sorted_coord_out: wp.array(dtype=wp.vec3i),
        sorted_world_out: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        h = cell_of[i]
        slot = bucket_start[h] + wp.atomic_add(bucket_fill, h, 1)
        p = x_in[i]
        sorted_out[slot] = i
        sorted_x_out[slot] = p
        sorted_radius_out[slot] = particle_radius[i]
        sorted_coord_out[slot] = cell_of_point(p, inv_cell)
        sorted_world_out[slot] = particle_world[i]

    return assign_cells, scatter_cells


SCAN_BLOCK = 256  # threads of a block of the first and last launch
SCAN_TILE = 1024  # values a block scans (the first launch), and the block sums the second scans a tile at a time


@wp.kernel(enable_backward=False)
def _scan_tiles(values: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32), sums: wp.array(dtype=wp.int32)):
    """Block b scans values [b T, (b + 1) T) exclusively into ``out`` (T: SCAN_TILE; zero past the end) and
    writes their sum to ``sums[b]``."""
    b, _lane = wp.tid()
    tile = wp.tile_load(values, shape=SCAN_TILE, offset=b * SCAN_TILE)
    wp.tile_store(out, wp.tile_scan_exclusive(tile), offset=b * SCAN_TILE)
    wp.tile_store(sums, wp.tile_sum(tile), offset=b)


@wp.kernel(enable_backward=False)
def _scan_block_sums(sums: wp.array(dtype=wp.int32), total_out: wp.array(dtype=wp.int32)):
    """One block scans the block sums in place, a tile at a time (a single thread's serial loop over them
    took 72 us per scan on an H200 at 27,000 particles: one dependent global load per value)."""
    running = int(0)
    for base in range(0, sums.shape[0], SCAN_TILE):
        sums_tile = wp.tile_load(sums, shape=SCAN_TILE, offset=base)  # zero past the end
        scanned = wp.tile_scan_exclusive(sums_tile) + wp.tile_full(SCAN_TILE, running, dtype=wp.int32)
        wp.tile_store(sums, scanned, offset=base)
        running += wp.tile_sum(sums_tile)[0]
    total_out[0] = running


@wp.kernel(enable_backward=False)
def _scan_add_offsets(sums: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    k = wp.tid()
    out[k] = out[k] + sums[k // SCAN_TILE]  # (+= on an array element compiles to an atomic add)


class ExclusiveScan:
    """Exclusive prefix sum of an int32 array of fixed length, with preallocated scratch.

    Three launches: each block of threads scans a tile of :data:`SCAN_TILE` values and writes their sum,
    one block scans those sums a tile at a time, and every value gets its tile's offset. (Until session 11
    one thread scanned each chunk of 32 or more values in a serial loop: about 39 us a scan for its three
    launches at 27,000 particles on an H100, plain launches, averaged over a rebuild's two scans; 27 us on an
    H200 since, against 44: benchmarks/RESULTS.md, session 11.) ``total`` (shape [1]) receives the sum of all
    values.
    """

    def __init__(self, length, device):
        self.length = int(length)
        self.tiles = max(1, -(-self.length // SCAN_TILE))
        self.sums = wp.zeros(self.tiles, dtype=wp.int32, device=device)
        self.total = wp.zeros(1, dtype=wp.int32, device=device)
        self.device = device

    def __call__(self, values, out):
        wp.launch_tiled(_scan_tiles, dim=[self.tiles], inputs=[values, out, self.sums], block_dim=SCAN_BLOCK,
                        device=self.device)
        wp.launch_tiled(_scan_block_sums, dim=[1], inputs=[self.sums, self.total], block_dim=SCAN_TILE,
                        device=self.device)
        wp.launch(_scan_add_offsets, self.length, inputs=[self.sums, out], device=self.device, block_dim=SCAN_BLOCK)


class CellList:
    """Particles bucketed by hashed cell of edge ``cell_size`` [m], per world.

    The neighbour search reads a bucket's candidates in bucket order, so the positions, radii, cells and
    worlds it tests are copied into that order too: one contiguous load each per candidate instead of a
    chain through ``sorted_index``.

    Attributes:
        bucket_start, bucket_count: Start and length of each bucket in ``sorted_index``.
        sorted_index: Particle indices ordered by bucket, shape [N].
        sorted_x: Positions [m] in that order, shape [N] vec3.
        sorted_radius: Radii [m] in that order, shape [N].
        sorted_coord: Integer cell coordinates in that order, shape [N] vec3i.
        sorted_world: World indices in that order, shape [N].
        mask: Table size - 1 (the size is a power of two >= 2N).
    """

    def __init__(self, particle_count, cell_size, scalar, device):
        n = int(particle_count)
        size = 1 << max(4, math.ceil(math.log2(2 * n)))
        self.mask = size - 1
        self.cell_size = float(cell_size)
        self.scalar = scalar
        self.device = device
        self.cell_of = wp.zeros(n, dtype=wp.int32, device=device)
        self.bucket_count = wp.zeros(size, dtype=wp.int32, device=device)
        self.bucket_fill = wp.zeros(size, dtype=wp.int32, device=device)
        self.bucket_start = wp.zeros(size, dtype=wp.int32, device=device)
        self.sorted_index = wp.zeros(n, dtype=wp.int32, device=device)
        self.sorted_x = wp.zeros(n, dtype=vec3_type(scalar), device=device)
        self.sorted_radius = wp.zeros(n, dtype=scalar, device=device)
        self.sorted_coord = wp.zeros(n, dtype=wp.vec3i, device=device)
        self.sorted_world = wp.zeros(n, dtype=wp.int32, device=device)
        self._scan = ExclusiveScan(size, device)
        self._assign, self._scatter = make_cell_kernels(scalar)

    def build(self, x, particle_world, particle_radius):
        """Bucket the particles at positions ``x`` [m] (shape [N]) with their worlds and radii [m] (device
        work only, capturable)."""
        n = x.shape[0]
        inv_cell = self.scalar(1.0 / self.cell_size)
        self.bucket_count.zero_()
        self.bucket_fill.zero_()
        wp.launch(self._assign, n, inputs=[x, particle_world, inv_cell, self.mask, self.cell_of, self.bucket_count],
                  device=self.device)
        self._scan(self.bucket_count, self.bucket_start)
        wp.launch(self._scatter, n, inputs=[x, particle_radius, particle_world, inv_cell, self.cell_of,
                                            self.bucket_start, self.bucket_fill, self.sorted_index, self.sorted_x,
                                            self.sorted_radius, self.sorted_coord, self.sorted_world],
                  device=self.device)
