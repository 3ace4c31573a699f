"""Sweeps on a Dask LocalCluster (2 worker processes, 1 thread each, CPU): equal results, dead workers, resuming.

The runners used here live in this file and are named by path (``"<this file>:function"``), so
the worker processes import them themselves.
"""

import json
import os
import pathlib
import time
import uuid

import numpy as np
import pytest
from simtools import bitwise_equal

from warp_dem import sweep
from warp_dem.sweep import Case, run_serial

distributed = pytest.importorskip("distributed")
from warp_dem.distributed import kernel_cache_dir, run_sweep, start_local_cluster  # noqa: E402

HERE = pathlib.Path(__file__).resolve()
COUNTING = f"{HERE}:counting_runner"
REPORTING = f"{HERE}:reporting_runner"


def counting_runner(cases, device):
    """Cheap deterministic results; leaves one marker file per case invocation in the case's ``marks`` dir.

    Override ``crash="once"`` kills the worker process the first time the case runs,
    ``crash="always"`` every time.
    """
    out = []
    for case in cases:
        marks = pathlib.Path(case.get("marks"))
        (marks / f"{case.case_id}.{os.getpid()}.{uuid.uuid4().hex}.run").touch()
        crash = case.get("crash")
        if crash == "always" or (crash == "once" and _first_time(marks / f"{case.case_id}.crashed")):
            os._exit(13)  # the worker process dies: no exception, no result
        out.append({"value": 0.25 + case.seed, "pid": os.getpid(), "series": {"x": np.arange(4.0) * case.seed}})
    return out


def reporting_runner(cases, device, report=None):
    """Reports a line on its batch, then holds the batch long enough for the line to reach the client."""
    if report is not None:
        report(f"worker pid {os.getpid()}: cases {[c.seed for c in cases]} half done")
        time.sleep(1.5)
    return [{"value": 0.25 + c.seed, "reported": report is not None} for c in cases]


def _first_time(path):
    try:
        with open(path, "x"):
            return True
    except FileExistsError:
        return False


def _runs(marks):
    counts = {}
    for p in pathlib.Path(marks).glob("*.run"):
        case_id = p.name.split(".")[0]
        counts[case_id] = counts.get(case_id, 0) + 1
    return counts


def _cases(marks, n, **crash):
    return [Case(model="hertz", seed=s, preset="tiny",
                 overrides={"marks": str(marks), **({"crash": crash[str(s)]} if str(s) in crash else {})})
            for s in range(n)]


def _records(out):
    return {p.stem: json.loads(p.read_text()) for p in (pathlib.Path(out) / "cases").glob("*.json")}


def _assert_exactly_once(out, cases):
    rows = sweep.read_summary(out)
    assert sorted(r["case_id"] for r in rows) == sorted(c.case_id for c in cases)
    assert set(_records(out)) == {c.case_id for c in cases}


@pytest.fixture(scope="module")
def cluster():
    """One 2-worker cluster for the tests below (workers killed by a test are restarted by their nanny)."""
    with start_local_cluster(2, kernel_cache=kernel_cache_dir(), allowed_failures=1) as c:
        yield c


@pytest.fixture
def client(cluster):
    with distributed.Client(cluster) as cl:
        cl.wait_for_workers(2, timeout=60)
        yield cl
        cl.run_on_scheduler(_set_allowed_failures, 1)


def _set_allowed_failures(n, dask_scheduler=None):
    dask_scheduler.allowed_failures = n


def test_kernel_cache_is_the_test_cache():
    expected = os.environ.get("WARP_DEM_KERNEL_CACHE", str(HERE.parents[1] / ".warp_cache"))
    assert kernel_cache_dir() == str(pathlib.Path(expected).resolve())


def test_a_zero_batch_size_is_refused_before_any_cluster_starts(tmp_path):
    """batch_size=0 names the option (it was taken for the runner's default)."""
    with pytest.raises(ValueError, match="batch_size=0"):
        run_sweep([Case(seed=1)], tmp_path / "out", COUNTING, batch_size=0, progress=False)


def test_local_cluster_pins_one_gpu_per_worker(monkeypatch):
    """With GPUs (faked here), each worker gets one of this process's visible GPUs and the resource GPU=1."""
    import warp_dem.distributed as wdd

    monkeypatch.setattr(wdd, "gpu_count", lambda: 2)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,7")
    with wdd.start_local_cluster(kernel_cache=kernel_cache_dir()) as c, distributed.Client(c) as cl:
        cl.wait_for_workers(2, timeout=60)
        masks = cl.run(lambda: os.environ.get("CUDA_VISIBLE_DEVICES"))
        caches = cl.run(lambda: os.environ.get("WARP_CACHE_PATH"))
        workers = cl.scheduler_info()["workers"].values()
    assert sorted(masks.values()) == ["4", "7"]
    assert set(caches.values()) == {kernel_cache_dir()}
    assert all(w["nthreads"] == 1 and w["resources"] == {"GPU": 1} for w in workers)


def test_cluster_results_equal_one_process(tmp_path, capsys):
    """Real toy physics: a new cluster (2 processes, shared kernel cache) reproduces the serial run bitwise."""
    cases = [Case(model="hertz", preset="tiny"), Case(model="hertz", preset="tiny", seed=1),
             Case(model="sjkr", ced=1e5, preset="tiny"), Case(model="sjkr", ced=0.0, preset="tiny"),
             Case(model="elb", surface_tension=0.1, preset="tiny"),
             # fails at step 650: 5% inside the up-front bound (6.66e5 J/m^3 here), but pulled past 0.5 R
             Case(model="sjkr", ced=6.3e5, preset="tiny", overrides={"steps": 800})]
    serial = run_serial(cases, tmp_path / "serial", sweep.TOY_RUNNER, device="cpu", progress=False)
    result = run_sweep(cases, tmp_path / "dask", sweep.TOY_RUNNER, workers=2, batch_size=2, device="cpu")
    assert (serial.ran, serial.failed) == (result.ran, result.failed) == (6, 1)
    assert "sweep: 6/6 done" in capsys.readouterr().err
    a, b = _records(tmp_path / "serial"), _records(tmp_path / "dask")
    assert set(a) == set(b) == {c.case_id for c in cases}
    for case_id in a:
        assert a[case_id]["status"] == b[case_id]["status"]
        assert a[case_id]["summary"] == b[case_id]["summary"]  # floats exactly equal (JSON round-trips)
        assert b[case_id]["pid"] != os.getpid()  # computed in a worker process
        sa = sweep.ResultStore(tmp_path / "serial", lock=False).load_series(case_id)
        sb = sweep.ResultStore(tmp_path / "dask", lock=False).load_series(case_id)
        assert sa.keys() == sb.keys() and all(bitwise_equal(sa[k], sb[k]) for k in sa)
    failed = [r for r in b.values() if r["status"] == "failed"]
    assert len(failed) == 1 and "SimulationUnstable" in failed[0]["error"]
    drop = {"elapsed_s", "finished_at"}
    rows_a = sorted(tuple(sorted((k, v) for k, v in r.items() if k not in drop)) for r in sweep.read_summary(
        tmp_path / "serial"))
    rows_b = sorted(tuple(sorted((k, v) for k, v in r.items() if k not in drop)) for r in sweep.read_summary(
        tmp_path / "dask"))
    assert rows_a == rows_b


def test_worker_reports_reach_the_progress_line(client, tmp_path, capsys, monkeypatch):
    """A runner's report on a worker travels as a Dask event to this process's progress line."""
    monkeypatch.setattr(sweep, "NOTE_GAP_S", 0.0)
    cases = [Case(model="hertz", seed=s, preset="tiny") for s in range(4)]
    result = run_sweep(cases, tmp_path / "out", REPORTING, scheduler=client, batch_size=2)
    assert (result.ran, result.failed) == (4, 0)
    err = capsys.readouterr().err
    assert "cases [0, 1] half done" in err and "cases [2, 3] half done" in err, err
    assert f"worker pid {os.getpid()}:" not in err  # computed and reported in the workers
    lines = [line for line in err.splitlines() if line.startswith("sweep:")]
    assert "|" not in lines[-1]  # a finished batch's report is gone from the line
    assert all(r["summary"]["reported"] is True for r in _records(tmp_path / "out").values())


def test_two_sweeps_on_one_client_keep_their_reports(client, tmp_path, capsys, monkeypatch):
    """Each sweep listens on a topic of its own: a second sweep on the same Client neither takes over nor
    ends the first one's reports."""
    import threading

    monkeypatch.setattr(sweep, "NOTE_GAP_S", 0.0)
    results = {}

    def one(name, seeds):
        cases = [Case(model="hertz", seed=s, preset="tiny") for s in seeds]
        results[name] = run_sweep(cases, tmp_path / name, REPORTING, scheduler=client, batch_size=2)

    threads = [threading.Thread(target=one, args=("a", (10, 11))), threading.Thread(target=one, args=("b", (20, 21)))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert results["a"].ran == results["b"].ran == 2
    err = capsys.readouterr().err
    assert "cases [10, 11] half done" in err and "cases [20, 21] half done" in err, err


@pytest.mark.parametrize("allowed_failures", [1, 0])
def test_dead_worker_batch_is_rerun(client, tmp_path, allowed_failures):
    """A worker dies mid-sweep: its batch runs again (scheduler or resubmission); every case is stored once."""
    client.run_on_scheduler(_set_allowed_failures, allowed_failures)
    marks = tmp_path / "marks"
    marks.mkdir()
    cases = _cases(marks, 6, **{"3": "once"})
    result = run_sweep(cases, tmp_path / "out", COUNTING, scheduler=client, batch_size=2, progress=False)
    assert (result.ran, result.failed) == (6, 0)
    assert sorted(result.case_ids) == sorted(c.case_id for c in cases)
    _assert_exactly_once(tmp_path / "out", cases)
    runs = _runs(marks)
    assert runs[cases[3].case_id] == 2  # killed once, then completed
    # Others run twice at most: the batch partner of the crash, and a finished batch whose result
    # was still held by the dying worker (Dask recomputes a lost result).
    assert all(runs[c.case_id] <= 2 for c in cases), [runs[c.case_id] for c in cases]
    recs = _records(tmp_path / "out")
    assert all(recs[c.case_id]["summary"]["value"] == 0.25 + c.seed for c in cases)


def test_case_that_always_kills_its_worker_is_recorded_failed(client, tmp_path):
    client.run_on_scheduler(_set_allowed_failures, 0)
    marks = tmp_path / "marks"
    marks.mkdir()
    cases = _cases(marks, 4, **{"1": "always"})
    result = run_sweep(cases, tmp_path / "out", COUNTING, scheduler=client, batch_size=2, max_attempts=1,
                       progress=False)
    assert (result.ran, result.failed) == (4, 1)
    _assert_exactly_once(tmp_path / "out", cases)
    rec = _records(tmp_path / "out")[cases[1].case_id]
    assert rec["status"] == "failed" and rec["error_type"] == "WorkerLost" and "died" in rec["error"]
    runs = _runs(marks)
    assert runs[cases[1].case_id] == 2  # in its batch of 2, then alone
    # Its partner ran in that batch and alone, plus once more if the worker holding its finished
    # result died before the client fetched it (Dask then recomputes the lost result).
    assert all(runs[c.case_id] <= 3 for c in cases), [runs[c.case_id] for c in cases]


def test_rerun_computes_only_missing_cases(cluster, tmp_path):
    """An interrupted sweep (some cases written, a torn summary row) is completed by running it again."""
    marks = tmp_path / "marks"
    marks.mkdir()
    cases = _cases(marks, 7)
    out = tmp_path / "out"
    run_serial(cases[:3], out, COUNTING, progress=False)  # the part that finished before the interruption
    with open(out / "summary.csv", "a") as f:
        f.write(f"{cases[5].case_id},ok,hert")  # cut off mid-row: no record behind it
    first = _runs(marks)
    assert set(first) == {c.case_id for c in cases[:3]}
    address = cluster.scheduler_address  # connect by address, as `warp-dem sweep --scheduler ADDRESS` does
    result = run_sweep(cases, out, COUNTING, scheduler=address, batch_size=2, progress=False)
    assert (result.total, result.skipped, result.ran) == (7, 3, 4)
    assert sorted(result.case_ids) == sorted(c.case_id for c in cases[3:])
    runs = _runs(marks)
    assert runs == {c.case_id: 1 for c in cases}  # nothing computed twice
    _assert_exactly_once(out, cases)
    again = run_sweep(cases, out, COUNTING, scheduler=address, progress=False)
    assert (again.skipped, again.ran) == (7, 0) and _runs(marks) == runs
