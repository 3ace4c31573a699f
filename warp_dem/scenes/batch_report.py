"""Progress of a sweep runner's batch, as short lines for the sweep's progress line.

A batch of the paper-scale drawdown runs for minutes (27 worlds of 2 s: the packings' settle, the kernels'
build and about 200 s of stepping on an H100), and the sweep's own line only moves when a batch finishes.
:class:`BatchReporter` turns the batch's ``progress(sim)`` and ``log(line)`` callbacks into ``report(text)``
calls: while it builds (its stages, and the settle's and relaxation's simulated time), then while it runs
(simulated time since gate opening against the longest ``end_time``, worlds finished, throughput).
"""

import math
import time

from ..sweep import format_clock

#: Least wall time between two progress reports of a batch [s] (a world that finishes reports at once).
REPORT_PERIOD_S = 2.0


class BatchReporter:
    """``report(text)`` lines on one batch of a sweep runner.

    Args:
        report: Callable taking one line of text (None: report nothing).
        label: What the lines start with, e.g. ``"batch 1/2 (27 worlds)"``.
        worlds: Worlds in the batch.
        clock: Wall clock [s] (default ``time.monotonic``; tests pass their own).
    """

    def __init__(self, report, label, worlds, *, clock=time.monotonic):
        self.report = report
        self.label = str(label)
        self.worlds = int(worlds)
        self.clock = clock
        self.finished = 0
        self._last = None  # wall time of the last report
        self._batch = None
        self._run_start = None  # (wall time, step count, simulated time) at the run's first report

    def _due(self):
        now = self.clock()
        if self._last is not None and now - self._last < REPORT_PERIOD_S:
            return False
        self._last = now
        return True

    def building(self, sim):
        """``progress(sim)`` while the batch builds: the settling or relaxing simulator's time [s]."""
        if self.report is not None and self._due():
            self.report(f"{self.label}: building, {sim.time:.3f} s of settling/relaxation simulated")

    def build_log(self, line):
        """``log(line)`` while the batch builds (packings inserted, settled, loaded): reported at once, as the
        settle's simulated time alone would not say which stage a long build is in."""
        if self.report is not None:
            self._last = self.clock()
            self.report(f"{self.label}: building: {line.strip()}")

    def start(self, batch):
        """The batch is built (a :class:`~warp_dem.scenes.batch.DrawdownBatch`); its run starts now."""
        self._batch = batch
        self._run_start = None
        self._last = None
        if self.report is not None:
            self.report(f"{self.label}: {batch.model.particle_count:,} particles built, running")

    def running(self, sim):
        """``progress(sim)`` of :meth:`DrawdownBatch.run`."""
        if self.report is None or self._batch is None or self._batch.gate_open_time is None:
            return
        if self._run_start is None:
            self._run_start = (self.clock(), sim.step_count, sim.time)
        if self._due():
            self.report(self.line(sim))

    def world_finished(self, line):
        """``log(line)`` of :meth:`DrawdownBatch.run`: one world has finished; reported at once."""
        self.finished += 1
        if self.report is not None and self._batch is not None:
            self._last = self.clock()
            self.report(self.line(self._batch.sim))

    def line(self, sim) -> str:
        """The batch's state: simulated time since gate opening [s] of the longest ``end_time``, worlds
        finished, particle-steps per second of wall time since the run's first report, and the wall time left if the
        batch runs to that end time at this pace (it stops sooner once every world is at rest)."""
        batch = self._batch
        t = sim.time - batch.gate_open_time
        end = max(cfg.end_time for cfg in batch.configs)
        text = f"{self.label}: {t:.2f} of <= {end:.2f} s simulated, {self.finished}/{self.worlds} worlds finished"
        if self._run_start is not None:
            wall = self.clock() - self._run_start[0]
            steps = sim.step_count - self._run_start[1]
            if wall > 0.0 and steps > 0:
                rate = batch.model.particle_count * steps / wall
                done = sim.time - self._run_start[2]  # simulated in ``wall``
                left = wall * max(end - t, 0.0) / done if done > 0.0 else math.nan
                text += (f", {rate:.2e} particle-steps/s, ~{format_clock(left)} left at this pace (less once every "
                         "world rests)")
        return text


__all__ = ["REPORT_PERIOD_S", "BatchReporter"]
