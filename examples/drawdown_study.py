"""The drawdown study of Huynh, Nguyen & Indraratna (2025), batched on one device, and its report.

Two steps, so the expensive one can run on a GPU machine and the report here:

    python examples/drawdown_study.py run --device cuda:0 --out study/          # all cases -> study/study.json
    python examples/drawdown_study.py report study/ --docs docs/                 # docs/validation.md, .json, PNGs
    python examples/drawdown_study.py checks slot/ sens/ --base study/ --docs docs/  # geometry + sensitivity

Cases: cohesionless Hertz; SJKR with CED in {0, 5, 10, 15, 18}e5 J/m^3; ELB with ST in
{0, 0.3, 0.75, 1.0, 1.5, 1.8, 2.0} N/m; each at mu_r in {0.1, 0.2, 0.3}. The cohesionless
case is ELB with ST = 0, which reproduces the non-cohesive law bit for bit
(tests/test_cohesion.py::test_zero_strength_is_bitwise_noncohesive), so it runs inside the ELB
batch; SJKR with CED = 0 is a second, independent cohesionless run. All worlds share one
packing, settled without cohesion (``settle_law="hertz"``).

``run`` also times the paper-scale case (ELB, ST 1.8 N/m, mu_r 0.2) alone, end to end.
``--smoke`` shrinks everything (particles, times, case list) for a CPU check of the pipeline; an option
given with it (``--st``, ``--ced``, ``--rolling``, ``--preset``, ``--particles``, ``--end-time``) wins.
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from warp_dem.cli_args import positive_float, positive_int, quiet_warp
from warp_dem.io.results import jsonable
from warp_dem.simulator import FORCE_MODE_CHOICES

ELB_ST = (0.0, 0.3, 0.75, 1.0, 1.5, 1.8, 2.0)  # N/m
SJKR_CED = (0.0, 5e5, 10e5, 15e5, 18e5)  # J/m^3
ROLLING = (0.1, 0.2, 0.3)
# SJKR contact-area rule of the study: "paper" (a = sqrt(R* delta)) reproduces the study's SJKR row (it
# drains: 48% in the quick preset on CPU); the exact intersection circle (twice the force) blocks the
# slot (2.5%). See docs/validation.md.
SJKR_AREA = "paper"
BEST = {"hertz": ("elb", 0.0), "elb": ("elb", 1.8), "sjkr": ("sjkr", 18e5)}  # the study's best-fit cases, mu_r 0.2

# Table 2 of the study (final stage): experiment, ELB (ST 1.8, mu_r 0.2), SJKR (CED 18e5, mu_r 0.2).
TABLE2 = {
    "shear_angle_deg": {"experiment": 66.0, "elb": 67.0, "sjkr": 58.0},
    "angle_of_repose_deg": {"experiment": 38.0, "elb": 33.0, "sjkr": 40.0},
    "flow_time_s": {"experiment": 1.2, "elb": 1.1, "sjkr": 1.7},
    "mass_loss_pct": {"experiment": 41.2, "elb": 46.5, "sjkr": 62.3},
}


def _docs_folder(named, cases, report):
    """The folder a report is written to (made): ``named``, or docs/ unless it holds ``report`` and ``cases`` are
    smaller than paper scale (a --smoke or --particles run would replace the committed paper-scale report)."""
    docs = pathlib.Path(named or "docs")
    small = sorted({_scale(e) for e in cases} - {"paper-scale"})
    if named is None and small and (docs / report).exists():
        raise ValueError(f"{docs / report} exists and this record holds {', '.join(small)} cases (a --smoke "
                         "or --particles run): name the folder with --docs to write its report (there or elsewhere)")
    docs.mkdir(parents=True, exist_ok=True)
    return docs


def _scale(result) -> str:
    """ "paper-scale" for the study's 27,000 particles, else the case's particle count (a --smoke or --set run)."""
    n = result.get("particles")
    return "paper-scale" if n in (None, 27000) else f"{int(n):,}-particle"


# What --smoke runs where the command line gives nothing else.
SMOKE = {"strengths": ((0.0, 1.8), (0.0, 18e5)), "rolling": "0.2", "preset": "quick", "particles": 300,
         "end_time": 0.2, "settle_max_time": 0.3, "settle_min_time": 0.1, "stop_min_time": 0.05}
RUN_DEFAULTS = {"rolling": ",".join(f"{m:g}" for m in ROLLING), "preset": "paper", "end_time": 2.0}


def study_cases(smoke=False, overrides=None, rolling=ROLLING, preset="paper", strengths=None, sjkr_area=SJKR_AREA):
    """The study's case list as warp_dem.sweep.Case objects (ELB batch first, then SJKR)."""
    from warp_dem.sweep import Case

    over = dict(overrides or {})
    elb_over, sjkr_over = _for_model(over, "elb"), _for_model(over, "sjkr")
    st, ced = strengths if strengths is not None else (ELB_ST, SJKR_CED)
    mu = tuple(rolling)
    if smoke:
        st, ced, mu, preset = (0.0, 1.8), (0.0, 18e5), (0.2,), "quick"
    elb = [Case(model="elb", surface_tension=s, rolling_friction=m, preset=preset, overrides=elb_over)
           for s in st for m in mu]
    sjkr_over = {"area": sjkr_area, **sjkr_over}  # a --set area=... wins over --sjkr-area
    sjkr = [Case(model="sjkr", ced=c, rolling_friction=m, preset=preset, overrides=sjkr_over) for c in ced for m in mu]
    return elb, sjkr


def _for_model(overrides, model):
    """``overrides`` without those ``model`` does not use (``--set liquid_fraction=...`` leaves the SJKR cases
    alone: the runner refuses an override that would change nothing but a case's id)."""
    from warp_dem.scenes.batch import MODEL_ONLY_OVERRIDES

    return {k: v for k, v in overrides.items() if model in MODEL_ONLY_OVERRIDES.get(k, (model,))}


def parse_settings(items):
    """``["slot_width=0.1,0.14", "gate_speed=0.8:1.6:0.8"]`` -> {"slot_width": [0.1, 0.14], "gate_speed": [0.8, 1.6]}.

    Values as for ``warp-dem sweep`` (:func:`warp_dem.sweep.parse_values`): a list ``a,b``, a range
    ``start:stop:step`` or one value; numbers where they parse, else strings.
    """
    from warp_dem.sweep import parse_values

    out = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or not name.strip() or not values.strip():
            raise SystemExit(f"--set {item!r}: expected NAME=VALUE[,VALUE...] (a DrawdownConfig field)")
        try:
            out[name.strip()] = parse_values(values, f"--set {name.strip()}", kind="auto")
        except ValueError as exc:
            raise SystemExit(str(exc)) from None
    return out


def expand_overrides(cases, settings):
    """Every case once per combination of the ``settings`` values (cross product), as extra overrides."""
    import dataclasses
    import itertools

    out = []
    for case in cases:
        names = list(_for_model(settings, case.model))  # a setting the model does not use multiplies nothing
        for combo in itertools.product(*(settings[n] for n in names)):
            over = dict(case.overrides)
            over.update(zip(names, combo))
            out.append(dataclasses.replace(case, overrides=over))
    return out


def build_cases(args):
    """(overrides, ELB cases, SJKR cases) of a parsed ``run`` command line."""
    from warp_dem.sweep import parse_values

    defaults = dict(RUN_DEFAULTS, **(SMOKE if args.smoke else {}))

    def given(name):
        value = getattr(args, name)
        return defaults.get(name) if value is None else value

    over = {"settle_law": "hertz", "end_time": given("end_time")}
    if args.smoke:
        over.update({k: SMOKE[k] for k in ("settle_max_time", "settle_min_time", "stop_min_time")})
    if given("particles"):
        over["particle_count"] = given("particles")
    if args.cache_dir:
        over["cache_dir"] = args.cache_dir
    settings = parse_settings(args.set) if args.set else {}
    # A --set of one value applies to every case, the single paper-scale case included; several values
    # multiply the study's cases (below).
    over.update({name: values[0] for name, values in settings.items() if len(values) == 1})
    settings = {name: values for name, values in settings.items() if len(values) > 1}
    strengths = SMOKE["strengths"] if args.smoke else None
    if args.subset:
        strengths = ((0.0, 1.8, 2.0), (18e5,))
    if args.st is not None or args.ced is not None:  # one given: the other model keeps its list

        def values(text, flag, default):  # None: not given; "": no case of that model
            if text is None:
                return default
            return tuple(_parsed(parse_values, text, flag)) if text else ()

        default_st, default_ced = strengths or (ELB_ST, SJKR_CED)
        strengths = (values(args.st, "--st", default_st), values(args.ced, "--ced", default_ced))
    rolling = _parsed(parse_values, given("rolling"), "--rolling")
    try:
        elb, sjkr = study_cases(False, over, rolling, given("preset"), strengths, args.sjkr_area)
    except ValueError as exc:  # a strength or friction out of range: the Case names it
        raise SystemExit(f"run: {exc}") from None
    if settings:
        elb, sjkr = expand_overrides(elb, settings), expand_overrides(sjkr, settings)
    if not elb and not sjkr:
        raise SystemExit("no cases to run: --st and --ced are both empty")
    return over, elb, sjkr


def _parsed(parse_values, text, flag):
    """``parse_values(text, flag)``, a bad value ending the command with its message (no traceback)."""
    try:
        values = parse_values(text, flag)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    if not values:
        raise SystemExit(f"{flag}: expected at least one value")
    return values


def run(args):
    import warp as wp

    quiet_warp()
    from warp_dem.scenes.batch import drawdown_runner
    from warp_dem.scenes.drawdown import SCENE_SIM_OPTIONS

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    over, elb, sjkr = build_cases(args)
    sim_options = {"force_mode": args.force_mode} if args.force_mode else {}
    if args.fast_math:
        sim_options["fast_math"] = True
    sim_options = sim_options or None
    record = {"device": str(wp.get_device(args.device)), "warp": wp.__version__, "overrides": over,
              "force_mode": args.force_mode or SCENE_SIM_OPTIONS["force_mode"], "fast_math": args.fast_math,
              "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "batches": [], "cases": []}

    def save():
        tmp = out / "study.json.tmp"
        tmp.write_text(json.dumps(jsonable(record)))
        tmp.replace(out / "study.json")

    if not args.skip_single:
        from warp_dem.sweep import Case

        single = Case(model="elb", surface_tension=1.8, rolling_friction=0.2, preset=(elb or sjkr)[0].preset,
                      overrides=_for_model(over, "elb"))
        t0 = time.perf_counter()
        res = drawdown_runner([single], args.device, sim_options)[0]
        wall = time.perf_counter() - t0
        if isinstance(res, Exception):
            raise res
        record["single_case"] = {"wall_time_s": wall, **{k: v for k, v in res.items() if k != "series"}}
        print(f"single {_scale(res)} case (ELB 1.8, mu_r 0.2): {wall:.1f} s end to end "
              f"(run {res.get('run_wall_time_s', float('nan')):.1f} s)", flush=True)
        save()
    for name, cases in (("elb", elb), ("sjkr", sjkr)):
        if not cases:
            continue
        t0 = time.perf_counter()
        results = drawdown_runner(cases, args.device, sim_options)
        wall = time.perf_counter() - t0
        modes = sorted({r["force_mode"] for r in results if isinstance(r, dict)})
        record["batches"].append({"model": name, "cases": len(cases), "wall_time_s": wall, "force_modes": modes})
        for case, res in zip(cases, results):
            if isinstance(res, Exception):
                record["cases"].append({"case": case.to_dict(), "error": repr(res)})
                continue
            record["cases"].append({"case": case.to_dict(), **res})
        print(f"{name} batch: {len(cases)} cases in {wall:.1f} s ({3600 * len(cases) / wall:.0f} cases/hour)",
              flush=True)
        save()
    record["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    save()
    print_table(record)
    return 0


def strength(case):
    """CED [J/m^3] of an SJKR case or ST [N/m] of an ELB case (0 when unset)."""
    return float(case.get("surface_tension" if case["model"] == "elb" else "ced") or 0.0)


def case_label(entry):
    c = entry["case"]
    if c["model"] == "elb":
        return ("hertz" if strength(c) == 0 else "elb"), strength(c)
    return "sjkr", strength(c)


def print_table(record):
    print(f"{'model':6s} {'strength':>9s} {'mu_r':>5s} {'mass loss':>9s} {'SA':>6s} {'AoR':>6s} {'flow t':>7s}")
    for e in record["cases"]:
        if "error" in e:
            print(e["case"], e["error"])
            continue
        c = e["case"]
        print(f"{c['model']:6s} {strength(c):9.3g} {c['rolling_friction']:5.2f} "
              f"{_num(e.get('mass_loss')):9.3f} {_num(e.get('shear_angle_deg')):6.1f} "
              f"{_num(e.get('angle_of_repose_deg')):6.1f} {_num(e.get('flow_time_s')):7.2f}")


def area_of(case):
    """SJKR area rule of a case ("intersection" when not overridden, the library default)."""
    return (case.get("overrides") or {}).get("area", "intersection") if case["model"] == "sjkr" else ""


def report_area(record):
    """The SJKR area rule the report shows: the study's (``SJKR_AREA``) where any SJKR case ran it, else the
    rule the SJKR cases ran (``run --sjkr-area intersection``)."""
    areas = {area_of(e["case"]) for e in record["cases"] if e["case"]["model"] == "sjkr"}
    return SJKR_AREA if SJKR_AREA in areas or not areas else sorted(areas)[0]


def usable(entry, model, area=SJKR_AREA):
    """True unless an SJKR case uses another area rule than ``area`` (figures show one rule)."""
    return model != "sjkr" or area_of(entry["case"]) == area


def find(record, model, value, mu_r=0.2, area=SJKR_AREA):
    for e in record["cases"]:
        c = e["case"]
        if model == "sjkr" and area_of(c) != area:
            continue
        if c["model"] == model and abs(strength(c) - value) < 1e-9 and abs(c["rolling_friction"] - mu_r) < 1e-9:
            return e
    return None


def _num(x):
    return float("nan") if x is None else float(x)


def load_record(paths):
    """One study record from one or more run outputs (directories or study.json files), cases concatenated.

    Runs split over several device calls (e.g. one per rolling friction) report as one study; the
    single-case timing is taken from the first run that has it.
    """
    paths = [paths] if isinstance(paths, (str, pathlib.Path)) else list(paths)
    merged = None
    for p in paths:
        p = pathlib.Path(p)
        path = p if p.is_file() else p / "study.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not found (give folders written by `drawdown_study.py run`, or their "
                                    "study.json)")
        rec = json.loads(path.read_text())
        rec.setdefault("batches", [])
        if merged is None:
            merged = dict(rec, sources=[str(p)])
            continue
        merged["sources"].append(str(p))
        merged["cases"] = merged["cases"] + rec["cases"]
        merged["batches"] = merged["batches"] + rec["batches"]
        if "single_case" in rec and "single_case" not in merged:
            merged["single_case"] = rec["single_case"]
        merged["finished"] = rec.get("finished", merged.get("finished"))
    return merged


def study_cases_only(record):
    """``record`` with only the cases of its study geometry: the report's table and figures compare
    cohesion strengths in one scene. Returns (record, dropped).

    The study geometry is the set of scene inputs, other than mu_r, that most cases change from the
    defaults (none for a study in the default scene; slot_width 0.12 for the 120 mm runs), with the
    procedure most of them ran (preset, end time, particle count, settling and stopping times:
    ``study_checks.procedure``); cases that change anything else (``run --set`` sweeps merged in, runs of
    another length or size) are dropped.
    """
    import collections

    import study_checks

    def inputs(e):  # the scene's changes and the procedure (preset, end time, particles, ...): one experiment
        return (frozenset((k, v) for k, v in study_checks.perturbation(e).items() if k != "rolling_friction"),
                study_checks.procedure(e))

    counts = collections.Counter(inputs(e) for e in record["cases"])
    if not counts:
        return record, 0
    geometry = max(counts, key=lambda g: (counts[g], -len(g[0])))  # ties: the fewer changes
    keep = [e for e in record["cases"] if inputs(e) == geometry]
    return (dict(record, cases=keep, study_inputs=dict(geometry[0]),
                 study_procedure=study_checks.describe_procedure(geometry[1])), len(record["cases"]) - len(keep))


def report(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    record = load_record(args.dir)
    record, dropped = study_cases_only(record)
    if record.get("study_inputs"):
        print(f"study scene: the defaults with {record['study_inputs']}")
    if dropped:
        print(f"left out {dropped} case(s) that change another scene input (--set runs: see the checks command) "
              f"or ran another procedure than the study's ({record['study_procedure']})")
    ok = [e for e in record["cases"] if "error" not in e]
    docs = _docs_folder(args.docs, ok, "validation.md")
    area = report_area(record)
    if area != SJKR_AREA:
        print(f"the SJKR cases ran the {area!r} area rule, not the study's {SJKR_AREA!r}: the report shows theirs")

    # One record per case: model, CED, ST, mu_r, the summary fields and the time series.
    per_case = []
    for e in ok:
        c = e["case"]
        per_case.append({"model": case_label(e)[0], "ced": float(c.get("ced") or 0.0),
                         "surface_tension": float(c.get("surface_tension") or 0.0), "mu_r": c["rolling_friction"],
                         **{k: v for k, v in e.items() if k != "case"}})
    (docs / "validation.json").write_text(json.dumps(jsonable(per_case), indent=1))

    # SA and AoR against cohesion (Fig. 4 and Fig. 18 trends).
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharey="row")
    mus = sorted({e["case"]["rolling_friction"] for e in ok})
    color = {mu: f"C{k}" for k, mu in enumerate(mus)}  # one colour per mu_r in both panels
    for col, model, xlabel, scale in ((0, "elb", "ST [N/m]", 1.0), (1, "sjkr", "CED [1e5 J/m$^3$]", 1e-5)):
        for mu in mus:
            members = [e for e in ok if e["case"]["model"] == model and e["case"]["rolling_friction"] == mu
                       and usable(e, model, area)]
            if model == "sjkr" and members and not any(strength(e["case"]) == 0 for e in members):
                members += [e for e in ok if case_label(e)[0] == "hertz" and e["case"]["rolling_friction"] == mu]
            rows = sorted((strength(e["case"]) * scale if e["case"]["model"] == model else 0.0,
                           _num(e.get("shear_angle_deg")), _num(e.get("angle_of_repose_deg"))) for e in members)
            if not rows:
                continue
            x, sa, aor = np.array(rows).T
            axes[0, col].plot(x, sa, "o-", color=color[mu], label=f"$\\mu_r$ = {mu:g}")
            axes[1, col].plot(x, aor, "s-", color=color[mu], label=f"$\\mu_r$ = {mu:g}")
        axes[1, col].set_xlabel(xlabel)
        axes[0, col].set_title(model.upper())
    exp = TABLE2["shear_angle_deg"]["experiment"], TABLE2["angle_of_repose_deg"]["experiment"]
    for col in range(2):
        axes[0, col].axhline(exp[0], color="k", ls=":", label="experiment")
        axes[1, col].axhline(exp[1], color="k", ls=":", label="experiment")
        axes[0, col].legend(fontsize=8)
    axes[0, 0].set_ylabel("shear angle SA [deg]")
    axes[1, 0].set_ylabel("angle of repose AoR [deg]")
    fig.tight_layout()
    fig.savefig(docs / "validation_angles.png", dpi=110)
    plt.close(fig)

    # Time series of the best-fit cases.
    series_keys = (("deformation_index", "DI [-]"), ("mass_loss", "mass loss [-]"),
                   ("volume_loss", "volumetric loss [-]"), ("bulk_density_upper", "bulk density upper [kg/m$^3$]"),
                   ("n_ca_all", "n$_{ca}$ system"), ("n_ca_upper", "n$_{ca}$ upper"))
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    plotted = 0
    for label, (model, value) in BEST.items():
        e = find(record, model, value)
        if e is None or "series" not in e:
            continue
        plotted += 1
        s = e["series"]
        t = np.asarray(s["time"], dtype=float)
        for ax, (key, ylabel) in zip(axes.flat, series_keys):
            if key in s:
                ax.plot(t, np.asarray(s[key], dtype=float), label=label.upper())
            ax.set_ylabel(ylabel)
            ax.set_xlabel("time after gate opening [s]")
    if plotted:
        axes.flat[0].legend()
    else:  # an empty figure would look like a plotting fault
        for ax in axes.flat:
            ax.text(0.5, 0.5, "no best-fit case with a series in this record", ha="center", va="center",
                    transform=ax.transAxes, color="0.4")
    fig.tight_layout()
    fig.savefig(docs / "validation_series.png", dpi=110)
    plt.close(fig)

    # Porosity and n_peak against cohesion (mu_r 0.2).
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for model, scale, name in (("elb", 1.0, "ELB: ST [N/m]"), ("sjkr", 1e-5, "SJKR: CED [1e5 J/m$^3$]")):
        rows = sorted((strength(e["case"]) * scale, _num(e.get("porosity_lower")), _num(e.get("n_peak")))
                      for e in ok if e["case"]["model"] == model and e["case"]["rolling_friction"] == 0.2
                      and usable(e, model, area))
        if rows:
            x, por, npk = np.array(rows).T
            axes[0].plot(x, por, "o-", label=name)
            axes[1].plot(x, npk, "s-", label=name)
    axes[0].set_ylabel("porosity of the heap's bottom layer [-]")
    axes[1].set_ylabel("n$_{peak}$ [-]")
    for ax in axes:
        ax.set_xlabel("cohesion")
        ax.legend()
    fig.tight_layout()
    fig.savefig(docs / "validation_fabric.png", dpi=110)
    plt.close(fig)

    write_markdown(record, docs)
    if args.notes:
        with open(docs / "validation.md", "a") as f:
            f.write("\n" + pathlib.Path(args.notes).read_text())
    print(f"wrote {docs / 'validation.md'}, validation.json and 3 figures")
    return 0


def _ours_value(entry, key):
    if entry is None:
        return float("nan")
    if key == "mass_loss_pct":
        return 100.0 * _num(entry.get("mass_loss"))
    return _num(entry.get(key))


def write_markdown(record, docs):
    area = report_area(record)
    ours = {label: find(record, *BEST[label], area=area) for label in ("elb", "sjkr", "hertz")}
    lines = ["# Validation: the drawdown study", "",
             f"Run on {record['device']} (Warp {record['warp']}), started {record['started']}; overrides "
             f"`{json.dumps(record['overrides'])}`."
             + (f" Cases compared: {record['study_procedure']}." if record.get("study_procedure") else ""), ""]
    for b in record["batches"]:
        lines.append(f"- {b['model'].upper()} batch: {b['cases']} cases in {b['wall_time_s']:.1f} s "
                     f"({3600 * b['cases'] / b['wall_time_s']:.0f} cases per hour).")
    if len(record["batches"]) > 1:
        total = sum(b["wall_time_s"] for b in record["batches"])
        count = sum(b["cases"] for b in record["batches"])
        lines.append(f"- All batches: {count} cases in {total:.0f} s ({total / 60:.1f} min), build and settling "
                     "included.")
    if record.get("sources"):
        lines.append(f"- Runs: {', '.join(f'`{s}`' for s in record['sources'])}.")
    if "single_case" in record:
        single = record["single_case"]
        lines.append(f"- The {_scale(single)} case alone (ELB ST 1.8, mu_r 0.2): {single['wall_time_s']:.1f} s "
                     "end to end.")
    lines += ["", "## Table 2, side by side (final stage, mu_r = 0.2)", "",
              f"| metric | experiment | study ELB (ST 1.8) | ours ELB | dev. | study SJKR (CED 18e5) | ours SJKR "
              f"({area} area rule) | dev. |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for key, ref in TABLE2.items():
        oe, osj = _ours_value(ours["elb"], key), _ours_value(ours["sjkr"], key)
        lines.append(f"| {key} | {ref['experiment']:g} | {ref['elb']:g} | {oe:.3g} | {oe - ref['elb']:+.3g} | "
                     f"{ref['sjkr']:g} | {osj:.3g} | {osj - ref['sjkr']:+.3g} |")
    hz = ours["hertz"]
    if hz is not None:
        lines += ["", f"Cohesionless (Hertz, mu_r 0.2): mass loss {100 * _num(hz.get('mass_loss')):.1f}% "
                  "(study: up to about 75%), SA "
                  f"{_num(hz.get('shear_angle_deg')):.1f} deg, AoR {_num(hz.get('angle_of_repose_deg')):.1f} deg."]
    lines += ["", "## All cases", "",
              "| model | CED [J/m^3] | ST [N/m] | mu_r | mass loss | SA [deg] | AoR [deg] | flow time [s] | porosity "
              "| n_peak | stop | SJKR area |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for e in record["cases"]:
        c = e["case"]
        if "error" in e:
            lines.append(f"| {c['model']} | {c.get('ced', '')} | {c.get('surface_tension', '')} | "
                         f"{c['rolling_friction']} | error: {e['error']} |||||||")
            continue
        lines.append(f"| {case_label(e)[0]} | {float(c.get('ced') or 0):.3g} | "
                     f"{float(c.get('surface_tension') or 0):.3g} | "
                     f"{c['rolling_friction']:g} | {_num(e.get('mass_loss')):.3f} | "
                     f"{_num(e.get('shear_angle_deg')):.1f} | {_num(e.get('angle_of_repose_deg')):.1f} | "
                     f"{_num(e.get('flow_time_s')):.2f} | {_num(e.get('porosity_lower')):.3f} | "
                     f"{_num(e.get('n_peak')):.2f} | {e.get('stop_reason', '')} | {area_of(c)} |")
    lines += ["", "![SA and AoR against cohesion](validation_angles.png)", "",
              "![Time series of the best-fit cases](validation_series.png)", "",
              "![Porosity and n_peak against cohesion](validation_fabric.png)", ""]
    (docs / "validation.md").write_text("\n".join(lines) + "\n")


def make_parser():
    """The command line: subcommands run, report, checks and best-geometry."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run every case (batched) and write DIR/study.json")
    r.add_argument("--device", default=None, help="Warp device, e.g. cpu, cuda:0 (default: CUDA when available)")
    r.add_argument("--out", required=True)
    r.add_argument("--end-time", type=positive_float("--end-time"), default=None,
                   help="longest run after gate opening [s] (default 2.0; --smoke 0.2)")
    r.add_argument("--particles", type=positive_int("--particles"), default=None,
                   help="particle count override (default: the preset's; --smoke 300)")
    r.add_argument("--cache-dir", default=None)
    r.add_argument("--rolling", default=None, help="rolling friction values, comma-separated (default 0.1,0.2,0.3; "
                                                   "--smoke 0.2)")
    r.add_argument("--preset", default=None, choices=("paper", "quick"),
                   help="scene preset (quick: coarse-grained; default paper, --smoke quick)")
    r.add_argument("--subset", action="store_true",
                   help="only the best-fit cases: ELB ST 0, 1.8, 2.0 and SJKR CED 18e5 (a CPU-sized study)")
    r.add_argument("--st", default=None,
                   help="ELB surface tensions [N/m], comma-separated (replaces the study's; '' runs no ELB case)")
    r.add_argument("--ced", default=None,
                   help="SJKR energy densities [J/m^3], comma-separated (replaces the study's; '' runs no SJKR case)")
    r.add_argument("--sjkr-area", default=SJKR_AREA, choices=("paper", "intersection"),
                   help="SJKR contact-area rule (default: the one that reproduces the study)")
    r.add_argument("--skip-single", action="store_true", help="skip the single-case timing")
    r.add_argument("--force-mode", default=None, choices=FORCE_MODE_CHOICES,
                   help="Simulator force_mode (default: the scene's, auto: contact below 262,144 particles, "
                        "particle above); bitwise the same results")
    r.add_argument("--fast-math", action="store_true",
                   help="Simulator fast_math=True: approximate division, square root and transcendentals on CUDA "
                        "(not bitwise the CPU's results)")
    r.add_argument("--smoke", action="store_true",
                   help="tiny CPU check of the pipeline: ELB ST 0, 1.8 and SJKR CED 0, 18e5 at mu_r 0.2, quick "
                        "preset, 300 particles before its 2.5x coarse graining (19 grains), 0.2 s: a check that the "
                        "pipeline runs, its metrics meaningless (the options given with it win)")
    r.add_argument("--set", action="append", default=[], metavar="NAME=V1[,V2...]",
                   help="DrawdownConfig override for every case, the single case too (repeatable; several values, "
                        "a,b or start:stop:step: every case once per value, cross product over repeated --set), "
                        "e.g. --set slot_width=0.10,0.14")
    rep = sub.add_parser("report", help="write docs/validation.md, validation.json and figures from DIR")
    rep.add_argument("dir", nargs="+", help="the run's output directory (or its study.json); several are merged")
    rep.add_argument("--docs", default=None, help="folder for validation.md and its figures (default docs; a smaller "
                     "run than paper scale must name it where docs/validation.md exists)")
    rep.add_argument("--notes", default=None, help="markdown file appended to validation.md (the discussion)")
    chk = sub.add_parser("checks", help="slot-width / liquid-fraction sweep and sensitivity table from run DIRs")
    chk.add_argument("dirs", nargs="+", help="run output directories (or study.json files) made with --set")
    chk.add_argument("--base", action="append", default=[], help="run holding the unperturbed ELB 1.8 case")
    chk.add_argument("--docs", default=None, help="folder for validation_checks.md and its figure (default docs; a "
                     "smaller run than paper scale must name it where docs/validation_checks.md exists)")
    chk.add_argument("--note", default="", help="a sentence placed under the title (scale, device)")
    bst = sub.add_parser("best-geometry", help="print 'SLOT_WIDTH LIQUID_FRACTION SCORE' of the best-scoring "
                                               "paper-preset geometry of run DIRs (exit 1 if none is scored)")
    bst.add_argument("dirs", nargs="+", help="run output directories (or study.json files)")
    bst.add_argument("--preset", default="paper", choices=("paper", "quick"))
    return p


def main(argv=None):
    args = make_parser().parse_args(argv)
    try:
        return _command(args)
    except (FileNotFoundError, ValueError) as exc:  # a missing run folder, a bad --set: one line, not a traceback
        print(f"drawdown_study.py {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _command(args):
    if args.command == "best-geometry":
        import study_checks

        best = study_checks.best_geometry(study_checks.load_cases(args.dirs), args.preset)
        if best is None:
            print(f"no {args.preset} geometry with Hertz, ELB 1.8 and ELB 2.0 at mu_r 0.2 in {args.dirs}",
                  file=sys.stderr)
            return 1
        print(f"{best[0]:g} {best[1]:g} {best[2]:.1f}")
        return 0
    if args.command == "checks":
        import study_checks

        cases = study_checks.load_cases(args.dirs)
        docs = _docs_folder(args.docs, cases + study_checks.load_cases(args.base), "validation_checks.md")
        best = study_checks.write(cases, docs, args.base, args.note)
        print(f"wrote {docs / 'validation_checks.md'}; best geometry (preset, slot width [m], "
              f"liquid fraction): {best if best is not None else 'none scored (no Hertz, ELB 1.8 and ELB 2.0 runs)'}")
        return 0
    return run(args) if args.command == "run" else report(args)


if __name__ == "__main__":
    sys.exit(main())
