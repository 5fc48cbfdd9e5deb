"""Procedural terrain: SFD statistics, crater and rock shapes, superposition, fBm, seeds."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import quad

from lunar_env import procedural as P
from lunar_env.config import CraterConfig, RockConfig, TerrainConfig
from lunar_env.terrain import HeightMap, Provenance, TerrainError, flat, from_function

NO_CRATERS = CraterConfig(density_scale=0.0)
NO_ROCKS = RockConfig(density_scale=0.0)
KM2 = (-500.0, 500.0, -500.0, 500.0)  # a 1 km² window [m]


def bare(**changes) -> TerrainConfig:
    """A recipe with every layer off; tests switch on the one they look at."""
    base = TerrainConfig(size_m=40.0, cell_m=0.25, fbm_amplitude_m=0.0, craters=NO_CRATERS, rocks=NO_ROCKS)
    return dataclasses.replace(base, **changes)


def inside(x: np.ndarray, y: np.ndarray, extent) -> np.ndarray:
    xmin, xmax, ymin, ymax = extent
    return (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)


# ----------------------------------------------------------------- SFD sampling
def test_expected_count_is_the_truncated_cumulative_law():
    # Trask: 0.079·(1^-2 − 10^-2) per m² over 100 m².
    assert P.expected_count(0.079, 2.0, 1.0, 10.0, 100.0) == pytest.approx(100 * 0.079 * 0.99)
    assert P.expected_count(0.079, 2.0, 5.0, 5.0, 100.0) == 0.0
    assert P.expected_count(0.0, 2.0, 1.0, 10.0, 100.0) == 0.0


@pytest.mark.parametrize("b", [2.0, 2.482, 0.8])
def test_sample_power_law_matches_analytic_cdf(b):
    rng = np.random.default_rng(3)
    n, d_min, d_max = 20_000, 0.5, 40.0
    d = np.sort(P.sample_power_law(rng, n, d_min, d_max, b))
    assert d.min() >= d_min and d.max() <= d_max
    cdf = (d_min**-b - d**-b) / (d_min**-b - d_max**-b)
    ecdf_hi = np.arange(1, n + 1) / n
    ecdf_lo = np.arange(n) / n
    ks = max(np.abs(ecdf_hi - cdf).max(), np.abs(cdf - ecdf_lo).max())
    assert ks < 1.95 / math.sqrt(n)  # Kolmogorov critical value at α = 0.001


def test_crater_count_and_size_split_follow_the_sfd_over_1_km2():
    cfg = CraterConfig(d_min=1.0, d_max=100.0)
    c = P.draw_craters(cfg, np.random.default_rng(11), KM2)
    centred = inside(c.x, c.y, KM2)
    n = int(centred.sum())
    expect = P.expected_count(cfg.density_k, cfg.exponent, cfg.d_min, cfg.d_max, 1e6)  # ≈ 79 000
    assert abs(n - expect) < 4 * math.sqrt(expect)
    # Fraction above 4 m: (4^-2 − 100^-2) / (1^-2 − 100^-2) under the power law.
    p = (4.0**-2 - 100.0**-2) / (1.0 - 100.0**-2)
    frac = float((c.diameter[centred] > 4.0).mean())
    assert abs(frac - p) < 4 * math.sqrt(p * (1 - p) / n)
    # Edge craters centred outside the window are included, up to their reach.
    outside = ~centred
    assert outside.any()
    assert np.all(P._box_distance(c.x[outside], c.y[outside], KM2) < cfg.flank_extent * c.diameter[outside] / 2)


def test_generated_crater_count_matches_the_sfd_seen_through_the_map():
    # Craters that touch an L×L map: centres within reach ρD of it, i.e. in the map's
    # Minkowski sum with a disc of radius ρD (area L² + 4LρD + π(ρD)²).
    cfg = bare(size_m=100.0, cell_m=0.5, craters=CraterConfig(d_min=2.0, d_max=30.0))
    c = cfg.craters
    L, rho, k, b = 100.0, c.flank_extent / 2, c.density_k, c.exponent
    def touching_per_diameter(d: float) -> float:
        return k * b * d ** (-b - 1) * (L * L + 4 * L * rho * d + math.pi * (rho * d) ** 2)

    expect, _ = quad(touching_per_diameter, c.d_min, c.d_max)
    counts = [P.generate(cfg, s).provenance.counts["craters"] for s in range(3)]
    assert abs(np.mean(counts) - expect) < 4 * math.sqrt(expect / 3)


def test_crater_depths_and_degradation_follow_the_recipe():
    cfg = CraterConfig()
    c = P.draw_craters(cfg, np.random.default_rng(5), (-100.0, 100.0, -100.0, 100.0))
    assert len(c) > 100
    fresh = 1 - c.degradation
    ratio = c.depth / (c.diameter * fresh)
    assert ratio.min() >= cfg.depth_ratio - cfg.depth_ratio_jitter - 1e-12
    assert ratio.max() <= cfg.depth_ratio + cfg.depth_ratio_jitter + 1e-12
    np.testing.assert_allclose(c.rim, cfg.rim_ratio * c.diameter * fresh)
    assert c.degradation.min() >= 0 and c.degradation.max() <= cfg.degradation_max
    assert np.all(np.diff(c.age) <= 0), "stamping order must be oldest first"


# ---------------------------------------------------------------- crater shape
def test_crater_profile_pieces_are_continuous():
    d, rim, f, n, e = 1.1, 0.36, 0.2, 3.0, 2.0
    prof = lambda r: P.crater_profile(np.asarray(r, float), d, rim, f, n, e)  # noqa: E731
    assert np.all(prof([0.0, 0.1, f]) == pytest.approx(-d))
    assert prof(1.0) == pytest.approx(rim)
    eps = 1e-7
    for r0 in (f, 1.0, 0.5 * (1 + e), e):  # floor edge, rim crest, taper start, extent
        assert abs(prof(r0 + eps) - prof(r0 - eps)) < 1e-5
    # The flank meets 0 with zero slope at the extent (C1 there).
    step = 1e-4  # a flank that were only C0 at e would still be ~1e-5 m high here
    assert abs(prof(e - step)) < 1e-6
    assert np.all(prof([e, e + 0.5, 10.0]) == 0.0)


def test_single_crater_on_flat_map_has_floor_rim_and_flank():
    cfg = CraterConfig()
    D, cell = 20.0, 0.1
    depth, rim = cfg.depth_ratio * D, cfg.rim_ratio * D
    hm = flat(60.0, cell)
    h = hm.heights.copy()
    shape = (cfg.floor_ratio, cfg.flank_exponent, cfg.flank_extent)
    P.stamp_crater(h, cell, hm.origin, 0.0, 0.0, D, depth, rim, *shape)
    m = HeightMap(h, cell, hm.origin)
    R = D / 2
    assert m.height_at(0.0, 0.0) == pytest.approx(-depth, abs=1e-5)
    assert h.min() == pytest.approx(-depth, abs=1e-5)
    assert m.height_at(R, 0.0) == pytest.approx(rim, abs=1e-5)
    assert m.height_at(0.0, -R) == pytest.approx(rim, abs=1e-5)
    assert h.max() == pytest.approx(rim, abs=1e-4)
    flank = m.height_at(np.linspace(1.05, 1.95, 19) * R, 0.0)
    assert np.all(flank > 0) and np.all(np.diff(flank) < 0)
    # Nothing at or beyond flank_extent·R.
    yy, xx = np.meshgrid(*(hm.origin[0] + np.arange(hm.nx) * cell,) * 2, indexing="ij")
    far = np.hypot(xx, yy) >= cfg.flank_extent * R
    assert np.all(h[far] == 0.0)


def test_young_crater_cuts_its_full_depth_into_an_old_floor_not_double():
    cfg = CraterConfig()
    shape = (cfg.floor_ratio, cfg.flank_exponent, cfg.flank_extent)
    cell = 0.1
    hm = flat(100.0, cell)
    h = hm.heights.copy()
    D_old = 40.0
    d_old, r_old = cfg.depth_ratio * D_old, cfg.rim_ratio * D_old
    P.stamp_crater(h, cell, hm.origin, 0.0, 0.0, D_old, d_old, r_old, *shape)
    # A small crater on the old floor (floor radius 4 m; the young rim annulus stays on it).
    D_y = 4.0
    d_y = cfg.depth_ratio * D_y
    young = h.copy()
    P.stamp_crater(young, cell, hm.origin, 1.0, 0.0, D_y, d_y, cfg.rim_ratio * D_y, *shape)
    m = HeightMap(young, cell, hm.origin)
    assert m.height_at(1.0, 0.0) == pytest.approx(-d_old - d_y, abs=1e-3)
    # The same-size crater on top of the old one: its floor sits its own depth below
    # the local pre-impact level (the old rim ring), not at twice the depth as a plain
    # sum would put it.
    again = h.copy()
    P.stamp_crater(again, cell, hm.origin, 0.0, 0.0, D_old, d_old, r_old, *shape)
    assert again.min() > -1.2 * d_old  # a plain sum, 2·h, would reach −2·d_old


def test_crater_partly_off_the_map_is_stamped_on_the_visible_part():
    hm = flat(20.0, 0.25)
    h = hm.heights.copy()
    P.stamp_crater(h, 0.25, hm.origin, 12.0, 0.0, 8.0, 0.88, 0.29, 0.2, 3.0, 2.0)  # centre 2 m outside
    assert h[:, -1].min() < -0.5 and h[:, 0].max() == 0.0
    h2 = hm.heights.copy()
    P.stamp_crater(h2, 0.25, hm.origin, 30.0, 0.0, 8.0, 0.88, 0.29, 0.2, 3.0, 2.0)  # out of reach
    assert np.all(h2 == 0.0)


# ------------------------------------------------------------------------ rocks
def test_rock_count_follows_the_sfd_over_1_km2():
    cfg = RockConfig()
    rocks = P.draw_rocks(cfg, np.random.default_rng(2), KM2)
    n = int(inside(rocks.x, rocks.y, KM2).sum())
    expect = P.expected_count(cfg.density_k, cfg.exponent, cfg.d_min, cfg.d_max, 1e6)  # ≈ 9 300
    assert abs(n - expect) < 4 * math.sqrt(expect)
    np.testing.assert_allclose(rocks.height, cfg.height_ratio * rocks.diameter)


def test_rocks_sit_on_the_surface_with_height_ratio_times_diameter():
    cell = 0.1
    hm = from_function(20.0, cell, lambda x, y: 0.05 * x)  # a gentle slope
    h = hm.heights.copy()
    d = np.array([0.3, 1.0, 2.0])
    rocks = P.Rocks(x=np.array([-5.0, 0.0, 5.0]), y=np.array([3.0, 0.0, -4.0]), diameter=d, height=0.5 * d)
    assert P.stamp_rocks(h, cell, hm.origin, rocks) == 3
    for x, y, top in zip(rocks.x, rocks.y, rocks.height):
        assert h[hm.index_of_xy(x, y)[::-1]] == pytest.approx(0.05 * x + top, abs=1e-5)
    assert np.all(h >= hm.heights)  # rocks only ever add
    changed = int((h > hm.heights + 1e-6).sum())
    assert changed < 1.1 * np.sum(np.pi * (d / 2) ** 2) / cell**2  # footprints of diameter D


def test_generated_rock_peaks_match_the_sfd_heights():
    cfg = bare(size_m=60.0, cell_m=0.25, rocks=RockConfig(density_scale=3.0))
    hm = P.generate(cfg, 4)
    h = hm.heights
    n = hm.provenance.counts["rocks"]
    assert n > 50
    r = cfg.rocks
    assert h.min() == 0.0 and h.max() <= r.height_ratio * r.d_max + 1e-6
    core = h[2:-2, 2:-2]
    nb = np.stack([h[2 + dj : h.shape[0] - 2 + dj, 2 + di : h.shape[1] - 2 + di]
                   for dj in (-1, 0, 1) for di in (-1, 0, 1) if dj or di])
    peaks = core[(core > 0) & (core >= nb.max(axis=0))]
    assert peaks.min() >= r.height_ratio * r.d_min - 1e-6
    assert 0.8 * n <= peaks.size <= n  # a few overlap or sit on the border


# ------------------------------------------------------------------------- fBm
def test_fbm_standard_deviation_and_hurst_roughness():
    kw = dict(shape=(201, 201), cell=0.25, amplitude_m=0.03, max_wavelength_m=40.0)
    rough = P.fbm(np.random.default_rng(9), hurst=0.3, **kw)
    smooth = P.fbm(np.random.default_rng(9), hurst=0.9, **kw)
    assert rough.std() == pytest.approx(0.03, rel=1e-3)
    assert smooth.std() == pytest.approx(0.03, rel=1e-3)
    assert abs(rough.mean()) < 1e-6
    # Lower H puts more of the same variance at short wavelengths.
    assert np.diff(rough, axis=1).std() > 2 * np.diff(smooth, axis=1).std()


def test_fbm_in_generate_has_the_configured_std():
    hm = P.generate(bare(size_m=50.0, fbm_amplitude_m=0.02, fbm_max_wavelength_m=50.0), 1)
    assert hm.heights.std() == pytest.approx(0.02, rel=1e-3)


def test_fbm_longer_than_the_map_is_synthesised_on_a_larger_domain():
    f = P.fbm(np.random.default_rng(0), (81, 81), 0.25, 0.05, 0.8, max_wavelength_m=60.0)
    assert f.shape == (81, 81) and 0.01 < f.std() < 0.1


def test_relief_has_its_amplitude_and_is_smooth():
    cfg = bare(size_m=1000.0, cell_m=2.0, relief_amplitude_m=5.0, relief_wavelength_m=200.0)
    h = P.generate(cfg, 3).heights.astype(np.float64)
    assert 3.0 < h.std() < 7.0
    # Power ∝ exp(−(kλ)²/2) gives ⟨k²⟩ = 2/λ², so each slope component has std
    # 2π·σ/λ ≈ 0.157 (the recipe's σ and λ set how steep the hills are).
    gy, gx = np.gradient(h, cfg.cell_m)
    expect = 2 * math.pi * 5.0 / 200.0
    assert gx.std() == pytest.approx(expect, rel=0.3) and gy.std() == pytest.approx(expect, rel=0.3)
    # Smooth at the cell scale: no interpolation kinks or noise (second differences tiny).
    assert np.diff(h, 2, axis=1).std() < 0.05 and np.diff(h, 2, axis=0).std() < 0.05


# ---------------------------------------------------------- maps, seeds, errors
def test_generate_is_a_centred_map_with_procedural_provenance():
    cfg = TerrainConfig(size_m=40.0, cell_m=0.25)
    hm = P.generate(cfg, 42)
    assert hm.shape == (161, 161)
    assert hm.extent == pytest.approx((-20.0, 20.0, -20.0, 20.0))
    prov = hm.provenance
    assert prov.source == "procedural" and prov.kind == "procedural" and prov.seed == 42
    assert set(prov.counts) == {"craters", "rocks"} and prov.counts["craters"] > 0
    assert any(n.startswith("craters: N(>D)") for n in prov.notes)
    assert "not real data" in prov.describe()


def test_same_seed_same_map_and_different_seed_different_map():
    cfg = TerrainConfig(size_m=40.0, cell_m=0.25, fbm_amplitude_m=0.02)
    a, b, c = P.generate(cfg, 7), P.generate(cfg, 7), P.generate(cfg, 8)
    np.testing.assert_array_equal(a.heights, b.heights)
    assert a.provenance.counts == b.provenance.counts
    assert not np.array_equal(a.heights, c.heights)


def test_switching_rocks_off_changes_only_the_rocks():
    cfg = TerrainConfig(size_m=40.0, cell_m=0.25)
    on = P.generate(cfg, 5).heights
    off = P.generate(dataclasses.replace(cfg, rocks=NO_ROCKS), 5).heights
    assert np.all(on >= off) and np.any(on > off)
    assert (on > off).mean() < 0.2


def test_density_scale_zero_gives_no_craters_or_rocks():
    hm = P.generate(bare(), 1)
    assert hm.provenance.counts == {"craters": 0, "rocks": 0}
    assert np.all(hm.heights == 0.0)
    assert len(P.draw_craters(NO_CRATERS, np.random.default_rng(0), KM2)) == 0
    assert len(P.draw_rocks(NO_ROCKS, np.random.default_rng(0), KM2)) == 0


def test_memory_budget_is_refused_before_allocating():
    with pytest.raises(TerrainError, match="memory budget.*coarser cell size"):
        P.generate(TerrainConfig(size_m=10_000.0, cell_m=0.1, memory_budget_mb=512.0), 0)
    # The fBm's synthesis domain (up to 4 map sides for long wavelengths) is checked too.
    with pytest.raises(TerrainError, match="fbm_max_wavelength_m"):
        P.fbm(np.random.default_rng(0), (101, 101), 0.1, 0.02, 0.8, max_wavelength_m=1e4, memory_budget_mb=1.0)


@pytest.mark.parametrize(
    "cfg, match",
    [
        (TerrainConfig(craters=CraterConfig(d_min=5.0, d_max=2.0)), "d_min < d_max"),
        (TerrainConfig(rocks=RockConfig(exponent=0.0)), "exponent"),
        (TerrainConfig(craters=CraterConfig(flank_extent=0.5)), "flank_extent"),
        (TerrainConfig(hurst=0.0), "hurst"),
    ],
)
def test_bad_recipe_raises_with_the_setting_named(cfg, match):
    with pytest.raises(TerrainError, match=match):
        P.generate(dataclasses.replace(cfg, size_m=20.0), 0)


def test_negative_seed_is_refused():
    with pytest.raises(TerrainError, match="non-negative"):
        P.generate(bare(), -1)


# ------------------------------------------------------------------- add_detail
def test_add_detail_on_a_smooth_dem_adds_rover_scale_detail_and_says_so():
    dem = from_function(200.0, 5.0, lambda x, y: 0.002 * (x * x + y * y) / 10.0)
    dem = HeightMap(dem.heights, dem.cell, dem.origin, Provenance("lola_tile.tif", kind="real", resolution_m=5.0))
    smooth = dem.resample(0.5)
    cfg = TerrainConfig(fbm_amplitude_m=0.02)
    out = P.add_detail(smooth, cfg, 3)
    assert out.shape == smooth.shape and out.extent == smooth.extent
    assert not np.array_equal(out.heights, smooth.heights)
    assert out.roughness(1.0).mean() > 3 * smooth.roughness(1.0).mean()
    prov = out.provenance
    assert prov.kind == "real+procedural" and prov.source == "lola_tile.tif" and prov.seed == 3
    assert prov.counts["craters"] > 0 and prov.counts["rocks"] > 0
    assert "procedural detail" in prov.notes[-1] and "5 m/px" in prov.notes[-1]
    assert f"D {cfg.craters.d_min:g}-{min(cfg.craters.d_max, 4 * 5.0):g} m" in prov.notes[-1]
    assert "real DEM with procedural detail" in prov.describe()
    # The DEM's large scale is kept: detail is small next to the relief.
    assert np.abs(out.heights - smooth.heights).mean() < 0.2
    np.testing.assert_array_equal(smooth.heights, dem.resample(0.5).heights)  # input untouched


def test_add_detail_never_relabels_procedural_terrain_as_real():
    hm = P.generate(bare(fbm_amplitude_m=0.01), 0)
    assert P.add_detail(hm, TerrainConfig(), 1).provenance.kind == "procedural"
