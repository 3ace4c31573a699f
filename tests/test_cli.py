"""``warp-dem drawdown`` end to end on the CPU (reduced case), and its input errors."""

import csv
import json
import math
import signal

import numpy as np
import pytest

import warp_dem as wd
from warp_dem import cli
from warp_dem.io import plots, results
from warp_dem.scenes.drawdown import Drawdown

END_TIME = 0.5
STUDY_PARTICLES = 6000
CG = cli.QUICK_COARSE_GRAINING
# Quick preset (coarse graining 2.5) with 6000 study particles -> 384 particles; 0.5 s after opening.
ARGS = ["drawdown", "--preset", "quick", "--particles", str(STUDY_PARTICLES), "--end-time", str(END_TIME),
        "--device", "cpu", "--seed", "3", "--quiet", "--frame-interval", "0.05"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("drawdown")
    cache = tmp_path_factory.mktemp("cache")
    code = cli.main(ARGS + ["--out", str(out), "--cache-dir", str(cache), "--vtk"])
    assert code == 0
    return out


def test_metrics_csv_content(run_dir):
    data = results.read_csv(run_dir / "metrics.csv")
    for col in ("time", "mass_loss", "volume_loss", "deformation_index", "bulk_density_upper", "n_ca_all",
                "n_ca_upper", "n_ca_lower", "mean_contact_force_all", "kinetic_energy"):
        assert col in data, col
    with open(run_dir / "metrics_columns.csv", newline="") as f:  # every column's meaning and unit beside it
        meanings = dict(list(csv.reader(f))[1:])
    assert list(meanings) == list(data) and meanings["time"] == "time since gate opening [s]"
    t = data["time"]
    assert t[0] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(t) > 0)
    assert t[-1] == pytest.approx(END_TIME, abs=0.011)
    assert np.allclose(np.diff(t), 0.01, rtol=1e-3)  # one row per 0.01 s
    ml = data["mass_loss"]
    assert ml[0] == 0.0 and np.all((ml >= 0) & (ml <= 1))
    assert np.all(np.diff(ml) >= -1e-12)  # nothing climbs back into the upper box
    assert ml[-1] > 0.05
    assert np.all((data["volume_loss"] >= -0.05) & (data["volume_loss"] <= 1))
    assert np.all((data["deformation_index"] >= 0) & (data["deformation_index"] <= 1))
    assert data["deformation_index"][-1] > 0.1
    rho = data["bulk_density_upper"]
    assert 800 < rho[0] < 2000  # loose wet packing: solid fraction about 0.4-0.6 of 2750 kg/m^3
    assert np.all(data["n_ca_all"] >= 0) and 2.0 < data["n_ca_upper"][0] < 8.0
    assert np.all(data["bridge_number_all"] >= 0) and data["bridge_number_all"].max() > 0  # ELB: bridges beyond touch
    assert np.all(data["kinetic_energy"] >= 0) and data["kinetic_energy"].max() > 10 * data["kinetic_energy"][0]
    # Mass is conserved between the two boxes and the stream.
    assert np.all(data["mass_upper"] + data["mass_lower"] <= data["mass_upper"][0] * (1 + 1e-9))


def test_summary_content(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["particle_count"] == round(STUDY_PARTICLES / CG**3)
    assert s["steps"] == math.ceil(END_TIME / s["config"]["time_step"] - 1e-9)
    assert s["device"] == "cpu" and s["config"]["coarse_graining"] == CG
    csv_final = results.read_csv(run_dir / "metrics.csv")["mass_loss"][-1]
    assert s["mass_loss"] == pytest.approx(csv_final) and 0.05 < s["mass_loss"] < 1
    assert 20 < s["shear_angle_deg"] < 90
    # At 0.5 s the lower box holds the first layer of the heap: the AoR is defined once the heap
    # is a few diameters tall, and must then be a plausible angle.
    d_max = s["config"]["diameter_range"][1]
    assert 0 < s["heap_height_m"] < 0.15
    if s["heap_height_m"] > 3 * d_max:
        assert 0 < s["angle_of_repose_deg"] < 80
    else:
        assert s["angle_of_repose_deg"] is None or 0 < s["angle_of_repose_deg"] < 80
    assert s["flow_time_s"] is None or 0 < s["flow_time_s"] <= END_TIME  # None: still flowing at the end
    assert 0 < s["n_peak"] < 12
    assert 0.2 < s["porosity_lower"] <= 1.0
    assert s["wall_time_s"] > 0 and s["stop_reason"] in ("at_rest", "end_time")
    assert s["law"]["cohesion"] == "elb"
    assert s["law"]["cohesion_params"]["surface_tension"] == pytest.approx(1.8 * CG)  # stress scaling


def test_figures_are_images_of_the_expected_size(run_dir):
    import matplotlib.image as mpimg

    for name, kind in (("losses", "losses"), ("density_contacts", "density_contacts"),
                       ("contact_distribution", "contact_distribution"), ("side_views", "side_views"),
                       ("bridges", "bridges")):
        img = mpimg.imread(run_dir / f"{name}.png")
        w, h = plots.SIZES[kind]
        assert img.shape[:2] == (h, w), name
        assert img[..., :3].std() > 0.05, name  # not blank


def test_usd_has_every_particle(run_dir):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(run_dir / "drawdown.usd"))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Particles"))
    codes = pts.GetPointsAttr().GetTimeSamples()
    assert len(codes) >= int(END_TIME / 0.05)
    n = round(STUDY_PARTICLES / CG**3)
    for c in (codes[0], codes[-1]):
        assert len(pts.GetPointsAttr().Get(c)) == n
    assert len(pts.GetWidthsAttr().Get()) == n
    assert stage.GetPrimAtPath("/World/Walls/gate").IsValid()
    # Frames carry simulator time; the gate-opening time (metrics.csv's zero) is in the layer's data.
    t_open = stage.GetRootLayer().customLayerData["warp_dem:gate_open_time"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert t_open == pytest.approx(summary["gate_open_time_s"])
    # Frames from gate opening every 0.05 s (whole time codes) and the end state, whatever the stop time.
    times = wd.io.usd.read_usd_points(run_dir / "drawdown.usd")["times"]
    assert times[0] == pytest.approx(t_open, abs=1e-9)
    assert times[-1] == pytest.approx(t_open + summary["simulated_time_s"], abs=1e-9)
    assert all(c == round(c) for c in codes[:-1])
    vtk_times = [t for t, _ in wd.io.vtk.read_pvd(run_dir / "vtk" / "particles.pvd")]
    assert vtk_times[-1] == pytest.approx(times[-1], abs=1e-9)


def test_summary_records_the_command_as_given(run_dir):
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["command"][:3] == ["warp-dem", "drawdown", "--preset"]


def test_vtk_series_written(run_dir):
    pvd = run_dir / "vtk" / "particles.pvd"
    assert pvd.is_file()
    from warp_dem.io.vtk import read_pvd

    entries = read_pvd(pvd)
    assert len(entries) >= int(END_TIME / 0.05)


@pytest.mark.parametrize("argv, message", [
    (["drawdown", "--model", "jkr"], "invalid choice"),
    (["drawdown", "--dt", "0"], "--dt must be > 0"),
    (["drawdown", "--end-time=-1"], "--end-time must be > 0"),
    (["drawdown", "--surface-tension", "abc"], "--surface-tension must be a number"),
    (["drawdown", "--preset", "huge"], "invalid choice"),
    (["drawdown", "--coarse-graining", "0.5"], "warp-dem drawdown: error: --coarse-graining must be >= 1"),
    (["drawdown", "--contact-angle", "120"], "warp-dem drawdown: error: --contact-angle must be in [0, 90]"),
    (["drawdown", "--seed", "-1"], "--seed must be >= 0"),
    (["drawdown", "--liquid-fraction", "2"], "--liquid-fraction must be in (0, 1], got '2'"),
    (["drawdown", "--modle", "elb"], "warp-dem drawdown: error: unrecognized arguments: --modle elb"),
    ([], "required"),
])
def test_bad_arguments_exit_with_a_clear_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"warp-dem {wd.__version__}"


def test_a_negative_list_is_a_value_not_an_option(capsys):
    """argparse reads "-1,1" after an option as another option ("expected one argument"); it reaches the range
    check, which names it."""
    assert cli.main(["sweep", "--model", "elb", "--surface-tension", "-1,1", "--dry-run"]) == 2
    assert "--surface-tension='-1,1': -1 is negative; valid: >= 0" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--model", "elb", "--ced", "5e5"], "--ced applies to --model sjkr only (got --model elb)"),
    (["--model", "hertz", "--surface-tension=3"], "--surface-tension applies to --model elb only (got --model hertz)"),
    (["--model", "sjkr", "--surface-tension", "1.8"], "--surface-tension applies to --model elb only"),
    (["--resume", "DIR", "--model", "elb", "--end-time", "3"], "only --end-time, --device, --quiet may go with it "
                                                               "(got --model)"),
    (["--model", "hertz", "--surf", "3"], "--surface-tension applies to --model elb only"),  # an abbreviation
    (["--res", "DIR", "--prec", "float64"], "(got --precision)"),
    (["--model", "elb", "--sjkr-area", "paper"], "--sjkr-area applies to --model sjkr only (got --model elb)"),
    (["--model", "sjkr", "--liquid-fraction", "0.1"],
     "--liquid-fraction applies to --model elb only (got --model sjkr)"),
    (["--model", "hertz", "--contact-angle", "20", "--liq", "0.1"],
     "--contact-angle, --liquid-fraction apply to --model elb only"),
    (["--model", "hertz", "--cohesion-scaling", "bond"],
     "--cohesion-scaling applies to --model sjkr or elb only (got --model hertz)"),
    (["--particles", str(2**31)], "particle_count=2147483648 is out of range"),
])
def test_options_that_would_be_ignored_are_refused(argv, message, capsys):
    """A cohesion strength the model does not use, or a setting --resume would override with the
    checkpoint's, is an error rather than a run that silently does something else."""
    assert cli.main(["drawdown", *argv]) == 2
    assert message in capsys.readouterr().err


def test_defaults_of_the_cohesion_strengths():
    law = cli.make_law(cli.build_parser().parse_args(["drawdown"]))  # straight from the parser: defaults filled
    assert law.cohesion.strength == 1.8
    args = cli.build_parser().parse_args(["drawdown", "--model", "sjkr"])
    assert cli._check_drawdown_options(args, ["drawdown", "--model", "sjkr"]) is None
    assert cli.make_law(args).cohesion.strength == 18e5 and cli.make_law(args).cohesion.area == "intersection"
    paper = cli.build_parser().parse_args(["drawdown", "--model", "sjkr", "--sjkr-area", "paper"])
    assert cli.make_law(paper).cohesion.area == "paper"
    assert (args.ced, args.surface_tension) == (18e5, 1.8)


def test_settling_failure_is_reported_without_a_traceback(tmp_path, capsys, monkeypatch):
    """An unstable settle (e.g. a --dt the time-step check only warns about) ends with one line and exit 1."""
    import warp_dem.scenes

    def unstable(*args, **kwargs):
        raise wd.SimulationUnstable("overlap of particles 3 and 4 is 1.9 of the smaller radius", step=1700,
                                    what="overlap", hint="reduce dt")

    monkeypatch.setattr(warp_dem.scenes, "build_drawdown", unstable)
    assert cli.main(["drawdown", "--preset", "quick", "--device", "cpu", "--out", str(tmp_path), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "the packing's settling failed, before the gate opened: overlap of particles 3 and 4" in err
    assert "Hint: reduce dt" in err and "Traceback" not in err
    # Ctrl-C while settling: one line and exit 130, as the sweep's.
    monkeypatch.setattr(warp_dem.scenes, "build_drawdown", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    assert cli.main(["drawdown", "--preset", "quick", "--device", "cpu", "--out", str(tmp_path), "--quiet"]) == 130
    err = capsys.readouterr().err
    assert err.strip().endswith("warp-dem drawdown: interrupted") and "Traceback" not in err


def test_library_errors_and_warnings_name_the_option(tmp_path, capsys, monkeypatch):
    """A range error of a library parameter leads with the option that set it; the library's warnings are one
    line each (they came with the library's file, line and source line)."""
    code = cli.main(["drawdown", "--preset", "quick", "--particles", "300", "--model", "sjkr", "--ced", "1e9",
                     "--device", "cpu", "--out", str(tmp_path / "ced"), "--quiet"])
    assert code == 2
    assert "error: --ced: energy_density=1000000000.0 is out of range" in capsys.readouterr().err
    import warp_dem.scenes

    def warns(*args, **kwargs):
        import warnings

        warnings.warn("time step: dt = 4e-05 s is 32% of the Rayleigh time", stacklevel=2)
        raise ValueError("stop here")

    monkeypatch.setattr(warp_dem.scenes, "build_drawdown", warns)
    cli.main(["drawdown", "--preset", "quick", "--device", "cpu", "--out", str(tmp_path / "dt"), "--quiet"])
    err = capsys.readouterr().err
    assert "warning: time step: dt = 4e-05 s is 32% of the Rayleigh time\n" in err
    assert "UserWarning" not in err and "warnings.warn" not in err


def test_bad_device_is_reported(tmp_path, capsys):
    code = cli.main(["drawdown", "--device", "cuda:7", "--out", str(tmp_path), "--quiet"])
    assert code == 2
    assert "--device 'cuda:7' is not available" in capsys.readouterr().err


def test_inconsistent_geometry_is_reported(tmp_path, capsys):
    # Coarse graining x10 makes particles larger than the slot allows.
    code = cli.main(["drawdown", "--coarse-graining", "10", "--out", str(tmp_path), "--device", "cpu", "--quiet"])
    assert code == 2
    assert "slot_width" in capsys.readouterr().err


def snapshot_times(out):
    """The side views' snapshot times [s] a drawdown run's checkpoint records (its last one)."""
    meta = wd.Simulator.load(out / "checkpoint.npz", device="cpu").checkpoint_meta
    return [t for _, t in meta["cli"]["snapshots"]]


@pytest.fixture
def ctrl_c():
    """Python's own SIGINT handler for the test: a job started in the background (``cmd &``) inherits SIGINT
    ignored, and DeferredInterrupt then rightly leaves it ignored; these tests need a Ctrl-C to arrive."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_resume_continues_the_run_exactly(tmp_path, monkeypatch, ctrl_c, capsys):
    # Side views at 0.05, 0.1 and 0.15 s: the first run (to 0.1 s) takes the first, the resume (to 0.2 s) the one
    # at its start, which the first run's end left out, and the last; the straight run takes the same three.
    monkeypatch.setattr(cli, "SNAPSHOT_TIMES", (0.05, 0.1, 0.15))
    cache = tmp_path / "cache"
    base = ["drawdown", "--preset", "quick", "--particles", "3000", "--device", "cpu", "--quiet",
            "--cache-dir", str(cache), "--checkpoint-interval", "0.05"]
    split, straight = tmp_path / "split", tmp_path / "straight"
    assert cli.main(base + ["--end-time", "0.1", "--out", str(split)]) == 0
    assert (split / "checkpoint.npz").is_file()
    first = results.read_csv(split / "metrics.csv")
    assert first["time"][-1] == pytest.approx(0.1, abs=1e-3)
    assert cli.main(["drawdown", "--resume", str(split), "--end-time", "0.2", "--quiet"]) == 0
    resumed = results.read_csv(split / "metrics.csv")
    assert resumed["time"][-1] == pytest.approx(0.2, abs=1e-3)
    n = len(first["time"])
    assert np.array_equal(resumed["mass_upper"][:n], first["mass_upper"])
    resumed_summary = json.loads((split / "summary.json").read_text())
    assert resumed_summary["resumed"] is True
    assert resumed_summary["wall_time_total_s"] > resumed_summary["wall_time_s"] > 0  # the first run's counted too
    assert (split / "drawdown_resume.usd").is_file()
    assert snapshot_times(split) == pytest.approx([0.05, 0.1, 0.15], abs=1e-3)
    # Resuming to a time already simulated is refused; a second resume keeps the first one's frames.
    capsys.readouterr()
    assert cli.main(["drawdown", "--resume", str(split), "--end-time", "0.15", "--quiet"]) == 2
    assert f"--resume {split}: the run has already simulated" in capsys.readouterr().err  # the folder, not None
    # The checkpoint file itself names its run's folder.
    assert cli.main(["drawdown", "--resume", str(split / "checkpoint.npz"), "--end-time", "0.15", "--quiet"]) == 2
    assert f"--resume {split}: the run has already simulated" in capsys.readouterr().err
    assert cli._resume_suffix(split) == "_resume_2"
    # The same run without the break gives the same series.
    assert cli.main(base + ["--end-time", "0.2", "--out", str(straight)]) == 0
    assert snapshot_times(straight) == pytest.approx(snapshot_times(split), abs=1e-9)
    whole = results.read_csv(straight / "metrics.csv")
    for col in ("time", "mass_upper", "kinetic_energy", "n_ca_all"):
        assert np.allclose(resumed[col], whole[col], rtol=1e-6, atol=1e-12), col
    # The resumed frames continue the first run's 0.02 s grid from gate opening, without repeating its last.
    frames = [wd.io.usd.read_usd_points(p)["times"] for p in
              (split / "drawdown.usd", split / "drawdown_resume.usd", straight / "drawdown.usd")]
    np.testing.assert_allclose(np.concatenate(frames[:2]), frames[2], atol=1e-9)
    # Ctrl-C (a real SIGINT, between the kernel launches of the run's sixth check interval and the host's count
    # of its steps) stops the run at the end of its recording interval and saves a checkpoint that resumes to
    # the same series; before, the KeyboardInterrupt came right there and the checkpoint held the device's step
    # counter ahead of the host's.
    original_run = Drawdown.run

    def run_with_ctrl_c(self, *args, **kwargs):
        sim, calls = self.sim, []
        launch_interval = sim._run_interval

        def interval_then_ctrl_c(chunk):
            launch_interval(chunk)
            calls.append(chunk)
            if len(calls) == 6:
                signal.raise_signal(signal.SIGINT)
        sim._run_interval = interval_then_ctrl_c
        try:
            return original_run(self, *args, **kwargs)
        finally:
            del sim._run_interval

    cut = tmp_path / "cut"
    with monkeypatch.context() as patch:
        patch.setattr(Drawdown, "run", run_with_ctrl_c)
        assert cli.main(base + ["--end-time", "0.2", "--out", str(cut)]) == 130
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    stopped = results.read_csv(cut / "metrics.csv")
    assert 0.005 < stopped["time"][-1] < 0.1
    saved = wd.Simulator.load(cut / "checkpoint.npz", device="cpu")
    assert saved.step_count == int(saved.step_counter.numpy()[0])
    assert cli.main(["drawdown", "--resume", str(cut), "--end-time", "0.2", "--quiet"]) == 0
    again = results.read_csv(cut / "metrics.csv")
    for col in ("time", "mass_upper", "kinetic_energy", "n_ca_all"):
        assert np.allclose(again[col], whole[col], rtol=1e-6, atol=1e-12), col


def test_resume_without_checkpoint_is_reported(tmp_path, capsys):
    assert cli.main(["drawdown", "--resume", str(tmp_path), "--quiet"]) == 2
    assert "no checkpoint.npz" in capsys.readouterr().err
    # The options --resume takes, abbreviated as argparse allows, pass its check.
    assert cli.main(["drawdown", "--res", str(tmp_path), "--end", "2", "--dev", "cpu", "--qui"]) == 2
    assert "no checkpoint.npz" in capsys.readouterr().err


def test_progress_bar_text():
    import io

    stream = io.StringIO()
    bar = cli.ProgressBar("run", 2.0, stream=stream, min_interval=0.0, terminal=True)
    bar.draw(0.5, 1000, 2.0)
    text = stream.getvalue()
    assert text.startswith("\rrun [") and "0.500/2.000 s" in text and "500 steps/s" in text and "left 6s" in text


def test_progress_bar_off_a_terminal_writes_lines_at_most_every_30_s(monkeypatch):
    """Redirected to a file, the bar wrote a \\r redraw every 0.2 s into it; off a terminal it writes whole lines,
    at most one per log_interval, and its close note on a line of its own."""
    import io
    from types import SimpleNamespace

    clock = [0.0]
    monkeypatch.setattr(cli.time, "perf_counter", lambda: clock[0])
    stream = io.StringIO()  # not a terminal
    bar = cli.ProgressBar("run   ", 2.0, stream=stream)
    sim = SimpleNamespace(time=0.0, step_count=0)
    for k in range(1, 601):  # 60 s of wall, a call every 0.1 s
        clock[0] = 0.1 * k
        sim.time, sim.step_count = 0.002 * k, 20 * k
        bar(sim)
    bar.close("end_time at 1.200 s")
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue() and len(lines) == 3
    # The times shown count from the first call (0.002 s).
    assert lines[0].startswith("run    [") and "0.598/2.000 s" in lines[0] and "1.198/2.000 s" in lines[1]
    assert lines[2] == "run: end_time at 1.200 s"


def test_progress_bar_continues_across_simulators():
    """The settle bar's relaxation (a new simulator whose clock starts at 0) continues the bar."""
    import io
    from types import SimpleNamespace

    stream = io.StringIO()
    bar = cli.ProgressBar("settle", 1.0, stream=stream, min_interval=0.0, terminal=True)
    settle = SimpleNamespace(time=0.0, step_count=0)
    bar(settle)
    settle.time, settle.step_count = 0.3, 300
    bar(settle)
    relax = SimpleNamespace(time=0.0, step_count=0)
    bar(relax)
    relax.time, relax.step_count = 0.1, 100
    bar(relax)
    shown = [float(part.split("/")[0].split()[-1]) for part in stream.getvalue().split("\r")[1:]]
    assert shown == pytest.approx([0.0, 0.3, 0.3, 0.4])


@pytest.mark.parametrize("settled", [True, False])
def test_progress_bar_stage_resizes_the_bar(settled):
    """The relaxation's stage (build_drawdown calls it): after a settling that ended at rest (0.3 s of at most 1 s)
    the bar's total is 0.3 s + the relaxation's, and with a cached packing the relaxation alone, labelled so."""
    import io
    from types import SimpleNamespace

    stream = io.StringIO()
    bar = cli.ProgressBar("settle", 1.04, stream=stream, min_interval=0.0, at_most=True, terminal=True)
    if settled:
        settle = SimpleNamespace(time=0.0, step_count=0)
        bar(settle)
        settle.time, settle.step_count = 0.3, 300
        bar(settle)
        assert "0.300/<=1.040 s" in stream.getvalue().split("\r")[-1]  # a bound: the settling may end sooner
        assert "left <=" in stream.getvalue().split("\r")[-1]
    bar.stage("relax", 0.04)
    relax = SimpleNamespace(time=0.0, step_count=0)
    bar(relax)
    relax.time, relax.step_count = 0.04, 40
    bar(relax)
    last = stream.getvalue().split("\r")[-1]
    assert last.startswith("relax [") and last.count("#") == bar.width  # full at the end
    assert "<=" not in last  # the relaxation's duration is exact
    assert bar.total == pytest.approx(0.34 if settled else 0.04)


def test_progress_bar_time_left_counts_from_a_resume(monkeypatch):
    """A run resumed at 2.5 s of 3 s that took 10 s of wall for 0.1 s has about 40 s left (the pace since the
    resume, not since gate opening)."""
    import io
    from types import SimpleNamespace

    clock = [100.0]
    monkeypatch.setattr(cli.time, "perf_counter", lambda: clock[0])
    stream = io.StringIO()
    bar = cli.ProgressBar("run", 3.0, stream=stream, min_interval=0.0, terminal=True)
    sim = SimpleNamespace(time=2.5, step_count=250_000)
    bar(sim, sim_time=2.5)
    clock[0] += 10.0
    sim.time, sim.step_count = 2.6, 260_000
    bar(sim, sim_time=2.6)
    assert stream.getvalue().rsplit("\r", 1)[-1].split("left ")[1].strip() == "40s"


def test_presets_set_the_slot_width():
    """paper: the calibrated 110 mm slot (docs/validation_checks.md); quick: its own 120 mm, in the CLI and
    in sweep cases alike."""
    from warp_dem.scenes.batch import case_scene
    from warp_dem.sweep import Case

    parser = cli.build_parser()
    for preset, width in (("paper", 0.11), ("quick", 0.12)):
        args = parser.parse_args(["drawdown", "--preset", preset])
        assert cli.make_config(args).slot_width == pytest.approx(width)
        config, _, _ = case_scene(Case(model="elb", surface_tension=1.8, preset=preset))
        assert config.slot_width == pytest.approx(width)


def test_resume_keeps_the_checkpoints_geometry():
    config = cli.make_config(cli.build_parser().parse_args(["drawdown"]))
    assert cli._resumed_geometry(config, {"geometry": {"slot_width": 0.105}}).slot_width == pytest.approx(0.105)
    # A checkpoint that records no geometry predates the 110 mm default: it was built in 120 mm.
    assert cli._resumed_geometry(config, {}).slot_width == pytest.approx(0.12)


def test_a_scene_of_a_few_grains_runs_to_its_end_with_undefined_metrics(tmp_path, capsys):
    """--particles 10 at the quick preset's coarse graining leaves one grain: the run warns, finishes and writes
    its results, with the deformation index undefined (no grain over the slot) rather than an error."""
    out = tmp_path / "few"
    assert cli.main(["drawdown", "--preset", "quick", "--particles", "10", "--device", "cpu", "--quiet",
                     "--end-time", "0.05", "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "only 1 particles after coarse graining" in err
    assert "flow time -- (the upper box's mass never changed by 0.1% of it" in err  # not a flow time of 0.00 s
    series = results.read_csv(out / "metrics.csv")
    assert np.all(np.isnan(series["deformation_index"])) and np.all(series["mass_loss"] == 0.0)


def test_folders_that_cannot_be_made_are_refused_by_option(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    for option in ("--out", "--cache-dir"):
        argv = ["drawdown", "--preset", "quick", "--device", "cpu", "--quiet", "--out", str(tmp_path / "out"),
                option, str(blocker / "sub")]
        assert cli.main(argv) == 2
        assert f"cannot create {option} {blocker / 'sub'}" in capsys.readouterr().err


def test_deferred_interrupt_asks_once_then_interrupts(ctrl_c):
    import threading

    from warp_dem.interrupt import DeferredInterrupt

    told = []
    with DeferredInterrupt(log=told.append) as stop:
        assert not stop()
        signal.raise_signal(signal.SIGINT)  # the first Ctrl-C only asks the run to stop
        assert stop() and len(told) == 1
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)  # the second one interrupts at once
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    # Off the main thread (a Dask worker's, say) Python cannot install handlers: it installs none.
    seen = []
    worker = threading.Thread(target=lambda: seen.append(DeferredInterrupt().__enter__()._previous))
    worker.start()
    worker.join()
    assert seen == [{}]


def test_sigterm_is_taken_as_a_first_ctrl_c(ctrl_c):
    """``timeout`` or a scheduler's SIGTERM killed a run at once (no metrics.csv, up to a checkpoint interval
    lost): it now asks the run to stop at the next whole state, as a first Ctrl-C does; a second one interrupts."""
    from warp_dem.interrupt import DeferredInterrupt

    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    told = []
    with DeferredInterrupt(log=told.append) as stop:
        signal.raise_signal(signal.SIGTERM)
        assert stop() and told and told[0].startswith("SIGTERM received: stopping") and "Ctrl-C again" not in told[0]
        assert stop.signal == signal.SIGTERM  # warp-dem drawdown then exits 128 + 15
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_titles_too_wide_for_the_figure_are_wrapped():
    plt = plots._pyplot()
    fig, ax = plt.subplots(figsize=(4.0, 3.0), dpi=plots.DPI)
    long = ("elb, surface_tension=1.25, rolling_friction=0.3, preset=paper, seed=0: mass loss 41.2%, SA 71.3, "
            "AoR 44.0 deg")
    fig.suptitle(long)
    ax.set_title("short")
    plots.fit_titles(fig)
    renderer = fig.canvas.get_renderer()
    assert "\n" in fig._suptitle.get_text() and fig._suptitle.get_text().replace("\n", " ") == long
    assert fig._suptitle.get_window_extent(renderer).width <= fig.bbox.width
    assert ax.title.get_text() == "short"  # one that fits is left as it is
    plt.close(fig)


def test_wrapped_panel_titles_stay_inside_the_saved_figure(tmp_path, monkeypatch):
    """A panel title wrapped by fit_titles gets room from a second layout pass and is wrapped to the room about
    its centre (it ran past the top and the right edge of the PNG)."""
    plt = plots._pyplot()
    closed = []
    monkeypatch.setattr(plt, "close", closed.append)
    t = np.linspace(0.0, 1.0, 5)
    series = {k: t for k in ("time", "deformation_index", "mass_loss", "volume_loss", "loss_difference")}
    long = "elb, surface_tension=1.25, rolling_friction=0.3, preset=paper, seed=0: mass loss 41.2%, SA 71.3 " * 2
    plots.plot_losses(tmp_path / "l.png", series, title=long.strip())
    fig = closed[0]
    box = fig.axes[0].title.get_window_extent(fig.canvas.get_renderer())
    assert fig.axes[0].title.get_text().count("\n") >= 1
    assert box.y1 <= fig.bbox.height and box.x0 >= 0 and box.x1 <= fig.bbox.width
    monkeypatch.undo()
    plt.close(fig)


def test_a_reused_out_is_refused_unless_overwritten(tmp_path, capsys):
    """A fresh run into an --out of an earlier run is refused (its bridges.png, resume frames or checkpoint would
    pass for this run's); --overwrite removes them first. A finished run resumed without a later --end-time is
    refused, not rerun for zero steps."""
    out = tmp_path / "out"
    argv = ["drawdown", "--preset", "quick", "--particles", "10", "--device", "cpu", "--quiet", "--end-time", "0.02",
            "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]
    assert cli.main(argv) == 0
    capsys.readouterr()
    (out / "bridges.png").write_bytes(b"an ELB run's figure")
    (out / "drawdown_resume.usd").write_text("an earlier resume")
    for folder in ("vtk", "vtk_resume"):  # an earlier --vtk run's series, and a file of the user's in one of them
        (out / folder).mkdir()
        (out / folder / "particles_00007.vtu").write_text("a frame")
        (out / folder / "particles.pvd").write_text("its index")
    (out / "vtk" / "mine.vtu").write_text("the user's")
    assert cli.main(argv + ["--model", "hertz"]) == 2
    err = capsys.readouterr().err
    assert f"--out {out} holds the outputs of an earlier run" in err and "bridges.png" in err and "--overwrite" in err
    assert cli.main(argv + ["--model", "hertz", "--overwrite"]) == 0
    assert not (out / "bridges.png").exists() and not (out / "drawdown_resume.usd").exists()
    assert sorted(p.name for p in (out / "vtk").iterdir()) == ["mine.vtu"] and not (out / "vtk_resume").exists()
    assert "--overwrite kept 1 file(s) in" in capsys.readouterr().err
    assert (out / "checkpoint.npz").is_file() and (out / "summary.json").is_file()
    capsys.readouterr()
    assert cli.main(["drawdown", "--resume", str(out), "--quiet"]) == 2
    assert "its --end-time 0.02 s; give a later --end-time" in capsys.readouterr().err


def test_resume_of_a_checkpoint_of_another_script_is_refused(tmp_path, capsys):
    """A checkpoint written by Simulator.save (no warp-dem drawdown meta) ends with a message, not a KeyError."""
    import warp_dem as wd

    b = wd.ModelBuilder()
    b.add_particles([(0, 0, 0.1)], 0.005, wd.Material())
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5)
    sim.save(tmp_path / "checkpoint.npz", meta={"note": "library run"})
    assert cli.main(["drawdown", "--resume", str(tmp_path), "--quiet", "--device", "cpu"]) == 2
    assert "is not a warp-dem drawdown checkpoint (its meta has no args, drawdown, cli" in capsys.readouterr().err


def test_summary_arguments_are_those_the_model_used(tmp_path):
    """An SJKR run records no liquid fraction or contact angle (ELB's defaults) and the area rule it ran."""
    out = tmp_path / "sjkr"
    assert cli.main(["drawdown", "--model", "sjkr", "--preset", "quick", "--particles", "10", "--device", "cpu",
                     "--quiet", "--end-time", "0.02", "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]) == 0
    arguments = json.loads((out / "summary.json").read_text())["arguments"]
    assert "liquid_fraction" not in arguments and "contact_angle" not in arguments
    assert arguments["sjkr_area"] == "intersection" and arguments["model"] == "sjkr"
