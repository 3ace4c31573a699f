"""VTK / ParaView export: one ``.vtu`` per frame for particles and walls, indexed by ``.pvd`` files.

Choice of format: meshio (a well-kept library; the ``vtk`` extra) writes VTK XML unstructured grids
(``.vtu``) but not poly data (``.vtp``), so each frame is a ``.vtu`` (particles as vertex cells with
point data ``radius`` [m], ``velocity`` [m/s], ``speed`` [m/s], ``contact_number``, optional
``region``; walls as triangles with cell data ``wall_id``, their vertices moved by the wall offsets).
The time series is a ParaView collection (``.pvd``, a small XML index written with
``xml.etree.ElementTree``): ``<name>.pvd`` for the particles and ``<name>_walls.pvd`` for the walls,
each ``DataSet`` carrying the frame's simulated time [s]. Both indexes are rewritten after every
frame, so an interrupted run stays readable. ``meshio`` is imported lazily.
"""

import os
import re
import warnings
import xml.etree.ElementTree as ET

import numpy as np

from . import FrameSource, frame_spheres
from .usd import wall_geometry


def write_pvd(path, entries):
    """Write a ParaView collection: ``entries`` is a list of (time [s], file relative to ``path``)."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, name in entries:
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0", file=name)
    ET.ElementTree(root).write(path, xml_declaration=True, encoding="utf-8")
    return path


def read_pvd(path):
    """Read a collection: list of (time [s], absolute file path). A file that is not a ParaView collection raises
    ValueError naming it."""
    base = os.path.dirname(os.path.abspath(path))
    valid = "a ParaView collection (.pvd: VTKFile type=\"Collection\" of DataSet timestep/file entries)"
    try:
        root = ET.parse(path).getroot()
        if root.tag != "VTKFile" or root.get("type") != "Collection":
            raise ValueError(f"its root is <{root.tag} type={root.get('type')!r}>")
        return [(float(ds.get("timestep")), os.path.join(base, ds.get("file"))) for ds in root.iter("DataSet")]
    except (ET.ParseError, UnicodeDecodeError, TypeError, ValueError) as exc:
        raise ValueError(f"path={str(path)!r} is out of range; valid: {valid} ({exc})") from None


def series_files(directory, name="particles") -> list:
    """The files of a :class:`VtkWriter` series ``name`` in ``directory`` (its two ``.pvd`` indexes and every
    particle and wall frame), sorted."""
    own = re.compile(rf"{re.escape(name)}(_walls)?(_\d{{5,}}\.vtu|\.pvd)")
    return sorted(f for f in os.listdir(directory) if own.fullmatch(f))


class VtkWriter(FrameSource):
    """Write a run as a VTK time series readable by ParaView, live from a simulator or frame by frame.

    Args:
        directory: Output folder (created). Frame files of an earlier series of the same ``name`` there are
            removed (with a warning): a shorter run would otherwise leave the longer one's last frames beside its
            own, which ParaView opens as one numbered series.
        sim: Optional :class:`warp_dem.Simulator` to record from every ``every`` steps.
        every: Frame interval [steps] when recording from ``sim``.
        grid_origin: Step count the frames count from (see :meth:`warp_dem.io.FrameSource.attach`).
        walls: Wall descriptions (``Model.walls``), default ``sim.model.walls``; empty: no wall series.
        name: File name prefix.
        regions: Regions for the ``region`` point data (see :func:`warp_dem.io.capture_frame`).
        plane_size: Edge of the square drawn for an infinite plane wall [m].
    """

    def __init__(self, directory, sim=None, *, every=None, walls=None, name="particles", regions=None,
                 plane_size=1.0, grid_origin=None):
        import meshio  # noqa: F401  (fail early if the vtk extra is missing)

        self.directory = str(directory)
        os.makedirs(self.directory, exist_ok=True)
        self.name = name
        self._remove_earlier_series()
        self.frame_count = 0
        self._entries = []
        self._wall_entries = []
        walls = walls if walls is not None else (sim.model.walls if sim is not None else [])
        self._walls = [wall_geometry(w, plane_size) for w in walls]
        if sim is not None and every is not None:
            self.attach(sim, every, regions, grid_origin)

    def _remove_earlier_series(self):
        stale = series_files(self.directory, self.name)
        for f in stale:
            os.remove(os.path.join(self.directory, f))
        frames = [f for f in stale if f.endswith(".vtu")]
        if frames:
            warnings.warn(f"VtkWriter: replaced the earlier series {self.name!r} in {self.directory} ({len(frames)} "
                          f"frame files, {frames[0]} to {frames[-1]})", stacklevel=3)

    @property
    def pvd_path(self):
        """Path of the particle collection file."""
        return os.path.join(self.directory, f"{self.name}.pvd")

    @property
    def walls_pvd_path(self):
        """Path of the wall collection file (None without walls)."""
        return os.path.join(self.directory, f"{self.name}_walls.pvd") if self._walls else None

    def add_frame(self, frame):
        """Write one frame (a dict as from :func:`warp_dem.io.capture_frame`). Returns its index."""
        import meshio

        k = self.frame_count
        t, pos, radii = frame_spheres(frame, k, self._entries[-1][0] if self._entries else None)
        n = len(pos)
        data = {"radius": radii.copy()}
        if frame.get("velocities") is not None:
            vel = np.asarray(frame["velocities"], dtype=np.float64).reshape(-1, 3)
            data["velocity"] = vel
            data["speed"] = np.linalg.norm(vel, axis=1)
        if frame.get("contact_number") is not None:
            data["contact_number"] = np.asarray(frame["contact_number"], dtype=np.int32)
        if frame.get("region") is not None:
            data["region"] = np.asarray(frame["region"], dtype=np.int32)
        cells = [("vertex", np.arange(n, dtype=np.int64).reshape(-1, 1))]
        fname = f"{self.name}_{k:05d}.vtu"
        meshio.write(os.path.join(self.directory, fname), meshio.Mesh(pos, cells, point_data=data))
        self._entries.append((t, fname))
        write_pvd(self.pvd_path, self._entries)
        if self._walls:
            offsets = frame.get("wall_offsets")
            points, tris, ids, base = [], [], [], 0
            for w, (verts, tri) in enumerate(self._walls):
                off = np.zeros(3) if offsets is None or w >= len(offsets) else np.asarray(offsets[w], dtype=np.float64)
                points.append(verts + off)
                tris.append(tri + base)
                ids.append(np.full(len(tri), w, dtype=np.int32))
                base += len(verts)
            wname = f"{self.name}_walls_{k:05d}.vtu"
            mesh = meshio.Mesh(np.concatenate(points), [("triangle", np.concatenate(tris))],
                               cell_data={"wall_id": [np.concatenate(ids)]})
            meshio.write(os.path.join(self.directory, wname), mesh)
            self._wall_entries.append((t, wname))
            write_pvd(self.walls_pvd_path, self._wall_entries)
        self.frame_count += 1
        return k

    def close(self, final_frame=True):
        """Stop recording; the files are complete after every frame. Returns the particle ``.pvd`` path.

        Args:
            final_frame: As for :meth:`warp_dem.io.usd.UsdWriter.close`: the state now as the last frame.
        """
        self.detach(final_frame=final_frame)
        if not self._entries:
            write_pvd(self.pvd_path, [])
        return self.pvd_path


def export_vtk(directory, frames, walls=(), **options):
    """Write saved frames (dicts as from :func:`warp_dem.io.capture_frame`) as a VTK time series.

    Returns:
        Path of the particle ``.pvd`` index.
    """
    writer = VtkWriter(directory, walls=list(walls), **options)
    for frame in frames:
        writer.add_frame(frame)
    return writer.close()
