"""The contact-force kernels. Particle and balanced modes: a wall pass (one thread per particle at a wall
sums its wall contacts), then one thread per particle gathers its pair contacts onto that. Contact and
pair modes: one launch with a thread per particle at a wall (its wall contacts) and one per contact slot,
then one thread per particle adds its slots to its wall sums.

Each particle loops over its own wall slots and (sorted) neighbour list, so force sums need no
atomics and are deterministic. A pair appears in both particles' lists; both copies
evaluate the contact in the canonical order (a = min(i, j), b = max(i, j)) from identical
inputs, so their histories stay bitwise equal and Newton's third law holds exactly.
"""

import functools

import warp as wp

from ..model import PAIR_BETA, PAIR_COLUMNS, PAIR_E, PAIR_G, PAIR_MU, PAIR_MU_R, WALL_KINDS, vec3_type
from .cohesion import BRIDGE_ALIVE, BRIDGE_CLEARED, BRIDGE_NONE, make_cohesion
from .detection import list_slot
from .integrate import make_drift, make_kick, skip_frozen_kick, step_kernel_options, world_frozen_at
from .terms import make_terms
from .walls import make_wall_geometry

#: The slot modes' pair pass in float32 is capped at this many registers unless force_max_registers says
#: otherwise: it carries the wall contacts (86 registers uncapped with rectangle walls, 96 with mesh walls)
#: and would hold 2 blocks of 256 per multiprocessor instead of 3; capped, it spills 24 B. H200, ELB:
#: the flowing drawdown's step 51.3 -> 47.0 us, 906 -> 696 us at 1M (benchmarks/RESULTS.md, session 7).
PAIR_PASS_REGISTERS = 80


def make_force_kernel(scalar, law_key: tuple):
    """The per-particle force kernel for a scalar type and a :meth:`ContactLaw.kernel_key`."""
    return make_force_kernels(scalar, law_key, None)["particle"]


def block_register_limit(block_dim=None):
    """Registers a thread may use for a block of ``block_dim`` threads (None: Warp's 256) to launch: CUDA's
    65,536 a block, allocated 8 a thread at a time (None where 255, a thread's most, fits: up to 256
    threads). The force kernels take 77-96 uncapped, so above 819 threads they need the cap to launch."""
    threads = 256 if block_dim is None else int(block_dim)
    limit = 65536 // threads // 8 * 8
    return None if limit >= 255 else limit


def default_pair_pass_registers(block_dim=None) -> int:
    """The slot modes' pair-pass cap in float32 without ``force_max_registers``: :data:`PAIR_PASS_REGISTERS`,
    lowered to :func:`block_register_limit` for large blocks (64 at 1024 threads)."""
    limit = block_register_limit(block_dim)
    return PAIR_PASS_REGISTERS if limit is None else min(PAIR_PASS_REGISTERS, limit)


@functools.cache
def make_force_kernels(scalar, law_key: tuple, max_registers=None, wall_kinds=WALL_KINDS, block_dim=None,
                       fast_math=False, freezable=False):
    """Build the force kernels for a scalar type and a :meth:`ContactLaw.kernel_key`; ``max_registers``
    caps the registers per thread of the four force kernels on CUDA (None: the compiler's choice up to
    what a block of ``block_dim`` threads holds, :func:`block_register_limit`, and for the slot modes' pair
    pass in float32 :func:`default_pair_pass_registers`); ``wall_kinds``: the wall kinds to compile
    (:attr:`Model.wall_kinds`); ``fast_math``: :func:`~warp_dem.kernels.integrate.step_kernel_options`;
    ``freezable``: the kernels pass over the particles of a frozen world (``world_frozen``, a flag a world:
    :meth:`Simulator.freeze_world`), leaving their forces, histories and state as they are.

    Returns a dict: ``walls`` (the particle and balanced modes' wall pass over the particles at a wall);
    ``wall_list`` (lists and flags those particles after each rebuild, in every mode); ``particle`` (one
    thread per particle gathers its pair contacts onto the wall sums: the default);
    ``contact``, ``sum`` and ``owners`` (contact mode: the wall list's threads sum their particles' wall
    contacts and one thread per directed contact evaluates it into per-slot force/torque buffers, then one
    thread per particle adds its slots in list order to its wall sums — more threads in flight for the same
    arithmetic, bitwise the same results; ``owners`` maps slots to particles after each rebuild).
    """
    rolling, kind, area, viscous, capped, friction_includes_cohesion = law_key
    vec3 = vec3_type(scalar)
    t = make_terms(scalar)
    _pair_range, _wall_range, pair_attraction, wall_attraction = make_cohesion(scalar, kind, area, viscous, capped)
    wall_distance = make_wall_geometry(scalar, wall_kinds)
    kick_particle = make_kick(scalar)
    kick_drift_particle, advance_wall = make_drift(scalar)
    has_bridges = kind == "elb"
    zero = scalar(0.0)
    zero3 = vec3(zero, zero, zero)
    step_kernel = step_kernel_options(fast_math)
    compiler_choice = max_registers is None
    if compiler_choice:
        max_registers = block_register_limit(block_dim)
    pair_pass_registers = max_registers
    if compiler_choice and scalar == wp.float32:
        pair_pass_registers = default_pair_pass_registers(block_dim)

    @wp.func
    def contact(n: vec3, delta: scalar, v_rel: vec3, w_rel: vec3, r_eff: scalar, m_eff: scalar, e_eff: scalar,
                g_eff: scalar, beta: scalar, mu: scalar, mu_r: scalar, attraction: scalar, spring_old: vec3,
                roll_old: vec3, dt: scalar):
        """Returns (force on a, tangential force on a, rolling torque on a, spring, rolling spring)."""
        if not (delta > zero):  # also catches NaN, so a bad particle does not poison its neighbours
            return attraction * n, zero3, zero3, zero3, zero3
        v_n = wp.dot(v_rel, n)
        f_n = t.normal_force(delta, v_n, r_eff, m_eff, e_eff, beta)
        f_cap = wp.abs(f_n)
        if wp.static(friction_includes_cohesion):
            f_cap = wp.abs(f_n - attraction)
        f_t, spring, k_t = t.tangential_force(spring_old, n, v_rel - v_n * n, delta, r_eff, m_eff, g_eff, beta,
                                              mu * f_cap, dt)
        m_roll = zero3
        roll = zero3
        if wp.static(rolling):
            m_roll, roll = t.rolling_torque(roll_old, n, w_rel, k_t, r_eff, mu_r * r_eff * f_cap, dt)
        return (attraction - f_n) * n + f_t, f_t, m_roll, spring, roll

    @wp.func
    def matched_mirror(c: int, contact_mirror: wp.array(dtype=wp.int32)):
        """Pair mode: slot ``c``'s mirror if the two slots name each other (else -1: ``c`` evaluates its own
        direction only). Lists from the detection are symmetric, so this always matches there; the check
        keeps a one-sided, duplicate or self entry from being written by two threads."""
        m = contact_mirror[c]
        if m < 0 or m == c:
            return -1
        if contact_mirror[m] != c:
            return -1
        return m

    @wp.func
    def slot_gap(i: int, c: int, particle_radius: wp.array(dtype=scalar), x_in: wp.array(dtype=vec3),
                 contact_neighbor: wp.array(dtype=wp.int32), contact_bridge: wp.array(dtype=wp.int32)):
        """Contact ``c`` of particle ``i`` in the canonical order: (j, a = min, b = max, r_a, r_b [m], x_b - x_a
        [m], centre distance [m], overlap [m] (< 0: a gap), bridge state before this step)."""
        j = contact_neighbor[c]
        a = wp.min(i, j)
        b = wp.max(i, j)
        r_a = particle_radius[a]
        r_b = particle_radius[b]
        d_vec = x_in[b] - x_in[a]
        d = wp.length(d_vec)
        delta = r_a + r_b - d
        bridge_old = int(0)
        if wp.static(has_bridges):
            bridge_old = contact_bridge[c]
        return j, a, b, r_a, r_b, d_vec, d, delta, bridge_old

    @wp.func
    def apart_unbridged(delta: scalar, bridge_old: int) -> bool:
        """Listed but apart and without a bridge (half a flowing drawdown's list: the skin and the bridges'
        reach): no force, the springs restart from zero."""
        return delta < zero and bridge_old != BRIDGE_ALIVE

    @wp.func
    def clear_apart(c: int, mirror: int, bridge_old: int, contact_spring: wp.array(dtype=vec3),
                    contact_roll: wp.array(dtype=vec3), contact_bridge: wp.array(dtype=wp.int32)):
        """The history of an apart slot without a bridge (and of its ``mirror``, if >= 0): springs zeroed. With
        bridge state they are zeroed at the first evaluation apart without a bridge (state BRIDGE_CLEARED after
        it) and not rewritten while the pair stays apart: the particle mode's apart slot costs no stores then
        (a 64-world batch 4% faster on an H200, benchmarks/RESULTS.md, session 8)."""
        if bridge_old != BRIDGE_CLEARED:
            contact_spring[c] = zero3
            if wp.static(rolling):
                contact_roll[c] = zero3
            if wp.static(has_bridges):
                contact_bridge[c] = BRIDGE_CLEARED
            if mirror >= 0:
                contact_spring[mirror] = zero3
                if wp.static(rolling):
                    contact_roll[mirror] = zero3
                if wp.static(has_bridges):
                    contact_bridge[mirror] = BRIDGE_CLEARED

    @wp.func
    def pair_term(i: int, c: int, mirror: int, strength: scalar, cap_factor: scalar, viscosity: scalar, dt: scalar,
                  particle_radius: wp.array(dtype=scalar), particle_mass: wp.array(dtype=scalar),
                  particle_material: wp.array(dtype=wp.int32), particle_liquid: wp.array(dtype=scalar),
                  particle_theta: wp.array(dtype=scalar), pair_table: wp.array(dtype=scalar), material_count: wp.int32,
                  x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3), w_in: wp.array(dtype=vec3),
                  contact_neighbor: wp.array(dtype=wp.int32), contact_spring: wp.array(dtype=vec3),
                  contact_roll: wp.array(dtype=vec3), contact_bridge: wp.array(dtype=wp.int32),
                  bridge_events: wp.array(dtype=wp.int32)):
        """Contact ``c`` of particle ``i``, evaluated in the canonical order (a = min, b = max); history updated
        in slot ``c`` and, if ``mirror`` >= 0, in the neighbour's slot of the same pair (the copies stay equal).

        Returns (force on i, torque on i, torque on the neighbour, touching 0/1, bridged across a gap 0/1);
        the force on the neighbour is minus the force on i.
        """
        _j, a, b, r_a, r_b, d_vec, d, delta, bridge_old = slot_gap(i, c, particle_radius, x_in, contact_neighbor,
                                                                    contact_bridge)
        return pair_term_at(i, c, mirror, a, b, r_a, r_b, d_vec, d, delta, bridge_old, strength, cap_factor,
                            viscosity, dt, particle_mass, particle_material, particle_liquid, particle_theta,
                            pair_table, material_count, v_in, w_in, contact_spring, contact_roll, contact_bridge,
                            bridge_events)

    @wp.func
    def pair_term_at(i: int, c: int, mirror: int, a: int, b: int, r_a: scalar, r_b: scalar, d_vec: vec3, d: scalar,
                     delta: scalar, bridge_old: int, strength: scalar, cap_factor: scalar, viscosity: scalar,
                     dt: scalar, particle_mass: wp.array(dtype=scalar), particle_material: wp.array(dtype=wp.int32),
                     particle_liquid: wp.array(dtype=scalar), particle_theta: wp.array(dtype=scalar),
                     pair_table: wp.array(dtype=scalar), material_count: wp.int32, v_in: wp.array(dtype=vec3),
                     w_in: wp.array(dtype=vec3), contact_spring: wp.array(dtype=vec3),
                     contact_roll: wp.array(dtype=vec3), contact_bridge: wp.array(dtype=wp.int32),
                     bridge_events: wp.array(dtype=wp.int32)):
        """:func:`pair_term` from the slot's :func:`slot_gap` values."""
        n = d_vec / wp.max(d, scalar(1.0e-30))
        l_a = r_a - scalar(0.5) * delta
        l_b = r_b - scalar(0.5) * delta
        if apart_unbridged(delta, bridge_old):
            # No force: the values below are those of the full evaluation with these inputs, signed zeros
            # included, without its loads and arithmetic.
            clear_apart(c, mirror, bridge_old, contact_spring, contact_roll, contact_bridge)
            f_apart = zero * n
            torque_a_apart = wp.cross(l_a * n, zero3) + zero3
            torque_b_apart = wp.cross(l_b * n, zero3) - zero3
            if i == a:
                return f_apart, torque_a_apart, torque_b_apart, 0, 0
            return -f_apart, torque_b_apart, torque_a_apart, 0, 0
        w_a = w_in[a]
        w_b = w_in[b]
        v_rel = v_in[a] - v_in[b] + wp.cross(w_a, l_a * n) + wp.cross(w_b, l_b * n)
        m_a = particle_mass[a]
        m_b = particle_mass[b]
        r_eff = r_a * r_b / (r_a + r_b)
        m_eff = m_a * m_b / (m_a + m_b)
        row = int(0)
        if material_count > 1:
            row = (particle_material[a] * material_count + particle_material[b]) * PAIR_COLUMNS
        liquid_a = zero
        liquid_b = zero
        theta_a = zero
        theta_b = zero
        if wp.static(has_bridges):
            liquid_a = particle_liquid[a]
            liquid_b = particle_liquid[b]
            theta_a = particle_theta[a]
            theta_b = particle_theta[b]
        attraction, bridge = pair_attraction(d, delta, wp.dot(v_rel, n), r_a, r_b, r_eff, liquid_a, liquid_b,
                                             theta_a, theta_b, strength, cap_factor, viscosity, bridge_old)
        spring_old = contact_spring[c]
        roll_old = zero3
        if wp.static(rolling):
            roll_old = contact_roll[c]
        f_a, f_t, m_roll, spring, roll = contact(
            n, delta, v_rel, w_a - w_b, r_eff, m_eff, pair_table[row + PAIR_E], pair_table[row + PAIR_G],
            pair_table[row + PAIR_BETA], pair_table[row + PAIR_MU], pair_table[row + PAIR_MU_R], attraction,
            spring_old, roll_old, dt)
        contact_spring[c] = spring
        if wp.static(rolling):
            contact_roll[c] = roll
        if mirror >= 0:
            contact_spring[mirror] = spring
            if wp.static(rolling):
                contact_roll[mirror] = roll
        bridged = int(0)
        if wp.static(has_bridges):
            contact_bridge[c] = bridge
            if mirror >= 0:
                contact_bridge[mirror] = bridge
            if i == a:
                if bridge == BRIDGE_ALIVE and bridge_old != BRIDGE_ALIVE:
                    wp.atomic_add(bridge_events, 0, 1)
                if bridge != BRIDGE_ALIVE and bridge_old == BRIDGE_ALIVE:
                    wp.atomic_add(bridge_events, 1, 1)
            if bridge == BRIDGE_ALIVE and delta < zero:
                bridged = 1
        touching = int(0)
        if delta > zero:
            touching = 1
        torque_a = wp.cross(l_a * n, f_t) + m_roll
        torque_b = wp.cross(l_b * n, f_t) - m_roll
        if i == a:
            return f_a, torque_a, torque_b, touching, bridged
        # -f_a: x + (-y) is x - y bit for bit, so summing this equals subtracting f_a.
        return -f_a, torque_b, torque_a, touching, bridged

    @wp.kernel(**step_kernel)
    def list_wall_particles(wall_slots: wp.int32, wall_slot_wall: wp.array(dtype=wp.int32),
                            wall_particle_count: wp.array(dtype=wp.int32), wall_particles: wp.array(dtype=wp.int32),
                            wall_mark: wp.array(dtype=wp.int32)):
        """After a rebuild: append particle ``i`` to ``wall_particles`` if any of its wall slots is in use
        (``wall_particle_count`` zeroed before the launch) and flag it in ``wall_mark``. The order of the list
        depends on the atomics, the results do not: each particle's walls are summed by one thread."""
        i = wp.tid()
        used = int(0)
        for k in range(wall_slots):
            if wall_slot_wall[i * wall_slots + k] >= 0:
                used = 1
        wall_mark[i] = used
        if used != 0:
            wall_particles[wp.atomic_add(wall_particle_count, 0, 1)] = i

    @wp.func
    def wall_contacts(i: int, particle_radius: wp.array(dtype=scalar), particle_mass: wp.array(dtype=scalar),
                      particle_material: wp.array(dtype=wp.int32), particle_world: wp.array(dtype=wp.int32),
                      particle_liquid: wp.array(dtype=scalar), particle_theta: wp.array(dtype=scalar),
                      wall_table: wp.array(dtype=scalar), wall_count: wp.int32, wall_kind: wp.array(dtype=wp.int32),
                      wall_mesh: wp.array(dtype=wp.uint64), wall_point: wp.array(dtype=vec3),
                      wall_normal: wp.array(dtype=vec3), wall_edges: wp.array(dtype=vec3),
                      wall_cohesive: wp.array(dtype=wp.int32),
                      wall_theta: wp.array(dtype=scalar), world_strength: wp.array(dtype=scalar), cap_factor: scalar,
                      viscosity: scalar, dt: scalar, x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3),
                      w_in: wp.array(dtype=vec3), wall_offset: wp.array(dtype=vec3),
                      wall_velocity: wp.array(dtype=vec3), wall_slots: wp.int32,
                      wall_slot_wall: wp.array(dtype=wp.int32), wall_spring: wp.array(dtype=vec3),
                      wall_roll: wp.array(dtype=vec3), wall_bridge: wp.array(dtype=wp.int32),
                      bridge_events: wp.array(dtype=wp.int32)):
        """Particle ``i``'s wall contacts, in slot order, history updated: returns their (force [N], torque
        [N m]) sums."""
        force = zero3
        torque = zero3
        base = i * wall_slots
        x_i = x_in[i]
        r_i = particle_radius[i]
        for k in range(wall_slots):
            slot = base + k
            w = wall_slot_wall[slot]
            if w < 0:
                continue
            # Body b is the wall (R = inf, m = inf, no rotation).
            dist, n, found = wall_distance(wall_kind[w], wall_mesh[w], wall_point[w], wall_normal[w],
                                           wall_edges[2 * w], wall_edges[2 * w + 1], wall_offset[w], x_i,
                                           scalar(4.0) * r_i)
            if not found:
                wall_spring[slot] = zero3
                if wp.static(rolling):
                    wall_roll[slot] = zero3
                if wp.static(has_bridges):
                    if wall_bridge[slot] == BRIDGE_ALIVE:
                        wp.atomic_add(bridge_events, 1, 1)
                    wall_bridge[slot] = BRIDGE_NONE
                continue
            delta = r_i - dist
            l_i = r_i - scalar(0.5) * delta
            w_i = w_in[i]
            v_rel = v_in[i] - wall_velocity[w] + wp.cross(w_i, l_i * n)
            row = (particle_material[i] * wall_count + w) * PAIR_COLUMNS
            attraction = zero
            bridge = int(0)
            bridge_old = int(0)
            if wp.static(kind != "none"):
                if wall_cohesive[w] != 0:
                    liquid_i = zero
                    theta_i = zero
                    theta_w = zero
                    if wp.static(has_bridges):
                        bridge_old = wall_bridge[slot]
                        liquid_i = particle_liquid[i]
                        theta_i = particle_theta[i]
                        theta_w = wall_theta[w]
                    attraction, bridge = wall_attraction(delta, wp.dot(v_rel, n), r_i, liquid_i, theta_i, theta_w,
                                                         world_strength[particle_world[i]], cap_factor, viscosity,
                                                         bridge_old)
            spring_old = wall_spring[slot]
            roll_old = zero3
            if wp.static(rolling):
                roll_old = wall_roll[slot]
            f_a, f_t, m_roll, spring, roll = contact(
                n, delta, v_rel, w_i, r_i, particle_mass[i], wall_table[row + PAIR_E], wall_table[row + PAIR_G],
                wall_table[row + PAIR_BETA], wall_table[row + PAIR_MU], wall_table[row + PAIR_MU_R], attraction,
                spring_old, roll_old, dt)
            wall_spring[slot] = spring
            if wp.static(rolling):
                wall_roll[slot] = roll
            if wp.static(has_bridges):
                wall_bridge[slot] = bridge
                if bridge == BRIDGE_ALIVE and bridge_old != BRIDGE_ALIVE:
                    wp.atomic_add(bridge_events, 0, 1)
                if bridge != BRIDGE_ALIVE and bridge_old == BRIDGE_ALIVE:
                    wp.atomic_add(bridge_events, 1, 1)
            force += f_a
            torque += wp.cross(l_i * n, f_t) + m_roll
        return force, torque

    @wp.func
    def listed_wall_contacts(t: int, particle_radius: wp.array(dtype=scalar), particle_mass: wp.array(dtype=scalar),
                             particle_material: wp.array(dtype=wp.int32), particle_world: wp.array(dtype=wp.int32),
                             particle_liquid: wp.array(dtype=scalar), particle_theta: wp.array(dtype=scalar),
                             wall_table: wp.array(dtype=scalar), wall_count: wp.int32,
                             wall_kind: wp.array(dtype=wp.int32), wall_mesh: wp.array(dtype=wp.uint64),
                             wall_point: wp.array(dtype=vec3), wall_normal: wp.array(dtype=vec3),
                             wall_edges: wp.array(dtype=vec3), wall_cohesive: wp.array(dtype=wp.int32),
                             wall_theta: wp.array(dtype=scalar),
                             world_strength: wp.array(dtype=scalar), cap_factor: scalar, viscosity: scalar,
                             dt: scalar, x_in: wp.array(dtype=vec3), v_in: wp.array(dtype=vec3),
                             w_in: wp.array(dtype=vec3), wall_offset: wp.array(dtype=vec3),
                             wall_velocity: wp.array(dtype=vec3), wall_slots: wp.int32,
                             wall_slot_wall: wp.array(dtype=wp.int32), wall_spring: wp.array(dtype=vec3),
                             wall_roll: wp.array(dtype=vec3), wall_bridge: wp.array(dtype=wp.int32),
                             wall_particle_count: wp.array(dtype=wp.int32), wall_particles: wp.array(dtype=wp.int32),
                             bridge_events: wp.array(dtype=wp.int32), force_out: wp.array(dtype=vec3),
                             torque_out: wp.array(dtype=vec3), world_frozen: wp.array(dtype=wp.int32)):
        """Entry ``t`` of the wall list (nothing past its count): that particle's wall contacts, summed into
        ``force_out`` / ``torque_out`` [N, N m] (none for a particle of a frozen world)."""
        if t >= wall_particle_count[0]:
            return
        i = wall_particles[t]
        if wp.static(freezable):
            if world_frozen_at(i, particle_world, world_frozen):
                return
        force, torque = wall_contacts(
            i, particle_radius, particle_mass, particle_material, particle_world, particle_liquid, particle_theta,
            wall_table, wall_count, wall_kind, wall_mesh, wall_point, wall_normal, wall_edges, wall_cohesive,
            wall_theta, world_strength, cap_factor, viscosity, dt, x_in, v_in, w_in, wall_offset, wall_velocity,
            wall_slots, wall_slot_wall, wall_spring, wall_roll, wall_bridge, bridge_events)
        force_out[i] = force
        torque_out[i] = torque

    @wp.kernel(**step_kernel, cuda_max_registers=max_registers)
    def wall_forces(
        particle_radius: wp.array(dtype=scalar),
        particle_mass: wp.array(dtype=scalar),
        particle_material: wp.array(dtype=wp.int32),
        particle_world: wp.array(dtype=wp.int32),
        particle_liquid: wp.array(dtype=scalar),
        particle_theta: wp.array(dtype=scalar),
        wall_table: wp.array(dtype=scalar),
        wall_count: wp.int32,
        wall_kind: wp.array(dtype=wp.int32),
        wall_mesh: wp.array(dtype=wp.uint64),
        wall_point: wp.array(dtype=vec3),
        wall_normal: wp.array(dtype=vec3),
        wall_edges: wp.array(dtype=vec3),
        wall_cohesive: wp.array(dtype=wp.int32),
        wall_theta: wp.array(dtype=scalar),
        world_strength: wp.array(dtype=scalar),
        cap_factor: scalar,
        viscosity: scalar,
        dt: scalar,
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        w_in: wp.array(dtype=vec3),
        wall_offset: wp.array(dtype=vec3),
        wall_velocity: wp.array(dtype=vec3),
        wall_slots: wp.int32,
        wall_slot_wall: wp.array(dtype=wp.int32),
        wall_spring: wp.array(dtype=vec3),
        wall_roll: wp.array(dtype=vec3),
        wall_bridge: wp.array(dtype=wp.int32),
        wall_particle_count: wp.array(dtype=wp.int32),
        wall_particles: wp.array(dtype=wp.int32),
        bridge_events: wp.array(dtype=wp.int32),
        force_out: wp.array(dtype=vec3),
        torque_out: wp.array(dtype=vec3),
        world_frozen: wp.array(dtype=wp.int32),
    ):
        """Particle and balanced modes: thread t < ``wall_particle_count`` sums the wall contacts of particle
        ``wall_particles[t]`` into ``force_out`` / ``torque_out`` [N, N m], which the gather then adds to (for
        the particles ``wall_mark`` flags). Launch N threads.

        A pass of its own because a wall contact (the mesh query and a full contact law) needs about as many
        registers as the pair law: in the gather it held it at a quarter of the resident warps. The packed
        list keeps the threads near a wall together (0.17 wall slots in use per particle in the drawdown).
        """
        listed_wall_contacts(
            wp.tid(), particle_radius, particle_mass, particle_material, particle_world, particle_liquid,
            particle_theta, wall_table, wall_count, wall_kind, wall_mesh, wall_point, wall_normal, wall_edges,
            wall_cohesive, wall_theta, world_strength, cap_factor, viscosity, dt, x_in, v_in, w_in, wall_offset,
            wall_velocity, wall_slots, wall_slot_wall, wall_spring, wall_roll, wall_bridge, wall_particle_count,
            wall_particles, bridge_events, force_out, torque_out, world_frozen)

    @wp.func
    def canonical_zero(sum: vec3) -> vec3:
        """``sum`` + (+0): -0 becomes +0, every other value stays bit for bit (IEEE addition), so that a sum with
        the apart slots' signed zeros (the slot modes) and one without them (the particle mode) are the same
        bytes. Round to nearest, a sum from +0 never reaches -0; with flush-to-zero (``fast_math`` on CUDA) a
        partial sum can, and the apart slots' +0 would then turn it to +0 in one mode only."""
        return sum + zero3

    @wp.func
    def store_particle(i: int, force: vec3, torque: vec3, touching: int, bridged: int, force_sum: scalar,
                       force_out: wp.array(dtype=vec3), torque_out: wp.array(dtype=vec3),
                       touch_count_out: wp.array(dtype=wp.int32), bridge_count_out: wp.array(dtype=wp.int32),
                       force_sum_out: wp.array(dtype=scalar)):
        force_out[i] = force
        torque_out[i] = torque
        touch_count_out[i] = touching
        bridge_count_out[i] = bridged
        force_sum_out[i] = force_sum

    @wp.kernel(**step_kernel, cuda_max_registers=max_registers)
    def compute_forces(
        # Model:
        particle_radius: wp.array(dtype=scalar),
        particle_mass: wp.array(dtype=scalar),
        particle_material: wp.array(dtype=wp.int32),
        particle_world: wp.array(dtype=wp.int32),
        particle_liquid: wp.array(dtype=scalar),
        particle_theta: wp.array(dtype=scalar),
        pair_table: wp.array(dtype=scalar),
        material_count: wp.int32,
        world_strength: wp.array(dtype=scalar),
        cap_factor: scalar,
        viscosity: scalar,
        dt: scalar,
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        w_in: wp.array(dtype=vec3),
        # Contacts (history updated in place):
        contact_offset: wp.array(dtype=wp.int32),
        contact_count: wp.array(dtype=wp.int32),
        contact_neighbor: wp.array(dtype=wp.int32),
        contact_spring: wp.array(dtype=vec3),
        contact_roll: wp.array(dtype=vec3),
        contact_bridge: wp.array(dtype=wp.int32),
        # The wall pass's sums are in force_out / torque_out where wall_mark is 1 (empty: no walls).
        wall_mark: wp.array(dtype=wp.int32),
        # Out:
        force_out: wp.array(dtype=vec3),
        torque_out: wp.array(dtype=vec3),
        touch_count_out: wp.array(dtype=wp.int32),
        bridge_count_out: wp.array(dtype=wp.int32),
        force_sum_out: wp.array(dtype=scalar),
        bridge_events: wp.array(dtype=wp.int32),
        particle_order: wp.array(dtype=wp.int32),
        world_frozen: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        if particle_order.shape[0] > 0:  # force_mode="balanced": thread -> particle (kernels/balance.py)
            i = particle_order[i]
        if wp.static(freezable):
            if world_frozen_at(i, particle_world, world_frozen):
                return
        strength = world_strength[particle_world[i]]
        force = zero3
        torque = zero3
        if wall_mark.shape[0] > 0:
            if wall_mark[i] != 0:
                force = force_out[i]
                torque = torque_out[i]
        touching = int(0)
        bridged = int(0)
        force_sum = zero

        # The list in two nested loops ("while-while"): the inner one passes over the apart, unbridged slots (a
        # gap test and at most a history clear each), the outer one evaluates the next slot with a force. A
        # warp's threads then run the full contact law together, as many times as the most such slots any of
        # them has, instead of at every listed slot where any thread of the warp has a force to evaluate (half
        # a flowing drawdown's slots are apart). The apart slots' terms (signed zeros) are not added: the sums
        # are those of the full list to the sign of an all-zero sum, which canonical_zero settles.
        c = contact_offset[i]
        end = c + contact_count[i]
        # The gap of the slot the inner loop stops at, carried out of it to the full law.
        a = int(0)
        b = int(0)
        r_a = zero
        r_b = zero
        d_vec = zero3
        d = zero
        delta = zero
        bridge_old = int(0)
        while c < end:
            while c < end:
                _j, a, b, r_a, r_b, d_vec, d, delta, bridge_old = slot_gap(i, c, particle_radius, x_in,
                                                                           contact_neighbor, contact_bridge)
                if not apart_unbridged(delta, bridge_old):
                    break
                clear_apart(c, -1, bridge_old, contact_spring, contact_roll, contact_bridge)
                c += 1
            if c < end:
                f_i, t_i, _t_j, touched, across = pair_term_at(
                    i, c, -1, a, b, r_a, r_b, d_vec, d, delta, bridge_old, strength, cap_factor, viscosity, dt,
                    particle_mass, particle_material, particle_liquid, particle_theta, pair_table, material_count,
                    v_in, w_in, contact_spring, contact_roll, contact_bridge, bridge_events)
                force += f_i
                torque += t_i
                bridged += across
                if touched != 0:
                    touching += 1
                    force_sum += wp.length(f_i)
                c += 1
        force = canonical_zero(force)
        torque = canonical_zero(torque)
        store_particle(i, force, torque, touching, bridged, force_sum, force_out, torque_out, touch_count_out,
                       bridge_count_out, force_sum_out)

    @wp.kernel(**step_kernel, cuda_max_registers=pair_pass_registers)
    def contact_forces(
        particle_radius: wp.array(dtype=scalar),
        particle_mass: wp.array(dtype=scalar),
        particle_material: wp.array(dtype=wp.int32),
        particle_world: wp.array(dtype=wp.int32),
        particle_liquid: wp.array(dtype=scalar),
        particle_theta: wp.array(dtype=scalar),
        pair_table: wp.array(dtype=scalar),
        material_count: wp.int32,
        world_strength: wp.array(dtype=scalar),
        cap_factor: scalar,
        viscosity: scalar,
        dt: scalar,
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        w_in: wp.array(dtype=vec3),
        contact_owner: wp.array(dtype=wp.int32),
        pair_slots: wp.array(dtype=wp.int32),
        contact_mirror: wp.array(dtype=wp.int32),
        contact_neighbor: wp.array(dtype=wp.int32),
        contact_spring: wp.array(dtype=vec3),
        contact_roll: wp.array(dtype=vec3),
        contact_bridge: wp.array(dtype=wp.int32),
        bridge_events: wp.array(dtype=wp.int32),
        slot_force: wp.array(dtype=vec3),
        slot_torque: wp.array(dtype=vec3),
        slot_flags: wp.array(dtype=wp.int32),
        # Walls (wall_particles empty: none), as for the wall pass:
        wall_table: wp.array(dtype=scalar),
        wall_count: wp.int32,
        wall_kind: wp.array(dtype=wp.int32),
        wall_mesh: wp.array(dtype=wp.uint64),
        wall_point: wp.array(dtype=vec3),
        wall_normal: wp.array(dtype=vec3),
        wall_edges: wp.array(dtype=vec3),
        wall_cohesive: wp.array(dtype=wp.int32),
        wall_theta: wp.array(dtype=scalar),
        wall_offset: wp.array(dtype=vec3),
        wall_velocity: wp.array(dtype=vec3),
        wall_slots: wp.int32,
        wall_slot_wall: wp.array(dtype=wp.int32),
        wall_spring: wp.array(dtype=vec3),
        wall_roll: wp.array(dtype=vec3),
        wall_bridge: wp.array(dtype=wp.int32),
        wall_particle_count: wp.array(dtype=wp.int32),
        wall_particles: wp.array(dtype=wp.int32),
        force_out: wp.array(dtype=vec3),
        torque_out: wp.array(dtype=vec3),
        world_frozen: wp.array(dtype=wp.int32),
    ):
        """Contact and pair modes, pass 1. Launch N + slots threads (N: the length of ``wall_particles``, 0
        without walls). Thread t < N sums the wall contacts of the wall list's entry t into ``force_out`` /
        ``torque_out``, which the sum pass then adds to (as the wall pass of the particle mode); the wall
        threads come first, so that their longer chains (mesh queries) start first and overlap the pairs.

        The other threads, k = t - N: contact mode (``pair_slots`` empty): one thread per directed contact
        slot evaluates it for its owner. Pair mode: thread k evaluates slot ``pair_slots[k]`` (-1: none), the
        slot of a pair in its lower-index particle's list, and also fills the pair's slot in the other list
        (its ``mirror``): half the contact arithmetic and gathers, the same values. A slot without a mirror
        (-1) is listed too and evaluates its own direction only.
        """
        t = wp.tid()
        walls_listed = wall_particles.shape[0]
        if t < walls_listed:
            listed_wall_contacts(
                t, particle_radius, particle_mass, particle_material, particle_world, particle_liquid,
                particle_theta, wall_table, wall_count, wall_kind, wall_mesh, wall_point, wall_normal, wall_edges,
                wall_cohesive, wall_theta, world_strength, cap_factor, viscosity, dt, x_in, v_in, w_in, wall_offset,
                wall_velocity, wall_slots, wall_slot_wall, wall_spring, wall_roll, wall_bridge, wall_particle_count,
                wall_particles, bridge_events, force_out, torque_out, world_frozen)
            return
        c = t - walls_listed
        if c >= contact_owner.shape[0]:
            return
        mirror = int(-1)
        if pair_slots.shape[0] > 0:
            c = pair_slots[c]
            if c < 0:
                return
            mirror = matched_mirror(c, contact_mirror)
        i = contact_owner[c]
        if i < 0:
            return
        if wp.static(freezable):
            if world_frozen_at(i, particle_world, world_frozen):  # and its mirror's particle: the same world
                return
        strength = world_strength[particle_world[i]]
        # Apart slots store their signed zeros too: leaving them out (a flag the sum pass tested first) made
        # the sum pass slower, its loads waiting on the flag (H200, session 8: 16.0 against 14.3 us).
        f_i, t_i, t_j, touched, across = pair_term(
            i, c, mirror, strength, cap_factor, viscosity, dt, particle_radius, particle_mass, particle_material,
            particle_liquid, particle_theta, pair_table, material_count, x_in, v_in, w_in, contact_neighbor,
            contact_spring, contact_roll, contact_bridge, bridge_events)
        flags = touched | (across << 1)
        slot_force[c] = f_i
        slot_torque[c] = t_i
        slot_flags[c] = flags
        if mirror >= 0:
            slot_force[mirror] = -f_i
            slot_torque[mirror] = t_j
            slot_flags[mirror] = flags

    @wp.kernel(**step_kernel, cuda_max_registers=max_registers)
    def sum_forces(
        contact_offset: wp.array(dtype=wp.int32),
        contact_count: wp.array(dtype=wp.int32),
        slot_force: wp.array(dtype=vec3),
        slot_torque: wp.array(dtype=vec3),
        slot_flags: wp.array(dtype=wp.int32),
        # The pair pass's wall sums are in force_out / torque_out where wall_mark is 1 (empty: no walls).
        wall_mark: wp.array(dtype=wp.int32),
        force_out: wp.array(dtype=vec3),
        torque_out: wp.array(dtype=vec3),
        touch_count_out: wp.array(dtype=wp.int32),
        bridge_count_out: wp.array(dtype=wp.int32),
        force_sum_out: wp.array(dtype=scalar),
        # The step's second half kick, fused (kick != 0): the particle's own velocity is read only by
        # its own thread here, so it can be updated in place (the pair pass has read every velocity).
        kick: wp.int32,
        dt: scalar,
        particle_inv_mass: wp.array(dtype=scalar),
        particle_inv_inertia: wp.array(dtype=scalar),
        gravity: vec3,
        x: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        w: wp.array(dtype=vec3),
        step_counter: wp.array(dtype=wp.int32),
        # The next step's first half kick and drift, fused (drift != 0, after the kick; as the
        # ``kick_drift`` kernel), with the walls' motion in ``wall_offset`` (the pair pass has evaluated
        # this step's wall contacts).
        drift: wp.int32,
        half_skin: scalar,
        x_ref: wp.array(dtype=vec3),
        x_carry: wp.array(dtype=vec3),
        wall_count: wp.int32,
        wall_velocity: wp.array(dtype=vec3),
        wall_offset: wp.array(dtype=vec3),
        wall_offset_ref: wp.array(dtype=vec3),
        rebuild_flag: wp.array(dtype=wp.int32),
        particle_world: wp.array(dtype=wp.int32),
        world_frozen: wp.array(dtype=wp.int32),
    ):
        """Contact and pair modes, pass 2: one thread per particle starts from its wall sums (if ``wall_mark``
        flags it) and adds its slots in list order (as :func:`compute_forces`: the results are bitwise
        equal); with ``kick`` it then applies the step's second half kick (as the ``kick`` kernel, at
        ``dt``), with ``drift`` also the next step's first half kick and drift, and moves the walls. Launch
        max(particles, walls) threads.

        The walls' contacts are in the pair pass, not here: the few long mesh-query threads held this pass
        (53.1 us for the flowing drawdown's step on an H200, 61.8 us with them in a launch of their own:
        benchmarks/RESULTS.md, session 6), and the pair pass runs them beside its many short threads.
        """
        i = wp.tid()
        if drift != 0 and i < wall_count:
            advance_wall(i, dt, half_skin, wall_velocity, wall_offset, wall_offset_ref, rebuild_flag)
        if i >= contact_offset.shape[0]:
            return
        if wp.static(freezable):
            if world_frozen_at(i, particle_world, world_frozen):
                skip_frozen_kick(i, kick, step_counter)
                return
        force = zero3
        torque = zero3
        if wall_mark.shape[0] > 0:
            if wall_mark[i] != 0:
                force = force_out[i]
                torque = torque_out[i]
        touching = int(0)
        bridged = int(0)
        force_sum = zero
        start = contact_offset[i]
        for c in range(start, start + contact_count[i]):
            f_i = slot_force[c]
            force += f_i
            torque += slot_torque[c]
            flags = slot_flags[c]
            bridged += flags >> 1
            if (flags & 1) != 0:
                touching += 1
                force_sum += wp.length(f_i)
        force = canonical_zero(force)
        torque = canonical_zero(torque)
        store_particle(i, force, torque, touching, bridged, force_sum, force_out, torque_out, touch_count_out,
                       bridge_count_out, force_sum_out)
        if kick != 0:
            inv_mass = particle_inv_mass[i]
            inv_inertia = particle_inv_inertia[i]
            kick_particle(i, inv_mass, inv_inertia, gravity, dt, force, torque, v, w, step_counter)
            if drift != 0:
                kick_drift_particle(i, inv_mass, inv_inertia, gravity, dt, half_skin, force, torque, x, v, w, x_ref,
                                    x_carry, rebuild_flag)

    @wp.kernel(**step_kernel)
    def write_owners(contact_offset: wp.array(dtype=wp.int32), contact_count: wp.array(dtype=wp.int32),
                     contact_neighbor: wp.array(dtype=wp.int32), contact_owner: wp.array(dtype=wp.int32),
                     contact_mirror: wp.array(dtype=wp.int32)):
        """Contact mode: the owner (listing particle) of every used slot; unused slots keep -1. Pair mode
        (``contact_mirror`` not empty) also: each slot's mirror, the slot of the same pair in the
        neighbour's list (binary search: lists are sorted by neighbour index), -1 if absent."""
        i = wp.tid()
        start = contact_offset[i]
        for c in range(start, start + contact_count[i]):
            contact_owner[c] = i
            if contact_mirror.shape[0] == 0:
                continue
            j = contact_neighbor[c]
            contact_mirror[c] = list_slot(contact_neighbor, contact_offset[j], contact_offset[j] + contact_count[j], i)

    @wp.kernel(**step_kernel)
    def write_pair_slots(contact_offset: wp.array(dtype=wp.int32), contact_count: wp.array(dtype=wp.int32),
                         contact_neighbor: wp.array(dtype=wp.int32), contact_mirror: wp.array(dtype=wp.int32),
                         fill: wp.int32, pair_count: wp.array(dtype=wp.int32), pair_offset: wp.array(dtype=wp.int32),
                         pair_slots: wp.array(dtype=wp.int32)):
        """Pair mode: the slots particle ``i`` evaluates (neighbours of higher index, and slots without a
        matched mirror), counted (``fill`` = 0) or written packed from ``pair_offset[i]`` (fill = 1), in list
        order."""
        i = wp.tid()
        k = int(0)
        if fill != 0:
            k = pair_offset[i]
        evaluated = int(0)
        start = contact_offset[i]
        for c in range(start, start + contact_count[i]):
            if matched_mirror(c, contact_mirror) < 0 or i < contact_neighbor[c]:
                if fill != 0:
                    pair_slots[k + evaluated] = c
                evaluated += 1
        if fill == 0:
            pair_count[i] = evaluated

    return {"walls": wall_forces, "wall_list": list_wall_particles, "particle": compute_forces,
            "contact": contact_forces, "sum": sum_forces, "owners": write_owners,
            "pair_slots": write_pair_slots}
