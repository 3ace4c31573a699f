"""Persistent contact storage: CSR neighbour lists with per-contact history, and wall slots.

Every pair (i, j) is stored twice, once in each particle's list (sorted by neighbour index),
so the force kernel gathers without atomics. History arrays exist only for enabled terms:
the rolling spring only with rolling resistance, bridge states only with the Easo bridge
(otherwise they are one-element placeholders the kernels never touch).
"""

from __future__ import annotations

import warp as wp

from .errors import CapacityError, require

PAIR_ARRAYS = ("neighbor", "spring", "roll", "bridge")
#: The kernels index contact slots with 32-bit integers.
MAX_PAIR_CAPACITY = 2**31 - 1
WALL_ARRAYS = ("wall", "spring", "roll", "bridge")


class ContactBuffers:
    """Device arrays of the contact lists.

    Attributes:
        capacity: Directed pair contacts the buffers hold (each pair counts twice).
        wall_slots: Wall contacts per particle.
        offset, count: CSR start and length per particle, shape [N] int32.
        neighbor: Neighbour index per contact, shape [capacity] int32.
        spring: Tangential spring displacement [m], shape [capacity] vec3.
        roll: Rolling spring torque [N m], shape [capacity] vec3 (rolling only).
        bridge: Liquid-bridge state, shape [capacity] int32 (ELB only): 0 none, 1 alive, 2 none with the springs
            zeroed (apart at the last evaluation; kernels/cohesion.py, BRIDGE_*).
        owner, slot_force, slot_torque, slot_flags: Per-slot buffers of the contact and pair force modes
            (``slot_buffers=True``; shape [capacity], else one-element placeholders).
        mirror, pair_slots: Pair mode (``pair_slots=True``): the slot of the same pair in the other
            particle's list, and the slots evaluated, packed (-1 past the end); shape [capacity], else empty.
        wall_*: The same per wall slot, shape [N * wall_slots].
        wall_particles, wall_particle_count, wall_mark: The particles with a wall slot in use (packed, in no
            particular order, shape [N] int32; their number, shape [1]) and a per-particle flag of the same
            (1 listed, shape [N] int32), written after every rebuild: the particle and balanced modes' wall
            pass runs over the list, the slot modes' sum pass reads the flags. Empty without walls
            (``walls=False``), which the force kernels read as "no wall contacts".
    """

    def __init__(self, particle_count, capacity, wall_slots, vec3, *, rolling, bridges, device, slot_buffers=False,
                 pair_slots=False, walls=True):
        self.particle_count = particle_count
        self.capacity = self._checked(capacity)
        self.wall_slots = int(wall_slots)
        self.vec3 = vec3
        self.rolling = rolling
        self.bridges = bridges
        require(slot_buffers or not pair_slots, "pair_slots", pair_slots, "False unless slot_buffers is True")
        self.slot_buffers = bool(slot_buffers)
        self.pair_slots_enabled = bool(pair_slots)
        self.walls = bool(walls)
        self.device = device
        n = particle_count
        self.offset = wp.zeros(n, dtype=wp.int32, device=device)
        self.count = wp.zeros(n, dtype=wp.int32, device=device)
        self.scratch_offset = wp.zeros(n, dtype=wp.int32, device=device)
        self.scratch_count = wp.zeros(n, dtype=wp.int32, device=device)
        self._allocate_pairs()
        self._allocate_walls()

    @staticmethod
    def _checked(capacity):
        if int(capacity) > MAX_PAIR_CAPACITY:
            raise CapacityError(f"the contact lists would need {int(capacity)} slots; the kernels index at most "
                                f"{MAX_PAIR_CAPACITY} (32-bit): split the scene, or run fewer worlds a batch")
        return int(capacity)

    def _history(self, size, dtype, enabled):
        return wp.zeros(size if enabled else 1, dtype=dtype, device=self.device)

    def _allocate_pairs(self):
        cap = self.capacity
        for prefix in ("", "scratch_"):
            setattr(self, prefix + "neighbor", wp.zeros(cap, dtype=wp.int32, device=self.device))
            setattr(self, prefix + "spring", wp.zeros(cap, dtype=self.vec3, device=self.device))
            setattr(self, prefix + "roll", self._history(cap, self.vec3, self.rolling))
            setattr(self, prefix + "bridge", self._history(cap, wp.int32, self.bridges))
        # Contact force mode: per-slot owner, force and torque on the owner, touch/bridge flags (transient:
        # recomputed every step, owners after every rebuild or growth).
        size = cap if self.slot_buffers else 1
        self.owner = wp.full(size, -1, dtype=wp.int32, device=self.device)
        # Pair mode: each slot's mirror (the pair's slot in the other list) and the slots evaluated, packed.
        pairs = cap if self.pair_slots_enabled else 0
        self.mirror = wp.full(pairs, -1, dtype=wp.int32, device=self.device)
        self.pair_slots = wp.full(pairs, -1, dtype=wp.int32, device=self.device)
        self.slot_force = wp.zeros(size, dtype=self.vec3, device=self.device)
        self.slot_torque = wp.zeros(size, dtype=self.vec3, device=self.device)
        self.slot_flags = wp.zeros(size, dtype=wp.int32, device=self.device)

    def _allocate_walls(self):
        # Wall slots are updated in place by the rebuild (no scratch half): each thread owns its own.
        size = self.particle_count * self.wall_slots
        self.wall_wall = wp.full(size, -1, dtype=wp.int32, device=self.device)
        self.wall_spring = wp.zeros(size, dtype=self.vec3, device=self.device)
        self.wall_roll = self._history(size, self.vec3, self.rolling)
        self.wall_bridge = self._history(size, wp.int32, self.bridges)
        listed = self.particle_count if self.walls else 0
        self.wall_particles = wp.zeros(listed, dtype=wp.int32, device=self.device)
        self.wall_particle_count = wp.zeros(1, dtype=wp.int32, device=self.device)
        self.wall_mark = wp.zeros(listed, dtype=wp.int32, device=self.device)

    def grow_pairs(self, capacity):
        """Reallocate pair buffers with a larger capacity; the current list is kept."""
        old = {name: getattr(self, name) for name in PAIR_ARRAYS}
        self.capacity = self._checked(capacity)
        self._allocate_pairs()
        for name, arr in old.items():
            if arr.shape[0] > 1:
                wp.copy(getattr(self, name), arr, count=arr.shape[0])

    def commit_scratch(self):
        """Make the freshly built scratch lists current (device copies, capturable)."""
        wp.copy(self.offset, self.scratch_offset)
        wp.copy(self.count, self.scratch_count)
        for name in PAIR_ARRAYS:
            dst = getattr(self, name)
            if dst.shape[0] > 1 or name in ("neighbor", "spring"):
                wp.copy(dst, getattr(self, "scratch_" + name))

    def arrays(self) -> dict:
        """The current (non-scratch) arrays by name, for checkpoints and snapshots."""
        names = ("offset", "count") + PAIR_ARRAYS + tuple("wall_" + n for n in WALL_ARRAYS)
        return {name: getattr(self, name) for name in names}
