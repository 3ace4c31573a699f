"""Recorder: time series of region metrics written on the device inside the stepping loop.

The recorder registers a sampler (:meth:`warp_dem.Simulator.add_sampler`) that, every ``every``
steps, launches the region reduction (and optionally the surface-profile kernels) and writes the
result into preallocated device buffers. The row index comes from the device step counter,
``row = step_counter // every - row_base``, so an interval the simulator repeats (after growing its
contact buffers) overwrites the same rows and no sample is duplicated. Nothing is copied to the host
until :meth:`Recorder.arrays`.

Capacity: after every interval the recorder checks on the host, from the host step count only (no
device sync), whether the next interval could pass the capacity; if so it doubles its buffers
(``grow=True``, the default; the simulator re-captures its CUDA graphs) or raises
:class:`warp_dem.CapacityError` (``grow=False``). A device overflow flag is kept as a backstop and
:meth:`Recorder.arrays` raises if it was ever set, so overflow is never silent.
"""

import csv
import math
from collections.abc import Mapping

import numpy as np
import warp as wp

from ..errors import CapacityError, is_real, is_whole, require
from .regions import (
    Q_BRIDGE,
    Q_COUNT,
    Q_FORCE,
    Q_KE_ROT,
    Q_KE_TRANS,
    Q_MASS,
    Q_SIZE,
    Q_TOUCH,
    RegionReducer,
    as_region,
    spatial_world_range,
    world_range,
)
from .surface import _EMPTY, bin_centres, launch_profile, make_profile_kernels

#: Per-region quantities a recorder can report (column name prefix -> meaning).
QUANTITIES = {
    "count": "particles in the region [-]",
    "mass": "mass [kg]",
    "kinetic_energy": "translational + rotational kinetic energy [J]",
    "kinetic_energy_translational": "translational kinetic energy [J]",
    "n_ca": "average contact number 2 N_c / N [-]",
    "contacts": "sum of touching contacts over the region's particles [-]",
    "contact_force": "mean over particles of the sum of |contact force| over touching particle-particle contacts [N]",
    "bridge_number": "liquid bridges at a positive gap per particle [-]",
}


#: Accepted alternative names in ``quantities`` ("time" is always recorded; "profile" needs ``profile=``).
ALIASES = {"bridges": "bridge_number", "mean_contact_force": "contact_force", "ke": "kinetic_energy",
           "contact_number": "n_ca", "particles": "count"}


class Recorder:
    """Time series of region metrics, sampled on the device every ``every`` steps.

    Args:
        sim: :class:`warp_dem.Simulator`.
        every: Sampling period [steps], >= 1.
        capacity: Initial number of rows (samples) in the device buffers.
        quantities: Names from :data:`QUANTITIES` to report (default all), or one name.
        regions: Mapping name -> :class:`Region` (None = every particle). A ``"system"`` region
            (every particle) is added if absent.
        profile: Optional surface profile per sample: dict(x_min=, x_max=, bins=, region=name or
            Region) [m].
        grow: Double the buffers when the next interval could overflow (default); False raises.
        world: Record only the particles of this world of a batched model (None: every particle, of every
            world; with ``profile`` a model of several worlds needs one, as they may share space); the series are
            bitwise those of the same world simulated alone.
        attach: Register the sampler and the capacity monitor with ``sim`` (default). With False
            the owner calls :meth:`sample` from its own sampler and :meth:`after_interval` from
            its own monitor, e.g. one sampler for the recorders of every world of a batch.
    """

    def __init__(self, sim, every, capacity=1024, quantities=None, regions=None, *, profile=None, grow=True,
                 world=None, attach=True):
        require(is_whole(every) and int(every) >= 1, "every", every, "a whole number >= 1 step")
        require(is_whole(capacity) and int(capacity) >= 1, "capacity", capacity, "a whole number >= 1 row")
        if isinstance(quantities, str):  # one name (list("kinetic_energy") would be its letters)
            quantities = [quantities]
        quantities = list(QUANTITIES) if quantities is None else list(quantities)
        if profile is None and any(q in ("profile", "surface_profile") for q in quantities):
            raise ValueError("quantities: 'profile' needs profile=dict(x_min=..., x_max=..., bins=..., region=...)")
        quantities = [ALIASES.get(q, q) for q in quantities if q not in ("time", "profile", "surface_profile")]
        quantities = list(dict.fromkeys(quantities))
        unknown = [q for q in quantities if q not in QUANTITIES]
        require(not unknown, "quantities", unknown, f"names from {list(QUANTITIES)}")
        self.sim = sim
        self.every = int(every)
        self.quantities = quantities
        self.grow = bool(grow)
        require(regions is None or isinstance(regions, Mapping), "regions", type(regions).__name__,
                "a mapping name -> Region (None = every particle), or None")
        regions = dict(regions or {})
        require(all(isinstance(n, str) and n for n in regions), "regions", list(regions), "non-empty string names")
        if "system" not in regions:
            regions = {"system": None, **regions}
        columns = [f"{q}_{n}" for n in regions for q in quantities]
        clash = sorted({c for c in columns if columns.count(c) > 1})
        require(not clash, "regions", list(regions), f"names whose columns <quantity>_<region> differ (these would "
                f"overwrite each other: {clash})")
        self.region_names = list(regions)
        self.regions = {name: as_region(r) for name, r in regions.items()}
        self.world = world
        self.particle_range = (world_range(sim.model, world) if profile is None else
                               spatial_world_range(sim.model, world, "a Recorder's profile"))
        self.reducer = RegionReducer(sim, [self.regions[n] for n in self.region_names], world=world)
        self.device = sim.device
        # First row: the first sample after the current step (samples fire when step % every == 0).
        self.row_base = sim.step_count // self.every + 1
        self.profile = None
        if profile is not None:
            p = dict(profile)
            valid = "dict(x_min=[m], x_max=[m] > x_min, bins >= 1[, region=a name of regions or a Region])"
            require(all(k in p for k in ("x_min", "x_max", "bins")) and set(p) <= {"x_min", "x_max", "bins", "region"},
                    "profile", profile, valid)
            reg = p.get("region")
            require(not isinstance(reg, str) or reg in self.regions, "profile", profile,
                    f"{valid}; region names: {self.region_names}")
            reg = self.regions[reg] if isinstance(reg, str) else as_region(reg)
            require(is_whole(p["bins"]) and int(p["bins"]) >= 1 and is_real(p["x_min"]) and is_real(p["x_max"])
                    and float(p["x_max"]) > float(p["x_min"]), "profile", profile, valid)
            self.profile = dict(x_min=float(p["x_min"]), x_max=float(p["x_max"]), bins=int(p["bins"]), region=reg)
        self.capacity = 0
        self._allocate(int(capacity))
        # Load the sampler's kernels now: the simulator captures CUDA graphs without loading modules.
        kernels = [self.reducer._partial_kernel, self.reducer._finish_kernel]
        if self.profile is not None:
            kernels += list(make_profile_kernels(sim.model.scalar))
        for kernel in kernels:
            wp.load_module(kernel.module, device=self.device)
        self._ensure_capacity()
        self.sampler = None
        if attach:
            self.sampler = sim.add_sampler(self._sample, self.every)
            sim.monitors.append(self._after_interval)
            sim.expect_state(self)  # save() warns unless it is registered: its rows would not survive a restart

    # ------------------------------------------------------------------ device buffers
    def _allocate(self, capacity, old=None):
        dev, r = self.device, len(self.region_names)
        stats = wp.zeros((capacity, r, Q_SIZE), dtype=wp.float64, device=dev)
        time = wp.zeros(capacity, dtype=wp.float64, device=dev)
        heights = None
        if self.profile is not None:
            heights = wp.zeros((capacity, self.profile["bins"]), dtype=self.sim.model.scalar, device=dev)
        if old is not None:
            n = old["time"].shape[0]
            wp.copy(stats, old["stats"], count=n * r * Q_SIZE)
            wp.copy(time, old["time"], count=n)
            if heights is not None:
                wp.copy(heights, old["profile"], count=n * self.profile["bins"])
            self.rows, self.overflow, self.meta = old["rows"], old["overflow"], old["meta"]
        else:
            self.rows = wp.zeros(1, dtype=wp.int32, device=dev)
            self.overflow = wp.zeros(1, dtype=wp.int32, device=dev)
            # Host copy of (row_base, every) kept on the device too so a checkpoint carries it.
            self.meta = wp.array(np.array([self.row_base, self.every], dtype=np.int32), dtype=wp.int32, device=dev)
        self.stats, self.time, self.heights = stats, time, heights
        self.capacity = capacity

    def _rows_needed(self, steps_ahead) -> int:
        return (self.sim.step_count + steps_ahead) // self.every - self.row_base + 1

    def _ensure_capacity(self):
        needed = self._rows_needed(self.sim.check_interval)
        if needed <= self.capacity:
            return
        if not self.grow:
            raise CapacityError(f"Recorder capacity {self.capacity} rows would be exceeded at step "
                                f"{self.sim.step_count + self.sim.check_interval}; create it with a larger capacity "
                                f"or grow=True")
        new = self.capacity
        while new < needed:
            new *= 2
        self._allocate(new, old=self.state_arrays())
        if hasattr(self.sim, "_graphs"):
            self.sim._graphs.clear()  # captured graphs hold the old buffers

    def _after_interval(self, sim):
        self._ensure_capacity()

    def after_interval(self, sim=None):
        """Capacity check after an interval (for ``attach=False``: call it from the owner's monitor)."""
        self._ensure_capacity()

    def sample(self):
        """Record one sample (device launches only; for ``attach=False``, call it from the owner's sampler)."""
        self._sample()

    def _sample(self):
        """Sampler callback: device launches only."""
        self.reducer.launch_partial()
        self.reducer.launch_finish(self.stats, self.time, self.rows, self.overflow, every=self.every,
                                   row_base=self.row_base)
        if self.profile is not None:
            p = self.profile
            launch_profile(self.sim.x, self.sim.model.particle_radius, p["region"], p["x_min"], p["x_max"], p["bins"],
                           self.heights, step_counter=self.sim.step_counter, every=self.every, row_base=self.row_base,
                           device=self.device, particle_range=self.particle_range)

    def state_arrays(self) -> dict:
        """Every device array of the recorder by name (for checkpoints: save and restore these)."""
        arrays = {"stats": self.stats, "time": self.time, "rows": self.rows, "overflow": self.overflow,
                  "meta": self.meta}
        if self.heights is not None:
            arrays["profile"] = self.heights
        return arrays

    def load_state(self, arrays: dict):
        """Restore from host or device arrays saved from :meth:`state_arrays` (grows if needed)."""
        def host(a):
            return a.numpy() if isinstance(a, wp.array) else np.asarray(a)

        meta = host(arrays["meta"]).astype(np.int32)
        require(int(meta[1]) == self.every, "every", self.every, f"{int(meta[1])} (the saved recorder's period)")
        # A flat copy would pour another layout's rows (other regions, quantities or bins) into these silently.
        require(("profile" in arrays) == (self.heights is not None), "profile", self.profile,
                "a profile exactly when the saved recorder had one")
        for name, dst in self.state_arrays().items():
            saved = tuple(host(arrays[name]).shape[1:]) if name in arrays else None
            require(saved == tuple(dst.shape[1:]), f"recorder state {name!r}", saved,
                    f"rows of shape {tuple(dst.shape[1:])} (the saved recorder's regions, quantities and bins)")
        self.row_base = int(meta[0])
        rows = int(host(arrays["time"]).shape[0])
        if rows > self.capacity:
            self._allocate(rows, old=self.state_arrays())
            if hasattr(self.sim, "_graphs"):
                self.sim._graphs.clear()
        for name, dst in self.state_arrays().items():
            src = arrays[name]
            if not isinstance(src, wp.array):
                src = wp.array(np.asarray(src), dtype=dst.dtype, device=self.device)
            wp.copy(dst, src, count=min(dst.size, src.size))
        if hasattr(self.sim, "_graphs"):
            self.sim._graphs.clear()  # row_base is a launch parameter of the captured sampler

    # ------------------------------------------------------------------ host access
    @property
    def row_count(self) -> int:
        """Samples recorded so far (one small device read)."""
        return int(self.rows.numpy()[0])

    def arrays(self) -> dict:
        """The recorded series as NumPy arrays (one copy of the buffers to the host).

        Returns:
            dict: ``time`` [s] shape [T]; ``<quantity>_<region>`` shape [T] for each quantity and
            region; with a profile, ``profile`` [m] shape [T, bins] (NaN = empty bin) and
            ``profile_x`` [m] shape [bins].

        Raises:
            CapacityError: a sample was dropped because the buffers were full.
        """
        if int(self.overflow.numpy()[0]):
            raise CapacityError(f"Recorder overflowed its {self.capacity} rows: samples were dropped; use a larger "
                                f"capacity or grow=True")
        n = self.row_count
        stats = self.stats.numpy()[:n]
        out = {"time": self.time.numpy()[:n].copy()}
        with np.errstate(divide="ignore", invalid="ignore"):
            for k, name in enumerate(self.region_names):
                s = stats[:, k, :]
                count = s[:, Q_COUNT]
                per = np.where(count > 0, count, np.nan)
                values = {
                    "count": count,
                    "mass": s[:, Q_MASS],
                    "kinetic_energy": s[:, Q_KE_TRANS] + s[:, Q_KE_ROT],
                    "kinetic_energy_translational": s[:, Q_KE_TRANS],
                    "n_ca": s[:, Q_TOUCH] / per,
                    "contacts": s[:, Q_TOUCH],
                    "contact_force": s[:, Q_FORCE] / per,
                    "bridge_number": s[:, Q_BRIDGE] / per,
                }
                for q in self.quantities:
                    out[f"{q}_{name}"] = values[q].copy()
        if self.heights is not None:
            h = self.heights.numpy()[:n].astype(np.float64)
            h[h < 0.5 * _EMPTY] = np.nan
            out["profile"] = h
            p = self.profile
            out["profile_x"] = bin_centres(p["x_min"], p["x_max"], p["bins"])
        return out

    def to_csv(self, path, *, include_profile=False):
        """Write the scalar series (one row per sample) to ``path``; the profile as extra columns if asked."""
        data = self.arrays()
        columns = [k for k, v in data.items() if k not in ("profile", "profile_x")]
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            header = list(columns)
            if include_profile and "profile" in data:
                header += [f"h_{x:.6f}" for x in data["profile_x"]]
            writer.writerow(header)
            for i in range(len(data["time"])):
                row = [repr(float(data[c][i])) for c in columns]
                if include_profile and "profile" in data:
                    row += ["" if math.isnan(v) else repr(float(v)) for v in data["profile"][i]]
                writer.writerow(row)
        return path

    def detach(self):
        """Stop recording (removes the sampler and the capacity monitor)."""
        if self.sampler is not None and self.sampler in self.sim.samplers:
            self.sim.samplers.remove(self.sampler)
            if hasattr(self.sim, "_graphs"):
                self.sim._graphs.clear()
        if self._after_interval in self.sim.monitors:
            self.sim.monitors.remove(self._after_interval)
        if hasattr(self.sim, "expect_state"):
            self.sim.expect_state(self, False)
