"""benchmarks/bench_sweep_build.py: it must stop a sweep batch's build at the settle's first step, count the
insertions (one for cases that share geometry, sizes and seed) and leave the patched functions as it found them."""

import warp_dem.scenes.batch as batch
import warp_dem.scenes.drawdown as drawdown
from benchmarks import bench_sweep_build
from warp_dem.simulator import Simulator


def test_the_build_is_timed_to_its_first_step_and_everything_restored(capsys):
    before = (drawdown.random_sequential_insertion, batch._batch_model, batch._batch_sim, Simulator.step)
    assert bench_sweep_build.main(["--device", "cpu", "--preset", "quick", "--st", "0,1", "--mu", "0.1,0.2"]) == 0
    out = capsys.readouterr().out
    assert "4 ELB cases of 1,728 particles (quick)" in out
    assert "loose insertions     1 x" in out and "batch model          1 x" in out  # settled together, once
    assert (drawdown.random_sequential_insertion, batch._batch_model, batch._batch_sim, Simulator.step) == before
