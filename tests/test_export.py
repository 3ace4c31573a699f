"""USD and VTK export round trips (CPU device)."""

import math
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import warp_dem as wd
from warp_dem import metrics as M

pxr = pytest.importorskip("pxr")
meshio = pytest.importorskip("meshio")


def _gate_scene():
    rng = np.random.default_rng(7)
    # Sites 5.9 mm apart, radii 2.85-3 mm: some neighbours touch (overlaps below 5% of a radius), some not.
    g = np.arange(4) * 0.0059 + 0.005
    sites = np.stack(np.meshgrid(g, g, g[:3], indexing="ij"), -1).reshape(-1, 3)[:40]
    pos = sites + rng.uniform(-1e-5, 1e-5, size=(40, 3)) + np.array([0.0, 0.0, 0.02])
    rad = rng.uniform(0.00285, 0.003, size=40)
    b = wd.ModelBuilder()
    b.add_particles(pos, rad, wd.Material())
    wall = wd.Material(young_modulus=math.inf)
    b.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), wall, name="floor")
    verts = np.array([[0.0, 0.0, 0.01], [0.05, 0.0, 0.01], [0.05, 0.05, 0.01], [0.0, 0.05, 0.01]])
    b.add_mesh_wall(verts, [[0, 1, 2], [0, 2, 3]], wall, velocity=(1.6, 0.0, 0.0), name="gate")
    return wd.Simulator(b.finalize("cpu", precision="float64"), wd.ContactLaw(rolling=False), 5e-6, check_interval=10)


def test_usd_round_trip_live(tmp_path):
    from pxr import Usd, UsdGeom

    sim = _gate_scene()
    path = tmp_path / "run.usd"
    writer = wd.io.usd.UsdWriter(path, sim, every=20, regions=[M.Region((-1, -1, 0.03), (1, 1, 1))],
                                 primvars=("speed", "contact_number", "region"))
    sim.step(60)
    final = sim.positions()
    writer.close()
    stage = Usd.Stage.Open(str(path))
    assert open(path, "rb").read(8) == b"PXR-USDC"  # binary crate (usdc) behind the .usd extension
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Particles"))
    codes = pts.GetPointsAttr().GetTimeSamples()
    assert list(codes) == [0.0, 1.0, 2.0, 3.0]  # frames at steps 0, 20, 40, 60
    back = np.asarray(pts.GetPointsAttr().Get(3), dtype=np.float64)
    assert back.shape == (40, 3)
    np.testing.assert_allclose(back, final, atol=1e-7)  # float32 storage: ~1e-8 m at 0.07 m
    np.testing.assert_allclose(np.asarray(pts.GetWidthsAttr().Get()), 2 * sim.model.radius_host, rtol=1e-6)
    times = wd.io.usd.read_usd_points(path)["times"]
    np.testing.assert_allclose(times, [0.0, 1e-4, 2e-4, 3e-4], atol=1e-12)
    assert stage.GetTimeCodesPerSecond() == pytest.approx(1 / 1e-4)
    gate = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Walls/gate"))
    op = gate.GetOrderedXformOps()[0]
    assert list(op.GetAttr().GetTimeSamples()) == [0.0, 1.0, 2.0, 3.0]
    assert op.Get(3)[0] == pytest.approx(1.6 * 3e-4, rel=1e-9)
    assert stage.GetPrimAtPath("/World/Walls/floor").IsValid()
    cn = UsdGeom.PrimvarsAPI(pts).GetPrimvar("contact_number").Get(3)
    assert np.asarray(cn).max() > 0
    np.testing.assert_array_equal(np.asarray(cn), sim.to_model_order(sim.touch_count))
    region = np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("region").Get(3))
    np.testing.assert_array_equal(region, np.where(final[:, 2] >= 0.03, 0, -1))


def test_usd_playback_rate_follows_the_frames_taken(tmp_path):
    """Frames come at interval ends: every=15 with check_interval=10 takes them at steps 0, 20, 30, 50, 60,
    unevenly; each sits at the time code of its own time, so the file plays them at their real times."""
    from pxr import Usd, UsdGeom

    sim = _gate_scene()
    writer = wd.io.usd.UsdWriter(tmp_path / "odd.usd", sim, every=15)
    sim.step(60)
    writer.close()
    stage = Usd.Stage.Open(str(tmp_path / "odd.usd"))
    times = wd.io.usd.read_usd_points(tmp_path / "odd.usd")["times"]
    np.testing.assert_allclose(times, np.array([0, 20, 30, 50, 60]) * 5e-6, atol=1e-12)
    codes = np.array(UsdGeom.Points(stage.GetPrimAtPath("/World/Particles")).GetPointsAttr().GetTimeSamples())
    np.testing.assert_allclose(codes / stage.GetTimeCodesPerSecond(), times, rtol=1e-6, atol=1e-12)
    assert stage.GetEndTimeCode() == pytest.approx(4.0)


def test_a_second_writer_of_one_path_starts_the_file_afresh(tmp_path):
    """A writer of a path whose layer this process still holds open (an earlier writer, a second CLI run into the
    same --out) replaces its content; USD's CreateNew refused it ("A layer already exists")."""
    sim = _gate_scene()
    first = wd.io.usd.UsdWriter(tmp_path / "again.usd", sim, every=15)
    sim.step(60)
    first.close()
    second = wd.io.usd.UsdWriter(tmp_path / "again.usd", sim, every=30)  # `first` still holds the layer
    sim.step(60)
    second.close()
    times = wd.io.usd.read_usd_points(tmp_path / "again.usd")["times"]
    np.testing.assert_allclose(times, np.array([60, 90, 120]) * 5e-6, atol=1e-12)  # the second run's frames only


def test_usd_from_saved_frames(tmp_path):
    frames = [dict(time=0.1 * k, positions=np.full((5, 3), float(k)), radii=np.full(5, 0.01),
                   wall_offsets=np.zeros((0, 3))) for k in range(3)]
    path = wd.io.usd.export_usd(tmp_path / "saved.usd", frames)
    data = wd.io.usd.read_usd_points(path)
    assert len(data["positions"]) == 3
    np.testing.assert_allclose(data["positions"][2], 2.0)
    np.testing.assert_allclose(data["times"], [0.0, 0.1, 0.2])
    np.testing.assert_allclose(data["widths"], 0.02)


def test_usd_file_is_readable_at_each_checkpoint_of_a_run(tmp_path):
    """The CLI saves the USD file with each checkpoint (PeriodicCheckpoint after_save -> UsdWriter.flush), so a
    run killed later keeps the frames up to the checkpoint that --resume starts from."""
    sim = _gate_scene()
    path = tmp_path / "run.usd"
    writer = wd.io.usd.UsdWriter(path, sim, every=20)
    sim.monitors.append(wd.checkpoint.PeriodicCheckpoint(tmp_path / "ckpt.npz", 40, after_save=[writer.flush]))
    sim.step(60)  # a checkpoint at step 40, frames at 0, 20, 40 and 60 (the last after the checkpoint)
    # The file on disk while the writer is still open (the run "killed" here), read from a copy (USD would hand
    # this process the open layer for the path itself): the frames up to the checkpoint.
    copy = tmp_path / "copy.usd"
    copy.write_bytes(path.read_bytes())
    data = wd.io.usd.read_usd_points(copy)
    np.testing.assert_allclose(data["times"], [0.0, 1e-4, 2e-4], atol=1e-12)
    writer.close()
    assert len(wd.io.usd.read_usd_points(path)["times"]) == 4


def test_usd_export_names_a_frame_without_positions(tmp_path):
    with pytest.raises(ValueError, match=r"frames\[1\]=.*without positions"):
        wd.io.usd.export_usd(tmp_path / "bad.usd", [dict(positions=np.zeros((2, 3)), radii=np.ones(2)), {"x": 1}])


def test_vtk_series_round_trip(tmp_path):
    sim = _gate_scene()
    writer = wd.io.vtk.VtkWriter(tmp_path / "vtk", sim, every=30)
    sim.step(60)
    pvd = writer.close()
    entries = wd.io.vtk.read_pvd(pvd)
    assert [t for t, _ in entries] == pytest.approx([0.0, 1.5e-4, 3e-4])
    mesh = meshio.read(entries[-1][1])
    np.testing.assert_allclose(mesh.points, sim.positions(), atol=1e-12)
    np.testing.assert_allclose(mesh.point_data["radius"], sim.model.radius_host)
    np.testing.assert_allclose(mesh.point_data["velocity"], sim.velocities(), atol=1e-12)
    assert mesh.point_data["contact_number"].max() > 0
    np.testing.assert_array_equal(mesh.point_data["contact_number"], sim.to_model_order(sim.touch_count))
    walls = wd.io.vtk.read_pvd(writer.walls_pvd_path)
    wmesh = meshio.read(walls[-1][1])
    gate = wmesh.cell_data["wall_id"][0] == 1
    tri = wmesh.cells_dict["triangle"][gate]
    assert wmesh.points[tri.reshape(-1), 0].min() == pytest.approx(1.6 * 3e-4, abs=1e-12)
    root = ET.parse(pvd).getroot()
    assert root.get("type") == "Collection"


def test_a_new_vtk_series_replaces_the_earlier_one_whole(tmp_path):
    """A second, shorter export into the same folder left the first one's later frames beside its own (ParaView
    opens particles_*.vtu as one series); they are removed, with a warning, and other files are kept."""
    frames = [dict(time=0.1 * k, positions=np.full((2, 3), float(k)), radii=np.full(2, 0.01)) for k in range(3)]
    b = wd.ModelBuilder()
    b.add_particles([[0.0, 0.0, 0.01]], 0.002, wd.Material())
    b.add_plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), wd.Material(young_modulus=math.inf))
    walls = b.finalize(device="cpu").walls
    wd.io.vtk.export_vtk(tmp_path, frames, walls=walls)
    (tmp_path / "other_00000.vtu").write_text("kept")
    (tmp_path / "particles_notes.txt").write_text("kept")
    with pytest.warns(UserWarning, match=r"replaced the earlier series 'particles'.*6 frame files"):
        pvd = wd.io.vtk.export_vtk(tmp_path, frames[:1], walls=walls)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["other_00000.vtu", "particles.pvd", "particles_00000.vtu", "particles_notes.txt",
                    "particles_walls.pvd", "particles_walls_00000.vtu"]
    assert [t for t, _ in wd.io.vtk.read_pvd(pvd)] == [0.0]
    # A rerun without walls leaves no walls index listing deleted frames; a frame past 99,999 is the series' too.
    (tmp_path / "particles_123456.vtu").write_text("frame 123456")
    with pytest.warns(UserWarning, match=r"3 frame files"):
        wd.io.vtk.export_vtk(tmp_path, frames[:1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other_00000.vtu", "particles.pvd", "particles_00000.vtu",
                                                         "particles_notes.txt"]


def test_closing_a_live_writer_records_the_end_state_once(tmp_path):
    """Frames every 20 steps and a run of 50: the state at step 50 is the last frame (it was lost); a run
    that ends on a frame step does not get it twice."""
    sim = _gate_scene()
    writer = wd.io.usd.UsdWriter(tmp_path / "end.usd", sim, every=20)
    sim.step(50)
    writer.close()
    back = wd.io.usd.read_usd_points(tmp_path / "end.usd")
    np.testing.assert_allclose(back["times"], [0.0, 1e-4, 2e-4, 2.5e-4], atol=1e-12)
    np.testing.assert_allclose(back["positions"][-1], sim.positions(), atol=1e-7)
    sim = _gate_scene()
    vtk = wd.io.vtk.VtkWriter(tmp_path / "vtk", sim, every=20)
    sim.step(40)
    entries = wd.io.vtk.read_pvd(vtk.close())
    assert [t for t, _ in entries] == pytest.approx([0.0, 1e-4, 2e-4])


def test_usd_frames_must_be_later_and_of_the_same_spheres(tmp_path):
    from pxr import Usd, UsdGeom

    frame = dict(time=0.0, positions=np.zeros((3, 3)), radii=np.full(3, 0.01))
    writer = wd.io.usd.UsdWriter(tmp_path / "f.usd", walls=[])
    writer.add_frame(frame)
    for bad, match in ((dict(frame), "later than"), (dict(frame, time=float("nan")), "finite"),
                       (dict(frame, time=1.0, positions=np.zeros((2, 3)), radii=np.full(2, 0.01)), "2 spheres"),
                       (dict(frame, time=1.0, radii=np.full(3, 0.02)), "first frame")):
        with pytest.raises(ValueError, match=match):
            writer.add_frame(bad)
    writer.close()
    sim = _gate_scene()
    path = wd.io.usd.UsdWriter(tmp_path / "w.usd", sim, every=10).close()
    stage = Usd.Stage.Open(str(path))
    gate = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Walls/gate"))
    np.testing.assert_allclose(np.asarray(gate.GetExtentAttr().Get()), [[0, 0, 0.01], [0.05, 0.05, 0.01]], atol=1e-7)
    assert gate.GetDoubleSidedAttr().Get()  # walls act on both sides; a viewer culling back faces hides none


def test_usd_wall_names_keep_their_signs(tmp_path):
    """Walls named "x-" and "x+" stay two readable prims (they became "x_" and "x__1"); a repeated name gets the
    wall's index, and every wall's prim records its index and name as given."""
    from pxr import Usd

    b = wd.ModelBuilder()
    b.add_particles([[0.0, 0.0, 0.01]], 0.002, wd.Material())
    rigid = wd.Material(young_modulus=math.inf)
    for name, normal in (("x-", (1.0, 0.0, 0.0)), ("x+", (-1.0, 0.0, 0.0)), ("x-", (0.0, 0.0, 1.0))):
        b.add_plane((0.0, 0.0, 0.0), normal, rigid, name=name)
    writer = wd.io.UsdWriter(tmp_path / "walls.usd", walls=b.finalize(device="cpu").walls)
    writer.close()
    stage = Usd.Stage.Open(str(tmp_path / "walls.usd"))
    prims = {p.GetName(): p for p in stage.GetPrimAtPath("/World/Walls").GetChildren()}
    assert sorted(prims) == ["x_minus", "x_minus_2", "x_plus"]
    assert prims["x_plus"].GetCustomDataByKey("warp_dem:wall") == {"index": 1, "name": "x+"}
    assert prims["x_minus_2"].GetCustomDataByKey("warp_dem:wall") == {"index": 2, "name": "x-"}


def test_metrics_csv_refuses_uneven_columns_and_never_leaves_half_a_file(tmp_path):
    """A column longer than 'time' lost its extra values silently, a shorter one raised IndexError halfway with a
    partial metrics.csv already over the old one; an empty file read back raised IndexError."""
    from warp_dem.io.results import CSV_COLUMNS, read_csv, write_csv

    path = tmp_path / "metrics.csv"
    good = {c: np.arange(3.0) for c in CSV_COLUMNS}
    write_csv(path, good)
    before = path.read_bytes()
    for column, length in (("mass_loss", 4), ("mass_loss", 2)):
        with pytest.raises(ValueError, match=rf"^series='{column} \({length}\)'.*as long as 'time' \(3 samples\)"):
            write_csv(path, dict(good, **{column: np.ones(length)}))
        assert path.read_bytes() == before
    with pytest.raises(ValueError, match="^series=.*'time' column"):
        write_csv(path, {"mass_loss": np.ones(3)})
    back = read_csv(path)
    assert all(np.array_equal(back[c], good[c]) for c in good)
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="^path=.*empty"):
        read_csv(tmp_path / "empty.csv")


def test_readers_name_a_file_of_another_kind(tmp_path):
    """read_csv raised UnicodeDecodeError on a PNG and NumPy's reshape error on a JSON file; read_pvd raised
    ElementTree's ParseError on a USD file (and read any XML as an empty series)."""
    from warp_dem.io.results import read_csv
    from warp_dem.io.vtk import read_pvd

    (tmp_path / "figure.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    (tmp_path / "summary.json").write_text('{\n "mass_loss": 0.4,\n "flow": 1\n}\n')
    (tmp_path / "words.csv").write_text("time,mass_loss\n0.0,abc\n")
    (tmp_path / "run.usd").write_bytes(b"PXR-USDC\x00\x01")
    (tmp_path / "other.xml").write_text("<VTKFile type='UnstructuredGrid'/>")
    for name, why in (("figure.png", "not text"), ("summary.json", "line 2 has 2 values for 1 columns"),
                      ("words.csv", "could not convert")):
        with pytest.raises(ValueError, match=rf"^path=.*{name}.*metrics CSV.*{why}"):
            read_csv(tmp_path / name)
    for name in ("run.usd", "other.xml"):
        with pytest.raises(ValueError, match=rf"^path=.*{name}.*ParaView collection"):
            read_pvd(tmp_path / name)


def test_usd_reader_and_writer_refuse_bad_input_by_name(tmp_path):
    """A missing or foreign file raised pxr's errors; frame_interval 0 divided by zero and a negative one was taken;
    a file without frames read back a 0-d widths array."""
    from warp_dem.io.usd import UsdWriter, export_usd, read_usd_points

    with pytest.raises(ValueError, match="^path=.*existing USD file"):
        read_usd_points(tmp_path / "none.usd")
    (tmp_path / "junk.usd").write_text("not usd")
    with pytest.raises(ValueError, match="^path=.*a USD file"):
        read_usd_points(tmp_path / "junk.usd")
    from pxr import Usd

    Usd.Stage.CreateNew(str(tmp_path / "other.usda")).Save()
    with pytest.raises(ValueError, match="^path=.*/World/Particles"):
        read_usd_points(tmp_path / "other.usda")
    for bad in (0.0, -0.1, math.nan):
        with pytest.raises(ValueError, match="^frame_interval="):
            UsdWriter(tmp_path / "bad.usd", frame_interval=bad)
    export_usd(tmp_path / "empty.usd", [])
    assert read_usd_points(tmp_path / "empty.usd")["widths"].shape == (0,)


@pytest.mark.filterwarnings("ignore:VtkWriter. replaced the earlier series")  # each case writes afresh
@pytest.mark.filterwarnings("ignore:UsdWriter.*was not closed")  # each case's writer is dropped after its error
@pytest.mark.parametrize("writer", ["usd", "vtk"])
def test_both_writers_check_frames_alike(tmp_path, writer):
    """VTK took NaN and repeated frame times (a .pvd of timestep="nan") and raised KeyError or NumPy's broadcast
    error for a frame without radii or with too few; USD named frames[k] for some of these only."""
    from warp_dem.io.usd import UsdWriter
    from warp_dem.io.vtk import VtkWriter

    def fresh():
        return UsdWriter(tmp_path / "f.usd") if writer == "usd" else VtkWriter(tmp_path / "vtk")

    pos = np.zeros((3, 3))
    for frames, name in (([dict(time=math.nan, positions=pos, radii=0.001)], r"frames\[0\].time"),
                         ([dict(time=0.0, positions=pos, radii=0.001)] * 2, r"frames\[1\].time"),
                         ([dict(time=0.0, positions=pos)], r"frames\[0\]"),
                         ([dict(time=0.0, positions=pos, radii=[0.001, 0.002])], r"frames\[0\].radii.shape"),
                         ([dict(time=0.0, positions=np.zeros((3, 2)), radii=0.001)], r"frames\[0\].positions.shape")):
        w = fresh()
        with pytest.raises(ValueError, match=f"^{name}="):
            for frame in frames:
                w.add_frame(frame)
    with pytest.raises(ValueError, match="^every="):
        fresh().attach(_gate_scene(), 2.5)  # was taken as 2


def test_a_writer_never_closed_still_saves_its_frames(tmp_path):
    """``UsdWriter(...)`` recording a run that the script never closed left a file without particles (only
    flush/close write it): the frames are saved, with a warning, when the writer is dropped or at exit."""
    import gc

    from warp_dem.io import usd

    frames = [dict(time=0.1 * k, positions=np.full((2, 3), float(k)), radii=np.full(2, 0.01)) for k in range(3)]
    writer = usd.UsdWriter(tmp_path / "dropped.usd", walls=[])
    for frame in frames:
        writer.add_frame(frame)
    with pytest.warns(RuntimeWarning, match=r"dropped.usd'\) was not closed: its 3 frames were saved when the writer"):
        del writer
        gc.collect()
    assert len(usd.read_usd_points(tmp_path / "dropped.usd")["times"]) == 3
    kept = usd.UsdWriter(tmp_path / "exit.usd", walls=[])
    kept.add_frame(frames[0])
    with pytest.warns(RuntimeWarning, match="saved at exit"):
        usd._save_unclosed_writers()  # what atexit runs
    assert len(usd.read_usd_points(tmp_path / "exit.usd")["times"]) == 1
    closed = usd.UsdWriter(tmp_path / "closed.usd", walls=[])
    closed.add_frame(frames[0])
    closed.close()
    # A writer of the same path opened later takes the layer over: the earlier one, never closed, is not saved
    # over it (at exit it wrote its own time range and frame times into the later writer's closed file).
    abandoned = usd.UsdWriter(tmp_path / "closed.usd", walls=[])
    abandoned.add_frame(frames[0])
    later = usd.UsdWriter(tmp_path / "closed.usd", walls=[])
    for frame in frames:
        later.add_frame(frame)
    later.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        usd._save_unclosed_writers()
        del closed, abandoned
        gc.collect()
    assert len(usd.read_usd_points(tmp_path / "closed.usd")["times"]) == 3
    from pxr import Usd

    assert Usd.Stage.Open(str(tmp_path / "closed.usd")).GetEndTimeCode() == 2


def test_exit_saves_every_unclosed_writer_even_when_warnings_are_errors(tmp_path):
    """Under -W error the first writer's warning ended the exit loop: the others were left without particles."""
    from warp_dem.io import usd

    frame = dict(time=0.0, positions=np.zeros((2, 3)), radii=np.full(2, 0.01))
    writers = [usd.UsdWriter(tmp_path / f"w{k}.usd", walls=[]) for k in range(3)]
    for w in writers:
        w.add_frame(frame)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        usd._save_unclosed_writers()
    for k in range(3):
        assert len(usd.read_usd_points(tmp_path / f"w{k}.usd")["times"]) == 1


def test_a_forked_child_saves_none_of_its_parents_writers(tmp_path):
    """A raw os.fork() child that exits normally ran the exit hook and wrote its parent's unsaved file: a writer
    is saved only by the process that made it (its pid stands in for the child's here)."""
    from warp_dem.io import usd

    writer = usd.UsdWriter(tmp_path / "parent.usd", walls=[])
    writer.add_frame(dict(time=0.0, positions=np.zeros((2, 3)), radii=np.full(2, 0.01)))
    writer._pid = -1  # as the child sees it: made by another process
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        usd._save_unclosed_writers()
    assert not (tmp_path / "parent.usd").exists() or "Particles" not in (tmp_path / "parent.usd").read_bytes().decode(
        "latin-1")


def test_usd_writer_names_a_path_of_another_format():
    """``export_usd("a.txt", ...)`` raised pxr's ErrorException from SdfLayer::_CreateNew."""
    with pytest.raises(ValueError, match=r"^path='a.txt'.*\.usd or \.usdc"):
        wd.io.usd.UsdWriter("a.txt", walls=[])
