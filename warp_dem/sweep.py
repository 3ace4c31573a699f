"""Calibration sweeps: case grids, pluggable case runners and a resumable result store.

A sweep is a list of :class:`Case` objects (usually the cartesian product that
:func:`expand_grid` builds from the command line). A *case runner* computes a batch of cases on
one device::

    runner(cases: list[Case], device: str) -> list[dict | BaseException]

one entry per case, in order: a result dict (scalars form the case's row in ``summary.csv``,
arrays are its time series) or an exception instance for a case that failed. A runner that
raises fails its whole batch; its cases are then run again one at a time, so only the case at
fault is recorded as failed. Runners are named by import path (``"package.module:function"`` or
``"path/to/file.py:function"``) so that Dask workers import them themselves. A runner that also names
a keyword parameter ``report`` gets a callable ``report(text)`` for lines on its progress within a
batch, which the sweep's progress line shows (in this process and from Dask workers alike); one with an
attribute ``check_case(case)`` (raising ``ValueError``) has ``warp-dem sweep`` check every case still to
run before any runs (:func:`check_cases`).

:class:`ResultStore` writes every finished case at once (a JSON record and an NPZ of its time
series, each through a temporary file and ``os.replace``, then a row of ``summary.csv``), so an
interrupted sweep loses nothing and is resumed by running the same command again: cases already
in the output directory are skipped.

This module needs neither Dask nor a GPU: :func:`run_serial` runs a sweep in this process, and
``warp_dem.distributed.run_sweep`` spreads the same batches over a Dask cluster.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import hashlib
import importlib
import importlib.util
import inspect
import io
import itertools
import json
import math
import os
import pathlib
import shutil
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import is_whole
from .io import atomic_write

MODELS = ("hertz", "sjkr", "elb")
"""Contact models a case can name: Hertz-Mindlin + EPSD2 rolling, plus SJKR or Easo-bridge cohesion."""

DEFAULT_RUNNER = "warp_dem.scenes.batch:drawdown_runner"
"""The drawdown test, the cases of a batch as worlds of one model (:mod:`warp_dem.scenes.batch`)."""

TOY_RUNNER = "warp_dem.sweep:toy_runner"
"""A small settling scene with real physics, for tests and for trying a cluster out."""

MAX_GRID_VALUES = 100_000  # values one option may expand to (catches typos such as 0:1e6:1)
MAX_CASES = 1_000_000

_CASE_FIELDS = ("model", "ced", "surface_tension", "rolling_friction", "seed", "preset")
_RUNNER_LOAD_LOCK = threading.RLock()  # see resolve_runner; re-entrant: a runner file may resolve another
_SCALAR_TYPES = (str, int, float, bool, type(None))


# ---------------------------------------------------------------------------------------------- cases
def _clean_float(value, name):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}={value!r} must be a number")
    v = float(value)
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"{name}={value!r} is out of range; valid: finite and >= 0")
    return v + 0.0  # -0.0 -> 0.0, so equal values hash equally


def _clean_override(key, value):
    if not isinstance(key, str) or not key:
        raise ValueError(f"override name {key!r} must be a non-empty string")
    if key in _CASE_FIELDS:
        raise ValueError(f"override {key!r} clashes with the case field of that name; set the field instead")
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        value = value.item()
    if not isinstance(value, _SCALAR_TYPES):
        raise ValueError(f"override {key}={value!r} must be a str, int, float, bool or None")
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"override {key}={value!r} must be finite")
        value += 0.0
        if value.is_integer() and abs(value) < 2**53:
            value = int(value)  # 3.0 and 3 are one case (one id), however a grid spells it
    return key, value


@dataclass(frozen=True)
class Case:
    """One run of a calibration sweep.

    Args:
        model: Contact model: ``"hertz"`` (Hertz-Mindlin with EPSD2 rolling resistance),
            ``"sjkr"`` (plus simplified-JKR cohesion) or ``"elb"`` (plus Easo liquid bridges).
        ced: Cohesion energy density [J/m^3] for ``sjkr``, >= 0; None: the runner's default.
        surface_tension: Liquid surface tension [N/m] for ``elb``, >= 0; None: the runner's default.
        rolling_friction: Rolling friction coefficient mu_r [-], >= 0; None: the runner's default.
        seed: Random seed of the scene (particle sizes, positions), >= 0.
        preset: Scene size preset, interpreted by the runner (e.g. ``"quick"``).
        overrides: Further runner options, name -> str/int/float/bool/None (a dict is accepted;
            it is stored as sorted pairs so the case stays hashable).
    """

    model: str = "sjkr"
    ced: float | None = None
    surface_tension: float | None = None
    rolling_friction: float | None = None
    seed: int = 0
    preset: str = "quick"
    overrides: tuple = field(default=())

    def __post_init__(self):
        model = str(self.model).strip().lower()
        if model not in MODELS:
            raise ValueError(f"model={self.model!r} is not known; valid: {', '.join(MODELS)}")
        object.__setattr__(self, "model", model)
        for name in ("ced", "surface_tension", "rolling_friction"):
            object.__setattr__(self, name, _clean_float(getattr(self, name), name))
        seed = self.seed
        if isinstance(seed, (float, np.floating)) and float(seed).is_integer():
            seed = int(seed)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed={self.seed!r} is out of range; valid: an integer >= 0")
        object.__setattr__(self, "seed", int(seed))
        if not isinstance(self.preset, str) or not self.preset.strip():
            raise ValueError(f"preset={self.preset!r} must be a non-empty string")
        object.__setattr__(self, "preset", self.preset.strip())
        items = self.overrides.items() if isinstance(self.overrides, dict) else self.overrides
        pairs = dict(_clean_override(k, v) for k, v in items)
        object.__setattr__(self, "overrides", tuple(sorted(pairs.items())))

    @property
    def params(self) -> dict:
        """The overrides as a dict."""
        return dict(self.overrides)

    def get(self, name, default=None):
        """A case field or override by name, else ``default``."""
        if name in _CASE_FIELDS:
            value = getattr(self, name)
            return default if value is None else value
        return self.params.get(name, default)

    def to_dict(self) -> dict:
        """Every field (None where unset) and ``overrides`` as a dict: JSON-ready, inverse of :meth:`from_dict`."""
        d = {name: getattr(self, name) for name in _CASE_FIELDS}
        d["overrides"] = self.params
        return d

    @classmethod
    def from_dict(cls, data: dict) -> Case:
        """Build a case from :meth:`to_dict` output (unknown keys become overrides)."""
        data = dict(data)
        overrides = dict(data.pop("overrides", None) or {})
        for key in list(data):
            if key not in _CASE_FIELDS:
                overrides[key] = data.pop(key)
        return cls(**data, overrides=overrides)

    def canonical_json(self) -> str:
        """Sorted, compact JSON of the fields that are set (None fields and empty overrides omitted).

        Leaving out unset fields keeps the ids of existing cases stable when a new optional
        field is added.
        """
        d = {k: v for k, v in self.to_dict().items() if v is not None and v != {}}
        return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)

    @property
    def case_id(self) -> str:
        """Stable identifier: ``"<model>-"`` + 16 hex digits of the SHA-256 of :meth:`canonical_json`."""
        digest = hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]
        return f"{self.model}-{digest}"

    def label(self) -> str:
        """Short human-readable description, e.g. ``"sjkr ced=2e+05 seed=0 quick"``."""
        parts = [self.model]
        for name in ("ced", "surface_tension", "rolling_friction"):
            if getattr(self, name) is not None:
                parts.append(f"{name}={getattr(self, name):g}")
        parts += [f"seed={self.seed}", self.preset] + [f"{k}={v}" for k, v in self.overrides]
        return " ".join(parts)


# ---------------------------------------------------------------------------------------------- grids
def _option(name):
    return name if name.startswith("-") else "--" + name.replace("_", "-")


def _round(value):
    return float(f"{value:.12g}") + 0.0  # 0.1 + 2 * 0.1 -> 0.3, so grid values hash as typed


def _is_int_literal(token):
    try:
        int(token)
    except ValueError:
        return False
    return True


def parse_values(text, name, *, kind=float) -> list:
    """Parse one grid option: a range ``"start:stop:step"`` or a list ``"a,b,c"`` (or one value).

    A range runs from ``start`` in steps of ``step`` up to ``stop`` inclusive: the last value is
    kept when it lies within 1e-9 steps of ``stop``. ``step`` may be negative for a falling range.

    Args:
        text: The option's text, e.g. ``"0:2e6:5e5"`` or ``"0.1,0.2,0.3"``.
        name: The option's name for error messages (``"ced"`` or ``"--ced"``).
        kind: ``float`` (values rounded to 12 significant digits), ``int``, or ``"auto"``: ints
            where every item is an integer literal, floats where all are numbers, booleans or None
            where all are true/false/none (any case), else strings.

    Returns:
        The values, in order, duplicates removed.

    Raises:
        ValueError: Naming the option, when the text cannot be parsed or expands to more than
            ``MAX_GRID_VALUES`` values.
    """
    opt = _option(name)
    if kind not in (float, int, "auto"):
        raise ValueError(f"kind={kind!r}; valid: float, int or 'auto'")
    text = str(text).strip()
    if not text:
        raise ValueError(f"{opt}: empty value; give a number, a list a,b,c or a range start:stop:step")

    def number(token):
        token = token.strip()
        try:
            value = float(token)
        except ValueError:
            raise ValueError(f"{opt}={text!r}: {token!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"{opt}={text!r}: {token!r} is not finite")
        if kind is int and not value.is_integer():
            raise ValueError(f"{opt}={text!r}: {token!r} is not an integer")
        return value

    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"{opt}={text!r}: a range needs three parts, start:stop:step")
        start, stop, step = (number(p) for p in parts)
        if step == 0.0:
            raise ValueError(f"{opt}={text!r}: step must not be 0")
        span = (stop - start) / step
        if not math.isfinite(span) or span > MAX_GRID_VALUES:
            raise ValueError(f"{opt}={text!r}: expands to more than {MAX_GRID_VALUES} values")
        if span < -1e-9:
            raise ValueError(f"{opt}={text!r}: stop cannot be reached from start with step {parts[2].strip()}")
        count = int(math.floor(span + 1e-9)) + 1
        if count > MAX_GRID_VALUES:
            raise ValueError(f"{opt}={text!r}: expands to {count} values (more than {MAX_GRID_VALUES})")
        # A value that lands on zero by rounding (0.3:0:-0.1 gives -5.6e-17 in floating point) is zero: the
        # per-value rounding below is relative to the value, so it would keep such a leftover.
        values = [start] + [0.0 if abs(v) < 1e-9 * abs(step) else v for v in (start + i * step
                                                                           for i in range(1, count))]
        integral = kind is int or (kind == "auto" and all(_is_int_literal(p) for p in parts))
    else:
        tokens = [t.strip() for t in text.split(",")]
        if any(not t for t in tokens):
            raise ValueError(f"{opt}={text!r}: empty item in the list")
        if kind == "auto" and not all(_is_number(t) for t in tokens):
            words = {"true": True, "false": False, "none": None, "null": None}
            if all(t.lower() in words for t in tokens):
                return list(dict.fromkeys(words[t.lower()] for t in tokens))
            return list(dict.fromkeys(tokens))
        values = [number(t) for t in tokens]
        integral = kind is int or (kind == "auto" and all(_is_int_literal(t) for t in tokens))
    values = [int(round(v)) for v in values] if integral else [_round(v) for v in values]
    return list(dict.fromkeys(values))


def _is_number(token):
    try:
        return math.isfinite(float(token))
    except ValueError:
        return False


def parse_names(text, name, valid=None) -> list[str]:
    """Parse a comma-separated list of names, e.g. ``"sjkr,elb"``; ``valid`` restricts them."""
    opt = _option(name)
    tokens = [t.strip() for t in str(text).split(",")]
    if not tokens or any(not t for t in tokens):
        raise ValueError(f"{opt}={text!r}: give one or more comma-separated names")
    if valid is not None:
        tokens = [t.lower() for t in tokens]
        bad = [t for t in tokens if t not in valid]
        if bad:
            raise ValueError(f"{opt}={text!r}: unknown {', '.join(bad)}; valid: {', '.join(valid)}")
    return list(dict.fromkeys(tokens))


def expand_grid(*, models=("sjkr",), ced=(None,), surface_tension=(None,), rolling_friction=(None,),
                seeds=(0,), presets=("quick",), overrides=None) -> list[Case]:
    """The cartesian product of the given values as cases, in a stable order, without duplicates.

    A parameter that a model does not use is left unset in that model's cases (Hertz ignores
    ``ced`` and ``surface_tension``, SJKR ignores ``surface_tension``, ELB ignores ``ced``), so
    ``--model sjkr,elb --ced ... --surface-tension ...`` does not run the same physics twice.

    Args:
        models: Model names (see :data:`MODELS`).
        ced: Cohesion energy densities [J/m^3] (None: the runner's default).
        surface_tension: Surface tensions [N/m] (None: the runner's default).
        rolling_friction: Rolling friction coefficients [-] (None: the runner's default).
        seeds: Random seeds.
        presets: Scene presets.
        overrides: Mapping name -> sequence of values; each name is one more grid axis.

    Returns:
        The cases, model-major (the order of the arguments), duplicates removed.
    """
    over = dict(overrides or {})
    names = list(over)
    count = (len(models) * len(presets) * len(ced) * len(surface_tension) * len(rolling_friction) * len(seeds)
             * math.prod(len(over[k]) for k in names))
    if count > MAX_CASES:
        raise ValueError(f"the grid has {count} cases (more than {MAX_CASES}); narrow a range")
    cases = {}
    for model, preset, c, st, mu_r, seed, *rest in itertools.product(
            models, presets, ced, surface_tension, rolling_friction, seeds, *(over[k] for k in names)):
        case = Case(model=model, preset=preset, ced=c if model == "sjkr" else None,
                    surface_tension=st if model == "elb" else None, rolling_friction=mu_r, seed=seed,
                    overrides=dict(zip(names, rest)))
        cases.setdefault(case.case_id, case)
    return list(cases.values())


def make_batches(cases: Sequence[Case], batch_size: int) -> list[list[Case]]:
    """Split cases into batches of at most ``batch_size``; a batch holds one model and preset only.

    Cases of one model and preset share a compiled kernel and a scene layout, so a runner can
    put a batch into one model as independent worlds.
    """
    if int(batch_size) < 1:
        raise ValueError(f"batch_size={batch_size!r} is out of range; valid: >= 1")
    groups: dict = {}
    for case in cases:
        groups.setdefault((case.model, case.preset), []).append(case)
    size = int(batch_size)
    return [g[i:i + size] for g in groups.values() for i in range(0, len(g), size)]


def plan_batches(cases: Sequence[Case], todo: Iterable[Case], batch_size: int) -> list[list[Case]]:
    """Batches of the pending cases ``todo``, cut from the whole sweep ``cases``.

    Cutting the batches from the full case list keeps their composition independent of what an
    interrupted run finished (a batch is written as a whole), so a runner whose results depend on
    its batch (e.g. batched worlds sharing one neighbour grid) sees the same batches on resume.
    """
    todo_ids = {c.case_id for c in todo}
    batches = []
    for batch in make_batches(unique_cases(cases), batch_size):
        keep = [c for c in batch if c.case_id in todo_ids]
        if keep:
            batches.append(keep)
    return batches


def unique_cases(cases: Iterable[Case]) -> list[Case]:
    """The cases without repeats (same ``case_id``), in their first order."""
    return list({c.case_id: c for c in cases}.values())


# ---------------------------------------------------------------------------------------------- runners
def runner_name(runner) -> str:
    """``"module:qualified name"`` of a runner callable: a function, a ``functools.partial`` of one (its
    function's name) or an instance with ``__call__`` (its class's name); a spec string as it is."""
    if isinstance(runner, str):
        return runner
    target = runner.func if isinstance(runner, functools.partial) else runner
    if not hasattr(target, "__qualname__"):
        target = type(target)
    return f"{getattr(target, '__module__', '?')}:{target.__qualname__}"


def same_runner(a: str, b: str) -> bool:
    """Whether two runner names (:func:`runner_name`) name the same function: the same qualified name after
    the ":" (a module path and a file path of one function differ before it)."""
    return a.rpartition(":")[2] == b.rpartition(":")[2]


def check_runner(recorded, name, where, option):
    """Refuse to add cases of runner ``name`` to a folder (``where``) whose cases runner ``recorded`` ran (None:
    none recorded): their results would count as this runner's."""
    if recorded is not None and not same_runner(recorded, name):
        raise ValueError(f"{where} holds the cases of runner {recorded!r}, not {name!r}: their results would count "
                         f"as this runner's; use another {option}")


def recorded_runner(out_dir):
    """The runner name an earlier sweep into ``out_dir`` recorded in its ``sweep.json`` (None if none, or if it
    lists no case: such a manifest binds no runner, as in :meth:`ResultStore.write_manifest`)."""
    try:
        manifest = json.loads((pathlib.Path(out_dir) / "sweep.json").read_text(encoding="utf-8"))
        return manifest.get("runner") if manifest.get("cases") else None
    except (OSError, ValueError, AttributeError):
        return None


def check_batch_size(batch_size):
    """Refuse a ``batch_size`` other than None (the runner's own) or an integer >= 1, before any work."""
    if batch_size is not None and not (is_whole(batch_size) and int(batch_size) >= 1):
        raise ValueError(f"batch_size={batch_size!r} is out of range; valid: None or an integer >= 1")


def resolve_runner(spec) -> Callable:
    """Import a case runner from ``"package.module:function"`` or ``"path/to/file.py:function"``.

    A callable is returned unchanged.

    Raises:
        ValueError: Naming ``--runner``, when the module or function cannot be found.
    """
    if callable(spec):
        return spec
    text = str(spec).strip()
    module_name, sep, attr = text.rpartition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"--runner={text!r}: give 'package.module:function' or 'path/to/file.py:function'")
    try:
        if module_name.endswith(".py"):
            path = pathlib.Path(module_name).expanduser().resolve()
            if not path.is_file():
                raise FileNotFoundError(f"no such file: {path}")
            key = "_warp_dem_runner_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
            # Two sweeps of one process (threads, Dask's threaded workers) may resolve the same file at once:
            # the lock keeps the second from finding the first's module registered but not yet executed.
            with _RUNNER_LOAD_LOCK:
                module = sys.modules.get(key)
                if module is None:
                    spec_ = importlib.util.spec_from_file_location(key, path)
                    module = importlib.util.module_from_spec(spec_)
                    sys.modules[key] = module
                    try:
                        spec_.loader.exec_module(module)
                    except BaseException:
                        del sys.modules[key]
                        raise
        else:
            module = importlib.import_module(module_name)
    except Exception as exc:
        hint = ""
        if text == DEFAULT_RUNNER:
            hint = f" (the drawdown runner is not available; try --runner {TOY_RUNNER} for the test scene)"
        raise ValueError(f"--runner={text!r}: cannot import {module_name!r}: {type(exc).__name__}: {exc}{hint}") \
            from exc
    fn = getattr(module, attr, None)
    if fn is None or not callable(fn):
        raise ValueError(f"--runner={text!r}: {module_name!r} has no callable {attr!r}")
    return fn


def resolve_device(device=None) -> str:
    """``None``/``"auto"``: ``"cuda:0"`` when this process sees a GPU, else ``"cpu"``; else ``device``."""
    if device in (None, "", "auto"):
        import warp as wp

        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    return str(device)


def run_each(cases: Sequence[Case], run_case: Callable[[Case], dict]) -> list:
    """Run ``run_case`` on each case, returning its result or the exception it raised.

    A helper for runners that compute cases one at a time: one failing case (e.g.
    :class:`warp_dem.SimulationUnstable`) does not stop the others.
    """
    out = []
    for case in cases:
        try:
            out.append(run_case(case))
        except Exception as exc:  # recorded as the case's error
            out.append(exc)
    return out


def _to_scalar(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, _SCALAR_TYPES):
        return value
    return str(value)


def split_result(result: dict) -> tuple[dict, dict]:
    """Split a runner's result dict into summary scalars and time-series arrays.

    Arrays (NumPy arrays with at least one dimension, lists, tuples) and the entries of an
    optional ``"series"`` dict are time series; everything else is a summary scalar.

    Returns:
        ``(summary, series)``: name -> Python scalar, name -> ``np.ndarray``.
    """
    if not isinstance(result, dict):
        raise TypeError(f"a runner must return a dict (or an exception) per case, got {type(result).__name__}")
    summary, series = {}, {}
    for key, value in result.items():
        if key == "series" and isinstance(value, dict):
            series.update({str(k): np.asarray(v) for k, v in value.items()})
        elif isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and value.ndim > 0):
            series[str(key)] = np.asarray(value)
        else:
            summary[str(key)] = _to_scalar(value)
    return summary, series


def _record(case, output, *, elapsed, batch_elapsed, batch_size, device):
    rec = {"case_id": case.case_id, "case": case.to_dict(), "status": "ok", "error": None, "error_type": None,
           "traceback": None, "summary": {}, "series": {}, "elapsed_s": elapsed, "batch_elapsed_s": batch_elapsed,
           "batch_size": batch_size, "device": device, "host": socket.gethostname(), "pid": os.getpid()}
    if isinstance(output, BaseException):
        rec.update(status="failed", error=f"{type(output).__name__}: {output}", error_type=type(output).__name__,
                   traceback="".join(traceback.format_exception(type(output), output, output.__traceback__)))
        for attr in ("what", "step", "time", "hint"):  # warp_dem.SimulationUnstable's details
            if hasattr(output, attr):
                rec["summary"][f"error_{attr}"] = _to_scalar(getattr(output, attr))
        return rec
    try:
        summary, series = split_result(output)
    except Exception as exc:
        return _record(case, exc, elapsed=elapsed, batch_elapsed=batch_elapsed, batch_size=batch_size,
                       device=device)
    status = summary.pop("status", "ok")
    error = summary.pop("error", None)
    if status not in ("ok", "failed"):
        error = error or f"the runner returned status {status!r}"
        status = "failed"
    rec.update(status=status, error=None if error is None else str(error), summary=summary, series=series)
    if status == "failed" and rec["error"] is None:
        rec["error"] = "the runner reported a failure"
    return rec


def _as_case(case) -> Case:
    if type(case) is Case:
        return case
    # A dict, or a Case of another copy of this module (e.g. one pickled by value from __main__).
    return Case.from_dict(case.to_dict() if hasattr(case, "to_dict") else case)


def failure_record(case: Case, error: BaseException, *, device=None) -> dict:
    """The record of a case that failed with ``error`` outside a runner (e.g. its worker died)."""
    return _record(case, error, elapsed=0.0, batch_elapsed=0.0, batch_size=1, device=device)


def takes_report(fn) -> bool:
    """Whether runner ``fn`` names a keyword parameter ``report`` (a ``**kwargs`` runner may pass its options
    on to something that does not expect it, so only the name counts)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):  # no signature to read: call it plainly
        return False
    p = params.get("report")
    return p is not None and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)


def _harmless(report):
    """``report`` with its exceptions swallowed: a broken progress stream must not fail the cases."""
    def guarded(text):
        try:
            report(text)
        except Exception:
            pass

    return guarded


def execute_batch(runner, cases: Sequence[Case], device=None, report=None) -> list[dict]:
    """Run one batch of cases and return one record per case (never raises for a case's failure).

    This is the function a Dask worker runs. When the runner raises for the batch as a whole, or
    returns the wrong number of results, the cases are run again one at a time so only the case
    at fault is recorded as failed. A runner that knows the case at fault says so with the exception's
    ``failed_cases`` (indices into ``cases``): those are recorded as failed with it, and the others run again as
    one batch. (:func:`warp_dem.scenes.batch.drawdown_runner` does this itself, group by group, and returns the
    failed cases' exceptions among its results.)

    Args:
        runner: A case runner or its import path (see :func:`resolve_runner`).
        cases: The batch.
        device: Warp device for the runner; None or ``"auto"``: see :func:`resolve_device`.
        report: Optional ``report(text)``, passed on to a runner that :func:`takes_report`.

    Returns:
        Records (dicts) with ``case_id``, ``case``, ``status`` (``"ok"``/``"failed"``), ``error``,
        ``summary`` (scalars), ``series`` (arrays) and timing, in the order of ``cases``.
    """
    cases = [_as_case(c) for c in cases]
    fn = resolve_runner(runner)
    device = resolve_device(device)
    extra = {"report": _harmless(report)} if report is not None and takes_report(fn) else {}
    start = time.perf_counter()
    try:
        outputs = list(fn(list(cases), device, **extra))
        if len(outputs) != len(cases):
            raise RuntimeError(f"the runner returned {len(outputs)} results for {len(cases)} cases")
    except Exception as exc:
        failed = _failed_cases(exc, len(cases))
        if failed:
            elapsed = time.perf_counter() - start
            rest = iter(execute_batch(fn, [c for i, c in enumerate(cases) if i not in failed], device, report))
            return [_record(case, exc, elapsed=elapsed / len(cases), batch_elapsed=elapsed, batch_size=len(cases),
                            device=device) if i in failed else next(rest) for i, case in enumerate(cases)]
        if len(cases) > 1:
            return [rec for case in cases for rec in execute_batch(fn, [case], device, report)]
        outputs = [exc]
    elapsed = time.perf_counter() - start
    return [_record(case, out, elapsed=elapsed / len(cases), batch_elapsed=elapsed, batch_size=len(cases),
                    device=device) for case, out in zip(cases, outputs)]


def _failed_cases(exc, count) -> set:
    """The batch's cases an exception names as at fault (its ``failed_cases``), if some but not all of ``count``."""
    named = getattr(exc, "failed_cases", None)
    try:
        failed = {int(i) for i in named} if named is not None else set()
    except (TypeError, ValueError):
        return set()
    return failed if failed and failed <= set(range(count)) and len(failed) < count else set()


# ---------------------------------------------------------------------------------------------- store
def _current_case_id(record) -> str | None:
    """The id its case has today (None if the stored case cannot be read back)."""
    try:
        return Case.from_dict(record["case"]).case_id
    except (KeyError, TypeError, ValueError):
        return None


_FRONT = ["case_id", "status", *_CASE_FIELDS]
_BACK = ["error", "elapsed_s", "device", "finished_at"]


def _csv_value(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return value


class ResultStore:
    """The output directory of a sweep.

    Layout::

        summary.csv          one row per finished case (case fields, result scalars, status, error)
        cases/<case_id>.json the full record: case, status, error and traceback, summary, timing
        series/<case_id>.npz the case's time series (when it has any)
        sweep.json           the runner and every case asked for so far

    A case counts as finished once its JSON record exists; it is written after the NPZ and
    before the CSV row. Opening the store rebuilds ``summary.csv`` from the records, so a row
    lost or cut short by an interruption is restored and none is duplicated.

    A writing store holds the lock file ``.lock`` (pid and host) until :meth:`close`, so two
    sweeps never write one directory at once; a lock left by a process that is gone (same
    host) is taken over.

    Args:
        out_dir: The directory (created if missing).
        lock: Open for writing (default). False: read-only, no lock (e.g. ``--dry-run`` beside a
            running sweep).

    Raises:
        SweepLocked: When another live process holds the directory's lock.
    """

    def __init__(self, out_dir, *, lock=True):
        self.root = pathlib.Path(out_dir)
        self.cases_dir = self.root / "cases"
        self.series_dir = self.root / "series"
        self.summary_path = self.root / "summary.csv"
        self.lock_path = self.root / ".lock"
        self.writable = bool(lock)
        self.records: dict[str, dict] = {}
        self._aliases: dict[str, str] = {}  # today's id of a case -> the id its record was stored under
        self._header: list[str] = []
        self._locked = False
        self._appended = False  # rows written since the summary was last put in order
        if self.writable:
            self.cases_dir.mkdir(parents=True, exist_ok=True)
            self.series_dir.mkdir(parents=True, exist_ok=True)
            self._acquire()
            for tmp in itertools.chain(self.root.glob(".*.tmp"), self.cases_dir.glob(".*.tmp"),
                                       self.series_dir.glob(".*.tmp")):
                tmp.unlink(missing_ok=True)  # left by an interrupted write
        for path in sorted(self.cases_dir.glob("*.json")):
            try:
                rec = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue  # unreadable: the case runs again
            if isinstance(rec, dict) and rec.get("case_id") == path.stem:
                self.records[path.stem] = rec
                now = _current_case_id(rec)
                if now is not None and now != path.stem:  # stored before a change of the ids' canonical form
                    self._aliases[now] = path.stem
        for now, stale in list(self._aliases.items()):
            if now in self.records:  # rerun under today's id, killed before the old record went: it is stale
                del self._aliases[now], self.records[stale]
        if self.writable:
            self._rewrite_summary()

    # -- lock
    def _acquire(self):
        me = {"pid": os.getpid(), "host": socket.gethostname()}
        for _ in range(3):
            try:
                fd = os.open(self.lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    other = json.loads(self.lock_path.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    other = {}
                if other.get("host") == me["host"] and other.get("pid") != me["pid"] and not _pid_alive(
                        other.get("pid")):
                    self.lock_path.unlink(missing_ok=True)  # its process is gone
                    continue
                if not other:
                    time.sleep(0.1)  # being written right now
                    continue
                raise SweepLocked(f"another sweep (pid {other.get('pid')} on {other.get('host')}) is writing to "
                                  f"{self.root}; wait for it to finish, or delete {self.lock_path} if that process "
                                  "is gone") from None
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(me, f)
            self._locked = True
            return
        raise SweepLocked(f"cannot take the lock {self.lock_path}; delete it if no sweep is writing to {self.root}")

    def close(self):
        """Put ``summary.csv`` in grid order (rows are appended as cases finish) and release the lock (a
        read-only store holds none)."""
        if self._locked and self._appended:
            self._rewrite_summary()
            self._appended = False
        if self._locked:
            self.lock_path.unlink(missing_ok=True)
            self._locked = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- queries
    def status(self, case_id) -> str | None:
        """``"ok"``, ``"failed"``, ``"incomplete"`` (finished, but its record names time series whose
        ``series/<id>.npz`` is gone: the case is run again) or None (not run yet)."""
        stored = self._aliases.get(case_id, case_id)
        rec = self.records.get(stored)
        if rec is None:
            return None
        if rec.get("status") == "ok" and rec.get("series") and not (self.series_dir / f"{stored}.npz").exists():
            return "incomplete"
        return rec.get("status")

    def pending(self, cases: Iterable[Case], *, retry_failed=False) -> list[Case]:
        """The cases that have no record yet (and the failed ones when ``retry_failed``)."""
        done = {"ok", "failed"} if not retry_failed else {"ok"}
        return [c for c in cases if self.status(c.case_id) not in done]

    def load_series(self, case_id) -> dict[str, np.ndarray]:
        """The time series of a case (empty if it has none)."""
        path = self.series_dir / f"{self._aliases.get(case_id, case_id)}.npz"
        if not path.exists():
            return {}
        with np.load(path) as data:
            return {k: data[k] for k in data.files}

    # -- writing
    def write(self, record: dict):
        """Store one finished case: NPZ, then JSON, then its ``summary.csv`` row (replacing an older one)."""
        if not self._locked:
            raise RuntimeError(f"this ResultStore of {self.root} is read-only or closed")
        rec = dict(record)
        case_id = rec["case_id"]
        stale = self._aliases.pop(case_id, None)  # the same case's record under its former id: replaced below
        series = rec.pop("series", None) or {}
        rec["series"] = sorted(series)
        rec.setdefault("finished_at", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        npz = self.series_dir / f"{case_id}.npz"
        if series:
            buf = io.BytesIO()
            np.savez(buf, **series)
            atomic_write(npz, buf.getvalue())
        elif npz.exists():
            npz.unlink()
        # Keys in the runner's order (not sorted): summary.csv rebuilt from these records keeps its column order.
        atomic_write(self.cases_dir / f"{case_id}.json", json.dumps(rec, indent=1, default=_to_scalar))
        self._appended = True
        if stale is not None:  # only now that the new record is whole: a kill in between keeps one of them
            self.records.pop(stale, None)
            for old in (self.cases_dir / f"{stale}.json", self.series_dir / f"{stale}.npz"):
                old.unlink(missing_ok=True)
        replaced = case_id in self.records or stale is not None
        self.records[case_id] = rec
        row = self._row(rec)
        if replaced or not set(row) <= set(self._header):
            self._rewrite_summary()
        else:
            with open(self.summary_path, "a", encoding="utf-8", newline="") as f:
                csv.DictWriter(f, self._header).writerow({k: _csv_value(v) for k, v in row.items()})
                f.flush()
                os.fsync(f.fileno())

    def write_manifest(self, runner, cases: Sequence[Case]):
        """Record the runner and the cases asked for (merged with earlier runs) in ``sweep.json``."""
        if not self._locked:
            raise RuntimeError(f"this ResultStore of {self.root} is read-only or closed")
        path = self.root / "sweep.json"
        known, old_runner = {}, None
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
            known = {c["case_id"]: c for c in old.get("cases", [])}
            old_runner = old.get("runner") if known else None  # a manifest of no case binds no runner
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass
        for c in cases:
            known[c.case_id] = {"case_id": c.case_id, **c.to_dict()}
        name = runner_name(runner)
        check_runner(old_runner, name, str(self.root), "out_dir")
        data = {"runner": name, "cases": list(known.values())}
        atomic_write(path, json.dumps(data, indent=1))

    @staticmethod
    def _row(rec) -> dict:
        case = rec.get("case", {})
        row = {"case_id": rec["case_id"], "status": rec.get("status")}
        row.update({k: case.get(k) for k in _CASE_FIELDS})
        for key, value in (case.get("overrides") or {}).items():
            row[key if key not in row and key not in _BACK else f"set_{key}"] = value
        for key, value in (rec.get("summary") or {}).items():
            row[key if key not in row and key not in _BACK else f"result_{key}"] = value
        row.update({k: rec.get(k) for k in _BACK})
        return row

    def _rewrite_summary(self):
        recs = sorted(self.records.values(), key=_grid_order)
        rows = [self._row(r) for r in recs]
        middle = list(dict.fromkeys(k for row in rows for k in row if k not in _FRONT and k not in _BACK))
        self._header = _FRONT + middle + _BACK

        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, self._header)
        w.writeheader()
        for row in rows:
            w.writerow({k: _csv_value(v) for k, v in row.items()})
        atomic_write(self.summary_path, buf.getvalue())


def _grid_order(rec):
    """Sort key of a case record in ``summary.csv``: model, then CED, ST, mu_r, seed and preset (unset first),
    then the overrides; the case id breaks what remains."""
    case = rec.get("case", {})
    key = [str(case.get("model", ""))]
    for name in _CASE_FIELDS[1:]:
        value = case.get(name)
        key.append((0, 0, 0.0, "") if value is None else (1, *_value_order(value)))
    overrides = case.get("overrides") or {}
    key.append([(name, _value_order(v)) for name, v in sorted(overrides.items())])
    return key, rec["case_id"]


def _value_order(value):
    """Sort key of one case value or override: finite numbers by value (steps=50 before 1000), everything else
    (text, None, NaN, an int beyond float range) by its JSON text after them."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:
            number = math.nan
        if math.isfinite(number):
            return 0, number, ""
    return 1, 0.0, json.dumps(value, sort_keys=True, default=str)


class SweepLocked(RuntimeError):
    """Another live process is writing to the sweep's output directory."""


def _pid_alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_summary(out_dir) -> list[dict]:
    """The rows of ``summary.csv`` as dicts of strings."""
    with open(pathlib.Path(out_dir) / "summary.csv", encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------------------------- progress
#: Least time between two progress lines that only a runner's report changed, when stderr is not a terminal
#: (a log file) [s].
NOTE_GAP_S = 30.0


def format_clock(seconds) -> str:
    """'12:05' (minutes:seconds), '1:02:03' past an hour, '--:--' for None or a non-finite value."""
    if seconds is None or not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


class Progress:
    """One progress line on stderr: cases done, running and failed, and the time left.

    The time left is the remaining cases times the mean compute time per case (from the batch
    times the workers report), divided by the number of workers.

    Args:
        total: Cases to run in this invocation.
        skipped: Cases found finished in the output directory.
        workers: Parallel workers (threads) computing batches.
        enabled: Print at all.
        stream: Where to print (default ``sys.stderr``).
    """

    def __init__(self, total, *, skipped=0, workers=1, enabled=True, stream=None):
        self.total = int(total)
        self.skipped = int(skipped)
        self.workers = max(1, int(workers))
        self.enabled = bool(enabled)
        self.stream = stream if stream is not None else sys.stderr
        self.done = 0
        self.failed = 0
        self.running = 0
        self.compute_s = 0.0
        self.computed = 0
        self.start = time.monotonic()
        self._last = 0.0
        self._shown = None  # (done, failed, running) of the last line printed
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.details: dict = {}  # source (a Dask task's key, or None) -> its runner's last report
        self._lock = threading.RLock()  # Dask workers' reports arrive on the client's event thread
        self._closed = False

    def note(self, text, source=None):
        """A runner's report on the batch it runs (``source``: which task; None in this process), shown
        after the counts until :meth:`drop`. A report within 0.2 s of the last line printed (30 s when the
        stream is not a terminal) waits for the next line; after :meth:`close`, reports are ignored."""
        text = "".join(c if c.isprintable() else " " for c in str(text))  # one row: no newlines or escapes
        with self._lock:
            if self._closed:
                return
            self.details[source] = text
        self.show(gap=None if self._tty else NOTE_GAP_S)

    def drop(self, source=None):
        """Forget the reports of ``source`` (its batch has finished)."""
        with self._lock:
            self.details.pop(source, None)

    def add(self, records: Sequence[dict]):
        """Count finished records (``status``, ``elapsed_s``)."""
        for rec in records:
            self.done += 1
            self.failed += rec.get("status") != "ok"
            self.compute_s += float(rec.get("elapsed_s") or 0.0)
            self.computed += 1

    def eta(self) -> float | None:
        """Seconds left, or None before the first batch has finished."""
        if not self.computed:
            return None
        return (self.total - self.done) * (self.compute_s / self.computed) / self.workers

    def line(self, width=None) -> str:
        """The current progress line; given a ``width`` [characters] it is too long for, the counts
        shortened first (so that the runners' reports stay in view), then the line cut."""
        skipped = f" ({self.skipped} already done)" if self.skipped else ""
        with self._lock:
            details = "".join(f" | {text}" for text in self.details.values())
        elapsed = format_clock(time.monotonic() - self.start)
        text = (f"sweep: {self.done}/{self.total} done{skipped}, {self.running} running, {self.failed} failed, "
                f"elapsed {elapsed}, left ~{format_clock(self.eta())}{details}")
        if width is None or len(text) <= width:
            return text
        return f"sweep {self.done}/{self.total}, {self.failed} failed, {elapsed}{details}"[:max(1, width)]

    def show(self, *, force=False, gap=None):
        """Print the line (at most every ``gap`` seconds, by default 0.2 on a terminal and 2 otherwise,
        unless ``force``)."""
        if not self.enabled or self._closed:
            return
        with self._lock:
            now = time.monotonic()
            gap = (0.2 if self._tty else 2.0) if gap is None else gap
            if not force and now - self._last < gap:
                return
            self._last = now
            self._shown = (self.done, self.failed, self.running)
            if self._tty:  # one terminal row, or the carriage return cannot overwrite it
                text = "\r\033[K" + self.line(self._columns() - 1)
            else:
                text = self.line()
            print(text, end="" if self._tty else "\n", file=self.stream, flush=True)

    def _columns(self) -> int:
        """The width of the terminal the stream writes to [characters] (that of stdout, else 80, if unknown)."""
        try:
            return os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, ValueError, OSError, io.UnsupportedOperation):
            return shutil.get_terminal_size().columns

    def close(self):
        """Print the final line (unless the last one printed already says the same); later reports are
        ignored."""
        with self._lock:
            self.details.clear()
            if self._shown != (self.done, self.failed, self.running):
                self.show(force=True)
            if self.enabled and self._tty:
                print(file=self.stream, flush=True)
            self._closed = True


@dataclass
class SweepResult:
    """What a sweep did.

    Attributes:
        out_dir: The output directory.
        total: Cases asked for.
        skipped: Cases found finished in ``out_dir`` and not run again.
        ran: Cases computed now.
        failed: Cases computed now that failed (their errors are in ``summary.csv``).
        elapsed_s: Wall time [s].
        case_ids: Ids of the cases computed now, in the order they finished.
        errors: Case id -> error message of the cases that failed now.
    """

    out_dir: pathlib.Path
    total: int
    skipped: int
    ran: int = 0
    failed: int = 0
    elapsed_s: float = 0.0
    case_ids: list = dataclasses.field(default_factory=list)
    errors: dict = dataclasses.field(default_factory=dict)

    def add(self, records: Sequence[dict]):
        """Count records just written."""
        for rec in records:
            self.case_ids.append(rec["case_id"])
            self.ran += 1
            if rec.get("status") != "ok":
                self.failed += 1
                self.errors[rec["case_id"]] = rec.get("error") or "failed"


def run_serial(cases: Sequence[Case], out_dir, runner=DEFAULT_RUNNER, *, batch_size=None, device=None,
               progress=True, retry_failed=False) -> SweepResult:
    """Run a sweep in this process, without Dask (same store, batches and records as ``run_sweep``).

    Args:
        cases: The cases.
        out_dir: Output directory (see :class:`ResultStore`); finished cases there are skipped.
        runner: Case runner or its import path.
        batch_size: Cases per runner call (default: the runner's ``batch_size`` attribute, else 1).
        device: Warp device (None: ``"cuda:0"`` if present, else ``"cpu"``).
        progress: Print a progress line on stderr.
        retry_failed: Run cases recorded as failed again.
    """
    start = time.monotonic()
    fn = resolve_runner(runner)
    check_batch_size(batch_size)
    device = resolve_device(device)
    cases = unique_cases(cases)
    with ResultStore(out_dir) as store:
        store.write_manifest(runner, cases)
        todo = store.pending(cases, retry_failed=retry_failed)
        result = SweepResult(store.root, total=len(cases), skipped=len(cases) - len(todo))
        bar = Progress(len(todo), skipped=result.skipped, workers=1, enabled=progress)
        try:
            size = batch_size if batch_size is not None else getattr(fn, "batch_size", 1)  # 0 is refused, not a default
            for batch in plan_batches(cases, todo, size):
                bar.running = len(batch)
                bar.show()
                records = execute_batch(fn, batch, device, bar.note if progress else None)
                for rec in records:
                    store.write(rec)
                result.add(records)
                bar.running = 0
                bar.drop()
                bar.add(records)
                bar.show()
        finally:
            bar.close()
            result.elapsed_s = time.monotonic() - start
    return result


# ---------------------------------------------------------------------------------------------- toy runner
TOY_PRESETS = {"tiny": {"particles": 8, "steps": 300}, "quick": {"particles": 27, "steps": 500}}


def _toy_case(case: Case, device: str) -> dict:
    """Spheres dropped into a plane-walled box and left to settle under the case's contact law."""
    import warp_dem as wd

    if case.preset not in TOY_PRESETS:
        raise ValueError(f"preset={case.preset!r} is not a toy preset; valid: {', '.join(TOY_PRESETS)}")
    preset = TOY_PRESETS[case.preset]
    n = int(case.get("particles", preset["particles"]))
    steps = int(case.get("steps", preset["steps"]))
    dt = float(case.get("dt", 4e-5))
    radius = 4e-3
    mu_r = case.get("rolling_friction", 0.05)
    rng = np.random.default_rng(case.seed)
    particle = wd.Material(density=2500.0, young_modulus=5e6, restitution=0.3, friction=0.5, rolling_friction=mu_r)
    wall = wd.Material(young_modulus=math.inf, restitution=0.3, friction=0.5, rolling_friction=mu_r)
    side = max(1, math.ceil(n ** (1.0 / 3.0) - 1e-9))
    width = 3.0 * radius * side
    cells = np.stack(np.meshgrid(*(np.arange(side),) * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = np.empty((n, 3))
    pos[:, :2] = (cells[:, :2] + 0.5) * (width / side) + rng.uniform(-0.2, 0.2, (n, 2)) * radius
    pos[:, 2] = radius * (1.05 + 2.2 * cells[:, 2])
    builder = wd.ModelBuilder()
    builder.add_particles(pos, radius, particle, velocities=rng.normal(0.0, 0.05, (n, 3)))
    for point, normal in [((0, 0, 0), (0, 0, 1)), ((0, 0, 0), (1, 0, 0)), ((width, 0, 0), (-1, 0, 0)),
                          ((0, 0, 0), (0, 1, 0)), ((0, width, 0), (0, -1, 0))]:
        builder.add_plane(point, normal, wall)
    cohesion = None
    if case.model == "sjkr":
        cohesion = wd.SJKR(energy_density=case.get("ced", 5e4))
    elif case.model == "elb":
        cohesion = wd.EasoBridge(surface_tension=case.get("surface_tension", 0.072))
    sim = wd.Simulator(builder.finalize(device), wd.ContactLaw(rolling=True, cohesion=cohesion), dt)
    t, ke, zmean = [0.0], [sim.kinetic_energy()], [float(pos[:, 2].mean())]

    def sample(s):
        x = s.positions()
        t.append(s.time)
        ke.append(s.kinetic_energy())
        zmean.append(float(x[:, 2].mean()))
        if not (np.all(np.isfinite(x)) and math.isfinite(ke[-1])):
            raise wd.SimulationUnstable(f"toy scene: non-finite state at step {s.step_count}", step=s.step_count,
                                        time=s.time, what="non_finite", hint="reduce the time step (override dt)")
        if np.any(np.abs(x - 0.5 * width) > 20 * width):
            raise wd.SimulationUnstable(f"toy scene: particles left the box by step {s.step_count}",
                                        step=s.step_count, time=s.time, what="escaped",
                                        hint="reduce the time step (override dt)")

    sim.step(steps, progress=sample)
    x = sim.positions()
    r = sim.model.radius_host
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    touching = int(np.sum(np.triu(d < (r[:, None] + r[None, :]), 1)))
    return {"particles": n, "steps": steps, "sim_time": sim.time, "kinetic_energy": ke[-1],
            "mean_height": zmean[-1], "max_height": float(x[:, 2].max()), "touching_pairs": touching,
            "coordination": 2.0 * touching / n, "rebuilds": sim.rebuild_count, "live_bridges": sim.live_bridges,
            "series": {"time": np.array(t), "kinetic_energy": np.array(ke), "mean_height": np.array(zmean)}}


def toy_runner(cases: Sequence[Case], device: str) -> list:
    """A real, tiny DEM scene per case: spheres settling in a plane-walled box (CPU: well under a second).

    The case's model picks the law (``hertz``: ``ContactLaw(rolling=True)``; ``sjkr``: plus
    ``SJKR(energy_density=ced)``; ``elb``: plus ``EasoBridge(surface_tension)``),
    ``rolling_friction`` sets mu_r of particles and walls, ``seed`` jitters positions and
    velocities. Presets ``"tiny"`` (8 spheres, 300 steps) and ``"quick"`` (27, 500); overrides
    ``particles``, ``steps`` and ``dt`` [s] (default 4e-5 s) (a large ``dt`` makes the run unstable, which is
    reported as :class:`warp_dem.SimulationUnstable`).

    Returns:
        Per case: ``kinetic_energy`` [J], ``mean_height`` and ``max_height`` [m],
        ``touching_pairs``, ``coordination``, ``rebuilds``, ``live_bridges``, ``sim_time`` [s], and
        the series ``time``, ``kinetic_energy``, ``mean_height`` (every 50 steps); or the
        exception of a failed case.
    """
    return run_each(cases, lambda case: _toy_case(case, device))


# ---------------------------------------------------------------------------------------------- CLI
def add_sweep_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the options of ``warp-dem sweep`` to ``parser`` (a subcommand parser); returns it.

    Grid options take a range ``start:stop:step`` (stop included when a step lands on it) or a list ``a,b,c``; the
    sweep runs their cartesian product.
    """
    grid = parser.add_argument_group("case grid (start:stop:step, stop included when a step lands on it "
                                     "(0:2:0.3 ends at 1.8), or a,b,c)")
    grid.add_argument("--model", default="sjkr", metavar="LIST",
                      help="contact models: hertz, sjkr, elb (default: sjkr)")
    grid.add_argument("--ced", default=None, metavar="GRID",
                      help="SJKR cohesion energy density [J/m^3] (default: runner's)")
    grid.add_argument("--surface-tension", default=None, metavar="GRID",
                      help="ELB surface tension [N/m] (default: runner's)")
    grid.add_argument("--rolling-friction", default=None, metavar="GRID",
                      help="rolling friction mu_r [-] (default: runner's)")
    grid.add_argument("--seed", default="0", metavar="GRID", help="random seeds (default: 0)")
    grid.add_argument("--preset", default="quick", metavar="LIST", help="scene presets (default: quick)")
    grid.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUES",
                      help="another runner option as a grid axis, e.g. --set gate_speed=0.1,0.2 (repeatable)")
    run = parser.add_argument_group("execution")
    run.add_argument("--out", default="results/sweep", metavar="DIR", help="output directory; finished cases there are "
                     "skipped, so rerunning the same command resumes a sweep (default: results/sweep)")
    run.add_argument("--runner", default=DEFAULT_RUNNER, metavar="MODULE:FUNC",
                     help=f"case runner 'module:function' or 'file.py:function' (default: {DEFAULT_RUNNER}; "
                          f"{TOY_RUNNER} is a tiny test scene)")
    run.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="Dask scheduler address (e.g. tcp://host:8786); default: start a local cluster "
                          "with one worker per GPU (one CPU worker without GPUs)")
    run.add_argument("--workers", type=int, default=None, metavar="N",
                     help="local cluster size (default: GPU count, or 1; `warp-dem sweep` runs in this process "
                          "when at most one GPU is visible or --device is given); 0 runs in this process without Dask")
    run.add_argument("--batch-size", type=int, default=None, metavar="N",
                     help="cases per runner call, e.g. batched worlds on one GPU (default: the runner's, or 1)")
    run.add_argument("--device", default=None, metavar="DEVICE",
                     help="Warp device for the runner (default: cuda:0 of each "
                     "worker's GPU if it has one, else cpu)")
    run.add_argument("--retry-failed", action="store_true", help="run cases recorded as failed again")
    run.add_argument("--dry-run", action="store_true", help="list the cases and their state, run nothing")
    run.add_argument("--no-progress", action="store_true", help="no progress line on stderr")
    return parser


def cases_from_args(args) -> list[Case]:
    """The case grid that ``add_sweep_arguments`` options describe.

    Raises:
        ValueError: Naming the option at fault.
    """
    def floats(text, name):
        if text is None:
            return [None]
        values = parse_values(text, name)
        bad = [v for v in values if v < 0]
        if bad:
            raise ValueError(f"{_option(name)}={text!r}: {bad[0]:g} is negative; valid: >= 0")
        return values

    seeds = parse_values(getattr(args, "seed", "0"), "seed", kind=int)
    if any(s < 0 for s in seeds):
        raise ValueError(f"--seed={args.seed!r}: seeds must be >= 0")
    overrides = {}
    for item in getattr(args, "overrides", None) or []:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--set={item!r}: give NAME=VALUES, e.g. --set gate_speed=0.1,0.2")
        name = name.strip()
        if name in _CASE_FIELDS:
            raise ValueError(f"--set={item!r}: use --{name.replace('_', '-')} for {name}")
        if name in overrides:
            raise ValueError(f"--set={item!r}: {name} is set twice; give its values once, e.g. --set {name}=a,b")
        overrides[name] = parse_values(text, f"--set {name}", kind="auto")
    models = parse_names(args.model, "model", MODELS)
    for option, user in (("ced", "sjkr"), ("surface_tension", "elb")):
        if getattr(args, option, None) is not None and user not in models:
            raise ValueError(f"{_option(option)}={getattr(args, option)!r} applies to --model {user} only, and "
                             f"--model is {','.join(models)}: add {user} to --model or leave {_option(option)} out")
    return expand_grid(models=models,
                       ced=floats(args.ced, "ced"), surface_tension=floats(args.surface_tension, "surface_tension"),
                       rolling_friction=floats(args.rolling_friction, "rolling_friction"), seeds=seeds,
                       presets=parse_names(args.preset, "preset"), overrides=overrides)


def check_cases(runner, cases: Sequence[Case]):
    """Run the runner's ``check_case(case)`` (if it has one) on every case before any runs.

    Raises:
        ValueError: Naming the first cases the runner cannot build and why.
    """
    check = getattr(runner, "check_case", None)
    if check is None:
        return
    bad = {}  # error text -> labels of the cases it refuses (one error usually refuses many cases)
    for case in cases:
        try:
            check(case)
        except (ValueError, TypeError) as exc:
            bad.setdefault(str(exc), []).append(case.label())
    if bad:
        count = sum(len(labels) for labels in bad.values())
        parts = []
        for error, labels in list(bad.items())[:3]:
            which = labels[0] if len(labels) == 1 else f"{labels[0]} and {len(labels) - 1} more"
            parts.append(f"{error} ({which})")
        more = f"; and {len(bad) - 3} other errors" if len(bad) > 3 else ""
        raise ValueError(f"{count} of {len(cases)} cases cannot run: " + "; ".join(parts) + more)


def sweep_main(args) -> int:
    """Run ``warp-dem sweep`` from parsed ``add_sweep_arguments`` options.

    Returns:
        Exit status: 0 when every case succeeded, 1 when some failed (recorded in
        ``summary.csv``; also those of an earlier run that this one skipped, without
        ``--retry-failed``), 2 for bad options or a folder another sweep is writing, 130 when
        interrupted (rerun to resume).
    """
    try:
        cases = cases_from_args(args)
        if args.batch_size is not None and args.batch_size < 1:
            raise ValueError(f"--batch-size={args.batch_size}: must be >= 1")
        if args.workers is not None and args.workers < 0:
            raise ValueError(f"--workers={args.workers}: must be >= 0")
        out = pathlib.Path(args.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out={args.out}: not a folder (a file of that name exists); give a folder for the "
                             "sweep's results")
        # Fail here, not on every worker; cases already recorded (done, or failed: --retry-failed) are not
        # checked again, so a folder whose grid holds a recorded failure still resumes.
        store = ResultStore(args.out, lock=False)
        pending = store.pending(cases, retry_failed=args.retry_failed)
        check_cases(resolve_runner(args.runner), pending)
        if pending and not args.dry_run and args.device not in (None, "", "auto") and not args.scheduler:
            # Workers of this machine (or this process) run on its devices: a device it lacks would fail every
            # case, one batch at a time, and record the failures. (A --scheduler's workers may have others.)
            from .builder import warp_device

            warp_device(args.device, "--device")
            if args.workers not in (None, 0) and str(args.device).startswith("cuda:") and str(args.device) != "cuda:0":
                raise ValueError(f"--device {args.device} with --workers {args.workers}: each local worker sees one "
                                 "GPU, as cuda:0 (CUDA_VISIBLE_DEVICES); leave --device out to use every GPU, or "
                                 f"run on {args.device} in this process with --workers 0")
        check_runner(recorded_runner(out), runner_name(args.runner), f"--out={args.out}", "--out")
        if not args.dry_run:
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"--out={args.out}: cannot create it ({exc})") from None
    except ValueError as exc:
        print(f"warp-dem sweep: error: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        store = ResultStore(args.out, lock=False)
        for case in cases:
            print(f"{case.case_id}  {store.status(case.case_id) or 'pending':10s}  {case.label()}")
        todo = store.pending(cases, retry_failed=args.retry_failed)
        print(f"{len(cases)} cases, {len(todo)} to run -> {store.root}", file=sys.stderr)
        return 0
    options = dict(batch_size=args.batch_size, device=args.device, progress=not args.no_progress,
                   retry_failed=args.retry_failed)
    try:
        if args.workers == 0:
            if args.scheduler:
                print("warp-dem sweep: error: --workers 0 (in this process) and --scheduler exclude each other",
                      file=sys.stderr)
                return 2
            result = run_serial(cases, args.out, args.runner, **options)
        else:
            if importlib.util.find_spec("distributed") is None:
                print("warp-dem sweep: error: Dask is not installed (pip install 'warp_dem[dask]'); or run in "
                      "this process with --workers 0", file=sys.stderr)
                return 2
            from .distributed import run_sweep

            result = run_sweep(cases, args.out, args.runner, scheduler=args.scheduler, workers=args.workers,
                               **options)
    except (SweepLocked, ConnectionError) as exc:
        print(f"warp-dem sweep: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nwarp-dem sweep: interrupted; finished cases are in {args.out}; run the same command again "
              "to resume", file=sys.stderr)
        return 130
    for case_id, error in list(result.errors.items())[:5]:
        print(f"  failed {case_id}: {error.splitlines()[0][:300] if error else ''}", file=sys.stderr)
    if len(result.errors) > 5:
        print(f"  ... and {len(result.errors) - 5} more (see the error column of summary.csv)", file=sys.stderr)
    failed_before = 0 if args.retry_failed else sum(store.status(c.case_id) == "failed" for c in cases)
    earlier = f" ({failed_before} of them failed: --retry-failed runs them again)" if failed_before else ""
    print(f"warp-dem sweep: {result.ran} cases run ({result.failed} failed), {result.skipped} already done{earlier}, "
          f"in {result.elapsed_s:.1f} s -> {result.out_dir / 'summary.csv'}", file=sys.stderr)
    grid = {store._aliases.get(c.case_id, c.case_id) for c in cases}
    others = len(set(store.records) - grid)  # read before this run: the folder's earlier grids
    if others:
        print(f"warp-dem sweep: note: {args.out} also holds {others} case(s) of another grid; summary.csv and the "
              "figure show them too (use another --out for a sweep of its own)", file=sys.stderr)
    return 1 if result.failed or failed_before else 0


def main(argv=None) -> int:
    """``python -m warp_dem.sweep ...``: the sweep command without the rest of the CLI."""
    # Run the imported module, not __main__: its Case objects must unpickle as warp_dem.sweep.Case on workers.
    from warp_dem import sweep

    parser = sweep.add_sweep_arguments(argparse.ArgumentParser(prog="warp-dem sweep",
                                                               description=sweep.__doc__.split("\n")[0]))
    return sweep.sweep_main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
