"""Checkpoint and restart: bitwise resume (also after SIGKILL), registered recorders, refusal of bad files."""

import math
import os
import pathlib
import signal
import subprocess
import sys
import time
import warnings
import zipfile

import numpy as np
import pytest
from simtools import bitwise_equal

import warp_dem as wd
from warp_dem import checkpoint as ck
from warp_dem import metrics as M

RIGID = wd.Material(young_modulus=math.inf, friction=0.35, rolling_friction=0.1)
TESTS = os.path.dirname(os.path.abspath(__file__))


def scene(law=None, *, seed=3, device="cpu", precision="float32", lift=0.012, gate_height=0.006, **sim_kw):
    """Two worlds of 48 jittered, moving spheres on a floor, with a sliding mesh gate: every kind of state.

    World strengths differ (per-world cohesion), the gate moves (wall offsets, wall-slot history),
    particles collide and roll (springs, rolling springs, bridges, list rebuilds). ``lift`` [m]: the lowest
    layer's height above 6 mm; ``gate_height`` [m]: the gate's.
    """
    rng = np.random.default_rng(seed)
    law = law or wd.ContactLaw(rolling=True, cohesion=wd.SJKR(10e5))
    b = wd.ModelBuilder()
    mat = wd.Material(restitution=0.4, friction=0.5, rolling_friction=0.2)
    g = np.arange(4) * 0.0105 + 0.006
    sites = np.stack(np.meshgrid(g, g, g[:3], indexing="ij"), -1).reshape(-1, 3) + np.array([0, 0, lift])
    for _ in range(2):
        b.begin_world()
        pos = sites + rng.uniform(-2e-4, 2e-4, sites.shape)
        b.add_particles(pos, rng.uniform(0.0044, 0.005, len(pos)), mat, velocities=rng.normal(0, 0.3, pos.shape))
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID, name="floor")
    verts = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.05, 0.05, 0.0], [0.0, 0.05, 0.0]]) + [0, 0, gate_height]
    b.add_mesh_wall(verts, [[0, 1, 2], [0, 2, 3]], RIGID, velocity=(0.5, 0.0, 0.0), name="gate")
    sim_kw.setdefault("check_interval", 40)
    strength = [law.cohesion.strength, 0.5 * law.cohesion.strength] if law.cohesion is not None else None
    return wd.Simulator(b.finalize(device, precision), law, 1e-5, world_strength=strength,
                        bounds=((-0.1, -0.1, -0.05), (0.2, 0.2, 0.2)), **sim_kw)


PAIR_BUFFERS = ("contact_neighbor", "contact_spring", "contact_roll", "contact_bridge")


def state_of(sim) -> dict:
    """Every evolving array; pair buffers trimmed to the listed contacts (the tail is scratch left-overs)."""
    out = {k: v.numpy().copy() for k, v in sim.state_arrays().items()}
    listed = int(out["contact_count"].sum())
    for k in PAIR_BUFFERS:
        if len(out[k]) > 1:  # one-element placeholders of disabled terms stay whole
            out[k] = out[k][:listed]
    return out


def assert_same_state(a, b):
    sa, sb = state_of(a), state_of(b)
    assert set(sa) == set(sb)
    for k in sa:
        assert sa[k].shape == sb[k].shape and bitwise_equal(sa[k], sb[k]), k
    assert a.step_count == b.step_count


@pytest.mark.parametrize("law", [wd.ContactLaw(rolling=True, cohesion=wd.SJKR(10e5)),
                                 wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))],
                         ids=["sjkr", "elb"])
def test_resume_is_bitwise_identical(tmp_path, law):
    reference = scene(law)
    reference.step(1200)
    run = scene(law)
    run.step(530)  # not a multiple of check_interval: a partial interval before the save
    path = run.save(tmp_path / "run.npz", meta={"phase": "settle"}, extra={"note": np.arange(3)})
    resumed = wd.Simulator.load(path, device="cpu")
    assert resumed.step_count == 530 and resumed.time == pytest.approx(530e-5)
    assert resumed.checkpoint_meta == {"phase": "settle"}
    assert np.array_equal(resumed.checkpoint_extra["note"], np.arange(3))
    assert_same_state(run, resumed)
    resumed.step(670)
    run.step(670)
    assert run.rebuild_count > 3 and reference.contact_pairs().shape[0] > 20  # history really was exercised
    assert np.any(reference.contacts.spring.numpy() != 0)
    if law.has_bridges:
        assert reference.bridges_formed > 0
    # Byte for byte (signed zeros too), no tolerance: the same device, the same inputs, the same kernels.
    assert_same_state(reference, resumed)
    assert_same_state(reference, run)  # saving does not perturb the run
    assert bitwise_equal(reference.wall_offsets(), resumed.wall_offsets())


def test_load_state_into_existing_simulator_and_scene_mismatch(tmp_path):
    run = scene()
    run.step(200)
    path = run.save(tmp_path / "a.npz")
    run.step(300)
    other = scene()
    other.load_state(path)
    other.step(300)
    assert_same_state(run, other)
    # A scene with another particle count is refused with the counts.
    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0.1), (0.05, 0, 0.1)], 0.005, wd.Material())
    small = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(rolling=True, cohesion=wd.SJKR(10e5)), 1e-5)
    with pytest.raises(wd.CheckpointError, match="96 particles, this simulator has 2"):
        small.load_state(path)
    with pytest.raises(wd.CheckpointError, match="law"):
        scene(wd.ContactLaw(rolling=False)).load_state(path)


class Counter:
    """A minimal registered object: a device array, restored in place."""

    def __init__(self):
        import warp as wp

        self.data = wp.array(np.arange(4, dtype=np.float32), device="cpu")

    def state_arrays(self):
        return {"data": self.data}


def test_registered_recorder_and_objects_resume_bitwise(tmp_path):
    def recorder(sim):
        return M.Recorder(sim, every=20, capacity=4, regions={"low": M.Region((-1, -1, -1), (1, 1, 0.02))})

    reference = scene()
    rec_ref = recorder(reference)
    reference.step(800)
    run = scene()
    rec = recorder(run)
    counter = Counter()
    counter.data.assign(np.array([1, 2, 3, 4], dtype=np.float32))
    run.register_state("recorder", rec)
    run.register_state("counter", counter)
    run.step(400)
    path = run.save(tmp_path / "r.npz")
    resumed = wd.Simulator.load(path)
    rec2 = recorder(resumed)
    resumed.register_state("recorder", rec2)  # restores the saved rows
    counter2 = Counter()
    resumed.register_state("counter", counter2)
    assert np.array_equal(counter2.data.numpy(), [1, 2, 3, 4])
    resumed.step(400)
    a, b = rec_ref.arrays(), rec2.arrays()
    assert len(a["time"]) == 40
    for k in a:
        assert bitwise_equal(a[k], b[k]), k


def test_recorder_rows_left_out_of_a_checkpoint_are_said(tmp_path):
    """An attached Recorder not given to register_state is not saved (a restart lost its rows, silently): save
    warns; a loaded simulator whose saved recorder state nothing claims warns at its first step, once."""
    run = scene()
    loose = M.Recorder(run, every=20, capacity=4)
    run.step(40)
    with pytest.warns(UserWarning, match=r"1 object\(s\) \(Recorder\) whose state belongs in checkpoints not given"):
        run.save(tmp_path / "loose.npz")
    loose.detach()  # no longer recording: nothing is expected of it
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run.save(tmp_path / "detached.npz")
    kept = scene()
    kept.register_state("recorder", M.Recorder(kept, every=20, capacity=4))
    kept.step(40)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        path = kept.save(tmp_path / "kept.npz")
        wd.Simulator.load(path).step(0)  # nothing stepped yet: no word
    resumed = wd.Simulator.load(path)
    with pytest.warns(UserWarning, match=r"holds the state of \['recorder'\].*nothing has claimed"):
        resumed.step(20)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resumed.step(20)  # said once


def test_bad_files_are_refused_with_a_clear_message(tmp_path):
    sim = scene()
    sim.step(40)
    path = sim.save(tmp_path / "good.npz")
    raw = open(path, "rb").read()
    # Truncated (a crash while copying the file elsewhere, a full disk).
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(wd.CheckpointError, match="truncated or corrupt"):
        wd.Simulator.load(tmp_path / "cut.npz")
    # One flipped byte in the middle of an array's data (not in the padding of a .npy header, which no
    # reader looks at): the zip CRC or the checksum catches it.
    member = zipfile.ZipFile(path).getinfo("state/x.npy")
    data_start = member.header_offset + 30 + len(member.filename) + len(member.extra)
    flipped = bytearray(raw)
    flipped[data_start + member.compress_size // 2] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    with pytest.raises(wd.CheckpointError, match="corrupt|checksum|manifest"):
        wd.Simulator.load(tmp_path / "flip.npz")
    # Another format version, a foreign npz, a missing file.
    header, arrays = ck.read(path)
    header["version"] = 99
    _write(tmp_path / "v99.npz", header, arrays)
    with pytest.raises(wd.CheckpointError, match="format version 99"):
        wd.Simulator.load(tmp_path / "v99.npz")
    # Version 1 (bridge states 0 and 1 only, which mean the same in version 2) still loads.
    header["version"] = 1
    _write(tmp_path / "v1.npz", header, arrays)
    assert bitwise_equal(wd.Simulator.load(tmp_path / "v1.npz").positions(), wd.Simulator.load(path).positions())
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(wd.CheckpointError, match="not a warp_dem checkpoint"):
        wd.Simulator.load(tmp_path / "foreign.npz")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        wd.Simulator.load(tmp_path / "missing.npz")
    # Arrays consistent with the manifest and checksum but not with the particle count.
    header, arrays = ck.read(path)
    arrays["state/x"] = arrays["state/x"][:-1]
    header["manifest"]["state/x"][1][0] -= 1
    header["checksum"] = ck._checksum(arrays)
    _write(tmp_path / "short.npz", header, arrays)
    with pytest.raises(wd.CheckpointError, match="holds 95 particles, the header says 96"):
        wd.Simulator.load(tmp_path / "short.npz")
    with pytest.raises(ValueError, match="overrides"):
        wd.Simulator.load(path, colour="red")
    with pytest.raises(ValueError, match="path="):
        sim.save(tmp_path / "no_such_dir" / "x.npz")
    with pytest.raises(ValueError, match="path=.*not a directory"):
        sim.save(tmp_path)
    with pytest.raises(ValueError, match="failure_checkpoint=.*not a directory"):
        wd.Simulator(sim.model, sim.law, sim.dt, failure_checkpoint=tmp_path)
    # An extra that NumPy would pickle (read() refuses pickles) is refused before it replaces a good file.
    before = pathlib.Path(path).read_bytes()
    with pytest.raises(ValueError, match=r"^extra\['note'\]=.*no Python objects"):
        sim.save(path, extra={"note": {"a": 1}})
    assert pathlib.Path(path).read_bytes() == before


def _write(path, header, arrays):
    import json

    out = dict(arrays)
    out["__meta__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(path, **out)


def test_write_is_atomic(tmp_path, monkeypatch):
    sim = scene()
    path = sim.save(tmp_path / "c.npz")
    before = open(path, "rb").read()
    sim.step(40)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", crash)
    with pytest.raises(OSError, match="disk full"):
        sim.save(path)
    assert open(path, "rb").read() == before  # the old checkpoint is untouched
    assert os.listdir(tmp_path) == ["c.npz"]  # no temporary file left behind


def test_periodic_checkpoint_monitor(tmp_path):
    sim = scene()
    sim.monitors.append(ck.PeriodicCheckpoint(str(tmp_path / "c{step:06d}.npz"), every=100,
                                              meta=lambda s: {"t": s.time}))
    sim.step(320)
    assert sorted(os.listdir(tmp_path)) == ["c000120.npz", "c000200.npz", "c000320.npz"]
    assert wd.Simulator.load(tmp_path / "c000200.npz").checkpoint_meta["t"] == pytest.approx(200e-5)


_CHILD = """
import sys
import warp as wp
wp.config.kernel_cache_dir = sys.argv[2]
wp.config.quiet = True
wp.init()
sys.path.insert(0, sys.argv[3])
import test_checkpoint as t
from warp_dem.checkpoint import PeriodicCheckpoint
sim = t.scene()
saver = PeriodicCheckpoint(sys.argv[1], every=200)
sim.monitors.append(saver)
while sim.step_count < 100000:
    sim.step(40)
    if saver.last_step == sim.step_count:
        print("saved", sim.step_count, flush=True)
"""


def test_killed_run_resumes_bitwise(tmp_path):
    """A run killed with SIGKILL while it checkpoints every 200 steps resumes to the uninterrupted result."""
    import warp as wp

    path = tmp_path / "live.npz"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    child = subprocess.Popen([sys.executable, str(script), str(path), wp.config.kernel_cache_dir, TESTS],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    deadline = time.time() + 120
    try:
        for line in child.stdout:
            if line.startswith("saved") and int(line.split()[1]) >= 800:
                break
            assert time.time() < deadline, "child made no progress"
        os.kill(child.pid, signal.SIGKILL)  # mid-run: it is stepping (and maybe writing) right now
    finally:
        child.kill()
        child.wait()
    assert child.returncode == -signal.SIGKILL
    # A kill during a write can leave only an orphan "live.npz.tmp<pid>"; live.npz is always whole.
    resumed = wd.Simulator.load(path)
    total = 2000
    assert 800 <= resumed.step_count < total
    resumed.step(total - resumed.step_count)
    reference = scene()
    reference.step(total)
    assert_same_state(reference, resumed)


@pytest.mark.parametrize("mode", ["particle", "contact"])
def test_resume_lists_the_particles_now_at_walls(tmp_path, mode):
    """The wall passes run over a list of the particles at a wall, built after every rebuild; a loaded state
    must rebuild it (the spheres of the settling box start in the air and moving, so the list made at
    construction from the model's initial positions names other particles than the one at the save)."""
    from test_determinism import settling_box

    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    run = wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode=mode)
    fresh = wd.Simulator(settling_box(), law, dt=1.5e-5, force_mode=mode)
    run.step(700)
    marks = run.contacts.wall_mark.numpy()
    assert np.sum(marks != fresh.contacts.wall_mark.numpy()) > 10
    path = run.save(tmp_path / "walls.npz")
    resumed = wd.Simulator.load(path, device="cpu")
    assert np.array_equal(resumed.contacts.wall_mark.numpy(), marks)
    for sim in (run, resumed):
        sim.step(60)
    assert_same_state(run, resumed)


def test_loading_with_another_dt_keeps_the_simulated_time(tmp_path):
    """A state saved at t = 2e-3 s (200 steps of 1e-5 s) loaded with dt = 5e-6 s is at 400 steps of the new
    dt: its time stays 2e-3 s, and 200 more steps reach 3e-3 s (exact: the step count is renumbered)."""
    sim = scene()
    sim.step(200)
    path = sim.save(tmp_path / "run.npz")
    half = wd.Simulator.load(path, dt=5e-6)
    assert half.step_count == 400 and half.time == pytest.approx(2e-3, rel=1e-12)
    assert int(half.step_counter.numpy()[0]) == 400
    half.step(200)
    assert half.time == pytest.approx(3e-3, rel=1e-12)
    with pytest.raises(ValueError, match=r"dt=3e-06.*divides the saved time"):
        wd.Simulator.load(path, dt=3e-6)  # 2e-3 / 3e-6 = 666.7 steps
    with warnings.catch_warnings():  # refused before the simulator is built: it warned about the time step first
        warnings.simplefilter("error")  # (2.3e-5 s is above this scene's recommended 1.4e-5 s)
        with pytest.raises(ValueError, match=r"dt=2.3e-05.*divides the saved time"):
            wd.Simulator.load(path, dt=2.3e-5)
    # A long run's state: 600,001 steps; 1.3e-5 s would put it 0.23 of a step off (the tolerance is absolute).
    long_run = ck.save(sim, tmp_path / "long.npz", step_count=600_001)
    with pytest.raises(ValueError, match="divides the saved time"):
        wd.Simulator.load(long_run, dt=1.3e-5)


@pytest.mark.parametrize("every", [True, 0, 2.5, "100"])
def test_periodic_checkpoint_interval_must_be_a_whole_number_of_steps(tmp_path, every):
    with pytest.raises(ValueError, match="every"):
        ck.PeriodicCheckpoint(tmp_path / "c.npz", every)


def test_periodic_checkpoint_takes_numpy_step_counts(tmp_path):
    assert ck.PeriodicCheckpoint(tmp_path / "c.npz", np.int64(200)).every == 200


def test_loading_with_more_wall_slots_keeps_each_particles_wall_history(tmp_path):
    """``Simulator.load(path, wall_slots=W)`` lays the saved wall slots out W a particle (each particle keeps its
    slots, padded with free ones): the run goes on as the uninterrupted one, bitwise (free slots add nothing). It
    used to copy the N x 6 array into the front of the N x W one, moving slots onto other particles. Fewer slots
    than a particle holds are refused, naming wall_slots and the least that fits."""
    reference = scene()
    reference.step(2400)
    run = scene()
    run.step(1800)  # five particles at walls by then
    path = run.save(tmp_path / "w.npz")
    saved = run.contacts.wall_slots
    wider = wd.Simulator.load(path, wall_slots=saved + 2)
    assert wider.contacts.wall_slots == saved + 2
    walls = wider.contacts.wall_wall.numpy().reshape(-1, saved + 2)
    assert np.array_equal(walls[:, :saved], run.contacts.wall_wall.numpy().reshape(-1, saved))
    assert (walls[:, saved:] == -1).all() and (walls >= 0).any()  # the scene has wall contacts to move
    wider.step(600)
    assert bitwise_equal(wider.positions(), reference.positions())
    assert bitwise_equal(wider.angular_velocities(), reference.angular_velocities())
    header, arrays = ck.read(path)  # a particle at both walls (floor 0 and gate 1) cannot fit one slot
    arrays["state/contact_wall_wall"].reshape(-1, saved)[0, :2] = [0, 1]
    header["checksum"] = ck._checksum(arrays)
    _write(tmp_path / "two.npz", header, arrays)
    with pytest.raises(wd.CheckpointError, match="wall_slots=1 is out of range.*wall_slots >= 2"):
        wd.Simulator.load(tmp_path / "two.npz", wall_slots=1)
    # load_state into a simulator of other slot counts lays them out as well.
    other = scene(wall_slots=saved + 1)
    other.load_state(path)
    other.step(600)
    assert bitwise_equal(other.positions(), reference.positions())


def test_load_state_refuses_other_worlds_and_materials(tmp_path):
    """Same particle count, radii, law and dt but another world count or other materials is another scene (the
    per-world arrays were half copied, the materials never compared)."""
    run = scene()
    run.step(40)
    path = run.save(tmp_path / "a.npz")
    header, arrays = ck.read(path)
    one_world = scene()
    one_world.model.world_count = 1  # what a model of the same particles in one world reports
    with pytest.raises(wd.CheckpointError, match="2 worlds, this simulator has 1"):
        one_world.load_state(path)
    header["materials"][0]["friction"] = 0.1
    header["checksum"] = ck._checksum(arrays)
    _write(tmp_path / "mat.npz", header, arrays)
    with pytest.raises(wd.CheckpointError, match="materials"):
        scene().load_state(tmp_path / "mat.npz")


def test_a_world_strength_override_of_load_is_kept(tmp_path):
    """``Simulator.load(path, world_strength=...)`` runs with the given strengths (the saved ones overwrote them)."""
    run = scene()
    run.step(40)
    path = run.save(tmp_path / "s.npz")
    loaded = wd.Simulator.load(path, world_strength=[2e6, 2e6])
    assert np.array_equal(loaded.world_strength.numpy(), [2e6, 2e6])
    assert np.array_equal(wd.Simulator.load(path).world_strength.numpy(), run.world_strength.numpy())


class HostCounter(Counter):
    def __init__(self, host):
        super().__init__()
        self.host = host

    def host_state(self):
        return self.host


def test_header_values_name_their_source(tmp_path):
    """NumPy scalars in a registered object's host_state (or in meta) are stored as numbers; a value JSON cannot
    hold names the object (it was blamed on meta=None); a plain .npy file is no checkpoint."""
    sim = scene()
    sim.register_state("counter", HostCounter({"count": np.int64(5), "rate": np.float32(0.5)}))
    path = sim.save(tmp_path / "h.npz", meta={"n": np.int32(3)})
    header, _ = ck.read(path)
    assert header["objects"]["counter"]["host"] == {"count": 5, "rate": 0.5} and header["user"] == {"n": 3}
    sim.register_state("bad", HostCounter({"when": object()}))
    with pytest.raises(ValueError, match="host_state\\(\\) of registered object 'bad'"):
        sim.save(tmp_path / "bad.npz")
    np.save(tmp_path / "plain.npy", np.zeros(3))
    with pytest.raises(wd.CheckpointError, match="not a warp_dem checkpoint"):
        wd.Simulator.load(tmp_path / "plain.npy")


@pytest.mark.parametrize("law", [wd.ContactLaw(), wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(1.8))],
                         ids=["no_rolling_no_bridges", "rolling_bridges"])
def test_one_particle_one_wall_slot_reloads_with_more_slots(tmp_path, law):
    """With N * wall_slots = 1 a real wall array has the length of a placeholder (a term the law does not use):
    the re-layout tells them apart by the simulator's arrays, not by the saved length."""
    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0.0049)], 0.005, wd.Material())
    b.add_plane((0, 0, 0), (0, 0, 1), RIGID)
    sim = wd.Simulator(b.finalize("cpu"), law, 1e-6, wall_slots=1)
    sim.step(20)
    path = sim.save(tmp_path / "one.npz")
    wider = wd.Simulator.load(path, wall_slots=3)
    assert wider.contacts.wall_wall.numpy().tolist() == [0, -1, -1]
    other = wd.Simulator(sim.model, law, 1e-6, wall_slots=2)
    other.load_state(path)
    assert other.contacts.wall_wall.numpy().tolist() == [0, -1]


def test_the_search_stage_width_is_kept(tmp_path):
    """A checkpoint reloads with the run's search_stage_width, which changes no bit of the lists, only the work a
    rebuild takes."""
    for width in (24, 0):
        run = scene(search_stage_width=width)
        run.step(200)
        resumed = wd.Simulator.load(run.save(tmp_path / f"run{width}.npz"), device="cpu")
        assert resumed.search_stage_width == width and resumed._search_stage()[0] == width
    default = wd.Simulator.load(scene().save(tmp_path / "default.npz"), device="cpu")
    assert default.search_stage_width == wd.simulator.SEARCH_STAGE_WIDTH == 24
