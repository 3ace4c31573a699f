"""USD export (usd-core ``pxr``): particles as UsdGeom.Points, walls as UsdGeom.Mesh, one time code per frame.

Layout of the stage (Z up, metres)::

    /World                     Xform; attribute ``warp_dem:time`` [s] time-sampled per frame
    /World/Particles           Points: points [m] (time-sampled), widths = 2 R [m], optional
                               velocities [m/s] and primvars ``speed`` [m/s], ``contact_number``,
                               ``region`` (vertex interpolation, time-sampled)
    /World/Walls/<name>        Mesh per wall (planes as a square of ``plane_size``), with an
                               ``xformOp:translate`` time-sampled from the wall offsets (the gate); <name>
                               is the wall's name with "-" and "+" as "_minus" and "_plus" and other
                               characters a prim name cannot hold as "_" (a repeated one gets "_<index>"),
                               and the prim's customData ``warp_dem:wall`` holds its index and name as given

Time code k is frame k; ``timeCodesPerSecond`` is set from the frame interval so that players show
simulated time, and the exact simulated time of each frame is the ``warp_dem:time`` sample (simulator
time; ``warp-dem drawdown`` also stores ``warp_dem:gate_open_time`` [s] in the layer's customLayerData, the
zero of its ``metrics.csv`` times). The file is written in the binary crate format (``usdc``) whatever its
extension. ``pxr`` is imported lazily.
"""

import atexit
import math
import os
import re
import warnings
import weakref

import numpy as np

from ..errors import require
from . import FrameSource, frame_spheres

PRIMVARS = ("speed", "contact_number", "region")

#: Writers with frames not yet saved: saved, with a warning, when the writer is dropped or at exit (a script that
#: never calls close() lost every frame: the file on disk is written only by flush/close).
_UNSAVED = weakref.WeakSet()


@atexit.register
def _save_unclosed_writers():
    for writer in list(_UNSAVED):
        try:
            writer._save_unclosed("at exit")
        except Exception:  # noqa: BLE001 (its warning raised, as under -W error: the other writers are still saved)
            continue


def _prim_name(name, k):
    """A USD prim name for wall ``k`` called ``name``: signs spelled out (``sleeve_x-`` and ``sleeve_x+`` stay two
    names), other characters a prim name cannot hold as "_"."""
    spelled = (name or "").replace("-", "_minus").replace("+", "_plus")
    clean = re.sub(r"[^A-Za-z0-9_]", "_", spelled)
    if not clean or clean[0].isdigit():
        clean = f"wall_{k}" if not clean else f"wall_{clean}"
    return clean


def wall_geometry(wall, plane_size=1.0):
    """(vertices [V, 3] m, triangles [T, 3]) of a WallSpec; a plane becomes a square of side ``plane_size``."""
    if wall.vertices is not None:
        return np.asarray(wall.vertices, dtype=np.float64), np.asarray(wall.triangles, dtype=np.int64)
    n = np.asarray(wall.normal, dtype=np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    s = 0.5 * float(plane_size)
    p = np.asarray(wall.point, dtype=np.float64)
    verts = np.array([p - s * u - s * v, p + s * u - s * v, p + s * u + s * v, p - s * u + s * v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


class UsdWriter(FrameSource):
    """Write a run to a binary USD file, live from a simulator or frame by frame.

    Args:
        path: Output file (``.usd`` / ``.usdc``; always crate format).
        sim: Optional :class:`warp_dem.Simulator` to record from (with ``every``); its walls are
            written. Without it pass ``walls`` and call :meth:`add_frame`.
        every: Frame interval [steps] when recording from ``sim``.
        grid_origin: Step count the frames count from (see :meth:`warp_dem.io.FrameSource.attach`).
        walls: Wall descriptions (``Model.walls``), default ``sim.model.walls``.
        primvars: Per-particle primvars to write, from ``PRIMVARS``.
        velocities: Also write the ``velocities`` attribute.
        regions: Regions for the ``region`` primvar (see :func:`warp_dem.io.capture_frame`).
        plane_size: Edge of the square drawn for an infinite plane wall [m].
        frame_interval: Seconds a time code stands for (``timeCodesPerSecond`` = 1 / it). Given, or from
            ``sim`` (``every * dt``), each frame sits at the time code of its own time, (t - t_first) /
            frame_interval, so frames that the interval ends space unevenly still play at their real rate;
            otherwise frames take consecutive codes at the frames' median spacing.

    The file is written by :meth:`flush` and :meth:`close` (a context manager closes it). Frames of a writer
    never closed are saved, with a ``RuntimeWarning``, when it is dropped or at exit, unless a later writer of
    the same path has taken its layer over.
    """

    def __init__(self, path, sim=None, *, every=None, walls=None, primvars=("speed", "contact_number"),
                 velocities=True, regions=None, plane_size=1.0, frame_interval=None, grid_origin=None):
        from pxr import Gf, Sdf, Usd, UsdGeom, Vt

        unknown = [p for p in primvars if p not in PRIMVARS]
        if unknown:
            raise ValueError(f"primvars={unknown!r} is out of range; valid: {PRIMVARS}")
        require(frame_interval is None or (isinstance(frame_interval, (int, float)) and math.isfinite(frame_interval)
                                           and frame_interval > 0), "frame_interval", frame_interval,
                "None or a finite time > 0 s")
        require(os.path.splitext(str(path))[1].lower() in (".usd", ".usdc"), "path", str(path),
                "a .usd or .usdc file (written in the binary crate format)")
        self.path = str(path)
        self.primvars = tuple(primvars)
        self.write_velocities = bool(velocities)
        self.frame_count = 0
        self._times = []
        self._codes = []
        self._frame_interval = frame_interval
        #: Scalars stored in the layer's customLayerData on save (e.g. ``"warp_dem:gate_open_time"`` [s]).
        self.metadata = {}
        self._Vt = Vt  # imported here: a save from __del__ at interpreter shutdown can import nothing
        self._pid = os.getpid()  # a forked child saves none of its parent's writers
        layer = Sdf.Layer.Find(os.path.abspath(self.path))
        if layer is not None:  # still open in this process (an earlier writer of this path): start it afresh
            for earlier in [w for w in _UNSAVED if os.path.abspath(w.path) == os.path.abspath(self.path)]:
                earlier._unsaved = False  # its frames are cleared with the layer; saving it would overwrite ours
                _UNSAVED.discard(earlier)
            layer.Clear()
        else:
            layer = Sdf.Layer.CreateNew(os.path.abspath(self.path), args={"format": "usdc"})
        self.stage = Usd.Stage.Open(layer)
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(self.stage, 1.0)
        world = UsdGeom.Xform.Define(self.stage, "/World")
        self.stage.SetDefaultPrim(world.GetPrim())
        self._time_attr = world.GetPrim().CreateAttribute("warp_dem:time", Sdf.ValueTypeNames.Double)
        self.points = UsdGeom.Points.Define(self.stage, "/World/Particles")
        api = UsdGeom.PrimvarsAPI(self.points)
        self._pv = {}
        if "speed" in self.primvars:
            self._pv["speed"] = api.CreatePrimvar("speed", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        if "contact_number" in self.primvars:
            self._pv["contact_number"] = api.CreatePrimvar("contact_number", Sdf.ValueTypeNames.IntArray,
                                                           UsdGeom.Tokens.vertex)
        if "region" in self.primvars:
            self._pv["region"] = api.CreatePrimvar("region", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex)
        self._widths = None
        self._walls = []
        walls = walls if walls is not None else (sim.model.walls if sim is not None else [])
        UsdGeom.Scope.Define(self.stage, "/World/Walls")
        used = set()
        for k, wall in enumerate(walls):
            name = _prim_name(getattr(wall, "name", ""), k)
            while name in used:
                name = f"{name}_{k}"
            used.add(name)
            verts, tris = wall_geometry(wall, plane_size)
            mesh = UsdGeom.Mesh.Define(self.stage, f"/World/Walls/{name}")
            mesh.CreatePointsAttr(verts.astype(np.float32))
            lo, hi = verts.min(axis=0), verts.max(axis=0)  # the rest pose; the translate op moves it
            mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
            mesh.CreateFaceVertexCountsAttr(np.full(len(tris), 3, dtype=np.int32))
            mesh.CreateFaceVertexIndicesAttr(tris.reshape(-1).astype(np.int32))
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            mesh.CreateDoubleSidedAttr(True)  # contacts act on both sides; some faces' winding looks outward
            mesh.GetPrim().SetCustomDataByKey("warp_dem:wall", {"index": k, "name": getattr(wall, "name", "") or ""})
            translate = mesh.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble)
            self._walls.append(translate)
        if frame_interval is None and sim is not None and every is not None:
            self._frame_interval = float(every) * sim.dt
        if sim is not None and every is not None:
            self.attach(sim, every, regions, grid_origin)

    def add_frame(self, frame):
        """Append one frame (a dict as from :func:`warp_dem.io.capture_frame`) at its time code (see
        ``frame_interval``); returns the code."""
        from pxr import Gf, Vt

        t, pos, radii = frame_spheres(frame, self.frame_count, self._times[-1] if self._times else None)
        if self._frame_interval is None:
            k = float(self.frame_count)
        else:  # the frame's own time, on a grid of frame_interval (rounded: k * every * dt / (every * dt))
            k = round((t - (self._times[0] if self._times else t)) / self._frame_interval, 6)
        pos, radii = pos.astype(np.float32), radii.astype(np.float32)
        if self._widths is None:  # widths are written once: every frame must have the first frame's spheres
            self._widths = np.ascontiguousarray(2.0 * radii)
            self.points.CreateWidthsAttr(Vt.FloatArray.FromNumpy(self._widths))
            self.points.SetWidthsInterpolation("vertex")
        elif len(pos) != len(self._widths) or not np.array_equal(2.0 * radii, self._widths):
            raise ValueError(f"frame positions/radii ({len(pos)} spheres) differ from the first frame's "
                             f"({len(self._widths)} spheres): one file holds one set of spheres")
        self.points.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pos)), k)
        lo = (pos - radii[:, None]).min(axis=0) if len(pos) else np.zeros(3)
        hi = (pos + radii[:, None]).max(axis=0) if len(pos) else np.zeros(3)
        self.points.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), k)
        vel = frame.get("velocities")
        if vel is not None:
            vel = np.asarray(vel, dtype=np.float32).reshape(-1, 3)
            if self.write_velocities:
                self.points.GetVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(vel)), k)
            if "speed" in self._pv:
                speed = np.linalg.norm(vel, axis=1).astype(np.float32)
                self._pv["speed"].Set(Vt.FloatArray.FromNumpy(speed), k)
        if "contact_number" in self._pv and frame.get("contact_number") is not None:
            cn = np.ascontiguousarray(np.asarray(frame["contact_number"], dtype=np.int32))
            self._pv["contact_number"].Set(Vt.IntArray.FromNumpy(cn), k)
        if "region" in self._pv and frame.get("region") is not None:
            rg = np.ascontiguousarray(np.asarray(frame["region"], dtype=np.int32))
            self._pv["region"].Set(Vt.IntArray.FromNumpy(rg), k)
        offsets = frame.get("wall_offsets")
        for w, op in enumerate(self._walls):
            off = np.zeros(3) if offsets is None or w >= len(offsets) else np.asarray(offsets[w], dtype=np.float64)
            op.Set(Gf.Vec3d(*map(float, off)), k)
        self._time_attr.Set(t, k)
        self._times.append(t)
        self._codes.append(k)
        self.frame_count += 1
        self._unsaved = True
        _UNSAVED.add(self)
        return k

    def _save_unclosed(self, when):
        self._unsaved = False
        _UNSAVED.discard(self)
        if os.getpid() != self._pid:
            return
        try:
            self.flush()
        except Exception as exc:  # noqa: BLE001 (at exit or in __del__ there is no caller to raise to)
            warnings.warn(f"UsdWriter({self.path!r}) was not closed and its {self.frame_count} frames could not be "
                          f"saved {when}: {exc}", RuntimeWarning, stacklevel=2)
            return
        warnings.warn(f"UsdWriter({self.path!r}) was not closed: its {self.frame_count} frames were saved {when}; "
                      "call close() (or use the writer in a with block) to record the end state too",
                      RuntimeWarning, stacklevel=2)

    def __del__(self):
        if getattr(self, "_unsaved", False):  # a flag: in a collected cycle the WeakSet has already let go
            self._save_unclosed("when the writer was dropped")

    def close(self, final_frame=True):
        """Stop recording, set the time range and save the file. Returns its path.

        Args:
            final_frame: Record the simulator's state now as the last frame, unless it already is one
                (live recording only; pass False when the state is not a whole step, e.g. after an abort).
        """
        try:
            self.detach(final_frame=final_frame)
        finally:  # the frames so far are saved even if the last one could not be taken
            path = self.flush()
        return path

    def flush(self):
        """Save the frames so far (time range included): a readable file even if the run is then killed.
        Each call rewrites the whole file. Returns its path."""
        self.stage.SetStartTimeCode(0)
        self.stage.SetEndTimeCode(self._codes[-1] if self._codes else 0)
        interval = self._frame_interval
        if interval is None and len(self._times) >= 2:
            interval = float(np.median(np.diff(self._times)))
        if interval is not None and interval > 0 and math.isfinite(interval):
            self.stage.SetTimeCodesPerSecond(1.0 / interval)
            self.stage.SetFramesPerSecond(1.0 / interval)
        times = self._Vt.DoubleArray(list(self._times))
        self.stage.GetRootLayer().customLayerData = {"warp_dem:frame_times": times,
                                                     **{k: float(v) for k, v in self.metadata.items()}}
        self.stage.GetRootLayer().Save()
        self._unsaved = False
        _UNSAVED.discard(self)
        return self.path

    save = close


def export_usd(path, frames, walls=(), **options):
    """Write saved frames (dicts as from :func:`warp_dem.io.capture_frame`) to a binary USD file.

    Args:
        path: Output file.
        frames: Iterable of frame dicts.
        walls: Wall descriptions (``Model.walls``); their motion comes from each frame's ``wall_offsets``.
        **options: Passed to :class:`UsdWriter` (primvars, velocities, plane_size, frame_interval).

    Returns:
        The path written (the frames before a bad one too, when one raises).
    """
    writer = UsdWriter(path, walls=list(walls), **options)
    try:
        for frame in frames:
            writer.add_frame(frame)
    finally:
        writer.flush()
    return writer.path


def read_usd_points(path) -> dict:
    """Read back a file written here: dict(times [T] s, positions list of [N, 3] m, widths [N] m (empty without
    frames), time_codes [T]). The points are stored in float32: a float64 run reads back to float32 rounding."""
    from pxr import Tf, Usd, UsdGeom

    require(os.path.isfile(str(path)), "path", str(path), "an existing USD file")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise ValueError(f"path={str(path)!r} is out of range; valid: a USD file ({exc})") from None
    prim = stage.GetPrimAtPath("/World/Particles")
    require(prim.IsValid(), "path", str(path), "a USD file written by warp_dem (it has no /World/Particles)")
    pts = UsdGeom.Points(prim)
    codes = pts.GetPointsAttr().GetTimeSamples()
    time_attr = stage.GetPrimAtPath("/World").GetAttribute("warp_dem:time")
    widths = pts.GetWidthsAttr().Get()
    return {
        "time_codes": np.asarray(codes, dtype=np.float64),
        "times": np.array([time_attr.Get(c) for c in codes], dtype=np.float64),
        "positions": [np.asarray(pts.GetPointsAttr().Get(c), dtype=np.float64) for c in codes],
        "widths": np.asarray(widths if widths is not None else [], dtype=np.float64).reshape(-1),
    }
