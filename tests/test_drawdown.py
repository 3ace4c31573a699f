"""Drawdown scene: size distribution, insertion, walls, settling cache, gate motion (CPU)."""

import dataclasses
import json
import math
import time

import numpy as np
import pytest

import warp_dem as wd
from warp_dem.scenes import (
    DrawdownConfig,
    add_drawdown_walls,
    build_drawdown,
    drawdown_walls,
    random_sequential_insertion,
    sample_power_law_diameters,
)
from warp_dem.scenes.drawdown import law_to_dict, settled_packing

# A reduced scene: the study's box and sizes coarse-grained x2.25, a few hundred particles.
SMALL = dict(coarse_graining=2.25, particle_count=4000, settle_max_time=0.6, relax_time=0.01)


def test_power_law_sizes_match_reference():
    rng = np.random.default_rng(1)
    d = sample_power_law_diameters(200_000, 0.006, 0.0135, -6.0, rng)
    assert d.min() >= 0.006 and d.max() <= 0.0135
    assert np.median(d) == pytest.approx(0.0069, abs=1.5e-4)  # REFERENCE 3: median about 6.9 mm
    # 27,000 particles weigh about 17.1 kg at 2750 kg/m^3.
    mass = 2750 * math.pi / 6 * np.mean(d**3) * 27000
    assert mass == pytest.approx(17.1, rel=0.02)
    assert DrawdownConfig().effective_particle_count == 27000
    assert DrawdownConfig(coarse_graining=2.25).effective_particle_count == round(27000 / 2.25**3)


def test_insertion_has_no_overlaps_and_stays_inside():
    rng = np.random.default_rng(0)
    r = 0.5 * sample_power_law_diameters(600, 0.006, 0.0135, -6.0, rng)
    lo, hi = (-0.05, -0.02, 0.0), (0.05, 0.02, 0.15)
    pos, top = random_sequential_insertion(r, lo, hi, rng, gap=1e-4)
    assert top >= 0.15
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert np.all(d >= (r[:, None] + r[None]) + 1e-4 - 1e-12)
    assert np.all(pos - r[:, None] >= np.array(lo) - 1e-12)
    assert np.all(pos[:, :2] + r[:, None] <= np.array(hi[:2]) + 1e-12)


def _insertion_one_attempt_at_a_time(radii, lo, hi, rng, gap, max_tries, grow):
    """Reference random sequential addition: three uniforms an attempt, each tested against every placed sphere."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float).copy()
    pos, placed = np.zeros((len(radii), 3)), []
    for i in np.argsort(-radii, kind="stable"):
        while True:
            for _ in range(max_tries):
                p = lo + radii[i] + rng.random(3) * np.maximum(hi - lo - 2 * radii[i], 0.0)
                d2 = np.sum((pos[placed] - p) ** 2, axis=1)
                if not placed or np.all(d2 >= (radii[placed] + radii[i] + gap) ** 2):
                    break
            else:
                hi[2] += grow
                continue
            break
        pos[i] = p
        placed.append(i)
    return pos, float(hi[2])


@pytest.mark.parametrize("bit_generator", [np.random.PCG64, np.random.PCG64DXSM, np.random.Philox,
                                           np.random.MT19937])
def test_insertion_places_the_spheres_of_one_attempt_at_a_time(bit_generator):
    # The blocks of uniforms and the cells are an implementation: the spheres, the box top and the generator's
    # state after must be those of drawing and testing one attempt at a time (bitwise: same arithmetic).
    # PCG64(DXSM) draw in blocks and are rewound (a 32-bit half buffered by an integer draw before kept); Philox
    # and MT19937 draw one attempt at a time. A low max_tries makes the box grow.
    r = 0.5 * sample_power_law_diameters(400, 0.006, 0.0135, -6.0, np.random.default_rng(7))
    lo, hi = (-0.04, -0.02, 0.0), (0.04, 0.02, 0.04)
    ref_rng, rng = np.random.Generator(bit_generator(3)), np.random.Generator(bit_generator(3))
    for g in (ref_rng, rng):
        g.integers(0, 10, dtype=np.int32)
    ref = _insertion_one_attempt_at_a_time(r, lo, hi, ref_rng, 1e-4, 20, 2 * r.max())  # the default growth
    pos, top = random_sequential_insertion(r, lo, hi, rng, gap=1e-4, max_tries=20)
    assert top == ref[1] > 0.04
    assert np.array_equal(pos, ref[0])
    assert np.array_equal(rng.integers(0, 2**31, 3, dtype=np.int32), ref_rng.integers(0, 2**31, 3, dtype=np.int32))
    assert rng.random() == ref_rng.random()


def test_cases_sharing_geometry_sizes_and_seed_share_one_insertion(tmp_path, monkeypatch):
    # A sweep's cases settle under their own laws but start from the same loose packing: it is inserted once
    # (a paper-scale insertion takes seconds on the host; 27 of them stalled a sweep's build for minutes).
    from warp_dem.scenes import drawdown

    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return random_sequential_insertion(*args, **kwargs)

    monkeypatch.setattr(drawdown, "random_sequential_insertion", counted)
    drawdown._loose_packing.cache_clear()
    cfg = DrawdownConfig(**SMALL, cache_dir=str(tmp_path))
    laws = [wd.ContactLaw(rolling=True, cohesion=wd.EasoBridge(surface_tension=st)) for st in (0.5, 1.5)]
    first, second = (drawdown.settled_packing(cfg, law, device="cpu", settle=False) for law in laws)
    assert len(calls) == 1
    assert first[5]["key"] != second[5]["key"]  # settled apart: the laws differ
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    kept = second[0].copy()
    first[0][:] = 0.0  # each caller gets its own copy
    third = drawdown.settled_packing(cfg, laws[0], device="cpu", settle=False)
    assert np.array_equal(third[0], kept) and np.array_equal(second[0], kept) and len(calls) == 1
    drawdown.settled_packing(DrawdownConfig(**SMALL, cache_dir=str(tmp_path), seed=1), laws[0], device="cpu",
                             settle=False)
    assert len(calls) == 2  # another seed: another insertion


def test_walls_one_rectangle_per_face():
    cfg = DrawdownConfig(slot_width=0.12)
    faces = drawdown_walls(cfg, 0.6)
    names = [f[0] for f in faces]
    assert len(names) == len(set(names)) == 12
    verts = {name: v for name, v, _ in faces}
    # Floor plates leave the slot open; the gate sits gate_gap below and covers it plus the overlap.
    assert verts["upper_floor_left"][:, 0].max() == pytest.approx(-0.06)
    assert verts["upper_floor_right"][:, 0].min() == pytest.approx(0.06)
    assert np.allclose(verts["gate"][:, 2], -0.001)
    assert verts["gate"][:, 0].min() == pytest.approx(-0.08) and verts["gate"][:, 0].max() == pytest.approx(0.08)
    assert np.allclose(verts["lower_floor"][:, 2], -0.3)
    assert np.ptp(verts["lower_floor"][:, 0]) == pytest.approx(0.6)
    assert np.ptp(verts["lower_front"][:, 1]) == 0 and np.ptp(verts["lower_left"][:, 1]) == pytest.approx(0.18)
    for _, v, t in faces:  # every face is a planar rectangle of two triangles
        assert t.shape == (2, 3) and np.linalg.matrix_rank(v - v[0]) == 2
    # The scene adds them as rectangle walls (closed-form contacts) of the same corners.
    b = wd.ModelBuilder()
    b.add_particle((0.0, 0.0, 0.1), 1e-3, cfg.particle_material())
    index = add_drawdown_walls(b, cfg, 0.6)
    assert list(index) == names
    for name, v, _ in faces:
        spec = b.walls[index[name]]
        assert spec.kind == wd.model.WALL_RECT and spec.name == name
        assert np.allclose(spec.vertices, v, rtol=0, atol=1e-15)
        assert abs(np.dot(*spec.edges)) == 0.0 and np.linalg.norm(spec.normal) == pytest.approx(1.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(slot_width=0.5), "slot_width"),
    (dict(coarse_graining=0.5), "coarse_graining"),
    (dict(gate_gap=0.01), "gate_gap"),
    (dict(upper_depth=0.02), "upper_depth"),
    (dict(cohesion_scaling="x"), "cohesion_scaling"),
    (dict(settle_law="y"), "settle_law"),
    (dict(gate_speed=-1.0), "gate_speed"),
    (dict(skin_factor=0.0), "skin_factor"),
    (dict(end_time=0.005), "end_time=0.005 .* the metrics. sample period"),  # one sample: no record to derive
    (dict(particle_count=1.5), "particle_count=1.5 .* an integer in \\[1, "),
    (dict(particle_count="100"), "particle_count=.100. .* an integer in \\[1, "),
    (dict(skin_factor=float("nan")), "skin_factor"),
    (dict(seed=[1, 2]), r"seed=\[1, 2\] .* an integer >= 0"),  # the insertion is cached by seed: hashable
    (dict(seed=-1), "seed=-1"),
    (dict(psd_exponent=float("nan")), "psd_exponent=nan"),  # was a box of NaN extent, named "box"
    (dict(psd_exponent="steep"), "psd_exponent='steep'"),
    (dict(upper_height=-1.0), "upper_height=-1.0"),
    (dict(upper_height="tall"), "upper_height='tall'"),
    (dict(wall_young_modulus=-1.0), "wall_young_modulus=-1.0"),
    (dict(insertion_solid_fraction=5.0), "insertion_solid_fraction=5.0"),
    (dict(friction=True), "friction=True"),
    (dict(dt=True), "dt=True"),
    (dict(restitution=None), "restitution=None"),
    # Ratios >= 1 hold at once (a run "at rest" mid-flow); 0 turns the early stop off (benchmarks use it).
    (dict(stop_ke_ratio=5.0), r"stop_ke_ratio=5.0 .* \[0, 1\)"),
    (dict(settle_ke_ratio=1.0), "settle_ke_ratio=1.0"),
    (dict(stop_ke_ratio=-0.1), "stop_ke_ratio=-0.1"),
    (dict(lower_drop=1e-4), "lower_drop=0.0001 .* gate_gap"),
    (dict(fill_solid_fraction=3.0), "fill_solid_fraction=3.0"),
    (dict(gate_overlap=5.0), "gate_overlap=5.0 .* the floor plate"),
    (dict(use_cache="no"), "use_cache='no' .* True or False"),
    (dict(wall_cohesion="false"), "wall_cohesion='false'"),
    (dict(psd_exponent=400.0), r"psd_exponent=400.0 .* \[-30, 30\]"),  # was all-zero diameters
])
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DrawdownConfig(**kwargs)


def test_config_takes_numpy_numbers_and_rigid_walls():
    cfg = DrawdownConfig(upper_width=np.float32(0.45), seed=np.int64(1), wall_young_modulus=math.inf)
    assert cfg.seed == 1 and cfg.wall_young_modulus == math.inf


def test_a_whole_float_particle_count_is_an_integer():
    """--set particle_count=2e3 reads as 2000.0: it is taken as 2000 (a fraction is refused above)."""
    cfg = DrawdownConfig(particle_count=2e3)
    assert cfg.particle_count == 2000 and isinstance(cfg.particle_count, int)


def test_coarse_graining_scales_cohesion():
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=1.8))
    assert DrawdownConfig(coarse_graining=2.0).scaled_law(law).cohesion.surface_tension == pytest.approx(3.6)
    assert DrawdownConfig(coarse_graining=2.0, cohesion_scaling="bond").scaled_law(law).cohesion.surface_tension \
        == pytest.approx(7.2)
    sjkr = wd.ContactLaw(cohesion=wd.SJKR(energy_density=18e5))
    assert DrawdownConfig(coarse_graining=2.0).scaled_law(sjkr).cohesion.energy_density == pytest.approx(18e5)
    assert DrawdownConfig(coarse_graining=2.0, cohesion_scaling="bond").scaled_law(sjkr).cohesion.energy_density \
        == pytest.approx(36e5)
    assert DrawdownConfig().time_step == 1e-5 and DrawdownConfig(coarse_graining=2.0).time_step == 2e-5


def test_settled_packing_is_cached_and_reused(tmp_path):
    cfg = DrawdownConfig(**SMALL, cache_dir=str(tmp_path))
    law = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=1.8))
    t0 = time.perf_counter()
    first = build_drawdown(cfg, law, device="cpu")
    t_first = time.perf_counter() - t0
    assert not first.from_cache and first.packing_path.is_file()
    assert first.settle_info["steps"] > 0 and first.settle_info["converged"]
    x = first.sim.positions()
    r = first.model.radius_host
    # Settled: at rest, inside the upper box, on the floor/gate, below the insertion column.
    assert first.sim.kinetic_energy() < 1e-3 * first.settle_info["peak_kinetic_energy"]
    assert np.all(np.abs(x[:, 0]) + r <= cfg.upper_width / 2 + 1e-3)
    assert np.all(x[:, 2] - r >= -cfg.gate_gap - 1e-3)
    assert x[:, 2].max() < first.upper_height
    t0 = time.perf_counter()
    second = build_drawdown(cfg, law, device="cpu")
    t_second = time.perf_counter() - t0
    assert second.from_cache and second.packing_path == first.packing_path
    assert second.settle_info == pytest.approx(first.settle_info)
    assert t_second < 0.7 * t_first
    # Fresh and cached builds both restart from the stored packing: identical states.
    assert np.array_equal(second.sim.positions(), x)
    # A different cohesion strength (settled with the run law) is a different packing ...
    other = DrawdownConfig(**SMALL, cache_dir=str(tmp_path), settle_law="hertz")
    third = build_drawdown(other, law, device="cpu")
    assert not third.from_cache and third.packing_path != first.packing_path
    # ... while a cohesionless settle serves every strength of a sweep.
    law2 = wd.ContactLaw(cohesion=wd.EasoBridge(surface_tension=0.9))
    fourth = build_drawdown(other, law2, device="cpu")
    assert fourth.from_cache and fourth.packing_path == third.packing_path
    assert fourth.law.cohesion.surface_tension == pytest.approx(0.9 * 2.25)


def test_skin_factor_sets_the_skin(tmp_path):
    """skin_factor x the mean radius [m] becomes the Simulator's skin (default 0.6); None keeps the Simulator's
    0.2 x mean radius."""
    assert DrawdownConfig().skin_factor == 0.6
    for factor, expected in ((None, 0.2), (1.0, 1.0)):
        dd = build_drawdown(DrawdownConfig(**SMALL, cache_dir=str(tmp_path), skin_factor=factor),
                            wd.ContactLaw(rolling=True), device="cpu")
        assert dd.sim.skin == pytest.approx(expected * dd.model.radius_host.mean(), rel=1e-12)


def test_gate_opens_and_stops_after_clearing_the_slot(tmp_path):
    cfg = DrawdownConfig(**SMALL, cache_dir=str(tmp_path), end_time=0.15)
    dd = build_drawdown(cfg, wd.ContactLaw(rolling=True), device="cpu")
    assert dd.walls["gate"] == dd.gate
    assert set(dd.walls) >= {"upper_floor_left", "upper_floor_right", "gate", "lower_floor"}
    m = dd.model.mass_host
    up0 = m[dd.upper.contains(dd.sim.positions())].sum()
    assert up0 == pytest.approx(m.sum())  # everything starts in the upper box
    for interval in (0, -5, 0.5):  # would never advance
        with pytest.raises(ValueError, match=f"^interval={interval}"):
            dd.run(interval=interval)
    info = dd.run(end_time=0.05)
    info = dd.run()  # continued: its steps, as its time, count from gate opening
    assert info.reason == "end_time" and info.time == pytest.approx(0.15, abs=dd.sim.dt)
    assert info.steps == round(0.15 / dd.sim.dt)
    off = dd.sim.wall_offsets()[dd.gate]
    assert off[0] == pytest.approx(cfg.gate_travel, abs=cfg.gate_speed * dd.sim.dt * 1.01)
    assert np.allclose(off[1:], 0.0)
    assert np.allclose(dd.sim.wall_velocity.numpy()[dd.gate], 0.0)  # stopped
    x = dd.sim.positions()
    assert m[dd.lower.contains(x)].sum() > 0.02 * m.sum()  # material has left through the slot


def test_a_run_resumed_from_any_periodic_checkpoint_stops_where_the_whole_run_stops(tmp_path):
    """A periodic checkpoint is written inside a step, before run() makes that step's energy check, and
    may fall between two checks. Resumed from either kind, the run must check the same steps as the
    uninterrupted one and so stop at the same step: 18 spheres fall onto a floor (the gate far away),
    and the run stops once the kinetic energy stays below 0.2 x its peak for 4 ms."""
    from warp_dem.checkpoint import PeriodicCheckpoint
    from warp_dem.scenes.drawdown import Drawdown, _regions

    cfg = DrawdownConfig(gate_speed=100.0, stop_ke_ratio=0.2, stop_hold_time=0.004, stop_min_time=0.0,
                         end_time=0.05)
    r = 0.005
    rigid = wd.Material(young_modulus=math.inf, friction=0.35)

    def make():
        b = wd.ModelBuilder()
        grid = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
        b.add_particles(grid * 2.1 * r + r + np.array([0.0, 0.0, 0.002]), r, wd.Material())
        b.add_plane((0, 0, 0), (0, 0, 1), rigid)
        gate = b.add_rect_wall((0.5, 0, 0.3), (0.01, 0, 0), (0, 0.01, 0), rigid, name="gate")
        sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5, check_interval=100)
        upper, lower = _regions(cfg, 0.1)
        return Drawdown(config=cfg, law=sim.law, model=sim.model, sim=sim, walls={"gate": gate}, gate=gate,
                        upper=upper, lower=lower, upper_height=0.1, packing_path=None, from_cache=False)

    def checked(dd):  # the steps of dd's energy checks, recorded as run() makes them
        steps, check = [], dd._check_energy
        dd._check_energy = lambda stop: (steps.append(dd.sim.step_count), check(stop))[1]
        return dd, steps

    scene, whole_checks = checked(make())
    whole = scene.run(interval=200)
    assert whole.reason == "at_rest"
    # 200: the first check step (no check ran before it); 2,400: a check step (the one at which the quiet period
    # starts); 2,700: between checks.
    for every, start in ((200, 200), (2400, 2400), (900, 2700)):
        pattern = str(tmp_path / f"every{every}_{{step}}.npz")
        first = make()
        first.sim.monitors.append(PeriodicCheckpoint(pattern, every, meta=lambda s, d=first: {"drawdown": d.state()}))
        first.run(interval=200)
        path = pattern.format(step=start)
        back = wd.Simulator.load(path, device="cpu")
        assert back.step_count == start < whole.steps
        scene, checks = checked(Drawdown.restore(cfg, back, back.checkpoint_meta["drawdown"]))
        resumed = scene.run(interval=200)
        assert (resumed.reason, resumed.steps) == (whole.reason, whole.steps), every
        assert checks == [c for c in whole_checks if c >= start], every  # the first check was lost from step 200
    # The gate's stop and the checks count in the saved run's steps: another dt is refused by name.
    other = wd.Simulator.load(path, device="cpu", dt=5e-6)
    with pytest.raises(ValueError, match=r"sim\.dt.*saved run's dt = 1e-05"):
        Drawdown.restore(cfg, other, other.checkpoint_meta["drawdown"])


def test_a_state_saved_at_the_gate_stop_step_stops_the_gate_before_stepping():
    """A periodic checkpoint written inside sim.step at the gate's stop step holds the gate still moving; resumed,
    step_with_gate stops it before the next step (it moved on for a whole request: 2 mm too far)."""
    from warp_dem.scenes.drawdown import step_with_gate

    rigid = wd.Material(young_modulus=math.inf)
    b = wd.ModelBuilder()
    b.add_particle((0.0, 0.0, 0.05), 0.005, wd.Material())
    gate = b.add_rect_wall((0.1, 0, 0), (0.01, 0, 0), (0, 0.01, 0), rigid, name="gate")
    sim = wd.Simulator(b.finalize("cpu"), wd.ContactLaw(), 1e-5, check_interval=10)
    sim.set_wall_velocity(gate, (1.6, 0.0, 0.0))
    sim.step(20)  # the saved state: at its stop step, the gate still moving
    moved = sim.wall_offsets()[gate].copy()
    assert step_with_gate(sim, gate, sim.step_count, 50) is None
    assert np.array_equal(sim.wall_offsets()[gate], moved) and np.all(sim.wall_velocity.numpy()[gate] == 0.0)


def test_scene_refuses_what_it_would_ignore_or_spill(tmp_path):
    """The scene's materials carry the config's liquid fraction and contact angle: an Easo law asking for others is
    refused (it ran at the config's 0.05 silently); walls lower than the insertion column are refused by name."""
    cfg = DrawdownConfig(**SMALL, cache_dir=str(tmp_path))
    with pytest.raises(ValueError, match=r"EasoBridge.liquid_fraction=0.3 .* DrawdownConfig.liquid_fraction=0.05"):
        settled_packing(cfg, wd.ContactLaw(cohesion=wd.EasoBridge(liquid_fraction=0.3)), device="cpu", settle=False)
    with pytest.raises(ValueError, match="EasoBridge.contact_angle"):
        settled_packing(cfg, wd.ContactLaw(cohesion=wd.EasoBridge(contact_angle=0.1)), device="cpu", settle=False)
    law = wd.ContactLaw(cohesion=wd.EasoBridge(liquid_fraction=0.1, contact_angle=math.radians(30.0)))
    matching = dataclasses.replace(cfg, liquid_fraction=0.1, contact_angle_deg=30.0)
    settled_packing(matching, law, device="cpu", settle=False)
    with pytest.raises(ValueError, match=r"upper_height=0.05 .* the loose insertion column"):
        settled_packing(dataclasses.replace(cfg, upper_height=0.05), wd.ContactLaw(), device="cpu", settle=False)


def test_whole_number_law_parameters_are_one_law():
    """SJKR(energy_density=1800000) and 1.8e6 are one law: one packing-cache key, one hash."""
    def text(ced):
        return json.dumps(law_to_dict(wd.ContactLaw(cohesion=wd.SJKR(energy_density=ced))), sort_keys=True)

    assert text(1800000) == text(1.8e6)  # the key hashes this text: "1800000" was another key
    assert isinstance(wd.EasoBridge(surface_tension=2).surface_tension, float)


def test_whole_numbers_given_for_real_fields_make_one_configuration():
    """A sweep's --set coarse_graining=2 and the CLI's 2.0 are one configuration and one packing-cache key."""
    as_int, as_float = DrawdownConfig(coarse_graining=2, gate_speed=3), DrawdownConfig(coarse_graining=2.0,
                                                                                         gate_speed=3.0)
    assert json.dumps(as_int.to_dict(), sort_keys=True) == json.dumps(as_float.to_dict(), sort_keys=True)
    assert isinstance(DrawdownConfig(particle_count=3000.0).particle_count, int)
