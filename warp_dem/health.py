"""On-device health checks: non-finite state, deep overlaps, escaping particles, runaway energy.

Every ``health_interval`` steps a device sampler (no host synchronisation) runs three kernels:

1. ``particle_health`` (one thread per particle) flags non-finite positions, velocities,
   angular velocities, forces or torques; the deepest overlap over the particle's listed
   contacts and wall slots, as a ratio of the *smaller* radius (walls: of the particle radius);
   particles outside the optional scene bounds; and accumulates (float64) the kinetic energy,
   the gravitational potential energy, the Hertz elastic energy of touching contacts and, for
   SJKR, the cohesion energy a contact can release at its current overlap.
2. ``finish_health`` (one thread per world) turns that world's sums into its energy check.
3. ``latch_health`` (one thread) latches the first failed check whole (bitmask of the particle
   checks and every world's energy verdict, and its step) into two spare slots of the simulator's
   ``status`` array, which the host reads after every interval anyway. Once latched, later checks
   leave the per-particle record of the failure untouched.

Thresholds (all configurable on the Simulator) and why:

* ``overlap_limit = 0.5`` of the smaller radius. Hertz theory holds for overlaps of a few per
  cent of the radius; a healthy dense flow stays below 1-2 %. At half the smaller radius the
  contact law has lost its meaning, and from 1.0 on the small particle's centre is inside the
  other, where a particle can tunnel through and the normal flips. Impacts that are merely fast
  reach 10-40 %, so 0.5 flags only the broken runs and the physically meaningless ones: two soft
  (3e8 Pa) 10 mm spheres meeting head-on at 2 x 50 m/s peak at 0.46 R with the study's e = 0.2
  (accepted) but above 0.5 R with e = 0.9 (raised; undamped Hertz would reach 0.73 R).
* Energy: with E = KE + PE_gravity + E_elastic (Hertz, normal), a run with no energy source can
  only lose energy. The check fails when the gain E(t) - E(0) exceeds
  ``energy_factor`` (default 2) times the budget
  ``KE(0) + E_el(0) + max(PE(0) - PE(t')) + 2 M v_wall_max^2 + U_cohesion + 0.5 M (1 mm/s)^2``:
  everything the run ever had available (initial energy, the largest potential-energy drop so
  far, a bound on what moving walls can give the particles (bouncing off a wall at v_w gives at
  most 2 v_w), the cohesion energy (SJKR: pi R* CED delta^2 summed over touching contacts, the
  work the attraction does while pulling a contact in to its overlap; ELB: the number of bridges
  formed so far times twice the largest bridge force times its range), plus a floor so that a
  scene at rest never trips on round-off). Numerical blow-ups grow exponentially, so the
  generous factor delays detection by only a few checks. Not covered: sustained wall work that
  goes into potential or elastic energy (a piston); pass ``energy_factor=None`` there.
* Bounds: a particle centre outside ``bounds=(lo, hi)`` (scenes pass their box).

Failures raise ``warp_dem.SimulationUnstable`` after the simulator has written its failure
checkpoint and called its ``on_failure`` callbacks (see :class:`warp_dem.Simulator`).
"""


import functools
import math

import numpy as np
import warp as wp

from .errors import require
from .kernels.detection import STATUS_HEALTH, STATUS_HEALTH_STEP  # the status array's slots: one table there
from .kernels.walls import make_wall_geometry
from .laws import SJKR, EasoBridge, bridge_volume, easo_force, sjkr_area
from .model import PAIR_COLUMNS, PAIR_E, WALL_KINDS, vec3_type
from .timestep import particle_candidates, time_step_hint

FAIL_NON_FINITE = 1
FAIL_OVERLAP = 2
FAIL_BOUNDS = 4
FAIL_ENERGY = 8
# Per-particle detail bits of a non-finite state (Simulator.health.code), in the order reported.
BAD_FIELDS = (("position", 16), ("velocity", 32), ("angular velocity", 64), ("force", 128), ("torque", 256))
BAD_POSITION, BAD_VELOCITY, BAD_ANGULAR_VELOCITY, BAD_FORCE, BAD_TORQUE = (bit for _, bit in BAD_FIELDS)
FAILURE_NAMES = {FAIL_NON_FINITE: "non_finite", FAIL_OVERLAP: "overlap", FAIL_BOUNDS: "bounds",
                 FAIL_ENERGY: "energy"}
FAILURE_ORDER = (FAIL_NON_FINITE, FAIL_OVERLAP, FAIL_BOUNDS, FAIL_ENERGY)  # the most specific set bit is reported

# Sums (float64): kinetic, potential, elastic, cohesion energy [J].
SUM_KE, SUM_PE, SUM_EL, SUM_COH = range(4)
SUM_SIZE = 4  # per world
#: Each world's sums are spread over this many stripes (particle i adds to stripe i % SUM_STRIPES):
#: a million threads adding to the same four float64 addresses serialise on them (7 ms per check
#: at 1M particles on an H100); striped, the contention drops by this factor.
SUM_STRIPES = 32
# Parameters and last values (float64).
(P_KE0, P_PE0, P_EL0, P_FLOOR, P_BRIDGE_ENERGY, P_FACTOR, P_PE_MIN, P_WALL_V2, P_MASS,
 P_LAST_KE, P_LAST_PE, P_LAST_EL, P_LAST_GAIN, P_LAST_BUDGET) = range(14)
PARAM_SIZE = 14

DEFAULT_OVERLAP_LIMIT = 0.5
DEFAULT_INITIAL_OVERLAP_LIMIT = 0.05
DEFAULT_ENERGY_FACTOR = 2.0
ENERGY_FLOOR_SPEED = 1e-3  # [m/s]


@functools.cache
def make_health_kernels(scalar, wall_kinds=WALL_KINDS):
    """Build (particle_health, finish_health, latch_health) for ``scalar`` and the wall kinds to compile."""
    vec3 = vec3_type(scalar)
    wall_distance = make_wall_geometry(scalar, wall_kinds)
    zero = scalar(0.0)
    # Folded in Python (float64): literal arithmetic inside a kernel is evaluated in float32 first.
    hertz_energy = wp.float64(8.0 / 15.0)
    half_hertz_energy = wp.float64(4.0 / 15.0)
    pi64 = wp.float64(math.pi)
    half_pi64 = wp.float64(0.5 * math.pi)

    @wp.kernel(module="unique", enable_backward=False)
    def particle_health(
        # Model:
        particle_radius: wp.array(dtype=scalar),
        particle_mass: wp.array(dtype=scalar),
        particle_material: wp.array(dtype=wp.int32),
        particle_world: wp.array(dtype=wp.int32),
        pair_table: wp.array(dtype=scalar),
        material_count: wp.int32,
        wall_table: wp.array(dtype=scalar),
        wall_count: wp.int32,
        wall_kind: wp.array(dtype=wp.int32),
        wall_mesh: wp.array(dtype=wp.uint64),
        wall_point: wp.array(dtype=vec3),
        wall_normal: wp.array(dtype=vec3),
        wall_edges: wp.array(dtype=vec3),
        wall_cohesive: wp.array(dtype=wp.int32),
        world_strength: wp.array(dtype=scalar),
        sjkr_area_factor: wp.float64,
        gravity: wp.vec3d,
        bounds_lo: vec3,
        bounds_hi: vec3,
        use_bounds: wp.int32,
        overlap_limit: scalar,
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),
        w_in: wp.array(dtype=vec3),
        force_in: wp.array(dtype=vec3),
        torque_in: wp.array(dtype=vec3),
        wall_offset: wp.array(dtype=vec3),
        contact_offset: wp.array(dtype=wp.int32),
        contact_count: wp.array(dtype=wp.int32),
        contact_neighbor: wp.array(dtype=wp.int32),
        wall_slots: wp.int32,
        wall_slot_wall: wp.array(dtype=wp.int32),
        world_frozen: wp.array(dtype=wp.int32),
        status: wp.array(dtype=wp.int32),
        # Out:
        ratio_out: wp.array(dtype=scalar),
        partner_out: wp.array(dtype=wp.int32),
        code_out: wp.array(dtype=wp.int32),
        kinds_out: wp.array(dtype=wp.int32),
        sums_out: wp.array(dtype=wp.float64),
    ):
        i = wp.tid()
        if status[STATUS_HEALTH] != 0:
            return  # keep the record of the first failure
        x_i = x_in[i]
        r_i = particle_radius[i]
        m_i = wp.float64(particle_mass[i])
        code = int(0)
        if not wp.isfinite(x_i):
            code = code | BAD_POSITION
        if not wp.isfinite(v_in[i]):
            code = code | BAD_VELOCITY
        if not wp.isfinite(w_in[i]):
            code = code | BAD_ANGULAR_VELOCITY
        if not wp.isfinite(force_in[i]):
            code = code | BAD_FORCE
        if not wp.isfinite(torque_in[i]):
            code = code | BAD_TORQUE
        finite = code == 0
        if not finite:
            code = code | FAIL_NON_FINITE
        if use_bounds != 0:
            for k in range(3):
                if x_i[k] < bounds_lo[k] or x_i[k] > bounds_hi[k]:
                    code = code | FAIL_BOUNDS
        worst = scalar(0.0)
        partner = int(-1)
        elastic = wp.float64(0.0)
        cohesion = wp.float64(0.0)
        strength = wp.float64(world_strength[particle_world[i]])
        mat_i = particle_material[i]
        start = contact_offset[i]
        for c in range(start, start + contact_count[i]):
            j = contact_neighbor[c]
            r_j = particle_radius[j]
            delta = r_i + r_j - wp.length(x_in[j] - x_i)
            ratio = delta / wp.min(r_i, r_j)
            if ratio > worst or partner == -1:
                worst = ratio
                partner = j
            if delta > zero:
                r_eff = wp.float64(r_i * r_j / (r_i + r_j))
                e_eff = wp.float64(pair_table[(mat_i * material_count + particle_material[j]) * PAIR_COLUMNS
                                              + PAIR_E])
                d64 = wp.float64(delta)
                # Half of each pair's energy: the pair is listed by both particles.
                elastic += half_hertz_energy * e_eff * wp.sqrt(r_eff) * wp.pow(d64, wp.float64(2.5))
                cohesion += half_pi64 * sjkr_area_factor * strength * r_eff * d64 * d64
        # A frozen world's particle feels no wall (Simulator.freeze_world): a wall moving into it is no overlap
        # or energy of its state.
        frozen = False
        if world_frozen.shape[0] > 0:
            frozen = world_frozen[particle_world[i]] != 0
        if finite and not frozen:
            for k in range(wall_slots):
                w = wall_slot_wall[i * wall_slots + k]
                if w >= 0:
                    dist, n, found = wall_distance(wall_kind[w], wall_mesh[w], wall_point[w], wall_normal[w],
                                                   wall_edges[2 * w], wall_edges[2 * w + 1], wall_offset[w], x_i,
                                                   scalar(4.0) * r_i)
                    if found:
                        delta = r_i - dist
                        ratio = delta / r_i
                        if ratio > worst or partner == -1:
                            worst = ratio
                            partner = -2 - w
                        if delta > zero:
                            e_eff = wp.float64(wall_table[(mat_i * wall_count + w) * PAIR_COLUMNS + PAIR_E])
                            d64 = wp.float64(delta)
                            elastic += hertz_energy * e_eff * wp.sqrt(wp.float64(r_i)) * wp.pow(
                                d64, wp.float64(2.5))
                            if wall_cohesive[w] != 0:
                                cohesion += pi64 * sjkr_area_factor * strength * wp.float64(r_i) * d64 * d64
        if worst > overlap_limit:
            code = code | FAIL_OVERLAP
        ratio_out[i] = worst
        partner_out[i] = partner
        code_out[i] = code
        if code & FAIL_NON_FINITE:
            kinds_out[0] = 1
        if code & FAIL_OVERLAP:
            kinds_out[1] = 1
        if code & FAIL_BOUNDS:
            kinds_out[2] = 1
        if finite:
            v = wp.vec3d(wp.float64(v_in[i][0]), wp.float64(v_in[i][1]), wp.float64(v_in[i][2]))
            om = wp.vec3d(wp.float64(w_in[i][0]), wp.float64(w_in[i][1]), wp.float64(w_in[i][2]))
            xd = wp.vec3d(wp.float64(x_i[0]), wp.float64(x_i[1]), wp.float64(x_i[2]))
            inertia = wp.float64(0.4) * m_i * wp.float64(r_i) * wp.float64(r_i)
            base = (particle_world[i] * SUM_STRIPES + i % SUM_STRIPES) * SUM_SIZE
            wp.atomic_add(sums_out, base + SUM_KE, wp.float64(0.5) * (m_i * wp.dot(v, v) + inertia * wp.dot(om, om)))
            wp.atomic_add(sums_out, base + SUM_PE, -m_i * wp.dot(gravity, xd))
            wp.atomic_add(sums_out, base + SUM_EL, elastic)
            wp.atomic_add(sums_out, base + SUM_COH, cohesion)

    @wp.kernel(module="unique", enable_backward=False)
    def finish_health(
        wall_count: wp.int32,
        wall_velocity: wp.array(dtype=vec3),
        bridge_events: wp.array(dtype=wp.int32),
        sums: wp.array(dtype=wp.float64),
        params: wp.array(dtype=wp.float64),
        status: wp.array(dtype=wp.int32),
        world_code: wp.array(dtype=wp.int32),
    ):
        # One thread per world: each world has its own energy budget, so one exploding world of a
        # batch is not diluted by the others. The worlds' verdicts are latched by latch_health.
        world = wp.tid()
        s = world * SUM_STRIPES * SUM_SIZE
        q = world * PARAM_SIZE
        ke = wp.float64(0.0)
        pe = wp.float64(0.0)
        el = wp.float64(0.0)
        coh = wp.float64(0.0)
        for k in range(SUM_STRIPES):
            ke += sums[s + k * SUM_SIZE + SUM_KE]
            pe += sums[s + k * SUM_SIZE + SUM_PE]
            el += sums[s + k * SUM_SIZE + SUM_EL]
            coh += sums[s + k * SUM_SIZE + SUM_COH]
        code = int(0)
        if status[STATUS_HEALTH] == 0:
            v2 = params[q + P_WALL_V2]
            for k in range(wall_count):
                v2 = wp.max(v2, wp.float64(wp.length_sq(wall_velocity[k])))
            params[q + P_WALL_V2] = v2
            pe_min = wp.min(params[q + P_PE_MIN], pe)
            params[q + P_PE_MIN] = pe_min
            gain = ke + pe + el - (params[q + P_KE0] + params[q + P_PE0] + params[q + P_EL0])
            budget = (params[q + P_KE0] + params[q + P_EL0] + wp.max(params[q + P_PE0] - pe_min, wp.float64(0.0))
                      + wp.float64(2.0) * params[q + P_MASS] * v2 + coh
                      + params[q + P_BRIDGE_ENERGY] * wp.float64(bridge_events[0]) + params[q + P_FLOOR])
            params[q + P_LAST_KE] = ke
            params[q + P_LAST_PE] = pe
            params[q + P_LAST_EL] = el
            params[q + P_LAST_GAIN] = gain
            params[q + P_LAST_BUDGET] = budget
            if params[q + P_FACTOR] > wp.float64(0.0) and gain > params[q + P_FACTOR] * budget:
                code = FAIL_ENERGY
        world_code[world] = code
        for k in range(SUM_STRIPES * SUM_SIZE):
            sums[s + k] = wp.float64(0.0)

    @wp.kernel(module="unique", enable_backward=False)
    def latch_health(
        world_count: wp.int32,
        step_counter: wp.array(dtype=wp.int32),
        kinds: wp.array(dtype=wp.int32),
        world_code: wp.array(dtype=wp.int32),
        particle_count: wp.int32,
        x_in: wp.array(dtype=vec3),
        bounds_lo: vec3,
        bounds_hi: vec3,
        code_in: wp.array(dtype=wp.int32),
        ratio_out: wp.array(dtype=scalar),
        status: wp.array(dtype=wp.int32),
    ):
        # One thread, after every world's verdict is written: the first failed check is latched
        # whole (its per-particle kinds and every world's energy verdict, with its step).
        if status[STATUS_HEALTH] == 0:
            code = int(0)
            if kinds[0] != 0:
                code = code | FAIL_NON_FINITE
            if kinds[1] != 0:
                code = code | FAIL_OVERLAP
            if kinds[2] != 0:
                code = code | FAIL_BOUNDS
            for world in range(world_count):
                code = code | world_code[world]
            if code != 0:
                status[STATUS_HEALTH] = code
                status[STATUS_HEALTH_STEP] = step_counter[0]
            if (code & FAIL_BOUNDS) != 0 and (code & (FAIL_NON_FINITE | FAIL_OVERLAP)) == 0:
                # Reported as an escape: each escaped particle's ratio (not reported) records by how
                # much it was out at detection [m]; by the end of the interval it has moved on.
                for i in range(particle_count):
                    if (code_in[i] & FAIL_BOUNDS) != 0:
                        x = x_in[i]
                        excess = scalar(0.0)
                        for k in range(3):
                            excess = wp.max(excess, wp.max(bounds_lo[k] - x[k], x[k] - bounds_hi[k]))
                        ratio_out[i] = excess
        for k in range(3):
            kinds[k] = 0

    return particle_health, finish_health, latch_health


class HealthMonitor:
    """Device health checks of one :class:`warp_dem.Simulator` (created by the simulator).

    Args:
        sim: The simulator.
        overlap_limit: Largest allowed overlap, as a ratio of the smaller radius [-], > 0.
        energy_factor: Allowed energy gain as a multiple of the energy budget [-], > 0, or None
            to disable the energy check.
        bounds: ``(lo, hi)`` corners [m] of the box particle centres must stay in, or None.
    """

    def __init__(self, sim, *, overlap_limit, energy_factor, bounds):
        self.sim = sim
        self.overlap_limit = float(overlap_limit)
        self.energy_factor = None if energy_factor is None else float(energy_factor)
        self.bounds = None if bounds is None else (np.asarray(bounds[0], float), np.asarray(bounds[1], float))
        model = sim.model
        dev = sim.device
        n = model.particle_count
        scalar = model.scalar
        self._particle_kernel, self._finish_kernel, self._latch_kernel = make_health_kernels(scalar, model.wall_kinds)
        self.ratio = wp.zeros(n, dtype=scalar, device=dev)
        self.partner = wp.zeros(n, dtype=wp.int32, device=dev)
        self.code = wp.zeros(n, dtype=wp.int32, device=dev)
        self.kinds = wp.zeros(3, dtype=wp.int32, device=dev)
        self.worlds = model.world_count
        self.world_code = wp.zeros(self.worlds, dtype=wp.int32, device=dev)  # each world's verdict, per check
        self.sums = wp.zeros(SUM_SIZE * SUM_STRIPES * self.worlds, dtype=wp.float64, device=dev)  # [world][stripe]
        self.params = wp.zeros(PARAM_SIZE * self.worlds, dtype=wp.float64, device=dev)  # per world
        coh = sim.law.cohesion
        self._sjkr_factor = 0.0
        if isinstance(coh, SJKR):
            self._sjkr_factor = 1.0 if coh.area == "intersection" else 0.5
        self._bridge_energy = 0.0
        if isinstance(coh, EasoBridge):
            r = float(model.radius_host.max())
            liquid = float(sim.particle_liquid.numpy().max())
            volume = bridge_volume(r, r, liquid, liquid)
            strength = float(sim.world_strength.numpy().max())
            force = max(easo_force(strength, volume, th, r, r, 0.0) for th in (0.0, math.pi / 2)) if volume > 0 else 0.0
            self._bridge_energy = 2.0 * force * (sim.max_reach + 0.1 * r)

    # ------------------------------------------------------------------ launches
    def _inputs(self):
        sim, m, c = self.sim, self.sim.model, self.sim.contacts
        vec3 = m.vec3
        lo, hi = self.bounds if self.bounds is not None else (np.zeros(3), np.zeros(3))
        return [
            m.particle_radius, m.particle_mass, m.particle_material, m.particle_world, m.pair_table,
            m.material_count, m.wall_table, m.wall_count, m.wall_kind, m.wall_mesh, m.wall_point, m.wall_normal,
            m.wall_edges, m.wall_cohesive, sim.world_strength, wp.float64(self._sjkr_factor), wp.vec3d(*sim.gravity),
            vec3(*lo), vec3(*hi), int(self.bounds is not None), m.scalar(self.overlap_limit),
            sim.x, sim.v, sim.w, sim.force, sim.torque, sim.wall_offset, c.offset, c.count, c.neighbor,
            c.wall_slots, c.wall_wall, sim.world_frozen, sim.status,
            self.ratio, self.partner, self.code, self.kinds, self.sums,
        ]

    def launch(self):
        """Run one check (device work only; capturable). Used as the simulator's sampler."""
        sim = self.sim
        wp.launch(self._particle_kernel, sim.model.particle_count, inputs=self._inputs(), device=sim.device)
        wp.launch(self._finish_kernel, self.worlds, inputs=[sim.model.wall_count, sim.wall_velocity, sim.bridge_events,
                                                  self.sums, self.params, sim.status, self.world_code],
                  device=sim.device)
        lo, hi = self.bounds if self.bounds is not None else (np.zeros(3), np.zeros(3))
        wp.launch(self._latch_kernel, 1, device=sim.device,
                  inputs=[self.worlds, sim.step_counter, self.kinds, self.world_code, sim.model.particle_count, sim.x,
                          sim.model.vec3(*lo), sim.model.vec3(*hi), self.code, self.ratio, sim.status])

    def measure(self):
        """Run the per-particle check once and return host copies (ratio, partner, code, sums)."""
        sim = self.sim
        wp.launch(self._particle_kernel, sim.model.particle_count, inputs=self._inputs(), device=sim.device)
        # .copy(): on the CPU device numpy() is a view of the device memory zeroed below.
        out = (self.ratio.numpy().astype(np.float64), self.partner.numpy().copy(), self.code.numpy().copy(),
               self.sums.numpy().reshape(self.worlds, SUM_STRIPES, SUM_SIZE).sum(axis=1).reshape(-1))
        self.sums.zero_()
        self.kinds.zero_()
        return out

    def initialise(self, sums):
        """Set each world's energy reference from the sums of :meth:`measure` at the start of a run."""
        m = self.sim.model
        sums = np.asarray(sums, dtype=np.float64).reshape(self.worlds, SUM_SIZE)
        wall_v = self.sim.wall_velocity.numpy()[: m.wall_count]
        wall_v2 = float(np.max(np.sum(wall_v.astype(np.float64) ** 2, axis=1))) if m.wall_count else 0.0
        params = np.zeros((self.worlds, PARAM_SIZE))
        for world, (start, stop) in enumerate(m.world_slices()):
            p = params[world]
            mass = float(m.mass_host[start:stop].sum())
            p[P_KE0], p[P_PE0], p[P_EL0] = sums[world, SUM_KE], sums[world, SUM_PE], sums[world, SUM_EL]
            p[P_PE_MIN] = sums[world, SUM_PE]
            p[P_FLOOR] = 0.5 * mass * ENERGY_FLOOR_SPEED**2
            p[P_BRIDGE_ENERGY] = self._bridge_energy
            p[P_FACTOR] = self.energy_factor if self.energy_factor is not None else -1.0
            p[P_WALL_V2] = wall_v2
            p[P_MASS] = mass
            p[P_LAST_KE], p[P_LAST_PE], p[P_LAST_EL] = p[P_KE0], p[P_PE0], p[P_EL0]
            p[P_LAST_BUDGET] = p[P_KE0] + p[P_EL0] + p[P_FLOOR]
        self.params.assign(params.reshape(-1))

    def apply_options(self):
        """Write this monitor's ``energy_factor`` into the device parameters.

        A checkpoint restores the parameters of the run that saved it; the simulator loading it may
        have been given another factor (``Simulator.load(path, energy_factor=None)``).
        """
        params = self._world_params().copy()
        params[:, P_FACTOR] = self.energy_factor if self.energy_factor is not None else -1.0
        self.params.assign(params.reshape(-1))

    def _world_params(self):
        return self.params.numpy().reshape(self.worlds, PARAM_SIZE)

    def worst_world(self) -> int:
        """The world whose energy gain is the largest multiple of its budget at the last check."""
        p = self._world_params()
        return int(np.argmax(p[:, P_LAST_GAIN] / np.maximum(p[:, P_LAST_BUDGET], 1e-300)))

    def arrays(self) -> dict:
        """Evolving device arrays (part of :meth:`Simulator.state_arrays`)."""
        return {"health_params": self.params, "health_ratio": self.ratio, "health_partner": self.partner,
                "health_code": self.code, "health_kinds": self.kinds, "health_sums": self.sums}

    def energy(self) -> dict:
        """Energies at the last check [J]: kinetic, potential, elastic, gain since the start and budget."""
        p = self._world_params().sum(axis=0)  # a sum over worlds (one world: its own values)
        return {"kinetic": p[P_LAST_KE], "potential": p[P_LAST_PE], "elastic": p[P_LAST_EL],
                "gain": p[P_LAST_GAIN], "budget": p[P_LAST_BUDGET]}

    # ------------------------------------------------------------------ reporting
    def _sjkr_hint(self, index, partner) -> str:
        """The SJKR bound, where cohesion acts on the failed contact and its world's CED is within 2 x of it
        (an overshoot past the limit needs about 0.8 x; below half the bound the cohesion is not the cause)."""
        sim = self.sim
        wall = -2 - partner
        if not isinstance(sim.law.cohesion, SJKR) or (partner < 0 and not sim.model.walls[wall].cohesive):
            return ""
        world = int(sim.model.world_host[index])
        strength = float(sim.world_strength.numpy()[world])
        limit, _ = sjkr_strength_limit(sim.model, sim.law.cohesion.area, self.overlap_limit,
                                       None if sim.model.world_count == 1 else world)
        if strength < 0.5 * limit:
            return ""
        return (f"; or lower the SJKR cohesion (CED {strength:.3g} J/m^3): contacts settle within overlap_limit only "
                f"below CED {limit:.3g} J/m^3, and a contact pulled in from rest overshoots its equilibrium")

    def failure(self, status, hint_report) -> dict:
        """Describe a latched failure (``status``: host copy of the status array).

        Returns:
            The keyword arguments of :class:`warp_dem.SimulationUnstable`, plus ``message``.
        """
        sim = self.sim
        code = int(status[STATUS_HEALTH])
        step = int(status[STATUS_HEALTH_STEP])
        time = step * sim.dt
        failed = [FAILURE_NAMES[b] for b in FAILURE_ORDER if code & b]
        first = next(b for b in FAILURE_ORDER if code & b)
        # Particles are named by their model index (the simulator may have re-sorted them on the device).
        ratio, partner, pcode = (sim.to_model_order(a) for a in (self.ratio, self.partner, self.code))
        partner = np.where(partner >= 0, sim.particle_index[np.maximum(partner, 0)], partner)
        dt_hint = time_step_hint(hint_report)
        index, value, world = -1, float("nan"), -1
        if first == FAIL_NON_FINITE:
            # A NaN reaches the neighbours' forces and velocities one step before their positions:
            # name a particle with a non-finite position first (the origin, when checks are frequent).
            # The per-particle record is the one latched at detection, not the state now.
            bad = np.flatnonzero(pcode & FAIL_NON_FINITE)
            order = [k for _, bit in BAD_FIELDS for k in np.flatnonzero(pcode[bad] & bit)]
            index = int(bad[order[0]])
            names = [name for name, bit in BAD_FIELDS if pcode[index] & bit]
            others = f" ({len(bad) - 1} other particle(s) too)" if len(bad) > 1 else ""
            what = f"particle {index} has a non-finite {' and '.join(names) or 'state'}{others}"
            hint = dt_hint
        elif first == FAIL_ENERGY:
            world = self.worst_world()
            p = self._world_params()[world]
            value = float(p[P_LAST_GAIN] / max(p[P_LAST_BUDGET], 1e-300))
            where = f"world {world}: " if self.worlds > 1 else ""
            what = (f"{where}the energy grew by {p[P_LAST_GAIN]:.3g} J, {value:.3g} x the budget "
                    f"{p[P_LAST_BUDGET]:.3g} J (limit {p[P_FACTOR]:g} x) with no source to explain it")
            hint = dt_hint + " (or pass energy_factor=None if walls do sustained work)"
        elif first == FAIL_OVERLAP:
            index = int(np.argmax(np.where(pcode & FAIL_OVERLAP, ratio, -np.inf)))
            value = float(ratio[index])
            j = int(partner[index])
            other = f"particle {j}" if j >= 0 else f"wall {-2 - j}"
            what = (f"particle {index} overlaps {other} by {value:.3g} of the smaller radius "
                    f"(limit overlap_limit={self.overlap_limit:g})")
            physical = ("the contact is harder than Hertz can represent: raise young_modulus, lower the impact "
                        "speed, or raise overlap_limit")
            physical += self._sjkr_hint(index, j)
            hint = f"{physical} ({dt_hint})" if hint_report["status"] == "ok" else f"{dt_hint}; or {physical}"
        else:
            index = int(np.flatnonzero(pcode & FAIL_BOUNDS)[0])
            value = float(ratio[index])  # the excess at detection (see latch_health)
            pos = sim.positions()[index]
            what = (f"particle {index} left the scene bounds {self.bounds[0].tolist()}..{self.bounds[1].tolist()} "
                    f"by {value:.3g} m (now at {np.array2string(pos, precision=4)} m)")
            hint = ("check the walls (planes are one-sided; a particle moving more than its radius per step can "
                    f"tunnel through a mesh wall), enlarge bounds, or: {dt_hint}")
        message = f"simulation unstable at step {step} (t = {time:.6g} s): {what} [{', '.join(failed)}]."
        if self.worlds > 1 and index >= 0:
            world = int(sim.model.world_host[index])
        return {"message": message, "step": step, "time": time, "what": FAILURE_NAMES[first], "index": index,
                "value": value, "hint": hint, "world": world if self.worlds > 1 else -1}


def check_initial_overlaps(sim, ratio, partner, limit):
    """Raise ``ValueError`` if the initial packing overlaps by more than ``limit`` of the smaller radius.

    Coincident centres (distance below 1e-9 of the radius) get their own message.
    """
    if limit is None or ratio.size == 0:
        return
    k = int(np.argmax(ratio))
    worst = float(ratio[k])
    if not worst > limit:
        return
    j = int(partner[k])
    r = sim.model.radius_host
    if j >= 0:
        pos = sim.model.initial_positions
        d = float(np.linalg.norm(pos[j] - pos[k]))
        if d <= 1e-9 * min(r[k], r[j]):
            raise ValueError(f"initial packing: particles {min(j, k)} and {max(j, k)} have coincident centres "
                             f"(distance {d:.3g} m); place every particle at a distinct position")
        other = f"particle {j}"
        overlap = r[k] + r[j] - d
    else:
        other = f"wall {-2 - j}"
        overlap = worst * r[k]
    bad = int(np.sum(ratio > limit))
    # Overlaps past the radius everywhere are the mark of radii given in another unit than the positions.
    units = (" If most grains overlap this deeply, check that positions and radii are both in m." if worst >= 1
             and bad >= 0.5 * ratio.size else "")
    raise ValueError(
        f"initial packing: particle {k} overlaps {other} by {overlap:.3g} m = {worst:.3g} of the smaller radius "
        f"(initial_overlap_limit={limit:g}; {bad} particle(s) above it). Such overlaps store elastic energy that "
        "explodes at the first step. Hint: generate the packing with a gap (or shrink the radii and let it "
        "settle), or pass initial_overlap_limit=None to accept it." + units)


SJKR_BOUND_OVERLAP = 0.5  # [smaller radius] the deepest overlap the SJKR bound looks for an equilibrium at


def sjkr_strength_limit(model, area, overlap_limit=SJKR_BOUND_OVERLAP, world=None):
    """Largest SJKR CED [J/m^3] at which every contact still has a static equilibrium within the overlap
    ``min(overlap_limit, 0.5)`` of the smaller radius.

    The SJKR pull CED * A grows about linearly with the overlap delta and the Hertz push
    (4/3) E* sqrt(R*) delta^1.5 faster, so a contact at rest settles where they balance, near
    delta = R* (3 pi CED / (2 E*))^2 (intersection area). At a CED for which the pull still wins at that
    overlap, every touching contact is drawn in past it; a contact pulled in from rest overshoots its
    equilibrium (undamped, by about 1.6 x), so runs below this bound can still fail, and runs above it
    always do. Beyond half the smaller radius Hertz has lost its meaning (see the module docstring), so a
    larger ``overlap_limit`` does not widen the bound. Up to 0.5 the pull/push ratio falls with the overlap
    and is worst for the smallest against the largest sphere, so the candidates suffice: the smallest and
    largest particle of each material of the world against each other and against every cohesive wall,
    with E* from the tables the force kernels read (a batch's per-world wall materials included).

    Args:
        model: :class:`warp_dem.Model`.
        area: SJKR area rule, ``"intersection"`` or ``"paper"``.
        overlap_limit: The health check's overlap limit [smaller radius], > 0.
        world: Only this world's particles (None: every particle).

    Returns:
        (CED_max [J/m^3], description of the limiting contact).
    """
    return _strength_limits(model, area, overlap_limit, [world])[0]


def _strength_limits(model, area, overlap_limit, worlds):
    """:func:`sjkr_strength_limit` for each of ``worlds`` (None: every particle), the tables read once."""
    ratio = min(float(overlap_limit), SJKR_BOUND_OVERLAP)
    m_count, w_count = len(model.materials), max(model.wall_count, 1)
    pair_e = model.pair_table.numpy().reshape(m_count, m_count, PAIR_COLUMNS)[:, :, PAIR_E].astype(np.float64)
    wall_e = model.wall_table.numpy().reshape(m_count, w_count, PAIR_COLUMNS)[:, :, PAIR_E].astype(np.float64)
    cohesive_walls = [n for n, w in enumerate(model.walls) if w.cohesive]
    slices = model.world_slices()
    out = []
    for world in worlds:
        start, stop = (0, model.particle_count) if world is None else slices[world]
        cands = [(r, k, i) for r, _, k, i in particle_candidates(model, start, stop)]
        best = (math.inf, "")
        for a, (r_a, k_a, i_a) in enumerate(cands):
            others = [(r_b, pair_e[k_a, k_b], f"particles {i_a} and {i_b}" if i_b != i_a else
                       f"two particles the size of particle {i_a}") for r_b, k_b, i_b in cands[a:]]
            others += [(math.inf, wall_e[k_a, n], f"particle {i_a} and wall {n}") for n in cohesive_walls]
            for r_b, e_eff, name in others:
                r_eff = r_a if math.isinf(r_b) else r_a * r_b / (r_a + r_b)
                delta = ratio * min(r_a, r_b)
                push = 4.0 / 3.0 * float(e_eff) * math.sqrt(r_eff) * delta**1.5
                best = min(best, (push / sjkr_area(r_a, r_b, delta, area), name))
        out.append(best)
    return out


def check_sjkr_strength(model, law, strength, overlap_limit, *, per_world=False):
    """Raise ``ValueError`` if a world's SJKR CED (``strength`` [J/m^3], one per world) leaves its contacts no
    equilibrium overlap (:func:`sjkr_strength_limit`, world by world). Laws other than SJKR pass unchecked.

    Args:
        per_world: The strengths came from ``world_strength`` (the refusal names it), not the law.
    """
    if not isinstance(law.cohesion, SJKR):
        return
    cohesive = [int(w) for w in np.flatnonzero(np.asarray(strength) > 0.0)]
    limits = _strength_limits(model, law.cohesion.area, overlap_limit,
                              [None if model.world_count == 1 else w for w in cohesive])
    for world, (limit, pair) in zip(cohesive, limits):
        value = float(strength[world])
        name = f"world_strength[{world}]" if per_world else "energy_density"
        require(value < limit, name, value,
                f"< {limit:.4g} J/m^3 for this model: above it the SJKR pull on {pair} exceeds the Hertz push at "
                f"every overlap up to {min(overlap_limit, SJKR_BOUND_OVERLAP):g} of the smaller radius, so touching "
                "contacts collapse (raise young_modulus or lower the cohesion)")
