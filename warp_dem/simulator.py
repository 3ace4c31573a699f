"""Simulator: detect (when the skin is exceeded) -> forces -> integrate, on one device.

The stepping loop never synchronises with the host inside an interval of ``check_interval``
steps: rebuilds are conditional on a device flag (``wp.capture_if``) and on CUDA each interval
runs as one CUDA graph. After each interval one small status array is read to catch capacity
overflow (the interval is then repeated with larger buffers) and failed health checks.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .contacts import ContactBuffers
from .errors import CapacityError, require
from .kernels.detection import (
    STATUS_PAIR_NEEDED,
    STATUS_PAIR_OVERFLOW,
    STATUS_REBUILDS,
    STATUS_SIZE,
    STATUS_WALL_OVERFLOW,
    make_detection_kernels,
)
from .kernels.forces import make_force_kernel
from .kernels.integrate import make_integrators
from .laws import ContactLaw, EasoBridge, bridge_volume, rupture_distance
from .model import NUMPY_TYPES, Model

EVENT_FORMED = 0
EVENT_RUPTURED = 1


class Sampler:
    """A device callback run every ``every`` steps inside the stepping loop (no host sync)."""

    def __init__(self, callback, every):
        require(int(every) >= 1, "every", every, ">= 1 step")
        self.callback = callback
        self.every = int(every)
        self.flag = None


class Simulator:
    """Advances a :class:`Model` under a :class:`ContactLaw`.

    Args:
        model: The scene (from :meth:`ModelBuilder.finalize`).
        law: Contact law.
        dt: Time step [s], > 0.
        gravity: Gravitational acceleration [m/s^2], 3-vector (z is vertical).
        skin: Verlet skin [m]: neighbours are listed up to cutoff + skin and the list is rebuilt
            when any particle (or wall) has moved more than skin/2. Default 0.2 x mean radius.
        check_interval: Steps between host status checks (one CUDA graph per interval).
        pair_capacity: Initial directed-contact capacity (default 24 per particle; grows on demand).
        wall_slots: Wall contacts per particle (default 6).
        world_strength: Per-world cohesion strength, shape [world_count]: CED [J/m^3] for SJKR,
            ST [N/m] for ELB. Default: the law's value in every world.
        use_graphs: Capture intervals as CUDA graphs on CUDA devices (default True).
    """

    def __init__(self, model: Model, law: ContactLaw, dt: float, gravity=(0.0, 0.0, -9.81), *, skin=None,
                 check_interval=50, pair_capacity=None, wall_slots=6, world_strength=None, use_graphs=True):
        require(isinstance(model, Model), "model", type(model).__name__, "a warp_dem.Model")
        require(isinstance(law, ContactLaw), "law", type(law).__name__, "a warp_dem.ContactLaw")
        require(isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0, "dt", dt, "> 0 s")
        g = np.asarray(gravity, dtype=np.float64).reshape(-1)
        require(g.shape == (3,) and np.all(np.isfinite(g)), "gravity", gravity, "a finite 3-vector [m/s^2]")
        require(int(check_interval) >= 1, "check_interval", check_interval, ">= 1 step")
        require(int(wall_slots) >= 1, "wall_slots", wall_slots, ">= 1")
        self.model = model
        self.law = law
        self.dt = float(dt)
        self.gravity = g
        self.device = model.device
        self.check_interval = int(check_interval)
        self.use_graphs = bool(use_graphs) and self.device.is_cuda
        self.step_count = 0
        self.samplers: list[Sampler] = []
        self.monitors = []  # host callables run after every interval: monitor(sim)
        self._graphs = {}
        n = model.particle_count
        scalar = model.scalar
        vec3 = model.vec3
        np_t = NUMPY_TYPES[model.precision]
        self._scalar = scalar
        self._vec3 = vec3
        dev = self.device
        r = model.radius_host

        if skin is None:
            skin = 0.2 * float(np.mean(r))
        require(math.isfinite(skin) and skin > 0, "skin", skin, "> 0 m")
        self.skin = float(skin)

        # Cohesion inputs.
        coh = law.cohesion
        self.cap_factor = 1.1
        self.viscosity = 0.0
        liquid = np.zeros(1)
        theta = np.zeros(1)
        wall_theta = np.zeros(max(model.wall_count, 1))
        max_reach = 0.0
        if isinstance(coh, EasoBridge):
            f = np.array([m.liquid_fraction if m.liquid_fraction is not None else coh.liquid_fraction
                          for m in model.materials])
            th = np.array([m.contact_angle if m.contact_angle is not None else coh.contact_angle
                           for m in model.materials])
            liquid = f[model.material_host] * (4.0 / 3.0) * math.pi * r**3
            theta = th[model.material_host]
            wall_theta = np.array([th[w.material] for w in model.walls] or [coh.contact_angle])
            self.cap_factor = coh.rupture_cap if coh.rupture_cap is not None else 1.1
            self.viscosity = coh.viscosity
            k = int(np.argmax(r))
            v_max = bridge_volume(r[k], r[k], float(liquid.max()), float(liquid.max()))
            max_reach = rupture_distance(v_max, float(theta.max()), r[k], r[k], coh.rupture_cap)
        strength = np.full(model.world_count, coh.strength if coh is not None else 0.0)
        if world_strength is not None:
            ws = np.asarray(world_strength, dtype=np.float64).reshape(-1)
            require(ws.shape == (model.world_count,) and np.all(np.isfinite(ws)) and np.all(ws >= 0),
                    "world_strength", world_strength, f"{model.world_count} finite values >= 0")
            strength = ws
        self.max_reach = float(max_reach)
        self.query_radius = 2.0 * float(r.max()) + self.max_reach + self.skin
        self.particle_liquid = wp.array(liquid.astype(np_t), dtype=scalar, device=dev)
        self.particle_theta = wp.array(theta.astype(np_t), dtype=scalar, device=dev)
        self.wall_theta = wp.array(wall_theta.astype(np_t), dtype=scalar, device=dev)
        self.world_strength = wp.array(strength.astype(np_t), dtype=scalar, device=dev)

        # State.
        self.x = wp.array(model.initial_positions.astype(np_t), dtype=vec3, device=dev)
        self.v = wp.array(model.initial_velocities.astype(np_t), dtype=vec3, device=dev)
        self.w = wp.array(model.initial_angular_velocities.astype(np_t), dtype=vec3, device=dev)
        self.force = wp.zeros(n, dtype=vec3, device=dev)
        self.torque = wp.zeros(n, dtype=vec3, device=dev)
        self.x_ref = wp.zeros(n, dtype=vec3, device=dev)
        walls = max(model.wall_count, 1)
        wall_v = np.array([w.velocity for w in model.walls] or [np.zeros(3)])
        self.wall_velocity = wp.array(wall_v.astype(np_t), dtype=vec3, device=dev)
        self.wall_offset = wp.zeros(walls, dtype=vec3, device=dev)
        self.wall_offset_ref = wp.zeros(walls, dtype=vec3, device=dev)
        self.touch_count = wp.zeros(n, dtype=wp.int32, device=dev)
        self.bridge_count = wp.zeros(n, dtype=wp.int32, device=dev)
        self.force_sum = wp.zeros(n, dtype=scalar, device=dev)
        self.bridge_events = wp.zeros(2, dtype=wp.int32, device=dev)
        self.status = wp.zeros(STATUS_SIZE, dtype=wp.int32, device=dev)
        self.rebuild_flag = wp.ones(1, dtype=wp.int32, device=dev)
        self.step_counter = wp.zeros(1, dtype=wp.int32, device=dev)
        self.contacts = ContactBuffers(n, pair_capacity or 24 * n, wall_slots, vec3, rolling=law.rolling,
                                       bridges=law.has_bridges, device=dev)
        dims = int(np.clip(round(2.0 * n ** (1.0 / 3.0)), 8, 128))
        self.grid = wp.HashGrid(dims, dims, dims, device=dev, dtype=scalar)

        key = law.kernel_key()
        self._force_kernel = make_force_kernel(scalar, key)
        (self._count_kernel, self._fill_kernel, self._carry_kernel,
         self._wall_kernel) = make_detection_kernels(scalar, key)
        self._kick_drift, self._kick, self._advance_walls, self._count_step = make_integrators(scalar)
        self._last_status = np.zeros(STATUS_SIZE, dtype=np.int32)

        self._rebuild()
        self._compute_forces()
        self._check_status(first=True)

    # ------------------------------------------------------------------ physics steps
    @property
    def time(self) -> float:
        """Simulated time [s] (step count x dt)."""
        return self.step_count * self.dt

    def _rebuild(self):
        m, c = self.model, self.contacts
        n = m.particle_count
        self.grid.build(self.x, self.query_radius, groups=m.particle_world)
        common = [self.x, m.particle_radius, m.particle_world, self.particle_liquid, self.particle_theta,
                  self._scalar(self.cap_factor), self._scalar(self.skin), self._scalar(self.query_radius)]
        wp.launch(self._count_kernel, n, inputs=[self.grid.id, *common, c.scratch_count], device=self.device)
        wp.utils.array_scan(c.scratch_count, c.scratch_offset, inclusive=False)
        wp.launch(self._fill_kernel, n, inputs=[self.grid.id, *common, c.scratch_count, c.scratch_offset,
                                                c.capacity, c.scratch_neighbor, self.status], device=self.device)
        wp.launch(self._carry_kernel, n,
                  inputs=[c.offset, c.count, c.neighbor, c.spring, c.roll, c.bridge,
                          c.scratch_offset, c.scratch_count, c.scratch_neighbor, c.capacity,
                          c.scratch_spring, c.scratch_roll, c.scratch_bridge], device=self.device)
        wp.launch(self._wall_kernel, n,
                  inputs=[self.x, m.particle_radius, self.particle_liquid, self.particle_theta, m.wall_count,
                          m.wall_kind, m.wall_mesh, m.wall_point, m.wall_normal, self.wall_offset, m.wall_cohesive,
                          self.wall_theta, self._scalar(self.cap_factor), self._scalar(self.skin), c.wall_slots,
                          c.wall_wall, c.wall_spring, c.wall_roll, c.wall_bridge,
                          c.scratch_wall_wall, c.scratch_wall_spring, c.scratch_wall_roll, c.scratch_wall_bridge,
                          self.status], device=self.device)
        c.commit_scratch()
        wp.copy(self.x_ref, self.x)
        wp.copy(self.wall_offset_ref, self.wall_offset)
        self.rebuild_flag.zero_()
        wp.launch(_increment, 1, inputs=[self.status, STATUS_REBUILDS], device=self.device)

    def _compute_forces(self):
        m, c = self.model, self.contacts
        wp.launch(self._force_kernel, m.particle_count, inputs=[
            m.particle_radius, m.particle_mass, m.particle_material, m.particle_world, self.particle_liquid,
            self.particle_theta, m.pair_table, m.material_count, m.wall_table, m.wall_count, m.wall_kind,
            m.wall_mesh, m.wall_point, m.wall_normal, m.wall_cohesive, self.wall_theta, self.world_strength,
            self._scalar(self.cap_factor), self._scalar(self.viscosity), self._scalar(self.dt),
            self.x, self.v, self.w, self.wall_offset, self.wall_velocity,
            c.offset, c.count, c.neighbor, c.spring, c.roll, c.bridge,
            c.wall_slots, c.wall_wall, c.wall_spring, c.wall_roll, c.wall_bridge,
            self.force, self.torque, self.touch_count, self.bridge_count, self.force_sum, self.bridge_events,
        ], device=self.device)

    def _step_once(self):
        m = self.model
        g = self._vec3(*self.gravity)
        dt = self._scalar(self.dt)
        half_skin = self._scalar(0.5 * self.skin)
        wp.launch(self._kick_drift, m.particle_count,
                  inputs=[m.particle_inv_mass, m.particle_inv_inertia, g, dt, half_skin, self.x, self.v, self.w,
                          self.force, self.torque, self.x_ref, self.rebuild_flag], device=self.device)
        if m.wall_count:
            wp.launch(self._advance_walls, m.wall_count,
                      inputs=[dt, half_skin, self.wall_velocity, self.wall_offset, self.wall_offset_ref,
                              self.rebuild_flag], device=self.device)
        wp.capture_if(self.rebuild_flag, on_true=self._rebuild)
        self._compute_forces()
        wp.launch(self._kick, m.particle_count,
                  inputs=[m.particle_inv_mass, m.particle_inv_inertia, g, dt, self.v, self.w, self.force,
                          self.torque], device=self.device)
        wp.launch(self._count_step, 1, inputs=[self.step_counter], device=self.device)
        for sampler in self.samplers:
            wp.launch(_every_flag, 1, inputs=[self.step_counter, sampler.every, sampler.flag], device=self.device)
            wp.capture_if(sampler.flag, on_true=sampler.callback)

    def _run_interval(self, steps):
        if not self.use_graphs:
            for _ in range(steps):
                self._step_once()
            return
        graph = self._graphs.get(steps)
        if graph is None:
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                for _ in range(steps):
                    self._step_once()
            graph = self._graphs[steps] = capture.graph
        wp.capture_launch(graph)

    # ------------------------------------------------------------------ public stepping
    def add_sampler(self, callback, every) -> Sampler:
        """Run ``callback()`` (device work only, no host sync) after every ``every``-th step."""
        sampler = Sampler(callback, every)
        sampler.flag = wp.zeros(1, dtype=wp.int32, device=self.device)
        self.samplers.append(sampler)
        self._graphs.clear()
        return sampler

    def step(self, steps=1, *, progress=None):
        """Advance ``steps`` time steps.

        Args:
            steps: Number of steps, >= 0.
            progress: Optional callable ``progress(sim)`` invoked after every interval.
        """
        require(int(steps) >= 0, "steps", steps, ">= 0")
        remaining = int(steps)
        while remaining > 0:
            chunk = min(self.check_interval, remaining)
            snapshot = self._snapshot_if_tight()
            self._run_interval(chunk)
            if not self._check_status(snapshot=snapshot, chunk=chunk):
                continue  # repeated with grown buffers
            self.step_count += chunk
            remaining -= chunk
            for monitor in self.monitors:
                monitor(self)
            if progress is not None:
                progress(self)

    def _snapshot_if_tight(self):
        needed = int(self._last_status[STATUS_PAIR_NEEDED])
        if needed <= 0.75 * self.contacts.capacity:
            return None
        return {name: wp.clone(arr) for name, arr in self.state_arrays().items()}

    def _check_status(self, snapshot=None, chunk=0, first=False):
        status = self.status.numpy()
        self._last_status = status
        if status[STATUS_WALL_OVERFLOW]:
            raise CapacityError(f"a particle touches more than wall_slots={self.contacts.wall_slots} walls; "
                                f"create the Simulator with wall_slots={2 * self.contacts.wall_slots}")
        if not status[STATUS_PAIR_OVERFLOW]:
            return True
        needed = int(status[STATUS_PAIR_NEEDED])
        new_capacity = int(needed * 1.5) + 64
        if first:
            self.contacts.grow_pairs(new_capacity)
            self._reset_status_flags()
            self.rebuild_flag.fill_(1)
            self._rebuild()
            self._compute_forces()
            return self._check_status(first=True)
        if snapshot is None:
            raise CapacityError(f"contact list overflow: {needed} contacts needed, capacity "
                                f"{self.contacts.capacity}; pass pair_capacity={new_capacity}")
        self.contacts.grow_pairs(new_capacity)
        self._graphs.clear()
        self._restore(snapshot)
        self._reset_status_flags()
        return False

    def _reset_status_flags(self):
        s = self.status.numpy()
        s[STATUS_PAIR_OVERFLOW] = 0
        self.status.assign(s)
        self._last_status = s

    def state_arrays(self) -> dict:
        """Every device array that evolves during a run, by name (checkpoints, snapshots)."""
        arrays = {"x": self.x, "v": self.v, "w": self.w, "force": self.force, "torque": self.torque,
                  "x_ref": self.x_ref, "wall_velocity": self.wall_velocity, "wall_offset": self.wall_offset,
                  "wall_offset_ref": self.wall_offset_ref, "bridge_events": self.bridge_events,
                  "status": self.status, "rebuild_flag": self.rebuild_flag, "step_counter": self.step_counter,
                  "touch_count": self.touch_count, "bridge_count": self.bridge_count, "force_sum": self.force_sum}
        arrays.update({"contact_" + k: v for k, v in self.contacts.arrays().items()})
        return arrays

    def _restore(self, snapshot):
        for name, arr in self.state_arrays().items():
            src = snapshot[name]
            wp.copy(arr, src, count=min(arr.shape[0], src.shape[0]))

    # ------------------------------------------------------------------ host access
    def positions(self) -> np.ndarray:
        """Particle centres [m], shape [N, 3]."""
        return self.x.numpy().astype(np.float64)

    def velocities(self) -> np.ndarray:
        """Particle velocities [m/s], shape [N, 3]."""
        return self.v.numpy().astype(np.float64)

    def angular_velocities(self) -> np.ndarray:
        """Particle angular velocities [rad/s], shape [N, 3]."""
        return self.w.numpy().astype(np.float64)

    def forces(self) -> np.ndarray:
        """Contact forces on each particle at the current time [N], shape [N, 3] (gravity excluded)."""
        return self.force.numpy().astype(np.float64)

    def torques(self) -> np.ndarray:
        """Contact torques on each particle [N m], shape [N, 3]."""
        return self.torque.numpy().astype(np.float64)

    def set_wall_velocity(self, wall, velocity):
        """Set the translation velocity [m/s] of wall index ``wall``."""
        require(0 <= int(wall) < self.model.wall_count, "wall", wall, f"[0, {self.model.wall_count - 1}]")
        v = np.asarray(velocity, dtype=np.float64).reshape(-1)
        require(v.shape == (3,) and np.all(np.isfinite(v)), "velocity", velocity, "a finite 3-vector [m/s]")
        host = self.wall_velocity.numpy()
        host[int(wall)] = v
        self.wall_velocity.assign(host)

    def wall_offsets(self) -> np.ndarray:
        """Rigid translation of each wall since the start [m], shape [W, 3]."""
        return self.wall_offset.numpy()[: self.model.wall_count].astype(np.float64)

    @property
    def rebuild_count(self) -> int:
        """Neighbour-list rebuilds so far (the initial build counts)."""
        return int(self.status.numpy()[STATUS_REBUILDS])

    @property
    def bridges_formed(self) -> int:
        """Liquid bridges formed so far (pairs and walls)."""
        return int(self.bridge_events.numpy()[EVENT_FORMED])

    @property
    def bridges_ruptured(self) -> int:
        """Liquid bridges ruptured so far."""
        return int(self.bridge_events.numpy()[EVENT_RUPTURED])

    @property
    def live_bridges(self) -> int:
        """Liquid bridges alive now (pairs once each, plus wall bridges); 0 without ELB."""
        if not self.law.has_bridges:
            return 0
        c = self.contacts
        offs, cnt = c.offset.numpy(), c.count.numpy()
        nb, br = c.neighbor.numpy(), c.bridge.numpy()
        total = 0
        for i in range(self.model.particle_count):
            s = slice(offs[i], offs[i] + cnt[i])
            total += int(np.sum((br[s] == 1) & (nb[s] > i)))
        return total + int(np.sum(c.wall_bridge.numpy() == 1))

    def contact_pairs(self) -> np.ndarray:
        """Listed neighbour pairs (i < j) within cutoff + skin, shape [P, 2] int."""
        c = self.contacts
        offs, cnt, nb = c.offset.numpy(), c.count.numpy(), c.neighbor.numpy()
        i = np.repeat(np.arange(self.model.particle_count), cnt)
        j = np.concatenate([nb[o:o + k] for o, k in zip(offs, cnt)]) if cnt.sum() else np.zeros(0, int)
        keep = i < j
        return np.stack([i[keep], j[keep]], axis=1)

    def kinetic_energy(self) -> float:
        """Translational plus rotational kinetic energy [J] (host reduction; metrics has a device one)."""
        m = self.model.mass_host
        v = self.velocities()
        w = self.angular_velocities()
        inertia = 0.4 * m * self.model.radius_host**2
        return float(0.5 * np.sum(m * np.sum(v * v, 1)) + 0.5 * np.sum(inertia * np.sum(w * w, 1)))


@wp.kernel
def _increment(counter: wp.array(dtype=wp.int32), index: int):
    counter[index] = counter[index] + 1


@wp.kernel
def _every_flag(step_counter: wp.array(dtype=wp.int32), every: int, flag: wp.array(dtype=wp.int32)):
    flag[0] = wp.where(step_counter[0] % every == 0, 1, 0)


