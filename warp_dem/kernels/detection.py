"""Neighbour-list construction on a hashed cell list (see cells.py), with history carried across rebuilds.

A rebuild writes a fresh list into scratch arrays (count -> scan -> fill -> sort, the search split over
nine threads per particle that scan cells and a tenth that takes the bridged pairs from the old lists; the
fill copies what the count kept instead of scanning again, for every particle whose neighbours fit its stage),
then copies each contact's history from the old list by binary search on the neighbour index (four
threads a particle), so springs
and bridge states survive. Overflow never loses contacts silently: the needed size is
recorded in ``status``; the simulator grows the buffers ahead of need and raises CapacityError on an overflow.
"""

import functools

import warp as wp

from ..model import WALL_KINDS, vec3_type
from .cells import cell_hash
from .cohesion import BRIDGE_ALIVE, make_cohesion
from .integrate import world_frozen_at
from .walls import make_wall_geometry

STATUS_PAIR_NEEDED = 0  # contacts needed by the last rebuild (> capacity means overflow)
STATUS_PAIR_OVERFLOW = 1
STATUS_WALL_OVERFLOW = 2
STATUS_REBUILDS = 3
STATUS_HEALTH = 4  # bitmask of failed health checks, 0 while healthy (written by warp_dem.health)
STATUS_HEALTH_STEP = 5  # step counter at the first failed health check
STATUS_PAIR_PEAK = 6  # the most contacts any rebuild has needed (sizes the buffers and the overflow advice)
STATUS_OVERFLOW_STEP = 7  # the step (as the health checks count them) of the first pair or wall-slot overflow
STATUS_SIZE = 8
SCAN_ROWS = 9  # threads per particle scanning cells in the neighbour search: one per row of 3 of its 27 cells
# A particle's list segments: its scan rows, then (with bridges) its bridged pairs beyond contact from the old lists.
LIST_ROWS = SCAN_ROWS + 1
CARRY_LANES = 4  # threads per particle carrying history: each takes every fourth slot of the new list


@wp.func
def list_slot(neighbor: wp.array(dtype=wp.int32), start: wp.int32, end: wp.int32, j: wp.int32) -> wp.int32:
    """The slot in [start, end) of a list sorted by neighbour index that holds neighbour ``j``, or -1
    (binary search)."""
    lo = start
    hi = end
    while lo < hi:
        mid = (lo + hi) // 2
        if neighbor[mid] < j:
            lo = mid + 1
        else:
            hi = mid
    if lo < end:
        if neighbor[lo] == j:
            return lo
    return -1


@functools.cache
def make_detection_kernels(scalar, law_key: tuple, wall_kinds=WALL_KINDS, search_max_registers=None, staged=False,
                           freezable=False):
    """Build the detection kernels for a scalar type, a law's kernel key and the wall kinds to compile;
    ``search_max_registers`` caps the neighbour search's registers per thread on CUDA (None: the
    compiler's choice); ``staged``: the search keeps its counting pass's neighbours (a ``stage_width`` > 0
    then takes effect; without it the kernel is compiled without that code and ignores the stage);
    ``freezable``: the wall slots of a frozen world's particles stay as they are
    (:meth:`Simulator.freeze_world`)."""
    rolling, kind, area, viscous, capped, _ = law_key
    vec3 = vec3_type(scalar)
    pair_range, wall_range, _pa, _wa = make_cohesion(scalar, kind, area, viscous, capped)
    wall_distance = make_wall_geometry(scalar, wall_kinds)
    has_bridges = kind == "elb"
    zero = scalar(0.0)

    @wp.func
    def pair_distance(i: int, j: int, x_i: vec3, x_j: vec3, r_i: scalar, r_j: scalar):
        """Centre distance [m] and radii (lower index first) of pair (i, j): the lower index a first in every
        operation, so that i and j, the scan and the bridged row, decide alike, bit for bit."""
        r_a = wp.where(i < j, r_i, r_j)
        r_b = wp.where(i < j, r_j, r_i)
        d = wp.length(wp.where(i < j, x_j, x_i) - wp.where(i < j, x_i, x_j))
        return d, r_a, r_b

    @wp.func
    def touch_cutoff(d: scalar, r_a: scalar, r_b: scalar, skin: scalar, max_reach: scalar) -> bool:
        """Whether a pair at distance ``d`` [m] is listed whatever its bridge: within contact + skin."""
        if d < r_a + r_b + zero + skin:
            return True
        if not wp.static(has_bridges):
            return False
        # Beyond contact + skin only a bridge acts, and a bridge forms only on touch: a pair without
        # one cannot touch before the next rebuild (no particle moves more than half the skin), so it
        # adds nothing and is left out (half of a drawdown's listed pairs were such). A bridged pair
        # stays listed to its rupture distance + skin: the bridged row finds those in the old lists.
        # max_reach bounds every pair's reach, so this cheap test rejects exactly the pairs the
        # exact one would (float addition is monotonic) without the rupture-distance arithmetic.
        if not (d < r_a + r_b + max_reach + skin):
            return False
        # A margin of 1% of the skin against rounding (of d here and of the displacement check): a touch
        # missed by a few ulp would not form its bridge, a full capillary force from then on.
        return d < r_a + r_b + scalar(1.01) * skin

    @wp.func
    def neighbor_bucket(coord: wp.vec3i, k: int, world: wp.int32, mask: wp.int32) -> wp.int32:
        """Bucket of the k-th of the 27 cells around ``coord`` (k in [0, 27))."""
        return cell_hash(coord[0] + k % 3 - 1, coord[1] + (k // 3) % 3 - 1, coord[2] + k // 9 - 1, world, mask)

    @wp.func
    def cell_gap(offset: int, inside: scalar, cell_size: scalar) -> scalar:
        """Along one axis, the distance [m] from a point ``inside`` [m] from its cell's lower face to the
        neighbouring cell at ``offset`` (-1, 0, +1)."""
        if offset < 0:
            return inside
        if offset > 0:
            return cell_size - inside
        return zero

    @wp.func
    def keep_staged(i: int, j: int, stage_width: wp.int32, stage_count: wp.array(dtype=wp.int32),
                    stage: wp.array(dtype=wp.int32)):
        """The counting pass found neighbour ``j`` of particle ``i``: keep it in the particle's stage if it fits."""
        if wp.static(staged) and stage_width > 0:
            k = wp.atomic_add(stage_count, i, 1)
            if k < stage_width:
                stage[i * stage_width + k] = j

    # Without contraction: the scan and the bridged row split the cutoff test between them, so the two call
    # sites of pair_distance and touch_cutoff must round alike (a pair at the edge would be listed twice or
    # not at all otherwise), whatever the compiler would fuse at each.
    @wp.kernel(module="unique", enable_backward=False, cuda_max_registers=search_max_registers,
               module_options={"fuse_fp": False})
    def list_neighbors(
        # Cells (the bucket-ordered copies: see CellList):
        bucket_start: wp.array(dtype=wp.int32),
        bucket_count: wp.array(dtype=wp.int32),
        sorted_index: wp.array(dtype=wp.int32),
        sorted_x: wp.array(dtype=vec3),
        sorted_radius: wp.array(dtype=scalar),
        sorted_coord: wp.array(dtype=wp.vec3i),
        sorted_world: wp.array(dtype=wp.int32),
        mask: wp.int32,
        # Model:
        x_in: wp.array(dtype=vec3),
        particle_radius: wp.array(dtype=scalar),
        particle_liquid: wp.array(dtype=scalar),
        particle_theta: wp.array(dtype=scalar),
        cap_factor: scalar,
        skin: scalar,
        max_reach: scalar,
        cell_size: scalar,
        max_radius: scalar,
        # The lists being replaced (their bridge states):
        old_offset: wp.array(dtype=wp.int32),
        old_count: wp.array(dtype=wp.int32),
        old_neighbor: wp.array(dtype=wp.int32),
        old_bridge: wp.array(dtype=wp.int32),
        # Fill pass only (fill == 0: count only):
        fill: int,
        row_offset: wp.array(dtype=wp.int32),
        capacity: wp.int32,
        # The counting pass's copy of each particle's first stage_width neighbours (0: none kept):
        stage_width: wp.int32,
        stage_count: wp.array(dtype=wp.int32),
        stage: wp.array(dtype=wp.int32),
        # Out:
        row_count: wp.array(dtype=wp.int32),
        neighbor_out: wp.array(dtype=wp.int32),
    ):
        """Count (fill = 0) or write (fill = 1) the neighbours within cutoff + skin (the cutoff: contact, or
        with a bridge in the old lists its rupture distance), a segment at a time; segment ``row`` of
        particle ``i`` is entry ``LIST_ROWS * i + row`` of ``row_count`` and ``row_offset``. Launch
        ``LIST_ROWS`` x particles threads.

        The first ``SCAN_ROWS`` x particles threads scan the cells for pairs within contact + skin: nine
        threads per particle, each one row of its 27 surrounding cells (3 cells along x), so the search's
        dependent loads overlap nine times better than one thread's loop over all 27 cells (at 27,000
        particles one thread a particle fills a tenth of the GPU). Thread ``t`` takes row ``t % SCAN_ROWS``
        of the particle at bucket position ``t // SCAN_ROWS``, so a warp's particles share cells: their
        threads load the same candidates and loop alike. The last thread of a particle, its bridged row,
        takes from the old lists the pairs that had a bridge and are beyond that cutoff but within their
        rupture distance + skin: the scan then has no bridge lookup in its loop (a binary search of the
        old list and the rupture distance for the 2% of candidates in that shell, which held whole warps).
        The segments follow each other in particle order, so after the scan a particle's list is
        contiguous; :func:`finish_lists` sorts it.

        With ``stage_width`` > 0 the counting pass also keeps the neighbours it finds, each particle's first
        ``stage_width`` of them in ``stage`` (in the order of ``stage_count``'s atomics, zeroed before it), and the
        fill pass copies those into the particle's segment instead of scanning again: ten threads a particle,
        each every tenth entry. Only a particle with more neighbours than that is scanned twice. The order
        within a particle's segment then depends on the atomics; the list after :func:`finish_lists`'s sort does
        not (it is the same list either way: a neighbour appears once).

        A neighbouring cell farther from the particle than its largest cutoff (its radius + ``max_radius`` +
        the scan's reach: ``skin``, with bridges min(1.01 ``skin``, ``max_reach`` + ``skin``), the widest gap
        :func:`touch_cutoff` passes; the bridged pairs beyond come from the old lists) is not scanned: the cell
        edge ``cell_size`` is that cutoff for the largest particle (2 ``max_radius`` + the reach, the
        simulator's ``query_radius``), so the cutoff is read from it. For a smaller particle, or one away
        from the cell's faces, most corner and edge cells hold no neighbour (a drawdown's packing: 106
        candidates scanned a particle instead of 184). The margin of the test (1e-3 of a cell and 1e-6 of
        the coordinates) covers the rounding of the cell assignment, so no pair is lost and the lists are
        those of a full scan.
        """
        t = wp.tid()
        scan_threads = sorted_index.shape[0] * SCAN_ROWS
        scanning = t < scan_threads
        position = t // SCAN_ROWS
        row = t % SCAN_ROWS
        i = int(0)
        if scanning:
            i = sorted_index[position]
        else:
            i = t - scan_threads
            row = SCAN_ROWS
        entry = i * LIST_ROWS + row
        slot = int(0)
        if wp.static(staged) and fill != 0 and stage_width > 0:
            start = row_offset[i * LIST_ROWS]
            total = stage_count[i]
            copy = total <= stage_width and start + total <= capacity  # else finish_lists lists none for it
            for k in range(row, wp.min(total, stage_width), LIST_ROWS):
                if copy:
                    neighbor_out[start + k] = stage[i * stage_width + k]
                # The stage borrows memory that is copied whole after the rebuild (the history's scratch half):
                # zeroed after use, or the slots past the list's end would hold the order of the atomics.
                stage[i * stage_width + k] = 0
            if total <= stage_width:
                return
        if fill != 0:
            slot = row_offset[entry]
            if slot + row_count[entry] > capacity:
                return  # this segment does not fit: finish_lists lists no contacts for the particle
        if not scanning:
            # The bridged row: the particle's bridged pairs in the old lists beyond the scan's cutoff, listed
            # to their rupture distance + skin (both copies of a pair hold the same state, so i and j agree).
            found_bridged = int(0)
            if wp.static(has_bridges):
                x_b = x_in[i]
                r_own = particle_radius[i]
                for s in range(old_offset[i], old_offset[i] + old_count[i]):
                    if old_bridge[s] == BRIDGE_ALIVE:
                        j = old_neighbor[s]
                        d, r_a, r_b = pair_distance(i, j, x_b, x_in[j], r_own, particle_radius[j])
                        if not touch_cutoff(d, r_a, r_b, skin, max_reach) and d < r_a + r_b + max_reach + skin:
                            a = wp.min(i, j)
                            b = wp.max(i, j)
                            reach = pair_range(r_a, r_b, particle_liquid[a], particle_liquid[b], particle_theta[a],
                                               particle_theta[b], cap_factor)
                            if d < r_a + r_b + reach + skin:
                                if fill != 0:
                                    neighbor_out[slot] = j
                                    slot += 1
                                else:
                                    keep_staged(i, j, stage_width, stage_count, stage)
                                found_bridged += 1
            if fill == 0:
                row_count[entry] = found_bridged
            return
        coord = sorted_coord[position]
        world = sorted_world[position]
        x_i = sorted_x[position]
        r_i = sorted_radius[position]
        # The particle's offset from its cell's lower corner. In a clamped (far-away) cell it may exceed the
        # cell, and the gaps still bound the distances: the cells beyond the clamp are empty.
        inside = x_i - vec3(scalar(coord[0]), scalar(coord[1]), scalar(coord[2])) * cell_size
        scale = wp.max(wp.abs(x_i[0]), wp.max(wp.abs(x_i[1]), wp.abs(x_i[2])))
        # The cell edge is 2 max_radius + the scan's reach (the simulator's query_radius), so this is r_i + max_radius
        # + that reach: the widest gap touch_cutoff passes.
        cutoff = r_i - max_radius + cell_size + scalar(1e-3) * cell_size + scalar(1e-6) * scale
        gap_y = cell_gap(row % 3 - 1, inside[1], cell_size)
        gap_z = cell_gap(row // 3 - 1, inside[2], cell_size)
        found = int(0)
        for dx in range(3):
            gap_x = cell_gap(dx - 1, inside[0], cell_size)
            if gap_x * gap_x + gap_y * gap_y + gap_z * gap_z > cutoff * cutoff:
                continue
            k = row * 3 + dx
            cell = wp.vec3i(coord[0] + k % 3 - 1, coord[1] + (k // 3) % 3 - 1, coord[2] + k // 9 - 1)
            bucket = neighbor_bucket(coord, k, world, mask)
            first = bucket_start[bucket]
            for q in range(first, first + bucket_count[bucket]):
                # A bucket may hold other cells (hash collisions, or two of the 27 cells sharing a
                # bucket): take a candidate only in the visit of its own cell, so each is seen once.
                cj = sorted_coord[q]
                if cj[0] == cell[0] and cj[1] == cell[1] and cj[2] == cell[2]:
                    j = sorted_index[q]
                    if j != i and sorted_world[q] == world:
                        d, r_a, r_b = pair_distance(i, j, x_i, sorted_x[q], r_i, sorted_radius[q])
                        if touch_cutoff(d, r_a, r_b, skin, max_reach):
                            if fill != 0:
                                neighbor_out[slot] = j
                                slot += 1
                            else:
                                keep_staged(i, j, stage_width, stage_count, stage)
                            found += 1
        if fill == 0:
            row_count[entry] = found

    @wp.kernel(module="unique", enable_backward=False)
    def finish_lists(
        row_offset: wp.array(dtype=wp.int32),
        row_count: wp.array(dtype=wp.int32),
        total_in: wp.array(dtype=wp.int32),
        capacity: wp.int32,
        offset_out: wp.array(dtype=wp.int32),
        count_out: wp.array(dtype=wp.int32),
        neighbor_out: wp.array(dtype=wp.int32),
        status: wp.array(dtype=wp.int32),
        step_counter: wp.array(dtype=wp.int32),
    ):
        """Each particle's list from its rows' segments: offset, count, sorted by neighbour index (a
        deterministic order, and binary search for history). A list that does not fit is left empty."""
        i = wp.tid()
        first = i * LIST_ROWS
        last = first + LIST_ROWS - 1
        start = row_offset[first]
        end = row_offset[last] + row_count[last]
        if i == 0:
            status[STATUS_PAIR_NEEDED] = total_in[0]
            status[STATUS_PAIR_PEAK] = wp.max(status[STATUS_PAIR_PEAK], total_in[0])
            if total_in[0] > capacity:
                if status[STATUS_PAIR_OVERFLOW] == 0 and status[STATUS_WALL_OVERFLOW] == 0:
                    status[STATUS_OVERFLOW_STEP] = step_counter[0] + 1  # a rebuild precedes its step's count
                status[STATUS_PAIR_OVERFLOW] = 1
        offset_out[i] = start
        if end > capacity:
            # This particle's list does not fit: list no contacts for it, so that no kernel reads or
            # writes past the buffers. The overflow flag makes the simulator grow (at construction) or raise.
            count_out[i] = 0
            return
        count_out[i] = end - start
        for s in range(start + 1, end):
            key = neighbor_out[s]
            k = s - 1
            while k >= start and neighbor_out[k] > key:
                neighbor_out[k + 1] = neighbor_out[k]
                k -= 1
            neighbor_out[k + 1] = key

    @wp.kernel(module="unique", enable_backward=False)
    def carry_pair_history(
        old_offset: wp.array(dtype=wp.int32),
        old_count: wp.array(dtype=wp.int32),
        old_neighbor: wp.array(dtype=wp.int32),
        old_spring: wp.array(dtype=vec3),
        old_roll: wp.array(dtype=vec3),
        old_bridge: wp.array(dtype=wp.int32),
        new_offset: wp.array(dtype=wp.int32),
        new_count: wp.array(dtype=wp.int32),
        new_neighbor: wp.array(dtype=wp.int32),
        capacity: wp.int32,
        new_spring: wp.array(dtype=vec3),
        new_roll: wp.array(dtype=vec3),
        new_bridge: wp.array(dtype=wp.int32),
    ):
        """Each new slot's history from the same pair's slot in the lists being replaced (zero if new).
        ``CARRY_LANES`` threads a particle, each binary-searching every ``CARRY_LANES``-th slot of its new
        list: the searches of a list run side by side instead of one after another (launch
        ``CARRY_LANES`` x particles threads)."""
        t = wp.tid()
        i = t // CARRY_LANES
        start = new_offset[i]
        end = start + new_count[i]
        if end > capacity:
            return
        old_start = old_offset[i]
        old_end = old_start + old_count[i]
        for c in range(start + t % CARRY_LANES, end, CARRY_LANES):
            lo = list_slot(old_neighbor, old_start, old_end, new_neighbor[c])
            spring = vec3(zero, zero, zero)
            roll = vec3(zero, zero, zero)
            bridge = int(0)
            if lo >= 0:
                spring = old_spring[lo]
                if wp.static(rolling):
                    roll = old_roll[lo]
                if wp.static(has_bridges):
                    bridge = old_bridge[lo]
            new_spring[c] = spring
            if wp.static(rolling):
                new_roll[c] = roll
            if wp.static(has_bridges):
                new_bridge[c] = bridge

    @wp.func
    def wall_candidate(x_i: vec3, r_i: scalar, particle_liquid: wp.array(dtype=scalar),
                       particle_theta: wp.array(dtype=scalar), i: int, w: int, wall_kind: wp.array(dtype=wp.int32),
                       wall_mesh: wp.array(dtype=wp.uint64), wall_point: wp.array(dtype=vec3),
                       wall_normal: wp.array(dtype=vec3), wall_edges: wp.array(dtype=vec3),
                       wall_offset: wp.array(dtype=vec3),
                       wall_cohesive: wp.array(dtype=wp.int32), wall_theta: wp.array(dtype=scalar),
                       cap_factor: scalar, skin: scalar) -> bool:
        """True if wall w is within the particle's reach (radius + bridge range) plus the skin."""
        reach = zero
        if wp.static(has_bridges):
            if wall_cohesive[w] != 0:
                reach = wall_range(r_i, particle_liquid[i], particle_theta[i], wall_theta[w], cap_factor)
        limit = r_i + reach + skin
        dist, n, found = wall_distance(wall_kind[w], wall_mesh[w], wall_point[w], wall_normal[w], wall_edges[2 * w],
                                       wall_edges[2 * w + 1], wall_offset[w], x_i, limit)
        return found and dist < limit

    @wp.func
    def clear_slot(slot: int, slot_wall: wp.array(dtype=wp.int32), slot_spring: wp.array(dtype=vec3),
                   slot_roll: wp.array(dtype=vec3), slot_bridge: wp.array(dtype=wp.int32)):
        slot_wall[slot] = -1
        slot_spring[slot] = vec3(zero, zero, zero)
        if wp.static(rolling):
            slot_roll[slot] = vec3(zero, zero, zero)
        if wp.static(has_bridges):
            slot_bridge[slot] = 0

    @wp.func
    def slot_key(w: int) -> int:
        if w < 0:
            return 2147483647  # free slots sort last
        return w

    @wp.func
    def swap_slots(a: int, b: int, slot_wall: wp.array(dtype=wp.int32), slot_spring: wp.array(dtype=vec3),
                   slot_roll: wp.array(dtype=vec3), slot_bridge: wp.array(dtype=wp.int32)):
        w = slot_wall[a]
        slot_wall[a] = slot_wall[b]
        slot_wall[b] = w
        s = slot_spring[a]
        slot_spring[a] = slot_spring[b]
        slot_spring[b] = s
        if wp.static(rolling):
            m = slot_roll[a]
            slot_roll[a] = slot_roll[b]
            slot_roll[b] = m
        if wp.static(has_bridges):
            f = slot_bridge[a]
            slot_bridge[a] = slot_bridge[b]
            slot_bridge[b] = f

    @wp.kernel(module="unique", enable_backward=False)
    def rebuild_wall_slots(
        x_in: wp.array(dtype=vec3),
        particle_radius: wp.array(dtype=scalar),
        particle_liquid: wp.array(dtype=scalar),
        particle_theta: wp.array(dtype=scalar),
        wall_count: wp.int32,
        wall_kind: wp.array(dtype=wp.int32),
        wall_mesh: wp.array(dtype=wp.uint64),
        wall_point: wp.array(dtype=vec3),
        wall_normal: wp.array(dtype=vec3),
        wall_edges: wp.array(dtype=vec3),
        wall_offset: wp.array(dtype=vec3),
        wall_cohesive: wp.array(dtype=wp.int32),
        wall_theta: wp.array(dtype=scalar),
        cap_factor: scalar,
        skin: scalar,
        wall_slots: wp.int32,
        slot_wall: wp.array(dtype=wp.int32),
        slot_spring: wp.array(dtype=vec3),
        slot_roll: wp.array(dtype=vec3),
        slot_bridge: wp.array(dtype=wp.int32),
        status: wp.array(dtype=wp.int32),
        step_counter: wp.array(dtype=wp.int32),
        particle_world: wp.array(dtype=wp.int32),
        world_frozen: wp.array(dtype=wp.int32),
    ):
        """Candidate walls within reach + skin, updated in place (each thread owns its slots; a frozen world's
        particle keeps its slots and their history, as its wall contacts are not evaluated while it is frozen).

        A wall that stays a candidate keeps its history; a wall that is no longer one frees its slot; a
        new candidate takes a free slot with zero history. The slots are then sorted by wall index (free
        ones last, histories moved along): the wall contacts are summed in slot order, and without a
        canonical order the sum of three or more would depend on when each wall entered the skin shell,
        and so on the skin.
        """
        i = wp.tid()
        if wp.static(freezable):
            if world_frozen_at(i, particle_world, world_frozen):
                return
        x_i = x_in[i]
        r_i = particle_radius[i]
        base = i * wall_slots
        for k in range(wall_slots):
            w = slot_wall[base + k]
            if w >= 0:
                if not wall_candidate(x_i, r_i, particle_liquid, particle_theta, i, w, wall_kind, wall_mesh,
                                      wall_point, wall_normal, wall_edges, wall_offset, wall_cohesive, wall_theta,
                                      cap_factor, skin):
                    clear_slot(base + k, slot_wall, slot_spring, slot_roll, slot_bridge)
        for w in range(wall_count):
            if wall_candidate(x_i, r_i, particle_liquid, particle_theta, i, w, wall_kind, wall_mesh, wall_point,
                              wall_normal, wall_edges, wall_offset, wall_cohesive, wall_theta, cap_factor, skin):
                present = bool(False)
                free = int(-1)
                for k in range(wall_slots):
                    if slot_wall[base + k] == w:
                        present = True
                    if free < 0 and slot_wall[base + k] < 0:
                        free = k
                if not present:
                    if free < 0:
                        if status[STATUS_PAIR_OVERFLOW] == 0 and status[STATUS_WALL_OVERFLOW] == 0:
                            status[STATUS_OVERFLOW_STEP] = step_counter[0] + 1  # as in finish_lists
                        status[STATUS_WALL_OVERFLOW] = 1
                    else:
                        clear_slot(base + free, slot_wall, slot_spring, slot_roll, slot_bridge)
                        slot_wall[base + free] = w
        for k in range(1, wall_slots):  # insertion sort: a handful of slots
            j = k
            while j > 0:
                if slot_key(slot_wall[base + j - 1]) <= slot_key(slot_wall[base + j]):
                    break
                swap_slots(base + j - 1, base + j, slot_wall, slot_spring, slot_roll, slot_bridge)
                j -= 1

    return list_neighbors, finish_lists, carry_pair_history, rebuild_wall_slots
