"""Calibration sweeps on Dask distributed: one worker per GPU, results streamed into a resumable store.

:func:`run_sweep` splits the cases into batches (:func:`warp_dem.sweep.plan_batches`), submits one
Dask task per batch and writes each batch's records into the output directory as soon as it
finishes (:class:`warp_dem.sweep.ResultStore`), so an interrupted sweep is resumed by running the
same command again.

Failures, from the smallest to the largest:

* A case that raises (e.g. :class:`warp_dem.SimulationUnstable`) is recorded with its error
  (``status=failed``) by the runner wrapper on the worker; the sweep goes on.
* A runner that raises for its batch as a whole: the worker runs the batch's cases one at a time.
* A worker process that dies (segfault, ``os._exit``, out of memory): the scheduler runs its task
  again elsewhere, up to ``allowed_failures`` times (Dask's ``distributed.scheduler.allowed-failures``;
  note that ``Client.submit(retries=...)`` does *not* cover a dead worker, only a raised exception).
  When the task has killed more workers than that, :func:`run_sweep` resubmits its cases one per
  task, so only the case that kills workers is recorded as failed.

Dask is imported only inside the functions of this module, so ``import warp_dem`` works without it.

Running on a cluster of GPU machines::

    dask scheduler                                                       # on one host
    CUDA_VISIBLE_DEVICES=0 dask worker tcp://HOST:8786 --nthreads 1 &    # one worker per GPU
    CUDA_VISIBLE_DEVICES=1 dask worker tcp://HOST:8786 --nthreads 1 &
    warp-dem sweep --model sjkr --ced 0:2e6:2.5e5 --scheduler tcp://HOST:8786 --out results/ced

Workers need warp_dem installed and, for the output, nothing else: records travel back to the
client, which alone writes ``--out``. A runner's progress reports within its batch travel as Dask events
(on a topic of the sweep's own, named from :data:`PROGRESS_TOPIC`) to the client's progress line.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import pathlib
import threading
import time
import uuid
from collections.abc import Sequence

from .sweep import (
    DEFAULT_RUNNER,
    Case,
    Progress,
    ResultStore,
    SweepResult,
    check_batch_size,
    execute_batch,
    failure_record,
    plan_batches,
    resolve_runner,
    unique_cases,
)

__all__ = ["PROGRESS_TOPIC", "WorkerLost", "gpu_count", "kernel_cache_dir", "run_sweep", "start_local_cluster"]

#: The start of the Dask event topic on which workers send their runners' progress reports to the client
#: (each sweep adds a tag of its own, so that sweeps sharing one Client keep their reports apart).
PROGRESS_TOPIC = "warp-dem-progress"


class WorkerLost(RuntimeError):
    """The worker processes running a case kept dying (the case is recorded as failed with this error)."""


def gpu_count() -> int:
    """CUDA devices Warp sees in this process (0 without a GPU or driver)."""
    import warp as wp

    return int(wp.get_cuda_device_count())


def _visible_gpus(count):
    """The CUDA_VISIBLE_DEVICES entries of the GPUs this process sees, in Warp's order."""
    mask = os.environ.get("CUDA_VISIBLE_DEVICES")
    if mask:
        entries = [e.strip() for e in mask.split(",") if e.strip()]
        if len(entries) >= count:
            return entries[:count]
    return [str(i) for i in range(count)]


def kernel_cache_dir(path=None) -> str | None:
    """The Warp kernel cache workers should share with this process, or None for Warp's default.

    In order: ``path``; ``$WARP_DEM_KERNEL_CACHE``; ``$WARP_CACHE_PATH``; the directory this
    process configured in ``wp.config.kernel_cache_dir`` (without the version subdirectory that
    ``wp.init()`` appends). Warp's default (a per-user directory) is shared anyway.
    """
    for candidate in (path, os.environ.get("WARP_DEM_KERNEL_CACHE"), os.environ.get("WARP_CACHE_PATH")):
        if candidate:
            return str(pathlib.Path(candidate).expanduser().resolve())
    import warp as wp

    configured = wp.config.kernel_cache_dir
    if not configured:
        return None
    p = pathlib.Path(configured)
    if p.name == wp.config.version and _warp_initialized():
        p = p.parent
    return str(p.resolve())


def _warp_initialized() -> bool:
    try:
        from warp._src import context
    except ImportError:  # a Warp without this layout: assume initialised, so nothing is changed
        return True
    return getattr(context, "runtime", None) is not None


def _configure_warp(kernel_cache):
    """On a worker, before Warp initialises: share the kernel cache and keep Warp quiet (its module loads too)."""
    import warp as wp

    from .cli_args import quiet_warp

    quiet_warp()
    if kernel_cache and not _warp_initialized():
        try:
            os.makedirs(kernel_cache, exist_ok=True)
        except OSError:
            return  # not usable on this host: Warp's default cache
        os.environ["WARP_CACHE_PATH"] = kernel_cache
        wp.config.kernel_cache_dir = kernel_cache


def _task_reporter(topic):
    """On a worker: ``report(text)`` sending the runner's lines to the client's progress line as events of
    ``topic`` tagged with the running task's key (None outside a task, or without a topic)."""
    if not topic:
        return None
    try:
        from distributed import get_worker

        worker = get_worker()
        key = worker.get_current_task()
    except (ImportError, ValueError, AttributeError):
        return None

    def report(text):
        try:
            worker.log_event(topic, {"key": key, "text": str(text)})
        except Exception:  # progress only: never fail a batch over it
            pass

    return report


def _worker_batch(runner, cases, device, kernel_cache, topic=None):
    """The task a worker runs: configure Warp once, then :func:`warp_dem.sweep.execute_batch` (with a
    :func:`_task_reporter` on ``topic`` for runners that report their progress)."""
    _configure_warp(kernel_cache)
    return execute_batch(runner, cases, device, _task_reporter(topic))


def start_local_cluster(workers=None, *, kernel_cache=None, allowed_failures=3, dashboard=False,
                        silence_logs=True):
    """Start a Dask cluster on this machine: one single-threaded worker process per GPU.

    Each worker's ``CUDA_VISIBLE_DEVICES`` names one GPU (round robin when ``workers`` exceeds
    the GPU count), so the runner's ``"cuda:0"`` is that worker's own GPU; GPU workers also
    advertise the resource ``GPU=1``. Without a GPU, the workers run on the CPU.

    Args:
        workers: Number of worker processes (default: the GPU count, or 1 without GPUs).
        kernel_cache: Warp kernel cache directory for the workers (see :func:`kernel_cache_dir`).
        allowed_failures: Worker deaths a task may cause before the scheduler gives it up.
        dashboard: Serve the Dask dashboard (on a free port).
        silence_logs: Show only warnings and errors of the scheduler and workers.

    Returns:
        A ``distributed.SpecCluster`` (close it, or use it as a context manager).
    """
    import logging

    import dask
    from distributed import Nanny, Scheduler, SpecCluster
    from distributed.system import MEMORY_LIMIT

    gpus = gpu_count()
    n = int(workers) if workers is not None else max(gpus, 1)
    if n < 1:
        raise ValueError(f"workers={workers!r} is out of range; valid: >= 1")
    visible = _visible_gpus(gpus)
    env = {"WARP_CACHE_PATH": kernel_cache} if kernel_cache else {}
    log_level = logging.WARNING if silence_logs else False
    spec = {}
    for i in range(n):
        options = {"nthreads": 1, "memory_limit": int(MEMORY_LIMIT // n), "env": dict(env),
                   "silence_logs": log_level}
        if gpus:
            options["env"]["CUDA_VISIBLE_DEVICES"] = visible[i % gpus]
            options["resources"] = {"GPU": 1}
        spec[f"warp-dem-{i}"] = {"cls": Nanny, "options": options}
    scheduler = {"cls": Scheduler, "options": {"allowed_failures": int(allowed_failures),
                                               "dashboard": bool(dashboard),
                                               "dashboard_address": ":0"}}  # a free port, never 8787
    # One task per worker thread at a time: a long batch never waits behind another on a busy
    # worker while a second worker idles, and a dying worker takes only its own task down.
    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
        return SpecCluster(workers=spec, scheduler=scheduler, silence_logs=log_level, name="warp-dem")


@contextlib.contextmanager
def _connect(scheduler, workers, kernel_cache, allowed_failures):
    from distributed import Client

    if isinstance(scheduler, Client):
        yield scheduler
        return
    if scheduler is not None:
        try:
            client = Client(scheduler)
        except (OSError, TimeoutError) as exc:
            raise ConnectionError(f"--scheduler={scheduler!r}: cannot connect to the Dask scheduler: {exc}") from exc
        try:
            yield client
        finally:
            client.close()
        return
    cluster = start_local_cluster(workers, kernel_cache=kernel_cache, allowed_failures=allowed_failures)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def _thread_count(client) -> int:
    try:
        info = client.scheduler_info()
        workers = info.get("workers", {}) if isinstance(info, dict) else {}
        return max(1, sum(int(w.get("nthreads", 1)) for w in workers.values()))
    except Exception:  # progress only
        return 1


def run_sweep(cases: Sequence[Case], out_dir, runner=DEFAULT_RUNNER, *, scheduler=None, batch_size=None,
              workers=None, device=None, progress=True, retry_failed=False, kernel_cache=None, allowed_failures=3,
              max_attempts=2) -> SweepResult:
    """Run a sweep on a Dask cluster, writing every finished case to ``out_dir`` at once.

    Cases already recorded in ``out_dir`` are skipped, so running the same command again resumes
    an interrupted sweep without computing or writing anything twice.

    Args:
        cases: The cases (e.g. from :func:`warp_dem.sweep.expand_grid`).
        out_dir: Output directory (see :class:`warp_dem.sweep.ResultStore`).
        runner: Case runner import path (``"module:function"`` or ``"file.py:function"``), which
            each worker imports, or a picklable callable.
        scheduler: None: start a local cluster (:func:`start_local_cluster`); a scheduler
            address (``"tcp://host:8786"``) or a ``Cluster`` object to connect to; or a
            ``distributed.Client`` to use as it is.
        batch_size: Cases per task (default: the runner's ``batch_size`` attribute, else 1).
            A batch holds cases of one model and preset.
        workers: Local cluster size (default: one per GPU, or 1); ignored with ``scheduler``.
        device: Warp device for the runner (default: ``"cuda:0"`` on a worker that sees a GPU,
            which a local cluster pins to one GPU per worker, else ``"cpu"``).
        progress: Print a progress line on stderr.
        retry_failed: Run cases recorded as failed again.
        kernel_cache: Warp kernel cache directory for the workers (default: for a local cluster,
            :func:`kernel_cache_dir`; with ``scheduler``, the workers' own).
        allowed_failures: Worker deaths per task before the local scheduler gives the task up.
        max_attempts: Submissions of a single-case task whose workers died before the case is
            recorded as failed with :class:`WorkerLost`.

    Returns:
        A :class:`warp_dem.sweep.SweepResult`.

    Raises:
        ValueError: When the runner cannot be imported here (checked before any work starts).
        KeyboardInterrupt: After cancelling the outstanding tasks; finished cases stay written.
    """
    start = time.monotonic()
    resolve_runner(runner)  # fail now, not once per worker
    check_batch_size(batch_size)
    if int(max_attempts) < 1:
        raise ValueError(f"max_attempts={max_attempts!r} is out of range; valid: >= 1")
    cases = unique_cases(cases)
    with ResultStore(out_dir) as store:
        store.write_manifest(runner, cases)
        todo = store.pending(cases, retry_failed=retry_failed)
        result = SweepResult(store.root, total=len(cases), skipped=len(cases) - len(todo))
        if not todo:
            Progress(0, skipped=result.skipped, enabled=progress).close()
            return result
        size = batch_size if batch_size is not None else getattr(resolve_runner(runner), "batch_size", 1)
        batches = plan_batches(cases, todo, size)
        # A local cluster shares this process's kernel cache; remote workers keep their own unless told.
        cache = kernel_cache_dir(kernel_cache) if scheduler is None else kernel_cache and str(kernel_cache)
        try:
            with _connect(scheduler, workers, cache, allowed_failures) as client:
                _stream(client, store, batches, result, runner=runner, device=device, kernel_cache=cache,
                        progress=progress, max_attempts=int(max_attempts))
        finally:
            result.elapsed_s = time.monotonic() - start
    return result


def _stream(client, store, batches, result, *, runner, device, kernel_cache, progress, max_attempts):
    """Submit the batches and write each record as its batch finishes; resubmit what dead workers lost."""
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    threads = _thread_count(client)
    bar = Progress(sum(len(b) for b in batches), skipped=result.skipped, workers=threads, enabled=progress)
    tag = uuid.uuid4().hex[:8]
    counter = itertools.count()
    pending = {}  # future -> (batch, attempt), in submission order
    live = set()  # keys of the tasks not finished: a report arriving after its task is ignored
    live_lock = threading.Lock()  # reports arrive on the client's event thread
    queue = as_completed()
    topic = f"{PROGRESS_TOPIC}-{tag}" if progress else None

    def on_report(event):
        message = event[1] if isinstance(event, tuple) and len(event) == 2 else event
        if isinstance(message, dict):
            with live_lock:
                if message.get("key") in live:
                    bar.note(message.get("text", ""), source=message["key"])

    def submit(batch, attempt):
        key = f"warp-dem-{tag}-{next(counter)}-{batch[0].case_id}"
        with live_lock:
            live.add(key)
        future = client.submit(_worker_batch, runner, list(batch), device, kernel_cache, topic, key=key,
                               pure=False)
        pending[future] = (batch, attempt)
        queue.add(future)

    def show():
        bar.running = sum(len(b) for b, _ in list(pending.values())[:threads])
        bar.show()

    try:
        if topic:
            client.subscribe_topic(topic, on_report)
        for batch in batches:
            submit(batch, 1)
        show()
        for future in queue:
            batch, attempt = pending.pop(future)
            with live_lock:
                live.discard(future.key)
                bar.drop(future.key)
            try:
                records = future.result()
            except Exception as exc:  # the task never returned: its workers died, or it raised
                records = []
                died = isinstance(exc, KilledWorker)
                if len(batch) > 1:
                    for case in batch:  # find the culprit: one task per case
                        submit([case], 1)
                elif died and attempt < max_attempts:
                    submit(batch, attempt + 1)
                elif died:
                    lost = WorkerLost(f"the worker process died each time this case ran ({attempt} "
                                      f"submission(s)): {type(exc).__name__}: {exc}")
                    records = [failure_record(batch[0], lost)]
                else:
                    records = [failure_record(batch[0], exc)]
            finally:
                future.release()
            for rec in records:
                store.write(rec)
            result.add(records)
            bar.add(records)
            show()
    except BaseException:
        client.cancel(list(pending))
        raise
    finally:
        with live_lock:  # reports still in flight (of cancelled tasks) are ignored from here
            live.clear()
        bar.running = 0
        bar.close()
        if topic:
            try:
                client.unsubscribe_topic(topic)
            except Exception:  # a closed client: nothing left to unsubscribe from
                pass
