"""benchmarks/bench_slot_layout.py: its two layouts must add the same records in the same order (its exit
status says whether they did), so that the times it reports compare like with like."""

import numpy as np

from benchmarks import bench_slot_layout


def test_synthetic_lists_are_consistent():
    count, offset, owner, neighbor, home = bench_slot_layout.synthetic_lists(500, 9.5, 32)
    assert count.max() <= 32 and offset[-1] + count[-1] == owner.size == neighbor.size
    rank = np.arange(owner.size) - offset[owner]
    assert np.all((rank >= 0) & (rank < count[owner])) and np.array_equal(home, rank * 500 + owner)
    assert np.unique(home).size == home.size and np.all((neighbor >= 0) & (neighbor < 500))


def test_layouts_sum_alike_on_the_cpu(tmp_path):
    out = tmp_path / "layout.json"
    assert bench_slot_layout.main(["--device", "cpu", "--sizes", "700", "--repeats", "1", "--json", str(out)]) == 0
    assert out.exists()
