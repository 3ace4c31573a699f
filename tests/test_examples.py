"""The custom-scene example runs through the public API and its cohesion does what cohesion does."""

import importlib.util
import math
import pathlib

import numpy as np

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
    for run in (dry, wet):
        assert math.isfinite(run["aor_deg"]) and 0.0 < run["aor_deg"] < 90.0
        assert np.isclose(run["distribution"].sum(), 1.0, atol=1e-9)
