"""The custom-scene example runs through the public API and its cohesion does what cohesion does."""

import importlib.util
import math
import pathlib

import numpy as np
import pytest

EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "column_collapse.py"


def load_example():
    spec = importlib.util.spec_from_file_location("column_collapse", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_column_collapse_wet_heap_stands_taller_than_dry(capsys):
    example = load_example()
    short = ["--count", "150", "--quiet", "--settle-time", "0.08", "--collapse-time", "0.2"]
    dry = example.main(["--law", "hertz", *short])
    wet = example.main(["--law", "elb", *short])
    out = capsys.readouterr().out
    assert "hertz: heap" in out and "elb: heap" in out and "contact-number distribution" in out
    # Liquid bridges hold the collapsing column together: with 150 grains (a column of about 25 mm) the wet
    # heap keeps 1.8-2.1 x the dry one's height (measured, seeds 1-3); 1.3 x leaves room for the chaos.
    assert wet["height"] > 1.3 * dry["height"]
    assert wet["live_bridges"] > 150 and dry["live_bridges"] == 0
    # The dry column spreads to a run-out of 30-34 mm, the wet one stands in its sleeve's 15 mm (measured, seeds
    # 1-3): its angle of repose is undefined rather than the fit of its flat top (2-45 deg).
    assert wet["stood"] and math.isnan(wet["aor_deg"]) and wet["runout"] < 0.02
    assert not dry["stood"] and dry["runout"] > 0.025 and 0.0 < dry["aor_deg"] < 90.0
    for run in (dry, wet):
        assert np.isclose(run["distribution"].sum(), 1.0, atol=1e-9)


@pytest.mark.parametrize("argv, message", [
    (["--law", "elb", "--ced", "18e5"], "--ced applies to --law sjkr only"),
    (["--law", "hertz", "--surface-tension", "1"], "--surface-tension applies to --law elb only"),
    (["--collapse-time", "1e-7"], "--collapse-time must be at least one step"),
    (["--settle-time", "0"], "--settle-time must be at least one step"),
    (["--count", "0"], "--count must be >= 1"),
    (["--count", "5000"], "above the sleeve's 0.2 m"),
    (["--law", "sjkr", "--ced", "1e9", "--count", "50"], "energy_density=1000000000.0 is out of range"),  # a traceback
    (["--usd", "collapse.txt"], "--usd must name a .usd or .usdc file"),  # pxr's error after the settling
])
def test_column_collapse_refuses_options_it_would_ignore_or_cannot_run(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        load_example().main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
