"""DEM readers: the real files in ../shared/dem, small files written here, bad input, fetch."""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from lunar_env.dem import KNOWN_DEMS, DemError, cache_dir, fetch, read_dem, save_npy
from lunar_env.terrain import HeightMap, Provenance, TerrainError

SHARED_DEM = Path(__file__).resolve().parents[1].parent / "shared" / "dem"
SHOEMAKER = SHARED_DEM / "Shoemaker_final_adj_5mpp_surf_1k.tif"
LDEM4 = SHARED_DEM / "ldem_4_reduced.cub"
WAC = SHARED_DEM / "WAC_GLD100_V1.0_GLOBAL_with_LOLA_30M_POLE.16bit.reduced.cub"


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"real DEM {path.name} not found in {SHARED_DEM} (it lives beside the project, not in it)")
    return path


# =========================================================================== real files
def test_shoemaker_geotiff_matches_its_published_statistics():
    hm = read_dem(_need(SHOEMAKER))
    assert hm.shape == (256, 256)
    assert hm.cell == 5.0
    assert hm.heights.dtype == np.float32 and np.isfinite(hm.heights).all()
    # README: elevation 467.7-593.4 m.
    assert hm.heights.min() == pytest.approx(467.7, abs=0.05)
    assert hm.heights.max() == pytest.approx(593.4, abs=0.05)
    # README: slope mean 5.3°, p95 13.4°, max 27.6° (one decimal). Our central
    # differences give 5.26 / 13.36 / 27.61, so the README's rounding is the slack. A
    # wrong cell size scales tan(slope) and is far outside these tolerances (2.5 m → mean ≈ 10°).
    s = hm.slope_deg()
    assert float(s.mean()) == pytest.approx(5.3, abs=0.1)
    assert float(np.percentile(s, 95)) == pytest.approx(13.4, abs=0.15)
    assert float(s.max()) == pytest.approx(27.6, abs=0.15)
    p = hm.provenance
    assert p.kind == "real" and p.source == str(SHOEMAKER)
    assert p.resolution_m == 5.0 and p.nodata_fraction == 0.0
    assert "real DEM" in p.describe()


def test_shoemaker_depression_is_about_60_m_deep():
    hm = read_dem(_need(SHOEMAKER))
    # README: one depression 0.6-0.7 km across and about 60 m deep: the lowest point
    # sits well inside the map, tens of metres below its surroundings.
    j, i = np.unravel_index(np.argmin(hm.heights), hm.shape)
    assert 20 < i < 236 and 20 < j < 236
    rim = np.percentile(hm.heights[max(0, j - 70) : j + 70, max(0, i - 70) : i + 70], 90)
    assert 40 < rim - hm.heights.min() < 110


@pytest.mark.parametrize(
    "path, shape, cell",
    [(LDEM4, (240, 480), 22742.52), (WAC, (426, 853), 12800.0)],
    ids=["ldem_4", "wac_gld100"],
)
def test_isis_cubes_read_as_heights_relative_to_the_lunar_sphere(path, shape, cell):
    hm = read_dem(_need(path))
    assert hm.shape == shape  # (lines, samples)
    assert hm.cell == pytest.approx(cell)  # Mapping PixelResolution
    h = hm.heights
    assert np.isfinite(h).all()
    # The Moon's relief spans about -9.1 … +10.8 km about 1737.4 km.
    assert -11_000 < h.min() < -6_000 and 8_000 < h.max() < 11_000
    assert abs(float(h.mean())) < 1_500
    assert any("subtracted the reference radius 1737400" in n for n in hm.provenance.notes)
    assert hm.provenance.kind == "real"


@pytest.mark.parametrize("path", [LDEM4, WAC], ids=["ldem_4", "wac_gld100"])
def test_isis_cubes_are_north_up_and_not_mirrored(path):
    """Known geography checks orientation: rows run north (+y), samples run east (+x)."""
    hm = read_dem(_need(path))
    ny, nx = hm.shape
    j, i = np.unravel_index(np.argmax(hm.heights), hm.shape)
    lat, lon = -90 + (j + 0.5) * 180 / ny, (i + 0.5) * 360 / nx
    # The highest point of the Moon: 5.4° N, 158.6° W (= 201.4° E).
    assert abs(lat - 5.4) < 3 and abs(lon - 201.4) < 3
    j, i = np.unravel_index(np.argmin(hm.heights), hm.shape)
    lat, lon = -90 + (j + 0.5) * 180 / ny, (i + 0.5) * 360 / nx
    # The lowest lies in the South Pole-Aitken basin, on the southern far side.
    assert -75 < lat < -45 and 160 < lon < 235


def test_the_two_global_cubes_agree():
    """Independent products (LOLA LDEM_4, LROC WAC GLD100) decoded the same way must match."""
    a = read_dem(_need(LDEM4))
    b = read_dem(_need(WAC))
    ny, nx = a.shape
    lat = -90 + (np.arange(ny) + 0.5) * 180 / ny
    lon = (np.arange(nx) + 0.5) * 360 / nx
    deg = b.cell / 1737400.0 * 180 / math.pi  # WAC degrees per pixel
    jb = np.clip(np.rint(b.ny - 0.5 - (90 - lat) / deg).astype(int), 0, b.ny - 1)
    ib = np.clip(np.rint(lon / deg - 0.5).astype(int), 0, b.nx - 1)
    bs = b.heights[np.ix_(jb, ib)]
    assert np.corrcoef(a.heights.ravel(), bs.ravel())[0, 1] > 0.97


# ========================================================================== GeoTIFF
def _write_tiff(path: Path, data: np.ndarray, scale=(2.0, 2.0, 0.0), nodata: str | None = None) -> Path:
    """A GeoTIFF written by GDAL: pixel scale + upper-left tie point (1000, 2000), GDAL_NODATA."""
    import rasterio
    from rasterio.transform import Affine

    data = data if data.ndim == 3 else data[None]
    kw = {} if scale is None else {"transform": Affine(scale[0], 0.0, 1000.0, 0.0, -scale[1], 2000.0)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)  # scale=None: no georeferencing
        with rasterio.open(path, "w", driver="GTiff", width=data.shape[2], height=data.shape[1], count=data.shape[0],
                           dtype=data.dtype, nodata=None if nodata is None else float(nodata), **kw) as ds:
            ds.write(data)
    return path


def test_geotiff_int16_with_pixel_scale_and_nodata(tmp_path):
    data = (np.arange(6 * 8, dtype=np.int16).reshape(6, 8) * 3 - 20).astype(np.int16)
    data[2, 3] = -32768
    data[4, 0] = -32768
    f = _write_tiff(tmp_path / "dem16.tif", data, scale=(2.0, 2.0, 0.0), nodata="-32768")
    hm = read_dem(f)
    assert hm.shape == (6, 8) and hm.cell == 2.0 and hm.origin == (0.0, 0.0)
    assert hm.provenance.nodata_fraction == pytest.approx(2 / 48)
    # The file's first line (north) becomes the last row (+y); columns keep their order.
    flipped = data[::-1].astype(np.float32)
    valid = flipped != -32768
    np.testing.assert_array_equal(hm.heights[valid], flipped[valid])
    # Nearest fill: each hole takes a 4-neighbour's value (ties go either way).
    hole = hm.heights[6 - 1 - 2, 3]
    assert hole in {data[1, 3], data[3, 3], data[2, 2], data[2, 4]}
    assert any("filled 2 no-data cells" in n for n in hm.provenance.notes)


def test_geotiff_float32_nodata_tag_and_nan(tmp_path):
    data = np.linspace(100.0, 200.0, 7 * 9, dtype=np.float32).reshape(7, 9)
    data[0, 0] = -9999.0
    data[3, 4] = np.nan
    f = _write_tiff(tmp_path / "demf.tif", data, scale=(0.5, 0.5, 0.0), nodata="-9999")
    hm = read_dem(f)
    assert hm.cell == 0.5
    assert hm.provenance.nodata_fraction == pytest.approx(2 / 63)
    assert np.isfinite(hm.heights).all()
    assert 100.0 <= hm.heights.min() and hm.heights.max() <= 200.0
    with pytest.raises(DemError, match="pass fill="):
        read_dem(f, fill=None)


def test_geotiff_without_pixel_scale_needs_cell_m(tmp_path):
    f = _write_tiff(tmp_path / "plain.tif", np.zeros((4, 4), np.float32), scale=None)
    with pytest.raises(DemError, match="cell_m") as e:
        read_dem(f)
    assert str(f) in str(e.value)
    hm = read_dem(f, cell_m=3.0)
    assert hm.cell == 3.0


def test_geotiff_multiband_needs_a_band(tmp_path):
    data = np.stack([np.full((5, 5), 1.0, np.float32), np.full((5, 5), 2.0, np.float32)])
    f = _write_tiff(tmp_path / "rgb.tif", data, scale=(1.0, 1.0, 0.0))
    with pytest.raises(DemError, match="band=0") as e:
        read_dem(f)
    assert str(f) in str(e.value)
    assert float(read_dem(f, band=1).heights.mean()) == 2.0


# ============================================================================= PDS3
def _pds_label(lines: int, samples: int, sample_type: str, bits: int, extra: str = "", pointer: str = '"{data}"',
               header: str = "", proj: str = 'MAP_SCALE = 0.118 <KM/PIXEL>', data: str = "X.IMG") -> str:
    text = (
        "PDS_VERSION_ID = PDS3\r\n"
        "/* a comment */\r\n"
        f"RECORD_TYPE = FIXED_LENGTH\r\nRECORD_BYTES = {samples * bits // 8}\r\nFILE_RECORDS = {lines}\r\n"
        f"{header}"
        f"^IMAGE = {pointer.format(data=data)}\r\n"
        "OBJECT = IMAGE\r\n"
        '  DESCRIPTION = "a multi-line\r\n    description"\r\n'
        f"  LINES = {lines}\r\n  LINE_SAMPLES = {samples}\r\n"
        f"  SAMPLE_TYPE = {sample_type}\r\n  SAMPLE_BITS = {bits}\r\n"
        f"{extra}"
        "END_OBJECT = IMAGE\r\n"
        "OBJECT = IMAGE_MAP_PROJECTION\r\n"
        "  A_AXIS_RADIUS = 1737.4 <KM>\r\n"
        f"  {proj}\r\n"
        "  MAP_PROJECTION_TYPE = \"SIMPLE CYLINDRICAL\"\r\n"
        "END_OBJECT = IMAGE_MAP_PROJECTION\r\n"
        "END\r\n"
    )
    return text


def test_pds3_msb_integer_with_scaling_offset_and_missing(tmp_path):
    raw = (np.arange(5 * 6).reshape(5, 6) * 10 - 100).astype(">i2")
    raw[1, 2] = -32768
    (tmp_path / "dem.img").write_bytes(raw.tobytes())
    extra = "  UNIT = METER\r\n  SCALING_FACTOR = 0.5\r\n  OFFSET = 100.0\r\n  MISSING_CONSTANT = -32768\r\n"
    # Upper-case detached label beside a lower-case image: found case-insensitively.
    (tmp_path / "DEM.LBL").write_text(_pds_label(5, 6, "MSB_INTEGER", 16, extra, data="DEM.IMG"))
    hm = read_dem(tmp_path / "dem.img")
    assert hm.shape == (5, 6)
    assert hm.cell == pytest.approx(118.0)  # 0.118 km/pixel
    expect = (raw.astype(np.float64) * 0.5 + 100.0)[::-1]
    valid = raw[::-1] != -32768
    np.testing.assert_allclose(hm.heights[valid], expect[valid])
    assert hm.provenance.nodata_fraction == pytest.approx(1 / 30)
    assert hm.provenance.kind == "real" and hm.provenance.resolution_m == pytest.approx(118.0)
    # The label can be given instead of the image.
    np.testing.assert_array_equal(read_dem(tmp_path / "DEM.LBL").heights, hm.heights)


def test_pds3_lola_style_radius_offset_is_subtracted(tmp_path):
    raw = np.array([[-100, 0, 100], [200, 300, 400], [5, 6, 7]], dtype="<i2")
    (tmp_path / "LDEM_T.IMG").write_bytes(raw.tobytes())
    extra = "  UNIT = METER\r\n  SCALING_FACTOR = 0.5\r\n  OFFSET = 1737400.\r\n"
    (tmp_path / "LDEM_T.LBL").write_text(
        _pds_label(3, 3, "LSB_INTEGER", 16, extra, data="LDEM_T.IMG", proj="MAP_RESOLUTION = 16 <PIX/DEG>")
    )
    hm = read_dem(tmp_path / "LDEM_T.IMG")
    np.testing.assert_array_equal(hm.heights, (raw * 0.5)[::-1].astype(np.float32))
    assert hm.cell == pytest.approx(2 * math.pi * 1737400 / 360 / 16)  # ≈ 1895 m
    assert any("subtracted the reference radius" in n for n in hm.provenance.notes)


def test_pds3_pc_real_km_with_radix_missing_constant(tmp_path):
    # SLDEM2015-like: float32 km, OFFSET = radius in km, ISIS-style NULL bit pattern.
    raw = np.array([[0.1, 0.2, 0.3, 0.4], [-1.0, -2.0, 1.5, 2.5], [0.0, 0.0, 0.0, 0.0]], dtype="<f4")
    null = np.array([0xFF7FFFFB], "<u4").view("<f4")[0]
    raw[2, 1] = null
    (tmp_path / "tile.img").write_bytes(raw.tobytes())
    extra = "  UNIT = KILOMETER\r\n  SCALING_FACTOR = 1\r\n  OFFSET = 1737.4\r\n  MISSING_CONSTANT = 16#FF7FFFFB#\r\n"
    proj = "MAP_SCALE = 59.2 <METERS/PIXEL>"
    (tmp_path / "tile.lbl").write_text(_pds_label(3, 4, "PC_REAL", 32, extra, data="tile.img", proj=proj))
    hm = read_dem(tmp_path / "tile.img")
    assert hm.cell == pytest.approx(59.2)
    assert hm.provenance.nodata_fraction == pytest.approx(1 / 12)
    np.testing.assert_allclose(hm.heights[-1], raw[0].astype(np.float64) * 1000.0, rtol=1e-6)
    np.testing.assert_allclose(hm.heights[1], [-1000.0, -2000.0, 1500.0, 2500.0], rtol=1e-6)


def test_pds3_attached_label_with_record_pointer(tmp_path):
    rec = 32
    raw = np.arange(4 * 16, dtype=">u2").reshape(4, 16)  # 16 samples × 2 B = 32 B = one record
    label = (
        "PDS_VERSION_ID = PDS3\r\nRECORD_TYPE = FIXED_LENGTH\r\n"
        f"RECORD_BYTES = {rec}\r\nLABEL_RECORDS = 20\r\n^IMAGE = 21\r\n"
        "OBJECT = IMAGE\r\n LINES = 4\r\n LINE_SAMPLES = 16\r\n"
        " SAMPLE_TYPE = MSB_UNSIGNED_INTEGER\r\n SAMPLE_BITS = 16\r\nEND_OBJECT\r\n"
        "OBJECT = IMAGE_MAP_PROJECTION\r\n MAP_SCALE = 0.005\r\nEND_OBJECT\r\nEND\r\n"
    ).encode()
    assert len(label) <= 20 * rec
    f = tmp_path / "attached.img"
    f.write_bytes(label.ljust(20 * rec, b" ") + raw.tobytes())
    hm = read_dem(f)
    np.testing.assert_array_equal(hm.heights, raw[::-1].astype(np.float32))
    assert hm.cell == pytest.approx(5.0)  # MAP_SCALE without a unit is km/pixel (PDS3)
    assert any("record 21" in n for n in hm.provenance.notes)


def test_pds3_detached_label_with_file_and_record_or_byte_pointer(tmp_path):
    raw = np.arange(3 * 4, dtype="<f4").reshape(3, 4) + 10
    head = b"\xAA" * 32  # two 16-byte records of junk before the image
    (tmp_path / "P.IMG").write_bytes(head + raw.tobytes())
    for pointer in ('("{data}", 3)', '("{data}", 33 <BYTES>)'):
        (tmp_path / "P.LBL").write_text(_pds_label(3, 4, "PC_REAL", 32, pointer=pointer, data="P.IMG"))
        hm = read_dem(tmp_path / "P.IMG")
        np.testing.assert_array_equal(hm.heights, raw[::-1])


# ============================================================================= ISIS3
def _write_cube(path: Path, data: np.ndarray, *, isis_type: str, dtype: str, tile: tuple[int, int] | None,
                base: float = 0.0, mult: float = 1.0, bands: int = 1, mapping: str | None = None,
                history_at: int | None = None, truncate: int = 0) -> Path:
    """A minimal ISIS3 cube: attached label, then Tile or BandSequential pixels."""
    lines, samples = data.shape[-2:]
    start = 4096
    if tile:
        ts, tl = tile
        ntc, ntr = -(-samples // ts), -(-lines // tl)
        stack = data.reshape(bands, lines, samples)
        body = b""
        for b in range(bands):
            padded = np.zeros((ntr * tl, ntc * ts), dtype=dtype)
            padded[:lines, :samples] = stack[b]
            tiles = padded.reshape(ntr, tl, ntc, ts).transpose(0, 2, 1, 3)
            body += np.ascontiguousarray(tiles).astype(dtype).tobytes()
        layout = f"    Format      = Tile\n    TileSamples = {ts}\n    TileLines   = {tl}\n"
    else:
        body = data.astype(dtype).tobytes()
        layout = "    Format      = BandSequential\n"
    mapping = mapping or (
        "  Group = Mapping\n    ProjectionName = Equirectangular\n    EquatorialRadius = 1737400.0 <meters>\n"
        "    PixelResolution = 10.0 <meters/pixel>\n  End_Group\n"
    )
    hist = history_at if history_at is not None else start + len(body) + 1
    order = "Msb" if dtype.startswith(">") else "Lsb"
    label = (
        "Object = IsisCube\n  Object = Core\n"
        f"    StartByte   = {start + 1}\n{layout}"
        f"    Group = Dimensions\n      Samples = {samples}\n      Lines   = {lines}\n      Bands   = {bands}\n    End_Group\n"
        f"    Group = Pixels\n      Type       = {isis_type}\n      ByteOrder  = {order}\n"
        f"      Base       = {base}\n      Multiplier = {mult}\n    End_Group\n"
        f"  End_Object\n{mapping}End_Object\n"
        f"Object = Label\n  Bytes = {start}\nEnd_Object\n"
        f"Object = History\n  Name      = IsisCube\n  StartByte = {hist}\n  Bytes     = 10\nEnd_Object\nEnd\n"
    ).encode()
    blob = label.ljust(start, b"\0") + body + b"history..."
    path.write_bytes(blob[: len(blob) - truncate] if truncate else blob)
    return path


def test_isis_tiled_cube_with_padded_edge_tiles_and_special_pixels(tmp_path):
    # 7 lines × 10 samples in 4 × 3 tiles: 3 tile columns and 3 tile rows, the last of
    # each padded; a reader that ignores the padding scrambles the image.
    data = (np.arange(70).reshape(7, 10) * 3).astype(np.float32)
    null = np.array([0xFF7FFFFB], "<u4").view("<f4")[0]
    data[6, 9] = null
    f = _write_cube(tmp_path / "t.cub", data, isis_type="Real", dtype="<f4", tile=(4, 3))
    hm = read_dem(f)
    assert hm.shape == (7, 10) and hm.cell == 10.0
    expect = data[::-1].astype(np.float64)
    valid = expect != null
    np.testing.assert_array_equal(hm.heights[valid], expect[valid])
    assert hm.provenance.nodata_fraction == pytest.approx(1 / 70)
    assert hm.heights[0, 9] == data[6, 8] or hm.heights[0, 9] == data[5, 9]  # nearest fill


def test_isis_signedword_radius_cube_msb_bandsequential(tmp_path):
    dn = np.array([[-2000, 0, 2000], [100, -32768, 300], [-32766, 5, 6]], dtype=np.int16)  # NULL and LIS
    f = _write_cube(tmp_path / "r.cub", dn, isis_type="SignedWord", dtype=">i2", tile=None, base=1737400.0, mult=0.5,
                    mapping="  Group = Mapping\n    EquatorialRadius = 1737400.0 <meters>\n"
                            "    Scale = 4.0 <pixels/degree>\n  End_Group\n")
    hm = read_dem(f, fill="interpolate")
    assert hm.cell == pytest.approx(2 * math.pi * 1737400 / 360 / 4)
    assert hm.provenance.nodata_fraction == pytest.approx(2 / 9)
    assert hm.heights[2, 0] == -1000.0 and hm.heights[2, 2] == 1000.0  # 0.5 × DN, north row last
    assert any("subtracted the reference radius" in n for n in hm.provenance.notes)


def test_isis_multiband_needs_a_band(tmp_path):
    data = np.stack([np.full((4, 5), 7, np.int16), np.full((4, 5), 9, np.int16)])
    f = _write_cube(tmp_path / "m.cub", data, isis_type="SignedWord", dtype="<i2", tile=(2, 3), bands=2)
    with pytest.raises(DemError, match="band=") as e:
        read_dem(f)
    assert str(f) in str(e.value)
    assert float(read_dem(f, band=1).heights.mean()) == 9.0


# ============================================================================== .npy
def test_save_npy_round_trip_is_identical(tmp_path):
    rng = np.random.default_rng(3)
    prov = Provenance("procedural", kind="procedural", seed=7, notes=("craters",), counts={"craters": 3})
    hm = HeightMap(rng.normal(size=(9, 11)).astype(np.float32), 0.25, (-1.5, 2.0), prov)
    out = save_npy(hm, tmp_path / "sub" / "map")
    assert out == tmp_path / "sub" / "map.npy" and (tmp_path / "sub" / "map.json").is_file()
    assert not list((tmp_path / "sub").glob("*.part"))
    back = read_dem(out)
    np.testing.assert_array_equal(back.heights, hm.heights)
    assert back.cell == hm.cell and back.origin == hm.origin
    # Procedural terrain stays labelled procedural: never presented as real data.
    assert back.provenance.kind == "procedural" and back.provenance.seed == 7
    assert back.provenance.counts == {"craters": 3} and back.provenance.notes[0] == "craters"
    assert back.provenance.source == str(out)


def test_npy_with_yaml_sidecar_nodata_and_km(tmp_path):
    a = np.arange(16, dtype=np.float64).reshape(4, 4)
    a[1, 1] = -1.0
    np.save(tmp_path / "k.npy", a)
    (tmp_path / "k.yaml").write_text("cell_m: 2.5\norigin: [10, 20]\nunits: km\nnodata: -1\nsource: somewhere\n")
    hm = read_dem(tmp_path / "k.npy")
    assert hm.cell == 2.5 and hm.origin == (10.0, 20.0)
    assert hm.heights[0, 3] == 3000.0  # no flip for .npy: already the HeightMap convention
    assert hm.provenance.nodata_fraction == pytest.approx(1 / 16)
    assert hm.provenance.kind == "real"


# =============================================================================== fill
def test_interpolate_fill_recovers_a_plane_and_nearest_copies_a_neighbour(tmp_path):
    yy, xx = np.mgrid[0:20, 0:24]
    plane = (2.0 * xx + 3.0 * yy + 5.0).astype(np.float32)
    holey = plane.copy()
    holey[6:12, 8:15] = np.nan  # an interior hole
    np.save(tmp_path / "p.npy", holey)
    (tmp_path / "p.json").write_text(json.dumps({"cell_m": 1.0}))
    hm = read_dem(tmp_path / "p.npy", fill="interpolate")
    np.testing.assert_allclose(hm.heights, plane, atol=1e-3)
    assert hm.provenance.nodata_fraction == pytest.approx(42 / 480)
    near = read_dem(tmp_path / "p.npy", fill="nearest")
    assert np.isfinite(near.heights).all()
    assert set(np.unique(near.heights[6:12, 8:15])) <= set(np.unique(plane))


def test_interpolate_fill_handles_many_holes_and_edges(tmp_path, monkeypatch):
    import lunar_env.dem as dem

    yy, xx = np.mgrid[0:30, 0:40]
    plane = (0.5 * xx - 1.5 * yy).astype(np.float32)
    holey = plane.copy()
    holey[5:20, 5:25] = np.nan  # a large hole (solved on its own box) ...
    holey[2, 30] = holey[25, 35] = holey[27, 3] = np.nan  # ... single cells (solved together)
    holey[0:4, 0:3] = np.nan  # and one on the map's corner (zero-gradient edges)
    np.save(tmp_path / "h.npy", holey)
    (tmp_path / "h.json").write_text(json.dumps({"cell_m": 2.0}))
    monkeypatch.setattr(dem, "_SMALL_HOLE", 10)
    hm = read_dem(tmp_path / "h.npy", fill="interpolate")
    interior = np.isnan(holey)
    interior[0:4, 0:3] = False
    np.testing.assert_allclose(hm.heights[interior], plane[interior], atol=1e-3)
    corner = hm.heights[0:4, 0:3]  # maximum principle: within the range of its rim
    assert plane.min() <= corner.min() and corner.max() <= plane.max()
    monkeypatch.setattr(dem, "_HOLE_MAX", 100)
    _assert_refused(tmp_path / "h.npy", "fill='nearest'", fill="interpolate")


# ========================================================================= bad input
def _assert_refused(path: Path, match: str, **kw) -> DemError:
    with pytest.raises(DemError, match=match) as e:
        read_dem(path, **kw)
    assert str(path) in str(e.value) or path.name in str(e.value), str(e.value)
    assert isinstance(e.value, TerrainError)
    return e.value


def test_missing_file(tmp_path):
    _assert_refused(tmp_path / "nope.tif", "not found")


def test_unreadable_file(tmp_path):
    _assert_refused(tmp_path, "folder")
    f = _write_tiff(tmp_path / "locked.tif", np.zeros((4, 4), np.float32))
    f.chmod(0)
    try:
        if os.access(f, os.R_OK):
            pytest.skip("running as a user who can read any file (root)")
        _assert_refused(f, "cannot be read")
    finally:
        f.chmod(0o644)


def test_empty_and_unknown_files(tmp_path):
    (tmp_path / "e.tif").write_bytes(b"")
    _assert_refused(tmp_path / "e.tif", "empty")
    (tmp_path / "x.dat").write_bytes(b"hello world")
    _assert_refused(tmp_path / "x.dat", "unknown DEM format")
    (tmp_path / "h.tif").write_bytes(b"<!DOCTYPE html><html>404</html>")
    _assert_refused(tmp_path / "h.tif", "web page")
    (tmp_path / "n.cub").write_bytes(b"\0" * 100)
    _assert_refused(tmp_path / "n.cub", "not an ISIS3 cube")


def test_truncated_files(tmp_path):
    raw = np.zeros((10, 10), ">i2")
    (tmp_path / "t.img").write_bytes(raw.tobytes()[:150])
    (tmp_path / "t.lbl").write_text(_pds_label(10, 10, "MSB_INTEGER", 16, data="t.img"))
    _assert_refused(tmp_path / "t.img", "truncated")

    f = _write_cube(tmp_path / "t.cub", np.zeros((6, 6), np.int16), isis_type="SignedWord", dtype="<i2",
                    tile=(4, 4), truncate=40)
    _assert_refused(f, "truncated")

    big = _write_tiff(tmp_path / "t.tif", np.ones((64, 64), np.float32))
    big.write_bytes(big.read_bytes()[:5000])
    _assert_refused(big, "truncated")
    big.write_bytes(b"II*\x00garbage!")
    _assert_refused(big, "corrupt")

    np.save(tmp_path / "t.npy", np.ones((50, 50), np.float32))
    (tmp_path / "t.json").write_text('{"cell_m": 1}')
    (tmp_path / "t.npy").write_bytes((tmp_path / "t.npy").read_bytes()[:3000])
    _assert_refused(tmp_path / "t.npy", "truncated")


def test_label_sizes_that_do_not_match_the_data(tmp_path):
    (tmp_path / "s.img").write_bytes(np.zeros((20, 20), "<i2").tobytes())
    (tmp_path / "s.lbl").write_text(_pds_label(10, 10, "LSB_INTEGER", 16, data="s.img"))
    _assert_refused(tmp_path / "s.img", "sizes do not match")

    f = _write_cube(tmp_path / "s.cub", np.zeros((8, 8), np.int16), isis_type="SignedWord", dtype="<i2",
                    tile=None, history_at=4096 + 20)
    _assert_refused(f, "sizes do not match")


def test_unknown_sample_types(tmp_path):
    (tmp_path / "u.img").write_bytes(np.zeros((4, 4), "<f4").tobytes())
    (tmp_path / "u.lbl").write_text(_pds_label(4, 4, "VAX_REAL", 32, data="u.img"))
    _assert_refused(tmp_path / "u.img", "unknown SAMPLE_TYPE")
    (tmp_path / "u.lbl").write_text(_pds_label(4, 4, "PC_REAL", 16, data="u.img"))
    _assert_refused(tmp_path / "u.img", "unknown sample type")

    f = _write_cube(tmp_path / "u.cub", np.zeros((4, 4), np.int16), isis_type="Complex", dtype="<i2", tile=None)
    _assert_refused(f, "unknown pixel Type")

    np.save(tmp_path / "c.npy", np.zeros((4, 4), np.complex64))
    (tmp_path / "c.json").write_text('{"cell_m": 1}')
    _assert_refused(tmp_path / "c.npy", "unknown sample type")


def test_all_nodata(tmp_path):
    f = _write_tiff(tmp_path / "void.tif", np.full((5, 5), -32768, np.int16), nodata="-32768")
    _assert_refused(f, "no-data")


def test_nan_or_inf_after_scaling(tmp_path):
    raw = np.full((4, 4), 30000, ">i2")
    (tmp_path / "o.img").write_bytes(raw.tobytes())
    (tmp_path / "o.lbl").write_text(_pds_label(4, 4, "MSB_INTEGER", 16, "  SCALING_FACTOR = 1.0E+36\r\n", data="o.img"))
    _assert_refused(tmp_path / "o.img", "after scaling")  # 3e40 overflows float32

    data = np.ones((4, 4), np.float32)
    data[1, 1] = np.inf
    _assert_refused(_write_tiff(tmp_path / "inf.tif", data), "after scaling")


def test_not_2d(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros(10, np.float32))
    (tmp_path / "v.json").write_text('{"cell_m": 1}')
    _assert_refused(tmp_path / "v.npy", "2-D")
    np.save(tmp_path / "b.npy", np.zeros((2, 4, 4), np.float32))
    (tmp_path / "b.json").write_text('{"cell_m": 1}')
    _assert_refused(tmp_path / "b.npy", "band=")
    assert read_dem(tmp_path / "b.npy", band=1).shape == (4, 4)


def test_too_small(tmp_path):
    _assert_refused(_write_tiff(tmp_path / "thin.tif", np.zeros((1, 5), np.float32)), "at least 2 × 2")


def test_over_the_memory_budget(tmp_path):
    f = _write_tiff(tmp_path / "m.tif", np.zeros((64, 64), np.float32))
    err = _assert_refused(f, "memory budget", memory_budget_mb=0.001)
    assert "memory_budget_mb" in str(err)


def test_fill_none_refuses_nodata_and_bad_fill_name(tmp_path):
    a = np.ones((4, 4), np.float32)
    a[0, 0] = np.nan
    np.save(tmp_path / "f.npy", a)
    (tmp_path / "f.json").write_text('{"cell_m": 1}')
    _assert_refused(tmp_path / "f.npy", "fill='nearest'", fill=None)
    _assert_refused(tmp_path / "f.npy", "unknown fill", fill="cubic")


def test_missing_label_and_sidecar_problems(tmp_path):
    (tmp_path / "lonely.img").write_bytes(b"\x01\x02" * 50)
    _assert_refused(tmp_path / "lonely.img", "no detached label")
    np.save(tmp_path / "ns.npy", np.zeros((3, 3), np.float32))
    _assert_refused(tmp_path / "ns.npy", "sidecar")
    (tmp_path / "ns.json").write_text('{"cell_m": 1, "colour": "red"}')
    with pytest.raises(DemError, match="unknown sidecar key"):
        read_dem(tmp_path / "ns.npy")
    (tmp_path / "ns.json").write_text('{"origin": [0, 0]}')
    with pytest.raises(DemError, match="no cell_m"):
        read_dem(tmp_path / "ns.npy")


def test_corrupt_label(tmp_path):
    (tmp_path / "c.img").write_bytes(np.zeros((4, 4), "<i2").tobytes())
    (tmp_path / "c.lbl").write_text("PDS_VERSION_ID = PDS3\nOBJECT = IMAGE\n LINES = (4\n")
    _assert_refused(tmp_path / "c.lbl", "cannot parse")  # the label is what is wrong
    with pytest.raises(DemError, match="c.lbl: cannot parse"):
        read_dem(tmp_path / "c.img")


# ============================================================================== fetch
def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("LUNAR_DEMO_DATA", str(tmp_path / "data"))
    assert cache_dir() == tmp_path / "data" / "dem"
    monkeypatch.delenv("LUNAR_DEMO_DATA")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "lunar-demo" / "dem"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert cache_dir() == Path.home() / ".local" / "share" / "lunar-demo" / "dem"


def test_fetch_file_url_caches_and_does_not_download_again(monkeypatch, tmp_path):
    monkeypatch.setenv("LUNAR_DEMO_DATA", str(tmp_path / "data"))
    (tmp_path / "src").mkdir()
    src = _write_tiff(tmp_path / "src" / "tile.tif", np.ones((4, 4), np.float32))
    got = fetch(src.as_uri())
    assert got == tmp_path / "data" / "dem" / "tile.tif"
    assert got.read_bytes() == src.read_bytes()
    assert not list(got.parent.glob("*.part"))
    umask = os.umask(0)
    os.umask(umask)
    assert got.stat().st_mode & 0o777 == 0o666 & ~umask  # like any new file, not mkstemp's 0600
    src.unlink()  # a second call must not touch the source
    assert fetch(src.as_uri()) == got
    assert read_dem(got).cell == 2.0
    with pytest.raises(DemError, match="download failed"):
        fetch(src.as_uri(), force=True)
    assert got.is_file() and not list(got.parent.glob("*.part"))


def test_fetch_pds_image_brings_its_label(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "G.IMG").write_bytes(np.arange(9, dtype="<i2").tobytes())
    (src / "G.LBL").write_text(_pds_label(3, 3, "LSB_INTEGER", 16, data="G.IMG"))
    cache = tmp_path / "cache"
    got = fetch((src / "G.IMG").as_uri(), cache)
    assert got == cache / "G.IMG" and (cache / "G.LBL").is_file()
    assert read_dem(got).shape == (3, 3)


def test_fetch_refuses_missing_files_and_folders(tmp_path):
    with pytest.raises(DemError, match="download failed") as e:
        fetch((tmp_path / "absent.tif").as_uri(), tmp_path / "c")
    assert "absent.tif" in str(e.value)
    assert not (tmp_path / "c" / "absent.tif").exists() and not list((tmp_path / "c").glob("*.part"))
    with pytest.raises(DemError, match="folder"):
        fetch(KNOWN_DEMS["sldem2015_512ppd_tiles"], tmp_path / "c")


def test_known_dems_list_the_public_urls():
    urls = set(KNOWN_DEMS.values())
    assert "https://pgda.gsfc.nasa.gov/data/LOLA_5mpp/Shoemaker/Shoemaker_final_adj_5mpp_surf.tif" in urls
    assert "https://imbrium.mit.edu/DATA/LOLA_GDR/CYLINDRICAL/IMG/LDEM_16.IMG" in urls
    assert any("sldem2015/tiles/float_img" in u for u in urls)


# ====================================================================== hostile labels and cells
def test_pds3_pointer_outside_the_label_folder_is_refused(tmp_path):
    """A downloaded label must not make the reader open any file it names (issue 12, Security 4)."""
    secret = tmp_path / "secret.IMG"
    secret.write_bytes(np.arange(9, dtype="<i2").tobytes())
    tiles = tmp_path / "a" / "b" / "tiles"
    tiles.mkdir(parents=True)
    for pointer in ('"../../../secret.IMG"', f'"{secret}"', '("../../../secret.IMG", 1)'):
        (tiles / "T.LBL").write_text(_pds_label(3, 3, "LSB_INTEGER", 16, pointer=pointer))
        with pytest.raises(DemError, match="outside the label's folder"):
            read_dem(tiles / "T.LBL")
    # ../../../etc/passwd through the CLI: exit 2 with the DEM error, no traceback.
    (tiles / "T.LBL").write_text(_pds_label(3, 3, "LSB_INTEGER", 16, pointer='"../../../../../../../../etc/passwd"'))
    from typer.testing import CliRunner

    from lunar_demo.app.cli import app

    res = CliRunner().invoke(app, ["terrain", "--dem", str(tiles / "T.LBL")])
    assert isinstance(res.exception, DemError) and "outside the label's folder" in str(res.exception)
    # Beside the label, and below its folder, are read.
    (tiles / "sub").mkdir()
    (tiles / "sub" / "X.IMG").write_bytes(np.arange(9, dtype="<i2").tobytes())
    (tiles / "T.LBL").write_text(_pds_label(3, 3, "LSB_INTEGER", 16, data="sub/X.IMG"))
    assert read_dem(tiles / "T.LBL").shape == (3, 3)


@pytest.mark.parametrize("cell", [1e-9, 1e9])
def test_absurd_cell_sizes_are_refused(tmp_path, cell):
    """Issue 12, Reliability 5: `terrain --dem` with a cell of 1e-9 m or 1e9 m exits 2."""
    import subprocess
    import sys

    f = tmp_path / "dem.npy"
    np.save(f, np.zeros((4, 4), np.float32))
    (tmp_path / "dem.json").write_text(json.dumps({"cell_m": cell}))
    with pytest.raises(DemError, match="1 mm to 100 km"):
        read_dem(f)
    with pytest.raises(DemError, match="1 mm to 100 km"):
        read_dem(SHOEMAKER if SHOEMAKER.is_file() else f, cell_m=cell)
    r = subprocess.run([sys.executable, "-c", "from lunar_demo.app.cli import main; main()", "terrain", "--dem", str(f)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "1 mm to 100 km" in r.stderr and "Traceback" not in r.stderr


# ====================================================================== the GDAL port's exactness
# sha256 of the float32 heights today's reader (before the port to rasterio) gave for the
# shared DEMs: the port must reproduce them bit for bit.
_GOLDEN = {
    SHOEMAKER: "d3e1ba5a050914b09989385637d5432674872af4f4a03c51bb126764c8ac66fd",
    LDEM4: "4f6974e14fbc4e805d4d659714c89ffe8da896ea15be6c67e32d79f87658e001",
    WAC: "df3ef1a922a1f14c5a4a30d49c1ee5ae45c5c6c7e80be94e553754a0a59f75da",
}


@pytest.mark.parametrize("path", list(_GOLDEN), ids=["shoemaker", "ldem_4", "wac_gld100"])
def test_shared_dems_are_exactly_gdal_plus_the_documented_rules(path):
    """Heights = GDAL's raw × scale + offset (float64), − the radius for radius files, as float32, rows
    flipped; and identical, byte for byte, to what the hand-written reader gave before the port."""
    import hashlib

    import rasterio

    hm = read_dem(_need(path))
    with rasterio.open(path) as ds:
        raw, scale, offset, nodata = ds.read(1), ds.scales[0], ds.offsets[0], ds.nodata
        cell = abs(ds.transform.a)
    assert nodata is not None and not np.isin(raw, [nodata]).any() and not np.isnan(raw).any()  # nothing to fill
    radius = 1_737_400.0 if abs(offset - 1_737_400.0) < 17_374.0 else 0.0  # ISIS Base = 1737400: radii
    expect = (raw.astype(np.float64) * scale + (offset - radius)).astype(np.float32)[::-1]
    assert hm.heights.dtype == np.float32 and np.array_equal(hm.heights, expect)
    assert float(np.abs(hm.heights.astype(np.float64) - expect).max()) == 0.0
    assert hm.cell == cell
    assert hashlib.sha256(hm.heights.tobytes()).hexdigest() == _GOLDEN[path]


def test_a_tiff_bottom_up_transform_is_not_flipped(tmp_path):
    import rasterio
    from rasterio.transform import Affine

    data = np.arange(12, dtype=np.float32).reshape(3, 4)
    with rasterio.open(tmp_path / "up.tif", "w", driver="GTiff", width=4, height=3, count=1, dtype="float32",
                       transform=Affine(2.0, 0, 0, 0, 2.0, 0)) as ds:
        ds.write(data, 1)
    hm = read_dem(tmp_path / "up.tif")
    np.testing.assert_array_equal(hm.heights, data)
    assert hm.cell == 2.0


def test_sidecar_files_beside_a_dem_change_nothing(tmp_path):
    """GDAL's PAM .aux.xml could rescale a GeoTIFF; the reader runs GDAL with PAM and sibling scans off."""
    f = _write_tiff(tmp_path / "d.tif", np.full((4, 4), 3.0, np.float32))
    (tmp_path / "d.tif.aux.xml").write_text(
        '<PAMDataset><PAMRasterBand band="1"><Offset>1000</Offset><Scale>10</Scale></PAMRasterBand></PAMDataset>')
    assert float(read_dem(f).heights.mean()) == 3.0


def test_label_files_are_checked_before_gdal_opens_them(tmp_path):
    (tmp_path / "X.IMG").write_bytes(np.zeros(9, "<i2").tobytes())
    header = '^IMAGE_HEADER = "../../etc/passwd"\r\n'
    (tmp_path / "X.LBL").write_text(_pds_label(3, 3, "LSB_INTEGER", 16, header=header))
    _assert_refused(tmp_path / "X.LBL", "outside the label's folder")
    cube = _write_cube(tmp_path / "d.cub", np.zeros((4, 4), np.int16), isis_type="SignedWord", dtype="<i2", tile=None)
    cube.write_bytes(cube.read_bytes().replace(b"    StartByte   = 4097\n", b'    ^Core = "../x.cub"\n', 1))
    _assert_refused(cube, "detached ISIS3 label")


def test_fetch_checks_the_sha256_and_refetches_a_bad_cached_copy(tmp_path):
    import hashlib

    src = _write_tiff(tmp_path / "tile.tif", np.ones((4, 4), np.float32))
    good = hashlib.sha256(src.read_bytes()).hexdigest()
    cache = tmp_path / "cache"
    with pytest.raises(DemError, match="does not match its SHA-256"):
        fetch(src.as_uri(), cache, sha256="0" * 64)
    assert not list(cache.iterdir())  # nothing half-written or unverified is kept
    got = fetch(src.as_uri(), cache, sha256=good)
    got.write_bytes(b"corrupted")  # a damaged cache entry is noticed and downloaded again
    assert fetch(src.as_uri(), cache, sha256=good).read_bytes() == src.read_bytes()
