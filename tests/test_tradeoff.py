"""Speed-vs-accuracy helpers: time scales, variants, two-body measurements, errors, Pareto fronts."""

import math

import numpy as np
import pytest

import warp_dem as wd
from warp_dem import tradeoff as to

R = 3e-3  # [m]
SPEED = 1.0  # [m/s]


def study_material(**kw):
    base = dict(density=2750.0, young_modulus=3e8, poisson_ratio=0.3, restitution=0.2, friction=0.5)
    base.update(kw)
    return wd.Material(**base)


# ---------------------------------------------------------------------------------------------- time scales


def test_rayleigh_time_value_and_scaling():
    mat = study_material()
    t = to.material_rayleigh_time(mat, R)
    g = 3e8 / 2.6
    assert t == pytest.approx(math.pi * R * math.sqrt(2750 / g) / (0.1631 * 0.3 + 0.8766), rel=1e-12)
    assert t == pytest.approx(4.9713e-5, rel=1e-4)
    soft = to.material_rayleigh_time(study_material(young_modulus=3e6), R)
    assert soft / t == pytest.approx(10.0, rel=1e-12)  # T_R ~ 1/sqrt(E)


def test_rayleigh_time_matches_timestep_module():
    timestep = pytest.importorskip("warp_dem.timestep")
    own = to._rayleigh_time_formula(R, 2750.0, 3e8, 0.3)
    assert float(timestep.rayleigh_time(R, 2750.0, 3e8, 0.3)) == pytest.approx(own, rel=1e-12)
    assert to.rayleigh_time(R, 2750.0, 3e8, 0.3) == pytest.approx(own, rel=1e-12)
    m, r, e, _ = to.impact_effective(study_material(), R, "pair")
    assert float(timestep.hertz_contact_time(m, r, e, SPEED)) == pytest.approx(to.hertz_contact_time(m, r, e, SPEED),
                                                                               rel=1e-12)


def test_hertz_closed_forms_consistent():
    m, r, e, _ = to.impact_effective(study_material(), R, "pair")
    t_c = to.hertz_contact_time(m, r, e, SPEED)
    d = to.hertz_peak_overlap(m, r, e, SPEED)
    # t_c = 2.9432 delta_max / v for the elastic Hertz impact (2.87 = 2.9432 (15/16)^(2/5)).
    assert t_c == pytest.approx(2.9432 * d / SPEED, rel=2e-3)
    # Energy: (8/15) E* sqrt(R*) delta_max^(5/2) = m* v^2 / 2.
    assert 8.0 / 15.0 * e * math.sqrt(r) * d**2.5 == pytest.approx(0.5 * m * SPEED**2, rel=1e-12)


@pytest.mark.parametrize("kind", ["pair", "wall"])
def test_impact_theory_elastic_is_closed_form_and_damped_keeps_restitution(kind):
    mat = study_material(restitution=1.0)
    m, r, e, _ = to.impact_effective(mat, R, kind)
    th = to.impact_theory(mat, R, SPEED, kind)
    d_max = to.hertz_peak_overlap(m, r, e, SPEED)
    assert th.restitution == pytest.approx(1.0, abs=1e-9)
    assert th.peak_overlap == pytest.approx(d_max, rel=1e-6)
    assert th.peak_force == pytest.approx(to.hertz_peak_force(m, r, e, SPEED), rel=1e-6)
    assert th.contact_time == pytest.approx(2.94328 * d_max / SPEED, rel=1e-5)
    assert th.contact_time == pytest.approx(to.hertz_contact_time(m, r, e, SPEED), rel=1e-3)  # 2.87 is rounded
    damped = to.impact_theory(study_material(restitution=0.2), R, SPEED, kind)
    assert damped.restitution == pytest.approx(0.2, rel=1e-6)  # the damping law's defining property
    assert damped.contact_time > th.contact_time and damped.peak_force < th.peak_force


# ---------------------------------------------------------------------------------------------- variants


def test_variant_table_time_steps():
    mat = study_material()
    t_r = to.material_rayleigh_time(mat, R)
    variants = to.build_variants(level="two-body")
    by_name = {v.name: v for v in variants}
    assert variants[0] is to.REFERENCE and variants[0].precision == "float64"
    assert variants[0].time_step(mat, R) == pytest.approx(0.025 * t_r, rel=1e-12)
    for f in (0.05, 0.1, 0.2, 0.4):
        v = by_name[f"dt {100 * f:g}%"]
        assert v.axis == "dt" and v.precision == "float64"
        assert v.time_step(mat, R) == pytest.approx(f * t_r, rel=1e-12)
    for s in (0.1, 0.01):  # softer material: dt at 2.5% of its own, longer, Rayleigh time
        v = by_name[f"E x{s:g}"]
        assert v.material(mat).young_modulus == pytest.approx(3e8 * s)
        assert v.time_step(mat, R) == pytest.approx(0.025 * t_r / math.sqrt(s), rel=1e-12)
    assert by_name["float32"].precision == "float32" and by_name["float32"].time_step(mat, R) == pytest.approx(
        0.025 * t_r)
    assert {v.skin_factor for v in variants if v.axis == "skin"} == {0.05, 0.1, 0.4}
    assert not any(v.axis == "coarse_graining" for v in variants)
    assert not any(v.axis == "noise" for v in variants)
    rigid = wd.Material(young_modulus=math.inf)
    assert by_name["E x0.01"].material(rigid) is rigid


def test_drawdown_variants_add_coarse_graining_and_noise_floor():
    mat = study_material()
    t_r = to.material_rayleigh_time(mat, R)
    variants = to.build_variants(level="drawdown")
    cg = {v.coarse_graining: v for v in variants if v.axis == "coarse_graining"}
    assert set(cg) == {1.5, 2.0}
    assert cg[2.0].time_step(mat, R) == pytest.approx(2.0 * 0.025 * t_r, rel=1e-12)  # T_R ~ R_min
    noise = [v for v in variants if v.axis == "noise"]
    assert len(noise) == 1 and noise[0].jitter > 0 and noise[0].time_step(mat, R) == variants[0].time_step(mat, R)
    assert len({v.name for v in variants}) == len(variants)
    (fast,) = [v for v in variants if v.fast_math]  # the production settings with fast math, drawdown only
    assert (fast.precision, fast.dt_fraction, fast.axis) == ("float32", 0.2, "combined")
    assert fast.describe().endswith("fast math") and not any(v.fast_math for v in to.build_variants())
    with pytest.raises(ValueError):
        to.build_variants(level="bogus")


def test_the_fast_math_variant_reaches_the_simulator():
    """The drawdown variant with fast math builds its Simulator with fast_math=True, the others without (a
    grid of spheres in the upper box stands in for a settled packing)."""
    from warp_dem.scenes import DrawdownConfig

    config = DrawdownConfig(coarse_graining=2.5, particle_count=600)
    d = 2.0 * config.diameter_max * config.coarse_graining
    grid = np.stack(np.meshgrid(np.arange(-2, 3) * d, [0.0], 0.05 + np.arange(3) * d, indexing="ij"), -1)
    positions = grid.reshape(-1, 3)
    packing = dict(positions=positions, radii=np.full(len(positions), 0.25 * d), upper_height=0.3)
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    variants = {v.name: v for v in to.build_variants(level="drawdown")}
    for name, expected in (("f32 dt 20% fast", True), ("f32 dt 20%", False), ("reference", False)):
        dd = to.build_variant_drawdown(config, law, packing, variants[name])
        assert dd.sim.fast_math is expected, name
        assert dd.model.precision == variants[name].precision


# ---------------------------------------------------------------------------------------------- two-body measurements


@pytest.mark.parametrize("kind", ["pair", "wall"])
def test_simulated_elastic_impact_matches_closed_form_hertz(kind):
    """At 2.5% of the Rayleigh time in float64 the measurement reproduces Hertz within 0.1% (exact: 0.02%)."""
    mat = study_material(restitution=1.0)
    m, r, e, _ = to.impact_effective(mat, R, kind)
    dt = 0.025 * to.material_rayleigh_time(mat, R)
    res = to.simulate_impact(mat, R, SPEED, kind=kind, dt=dt, precision="float64", timing_repeats=0)
    assert res.restitution == pytest.approx(1.0, abs=1e-4)
    assert res.contact_time == pytest.approx(to.hertz_contact_time(m, r, e, SPEED), rel=1e-3)
    assert res.peak_force == pytest.approx(to.hertz_peak_force(m, r, e, SPEED), rel=1e-3)
    assert res.peak_overlap == pytest.approx(to.hertz_peak_overlap(m, r, e, SPEED), rel=1e-3)
    exact = to.impact_theory(mat, R, SPEED, kind)
    assert res.contact_time == pytest.approx(exact.contact_time, rel=2e-4)  # second order: ~3e-5 here
    assert res.peak_force == pytest.approx(exact.peak_force, rel=2e-4)


def test_simulated_damped_impact_matches_exact_solution():
    """e = 0.2: within 2% of the exact solution at 2.5% T_R; the error grows with dt."""
    mat = study_material(restitution=0.2)
    th = to.impact_theory(mat, R, SPEED, "pair")
    t_r = to.material_rayleigh_time(mat, R)
    fine = to.simulate_impact(mat, R, SPEED, kind="pair", dt=0.025 * t_r, timing_repeats=0)
    coarse = to.simulate_impact(mat, R, SPEED, kind="pair", dt=0.4 * t_r, timing_repeats=0)
    for q in to.IMPACT_QUANTITIES:
        assert to.relative_error(getattr(fine, q), getattr(th, q)) < 0.02, q
    assert to.relative_error(coarse.peak_force, th.peak_force) > to.relative_error(fine.peak_force, th.peak_force)
    assert fine.steps > 0 and math.isnan(fine.run_time)  # timing skipped


def test_two_body_level_rows():
    mat = study_material()
    variants = [v for v in to.build_variants(level="two-body") if v.name in ("reference", "dt 40%", "E x0.01")]
    rows = to.run_two_body_level(variants, mat, radius=R, speed=SPEED, timing_repeats=2)
    ref, coarse, soft = rows
    assert ref["err_ref_max"] == 0.0 and ref["speedup"] == pytest.approx(1.0)
    assert coarse["speedup"] > 3.0  # 16x fewer steps; generous for timing noise
    # A 100x softer material lengthens the contact by 100^(2/5) = 6.3x: a >400% error against Hertz.
    assert soft["err_theory_contact_time"] > 4.0
    assert soft["err_theory_restitution"] < 0.05
    assert "theory_pair" in ref and "theory_wall" in ref


# ---------------------------------------------------------------------------------------------- errors and fronts


def test_relative_and_curve_errors():
    assert to.relative_error(1.1, 1.0) == pytest.approx(0.1)
    assert math.isnan(to.relative_error(1.0, 0.0))
    assert math.isnan(to.absolute_error(float("nan"), 1.0))
    t = np.linspace(0.0, 1.0, 11)
    t2 = np.linspace(0.0, 1.2, 7)  # different sampling and range: compared on [0, 1]
    assert to.curve_l2(t, t, t2, t2) == pytest.approx(0.0, abs=1e-12)
    assert to.curve_l2(t, t, t2, t2 + 0.1) == pytest.approx(0.1, rel=1e-9)
    assert to.curve_l2(t, np.zeros(11), t, 0.1 * np.ones(11), samples=1000) == pytest.approx(0.1)


def test_time_to_fraction_and_drawdown_errors():
    t = np.linspace(0.0, 1.0, 101)
    y = np.minimum(t, 0.5)  # reaches its final 0.5 at t = 0.5; 90% (0.45) at t = 0.45
    assert to.time_to_fraction(t, y) == pytest.approx(0.45, abs=1e-9)
    assert math.isnan(to.time_to_fraction(t, np.zeros_like(t)))
    ref = dict(mass_loss=0.5, shear_angle_deg=60.0, angle_of_repose_deg=35.0, flow_time_s=0.5, run_time=10.0,
               times=t.tolist(), mass_loss_series=y.tolist(), di_series=(0.5 * y).tolist())
    row = dict(ref, mass_loss=0.45, shear_angle_deg=62.0, flow_time_s=float("nan"), run_time=2.0,
               mass_loss_series=(0.9 * y).tolist())
    err = to.drawdown_errors(row, ref)
    assert err["err_mass_loss"] == pytest.approx(0.05) and err["err_shear_angle_deg"] == pytest.approx(2.0)
    assert err["err_angle_of_repose_deg"] == 0.0 and math.isnan(err["err_flow_time_s"])
    assert err["err_t90_s"] == pytest.approx(0.0, abs=1e-9) and err["speedup"] == pytest.approx(5.0)
    assert err["err_di_curve"] == 0.0 and err["err_mass_loss_curve"] > 0.0


def test_pareto_front_on_synthetic_points():
    cost = np.array([1.0, 2.0, 3.0, 4.0, 2.5, 1.0, np.nan])
    error = np.array([0.5, 0.2, 0.3, 0.01, 0.2, 0.6, 0.0])
    mask = to.pareto_front(cost, error)
    # (3, 0.3) is beaten by (2, 0.2); (2.5, 0.2) by (2, 0.2); (1, 0.6) by (1, 0.5); NaN never on the front.
    assert mask.tolist() == [True, True, False, True, False, False, False]
    # Duplicates are both on the front (neither strictly beats the other).
    assert to.pareto_front([1.0, 1.0], [0.1, 0.1]).tolist() == [True, True]
    rng = np.random.default_rng(0)
    c, e = rng.random(200), rng.random(200)
    m = to.pareto_front(c, e)
    order = np.argsort(c[m])
    assert np.all(np.diff(e[m][order]) < 0)  # the front is a strictly descending staircase


def test_tables_and_plot(tmp_path):
    rows = [dict(name="reference", axis="reference", run_time=10.0, err=0.0),
            dict(name="dt 10%", axis="dt", run_time=2.0, err=1e-3),
            dict(name="float32", axis="precision", run_time=9.0, err=1e-5)]
    text = to.markdown_table(rows, [("name", "variant", str), ("run_time", "run [s]", ".3g"), ("err", "err", ".1e")])
    assert text.splitlines()[0] == "| variant | run [s] | err |" and "| dt 10% | 2 | 1.0e-03 |" in text
    path = to.plot_pareto(rows, [("err", "error [-]")], tmp_path / "p.png")
    assert path.exists() and path.stat().st_size > 1000


def _speed_accuracy_script():
    """benchmarks/speed_accuracy.py as a module (it is a script, not part of the package)."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "speed_accuracy.py"
    spec = importlib.util.spec_from_file_location("speed_accuracy_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_tabulate_only_refuses_a_reference_of_other_settings(tmp_path):
    """``speed_accuracy.py --tabulate-only`` names the settings that differ from the stored reference's
    instead of silently tabulating nothing (the keys would all miss)."""
    import json

    script = _speed_accuracy_script()
    variants = tmp_path / "drawdown" / "variants"
    variants.mkdir(parents=True)
    args = ["--preset", "quick", "--device", "cpu", "--end-time", "0.05", "--tabulate-only", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match="no stored reference"):
        script.main(args)
    (variants / "reference.json").write_text(json.dumps({"key": "x", "payload": {"device": "cuda:0 (GPU)",
                                                                                  "end_time": 0.6}}))
    with pytest.raises(SystemExit, match="end_time"):
        script.main(args)


def test_impact_inputs_and_fractions_are_checked_by_name():
    material = wd.Material(density=2750.0, young_modulus=3e8, poisson_ratio=0.3, restitution=0.2)
    with pytest.raises(ValueError, match="speed"):
        to.hertz_contact_time(1e-4, 1e-3, 1e8, -1.0)  # a complex number before
    with pytest.raises(ValueError, match="radius"):
        to.impact_theory(material, 0.0, 1.0)
    with pytest.raises(ValueError, match="restitution"):
        to.impact_theory(wd.Material(restitution=0.0), 3e-3, 1.0)  # no separation: an IndexError before
    with pytest.raises(ValueError, match="fraction"):
        to.time_to_fraction([0.0, 1.0], [0.0, 1.0], fraction=1.5)
    not_first = [v for v in to.build_variants(level="two-body") if v.axis != "reference"][:1]
    with pytest.raises(ValueError, match="reference"):
        to.run_two_body_level(not_first, material)


def test_a_variant_coarse_grains_on_top_of_the_configs_own():
    from warp_dem.scenes import DrawdownConfig

    config = DrawdownConfig(coarse_graining=1.5)
    cg2 = next(v for v in to.build_variants(level="drawdown") if v.coarse_graining == 2.0)
    out = to.variant_drawdown_config(config, cg2)
    assert out.coarse_graining == 3.0
    radius = 0.5 * config.diameter_min * 3.0
    assert out.dt == pytest.approx(cg2.dt_fraction * to.material_rayleigh_time(config.particle_material(), radius))


def test_stored_runs_are_not_replaced_and_the_reference_is_not_skipped(tmp_path):
    """A run with other settings into the same --out is refused before any work (it replaced the stored
    reference); a truncated file is reported, not a JSONDecodeError; the reference cannot be skipped."""
    import json

    script = _speed_accuracy_script()
    variants = tmp_path / "drawdown" / "variants"
    variants.mkdir(parents=True)
    stored = json.dumps({"key": "another card's", "payload": {}, "row": {}})
    (variants / "reference.json").write_text(stored)
    args = ["--level", "drawdown", "--preset", "quick", "--device", "cpu", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match="holds a run of 'reference' with other settings"):
        script.main(args)
    assert (variants / "reference.json").read_text() == stored
    with pytest.raises(SystemExit, match="reference cannot be skipped"):
        script.main(args + ["--skip", "reference"])
    (variants / "reference.json").write_text(stored[:20])
    with pytest.raises(SystemExit, match="cannot be read"):
        script.main(args + ["--tabulate-only"])


def test_only_names_of_the_other_level_are_refused():
    """``--level two-body --only "CG 1.5"`` ran the reference alone, silently (CG is a drawdown variant); under
    --level all a name of either level is taken."""
    from warp_dem import tradeoff as to

    script = _speed_accuracy_script()
    two_body = to.build_variants(level="two-body")
    with pytest.raises(SystemExit, match=r"not variants of --level two-body"):
        script._select(two_body, ["CG 1.5"], [], "two-body")
    kept = script._select(two_body, ["CG 1.5", "dt 10%"], [], None)
    assert sorted(v.name for v in kept) == ["dt 10%", "reference"]


def test_markdown_table_takes_nan_counts_and_pipes():
    """The "d" format raised on NaN (int(nan)); a "|" in a name split its row into one column too many."""
    from warp_dem.tradeoff import markdown_table

    text = markdown_table([{"name": "CG 1.5 | f32", "steps": math.nan}, {"name": "ref", "steps": 12.0}],
                          [("name", "variant", ".3g"), ("steps", "steps", "d")])
    rows = text.splitlines()
    assert rows[2] == "| CG 1.5 \\| f32 | - |" and rows[3] == "| ref | 12 |"


@pytest.mark.parametrize("kw, name", [
    (dict(precisions=("float16",)), "precision"), (dict(dt_fractions=(-0.1,)), "dt_fraction"),
    (dict(dt_fractions=(0.0,)), "dt_fraction"), (dict(young_scales=(-1.0,)), "young_scale"),
    (dict(level="drawdown", coarse_grainings=(0.5,)), "coarse_graining"), (dict(skin_factors=(-1.0,)), "skin_factor"),
])
def test_bad_variant_settings_are_refused_when_built(kw, name):
    """They surfaced later, inside the Simulator or as a bogus speed-up (a negative skin named `skin`)."""
    from warp_dem.tradeoff import build_variants

    with pytest.raises(ValueError, match=f"^{name}="):
        build_variants(**kw)


def test_results_json_is_strict_json_and_variants_keep_nan(tmp_path):
    """A flow time that never came (NaN) was written as a bare ``NaN`` into results.json, which strict JSON
    readers (jq, JavaScript, json.loads(parse_constant=...)) refuse; it is null there, and the stored variants
    read back as the floats written."""
    import json

    script = _speed_accuracy_script()
    rows = [dict(name="reference", flow_time_s=float("nan"), mass_loss=np.float32(0.25))]
    script._write_json(tmp_path / "results.json", dict(rows=rows), strict=True)
    text = (tmp_path / "results.json").read_text()
    strict = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert strict["rows"][0]["flow_time_s"] is None
    assert strict["rows"][0]["mass_loss"] == 0.25
    script._write_json(tmp_path / "variant.json", dict(row=rows[0]))
    assert math.isnan(json.loads((tmp_path / "variant.json").read_text())["row"]["flow_time_s"])


def test_a_drawdown_variant_measures_as_the_summaries_do():
    """``run_drawdown_variant`` takes H0 over the slot's strip (as ``derive_series``) and SA / AoR with the
    summaries' ``final_angles``. The columns over the slot stand two grains taller than the rest, so H0 is their
    top (z + r of the top grain, to float32 rounding: 1e-6 relative), not the width's mean, which is lower."""
    from warp_dem.scenes import DrawdownConfig
    from warp_dem.scenes.batch import final_angles

    config = DrawdownConfig(coarse_graining=2.5, particle_count=600)
    r = 0.5 * config.diameter_max * config.coarse_graining
    xs = (np.arange(13) - 6) * 2.0 * r
    tall = np.abs(xs) < 0.5 * config.slot_width + 2.0 * r
    layers = [(x, 0.0, 0.02 + k * 2.0 * r) for x, t in zip(xs, tall) for k in range(4 if t else 2)]
    positions = np.array(layers)
    packing = dict(positions=positions, radii=np.full(len(positions), r), upper_height=0.3)
    law = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.8))
    variant = {v.name: v for v in to.build_variants(level="drawdown")}["f32 dt 20%"]
    dd = to.build_variant_drawdown(config, law, packing, variant)
    res = to.run_drawdown_variant(dd, end_time=0.01, sample_period=0.005, relax_time=0.0)
    assert res["fill_height"] == pytest.approx(0.02 + 6.0 * r + r, rel=1e-6)
    final = res["final_state"]
    angles = final_angles(config, dd.upper, dd.lower, final["positions"], final["radii"], final["velocities"])
    assert res["shear_angle_deg"] == angles["shear"]["chord_deg"] or (
        np.isnan(res["shear_angle_deg"]) and np.isnan(angles["shear"]["chord_deg"]))
    assert res["angle_of_repose_deg"] == angles["repose"]["aor_deg"] or (
        np.isnan(res["angle_of_repose_deg"]) and np.isnan(angles["repose"]["aor_deg"]))
    assert 0.0 <= res["di_series"][0] < 0.01
