"""Velocity-Verlet integration of translation and rotation (spheres: I = 2/5 m R^2)."""

import functools

import warp as wp

from ..model import vec3_type

# The step's kernels (forces, sums, integration) are compiled without floating-point contraction. The same
# arithmetic runs in several kernels (a kick in its own launch or in the slot modes' sum pass; a wall contact
# in the gather or in the sum), and where the compiler fuses a multiply and an add into an FMA depends on
# the code around it: on an H200 the same kick gave other bits in two kernels. Without contraction every
# operation rounds once, wherever it runs, so the force modes and the fused step boundaries keep the bits
# of separate launches. Fast math stays off (Warp's default, pinned here): its approximate division and
# square root and its flush of subnormals to zero would give other bits than the CPU's and the references'.
STEP_KERNEL = dict(module="unique", enable_backward=False, module_options={"fuse_fp": False, "fast_math": False})


def step_kernel_options(fast_math=False) -> dict:
    """:data:`STEP_KERNEL`, or with ``fast_math`` its CUDA variant with approximate division, square root,
    exp, log and pow and subnormals flushed to zero (NVRTC's ``--use_fast_math``; Warp still passes
    ``--fmad=false`` after it, so there is no contraction: every operation still rounds the same wherever
    it runs, and the force modes and step boundaries keep their bitwise agreement on the device). The CPU
    build ignores the option."""
    if not fast_math:
        return STEP_KERNEL
    return dict(STEP_KERNEL, module_options={**STEP_KERNEL["module_options"], "fast_math": True})


@functools.cache
def make_kick(scalar):
    """The second half kick of one particle as a ``wp.func`` (shared by :func:`make_integrators`' ``kick``
    and ``kick_drift``, which completes a previous step's kick, and the slot modes' force sum, which
    applies it to the force it has just summed)."""
    vec3 = vec3_type(scalar)
    half = scalar(0.5)

    @wp.func
    def kick_particle(i: int, inv_mass: scalar, inv_inertia: scalar, gravity: vec3, dt: scalar, force: vec3,
                      torque: vec3, v: wp.array(dtype=vec3), w: wp.array(dtype=vec3),
                      step_counter: wp.array(dtype=wp.int32)):
        """v(t+dt) = v(t+dt/2) + dt/2 a(t+dt), w likewise, for particle ``i``: the step's end, which thread 0
        also counts on the device."""
        if i == 0:
            step_counter[0] = step_counter[0] + 1
        v[i] = v[i] + (half * dt) * (force * inv_mass + gravity)
        w[i] = w[i] + (half * dt * inv_inertia) * torque

    return kick_particle


@functools.cache
def make_drift(scalar):
    """The first half kick and drift of one particle, and the prescribed motion of one wall, as ``wp.func``s
    (shared by :func:`make_integrators`' ``kick_drift`` and the slot modes' force sum, which fuses the next
    step's drift into the pass that has just kicked)."""
    vec3 = vec3_type(scalar)
    half = scalar(0.5)
    compensated = scalar == wp.float32

    @wp.func
    def kick_drift_particle(i: int, inv_mass: scalar, inv_inertia: scalar, gravity: vec3, dt: scalar,
                            half_skin: scalar, force: vec3, torque: vec3, x: wp.array(dtype=vec3),
                            v: wp.array(dtype=vec3), w: wp.array(dtype=vec3), x_ref: wp.array(dtype=vec3),
                            x_carry: wp.array(dtype=vec3), rebuild_flag: wp.array(dtype=wp.int32)):
        """v(t+dt/2) = v + dt/2 a(t); x(t+dt) = x + dt v(t+dt/2); flag a rebuild past half the skin.

        In float32 the position update is compensated (Kahan): ``x_carry`` keeps the part of
        dt v that did not fit into x, so a slow particle (|v| dt below half the spacing of float32
        numbers at |x|) still moves instead of freezing while its velocity stays non-zero.
        """
        v_half = v[i] + (half * dt) * (force * inv_mass + gravity)
        x_old = x[i]
        if wp.static(compensated):
            increment = dt * v_half + x_carry[i]
            x_new = x_old + increment
            x_carry[i] = increment - (x_new - x_old)
        else:
            x_new = x_old + dt * v_half
        v[i] = v_half
        w[i] = w[i] + (half * dt * inv_inertia) * torque
        x[i] = x_new
        if wp.length(x_new - x_ref[i]) > half_skin:
            rebuild_flag[0] = 1

    @wp.func
    def advance_wall(k: int, dt: scalar, half_skin: scalar, wall_velocity: wp.array(dtype=vec3),
                     wall_offset: wp.array(dtype=vec3), wall_offset_ref: wp.array(dtype=vec3),
                     rebuild_flag: wp.array(dtype=wp.int32)):
        """Wall ``k`` moves by its prescribed velocity over ``dt``; flag a rebuild past half the skin."""
        offset = wall_offset[k] + dt * wall_velocity[k]
        wall_offset[k] = offset
        if wp.length(offset - wall_offset_ref[k]) > half_skin:
            rebuild_flag[0] = 1

    return kick_drift_particle, advance_wall


@wp.func
def world_frozen_at(i: int, particle_world: wp.array(dtype=wp.int32), world_frozen: wp.array(dtype=wp.int32)):
    """Whether particle ``i``'s world is frozen (``world_frozen[world] != 0``: :meth:`Simulator.freeze_world`):
    the step's kernels then leave the particle as it is. They test it only where built ``freezable`` (a model of
    several worlds), so that a model of one world runs the code it ran before, without the loads."""
    return world_frozen[particle_world[i]] != 0


@wp.func
def skip_frozen_kick(i: int, counts: int, step_counter: wp.array(dtype=wp.int32)):
    """A kick passed over for a frozen particle ``i``: where the kick counts the step (``counts`` != 0) and
    ``i`` is 0, the count still goes on."""
    if counts != 0 and i == 0:
        step_counter[0] = step_counter[0] + 1


@functools.cache
def make_integrators(scalar, fast_math=False, freezable=False):
    """Build (kick_drift, kick) kernels for ``scalar`` (``fast_math``: :func:`step_kernel_options`;
    ``freezable``: a frozen world's particles are left as they are, :func:`world_frozen_at`)."""
    vec3 = vec3_type(scalar)
    kick_particle = make_kick(scalar)
    kick_drift_particle, advance_wall = make_drift(scalar)

    @wp.kernel(**step_kernel_options(fast_math))
    def kick_drift(
        # Model:
        particle_inv_mass: wp.array(dtype=scalar),
        particle_inv_inertia: wp.array(dtype=scalar),
        gravity: vec3,
        dt: scalar,
        half_skin: scalar,
        # State in/out:
        x: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        w: wp.array(dtype=vec3),
        force_in: wp.array(dtype=vec3),
        torque_in: wp.array(dtype=vec3),
        x_ref: wp.array(dtype=vec3),
        x_carry: wp.array(dtype=vec3),
        # Walls in/out:
        wall_count: wp.int32,
        wall_velocity: wp.array(dtype=vec3),
        wall_offset: wp.array(dtype=vec3),
        wall_offset_ref: wp.array(dtype=vec3),
        # Out:
        rebuild_flag: wp.array(dtype=wp.int32),
        # The previous step's second half kick, fused (prior_kick != 0; as the ``kick`` kernel, counting
        # the step): both kicks use the same force, so one pass does them in turn, bit for bit.
        prior_kick: wp.int32,
        step_counter: wp.array(dtype=wp.int32),
        # Frozen worlds (empty unless freezable):
        particle_world: wp.array(dtype=wp.int32),
        world_frozen: wp.array(dtype=wp.int32),
    ):
        """v(t+dt/2) = v + dt/2 a(t); x(t+dt) = x + dt v(t+dt/2); flag a rebuild past half the skin.
        Thread k < ``wall_count`` also moves wall k by its prescribed velocity (one launch instead of two:
        at small particle counts a step is bound by its launches). Launch max(particles, walls) threads.
        """
        i = wp.tid()
        if i < wall_count:
            advance_wall(i, dt, half_skin, wall_velocity, wall_offset, wall_offset_ref, rebuild_flag)
        if i >= x.shape[0]:
            return
        if wp.static(freezable):
            if world_frozen_at(i, particle_world, world_frozen):
                skip_frozen_kick(i, prior_kick, step_counter)
                return
        inv_mass = particle_inv_mass[i]
        inv_inertia = particle_inv_inertia[i]
        force = force_in[i]
        torque = torque_in[i]
        if prior_kick != 0:
            kick_particle(i, inv_mass, inv_inertia, gravity, dt, force, torque, v, w, step_counter)
        kick_drift_particle(i, inv_mass, inv_inertia, gravity, dt, half_skin, force, torque, x, v, w, x_ref,
                            x_carry, rebuild_flag)

    @wp.kernel(**step_kernel_options(fast_math))
    def kick(
        particle_inv_mass: wp.array(dtype=scalar),
        particle_inv_inertia: wp.array(dtype=scalar),
        gravity: vec3,
        dt: scalar,
        v: wp.array(dtype=vec3),
        w: wp.array(dtype=vec3),
        force_in: wp.array(dtype=vec3),
        torque_in: wp.array(dtype=vec3),
        step_counter: wp.array(dtype=wp.int32),
        particle_world: wp.array(dtype=wp.int32),
        world_frozen: wp.array(dtype=wp.int32),
    ):
        """v(t+dt) = v(t+dt/2) + dt/2 a(t+dt); thread 0 also counts the step on the device."""
        i = wp.tid()
        if wp.static(freezable):
            if world_frozen_at(i, particle_world, world_frozen):
                skip_frozen_kick(i, 1, step_counter)
                return
        kick_particle(i, particle_inv_mass[i], particle_inv_inertia[i], gravity, dt, force_in[i], torque_in[i], v, w,
                      step_counter)

    return kick_drift, kick
