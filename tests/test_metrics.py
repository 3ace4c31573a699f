"""Metrics on analytic packings, synthetic surfaces and random packings vs NumPy (CPU device)."""

import math
import re

import numpy as np
import pytest
import warp as wp
from scipy import integrate

import warp_dem as wd
from warp_dem import metrics as M

R = 0.005


def make_sim(positions, radii=R, velocities=None, precision="float64", walls=()):
    b = wd.ModelBuilder()
    b.add_particles(positions, radii, wd.Material(), velocities=velocities)
    for verts, tris, vel, name in walls:
        b.add_mesh_wall(verts, tris, wd.Material(young_modulus=math.inf), velocity=vel, name=name)
    model = b.finalize("cpu", precision=precision)
    # Gravity 0: construction computes the forces once, which fills touch_count.
    return wd.Simulator(model, wd.ContactLaw(rolling=False), 1e-5, gravity=(0.0, 0.0, 0.0))


def simple_cubic(n, a):
    g = np.arange(n) * a
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def fcc(n, a):
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]]) * a
    cells = simple_cubic(n, a)
    return (cells[:, None, :] + base[None]).reshape(-1, 3)


@pytest.fixture(scope="module")
def sc_sim():
    a = 2 * R * (1 - 1e-4)  # slight overlap: every lattice neighbour touches
    return make_sim(simple_cubic(6, a)), a


@pytest.fixture(scope="module")
def fcc_sim():
    a = 4 * R / math.sqrt(2) * (1 - 1e-4)
    return make_sim(fcc(5, a)), a


def test_simple_cubic_contact_number_and_porosity(sc_sim):
    sim, a = sc_sim
    inner = M.Region((1.5 * a,) * 3, (3.5 * a,) * 3)  # interior particles only: exactly 6 each
    assert M.region_count(sim, inner) == 8
    assert M.average_contact_number(sim, inner) == 6.0
    assert M.region_contacts(sim, inner) == 48
    # Whole system: 2 N_c / N with N_c = 3 n^2 (n - 1) lattice bonds.
    assert M.average_contact_number(sim) == pytest.approx(2 * 3 * 36 * 5 / 216, abs=1e-12)
    dist = M.contact_number_distribution(sim, inner)
    assert dist[6] == 1.0 and dist.sum() == 1.0
    assert M.n_peak(dist) == pytest.approx(6.0, abs=1e-9)  # symmetric smoothing keeps a single spike's peak
    # A box whose edges are whole lattice periods holds exactly one sphere volume per cell, whatever
    # its offset: exact box intersection (cut spheres by Simpson quadrature, error ~1e-9 here).
    box = M.Region((0.3 * a, 0.7 * a, 1.1 * a), (3.3 * a, 3.7 * a, 4.1 * a))
    expected = 1 - (4 / 3) * math.pi * R**3 / a**3  # = 1 - pi/6 up to the 1e-4 overlap
    assert M.porosity(sim, box) == pytest.approx(expected, abs=1e-6)
    assert expected == pytest.approx(1 - math.pi / 6, abs=2e-4)


def test_fcc_contact_number_and_porosity(fcc_sim):
    sim, a = fcc_sim
    inner = M.Region((1.9 * a,) * 3, (3.1 * a,) * 3)
    assert M.region_count(sim, inner) > 0
    assert M.average_contact_number(sim, inner) == 12.0
    box = M.Region((1.2 * a, 0.9 * a, 1.35 * a), (3.2 * a, 2.9 * a, 3.35 * a))
    expected = 1 - 4 * (4 / 3) * math.pi * R**3 / a**3
    assert M.porosity(sim, box) == pytest.approx(expected, abs=1e-6)
    assert expected == pytest.approx(1 - math.pi / (3 * math.sqrt(2)), abs=3e-4)  # 3 x 1e-4 x 0.74
    assert M.n_peak(M.contact_number_distribution(sim, inner)) == pytest.approx(12.0, abs=1e-9)


def test_sphere_box_volume_special_cases():
    # One sphere: fully inside, half cut by a face, a quarter at an edge, an eighth at a corner, a cap.
    sim = make_sim([[0.0, 0.0, 0.0]], 0.01)
    v = 4 / 3 * math.pi * 0.01**3
    big = 1.0
    cases = [((-big,) * 3, (big,) * 3, v), ((-big, -big, 0.0), (big, big, big), v / 2),
             ((0.0, 0.0, -big), (big, big, big), v / 4), ((0.0, 0.0, 0.0), (big, big, big), v / 8),
             ((0.0, -big, -big), (big, big, big), v / 2)]
    for lo, hi, expected in cases:
        assert M.solid_volume(sim, M.Region(lo, hi)) == pytest.approx(expected, rel=1e-7)
    # The closed-form paths (whole sphere, segment between two planes) are float64 to rounding: 1e-13, where a
    # 1/3 folded in float32 inside the kernel left 1.5e-8.
    assert M.solid_volume(sim, M.Region(*cases[0][:2])) == pytest.approx(v, rel=1e-13, abs=0)
    h = 0.004  # spherical cap of height h: pi h^2 (3R - h) / 3
    cap = math.pi * h**2 * (3 * 0.01 - h) / 3
    assert M.solid_volume(sim, M.Region((-big, -big, 0.01 - h), (big, big, big))) == pytest.approx(cap, rel=1e-9)


def _reference_sphere_box(c, r, lo, hi):
    """Independent reference: nested SciPy quadrature of the chord length."""
    def area(z):
        rz2 = r * r - (z - c[2]) ** 2
        if rz2 <= 0:
            return 0.0
        rz = math.sqrt(rz2)

        def chord(x):
            s2 = rz * rz - (x - c[0]) ** 2
            if s2 <= 0:
                return 0.0
            s = math.sqrt(s2)
            return max(0.0, min(hi[1], c[1] + s) - max(lo[1], c[1] - s))
        a, b = max(lo[0], c[0] - rz), min(hi[0], c[0] + rz)
        return integrate.quad(chord, a, b, epsabs=1e-13, limit=200)[0] if b > a else 0.0
    za, zb = max(lo[2], c[2] - r), min(hi[2], c[2] + r)
    return integrate.quad(area, za, zb, epsabs=1e-13, limit=200)[0] if zb > za else 0.0


def random_packing(n, seed, speed=0.3):
    """n random sites of a jittered 7^3 lattice (10 mm), radii 4.85-5 mm: shallow random contacts only."""
    rng = np.random.default_rng(seed)
    sites = simple_cubic(7, 0.01)[rng.choice(343, size=n, replace=False)]
    pos = sites + rng.uniform(-4e-5, 4e-5, size=(n, 3))
    rad = rng.uniform(0.00485, 0.005, size=n)
    vel = rng.normal(0.0, speed, size=(n, 3))
    return pos, rad, vel


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")  # reference round-off at 1e-13
def test_porosity_random_packing_matches_scipy():
    pos, rad, _ = random_packing(40, 1)
    sim = make_sim(pos, rad)
    lo, hi = (0.012, 0.017, 0.0225), (0.0581, 0.052, 0.0613)
    ref = sum(_reference_sphere_box(p, r, lo, hi) for p, r in zip(pos, rad))
    assert ref > 0
    # Tolerance: Simpson in phi leaves ~1e-6 relative error on cut spheres; the reference ~1e-10.
    assert M.solid_volume(sim, M.Region(lo, hi)) == pytest.approx(ref, rel=1e-5)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_region_reductions_match_numpy(precision):
    pos, rad, vel = random_packing(300, 2)
    sim = make_sim(pos, rad, velocities=vel, precision=precision)
    rng = np.random.default_rng(3)
    w = rng.normal(0.0, 5.0, size=(300, 3)).astype(np.float32 if precision == "float32" else np.float64)
    sim.w.assign(w)
    region = M.Region((0.0, 0.0, 0.0), (0.1, 0.1, 0.05))
    x = sim.x.numpy().astype(np.float64)
    inside = region.contains(x)
    mass = sim.model.mass_host
    touch = sim.touch_count.numpy()
    fsum = sim.force_sum.numpy().astype(np.float64)
    v = sim.v.numpy().astype(np.float64)
    ke = 0.5 * mass * np.sum(v * v, 1) + 0.2 * mass * rad**2 * np.sum(w.astype(np.float64) ** 2, 1)
    # float32 state: the device sums exactly the float32 inputs in float64; NumPy uses float64 masses.
    rel = 1e-6 if precision == "float32" else 1e-12
    assert M.region_count(sim, region) == int(inside.sum())
    assert M.region_mass(sim, region) == pytest.approx(mass[inside].sum(), rel=rel)
    assert M.region_kinetic_energy(sim, region) == pytest.approx(ke[inside].sum(), rel=rel)
    assert M.region_contacts(sim, region) == int(touch[inside].sum())
    assert touch.sum() > 0
    assert M.average_contact_number(sim, region) == pytest.approx(touch[inside].mean(), rel=1e-12)
    assert M.region_mean_contact_force(sim, region) == pytest.approx(fsum[inside].mean(), rel=rel)
    hist = np.bincount(np.minimum(touch[inside], 20), minlength=21) / inside.sum()
    np.testing.assert_allclose(M.contact_number_distribution(sim, region), hist, atol=1e-15)
    # Surface profile vs NumPy: highest top per bin.
    bins = 10
    prof = M.surface_profile(sim, 0.0, 0.1, bins, region)
    k = np.floor(x[:, 0] / 0.01).astype(int)
    top = x[:, 2] + rad
    for b in range(bins):
        sel = inside & (k == b)
        if sel.any():
            assert prof[b] == pytest.approx(top[sel].max(), rel=1e-6)
        else:
            assert np.isnan(prof[b])
    # Determinism: the same state gives bitwise the same sums.
    assert M.region_stats(sim, [region, None]).tobytes() == M.region_stats(sim, [region, None]).tobytes()


def test_n_peak_of_smoothed_distribution():
    k = np.arange(21)
    d = np.exp(-0.5 * ((k - 5.3) / 1.5) ** 2)
    # Gaussian smoothing of a Gaussian keeps its centre; the parabola vertex is within 0.05 of it.
    assert M.n_peak(d / d.sum()) == pytest.approx(5.3, abs=0.05)
    assert math.isnan(M.n_peak(np.zeros(5)))


def test_deformation_index_volumes_losses():
    x = M.bin_centres(0.0, 0.45, 45)
    floor, H0, depth = 0.0, 0.25, 0.1
    h = np.full(45, H0)
    h[(x > 0.165) & (x < 0.285)] = 0.1  # centre strip settled by 0.15 m
    h[0] = np.nan  # empty bin counts as floor
    assert M.deformation_index(h, H0, (0.17, 0.28), profile_x=x, floor_z=floor) == pytest.approx(0.6)
    assert M.deformation_index(h, H0, slice(17, 28), floor_z=floor) == pytest.approx(0.6)
    v = M.profile_volume(h, 0.01, floor, depth)
    expected = (44 * 0.25 - 11 * 0.15) * 0.01 * depth
    assert v == pytest.approx(expected, rel=1e-12)
    v0 = M.profile_volume(np.full(45, H0), 0.01, floor, depth)
    vl = M.volumetric_loss(v, v0)
    ml = M.mass_loss(10.0, 12.5)
    assert vl == pytest.approx(1 - expected / v0) and ml == pytest.approx(0.2)
    assert M.loss_difference(ml, vl) == pytest.approx(ml - vl)
    assert M.loss_ratio(ml, vl) == pytest.approx(ml / vl)
    assert M.bulk_density_upper(10.0, v) == pytest.approx(10.0 / expected)
    np.testing.assert_allclose(M.mass_loss(np.array([12.5, 10.0]), 12.5), [0.0, 0.2])


@pytest.mark.parametrize("angle", [35.0, 58.0, 67.0, 80.0])
def test_shear_angle_synthetic_slopes(angle):
    x = M.bin_centres(0.0, 0.45, 90)
    edges = (0.165, 0.285)
    top = 0.25
    t = math.tan(math.radians(angle))
    h = np.where(x <= edges[0], np.minimum(top, t * (edges[0] - x)), 0.0)
    h = np.where(x >= edges[1], np.minimum(top, t * (x - edges[1])), h)
    res = M.shear_angle(x, h, edges, 0.0)
    # Chord ends on the exact line (bins sampled on it): within 0.5 deg (rounding the 95% point only).
    assert res["chord_deg"] == pytest.approx(angle, abs=0.5)
    assert res["left"]["chord_deg"] == pytest.approx(angle, abs=0.5)
    assert res["right"]["fit_deg"] == pytest.approx(angle, abs=0.5)
    assert res["fit_deg"] == pytest.approx(angle, abs=0.5)
    assert res["left"]["r2"] > 0.999


@pytest.mark.parametrize("angle", [30.0, 38.0, 45.0])
def test_angle_of_repose_synthetic_heap(angle):
    # Surface particles on a triangular heap (tops on the line), fill well below, a fast stream above the slot.
    r = 0.002
    xs = np.arange(0.0, 0.6, 0.002) + 0.001
    t = math.tan(math.radians(angle))
    centre, floor = 0.3, -0.3
    height = 0.12
    h = np.maximum(0.0, height - t * np.abs(xs - centre))
    keep = h > 0.005
    surf = np.stack([xs[keep], np.full(keep.sum(), 0.09), floor + h[keep] - r], 1)
    rng = np.random.default_rng(4)
    fill = np.stack([rng.uniform(0.25, 0.35, 200), rng.uniform(0.0, 0.18, 200), np.full(200, floor + r)], 1)
    # The stream falls beside the slot window (0.24-0.36), over the left flank: only the velocity filter drops it.
    stream = np.stack([rng.uniform(0.20, 0.23, 50), np.full(50, 0.09), rng.uniform(-0.2, -0.02, 50)], 1)
    pos = np.concatenate([surf, fill, stream])
    vel = np.zeros_like(pos)
    vel[-50:, 2] = -2.0
    region = M.Region((0.0, 0.0, floor), (0.6, 0.18, 0.0))
    res = M.angle_of_repose(pos, np.full(len(pos), r), region, bins=150, slot_edges=(0.24, 0.36), velocities=vel)
    # Bins of 4 mm: the highest top per bin sits within one bin's rise of the line: fit within 0.5 deg.
    assert res["aor_deg"] == pytest.approx(angle, abs=0.5)
    assert res["left"]["angle_deg"] == pytest.approx(angle, abs=0.5)
    assert res["right"]["angle_deg"] == pytest.approx(angle, abs=0.5)
    # The fitted line the side views draw lies on the heap's surface (within a bin's rise, 4 mm x tan 45 deg).
    for side in ("left", "right"):
        x_fit, z_fit = np.array(res[side]["x_fit"]), np.array(res[side]["z_fit"])
        assert x_fit[1] > x_fit[0] and (x_fit < 0.24).all() == (side == "left")
        assert np.allclose(z_fit, floor + height - t * np.abs(x_fit - centre), atol=0.004)
    # Without the velocity filter the stream's tops spoil the left flank's fit.
    res2 = M.angle_of_repose(pos, np.full(len(pos), r), region, bins=150, slot_edges=(0.24, 0.36))
    left = res2["left"]["angle_deg"]
    assert ("rejected" in res2["left"] and math.isnan(left)) or abs(left - angle) > 2.0
    assert res2["right"]["angle_deg"] == pytest.approx(angle, abs=0.5)


def test_a_bumpy_toe_beside_the_stream_window_is_no_flank():
    """A young heap whose slopes are all inside the stream window leaves three bumpy bins of its toe outside it
    (a quick-preset side view at 1.2 s): their fit (6 deg beside a 35 deg heap) was reported as the AoR. Their
    r^2 (0.06 here) is below AOR_MIN_R2, so the side gives NaN and says why; min_r2=0 takes any fit, and a flank
    that rises away from the peak is refused at any min_r2."""
    r, floor = 0.004, -0.3
    region = M.Region((0.0, 0.0, floor), (0.6, 0.18, 0.0))
    bins = M.bin_centres(0.0, 0.6, 60)  # 1 cm bins; the window (slot 0.25-0.35 plus a diameter) ends at 0.358
    # Tops above the floor [m]: right of the window the toe; left of it one bin that sets the heap height.
    toe = {23: 0.092, 36: 0.052, 37: 0.064, 38: 0.048}
    pos = np.array([[bins[k], 0.09, floor + h - r] for k, h in toe.items()])
    radii = np.full(len(pos), r)
    res = M.angle_of_repose(pos, radii, region, bins=60, slot_edges=(0.25, 0.35))
    assert math.isnan(res["aor_deg"]) and math.isnan(res["right"]["angle_deg"]) and res["right"]["n_points"] == 3
    assert res["right"]["r2"] < M.AOR_MIN_R2 and "r2" in res["right"]["rejected"]
    loose = M.angle_of_repose(pos, radii, region, bins=60, slot_edges=(0.25, 0.35), min_r2=0.0)
    assert 0.0 < loose["aor_deg"] < 15.0
    rising = {36: 0.03, 37: 0.05, 38: 0.07}  # higher away from the slot: no heap flank
    pos = np.array([[bins[k], 0.09, floor + h - r] for k, h in rising.items()])
    res = M.angle_of_repose(pos, r, region, bins=60, slot_edges=(0.25, 0.35), min_r2=0.0)
    assert math.isnan(res["aor_deg"]) and res["right"]["rejected"] == "rises away from the peak"
    with pytest.raises(ValueError, match="min_r2"):
        M.angle_of_repose(pos, r, region, min_r2=1.5)


def test_flow_time():
    t = np.arange(0.0, 2.0, 0.001)
    m0 = 17.0
    m = np.where(t < 0.2, m0, np.maximum(m0 * (1 - 0.5 * (t - 0.2) / 1.0), 0.5 * m0))  # drains 0.2..1.2 s
    ft = M.flow_time(t, m, m0, t_open=0.1)
    # Stops changing at 1.2 s; windows moving less than 0.1% x m0 (0.002 s of drain here) count as still.
    assert ft == pytest.approx(1.1, abs=0.003)
    assert M.flow_time(t, np.full_like(t, m0), m0) == 0.0
    assert math.isnan(M.flow_time(t, m0 * (1 - 0.1 * t), m0))


def test_recorder_series_growth_and_state():
    pos, rad, vel = random_packing(60, 5, speed=0.05)
    b = wd.ModelBuilder()
    b.add_particles(pos, rad, wd.Material(), velocities=vel)
    sim = wd.Simulator(b.finalize("cpu", precision="float64"), wd.ContactLaw(rolling=False), 1e-5,
                       check_interval=10)
    lower = M.Region((-1.0, -1.0, -1.0), (1.0, 1.0, 0.05))
    upper = M.Region((-1.0, -1.0, 0.05), (1.0, 1.0, 1.0))
    rec = M.Recorder(sim, every=5, capacity=2, regions=dict(upper=upper, lower=lower),
                     profile=dict(x_min=0.0, x_max=0.1, bins=8, region="upper"))
    sim.step(40)
    data = rec.arrays()
    assert rec.capacity >= 8 and len(data["time"]) == 8  # grew from 2 rows without losing samples
    np.testing.assert_allclose(data["time"], np.arange(1, 9) * 5 * 1e-5, rtol=1e-12)
    # The last row equals a direct evaluation of the current state.
    assert data["mass_upper"][-1] == pytest.approx(M.region_mass(sim, upper), rel=1e-12)
    assert data["kinetic_energy_system"][-1] == pytest.approx(M.region_kinetic_energy(sim), rel=1e-12)
    assert data["n_ca_lower"][-1] == pytest.approx(M.average_contact_number(sim, lower), rel=1e-12, nan_ok=True)
    np.testing.assert_allclose(data["profile"][-1], M.surface_profile(sim, 0.0, 0.1, 8, upper), equal_nan=True)
    assert data["count_upper"][-1] + data["count_lower"][-1] == 60
    state = {k: v.numpy().copy() for k, v in rec.state_arrays().items()}
    assert set(state) >= {"stats", "time", "rows", "overflow", "meta"}
    sim.step(10)
    assert rec.row_count == 10
    # A fresh recorder (as after reloading a checkpoint) takes over the saved rows and row numbering.
    rec.detach()
    rec2 = M.Recorder(sim, every=5, capacity=4, regions=dict(upper=upper, lower=lower),
                      profile=dict(x_min=0.0, x_max=0.1, bins=8, region="upper"))
    rec2.load_state(state)
    assert rec2.row_count == 8 and rec2.capacity >= 8
    sim.step(10)
    data2 = rec2.arrays()
    # Rows 8-9 (steps 45, 50) were taken after the saved state; the simulator was not rolled back here.
    assert len(data2["time"]) == 12
    np.testing.assert_allclose(data2["time"][[*range(8), 10, 11]], np.array([*range(1, 9), 11, 12]) * 5e-5,
                               rtol=1e-12)
    np.testing.assert_array_equal(data2["mass_upper"][:8], data["mass_upper"])


def test_recorder_overflow_raises_without_growth(tmp_path):
    sim = make_sim([[0.0, 0.0, 0.0]])
    rec = M.Recorder(sim, every=1, capacity=100, grow=False)
    with pytest.raises(wd.CapacityError):
        sim.step(100 + sim.check_interval)
    path = rec.to_csv(tmp_path / "series.csv")
    header = open(path).readline().strip().split(",")
    assert header[0] == "time" and "mass_system" in header
    wp.synchronize()


def test_shear_angle_vertical_face():
    # Cohesive crust: the remaining material ends in a vertical face at the slot edge.
    x = M.bin_centres(0.0, 0.45, 90)
    edges = (0.165, 0.285)
    h = np.where((x <= edges[0]) | (x >= edges[1]), 0.25, np.nan)
    res = M.shear_angle(x, h, edges, 0.0)
    assert res["chord_deg"] == pytest.approx(math.degrees(math.atan(0.25 / 0.0025)), abs=1e-9)
    assert res["fit_deg"] == pytest.approx(res["chord_deg"], abs=1e-6)  # two points: the fit is the chord


def test_shear_angle_bin_centred_on_slot_edge():
    """A bin centred on the slot's edge lies half over the slot (run 0: a 90 deg chord); only bins wholly
    outside count, so vertical faces give the chord to the first whole bin, exact to rounding."""
    x = M.bin_centres(0.0, 0.45, 45)  # 10 mm bins, centres 0.005 + 0.01 k: 0.165 and 0.285 are centres
    edges = (0.165, 0.285)
    h = np.where((x <= edges[0] + 1e-12) | (x >= edges[1] - 1e-12), 0.25, np.nan)
    res = M.shear_angle(x, h, edges, 0.0)
    assert res["left"]["span"] == pytest.approx(0.01, rel=1e-9)
    assert res["chord_deg"] == pytest.approx(math.degrees(math.atan(0.25 / 0.01)), abs=1e-9)


def test_profile_bins_half_open_and_device_inputs():
    """A centre on a bin's edge x_min + k w goes to bin k, one just below it to bin k - 1 (bins are half open,
    as the regions are), whatever the quotient's rounding (about a fifth of these edges round the other way);
    Warp position arrays take host radii (broadcast) like host positions."""
    x_min, x_max, bins = -0.225, 0.225, 45
    w = (x_max - x_min) / bins
    edges = x_min + np.arange(bins + 1) * w
    everything = M.Region((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    for xs in (edges[:-1], np.nextafter(edges[1:], -np.inf)):
        z = 0.001 * np.arange(bins)
        pos = np.stack([xs, np.zeros(bins), z], 1)
        host = M.binned_top_heights(pos, 0.005, everything, x_min, x_max, bins)
        np.testing.assert_array_equal(host, z + 0.005)
        device = M.binned_top_heights(wp.array(pos, dtype=wp.vec3d, device="cpu"), 0.005, everything, x_min, x_max,
                                      bins)
        np.testing.assert_array_equal(device, host)
    with pytest.raises(ValueError, match="radii"):
        M.binned_top_heights(wp.array(pos, dtype=wp.vec3d, device="cpu"),
                             wp.array(np.full(3, 0.005), dtype=wp.float64, device="cpu"), everything, x_min, x_max,
                             bins)


def test_region_membership_on_float32_bounds():
    """A float32 centre on a bound that rounds in float32 (0.7 -> 0.69999999): the host membership of the
    exports (Region.contains with the simulation's precision) places it where the device reductions do."""
    edge = float(np.float32(0.7))
    assert edge < 0.7
    sim = make_sim([[edge, 0.0, 0.0], [edge + 0.5, 0.0, 0.0]], precision="float32")
    x = sim.x.numpy().astype(np.float64)
    for region in (M.Region((0.7, -1.0, -1.0), (2.0, 1.0, 1.0)), M.Region((-1.0, -1.0, -1.0), (0.7, 1.0, 1.0))):
        assert M.region_count(sim, region) == int(region.contains(x, "float32").sum())
    assert M.region_count(sim, M.Region((0.7, -1.0, -1.0), (2.0, 1.0, 1.0))) == 2
    with pytest.raises(ValueError, match="precision"):
        M.Region((0.0,) * 3, (1.0,) * 3).contains(x, "half")


def test_recorder_refuses_other_layouts_and_fractional_periods():
    """A saved recorder state restores only into a recorder of the same rows (regions, quantities, bins):
    a flat copy would pour the rows of one layout into another silently."""
    pos, rad, vel = random_packing(20, 6, speed=0.05)
    sim = make_sim(pos, rad, velocities=vel)
    upper = M.Region((-1.0, -1.0, 0.03), (1.0, 1.0, 1.0))
    rec = M.Recorder(sim, every=5, capacity=4, regions=dict(upper=upper),
                     profile=dict(x_min=0.0, x_max=0.1, bins=4, region="upper"))
    sim.step(20)
    state = {k: v.numpy().copy() for k, v in rec.state_arrays().items()}
    rec.detach()
    for kwargs, match in ((dict(regions=dict(upper=upper), profile=dict(x_min=0.0, x_max=0.1, bins=8, region="upper")),
                           "profile"),
                          (dict(regions=dict(upper=upper, lower=upper),
                                profile=dict(x_min=0.0, x_max=0.1, bins=4, region="upper")), "stats"),
                          (dict(regions=dict(upper=upper)), "profile")):
        other = M.Recorder(sim, every=5, capacity=4, **kwargs)
        with pytest.raises(ValueError, match=match):
            other.load_state(state)
        other.detach()
    for name, value in (("every", 2.5), ("capacity", 3.5)):
        with pytest.raises(ValueError, match=name):
            M.Recorder(sim, **{"every": 5, name: value})


def test_surface_region_ignores_grains_stuck_to_front_and_back_walls():
    """A drained bed 20 mm high with a column of grains stuck to the front wall up to 200 mm: the
    profile over the whole depth reads the stuck column, the surface region (one d_max in from each
    wall) reads the bed. Exact: heights are particle tops (z + R) of placed grains."""
    from warp_dem.io.results import surface_region

    r = 0.005
    upper = M.Region((-0.1, -0.05, 0.0), (0.1, 0.05, 0.4))
    xs = np.arange(-0.095, 0.1, 0.01)
    bed = np.array([(x, y, 0.015) for x in xs for y in (-0.02, 0.0, 0.02)])
    stuck = np.array([(x, -0.05 + r, z) for x in xs for z in np.arange(0.015, 0.2, 0.01)])
    pos = np.concatenate([bed, stuck])
    rad = np.full(len(pos), r)
    whole = M.binned_top_heights(pos, rad, upper, -0.1, 0.1, 20)
    band = M.binned_top_heights(pos, rad, surface_region(upper, 2 * r), -0.1, 0.1, 20)
    np.testing.assert_allclose(whole, stuck[:, 2].max() + r)
    np.testing.assert_allclose(band, 0.015 + r)
    # A box too shallow for the margin keeps the whole region.
    shallow = M.Region((-0.1, -0.01, 0.0), (0.1, 0.01, 0.4))
    assert surface_region(shallow, 2 * r) == shallow


def test_reported_peak_energy_is_never_below_a_recorded_one():
    # The stop criterion's peak (host sums at its checks) and the recorder's energies (device sums) round apart:
    # a run at rest from its peak showed a final energy 4e-10 above the peak reported.
    from types import SimpleNamespace

    from warp_dem.io.results import run_energies

    out = run_energies(SimpleNamespace(peak_kinetic_energy=1.33365017602),
                       {"kinetic_energy": np.array([0.2, 1.0, 1.33365018127])})
    assert out == {"peak_kinetic_energy_j": 1.33365018127, "final_kinetic_energy_j": 1.33365018127}
    assert run_energies(SimpleNamespace(peak_kinetic_energy=2.0), {"kinetic_energy": np.array([np.nan, 1.0])}) == {
        "peak_kinetic_energy_j": 2.0, "final_kinetic_energy_j": 1.0}


@pytest.mark.parametrize("call, name", [
    (lambda: M.mass_loss(1.0, 0.0), "mass0"),
    (lambda: M.mass_loss(np.array([1.0]), -2.0), "mass0"),
    (lambda: M.volumetric_loss(np.array([1.0]), 0.0), "volume0"),
    (lambda: M.profile_volume([0.1], -0.01, 0.0, 0.1), "bin_width"),
    (lambda: M.profile_volume([0.1], 0.01, 0.0, 0.0), "depth"),
    (lambda: M.flow_time([0.0, 1.0, 2.0], [1.0, 1.0, 1.0], 1.0, t_open=5.0), "t_open"),
    (lambda: M.flow_time([0.0, 1.0, 2.0], [1.0, 1.0, 1.0], 1.0, window=0.0), "window"),
    (lambda: M.flow_time([0.0, 1.0, 2.0], [1.0, 1.0, 1.0], 1.0, tol=-1e-3), "tol"),
    (lambda: M.flow_time([0.0, 2.0, 1.0], [1.0, 1.0, 1.0], 1.0), "times"),
    (lambda: M.shear_angle(np.arange(4.0), np.ones(4), (1.2, 1.8), 0.0, level=1.5), "level"),
    (lambda: M.shear_angle(np.arange(4.0), np.ones(4), (1.2, 1.8), 0.0, level=0.0), "level"),
    (lambda: M.angle_of_repose(np.zeros((1, 3)), [0.001], ((-1, -1, -1), (1, 1, 1)), low=0.9, high=0.1), "low, high"),
    (lambda: M.n_peak([0.0, 1.0, 0.0], sigma=-1.0), "sigma"),
    (lambda: M.n_peak([0.0, 1.0, 0.0], sigma=math.nan), "sigma"),
    (lambda: M.binned_top_heights(np.zeros((1, 3)), [0.001], None, 0.0, 1.0, 2.7), "bins"),
    (lambda: M.Region("abc", (1.0, 1.0, 1.0)), "lower"),
    (lambda: M.regions.as_region((0.0, 0.0, 0.0)), "region"),
    # These returned a number (reading past the array, reinterpreting a shape, counting NaN as still) or raised a
    # NumPy, Warp or TypeError naming nothing.
    (lambda: M.binned_top_heights(np.zeros((4, 3)), 0.001, None, 0.0, 1.0, 3, particle_range=(0, 10)),
     "particle_range"),
    (lambda: M.binned_top_heights(np.zeros((4, 3)), 0.001, None, 0.0, 1.0, 3, particle_range=(-1, 4)),
     "particle_range"),
    (lambda: M.binned_top_heights(np.zeros((4, 2)), 0.001, None, 0.0, 1.0, 3), "positions.shape"),
    (lambda: M.binned_top_heights(np.zeros((3, 4)), 0.001, None, 0.0, 1.0, 3), "positions.shape"),
    (lambda: M.binned_top_heights(np.zeros((4, 3)), [0.001] * 3, None, 0.0, 1.0, 3), "radii.shape"),
    (lambda: M.binned_top_heights(wp.zeros(4, dtype=wp.vec3d), wp.zeros(4, dtype=wp.float32), None, 0.0, 1.0, 3),
     "radii"),
    (lambda: M.binned_top_heights(wp.zeros((4, 3), dtype=wp.float32), 0.001, None, 0.0, 1.0, 3), "positions"),
    (lambda: M.binned_top_heights(np.zeros((4, 3)), 0.001, None, 0.0, math.inf, 3), "x_max"),
    (lambda: M.angle_of_repose(np.zeros((4, 3)), 0.001, None, velocities=np.zeros((3, 3))), "velocities.shape"),
    (lambda: M.angle_of_repose(np.zeros((4, 3)), 0.001, None, stream_speed=math.nan), "stream_speed"),
    (lambda: M.angle_of_repose(np.zeros((4, 3)), 0.001, None, stream_margin=-5.0), "stream_margin"),
    (lambda: M.angle_of_repose(np.zeros((4, 3)), 0.001, None, slot_edges=(0.01, -0.01)), "slot_edges"),
    (lambda: M.shear_angle(np.arange(4.0), np.ones(5), (1.2, 1.8), 0.0), "profile_x.shape"),
    (lambda: M.deformation_index(np.ones(4), "x", (0.0, 1.0), profile_x=np.arange(4.0)), "H0"),
    (lambda: M.deformation_index(np.ones(4), math.inf, (0.0, 1.0), profile_x=np.arange(4.0)), "H0"),
    (lambda: M.deformation_index(np.ones(4), 1.0, (0.0, 1.0), profile_x=np.arange(5.0)), "profile_x.shape"),
    (lambda: M.flow_time([0.0, 1.0, 2.0], [1.0, math.nan, 1.0], 1.0), "upper_mass"),
    (lambda: M.flow_time([0.0, math.nan, 2.0], [1.0, 1.0, 1.0], 1.0), "times"),
    (lambda: M.flow_time([0.0, 1.0, 2.0], [1.0, 1.0, 1.0], "x"), "m0"),
    (lambda: M.n_peak([0.1, math.nan, 0.5]), "distribution"),
    (lambda: M.n_peak([0.5, -10.0, 0.1]), "distribution"),
    (lambda: M.n_peak([[0.0, 1.0], [3.0, 0.0]]), "distribution.shape"),
])
def test_metrics_reject_bad_input_by_name(call, name):
    # Each of these used to divide by zero, index an empty array, pick bin 0 as the answer, or raise a NumPy
    # error naming nothing.
    with pytest.raises(ValueError, match=f"^{re.escape(name)}="):
        call()


def test_contact_histogram_and_recorder_profile_reject_bad_input_by_name():
    sim = make_sim([[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="^max_k="):
        M.contact_number_histogram(sim, max_k=2.5)
    with pytest.raises(ValueError, match="^max_k=.*1000"):
        M.contact_number_histogram(sim, max_k=10**10)
    with pytest.raises(ValueError, match="^regions="):
        M.Recorder(sim, every=5, regions=[M.Region.everything()])  # a list, not names -> regions
    for profile in (dict(x_min=0.0, x_max=0.1, bins=8, region="nowhere"), dict(x_min=0.0, bins=8),
                    dict(x_min=0.0, x_max=0.1, bins=8, regoin="system"), dict(x_min=0.0, x_max=0.1, bins=1.5)):
        with pytest.raises(ValueError, match="^profile="):
            M.Recorder(sim, every=5, profile=profile)


def test_derive_series_takes_the_bin_width_from_the_profile_and_marks_an_empty_upper_box_undefined():
    from warp_dem.io.results import derive_series

    px = M.bin_centres(0.0, 0.45, 9)
    t = np.array([0.0, 0.1, 0.2])
    raw = {"time": t, "profile": np.full((3, 9), 0.2), "profile_x": px,
           "mass_upper": np.array([3.0, 2.0, 1.0]), "mass_lower": np.zeros(3)}
    for key in ("count_upper", "count_lower", "n_ca_system", "n_ca_upper", "n_ca_lower", "contact_force_system",
                "contact_force_upper", "contact_force_lower", "bridge_number_system", "bridge_number_upper",
                "bridge_number_lower", "kinetic_energy_system", "kinetic_energy_upper", "kinetic_energy_lower"):
        raw[key] = np.zeros(3)
    s = derive_series(raw, depth=0.1, slot_edges=(0.17, 0.28))
    assert s["V0"] == pytest.approx(0.45 * 0.2 * 0.1, rel=1e-12)
    # Times since opening read as the sample grid: step 15000 of 1e-5 s after an opening at step 4000 is 0.11 s,
    # not 0.11000000000000001 (a filter on time == 0.11 found no row).
    opened = derive_series({**raw, "time": np.array([4000, 12000, 15000]) * 1e-5}, depth=0.1, slot_edges=(0.17, 0.28),
                           t_open=4000 * 1e-5)
    assert 15000 * 1e-5 - 4000 * 1e-5 != 0.11 and opened["time"].tolist() == [0.0, 0.08, 0.11]
    np.testing.assert_allclose(s["mass_loss"], [0.0, 1 / 3, 2 / 3], rtol=1e-12)
    with pytest.raises(ValueError, match="^profile_x="):
        derive_series({**raw, "profile": raw["profile"][:, :1], "profile_x": px[:1]}, depth=0.1, slot_edges=(0, 1))
    empty = derive_series({**raw, "mass_upper": np.zeros(3), "profile": np.full((3, 9), np.nan)}, depth=0.1,
                          slot_edges=(0.17, 0.28))
    assert np.isnan(empty["mass_loss"]).all() and np.isnan(empty["volume_loss"]).all()
    # A slot narrower than a bin and between two centres (0.20-0.21; centres 0.175, 0.225): the bin nearest its
    # centre is the strip (an empty strip made DI NaN for the whole run). Its height falls from 0.2 to 0.1 m.
    assert not ((px >= 0.20) & (px <= 0.21)).any()
    falling = raw["profile"].copy()
    falling[1:, 4] = 0.1
    narrow = derive_series({**raw, "profile": falling}, depth=0.1, slot_edges=(0.20, 0.21))
    np.testing.assert_allclose(narrow["deformation_index"], [0.0, 0.5, 0.5], rtol=1e-12)
    # An opening after the last sample, reversed slot edges and a short series raised IndexError or fell back to the
    # centre bin.
    for kw, name in ((dict(t_open=1.0), "t_open"), (dict(slot_edges=(0.28, 0.17)), "slot_edges"),
                     (dict(raw={**raw, "mass_upper": np.ones(2)}), "raw")):
        with pytest.raises(ValueError, match=f"^{name}="):
            derive_series(**{"raw": raw, "depth": 0.1, "slot_edges": (0.17, 0.28), **kw})


def test_jsonable_takes_zero_dimensional_arrays():
    from warp_dem.io.results import jsonable

    assert jsonable({"a": np.asarray(2.5), "b": np.asarray(np.nan), "c": np.arange(2)}) == {"a": 2.5, "b": None,
                                                                                          "c": [0, 1]}
    with pytest.raises(ValueError, match=r"keys \['1'\] more than once"):  # one of the two was lost
        jsonable({1: "a", "1": "b"})


def test_recorder_refuses_region_names_whose_columns_collide():
    """Region "up" with kinetic_energy_translational and region "translational_up" with kinetic_energy make the
    same column: one overwrote the other in arrays() and the CSV."""
    sim = make_sim([[0.0, 0.0, 0.0]])
    box = M.Region((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="^regions=.*kinetic_energy_translational_up"):
        M.Recorder(sim, every=5, quantities=["kinetic_energy", "kinetic_energy_translational"],
                   regions={"up": box, "translational_up": box})
    M.Recorder(sim, every=5, quantities=["kinetic_energy"], regions={"up": box, "translational_up": box}).detach()


def test_recorder_takes_one_quantity_by_name():
    """quantities="kinetic_energy" was split into its letters and refused as ['k', 'i', 'n', ...]."""
    rec = M.Recorder(make_sim([[0.0, 0.0, 0.0]]), every=5, quantities="kinetic_energy")
    assert rec.quantities == ["kinetic_energy"]
    rec.detach()


def test_spatial_measures_of_a_batch_need_a_world():
    """Two worlds filling the same box: their porosity together is no porosity (0.09 where each world's is 0.47 and
    0.62), nor the highest grain of either a surface; counts and sums over every world stay totals."""
    rng = np.random.default_rng(3)
    b = wd.ModelBuilder()
    for count in (20, 12):
        b.begin_world()
        b.add_particles(rng.uniform(0.0, 0.03, (count, 3)), R, wd.Material())
    sim = wd.Simulator(b.finalize("cpu", precision="float64"), wd.ContactLaw(rolling=False), 1e-5,
                       gravity=(0.0, 0.0, 0.0), initial_overlap_limit=None)
    box = M.Region((0.0, 0.0, 0.0), (0.03, 0.03, 0.03))
    for call in (lambda w: M.porosity(sim, box, world=w), lambda w: M.solid_volume(sim, box, world=w),
                 lambda w: M.surface_profile(sim, 0.0, 0.03, 4, box, world=w)):
        with pytest.raises(ValueError, match=r"^world=None .*2 worlds"):
            call(None)
        call(1)
    with pytest.raises(ValueError, match=r"^world=None"):
        M.Recorder(sim, every=5, profile=dict(x_min=0.0, x_max=0.03, bins=4))
    total = M.solid_volume(sim, box, world=0) + M.solid_volume(sim, box, world=1)
    assert M.region_count(sim) == 32 and total > 0
    assert M.region_stats(sim, box)[0, M.regions.Q_COUNT] == M.region_count(sim, box)  # one Region: a list of one


def test_loss_difference_takes_a_scalar_with_a_series():
    """As loss_ratio does (a scalar mass loss with a series of volumetric losses raised a TypeError)."""
    np.testing.assert_allclose(M.loss_difference(0.5, [0.1, 0.2]), [0.4, 0.3], rtol=1e-15)
    np.testing.assert_allclose(M.loss_difference([0.5, 0.6], 0.1), [0.4, 0.5], rtol=1e-15)
    assert M.loss_difference(0.5, 0.25) == 0.25
