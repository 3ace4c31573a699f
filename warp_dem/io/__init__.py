"""Export of runs: USD (``warp_dem.io.usd``, needs usd-core) and VTK/ParaView (``warp_dem.io.vtk``, needs meshio).

Both writers take frames: host snapshots of a run made by :func:`capture_frame` (positions,
radii, velocities, contact numbers, wall offsets), either live from a simulator every given number of
steps (a host copy per frame, never per step) or from frames saved earlier. ``pxr`` and ``meshio``
are imported only when a writer is used, so ``import warp_dem.io`` stays light. :func:`atomic_write`
writes a result file whole or not at all (sweep records, benchmark tables).
"""

import math
import os
import pathlib
import uuid

import numpy as np


def atomic_write(path, data):
    """Write ``data`` (str or bytes) to ``path`` [str or pathlib.Path] through a temporary file in the same
    directory and ``os.replace``.

    Readers see either the old file or the complete new one, never a partial write.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with open(tmp, "xb") as f:  # permissions from the umask, unlike tempfile.mkstemp's 0600
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


FRAME_KEYS = ("time", "positions", "radii", "velocities", "contact_number", "wall_offsets", "region")


def frame_spheres(frame, k, previous_time=None):
    """The time [s], positions [N, 3] [m] and radii [N] [m] (float64) of frame ``k``, checked for the writers: the
    keys there, the shapes, and a finite time later than ``previous_time`` (frames at one time would share a time
    code, or a ParaView time step). ``ValueError`` naming ``frames[k]`` otherwise."""
    from ..errors import checked_points, checked_radii, require

    missing = [key for key in ("positions", "radii") if key not in frame]
    require(not missing, f"frames[{k}]", f"a frame without {', '.join(missing)}",
            "dicts with positions [N, 3] and radii [N] (see warp_dem.io.capture_frame)")
    t = float(frame.get("time", k))
    require(math.isfinite(t) and (previous_time is None or t > previous_time), f"frames[{k}].time", t,
            f"finite and later than the previous frame's {previous_time!r} s")
    pos = checked_points(frame["positions"], f"frames[{k}].positions")
    return t, pos, checked_radii(frame["radii"], len(pos), f"frames[{k}].radii")


def capture_frame(sim, regions=None) -> dict:
    """Host snapshot of a simulator for export.

    Args:
        sim: :class:`warp_dem.Simulator`.
        regions: Optional sequence of :class:`warp_dem.metrics.Region`; each particle gets the index
            of the first region holding its centre (-1: none) as ``region``.

    Returns:
        dict: ``time`` [s]; ``positions`` [m] [N, 3]; ``radii`` [m] [N]; ``velocities`` [m/s] [N, 3];
        ``contact_number`` [N] int32 (touching contacts); ``wall_offsets`` [m] [W, 3]; ``region`` [N]
        int32 (only with ``regions``).
    """
    frame = {
        "time": float(sim.time),
        "positions": sim.positions(),
        "radii": np.asarray(sim.model.radius_host, dtype=np.float64),
        "velocities": sim.velocities(),
        "contact_number": sim.to_model_order(sim.touch_count).astype(np.int32),
        "wall_offsets": sim.wall_offsets(),
    }
    if regions is not None:
        frame["region"] = region_ids(frame["positions"], regions, sim.model.precision)
    return frame


def region_ids(positions, regions, precision="float64") -> np.ndarray:
    """Index of the first region holding each centre (-1 if none), int32 [N]; ``precision``: the simulation's
    (see :meth:`warp_dem.metrics.Region.contains`)."""
    from ..metrics.regions import as_region

    ids = np.full(len(positions), -1, dtype=np.int32)
    for k, reg in reversed(list(enumerate(regions))):
        ids[as_region(reg).contains(positions, precision)] = k
    return ids


class FrameSource:
    """Common live-recording logic: take a frame every ``every`` steps from a simulator's monitors.

    The simulator calls its monitors after each interval of ``check_interval`` steps (and at the end of
    every ``step()`` call), so a frame is taken at the first interval end at or after each multiple of
    ``every`` steps: exact when ``every`` is a multiple of ``check_interval`` and the steps run in
    multiples of it; otherwise the frames are unevenly spaced, and each keeps its own time.
    """

    def attach(self, sim, every, regions=None, grid_origin=None):
        """Record a frame now and then every ``every`` steps of ``sim`` (host copy per frame).

        Args:
            grid_origin: Step count [steps] the frames count from: frames at ``grid_origin + k * every``.
                Past it (a resumed run, counting from its gate opening), the first frame is the next grid
                step after now: the run being continued has the state now as its last frame. Default: now.
        """
        from ..errors import is_whole, require

        require(is_whole(every) and int(every) >= 1, "every", every, "a whole number >= 1 step")
        self._sim = sim
        self._every = int(every)
        self._regions = regions
        self._last_step = None
        origin = sim.step_count if grid_origin is None else int(grid_origin)
        behind = sim.step_count - origin
        self._next_step = origin + (behind // self._every + 1) * self._every if behind > 0 else origin
        self._monitor(sim)
        sim.monitors.append(self._monitor)
        return self

    def detach(self, final_frame=False):
        """Stop recording from the simulator; with ``final_frame``, first record its state now unless the
        last frame already is of this step (a run rarely ends on a multiple of ``every``)."""
        sim = getattr(self, "_sim", None)
        try:
            if sim is not None and final_frame and sim.step_count != self._last_step:
                self._take(sim)
        finally:  # a failed capture still stops the recording
            if sim is not None and self._monitor in sim.monitors:
                sim.monitors.remove(self._monitor)
            self._sim = None

    def _monitor(self, sim):
        if sim.step_count >= self._next_step:
            self._take(sim)
            while self._next_step <= sim.step_count:
                self._next_step += self._every

    def _take(self, sim):
        self.add_frame(capture_frame(sim, self._regions))
        self._last_step = sim.step_count

    def add_frame(self, frame):  # pragma: no cover - implemented by writers
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self.close(final_frame=exc_type is None)  # after an exception the state may be between launches
        return False

    def close(self, final_frame=True):  # pragma: no cover - implemented by writers
        raise NotImplementedError


_LAZY = {"usd": None, "vtk": None, "UsdWriter": "usd", "export_usd": "usd", "read_usd_points": "usd",
         "VtkWriter": "vtk", "export_vtk": "vtk", "read_pvd": "vtk", "write_pvd": "vtk"}


def __getattr__(name):
    # ``warp_dem.io.usd`` / ``.vtk`` and their writers load on first use (pxr, meshio stay unimported).
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f"{__name__}.{_LAZY[name] or name}")
        return module if _LAZY[name] is None else getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["FRAME_KEYS", "FrameSource", "UsdWriter", "VtkWriter", "atomic_write", "capture_frame", "export_usd",
           "export_vtk", "read_pvd", "read_usd_points", "region_ids", "write_pvd"]
