"""Batched drawdown worlds: a world of a batch equals the same world run alone, bit for bit (CPU)."""

import dataclasses
import math

import numpy as np
import pytest
from simtools import bitwise_equal

import warp_dem as wd
from warp_dem import metrics
from warp_dem.scenes import DrawdownConfig, build_drawdown, build_drawdown_batch
from warp_dem.scenes.batch import check_batch, run_drawdown_case

# ~150 particles per world: a narrow box, coarse-grained x2.25, a short settle and a short run. The
# wall height is given so that packings of other seeds share the walls with the single runs.
TINY = dict(coarse_graining=2.25, particle_count=1700, upper_width=0.2, upper_depth=0.08, upper_height=0.17,
            slot_width=0.07, lower_width=0.3, lower_depth=0.12, lower_drop=0.12, gate_speed=3.0,
            settle_max_time=0.12, settle_min_time=0.05, relax_time=0.005, end_time=0.12, stop_min_time=0.02)
STRENGTHS = (1.8, 0.5, 1.2)  # ST [N/m] per world, study scale


def _scenes(cache_dir):
    base = DrawdownConfig(**TINY, cache_dir=cache_dir)
    configs = [base, dataclasses.replace(base, rolling_friction=0.1),
               dataclasses.replace(base, seed=1, rolling_friction=0.3)]
    laws = [wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=st)) for st in STRENGTHS]
    return configs, laws


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("packings"))


@pytest.fixture(scope="module")
def batch(cache_dir):
    configs, laws = _scenes(cache_dir)
    b = build_drawdown_batch(configs, laws, device="cpu")
    x_built = b.sim.positions()
    return b, x_built, b.run()


def _single(config, law, sim_options=None):
    """The same world alone: build_drawdown + the drawdown procedure (recorder, gate, run) of the CLI."""
    dd = build_drawdown(config, law, device="cpu", sim_options=sim_options)
    sim = dd.sim
    x_built = sim.positions()
    info, series, summary = run_drawdown_case(dd, capacity=64)
    return dd, x_built, info, series, summary


def _same(a, b):
    """Bit for bit after widening to float64 (exact: -0.0 stays -0.0, a NaN matches the same NaN)."""
    return bitwise_equal(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))


def test_batch_layout_and_per_world_parameters(batch):
    b, _, res = batch
    assert b.model.world_count == 3 and len(res) == 3
    sizes = [stop - start for start, stop in b.world_slices]
    assert all(120 <= n <= 200 for n in sizes)
    # Cohesion per world, scaled for coarse graining ("stress": ST x c).
    assert np.allclose(b.sim.world_strength.numpy(), np.array(STRENGTHS) * 2.25, rtol=1e-6)
    # Rolling friction per world, particle-particle and particle-wall.
    pair = b.model.pair_table.numpy().reshape(b.model.material_count, b.model.material_count, -1)
    wall = b.model.wall_table.numpy().reshape(b.model.material_count, b.model.wall_count, -1)
    for k, (start, _) in enumerate(b.world_slices):
        a = b.model.material_host[start]
        mu_r = b.configs[k].rolling_friction
        assert pair[a, a, wd.model.PAIR_MU_R] == pytest.approx(mu_r)
        assert np.allclose(wall[a, :, wd.model.PAIR_MU_R], mu_r)
    # The world-aware reductions partition the whole model.
    total = metrics.region_stats(b.sim, [None, b.upper])
    parts = sum(metrics.region_stats(b.sim, [None, b.upper], world=k) for k in range(3))
    assert np.allclose(parts, total, rtol=1e-12)
    assert sum(metrics.region_count(b.sim, world=k) for k in range(3)) == b.model.particle_count
    for r in res:
        s = r.summary
        assert s["stop_reason"] in ("end_time", "at_rest") and s["particle_count"] == sizes[r.world]
        assert not np.shares_memory(r.radii, b.model.radius_host)  # editing a result leaves the model as it is
        assert 0.0 <= s["mass_loss"] < 1.0 and math.isfinite(s["n_ca_all"])
        # The heap's bottom layer (batch.POROSITY_HALF_EXTENT, one largest diameter high on the lower floor):
        # NaN while no grain centre is in it (an empty box would read 1.0).
        hx, hy = wd.scenes.batch.POROSITY_HALF_EXTENT
        zf = -b.configs[r.world].lower_drop
        x = r.positions
        inside = (np.abs(x[:, 0]) <= hx) & (np.abs(x[:, 1]) <= hy) & (x[:, 2] >= zf)
        start, stop = b.world_slices[r.world]
        inside &= x[:, 2] <= zf + 2.0 * b.model.radius_host[start:stop].max()
        assert math.isnan(s["porosity_lower"]) == (not inside.any())
        assert math.isnan(s["porosity_lower"]) or 0.0 < s["porosity_lower"] < 1.0
        assert s["slot_width_m"] == b.configs[r.world].slot_width  # the record names its geometry
        assert len(r.series["time"]) >= 3 and r.series["time"][0] == 0.0


@pytest.mark.parametrize("world", [0, 1, 2])
def test_world_equals_single_run_bitwise(batch, world):
    """World k of the batch = the same config run alone: state, run end, time series and summary, bit for bit."""
    b, x_built, res = batch
    configs, laws = _scenes(b.configs[0].cache_dir)
    dd, x_single, info, series, summary = _single(configs[world], laws[world])
    start, stop = b.world_slices[world]
    assert bitwise_equal(x_built[start:stop], x_single)  # same packing, same relaxation
    r = res[world]
    assert (r.info.reason, r.info.steps, r.info.time) == (info.reason, info.steps, info.time)
    assert r.info.peak_kinetic_energy == info.peak_kinetic_energy
    assert bitwise_equal(r.positions, dd.sim.positions())
    assert bitwise_equal(r.velocities, dd.sim.velocities())
    for key, value in series.items():
        assert _same(r.series[key], value), key
    for key, value in summary.items():
        assert _same(r.summary[key], value), key


def test_world_equals_single_run_with_periodic_resorts(cache_dir):
    """With re-sorts (Simulator reorder_interval) a world re-sorts at the same steps and into the same order
    alone and in a batch (each world keeps its index range), so the equality stays bitwise."""
    configs, laws = _scenes(cache_dir)
    configs = [dataclasses.replace(c, end_time=0.06) for c in configs[1:]]
    options = {"reorder_interval": 300}
    b = build_drawdown_batch(configs, laws[1:], device="cpu", sim_options=options)
    res = b.run()
    assert b.sim.reorder_cell_size == configs[0].diameter_range[1]
    assert not np.array_equal(b.sim.particle_index, np.arange(b.model.particle_count))
    dd, _, info, series, summary = _single(configs[1], laws[2], sim_options=options)
    r = res[1]
    assert (r.info.reason, r.info.steps) == (info.reason, info.steps) and info.steps > 600
    assert bitwise_equal(r.positions, dd.sim.positions()) and bitwise_equal(r.velocities, dd.sim.velocities())
    for key, value in summary.items():
        assert _same(r.summary[key], value), key


def test_a_finished_world_is_frozen_and_leaves_the_others_as_they_were(cache_dir):
    """World 0 ends first (end_time): frozen from then on, the device keeps the state its results were taken
    from, and every world's results are bitwise those of the same batch that kept stepping world 0."""
    configs, laws = _scenes(cache_dir)
    configs = [dataclasses.replace(configs[0], end_time=0.03), dataclasses.replace(configs[1], end_time=0.07)]
    runs = {}
    for freeze in (True, False):
        b = build_drawdown_batch(configs, laws[:2], device="cpu")
        runs[freeze] = (b, b.run(freeze_finished=freeze))
    (frozen, res), (stepping, res_stepping) = runs[True], runs[False]
    assert res[0].info.steps < res[1].info.steps
    assert frozen.sim.frozen_worlds == (0,) and stepping.sim.frozen_worlds == ()
    start, stop = frozen.world_slices[0]
    assert bitwise_equal(frozen.sim.positions()[start:stop], res[0].positions)
    assert not bitwise_equal(stepping.sim.positions()[start:stop], res[0].positions)  # it would have moved
    for r, other in zip(res, res_stepping):
        assert (r.info.reason, r.info.steps) == (other.info.reason, other.info.steps)
        assert bitwise_equal(r.positions, other.positions) and bitwise_equal(r.velocities, other.velocities)
        for key, value in other.summary.items():
            if isinstance(value, str):
                assert r.summary[key] == value, key
            elif key not in ("run_wall_time_s", "packing_from_cache"):  # the second build loads the packings
                assert _same(r.summary[key], value), key
    with pytest.raises(ValueError, match="freeze_finished=1 "):
        build_drawdown_batch(configs, laws[:2], device="cpu").run(freeze_finished=1)


@pytest.mark.parametrize("world", [2])
def test_batched_settling_equals_settling_alone(batch, tmp_path, world):
    """The batch settles its packings together; each is bitwise the packing a single build settles alone."""
    b, x_built, _ = batch
    assert not any(b.from_cache) and all(info["batch_worlds"] == 3 for info in b.settle_infos)
    configs, laws = _scenes(str(tmp_path))  # an empty cache: build_drawdown settles on its own
    dd = build_drawdown(configs[world], laws[world], device="cpu")
    assert not dd.from_cache
    start, stop = b.world_slices[world]
    assert bitwise_equal(x_built[start:stop], dd.sim.positions())
    for key in ("time", "steps", "kinetic_energy", "peak_kinetic_energy", "converged", "upper_height"):
        assert b.settle_infos[world][key] == dd.settle_info[key], key


def test_a_batch_stopped_while_settling_keeps_the_packings_settled_so_far(batch, tmp_path):
    """Each packing is stored when its world settles, not when the last one has: a batch stopped later (Ctrl-C,
    a job's time limit) resumes with those loaded."""
    from warp_dem.scenes.drawdown import settled_packing

    def stop_after_the_first(message):
        if "settled in" in message:
            raise KeyboardInterrupt

    configs, laws = _scenes(str(tmp_path))
    with pytest.raises(KeyboardInterrupt):
        build_drawdown_batch(configs, laws, device="cpu", log=stop_after_the_first)
    kept = [settled_packing(c, law, device="cpu", settle=False) for c, law in zip(configs, laws)]
    loaded = [k for k, packing in enumerate(kept) if packing[4]]
    assert len(loaded) == 1
    # The stored packing is the one the uninterrupted batch settled (and relaxed from).
    b, _, _ = batch
    start, stop = b.world_slices[loaded[0]]
    assert bitwise_equal(kept[loaded[0]][0], b.model.initial_positions[start:stop])


def test_batch_rejects_mixed_geometry_and_law_structure(cache_dir):
    configs, laws = _scenes(cache_dir)
    other = dataclasses.replace(configs[0], slot_width=0.08)
    with pytest.raises(ValueError, match="slot_width"):
        check_batch([configs[0], other], laws[:2])
    with pytest.raises(ValueError, match="time_step"):
        check_batch([configs[0], dataclasses.replace(configs[0], dt=1e-5)], laws[:2])
    sjkr = wd.ContactLaw(rolling=True, cohesion=wd.SJKR(energy_density=18e5))
    with pytest.raises(ValueError, match="cohesion kind"):
        check_batch(configs[:2], [laws[0], sjkr])
    with pytest.raises(ValueError, match="rolling"):
        check_batch(configs[:2], [laws[0], dataclasses.replace(laws[0], rolling=False)])
    viscous = wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=1.0, viscous=True))
    with pytest.raises(ValueError, match="cohesion parameters"):
        check_batch(configs[:2], [laws[0], viscous])
    with pytest.raises(ValueError, match="laws"):
        build_drawdown_batch(configs, laws[:2], device="cpu")
    for bad in ([None, laws[0]], ["elb", "elb"]):
        with pytest.raises(ValueError, match=r"^laws\[0\]="):
            check_batch(configs[:2], bad)


def test_worlds_of_equal_grains_meet_their_own_walls(tmp_path):
    """A wall_friction sweep at one mu_r batches: equal particle materials that meet different walls get table
    rows of their own (the particle-wall table has a row per particle material; such worlds were refused and
    the sweep ran each alone). Grain-grain pairs mix alike in every row, and each world's particles find their
    own wall friction. Exact: the table holds the configs' values."""
    from warp_dem.materials import mix_particles
    from warp_dem.model import PAIR_COLUMNS, PAIR_MU
    from warp_dem.scenes.batch import _batch_model

    base = DrawdownConfig(**TINY)
    frictions = (0.3, 0.45, 0.3)
    configs = [dataclasses.replace(base, wall_friction=f) for f in frictions]
    grains = np.array([[0.0, 0.0, 0.02], [0.03, 0.0, 0.02]])
    model, _ = _batch_model(configs, [grains] * 3, [np.full(2, 0.01)] * 3, 0.17, "cpu", "float32")
    material = model.particle_material.numpy()
    rows = [int(material[2 * k]) for k in range(3)]
    assert rows[0] == rows[2] != rows[1]  # equal walls share a row
    walls = model.wall_table.numpy().reshape(model.material_count, -1, PAIR_COLUMNS)
    mu = PAIR_MU
    for k, f in enumerate(frictions):
        assert np.all(walls[rows[k], :, mu] == np.float32(f))
    pairs = model.pair_table.numpy().reshape(model.material_count, model.material_count, PAIR_COLUMNS)
    mixed = mix_particles(configs[0].particle_material(), configs[1].particle_material())
    assert np.all(pairs[rows[0], rows[0]] == pairs[rows[1], rows[1]])
    assert pairs[rows[1], rows[1], mu] == np.float32(mixed.friction)
    # A checkpoint keeps the rows as they were (equal materials were merged on loading, which refused them).
    sim = wd.Simulator(model, wd.ContactLaw(rolling=True), 1e-5)
    back = wd.Simulator.load(sim.save(tmp_path / "rows.npz"), device="cpu")
    assert np.array_equal(back.model.particle_material.numpy(), material)
    assert np.array_equal(back.model.wall_table.numpy(), model.wall_table.numpy())
