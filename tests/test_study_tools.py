"""The study scripts' host logic (examples/drawdown_study.py, examples/study_checks.py) on synthetic records.

Exact checks: the expected values follow from the synthetic numbers by hand.
"""

import importlib
import json
import math
import pathlib
import sys

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def tools():
    sys.path.insert(0, str(EXAMPLES))
    try:
        yield importlib.import_module("drawdown_study"), importlib.import_module("study_checks")
    finally:
        sys.path.remove(str(EXAMPLES))


def entry(model, strength, mass_loss, mu_r=0.2, preset="paper", **overrides):
    key = "surface_tension" if model == "elb" else "ced"
    case = {"model": model, key: strength, "rolling_friction": mu_r, "preset": preset,
            "overrides": dict({"end_time": 2.0, "settle_law": "hertz"}, **overrides)}
    return {"case": case, "mass_loss": mass_loss, "shear_angle_deg": 60.0 + 10 * strength,
            "angle_of_repose_deg": 35.0, "flow_time_s": 1.2}


def write(tmp_path, name, cases, **extra):
    path = tmp_path / name
    path.write_text(json.dumps({"device": "cpu", "warp": "x", "started": "t", "overrides": {}, "batches": [],
                                "cases": cases, **extra}))
    return path


def test_parse_settings_and_cross_product(tools):
    study, _ = tools
    settings = study.parse_settings(["slot_width=0.1,0.14", "gate_speed=0.8"])
    assert settings == {"slot_width": [0.1, 0.14], "gate_speed": [0.8]}
    from warp_dem.sweep import Case

    cases = study.expand_overrides([Case(model="elb", surface_tension=1.8, overrides={"end_time": 2.0})], settings)
    assert [(c.params["slot_width"], c.params["gate_speed"], c.params["end_time"]) for c in cases] == [
        (0.1, 0.8, 2.0), (0.14, 0.8, 2.0)]
    with pytest.raises(SystemExit, match="NAME=VALUE"):
        study.parse_settings(["slot_width"])
    # The grid syntax of `warp-dem sweep`: ranges too; a bad value names the option.
    assert study.parse_settings(["gate_speed=0.8:2.4:0.8"]) == {"gate_speed": [0.8, 1.6, 2.4]}
    with pytest.raises(SystemExit, match="--set slot_width"):
        study.parse_settings(["slot_width=0.1:0.2:0"])


def test_perturbation_compares_against_the_scene_defaults(tools):
    _, checks = tools
    from warp_dem.scenes import DrawdownConfig

    d = DrawdownConfig()
    # Any field at its default is no change (not only the swept ones); procedure overrides never count.
    same = entry("elb", 1.8, 0.4, diameter_max=d.diameter_max, wall_friction=d.wall_friction, end_time=9.0)
    assert checks.perturbation(same) == {}
    changed = entry("elb", 1.8, 0.4, mu_r=0.3, wall_friction=d.wall_friction + 0.1)
    assert checks.perturbation(changed) == {"wall_friction": pytest.approx(d.wall_friction + 0.1),
                                            "rolling_friction": 0.3}


def test_load_record_merges_runs_and_report_drops_set_cases(tools, tmp_path):
    study, _ = tools
    a = write(tmp_path, "a.json", [entry("elb", 1.8, 0.47)], batches=[{"model": "elb", "cases": 1, "wall_time_s": 2}],
              single_case={"wall_time_s": 5.0})
    b = write(tmp_path, "b.json", [entry("elb", 1.8, 0.05, slot_width=0.10), entry("elb", 1.8, 0.52, mu_r=0.1)],
              batches=[{"model": "elb", "cases": 2, "wall_time_s": 3}])
    rec = study.load_record([a, b])
    assert len(rec["cases"]) == 3 and len(rec["batches"]) == 2 and rec["single_case"]["wall_time_s"] == 5.0
    kept, dropped = study.study_cases_only(rec)
    assert dropped == 1 and [e["mass_loss"] for e in kept["cases"]] == [0.47, 0.52]
    # A study run wholly in another geometry is a study (the 120 mm runs), not a --set sweep to drop.
    other = [entry("elb", st, 0.5, mu_r=mu, slot_width=0.12) for st in (0.0, 1.8) for mu in (0.1, 0.2)]
    kept, dropped = study.study_cases_only(dict(rec, cases=other + [entry("elb", 1.8, 0.05, slot_width=0.10)]))
    assert dropped == 1 and len(kept["cases"]) == 4 and kept["study_inputs"] == {"slot_width": 0.12}


def test_geometry_score_and_filtering(tools):
    _, checks = tools
    cases = [entry("elb", 0.0, 0.75), entry("elb", 1.8, 0.465), entry("elb", 2.0, 0.05),  # a perfect geometry
             entry("elb", 0.0, 0.70, slot_width=0.10), entry("elb", 1.8, 0.10, slot_width=0.10),
             entry("elb", 2.0, 0.30, slot_width=0.10),
             entry("elb", 1.8, 0.99, gate_speed=0.8)]  # another input changed: not a geometry cell
    rows = checks.geometry_table(cases)
    default = checks.DEFAULTS["slot_width"]
    assert [(r[1], r[4]) for r in rows] == [(default, pytest.approx(0.0)), (0.10, pytest.approx(5 + 36.5 + 15))]
    # A missing law makes the score NaN (not 0) and it sorts last.
    rows = checks.geometry_table(cases[:2])
    assert math.isnan(rows[0][4])


def test_perturbations_count_from_the_preset_defaults(tools):
    _, checks = tools
    quick_slot = checks.PRESETS["quick"]["slot_width"]
    assert quick_slot != checks.DEFAULTS["slot_width"]  # else this test checks nothing
    # The quick preset's own slot is no change of a quick case, but is one of a paper case.
    assert checks.perturbation(entry("elb", 1.8, 0.4, preset="quick", slot_width=quick_slot)) == {}
    assert checks.perturbation(entry("elb", 1.8, 0.4, slot_width=quick_slot)) == {"slot_width": quick_slot}
    rows = checks.geometry_table([entry("elb", 1.8, 0.4, preset="quick")])
    assert rows[0][1] == quick_slot


def test_strength_flags_replace_only_their_own_model(tools):
    study, _ = tools

    def strengths(*argv):
        _, elb, sjkr = study.build_cases(study.make_parser().parse_args(["run", "--out", "x", *argv]))
        return sorted({c.surface_tension for c in elb}), sorted({c.ced for c in sjkr})

    assert strengths() == (sorted(study.ELB_ST), sorted(study.SJKR_CED))
    # The bug this guards against: --ced '' alone used to drop the ELB cases too.
    assert strengths("--ced", "") == (sorted(study.ELB_ST), [])
    assert strengths("--st", "1.8,2.0") == ([1.8, 2.0], sorted(study.SJKR_CED))
    assert strengths("--st", "", "--ced", "18e5") == ([], [18e5])
    assert strengths("--subset", "--ced", "") == ([0.0, 1.8, 2.0], [])
    with pytest.raises(SystemExit, match="both empty"):
        strengths("--st", "", "--ced", "")


def test_single_valued_set_reaches_the_single_case(tools):
    """A --set of one value is an override of every case, the single paper-scale case included (it used to
    reach only the batch cases); several values multiply the cases instead."""
    study, _ = tools
    args = study.make_parser().parse_args(["run", "--out", "x", "--st", "1.8", "--ced", "", "--rolling", "0.2",
                                           "--set", "skin_factor=0.6", "--set", "slot_width=0.10,0.12"])
    over, elb, sjkr = study.build_cases(args)
    assert over["skin_factor"] == 0.6 and "slot_width" not in over and not sjkr
    assert sorted(c.params["slot_width"] for c in elb) == [0.10, 0.12]
    assert all(c.params["skin_factor"] == 0.6 for c in elb)
    # ... and a --set area=... reaches the SJKR cases over the --sjkr-area default.
    _, _, sjkr = study.build_cases(study.make_parser().parse_args(
        ["run", "--out", "x", "--st", "", "--ced", "18e5", "--set", "area=intersection"]))
    assert sjkr and {c.params["area"] for c in sjkr} == {"intersection"}


def test_best_geometry_command_prints_the_lowest_finite_score(tools, tmp_path, capsys):
    study, checks = tools
    cases = [entry("elb", 0.0, 0.70, slot_width=0.10), entry("elb", 1.8, 0.10, slot_width=0.10),
             entry("elb", 2.0, 0.30, slot_width=0.10),  # score 5 + 36.5 + 15 = 56.5
             entry("elb", 0.0, 0.78, slot_width=0.11), entry("elb", 1.8, 0.40, slot_width=0.11),
             entry("elb", 2.0, 0.10, slot_width=0.11),  # score 3 + 6.5 + 0 = 9.5
             entry("elb", 1.8, 0.45, slot_width=0.13)]  # no Hertz or ELB 2.0 at 130 mm: NaN, never chosen
    path = write(tmp_path, "s.json", cases)
    assert checks.best_geometry(checks.load_cases([path])) == (0.11, 0.05, pytest.approx(9.5))
    assert checks.best_geometry(checks.load_cases([path]), preset="quick") is None
    assert study.main(["best-geometry", str(path)]) == 0
    assert capsys.readouterr().out.split() == ["0.11", "0.05", "9.5"]
    assert study.main(["best-geometry", str(write(tmp_path, "e.json", cases[-1:]))]) == 1


def test_sensitivity_rows_are_one_factor_changes_of_the_base(tools):
    _, checks = tools
    base = dict(entry("elb", 1.8, 0.40), source="s")
    cases = [base, dict(entry("elb", 1.8, 0.30, slot_width=0.10), source="s"),
             dict(entry("elb", 1.8, 0.45, mu_r=0.3), source="s"),
             dict(entry("elb", 1.8, 0.10, slot_width=0.10, gate_speed=0.8), source="s"),  # two factors
             dict(entry("elb", 1.8, 0.20, preset="quick", slot_width=0.10), source="s")]  # other preset
    rows, _ = checks.sensitivity_table(cases, base)
    assert [(r["parameter"], r["value"], round(r["mass_loss"], 9)) for r in rows] == [
        ("rolling_friction", 0.3, 5.0), ("slot_width", 0.10, -10.0)]


def test_checks_command_writes_report(tools, tmp_path):
    study, checks = tools
    run = write(tmp_path, "run.json", [entry("elb", 0.0, 0.75), entry("elb", 1.8, 0.465), entry("elb", 2.0, 0.05),
                                       entry("elb", 1.8, 0.30, slot_width=0.10)])
    docs = tmp_path / "docs"
    assert study.main(["checks", str(run), "--docs", str(docs)]) == 0
    text = (docs / "validation_checks.md").read_text()
    default = checks.DEFAULTS["slot_width"]
    assert f"| paper | {1000 * default:.0f} | 0.05 | 75.0 | 46.5 | 5.0 | 0.0 |" in text
    assert f"| slot_width | {default:g} | 0.1 | -16.5 |" in text
    assert (docs / "validation_geometry.png").stat().st_size > 0
    # Runs without the ELB 2.0 case score no geometry: none is named best (the first row was).
    partial = write(tmp_path, "partial.json", [entry("elb", 0.0, 0.75), entry("elb", 1.8, 0.45)])
    assert checks.write(checks.load_cases([partial]), tmp_path / "docs2") is None
    assert "Best: none" in (tmp_path / "docs2" / "validation_checks.md").read_text()


def test_the_run_table_prints_a_zero_as_zero(tools, capsys):
    study, _ = tools
    study.print_table({"cases": [entry("elb", 2.0, 0.0)]})  # an arched case loses no mass: 0.000, not nan
    row = capsys.readouterr().out.splitlines()[1].split()
    assert row[3] == "0.000" and row[4] == "80.0"


def test_run_force_mode_changes_no_result(tools, tmp_path):
    """`run --force-mode particle` against the scenes' default (auto: contact at this size) and the pair mode,
    end to end through the batch runner on a smoke scene: every recorded number is the same (exact; NaN
    equals NaN), and each case records the mode its batch ran."""
    study, _ = tools
    records = []
    for mode in (None, "particle", "pair"):
        out = tmp_path / f"out_{mode}"
        argv = ["run", "--smoke", "--preset", "quick", "--device", "cpu", "--skip-single", "--end-time", "0.05",
                "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]
        assert study.main(argv + (["--force-mode", mode] if mode else [])) == 0
        records.append(json.loads((out / "study.json").read_text()))
    assert [r["force_mode"] for r in records] == ["auto", "particle", "pair"]
    assert [{e["force_mode"] for e in r["cases"]} for r in records] == [{"contact"}, {"particle"}, {"pair"}]
    assert [r["batches"][0]["force_modes"] for r in records] == [["contact"], ["particle"], ["pair"]]

    def numbers(record):
        return [(k, v) for e in record["cases"] for k, v in sorted(e.items())
                if k not in ("run_wall_time_s", "build_wall_time_s", "batch_wall_time_s", "packing_from_cache",
                             "force_mode")]

    reference = numbers(records[0])
    assert len(reference) > 20
    for record in records[1:]:
        for (k, a), (k2, b) in zip(reference, numbers(record), strict=True):
            assert k == k2
            assert json.dumps(a) == json.dumps(b), k


def test_runs_of_another_procedure_are_not_compared(tools):
    """A case of another end time or particle count is another experiment: it fills no geometry cell of the
    common procedure, is no perturbation of a base of another procedure, and the report leaves it out (it used
    to overwrite cells and credit the difference to the scene input it changed)."""
    study, checks = tools
    base = dict(entry("elb", 1.8, 0.40, particle_count=8000), source="s")
    other = dict(entry("elb", 1.8, 0.10, slot_width=0.10), source="s")  # the preset's 27,000 particles
    same = dict(entry("elb", 1.8, 0.30, slot_width=0.10, particle_count=8000), source="s")
    rows, _ = checks.sensitivity_table([base, other, same], base)
    assert [(r["parameter"], round(r["mass_loss"], 9)) for r in rows] == [("slot_width", -10.0)]
    assert checks.procedure(base) != checks.procedure(other)
    assert checks.procedure(entry("elb", 1.8, 0.4, particle_count=27000)) == checks.procedure(entry("elb", 1.8, 0.1))
    # The geometry's ELB 1.8 cell takes the runs of the common procedure (2 s); the 0.5 s run is a row of its own.
    cells = [entry("elb", 0.0, 0.75), entry("elb", 1.8, 0.465), entry("elb", 2.0, 0.05),
             entry("elb", 1.8, 0.90, end_time=0.5)]
    rows = checks.geometry_table([dict(e, source="s") for e in cells])
    assert [(r[0], r[3]["elb1.8"]) for r in rows] == [("paper", pytest.approx(46.5)),
                                                      ("paper, end_time 0.5", 90.0)]
    assert rows[0][4] == pytest.approx(0.0) and math.isnan(rows[1][4])  # the lone run has no Hertz to score
    kept, left = checks.common_procedure([dict(e, source="s") for e in cells])
    assert len(kept) == 3 and left[0]["mass_loss"] == 0.90
    assert "end_time 0.5" in checks._procedure_lines([dict(e, source="s") for e in cells])[0]
    # The report: a quick-preset run merged into a paper study is left out, not mixed into its Table 2.
    rec = {"cases": cells[:3] + [entry("elb", 1.8, 0.2, preset="quick")]}
    kept, dropped = study.study_cases_only(rec)
    assert dropped == 1 and all(e["case"]["preset"] == "paper" for e in kept["cases"])
    assert "paper preset" in kept["study_procedure"] and "end_time 2" in kept["study_procedure"]


def test_checks_report_zeros_and_text_values(tools, tmp_path):
    """The sensitivity section prints an arched base's zero flow time as 0.00 (it printed nan), and a --set of a
    text value (cohesion_scaling) as text (it raised on the number format), a default of None as None."""
    _, checks = tools
    base = dict(entry("elb", 2.0, 0.0), flow_time_s=0.0, source="s")
    text_case = dict(entry("elb", 2.0, 0.02, cohesion_scaling="none"), source="s")
    height_case = dict(entry("elb", 2.0, 0.03, upper_height=0.3), source="s")
    assert checks.preset_defaults("paper")["upper_height"] is None  # the row's default below
    checks.write([base, text_case, height_case], tmp_path)
    text = (tmp_path / "validation_checks.md").read_text()
    assert "flow time 0.00 s" in text
    assert "| cohesion_scaling | stress | none | +2.0 |" in text and "| upper_height | None | 0.3 | +3.0 |" in text


def test_report_falls_back_to_the_sjkr_area_rule_that_ran(tools, tmp_path):
    """`run --sjkr-area intersection`: the report's Table 2 shows those SJKR cases (it showed nan) and names the
    rule in its header."""
    study, _ = tools
    cases = [entry("elb", 1.8, 0.4), entry("sjkr", 18e5, 0.3, area="intersection")]
    assert study.report_area({"cases": cases}) == "intersection"
    assert study.report_area({"cases": cases + [entry("sjkr", 18e5, 0.6, area="paper")]}) == "paper"
    run = write(tmp_path, "run.json", cases)
    assert study.main(["report", str(run), "--docs", str(tmp_path / "docs")]) == 0
    text = (tmp_path / "docs" / "validation.md").read_text()
    assert "ours SJKR (intersection area rule)" in text
    assert "| mass_loss_pct | 41.2 | 46.5 | 40 | -6.5 | 62.3 | 30 | -32.3 |" in text


def test_smoke_keeps_the_options_given_with_it(tools):
    """--smoke fills in only what the command line leaves out (it overrode --st, --rolling and --preset)."""
    study, _ = tools

    def cases(*argv):
        over, elb, sjkr = study.build_cases(study.make_parser().parse_args(["run", "--out", "x", "--smoke", *argv]))
        return over, elb, sjkr

    over, elb, sjkr = cases()
    assert sorted({c.surface_tension for c in elb}) == [0.0, 1.8] and sorted({c.ced for c in sjkr}) == [0.0, 18e5]
    assert {c.rolling_friction for c in elb + sjkr} == {0.2} and {c.preset for c in elb} == {"quick"}
    assert over["end_time"] == 0.2 and over["particle_count"] == 300
    over, elb, sjkr = cases("--st", "", "--rolling", "0.1", "--preset", "paper", "--end-time", "0.1",
                            "--particles", "500")
    assert not elb and {c.rolling_friction for c in sjkr} == {0.1} and {c.preset for c in sjkr} == {"paper"}
    assert over["end_time"] == 0.1 and over["particle_count"] == 500


@pytest.mark.parametrize("argv, message", [(["--rolling", ""], "--rolling"), (["--st", "abc"], "--st"),
                                           (["--rolling", "-0.1"], "rolling")])
def test_bad_run_values_end_with_a_message(tools, argv, message):
    study, _ = tools
    with pytest.raises(SystemExit, match=message):
        study.build_cases(study.make_parser().parse_args(["run", "--out", "x", *argv]))


def test_the_sensitivity_base_and_geometry_groups_follow_the_common_procedure(tools, tmp_path):
    """A base of a rare procedure (a longer run) read first is not the base (its table vanished); a run of the
    preset's defaults beside a common procedure that is not the defaults gets a group of its own name (both were
    named "quick" and their cells merged)."""
    _, checks = tools
    long_base = dict(entry("elb", 1.8, 0.50, end_time=4.0), source="long")
    study = [dict(entry("elb", 1.8, 0.40), source="study"),
             dict(entry("elb", 1.8, 0.35, gate_speed=0.8), source="study"),
             dict(entry("elb", 1.8, 0.45, gate_speed=3.2), source="study")]
    for order in ([long_base] + study, study + [long_base]):
        checks.write(order, tmp_path / "b")
        text = (tmp_path / "b" / "validation_checks.md").read_text()
        assert "Base: mass loss 40.0%" in text and "| gate_speed |" in text
    common = [dict(entry("elb", s, m, preset="quick"), source="s") for s, m in ((0.0, 0.75), (1.8, 0.465))]
    plain = [dict(entry("elb", 0.0, 0.10, preset="quick"), source="p")]
    plain[0]["case"]["overrides"] = {}  # the preset's own procedure: settle_law "run", end_time 2.5
    groups = {r[0] for r in checks.geometry_table(common + plain)}
    assert len(groups) == 2 and "quick" in groups
    assert [g for g in groups if g != "quick"][0].startswith("quick, ")


def test_report_of_a_small_run_does_not_replace_the_docs_unasked(tools, tmp_path, monkeypatch):
    """`report` of a --smoke record, run where docs/validation.md exists, refuses to replace it unless --docs
    names the folder (it silently replaced the paper-scale report before)."""
    study, _ = tools
    small = [dict(entry("elb", 1.8, 0.4), particles=300), dict(entry("sjkr", 18e5, 0.6), particles=300)]
    run = write(tmp_path, "run.json", small)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "validation.md").write_text("paper-scale report")
    assert study.main(["report", str(run)]) == 2
    assert (tmp_path / "docs" / "validation.md").read_text() == "paper-scale report"
    assert study.main(["report", str(run), "--docs", "docs"]) == 0  # named: replaced
    assert (tmp_path / "docs" / "validation.md").read_text().startswith("# Validation")
    # `checks` alike (it replaced docs/validation_checks.md, .json and the geometry figure unasked).
    (tmp_path / "docs" / "validation_checks.md").write_text("paper-scale checks")
    assert study.main(["checks", str(run)]) == 2
    assert (tmp_path / "docs" / "validation_checks.md").read_text() == "paper-scale checks"
    assert study.main(["checks", str(run), "--docs", "docs"]) == 0
    assert (tmp_path / "docs" / "validation_checks.md").read_text().startswith("#")
