"""``warp-dem sweep`` end to end on the CPU: a tiny drawdown grid as batched worlds, summary.csv and the figure."""

import csv
import math

import matplotlib.image as mpimg
import pytest

from warp_dem import cli, sweep
from warp_dem.scenes import batch_report
from warp_dem.scenes.drawdown import PRESETS

CG = PRESETS["quick"]["coarse_graining"]

# A narrow box of ~150 coarse-grained particles per case, a short settle and a short run.
TINY = dict(particle_count=1700, upper_width=0.2, upper_depth=0.08, upper_height=0.17, slot_width=0.07,
            lower_width=0.3, lower_depth=0.12, lower_drop=0.12, gate_speed=3.0, settle_max_time=0.1,
            settle_min_time=0.05, relax_time=0.005)


def test_sweep_command_writes_one_row_per_case_and_the_figure(tmp_path, capsys, monkeypatch):
    out = tmp_path / "sweep"
    argv = ["sweep", "--model", "elb", "--surface-tension", "0.5:1.5:1", "--rolling-friction", "0.1,0.3",
            "--preset", "quick", "--end-time", "0.1", "--device", "cpu", "--batch-size", "4", "--out", str(out),
            "--no-progress"]
    for key, value in TINY.items():
        argv += ["--set", f"{key}={value}"]
    argv += ["--set", f"cache_dir={tmp_path / 'packings'}"]
    assert cli.main(argv) == 0
    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    grid = sorted((float(r["surface_tension"]), float(r["rolling_friction"])) for r in rows)
    assert grid == [(0.5, 0.1), (0.5, 0.3), (1.5, 0.1), (1.5, 0.3)]
    for r in rows:
        assert r["status"] == "ok" and r["model"] == "elb" and r["preset"] == "quick"
        assert r["world_count"] == "4"  # the four cases ran as worlds of one model
        assert int(r["particles"]) == round(1700 / CG**3)  # the count survives coarse graining
        assert 0.0 <= float(r["mass_loss"]) < 1.0
        assert 0.0 < float(r["shear_angle_deg"]) <= 90.0
        assert float(r["simulated_time_s"]) == pytest.approx(0.1, abs=1e-3)
        assert float(r["end_time"]) == 0.1
        assert math.isfinite(float(r["n_ca_all"])) and float(r["n_ca_all"]) > 1.0
        assert float(r["cohesion_strength_scaled"]) == pytest.approx(float(r["surface_tension"]) * CG)
    # Distinct parameters give distinct runs.
    assert len({r["mass_loss"] + r["shear_angle_deg"] for r in rows}) == 4
    png = out / "sweep_summary.png"
    assert png.stat().st_size > 15_000
    img = mpimg.imread(png)
    assert img.shape[0] > 400 and img.shape[1] > 400 and img[..., :3].std() > 0.05
    assert {r["fast_math"] for r in rows} == {"False"}
    # A side view per case, drawn from the final grains on record.
    from warp_dem.sweep_command import SIDE_VIEWS_DIR

    views = sorted((out / SIDE_VIEWS_DIR).glob("*.png"))
    assert [v.stem for v in views] == sorted(r["case_id"] for r in rows)
    assert mpimg.imread(views[0])[..., :3].std() > 0.05
    # Drawn in worker processes (as from 8 cases on): the same PNGs, byte for byte.
    from warp_dem.sweep_command import plot_case_side_views

    drawn_here = {v.name: v.read_bytes() for v in views}
    for v in views:
        v.unlink()
    assert plot_case_side_views(out, device="cpu", processes=2) == len(views)
    assert {v.name: v.read_bytes() for v in (out / SIDE_VIEWS_DIR).glob("*.png")} == drawn_here
    # Where no process can be started, they are drawn here instead (with a note).
    import concurrent.futures

    def no_processes(*args, **kwargs):
        raise OSError("processes are not allowed here")

    for v in views:
        v.unlink()
    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", no_processes)
    assert plot_case_side_views(out, device="cpu", processes=2) == len(views)
    assert {v.name: v.read_bytes() for v in (out / SIDE_VIEWS_DIR).glob("*.png")} == drawn_here
    assert "side views drawn in this process (OSError" in capsys.readouterr().err
    monkeypatch.undo()
    series = sweep.ResultStore(out, lock=False).load_series(rows[0]["case_id"])
    assert series["final_positions"].shape == (int(rows[0]["particles"]), 3)
    # Rerunning the same command finds every case done and runs nothing.
    capsys.readouterr()
    assert cli.main(argv) == 0
    assert "0 cases run" in capsys.readouterr().err
    # --fast-math runs the batch runner with Simulator(fast_math=True) and records it; the CPU ignores the
    # option, so here one case's row equals the default's. With the progress line on, it shows the batch's
    # building and running (every report: none held back for time).
    fast = [a if a != str(out) else str(tmp_path / "fast") for a in argv if a != "--no-progress"]
    fast[fast.index("0.5:1.5:1")] = "0.5"
    fast[fast.index("0.1,0.3")] = "0.1"
    monkeypatch.setattr(sweep, "NOTE_GAP_S", 0.0)
    monkeypatch.setattr(batch_report, "REPORT_PERIOD_S", 0.0)
    assert cli.main(fast + ["--fast-math"]) == 0
    err = capsys.readouterr().err
    for text in ("| batch 1/1 (1 world): building, ",
                 f"| batch 1/1 (1 world): {round(1700 / CG**3)} particles built, running",
                 "| batch 1/1 (1 world): 0.10 of <= 0.10 s simulated, 1/1 worlds finished, "):
        assert text in err, err
    assert "of <= 0.10 s simulated, 0/1 worlds finished" in err and "particle-steps/s" in err
    with open(tmp_path / "fast" / "summary.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    (same,) = [r for r in rows if (r["surface_tension"], r["rolling_friction"]) == (row["surface_tension"], "0.1")]
    assert row["fast_math"] == "True" and row["mass_loss"] == same["mass_loss"]
    assert row["shear_angle_deg"] == same["shear_angle_deg"]
    assert cli.main(fast + ["--fast-math", "--runner", "warp_dem.sweep:toy_runner"]) == 2
    # Resuming into a folder of the other arithmetic would mix the two in one summary: refused.
    capsys.readouterr()
    assert cli.main(fast) == 2 and "with --fast-math" in capsys.readouterr().err
    assert cli.main(argv + ["--fast-math"]) == 2 and "without --fast-math" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--set", "nonsense=1"], "override 'nonsense' is neither a DrawdownConfig field nor a runner option"),
    (["--preset", "paper,huge"], "1 of 2 cases cannot run: preset='huge' is out of range; valid: one of paper, "
                                 "quick (elb seed=0 huge)"),
    # One error refusing several cases is given once, with the cases it refuses counted.
    (["--surface-tension", "0,1,2", "--set", "settle_law=wet"],
     "3 of 3 cases cannot run: settle_law='wet' is out of range; valid: 'run' or 'hertz' (elb surface_tension=0 "
     "seed=0 quick settle_law=wet and 2 more)"),
    (["--set", "precision=float16"], "precision='float16' is out of range"),
    # An override another model uses would change nothing but the case id (and add a variant to the figure).
    (["--set", "area=paper"], "override 'area' applies to model sjkr only (got model 'elb')"),
    # A gross time step is refused up front (it used to fail every case as it built).
    (["--set", "dt=1"], "dt=1.0 is out of range; valid: <= "),
    # At the simulator's own Rayleigh limit (0.65 D T_R), not above D T_R only (7e-5 s failed every case as it built).
    (["--set", "dt=7e-5"], "dt=7e-05 is out of range; valid: <= 5.39e-05 s, 0.65 D T_R of the smallest grain"),
    (["--set", "cohesion_scaling=bond", "--model", "hertz"], "override 'cohesion_scaling' applies to model sjkr or "
                                                             "elb only (got model 'hertz')"),
])
def test_cases_the_runner_cannot_build_are_refused_before_any_runs(argv, message, tmp_path, capsys):
    """The drawdown runner checks every case first (its check_case), so a typo fails at once, in --dry-run
    too, instead of as failed rows after the other cases have run."""
    for extra in ([], ["--dry-run"]):
        out = tmp_path / f"out{len(extra)}"
        assert cli.main(["sweep", "--model", "elb", "--device", "cpu", "--out", str(out), *argv, *extra]) == 2
        assert message in capsys.readouterr().err
        assert not (out / "summary.csv").exists()


def test_a_recorded_failure_does_not_block_resuming(tmp_path, capsys):
    """check_case looks at the cases still to run: a folder whose grid holds a case recorded as failed
    resumes, and only --retry-failed checks (and refuses) that case again."""
    from warp_dem.sweep import Case, ResultStore, failure_record

    out = tmp_path / "out"
    bad = Case(model="elb", preset="quick", overrides={"nonsense": 1})
    with ResultStore(out) as store:
        store.write(failure_record(bad, ValueError("recorded earlier")))
    argv = ["sweep", "--model", "elb", "--set", "nonsense=1", "--device", "cpu", "--out", str(out), "--no-progress"]
    assert cli.main(argv + ["--dry-run"]) == 0
    assert cli.main(argv + ["--retry-failed", "--dry-run"]) == 2
    assert "override 'nonsense'" in capsys.readouterr().err


def test_end_time_and_set_end_time_exclude_each_other(tmp_path, capsys):
    argv = ["sweep", "--model", "elb", "--device", "cpu", "--out", str(tmp_path), "--dry-run", "--end-time", "2",
            "--set", "end_time=1,2"]
    assert cli.main(argv) == 2
    assert "--end-time and --set end_time exclude each other" in capsys.readouterr().err


def test_particles_is_the_set_particle_count_shorthand(tmp_path, capsys):
    """``--particles N`` (as ``warp-dem drawdown`` spells it) sets each case's particle_count, as --set does."""
    argv = ["sweep", "--model", "elb", "--surface-tension", "1", "--preset", "quick", "--device", "cpu", "--out",
            str(tmp_path), "--dry-run"]
    assert cli.main(argv + ["--particles", "300"]) == 0
    assert "quick particle_count=300" in capsys.readouterr().out
    assert cli.main(argv + ["--particles", "300", "--set", "particle_count=200"]) == 2
    assert "--particles and --set particle_count exclude each other" in capsys.readouterr().err


def test_the_figure_never_averages_cases_that_differ_beyond_seed(tmp_path):
    """Cases with the same cohesion and mu_r but another preset or --set value are curves of their own; only
    seeds are averaged (the figure's rows come from the case records, which keep each case's options)."""
    import json

    from warp_dem.sweep_command import figure_rows, sweep_curves

    (tmp_path / "cases").mkdir()
    specs = [({"slot_width": 0.12}, 0, 50.0), ({"slot_width": 0.12}, 1, 54.0), ({"slot_width": 0.16}, 0, 70.0)]
    for overrides, seed, sa in specs:
        case = sweep.Case(model="elb", surface_tension=2.0, rolling_friction=0.1, seed=seed, preset="quick",
                          overrides=overrides)
        rec = {"case_id": case.case_id, "case": case.to_dict(), "status": "ok",
               "summary": {"shear_angle_deg": sa, "angle_of_repose_deg": sa / 2, "mass_loss": sa / 100}}
        (tmp_path / "cases" / f"{case.case_id}.json").write_text(json.dumps(rec))
    curves = sweep_curves(figure_rows(tmp_path))["elb"]
    assert sorted(curves) == [("quick, slot_width=0.12", 0.1), ("quick, slot_width=0.16", 0.1)]
    assert curves[("quick, slot_width=0.12", 0.1)][1].tolist() == [52.0]  # the two seeds' mean
    assert curves[("quick, slot_width=0.16", 0.1)][1].tolist() == [70.0]
    assert curves[("quick, slot_width=0.12", 0.1)][3].tolist() == [0.52]  # mass loss, the study's first measure


def test_refusals_write_nothing_and_skipped_failures_are_named(tmp_path, capsys, monkeypatch):
    """A device this machine lacks is refused before any case runs; a sweep refused because another one is
    writing its folder draws nothing there; a recorded failure that a rerun skips is counted as such."""
    from warp_dem import sweep_command
    from warp_dem.sweep import Case, ResultStore, failure_record

    out = tmp_path / "out"
    argv = ["sweep", "--model", "elb", "--surface-tension", "1", "--preset", "quick", "--end-time", "0.05",
            "--workers", "0", "--no-progress", "--out", str(out)]
    assert cli.main(argv + ["--device", "cuda:7"]) == 2
    assert "--device 'cuda:7' is not available" in capsys.readouterr().err
    assert not out.exists() or not any(out.rglob("*.json"))
    case = Case(model="elb", surface_tension=1.0, preset="quick", overrides={"end_time": 0.05})
    drawn = []
    monkeypatch.setattr(sweep_command, "plot_sweep_summary", lambda *a, **k: drawn.append(a))
    monkeypatch.setattr(sweep_command, "plot_case_side_views", lambda *a, **k: drawn.append(a) or 0)
    with ResultStore(out) as store:
        store.write(failure_record(case, ValueError("recorded earlier")))
        assert cli.main(argv + ["--device", "cpu"]) == 2  # the folder is this store's while it is open
        assert "another sweep" in capsys.readouterr().err
        assert drawn == []  # another sweep's folder: nothing drawn into it
    assert cli.main(argv + ["--device", "cpu"]) == 1  # the recorded failure stands
    err = capsys.readouterr().err
    assert "0 cases run (0 failed), 1 already done (1 of them failed: --retry-failed runs them again)" in err


def test_settle_law_hertz_gives_every_cohesion_strength_one_packing(tmp_path, capsys):
    """--settle-law hertz settles one packing per mu_r, shared by the cohesion strengths (fewer to settle, and
    the same initial state across a calibration's cohesion axis); the default settles each case under its law."""
    import argparse

    from warp_dem.scenes.batch import case_scene
    from warp_dem.scenes.drawdown import settled_packing

    grid = ["--model", "elb", "--surface-tension", "0.5,1.5", "--rolling-friction", "0.1,0.3", "--set",
            f"cache_dir={tmp_path}"]
    argv = ["sweep", *grid, "--device", "cpu", "--dry-run", "--out", str(tmp_path / "dry")]
    keys = {}
    for law in ("hertz", None):
        assert cli.main(argv + (["--settle-law", law] if law else [])) == 0
        # The cases that option makes: the grid with the override it adds.
        parsed = sweep.add_sweep_arguments(argparse.ArgumentParser()).parse_args(
            grid + (["--set", f"settle_law={law}"] if law else []))
        keys[law] = {settled_packing(*case_scene(c)[:2], device="cpu", settle=False)[5]["key"]
                     for c in sweep.cases_from_args(parsed)}
    assert "settle_law=hertz" in capsys.readouterr().out
    assert len(keys["hertz"]) == 2 and len(keys[None]) == 4
    # "run", the default, names the same cases as leaving the option out (a resume must find them done).
    listings = []
    for extra in ([], ["--settle-law", "run"]):
        assert cli.main(argv + extra) == 0
        listings.append(capsys.readouterr().out)
    assert listings[0] == listings[1] and "settle_law=" not in listings[0]
    assert cli.main(argv + ["--settle-law", "hertz", "--set", "settle_law=run"]) == 2
    assert "--settle-law and --set settle_law exclude each other" in capsys.readouterr().err


def test_a_device_other_than_cuda0_with_local_workers_is_refused(tmp_path, capsys, monkeypatch):
    # Each local Dask worker is pinned to one GPU (CUDA_VISIBLE_DEVICES), which it sees as cuda:0: cuda:1 would
    # fail every case there. (The machine's own check is bypassed: CI has no GPU at all.)
    from warp_dem import builder

    monkeypatch.setattr(builder, "warp_device", lambda device, name="device": device)
    argv = ["sweep", "--model", "elb", "--surface-tension", "1", "--workers", "2", "--device", "cuda:1",
            "--no-progress", "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 2
    assert "--device cuda:1 with --workers 2: each local worker sees one GPU" in capsys.readouterr().err
    assert not (tmp_path / "out" / "cases").exists() or not any((tmp_path / "out" / "cases").iterdir())


def test_an_out_of_another_runner_or_that_cannot_be_made_is_refused(tmp_path, capsys):
    """An --out whose cases another runner recorded is refused (its results would count as this runner's, and the
    --fast-math guard compared against the last runner only); an --out that cannot be created is an error naming
    it, not a traceback."""
    out = tmp_path / "out"
    base = ["sweep", "--model", "elb", "--device", "cpu", "--no-progress", "--runner", "warp_dem.sweep:toy_runner"]
    assert cli.main(base + ["--out", str(out)]) == 0
    capsys.readouterr()
    assert cli.main(["sweep", "--model", "elb", "--device", "cpu", "--out", str(out), "--dry-run"]) == 2
    assert "holds the cases of runner 'warp_dem.sweep:toy_runner'" in capsys.readouterr().err
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert cli.main(base + ["--out", str(blocker / "sub")]) == 2
    assert f"--out={blocker / 'sub'}: cannot create it" in capsys.readouterr().err


def test_an_interrupted_sweep_exits_without_drawing(tmp_path, monkeypatch):
    """Ctrl-C (status 130) ends the command at once: it drew the summary figure and every side view first, at paper
    scale long enough for a second Ctrl-C to land in the plotting."""
    from warp_dem import sweep_command

    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.csv").write_text("case_id,status\n")
    drawn = []
    monkeypatch.setattr(sweep, "sweep_main", lambda args: 130)
    monkeypatch.setattr(sweep_command, "plot_sweep_summary", lambda *a, **k: drawn.append(a))
    monkeypatch.setattr(sweep_command, "plot_case_side_views", lambda *a, **k: drawn.append(a) or 0)
    assert cli.main(["sweep", "--model", "elb", "--device", "cpu", "--workers", "0", "--out", str(out)]) == 130
    assert drawn == []
    monkeypatch.setattr(sweep, "sweep_main", lambda args: 0)
    cli.main(["sweep", "--model", "elb", "--device", "cpu", "--workers", "0", "--out", str(out)])
    assert drawn  # a finished one draws


def test_a_sweep_into_another_grids_folder_says_so(tmp_path, capsys):
    """The folder's earlier cases stay in its summary and figure: the second grid is told so (it merged silently)."""
    import pathlib

    runner = f"{pathlib.Path(__file__).with_name('test_sweep.py')}:fake_runner"
    base = ["sweep", "--model", "elb", "--runner", runner, "--workers", "0", "--no-progress", "--out", str(tmp_path)]
    assert cli.main(base + ["--surface-tension", "1,2"]) == 0
    assert "another grid" not in capsys.readouterr().err
    assert cli.main(base + ["--surface-tension", "1,2"]) == 0  # the same grid again: resumed, nothing else there
    assert "another grid" not in capsys.readouterr().err
    assert cli.main(base + ["--surface-tension", "3"]) == 0
    assert "also holds 2 case(s) of another grid" in capsys.readouterr().err


def test_the_figure_shows_the_seeds_range(tmp_path):
    """Seeds averaged into one point (30.4, 52.0 and 22.2 deg plotted as 34.9) come with their range and count."""
    from warp_dem.sweep_command import plot_sweep_summary, seed_statistics

    rows = [{"status": "ok", "model": "elb", "surface_tension": 0.0, "rolling_friction": 0.2, "shear_angle_deg": sa,
             "angle_of_repose_deg": 30.0, "mass_loss": 0.5} for sa in (30.4, 52.0, 22.2)]
    rows.append(dict(rows[0], surface_tension=1.0, shear_angle_deg=60.0))
    x, means, lows, highs, seeds = seed_statistics(rows)["elb"][("", 0.2)]
    assert x.tolist() == [0.0, 1.0] and seeds.tolist() == [3, 1]
    assert means[0][0] == pytest.approx(34.8667, abs=1e-4) and (lows[0][0], highs[0][0]) == (22.2, 52.0)
    assert (lows[0][1], highs[0][1]) == (60.0, 60.0)
    assert plot_sweep_summary(tmp_path / "f.png", rows).is_file()
