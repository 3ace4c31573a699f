"""Checks of the study's inferred inputs: the slot-width / liquid-fraction sweep and a sensitivity table.

Used by ``python examples/drawdown_study.py checks``; reads the ``study.json`` of runs made with
``drawdown_study.py run --set NAME=V1,V2,...`` and writes ``validation_checks.md``,
``validation_checks.json`` and ``validation_geometry.png``.

Geometry rule (issue 9, REFERENCE.md sections 3 and 5): the study reports that cohesionless material
loses up to about 75% of its mass, ELB ST 1.8 N/m loses 46.5% (Table 2) and ELB ST 2.0 N/m arches over
the slot. Each (slot width, liquid fraction) is scored by

    score = |ML_hertz - 75| + |ML_elb1.8 - 46.5| + max(0, ML_elb2.0 - ARCH_MAX)      [percentage points]

and the lowest score is the geometry that reproduces the reported behaviour best.

Only runs of one procedure are compared: a case whose end time, particle count, settling or stopping
times or settle law differ from the others' is a different experiment, not a change of the scene
(:func:`procedure`); each table uses the procedure most of its cases share and says what it left out.
"""

import dataclasses
import json
import math
import pathlib

import numpy as np

from warp_dem.io.results import jsonable
from warp_dem.scenes import DrawdownConfig
from warp_dem.scenes.batch import CASE_DEFAULTS
from warp_dem.scenes.drawdown import PRESETS

TARGETS = {"hertz": 75.0, "elb1.8": 46.5}  # mass loss [%] reported by the study (section 3; Table 2 for ELB)
ARCH_MAX = 15.0  # ELB ST 2.0 "arches": at most this mass loss [%] (a few grains fall before the arch holds)
SWEPT = ("slot_width", "liquid_fraction")
#: The scene's defaults (the paper preset's inputs), against which a case's overrides count as changes.
DEFAULTS = {f.name: f.default for f in dataclasses.fields(DrawdownConfig)}
BASE_ROLLING = CASE_DEFAULTS["rolling_friction"]
#: Inputs of the procedure, not of the scene: they never make a case a perturbation, but cases compared
#: with each other must share them (they change the results).
PROCEDURE = ("end_time", "particle_count", "settle_law", "settle_max_time", "settle_min_time", "stop_min_time")
#: Overrides that change neither the scene nor the procedure's results (the cache's folder, the lists' skin),
#: or that the report handles itself (the SJKR area rule).
IGNORED = {"cache_dir", "area", "skin_factor", *PROCEDURE}


def preset_defaults(preset):
    """The scene inputs of a case of ``preset`` that sets nothing: the defaults with the preset's values."""
    return dict(DEFAULTS, **PRESETS.get(preset or "paper", {}))


def load_cases(paths):
    """Every successful case of the study.json files (or directories holding one) in ``paths``."""
    out = []
    for p in paths:
        p = pathlib.Path(p)
        record = json.loads((p if p.is_file() else p / "study.json").read_text())
        out += [dict(e, source=str(p), device=record.get("device")) for e in record["cases"] if "error" not in e]
    return out


def label(entry):
    """"hertz", "elb<ST>" or "sjkr<CED>" of a case."""
    c = entry["case"]
    if c["model"] == "elb":
        st = float(c.get("surface_tension") or 0.0)
        return "hertz" if st == 0 else f"elb{st:g}"
    return f"sjkr{float(c.get('ced') or 0.0):g}"


def procedure(entry):
    """(preset, (name, value), ...) of the procedure a case ran: two cases compare only when these are equal."""
    preset = entry["case"].get("preset") or "paper"
    over = entry["case"].get("overrides") or {}
    defaults = preset_defaults(preset)
    return (preset, *((k, _canonical(over.get(k, defaults.get(k)))) for k in PROCEDURE))


def _canonical(value):
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


def common_procedures(cases):
    """{preset: the procedure most of its ``cases`` share} (ties: the first seen)."""
    import collections

    best = {}
    for proc, _count in collections.Counter(procedure(e) for e in cases).most_common():
        best.setdefault(proc[0], proc)
    return best


def common_procedure(cases):
    """``cases`` of the procedure most of them share, per preset: (kept, left out)."""
    best = common_procedures(cases)
    procs = [procedure(e) for e in cases]
    return ([e for e, p in zip(cases, procs) if best[p[0]] == p],
            [e for e, p in zip(cases, procs) if best[p[0]] != p])


def describe_procedure(proc, preset_word=" preset", relative_to=None):
    """A short text of a :func:`procedure` tuple: the preset and what differs from its defaults (or from the
    procedure ``relative_to``), e.g. "paper preset, end_time 2"."""
    reference = dict(relative_to[1:]) if relative_to is not None else {
        k: _canonical(v) for k, v in preset_defaults(proc[0]).items()}
    changed = [f"{k} {_value_text(v)}" for k, v in proc[1:] if v != reference.get(k)]
    return ", ".join([f"{proc[0]}{preset_word}", *changed])


def geometry_group(entry, common):
    """The geometry table's group of a case: its preset, or for a run of another procedure than the preset's
    ``common`` one (:func:`common_procedure`) the preset and what that run changed from it, e.g. "quick,
    end_time 2" (never the bare preset: that names the common procedure)."""
    proc = procedure(entry)
    if common.get(proc[0]) == proc:
        return proc[0]
    return describe_procedure(proc, preset_word="", relative_to=common.get(proc[0]))


def perturbation(entry):
    """{name: value} of the scene inputs a case sets away from the defaults (rolling friction included)."""
    over = {k: v for k, v in (entry["case"].get("overrides") or {}).items() if k not in IGNORED}
    defaults = preset_defaults(entry["case"].get("preset"))
    out = {k: v for k, v in over.items() if not _is_default(k, v, defaults)}
    mu = entry["case"]["rolling_friction"]
    if not math.isclose(mu, BASE_ROLLING):
        out["rolling_friction"] = mu
    return out


def _is_default(name, value, defaults):
    default = defaults.get(name, dataclasses.MISSING)
    if isinstance(value, (int, float)) and isinstance(default, (int, float)) and not isinstance(default, bool):
        return math.isclose(float(value), float(default))
    return value == default


def _num(value):
    """``value`` as a float, NaN for a missing one (None); a zero stays zero."""
    return float("nan") if value is None else float(value)


def _pct(entry):
    return 100.0 * _num(entry.get("mass_loss"))


def _value_text(value):
    return f"{value:g}" if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)


def geometry_table(cases):
    """Rows (group, slot_width, liquid_fraction, {law: mass loss %}, score): the paper preset first, by score.

    The group is the preset for the runs of its common procedure (:func:`common_procedure`); runs of another
    procedure (another end time, particle count, ...) form groups of their own (:func:`geometry_group`), so no
    cell mixes two procedures.
    """
    cells = {}
    common = common_procedures(cases)
    for e in cases:
        over = e["case"].get("overrides") or {}
        preset = e["case"].get("preset", "paper")
        key = (geometry_group(e, common), *(float(over.get(k, preset_defaults(preset)[k])) for k in SWEPT))
        lab = label(e)
        if set(perturbation(e)) - set(SWEPT):  # another input changed too (gate speed, ...): not a geometry cell
            continue
        if lab in ("hertz", "elb1.8", "elb2") and math.isclose(e["case"]["rolling_friction"], 0.2):
            cells.setdefault(key, {})[lab] = _pct(e)
    rows = []
    for (preset, slot, lf), ml in cells.items():
        hertz = ml.get("hertz", float("nan"))
        if math.isnan(hertz):  # Hertz does not depend on the liquid: take it from any lf at this slot
            hertz = next((v["hertz"] for (p, s, _), v in cells.items() if (p, s) == (preset, slot) and "hertz" in v),
                         float("nan"))
            ml = dict(ml, hertz=hertz)
        arch = ml.get("elb2", float("nan")) - ARCH_MAX  # NaN (missing) stays NaN: max() would drop it
        score = (abs(hertz - TARGETS["hertz"]) + abs(ml.get("elb1.8", float("nan")) - TARGETS["elb1.8"])
                 + (arch if arch > 0 or math.isnan(arch) else 0.0))
        rows.append((preset, slot, lf, ml, score))
    return sorted(rows, key=lambda r: (r[0] != "paper", r[0], math.isnan(r[4]), r[4]))


def best_geometry(cases, preset="paper"):
    """(slot_width [m], liquid_fraction [-], score [pp]) of the lowest finite score of ``preset``, or None."""
    rows = [r for r in geometry_table(cases) if r[0] == preset and math.isfinite(r[4])]
    if not rows:
        return None
    _, slot, lf, _, score = min(rows, key=lambda r: r[4])
    return slot, lf, score


def sensitivity_table(cases, base):
    """Rows for each one-factor perturbation of ``base`` (a case entry): the change of each result.

    Only cases of the base's procedure (:func:`procedure`: preset, end time, particle count, ...) count.
    """
    keys = (("mass_loss", 100.0, "mass loss [pp]"), ("shear_angle_deg", 1.0, "SA [deg]"),
            ("angle_of_repose_deg", 1.0, "AoR [deg]"), ("flow_time_s", 1.0, "flow time [s]"))
    rows = []
    for e in cases:
        if label(e) != label(base) or procedure(e) != procedure(base):
            continue
        pert = perturbation(e)
        if len(pert) != 1:
            continue
        (name, value), = pert.items()
        ref = BASE_ROLLING if name == "rolling_friction" else preset_defaults(base["case"].get("preset")).get(name)
        deltas = {}
        for key, scale, _ in keys:
            a, b = e.get(key), base.get(key)
            deltas[key] = scale * (_num(a) - _num(b))
        rows.append({"parameter": name, "value": value, "default": ref, **deltas, "source": e["source"]})
    rows.sort(key=lambda r: (r["parameter"], str(type(r["value"])), r["value"]))
    return rows, keys


def _procedure_lines(cases):
    """A markdown line naming each preset's common procedure and the groups of runs of other procedures."""
    kept, left = common_procedure(cases)
    lines = [f"Procedure of the preset's rows: {describe_procedure(proc)}."
             for proc in sorted({procedure(e) for e in kept}, key=lambda p: (p[0] != "paper", p[0]))]
    if left:
        common = common_procedures(cases)
        lines.append("Runs of another procedure are rows of their own group, never mixed into a preset's cells: "
                     + "; ".join(sorted({f"{geometry_group(e, common)} ({pathlib.Path(e['source']).name})"
                                         for e in left})) + ".")
    return [" ".join(lines)]


def write(cases, docs, base_paths=(), preset_note=""):
    """Write the geometry and sensitivity report under ``docs``; returns the chosen (slot, lf) or None."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    docs = pathlib.Path(docs)
    docs.mkdir(parents=True, exist_ok=True)
    lines = ["# Validation checks: inferred geometry and sensitivity", ""]
    if preset_note:
        lines += [preset_note, ""]
    devices = sorted({str(e.get("device")) for e in cases})
    lines += [f"Runs: {', '.join(sorted({e['source'] for e in cases}))} (device: {', '.join(devices)}).", ""]
    geo = geometry_table(cases)
    best = None
    if geo:
        best = next((r[:3] for r in geo if math.isfinite(r[4])), None)  # None: no geometry could be scored
        lines += ["## Slot width and liquid fraction", "",
                  f"Mass loss [%] at mu_r 0.2. Score = |Hertz - {TARGETS['hertz']:g}| + |ELB 1.8 - "
                  f"{TARGETS['elb1.8']:g}| + max(0, ELB 2.0 - {ARCH_MAX:g}) in percentage points (lower is "
                  "closer to the study's reported behaviour: cohesionless up to ~75%, ELB 1.8 46.5%, ELB 2.0 arches). "
                  "Preset quick = coarse-grained x2.5 (1,728 particles).", "", *_procedure_lines(cases), "",
                  "| preset (procedure) | slot width [mm] | liquid fraction | Hertz | ELB 1.8 | ELB 2.0 | score |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for preset, slot, lf, ml, score in geo:
            lines.append(f"| {preset} | {1000 * slot:.0f} | {lf:g} | {ml.get('hertz', math.nan):.1f} | "
                         f"{ml.get('elb1.8', math.nan):.1f} | {ml.get('elb2', math.nan):.1f} | {score:.1f} |")
        lines += ["", f"Best ({best[0]} preset): slot width {1000 * best[1]:.0f} mm, liquid fraction {best[2]:g}."
                  if best is not None else "Best: none (no geometry has the Hertz, ELB 1.8 and ELB 2.0 runs to score).",
                  "", "![Mass loss against slot width](validation_geometry.png)", ""]
        presets = sorted({r[0] for r in geo}, key=lambda p: (p != "paper", p))
        fig, axes = plt.subplots(1, len(presets), figsize=(6.0 * len(presets), 4.2), sharey=True, squeeze=False)
        names = {"hertz": "Hertz", "elb1.8": "ELB 1.8", "elb2": "ELB 2.0"}
        for ax, preset in zip(axes[0], presets):
            base_lf = preset_defaults(preset.split(",")[0])["liquid_fraction"]  # a group is "preset[, changes]"
            # The default liquid fraction as lines over the slot width; the others as open markers.
            lfs = sorted({r[2] for r in geo if r[0] == preset}, key=lambda v: (v != base_lf, v))
            for j, lf in enumerate(lfs):
                rows = sorted(r for r in geo if (r[0], r[2]) == (preset, lf))
                other = not math.isclose(lf, base_lf)
                shapes = ("o", "s", "^") if not other else ("o",) + 2 * ("DvpP"[(j - 1) % 4],)  # shape: liquid
                for k, (lab, marker) in enumerate(zip(("hertz", "elb1.8", "elb2"), shapes)):
                    if other and lab == "hertz":  # Hertz has no liquid: copied across liquid fractions
                        continue
                    x = [1000 * r[1] for r in rows if lab in r[3]]
                    y = [r[3][lab] for r in rows if lab in r[3]]
                    ax.plot(x, y, marker + ("" if other else "-"), color=f"C{k}", ms=8 if other else 6,
                            mfc="none" if other else f"C{k}",
                            label=f"{names[lab]}, liquid fraction {lf:g}" if other else names[lab])
            ax.axhline(TARGETS["hertz"], color="C0", ls=":", lw=1)
            ax.axhline(TARGETS["elb1.8"], color="C1", ls=":", lw=1)
            ax.axhspan(0, ARCH_MAX, color="C2", alpha=0.1)
            ax.set_title(f"{preset} preset (lines: liquid fraction {base_lf:g})", fontsize=9)
            ax.set_xlabel("slot width [mm]")
            ax.legend(fontsize=7)
        axes[0, 0].set_ylabel("mass loss [%]")
        fig.tight_layout()
        fig.savefig(docs / "validation_geometry.png", dpi=110)
        plt.close(fig)

    base_cases = load_cases(base_paths) if base_paths else cases
    pool = cases + [e for e in base_cases if e not in cases]
    presets = sorted({e["case"].get("preset", "paper") for e in pool}, key=lambda p: (p != "paper", p))
    sens = []
    # ST 1.8 (drains) and ST 2.0 (arches): how far each input moves the case, and how close the arch is
    # to its threshold.
    common_bases = common_procedure(base_cases)[0]  # a base of a rare procedure (a longer run) is no base
    for preset, (lab, st) in ((p, b) for p in presets for b in (("elb1.8", 1.8), ("elb2", 2.0))):
        base = next((e for e in common_bases if label(e) == lab and not perturbation(e)
                     and e["case"].get("preset", "paper") == preset), None)
        if base is None:
            continue
        rows, keys = sensitivity_table(pool, base)
        if not rows:
            continue
        for r in rows:
            r["preset"], r["case"] = preset, lab
        sens += rows
        lines += [f"## Sensitivity of ELB ST {st:g} N/m (mu_r 0.2) to one input at a time ({preset} preset)", "",
                  f"Base: mass loss {_pct(base):.1f}%, SA {_num(base.get('shear_angle_deg')):.1f} deg, "
                  f"AoR {_num(base.get('angle_of_repose_deg')):.1f} deg, flow time "
                  f"{_num(base.get('flow_time_s')):.2f} s ({describe_procedure(procedure(base))}; other "
                  "procedures' runs left out).", "",
                  "| input | default | value | " + " | ".join(f"change of {k[2]}" for k in keys) + " |",
                  "|---|---:|---:|" + "---:|" * len(keys)]
        for r in rows:
            lines.append(f"| {r['parameter']} | {_value_text(r['default'])} | {_value_text(r['value'])} | "
                         + " | ".join(f"{r[k[0]]:+.1f}" if k[0] != "flow_time_s" else f"{r[k[0]]:+.2f}"
                                      for k in keys) + " |")
        spread = {}
        for r in rows:
            spread.setdefault(r["parameter"], []).append(abs(r["mass_loss"]))
        ranked = sorted(((float(np.nanmax(v)), k) for k, v in spread.items() if v and not all(np.isnan(v))),
                        reverse=True)
        if ranked:
            lines += ["", "Largest change of the mass loss, by input: "
                      + ", ".join(f"{k} {v:.1f} pp" for v, k in ranked) + ".", ""]
    (docs / "validation_checks.md").write_text("\n".join(lines) + "\n")
    (docs / "validation_checks.json").write_text(json.dumps(jsonable(
        {"geometry": [{"preset": p, "slot_width": s, "liquid_fraction": lf, "mass_loss_pct": ml, "score": sc}
                      for p, s, lf, ml, sc in geo], "best": best, "sensitivity": sens}), indent=1))
    return best


if __name__ == "__main__":
    import sys

    sys.exit("study_checks.py is a module: run `python examples/drawdown_study.py checks DIR ...` (see its --help)")
