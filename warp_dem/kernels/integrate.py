"""Velocity-Verlet integration of translation and rotation (spheres: I = 2/5 m R^2)."""

import functools

import warp as wp

from ..model import vec3_type


@functools.cache
def make_integrators(scalar):
    """Build (kick_drift, kick, advance_walls) kernels for ``scalar``."""
    vec3 = vec3_type(scalar)
    half = scalar(0.5)
    compensated = scalar == wp.float32

    @wp.kernel(module="unique", enable_backward=False)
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
        # Out:
        rebuild_flag: wp.array(dtype=wp.int32),
    ):
        """v(t+dt/2) = v + dt/2 a(t); x(t+dt) = x + dt v(t+dt/2); flag a rebuild past half the skin.

        In float32 the position update is compensated (Kahan): ``x_carry`` keeps the part of
        dt v that did not fit into x, so a slow particle (|v| dt below half the spacing of float32
        numbers at |x|) still moves instead of freezing while its velocity stays non-zero.
        """
        i = wp.tid()
        v_half = v[i] + (half * dt) * (force_in[i] * particle_inv_mass[i] + gravity)
        x_old = x[i]
        x_new = x_old + dt * v_half
        if wp.static(compensated):
            increment = dt * v_half + x_carry[i]
            x_new = x_old + increment
            x_carry[i] = increment - (x_new - x_old)
        v[i] = v_half
        w[i] = w[i] + (half * dt * particle_inv_inertia[i]) * torque_in[i]
        x[i] = x_new
        if wp.length(x_new - x_ref[i]) > half_skin:
            rebuild_flag[0] = 1

    @wp.kernel(module="unique", enable_backward=False)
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
    ):
        """v(t+dt) = v(t+dt/2) + dt/2 a(t+dt); thread 0 also counts the step on the device."""
        i = wp.tid()
        if i == 0:
            step_counter[0] = step_counter[0] + 1
        v[i] = v[i] + (half * dt) * (force_in[i] * particle_inv_mass[i] + gravity)
        w[i] = w[i] + (half * dt * particle_inv_inertia[i]) * torque_in[i]

    @wp.kernel(module="unique", enable_backward=False)
    def advance_walls(
        dt: scalar,
        half_skin: scalar,
        wall_velocity: wp.array(dtype=vec3),
        wall_offset: wp.array(dtype=vec3),
        wall_offset_ref: wp.array(dtype=vec3),
        rebuild_flag: wp.array(dtype=wp.int32),
    ):
        """Move every wall by its prescribed translation velocity."""
        k = wp.tid()
        offset = wall_offset[k] + dt * wall_velocity[k]
        wall_offset[k] = offset
        if wp.length(offset - wall_offset_ref[k]) > half_skin:
            rebuild_flag[0] = 1

    return kick_drift, kick, advance_walls
