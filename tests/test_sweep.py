"""Case grids, the runner wrapper, the result store and the serial sweep (no Dask needed)."""

import argparse
import csv
import json
import math
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

import warp_dem as wd
from warp_dem import sweep
from warp_dem.sweep import Case, ResultStore, execute_batch, expand_grid, make_batches, parse_values, run_serial

HERE = pathlib.Path(__file__).resolve()


# ------------------------------------------------------------------------------------------ grid parsing
def test_range_includes_stop_within_tolerance():
    assert parse_values("0:2:0.25", "ced") == [0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0]
    values = parse_values("0:1:0.1", "ced")
    assert len(values) == 11 and values[3] == 0.3 and values[-1] == 1.0  # 3 * 0.1 rounds to 0.3
    assert parse_values("0:0.95:0.1", "ced")[-1] == 0.9
    assert parse_values("1e5:2e6:5e5", "ced") == [1e5, 6e5, 1.1e6, 1.6e6]
    assert parse_values("2:0:-1", "x") == [2.0, 1.0, 0.0]
    # Ranges that land on zero in floating point: 0.3 - 3 x 0.1 is -5.6e-17, which was refused as negative
    # (and 1.1e-16 turned rolling resistance on for mu_r "0").
    assert parse_values("0.3:0:-0.1", "x") == [0.3, 0.2, 0.1, 0.0]
    assert parse_values("0.9:0:-0.3", "x") == [0.9, 0.6, 0.3, 0.0]
    assert parse_values("-0.3:0.3:0.1", "x")[3] == 0.0
    assert parse_values("1e-12:2:1", "x") == [1e-12, 1.0, 2.0]  # a start given is kept, however small


def test_lists_single_values_and_kinds():
    assert parse_values("0.1,0.2,0.3", "surface_tension") == [0.1, 0.2, 0.3]
    assert parse_values(" 0.5 ", "x") == [0.5]
    assert parse_values("1,1,2", "x") == [1.0, 2.0]  # duplicates removed, order kept
    assert parse_values("0:4:2", "seed", kind=int) == [0, 2, 4]
    assert parse_values("3,1", "seed", kind=int) == [3, 1]
    assert parse_values("1,2", "n", kind="auto") == [1, 2]
    assert parse_values("1,2.5", "n", kind="auto") == [1.0, 2.5]
    assert parse_values("fast,slow", "mode", kind="auto") == ["fast", "slow"]
    assert parse_values("True,false", "use_cache", kind="auto") == [True, False]
    assert parse_values("none", "rupture_cap", kind="auto") == [None]


@pytest.mark.parametrize("text, match", [
    ("", "empty"), ("abc", "not a number"), ("0:1", "three parts"), ("0:1:0", "must not be 0"),
    ("1:0:0.1", "cannot be reached"), ("0:1e6:1e-3", "expands to"), ("0.1,,0.2", "empty item"),
    ("nan", "not finite"), ("0:inf:1", "not finite"), ("0:1e308:1e-308", "expands to"), ("0:1:5e-324", "expands to"),
])
def test_bad_values_name_the_option(text, match):
    with pytest.raises(ValueError, match=match) as err:
        parse_values(text, "surface_tension")
    assert "--surface-tension" in str(err.value)


def test_int_kind_rejects_fractions():
    with pytest.raises(ValueError, match="--seed.*not an integer"):
        parse_values("0.5", "seed", kind=int)


# ------------------------------------------------------------------------------------------ cases
def test_case_id_is_stable_and_canonical():
    a = Case(model="SJKR", ced=1e5, seed=0, preset="quick")
    assert a.canonical_json() == '{"ced":100000.0,"model":"sjkr","preset":"quick","seed":0}'
    assert a.case_id.startswith("sjkr-") and len(a.case_id) == 21
    assert a.case_id == Case(model="sjkr", ced=100000, seed=0.0).case_id  # int/float spellings agree
    b = Case(model="elb", surface_tension=0.1, overrides={"b": 1, "a": "x"})
    assert b.case_id == Case(model="elb", surface_tension=0.1, overrides=(("a", "x"), ("b", 1))).case_id
    assert b.case_id != Case(model="elb", surface_tension=0.1, overrides={"b": 2, "a": "x"}).case_id
    assert Case.from_dict(json.loads(json.dumps(b.to_dict()))) == b
    assert hash(b) == hash(Case.from_dict(b.to_dict()))
    assert b.get("a") == "x" and b.get("ced", 7.0) == 7.0 and b.get("seed") == 0
    # An override spelled 3 by one grid and 3.0 by another (--set gate_speed=3 vs 3,4.5) is one case.
    assert Case(model="elb", overrides={"gate_speed": 3}).case_id == Case(model="elb",
                                                                          overrides={"gate_speed": 3.0}).case_id


def test_yes_no_overrides_are_read_strictly():
    from warp_dem.scenes.batch import case_scene

    _, law, _ = case_scene(Case(model="elb", overrides={"viscous": "false", "friction_includes_cohesion": 1}))
    assert law.cohesion.viscous is False and law.friction_includes_cohesion is True
    for word in ("no", "off", "n", 2):
        with pytest.raises(ValueError, match="viscous"):  # bool("no") read True before
            case_scene(Case(model="elb", overrides={"viscous": word}))


def test_a_strength_for_another_model_is_refused():
    """Case(model="sjkr", surface_tension=2.0) ran SJKR at its default CED and listed ST 2.0 in summary.csv."""
    from warp_dem.scenes.batch import case_scene

    for case, name in ((Case(model="sjkr", surface_tension=2.0), "surface_tension"), (Case(model="hertz", ced=5e5),
                       "ced"), (Case(model="elb", ced=5e5), "ced")):
        with pytest.raises(ValueError, match=f"^{name}=.* applies to model"):
            case_scene(case)


def test_sjkr_case_above_the_bound_is_refused_before_it_runs():
    from warp_dem.health import sjkr_strength_limit
    from warp_dem.scenes.batch import case_scene

    # The study's grains (3e8 Pa) allow 3.3e7 J/m^3 against the walls of their own modulus; the probe of the
    # case check gives the simulator's bound for the scene: its smallest grain on a wall of the wall material.
    config, law, _ = case_scene(Case(model="sjkr", ced=20e5, preset="quick"))  # the study's largest: accepted
    b = wd.ModelBuilder()
    b.add_particle((0, 0, 0.01), 0.5 * config.diameter_range[0], config.particle_material())
    b.add_plane((0, 0, 0), (0, 0, 1), config.wall_material())
    limit = sjkr_strength_limit(b.finalize("cpu"), "intersection")[0]
    with pytest.raises(ValueError, match=re.escape(f"ced=50000000.0 is out of range; valid: < {limit:.4g} J/m^3")):
        case_scene(Case(model="sjkr", ced=5e7, preset="quick"))
    case_scene(Case(model="sjkr", ced=5e7, preset="quick", overrides={"wall_cohesion": False,
                                                                      "young_modulus": 1e9}))


def test_drawdown_rows_say_which_defaults_ran():
    from warp_dem.scenes.batch import CASE_DEFAULTS, case_values_used

    assert case_values_used(Case(model="elb")) == {"rolling_friction_used": CASE_DEFAULTS["rolling_friction"],
                                                   "surface_tension_used": CASE_DEFAULTS["surface_tension"]}
    assert case_values_used(Case(model="sjkr", ced=1e5, rolling_friction=0.1)) == {"rolling_friction_used": 0.1,
                                                                                  "ced_used": 1e5}


@pytest.mark.parametrize("kwargs, match", [
    ({"model": "dmt"}, "model"), ({"ced": -1.0}, "ced"), ({"surface_tension": float("nan")}, "surface_tension"),
    ({"seed": -1}, "seed"), ({"seed": 1.5}, "seed"), ({"preset": ""}, "preset"),
    ({"overrides": {"ced": 1.0}}, "clashes"), ({"overrides": {"x": [1, 2]}}, "must be a str"),
])
def test_bad_cases_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Case(**kwargs)


def test_grid_is_a_product_without_irrelevant_duplicates():
    cases = expand_grid(models=["hertz", "sjkr", "elb"], ced=[0.0, 1e5], surface_tension=[0.05, 0.1, 0.2],
                        rolling_friction=[0.0, 0.1], seeds=[0, 1], overrides={"steps": [100, 200]})
    # hertz ignores ced and ST; sjkr ignores ST; elb ignores ced.
    assert len(cases) == (1 + 2 + 3) * 2 * 2 * 2
    assert len({c.case_id for c in cases}) == len(cases)
    assert all(c.ced is None for c in cases if c.model != "sjkr")
    assert all(c.surface_tension is None for c in cases if c.model != "elb")
    assert cases[0].model == "hertz" and cases[-1].model == "elb"
    assert expand_grid() == [Case()]


def test_batches_hold_one_model_and_preset():
    cases = expand_grid(models=["sjkr", "elb"], ced=[1.0, 2.0, 3.0], surface_tension=[1.0, 2.0],
                        presets=["tiny", "quick"])
    batches = make_batches(cases, 2)
    assert sum(len(b) for b in batches) == len(cases)
    assert all(len(b) <= 2 and len({(c.model, c.preset) for c in b}) == 1 for b in batches)
    with pytest.raises(ValueError, match="batch_size"):
        make_batches(cases, 0)
    # Resuming cuts the same batches from the whole sweep, only without the finished ones.
    done = {c.case_id for c in batches[0] + batches[2]}
    todo = [c for c in cases if c.case_id not in done]
    assert sweep.plan_batches(cases + cases[:3], todo, 2) == batches[1:2] + batches[3:]


# ------------------------------------------------------------------------------------------ runners
def fake_runner(cases, device):
    """Cheap deterministic results; ``fail`` overrides: "case" -> that case fails, "batch" -> the call raises."""
    if len(cases) > 1 and any(c.get("fail") == "batch" for c in cases):
        raise RuntimeError("the batch as a whole failed")
    out = []
    for c in cases:
        if c.get("fail") in ("case", "batch"):
            out.append(wd.SimulationUnstable("boom", step=7, what="non_finite", hint="smaller dt"))
        else:
            out.append({"value": 0.5 * c.seed, "device": device, "label": c.label(),
                        "series": {"t": np.arange(3.0)}, "curve": [1.0, 2.0 * c.seed]})
    return out


def wrong_count_runner(cases, device):
    return [{"value": 1.0}] * (len(cases) + 1)


def test_resolve_runner():
    assert sweep.resolve_runner("warp_dem.sweep:toy_runner") is sweep.toy_runner
    fn = sweep.resolve_runner(f"{HERE}:fake_runner")
    assert fn.__name__ == "fake_runner"
    assert sweep.resolve_runner(fake_runner) is fake_runner
    for bad, match in [("nocolon", "module:function"), ("warp_dem.sweep:nope", "no callable"),
                       ("no_such_module_xyz:f", "cannot import"), ("/no/such/file.py:f", "cannot import")]:
        with pytest.raises(ValueError, match=match) as err:
            sweep.resolve_runner(bad)
        assert "--runner" in str(err.value)


def test_runner_files_load_once_under_a_reentrant_lock(tmp_path):
    """Sweeps of one process may resolve runner files at once (a lock keeps a half-loaded module from being
    used), and a runner file may itself resolve another while it loads (the lock is re-entrant)."""
    import threading

    (tmp_path / "inner.py").write_text("def run(cases, device):\n    return []\n")
    (tmp_path / "outer.py").write_text(
        "from warp_dem import sweep\n"
        f"inner = sweep.resolve_runner({str(tmp_path / 'inner.py')!r} + ':run')\n"
        "def run(cases, device):\n    return inner(cases, device)\n")
    found = []
    threads = [threading.Thread(target=lambda: found.append(sweep.resolve_runner(f"{tmp_path / 'outer.py'}:run")),
                                daemon=True)  # a deadlock fails the test instead of hanging the run
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=20)
    assert len(found) == 4 and len({id(f) for f in found}) == 1  # no deadlock; one module for all


def test_execute_batch_records_failures_and_falls_back_to_single_cases():
    cases = [Case(seed=1), Case(seed=2, overrides={"fail": "case"}), Case(seed=3)]
    recs = execute_batch(fake_runner, cases, "cpu")
    assert [r["status"] for r in recs] == ["ok", "failed", "ok"]
    assert recs[0]["summary"]["value"] == 0.5 and recs[0]["summary"]["device"] == "cpu"
    assert set(recs[0]["series"]) == {"t", "curve"} and recs[0]["batch_size"] == 3
    assert recs[1]["error"] == "SimulationUnstable: boom Hint: smaller dt"
    assert recs[1]["summary"]["error_what"] == "non_finite" and recs[1]["summary"]["error_step"] == 7
    # The runner raises for the batch: each case is run alone, only the culprit fails.
    cases[1] = Case(seed=2, overrides={"fail": "batch"})
    recs = execute_batch(fake_runner, cases, "cpu")
    assert [r["status"] for r in recs] == ["ok", "failed", "ok"]
    assert all(r["batch_size"] == 1 for r in recs)
    recs = execute_batch(wrong_count_runner, cases[:1], "cpu")
    assert recs[0]["status"] == "failed" and "2 results for 1 cases" in recs[0]["error"]


def world_failing_runner(cases, device, calls=[]):  # noqa: B006 - the calls made, for the test to read
    """As a batched runner whose batch stops when one world goes unstable: it names that case (``failed_cases``)."""
    calls.append([c.seed for c in cases])
    bad = [i for i, c in enumerate(cases) if c.get("fail") == "world"]
    if bad and len(cases) > 1:
        exc = wd.SimulationUnstable("world blew up", step=9, what="overlap", world=bad[0])
        exc.failed_cases = bad
        raise exc
    return fake_runner(cases, device)


def test_a_world_that_fails_is_recorded_and_the_others_rerun_as_one_batch():
    """One unstable world no longer sends every case of its batch to run alone (a 64-world batch became 64 jobs)."""
    calls = world_failing_runner.__defaults__[0]
    calls.clear()
    cases = [Case(seed=1), Case(seed=2, overrides={"fail": "world"}), Case(seed=3), Case(seed=4)]
    recs = execute_batch(world_failing_runner, cases, "cpu")
    assert [r["status"] for r in recs] == ["ok", "failed", "ok", "ok"]
    assert calls == [[1, 2, 3, 4], [1, 3, 4]]  # the others together, the culprit not again
    assert [r["batch_size"] for r in recs] == [3, 4, 3, 3]
    assert recs[1]["error"].startswith("SimulationUnstable: world blew up")


def test_the_drawdown_runner_names_the_world_that_fails(monkeypatch):
    """ST 1e6 collapses its packing while the batch settles (a cohesive settling): its case is recorded as failed
    and the two others finish together as a batch of two."""
    import warnings

    from warp_dem.scenes.batch import drawdown_runner

    cases = [Case(model="elb", surface_tension=st, preset="quick", overrides={"particle_count": 300,
                                                                           "end_time": 0.05})
             for st in (0.5, 1.0, 1e6)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", wd.PlausibilityWarning)
        recs = execute_batch(drawdown_runner, cases, "cpu")
    assert [r["status"] for r in recs] == ["ok", "ok", "failed"]
    assert [r["summary"].get("world_count") for r in recs[:2]] == [2, 2]
    assert "SimulationUnstable" in recs[2]["error"]


def test_a_failing_group_keeps_the_results_of_the_groups_before_it(monkeypatch):
    """The drawdown runner runs each group of cases (mu_r = 0 turns rolling off: a law structure of its own) as
    one batch. A group's unstable world gets its exception and that group's other cases run again together, a
    lone world's instability (world -1) is its own, and a group that fails otherwise runs its cases one at a
    time; the groups already finished are not run again. (Batches faked: seed 1 marks the failing runs.)"""
    import types

    import warp_dem.scenes.batch as sb

    runs = []

    def fake_build(configs, laws, **_):
        key = [(c.rolling_friction, c.seed) for c in configs]

        def run(**_):
            runs.append(key)
            if key == [(0.0, 0), (0.0, 1)]:  # world 1 blows up
                raise wd.SimulationUnstable("world blew up", what="overlap", world=1)
            if key == [(0.2, 2), (0.3, 2)]:  # both worlds named (a shared packing that failed to settle)
                exc = wd.SimulationUnstable("settling blew up", what="overlap")
                exc.failed_worlds = [0, 1]
                raise exc
            if key == [(0.0, 1)]:  # alone: the simulator names no world
                raise wd.SimulationUnstable("lone world blew up", what="overlap")
            if (0.6, 1) in key:
                raise RuntimeError("out of memory")
            return [types.SimpleNamespace(world=k) for k in range(len(configs))]

        sim = types.SimpleNamespace(rebuild_count=0, force_mode="particle", fast_math=False)
        return types.SimpleNamespace(run=run, laws=laws, sim=sim, model=None)

    monkeypatch.setattr(sb, "build_drawdown_batch", fake_build)
    monkeypatch.setattr(sb, "_result_dict", lambda res, law, config, *_: {"mu_r": config.rolling_friction})
    fields = dict(model="elb", surface_tension=0.5, preset="quick")
    grid = ((0.1, 0), (0.3, 0), (0.0, 0), (0.0, 1))
    out = sb.drawdown_runner([Case(rolling_friction=mu, seed=k, **fields) for mu, k in grid], "cpu")
    assert runs == [[(0.1, 0), (0.3, 0)], [(0.0, 0), (0.0, 1)], [(0.0, 0)]]  # world 1's partner again, alone
    assert [o["mu_r"] for o in out[:3]] == [0.1, 0.3, 0.0]
    assert isinstance(out[3], wd.SimulationUnstable) and "world blew up" in str(out[3])
    runs.clear()
    grid = ((0.0, 1), (0.5, 0), (0.6, 1))
    out = sb.drawdown_runner([Case(rolling_friction=mu, seed=k, **fields) for mu, k in grid], "cpu")
    assert runs == [[(0.0, 1)], [(0.5, 0), (0.6, 1)], [(0.5, 0)], [(0.6, 1)]]  # groups in the order first met
    assert isinstance(out[0], wd.SimulationUnstable) and "lone world" in str(out[0])
    assert out[1]["mu_r"] == 0.5 and isinstance(out[2], RuntimeError)
    runs.clear()
    out = sb.drawdown_runner([Case(rolling_friction=mu, seed=2, **fields) for mu in (0.2, 0.3)], "cpu")
    assert runs == [[(0.2, 2), (0.3, 2)]]  # every world named: none runs again
    assert all(isinstance(o, wd.SimulationUnstable) for o in out)


def test_a_packing_its_own_cohesion_collapsed_names_the_settling():
    """ST 1e4 settled under itself overlaps its walls past the initial-overlap limit: the refusal's hint (a packing
    with a gap) cannot help a packing the library settled, so the error names the settling law."""
    import warnings

    from warp_dem.scenes.batch import drawdown_runner

    case = Case(model="elb", surface_tension=1e4, preset="quick", overrides={"particle_count": 300, "end_time": 0.05})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", wd.PlausibilityWarning)
        rec = execute_batch(drawdown_runner, [case], "cpu")[0]
    assert rec["status"] == "failed" and "initial packing" in rec["error"]
    assert "settle_law='hertz'" in rec["error"]


def reporting_runner(cases, device, report=None):
    """Reports two lines on its batch (None: it was not given a report)."""
    if report is not None:
        report(f"batch of {len(cases)}: half done")
        report(f"batch of {len(cases)}: all done")
    return [{"value": float(c.seed), "reported": report is not None} for c in cases]


def test_execute_batch_passes_report_only_to_runners_that_take_it():
    lines = []
    recs = execute_batch(reporting_runner, [Case(seed=1), Case(seed=2)], "cpu", lines.append)
    assert lines == ["batch of 2: half done", "batch of 2: all done"]
    assert all(r["summary"]["reported"] is True for r in recs)
    recs = execute_batch(reporting_runner, [Case(seed=1)], "cpu")  # no report: the runner's default
    assert recs[0]["summary"]["reported"] is False
    recs = execute_batch(fake_runner, [Case(seed=1)], "cpu", lines.append)  # a runner without the keyword
    assert recs[0]["status"] == "ok" and len(lines) == 2
    assert sweep.takes_report(lambda cases, device, *, report: None)
    assert not sweep.takes_report(lambda cases, device, **options: None)  # it may pass them on to a strict call
    assert not sweep.takes_report(lambda cases, device, *report: None)
    assert not sweep.takes_report(fake_runner)

    def broken(text):
        raise BrokenPipeError("stderr went away")

    recs = execute_batch(reporting_runner, [Case(seed=1), Case(seed=2)], "cpu", broken)
    assert [r["status"] for r in recs] == ["ok", "ok"] and recs[0]["batch_size"] == 2  # progress never fails cases


class _Terminal:
    """A stderr stand-in that says it is a terminal."""

    def __init__(self):
        self.text = ""

    def isatty(self):
        return True

    def write(self, text):
        self.text += text

    def flush(self):
        pass


def test_progress_line_shows_runner_reports_until_dropped(monkeypatch):
    terminal = _Terminal()
    bar = sweep.Progress(3, stream=terminal)
    bar.running = 3
    monkeypatch.setattr(sweep.shutil, "get_terminal_size", lambda *a: os.terminal_size((200, 20)))
    bar.note("batch 1/1 (3 worlds): 0.50 of <= 3.00 s simulated")
    assert bar.line().endswith(", left ~--:-- | batch 1/1 (3 worlds): 0.50 of <= 3.00 s simulated")
    assert terminal.text.endswith(bar.line())
    bar.note("on the other worker", source="task-2")
    assert bar.line().count(" | ") == 2
    bar.drop()
    bar.drop("never reported")  # nothing to forget: no error
    assert bar.line().endswith("| on the other worker")
    bar.drop("task-2")
    assert "|" not in bar.line()
    # On a narrow terminal the counts shrink so that the report stays in view, and the line is cut to one
    # row, so that the carriage return overwrites all of it.
    monkeypatch.setattr(sweep.shutil, "get_terminal_size", lambda *a: os.terminal_size((80, 20)))
    bar.note("batch 1/1 (3 worlds): 0.50 of <= 3.00 s simulated, 1/3 worlds finished")
    bar.show(force=True)  # notes within 0.2 s of the last line wait for the next
    row = terminal.text.rsplit("\r", 1)[-1]
    assert row.startswith("\033[Ksweep 0/3, 0 failed, 00:00 | batch 1/1 (3 worlds): 0.50 of <= 3.00 s simulated")
    assert len(row) == len("\033[K") + 79
    bar.note("x" * 200)
    bar.show(force=True)
    assert len(terminal.text.rsplit("\r", 1)[-1]) == len("\033[K") + 79
    monkeypatch.setattr(sweep.shutil, "get_terminal_size", lambda *a: os.terminal_size((10, 20)))
    bar.note("two\nrows\x1b[2J")  # a report's control characters become spaces
    assert bar.details[None] == "two rows [2J"
    bar.show(force=True)
    assert len(terminal.text.rsplit("\r", 1)[-1]) == len("\033[K") + 9
    bar.close()
    printed = terminal.text
    bar.note("a report still in flight")  # after the final line: ignored, nothing printed
    bar.show(force=True)
    assert terminal.text == printed and "in flight" not in bar.line()


def test_serial_sweep_shows_runner_reports(tmp_path, capsys, monkeypatch):
    """In a log (stderr not a terminal) a report-only change prints at most every NOTE_GAP_S."""
    monkeypatch.setattr(sweep, "NOTE_GAP_S", 0.0)
    run_serial([Case(seed=s) for s in range(2)], tmp_path, reporting_runner, batch_size=2)
    err = capsys.readouterr().err
    assert "| batch of 2: half done" in err and "| batch of 2: all done" in err
    assert err.strip().splitlines()[-1].startswith("sweep: 2/2 done") and "|" not in err.strip().splitlines()[-1]
    monkeypatch.setattr(sweep, "NOTE_GAP_S", 3600.0)
    run_serial([Case(seed=s) for s in range(2, 4)], tmp_path / "b", reporting_runner, batch_size=2)
    assert "half done" not in capsys.readouterr().err


def test_batch_reporter_paces_its_reports(monkeypatch):
    """At most one report per REPORT_PERIOD_S of wall time, except when a world finishes; the rate counts
    the steps since the gate opened."""
    from types import SimpleNamespace

    from warp_dem.scenes import batch_report

    monkeypatch.setattr(batch_report, "REPORT_PERIOD_S", 2.0)
    now = [100.0]
    lines = []
    reporter = batch_report.BatchReporter(lines.append, "batch 1/1 (2 worlds)", 2, clock=lambda: now[0])
    sim = SimpleNamespace(time=0.01, step_count=100)
    reporter.building(sim)
    now[0] += 1.0
    reporter.building(sim)  # within 2 s: held back
    assert lines == ["batch 1/1 (2 worlds): building, 0.010 s of settling/relaxation simulated"]
    reporter.build_log("settling 2 packing(s) of 2000 particles as worlds of one model ...")  # at once
    assert lines[-1] == "batch 1/1 (2 worlds): building: settling 2 packing(s) of 2000 particles as worlds of " \
        "one model ..."
    del lines[1:]
    batch = SimpleNamespace(sim=sim, gate_open_time=None, model=SimpleNamespace(particle_count=1000),
                            configs=[SimpleNamespace(end_time=2.0), SimpleNamespace(end_time=3.0)])
    reporter.start(batch)
    assert lines[-1] == "batch 1/1 (2 worlds): 1,000 particles built, running"
    reporter.running(sim)  # the gate is not open yet: nothing
    assert len(lines) == 2
    batch.gate_open_time = 0.01
    reporter.running(sim)  # the run's first report: no rate yet
    assert lines[-1] == "batch 1/1 (2 worlds): 0.00 of <= 3.00 s simulated, 0/2 worlds finished"
    sim.time, sim.step_count = 0.51, 50_100
    now[0] += 1.0
    reporter.running(sim)
    assert len(lines) == 3
    now[0] += 1.5
    reporter.running(sim)  # 2.5 s after the last report: 50,000 steps of 1,000 particles in 2.5 s
    assert lines[-1] == "batch 1/1 (2 worlds): 0.50 of <= 3.00 s simulated, 0/2 worlds finished, " \
        "2.00e+07 particle-steps/s, ~00:12 left at this pace (less once every world rests)"  # 2.5 s at 5 s a s
    now[0] += 0.1
    reporter.world_finished("world 1: at_rest ...")  # reported at once
    assert lines[-1].startswith("batch 1/1 (2 worlds): 0.50 of <= 3.00 s simulated, 1/2 worlds finished")
    silent = batch_report.BatchReporter(None, "x", 1)  # no report: every callback does nothing
    silent.building(sim)
    silent.build_log("x")
    silent.start(batch)
    silent.running(sim)
    silent.world_finished("")


# ------------------------------------------------------------------------------------------ store
def _record(case, value):
    return execute_batch(lambda cs, d: [{"value": value, "series": {"t": np.arange(2.0) * value}}], [case], "cpu")[0]


def test_store_writes_atomically_and_repairs_an_interrupted_summary(tmp_path):
    a, b, c = Case(seed=0), Case(seed=1), Case(seed=2)
    with ResultStore(tmp_path) as store:
        store.write(_record(a, 1.0))
        store.write(_record(b, 2.0))
    assert sorted(p.name for p in (tmp_path / "cases").iterdir()) == sorted([f"{a.case_id}.json", f"{b.case_id}.json"])
    assert np.array_equal(store.load_series(b.case_id)["t"], [0.0, 2.0])
    assert not list(tmp_path.rglob("*.tmp"))
    # An interruption: a cut-off CSV row, a lost row, a stray temporary file, a half-written record.
    lines = (tmp_path / "summary.csv").read_text().splitlines(keepends=True)
    (tmp_path / "summary.csv").write_text(lines[0] + lines[1][:15])
    (tmp_path / "cases" / f".{c.case_id}.json.abc.tmp").write_text("{")
    (tmp_path / "cases" / f"{c.case_id}.json").write_text('{"case_id": ')
    with ResultStore(tmp_path) as store:
        assert set(store.records) == {a.case_id, b.case_id}
        assert store.pending([a, b, c]) == [c]
    rows = sweep.read_summary(tmp_path)
    assert sorted(r["case_id"] for r in rows) == sorted([a.case_id, b.case_id])
    assert {r["value"] for r in rows} == {"1.0", "2.0"}
    assert not list(tmp_path.rglob("*.tmp"))


def test_store_header_grows_and_a_retried_case_replaces_its_row(tmp_path):
    store = ResultStore(tmp_path)
    assert (tmp_path / ".lock").exists()
    failed = execute_batch(fake_runner, [Case(seed=4, overrides={"fail": "case"})], "cpu")[0]
    store.write(failed)  # no result columns yet
    store.write(_record(Case(seed=5), 3.0))  # new column: the CSV is rewritten with it
    rows = sweep.read_summary(tmp_path)
    assert [r["status"] for r in rows] == ["failed", "ok"] and rows[1]["value"] == "3.0" and rows[0]["value"] == ""
    assert "boom" in rows[0]["error"]
    fixed = dict(_record(Case(seed=4, overrides={"fail": "case"}), 9.0))
    store.write(fixed)  # a retry that succeeded
    rows = sweep.read_summary(tmp_path)
    assert len(rows) == 2 and {r["status"] for r in rows} == {"ok"}
    assert json.loads((tmp_path / "cases" / f"{fixed['case_id']}.json").read_text())["status"] == "ok"
    store.close()
    assert not (tmp_path / ".lock").exists()


def test_one_writer_per_directory(tmp_path, capsys):
    with ResultStore(tmp_path) as store:
        store.write(_record(Case(seed=1), 1.0))
        with pytest.raises(sweep.SweepLocked, match="another sweep"):
            ResultStore(tmp_path)
        reader = ResultStore(tmp_path, lock=False)  # read-only beside the writer (--dry-run)
        assert reader.status(Case(seed=1).case_id) == "ok"
        with pytest.raises(RuntimeError, match="read-only"):
            reader.write(_record(Case(seed=2), 2.0))
        assert sweep.sweep_main(_args("--out", str(tmp_path), "--workers", "0",
                                      "--runner", f"{HERE}:fake_runner")) == 2
        assert "another sweep" in capsys.readouterr().err
    # A lock left by a process that is gone (same host) is taken over.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / ".lock").write_text(json.dumps({"pid": int(dead.stdout), "host": sweep.socket.gethostname()}))
    with ResultStore(tmp_path) as store:
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()


# ------------------------------------------------------------------------------------------ serial sweep
def test_serial_sweep_resumes_and_retries_failed(tmp_path, capsys):
    cases = [Case(seed=s) for s in range(4)] + [Case(seed=9, overrides={"fail": "case"})]
    first = run_serial(cases[:2], tmp_path, f"{HERE}:fake_runner", batch_size=2)
    assert (first.ran, first.failed, first.skipped) == (2, 0, 0)
    assert "sweep: 2/2 done" in capsys.readouterr().err
    again = run_serial(cases, tmp_path, f"{HERE}:fake_runner", batch_size=2)
    assert (again.ran, again.failed, again.skipped) == (3, 1, 2)
    assert set(again.case_ids) == {c.case_id for c in cases[2:]}
    rows = sweep.read_summary(tmp_path)
    assert len(rows) == 5 and len({r["case_id"] for r in rows}) == 5
    assert run_serial(cases + cases, tmp_path, fake_runner).ran == 0  # failed cases are finished too
    assert run_serial(cases, tmp_path, fake_runner, retry_failed=True).ran == 1
    manifest = json.loads((tmp_path / "sweep.json").read_text())
    assert len(manifest["cases"]) == 5


def test_a_case_whose_series_file_is_gone_runs_again(tmp_path):
    """A finished case whose series/<id>.npz was deleted counted as done, and its series (and side view) were
    never written again; it is "incomplete" and reruns, the others are kept."""
    cases = [Case(seed=s) for s in range(3)]
    assert run_serial(cases, tmp_path, fake_runner, progress=False).ran == 3
    gone = cases[1].case_id
    (tmp_path / "series" / f"{gone}.npz").unlink()
    with sweep.ResultStore(tmp_path, lock=False) as store:
        assert [store.status(c.case_id) for c in cases] == ["ok", "incomplete", "ok"]
    again = run_serial(cases, tmp_path, fake_runner, progress=False)
    assert (again.ran, again.skipped) == (1, 2) and list(again.case_ids) == [gone]
    with sweep.ResultStore(tmp_path, lock=False) as store:
        assert np.array_equal(store.load_series(gone)["t"], np.arange(3.0))


class CallableRunner:
    def __call__(self, cases, device):
        return fake_runner(cases, device)


def test_serial_sweep_takes_any_callable_runner_and_refuses_a_zero_batch(tmp_path):
    """A functools.partial or an instance with __call__ runs (the manifest names its function or class; both had
    no __qualname__ and crashed the sweep); batch_size=0 is refused by name, not taken for the runner's default."""
    import functools

    cases = [Case(seed=s) for s in range(2)]
    for k, runner in enumerate((functools.partial(fake_runner), CallableRunner())):
        assert run_serial(cases, tmp_path / str(k), runner, progress=False).ran == 2
        name = json.loads((tmp_path / str(k) / "sweep.json").read_text())["runner"]
        assert name.endswith(":fake_runner" if k == 0 else ":CallableRunner")
    with pytest.raises(ValueError, match="batch_size=0"):
        run_serial(cases, tmp_path / "zero", fake_runner, batch_size=0, progress=False)


def interrupting_runner(cases, device):
    if any(c.get("interrupt") for c in cases):
        raise KeyboardInterrupt  # Ctrl-C in the middle of a sweep
    return fake_runner(cases, device)


def test_interrupted_serial_sweep_keeps_finished_cases(tmp_path):
    cases = [Case(seed=s) for s in range(3)] + [Case(seed=3, overrides={"interrupt": True})]
    with pytest.raises(KeyboardInterrupt):
        run_serial(cases, tmp_path, interrupting_runner, progress=False)
    assert not (tmp_path / ".lock").exists()
    assert len(sweep.read_summary(tmp_path)) == 3
    cases[3] = Case(seed=3)
    again = run_serial(cases, tmp_path, interrupting_runner, progress=False)
    assert (again.skipped, again.ran) == (3, 1)


def test_toy_runner_is_real_deterministic_physics(tmp_path):
    cases = [Case(model="hertz", preset="tiny"), Case(model="sjkr", ced=1e5, preset="tiny"),
             Case(model="elb", surface_tension=0.1, preset="tiny"),
             # 5% inside the up-front bound (6.66e5 J/m^3 here), but pulled past 0.5 R at step 650
             Case(model="sjkr", ced=6.3e5, preset="tiny", overrides={"steps": 800}),
             Case(model="sjkr", ced=2e6, preset="tiny")]  # refused up front: no equilibrium within 0.5 R
    out = sweep.toy_runner(cases, "cpu")
    again = sweep.toy_runner(cases[:1], "cpu")[0]
    hertz, sjkr, elb, deep, refused = out
    assert again["kinetic_energy"] == hertz["kinetic_energy"] and np.array_equal(
        again["series"]["mean_height"], hertz["series"]["mean_height"])
    for r in (hertz, sjkr, elb):
        assert np.isfinite(r["kinetic_energy"]) and 0.0 < r["mean_height"] < 0.02
        assert len(r["series"]["time"]) == r["steps"] // 50 + 1
    assert r["particles"] == 8
    assert elb["live_bridges"] > 0 and hertz["live_bridges"] == 0
    assert sjkr["mean_height"] != hertz["mean_height"]
    assert isinstance(deep, wd.SimulationUnstable)
    assert isinstance(refused, ValueError) and "energy_density=2000000.0 is out of range" in str(refused)
    result = run_serial(cases, tmp_path, sweep.TOY_RUNNER, device="cpu", progress=False)
    assert (result.ran, result.failed) == (5, 2)
    rows = {r["case_id"]: r for r in sweep.read_summary(tmp_path)}
    assert rows[cases[3].case_id]["status"] == "failed" and "SimulationUnstable" in rows[cases[3].case_id]["error"]
    assert rows[cases[4].case_id]["status"] == "failed" and "energy_density" in rows[cases[4].case_id]["error"]
    assert float(rows[cases[0].case_id]["kinetic_energy"]) == hertz["kinetic_energy"]


# ------------------------------------------------------------------------------------------ CLI
def _args(*argv):
    return sweep.add_sweep_arguments(argparse.ArgumentParser()).parse_args(list(argv))


def test_cli_grid_dry_run_and_run(tmp_path, capsys):
    args = _args("--model", "sjkr,elb", "--ced", "0:1e5:5e4", "--surface-tension", "0.05,0.1", "--seed", "0,1",
                 "--preset", "tiny", "--set", "steps=100,200", "--out", str(tmp_path), "--workers", "0",
                 "--runner", f"{HERE}:fake_runner", "--dry-run")
    cases = sweep.cases_from_args(args)
    assert len(cases) == (3 + 2) * 2 * 2 and {c.get("steps") for c in cases} == {100, 200}
    assert sweep.sweep_main(args) == 0
    assert capsys.readouterr().out.count("pending") == 20
    args.dry_run = False
    assert sweep.sweep_main(args) == 0
    assert len(sweep.read_summary(tmp_path)) == 20
    args = _args("--model", "hertz", "--seed", "0", "--set", "fail=case", "--out", str(tmp_path / "f"),
                 "--workers", "0", "--no-progress", "--runner", f"{HERE}:fake_runner")
    assert sweep.sweep_main(args) == 1  # a case failed (and was recorded)
    assert "failed hertz-" in capsys.readouterr().err


@pytest.mark.parametrize("argv, match", [
    (["--ced", "0:1"], "--ced"), (["--model", "elb", "--surface-tension", "-1"], "-1 is negative"),
    (["--model", "elb,hertz", "--ced", "1e5"], "--ced='1e5' applies to --model sjkr only"),
    (["--surface-tension", "1.8"], "--surface-tension='1.8' applies to --model elb only"),
    (["--model", "dmt"], "--model"), (["--seed", "0.5"], "--seed"), (["--set", "noequals"], "--set"),
    (["--set", "ced=1"], "--ced"), (["--set", "gate_speed=-3", "--set", "gate_speed=3"], "gate_speed is set twice"),
    (["--runner", "no_such_module_xyz:run"], "--runner"),
    (["--batch-size", "0"], "--batch-size"),
])
def test_cli_bad_options_name_the_option(argv, match, tmp_path, capsys):
    assert sweep.sweep_main(_args("--runner", f"{HERE}:fake_runner", *argv, "--out", str(tmp_path))) == 2
    assert match in capsys.readouterr().err


@pytest.mark.parametrize("dry", [False, True])
def test_an_out_that_is_a_file_is_refused_by_name(tmp_path, capsys, dry):
    taken = tmp_path / "results.txt"
    taken.write_text("not a folder")
    argv = ["--runner", f"{HERE}:fake_runner", "--workers", "0", "--out", str(taken)] + (["--dry-run"] if dry else [])
    assert sweep.sweep_main(_args(*argv)) == 2
    err = capsys.readouterr().err
    assert f"--out={taken}: not a folder" in err and "Traceback" not in err


def test_import_stays_light():
    code = ("import sys, warp_dem, warp_dem.sweep, warp_dem.distributed; "
            "assert not any(m == 'dask' or m.startswith(('dask.', 'distributed')) for m in sys.modules), "
            "sorted(m for m in sys.modules if 'dask' in m or 'distributed' in m)")
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})


def test_summary_csv_is_plain_csv(tmp_path):
    run_serial([Case(seed=1), Case(seed=2)], tmp_path, fake_runner, progress=False)
    with open(tmp_path / "summary.csv", newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[:2] == ["case_id", "status"] and header[-4:] == ["error", "elapsed_s", "device", "finished_at"]
    assert "value" in header and "result_device" in header  # a result named like a column gets a prefix
    assert len(rows) == 3 and all(len(r) == len(header) for r in rows)


def test_summary_keeps_the_runners_column_order_and_the_grid_order_of_rows(tmp_path):
    """Rows are appended as cases finish; closing the store, and every later opening, puts them in grid order,
    and the columns stay in the order the runner gave them (records reread from JSON included)."""
    cases = [Case(model="elb", surface_tension=st, rolling_friction=mu) for mu in (0.3, 0.1) for st in (1.5, 0.5)]
    with ResultStore(tmp_path) as store:
        for case in cases:  # finishing order: not the grid's
            store.write(execute_batch(lambda cs, d: [{"zeta": 1.0, "alpha": 2.0}], [case], "cpu")[0])

    def read():
        with open(tmp_path / "summary.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        return [(float(r["surface_tension"]), float(r["rolling_friction"])) for r in rows], list(rows[0])
    order, header = read()
    assert order == [(0.5, 0.1), (0.5, 0.3), (1.5, 0.1), (1.5, 0.3)]  # by ST, then mu_r
    assert header.index("zeta") < header.index("alpha")
    ResultStore(tmp_path).close()  # a later run that runs nothing rewrites the same file
    assert read() == (order, header)


def test_summary_orders_numeric_overrides_by_value(tmp_path):
    """steps=50 comes before steps=1000 (the overrides were sorted as text: 1000, 100, 200, 50)."""
    with ResultStore(tmp_path) as store:
        for steps in (1000, 100, 200, 50):
            case = Case(model="hertz", overrides={"steps": steps})
            store.write(execute_batch(lambda cs, d: [{"value": 1.0}], [case], "cpu")[0])
    with open(tmp_path / "summary.csv", newline="") as f:
        assert [int(r["steps"]) for r in csv.DictReader(f)] == [50, 100, 200, 1000]
    values = [50, math.nan, -3, 1000, 10**400, "fast", None, True]  # NaN once broke the order; 10**400 raised
    ordered = sorted(values, key=sweep._value_order)
    assert ordered[:3] == [-3, 50, 1000] and all(v in ordered[3:] for v in ("fast", None, True, 10**400))


def test_figure_draws_a_case_left_at_the_runners_default_at_the_value_used():
    from types import SimpleNamespace

    from warp_dem.sweep_command import figure_rows, sweep_curves

    record = {"status": "ok", "case": Case(model="elb").to_dict(),
              "summary": {"surface_tension_used": 1.8, "rolling_friction_used": 0.2, "shear_angle_deg": 60.0,
                          "angle_of_repose_deg": 30.0, "mass_loss": 0.4}}
    rows = figure_rows(None, store=SimpleNamespace(records={"elb-x": record}))
    assert rows[0]["surface_tension"] == 1.8 and rows[0]["rolling_friction"] == 0.2
    (key, curve), = sweep_curves(rows)["elb"].items()
    assert key[1] == 0.2 and np.all(np.isfinite(curve[0]))  # drawn at ST 1.8 (it was at x = NaN)


def test_a_store_written_before_the_ids_changed_resumes_without_rerunning(tmp_path):
    """Before whole-number overrides were stored as integers, gate_speed=3.0 had an id of its own: a store
    holding such a record finds it under today's id (it ran the case again and listed it twice)."""
    import hashlib

    case = Case(seed=0, overrides={"gate_speed": 3.0})
    old = {k: v for k, v in case.to_dict().items() if v is not None} | {"overrides": {"gate_speed": 3.0}}
    old_id = "sjkr-" + hashlib.sha256(json.dumps(old, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]
    assert old_id != case.case_id
    with ResultStore(tmp_path) as store:
        store.write({**_record(case, 1.0), "case_id": old_id, "case": old})
    with ResultStore(tmp_path) as store:
        assert store.pending([case]) == [] and store.status(case.case_id) == "ok"
        assert np.array_equal(store.load_series(case.case_id)["t"], [0.0, 1.0])
        store.write(_record(case, 2.0))  # rerun (e.g. --retry): replaces the old record, one row
    assert [p.stem for p in (tmp_path / "cases").glob("*.json")] == [case.case_id]
    assert [r["value"] for r in sweep.read_summary(tmp_path)] == ["2.0"]
    # Killed between writing the rerun's record and removing the old one: the rerun's is the case's.
    with ResultStore(tmp_path) as store:
        store.write({**_record(case, 1.0), "case_id": old_id, "case": old})
    with ResultStore(tmp_path) as store:
        assert store.pending([case]) == [] and store.load_series(case.case_id)["t"][1] == 2.0
    assert [r["value"] for r in sweep.read_summary(tmp_path)] == ["2.0"]


def test_a_zero_batch_is_refused_before_the_manifest(tmp_path):
    with pytest.raises(ValueError, match="batch_size=0"):
        run_serial([Case(seed=1)], tmp_path, fake_runner, batch_size=0, progress=False)
    assert not (tmp_path / "sweep.json").exists()
    assert sweep.recorded_runner(tmp_path) is None
