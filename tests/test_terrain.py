"""HeightMap: sampling against hand computations, maps, transformations, mesh, errors."""

from __future__ import annotations

import numpy as np
import pytest

from lunar_env.terrain import HeightMap, TerrainError, check_memory, flat, from_function


def plane(x, y):
    return 0.2 * x - 0.1 * y + 3.0


def test_plane_height_and_normal_exact():
    hm = from_function(20.0, 0.5, plane)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-9.9, 9.9, (2, 500))
    np.testing.assert_allclose(hm.height_at(x, y), plane(x, y), atol=1e-5)
    n = hm.normal_at(x, y)
    expect = np.array([-0.2, 0.1, 1.0]) / np.sqrt(0.2**2 + 0.1**2 + 1)
    np.testing.assert_allclose(n, np.broadcast_to(expect, n.shape), atol=1e-6)
    # slope of the plane: atan(|grad|)
    s = hm.slope_deg()
    assert np.allclose(s, np.degrees(np.arctan(np.hypot(0.2, 0.1))), atol=1e-3)


def test_paraboloid_height_and_normal():
    # z = (x² + y²)/20: at grid nodes heights are exact, between them the triangle
    # interpolation errs by at most cell²/(8·10) per axis; normals follow the gradient.
    hm = from_function(20.0, 0.1, lambda x, y: (x * x + y * y) / 20.0)
    assert hm.height_at(2.0, 3.0) == pytest.approx(13.0 / 20.0, abs=1e-6)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-9, 9, (2, 300))
    np.testing.assert_allclose(hm.height_at(x, y), (x * x + y * y) / 20.0, atol=2 * 0.1**2 / 80 + 1e-6)
    n = hm.normal_at(x, y)
    expect = np.stack([-x / 10.0, -y / 10.0, np.ones_like(x)], -1)
    expect /= np.linalg.norm(expect, axis=-1, keepdims=True)
    assert np.abs(n - expect).max() < 0.01  # gradient of a 0.1 m facet vs the exact one


def test_height_at_scalar_and_clamped_outside():
    hm = from_function(10.0, 1.0, plane)
    assert isinstance(hm.height_at(0.0, 0.0), float)
    assert hm.height_at(100.0, 0.0) == pytest.approx(plane(5.0, 0.0), abs=1e-5)
    assert hm.contains(0, 0) and not hm.contains(6, 0)


def test_grid_convention_row_is_y():
    h = np.zeros((3, 4), np.float32)
    h[2, 1] = 1.0  # j = 2 → y = origin_y + 2·cell; i = 1 → x = origin_x + cell
    hm = HeightMap(h, 2.0, (10.0, 20.0))
    assert hm.height_at(12.0, 24.0) == pytest.approx(1.0)
    assert hm.extent == (10.0, 16.0, 20.0, 24.0)


def test_crop_resample_scale_centered():
    hm = from_function(20.0, 0.5, plane)
    c = hm.crop(-2.0, 3.0, -1.0, 4.0)
    assert c.size_m == (5.0, 5.0)
    assert c.height_at(1.0, 1.0) == pytest.approx(plane(1.0, 1.0), abs=1e-5)
    r = hm.resample(0.25)
    assert r.shape == (81, 81)
    assert r.height_at(1.3, -2.7) == pytest.approx(plane(1.3, -2.7), abs=1e-4)
    s = hm.scale(horizontal=2.0, vertical=0.5)
    assert s.cell == 1.0 and s.size_m == (40.0, 40.0)
    assert s.heights.max() == pytest.approx(hm.heights.max() * 0.5)
    assert s.provenance.vertical_scale == 0.5
    assert flat(10, 1.0).extent == (-5.0, 5.0, -5.0, 5.0)
    assert "crop" in c.provenance.notes[-1]


def test_roughness_zero_on_plane_positive_on_noise():
    assert from_function(10.0, 0.25, plane).roughness(1.0).max() < 0.2 * 0.25 * 2
    rng = np.random.default_rng(0)
    hm = HeightMap(rng.normal(0, 0.1, (40, 40)).astype(np.float32), 0.25)
    assert 0.05 < float(np.median(hm.roughness(1.0))) < 0.15


def test_mesh_matches_grid_and_decimates():
    hm = from_function(10.0, 0.5, plane)
    m = hm.to_mesh()
    assert len(m.vertices) == hm.nx * hm.ny
    assert len(m.faces) == 2 * (hm.nx - 1) * (hm.ny - 1)
    assert (m.face_normals[:, 2] > 0).all()  # all triangles face up
    assert m.visual.vertex_colors.shape == (len(m.vertices), 4)
    d = hm.to_mesh(step=4)
    assert len(d.vertices) < len(m.vertices) / 10
    b = d.bounds
    assert np.allclose(b[:, :2], [[-5, -5], [5, 5]])  # decimation keeps the whole extent
    assert hm.display_step(max_vertices=100) >= 3


@pytest.mark.parametrize(
    "arr, msg",
    [
        (np.zeros((3, 3, 2)), "2-D"),
        (np.zeros(5), "2-D"),
        (np.zeros((1, 5)), "2×2"),
        (np.array([[0.0, np.nan], [1.0, 2.0]]), "NaN"),
        (np.array([[0.0, np.inf], [1.0, 2.0]]), "NaN/inf"),
    ],
)
def test_bad_arrays_refused(arr, msg):
    with pytest.raises(TerrainError, match=msg):
        HeightMap(arr, 1.0)


def test_bad_cell_and_memory_budget():
    with pytest.raises(TerrainError, match="cell size"):
        HeightMap(np.zeros((3, 3)), 0.0)
    with pytest.raises(TerrainError, match="memory budget"):
        check_memory(100_000, 100_000, 512, "a test map")
    with pytest.raises(TerrainError, match="memory budget"):
        from_function(10.0, 0.5, plane).resample(0.0001, memory_budget_mb=64)
