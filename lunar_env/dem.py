"""Real lunar DEMs: GeoTIFF, PDS3 ``.IMG`` + ``.LBL``, ISIS3 ``.cub`` (read by GDAL), ``.npy`` + sidecar.

Every reader returns a :class:`~lunar_env.terrain.HeightMap` (float32 metres, cell size
in metres) with ``kind="real"`` provenance: the file, the native resolution and what was
done on the way. GDAL (rasterio) parses labels and tags and decodes pixels; this module
owns the rules below and the checks GDAL does not make (it reads a truncated PDS3 image
as zeros, a VAX float as IEEE, and follows a label's ``^IMAGE`` anywhere).

* **Orientation.** Map rasters store the northern / top line first; a HeightMap's row
  ``j`` runs along +y, so raster rows are flipped (+x east = samples, +y north = lines,
  not mirrored). A GeoTIFF whose transform has y growing down the rows is not flipped.
  ``.npy`` files are in the HeightMap convention and read as they are.
* **Origin.** Raster maps get origin (0, 0) at the lower-left cell centre; a file's
  projected corner goes to ``provenance.notes`` only (km-scale coordinates cost float32
  precision downstream).
* **Heights.** ``raw * scale + offset`` (GDAL's scale/offset: GDAL_METADATA,
  SCALING_FACTOR/OFFSET, Multiplier/Base) in float64, stored as float32 metres. Values
  that are planetary *radii* (offset within 1 % of the reference radius, as LOLA's
  ``OFFSET = 1737400`` or ISIS's ``Base``, or a median over half the radius) get the
  reference radius subtracted, so heights are relative to that sphere (noted).
* **No-data.** NaN always; a GeoTIFF's GDAL nodata; ISIS3 special pixels (GDAL's mask);
  for PDS3 only the label keys in ``_PDS_NODATA_KEYS`` (not GDAL's PDS defaults, which
  make a valid 0 no-data); based integers (``16#FF7FFFFB#``) are bit patterns of the
  sample type. Filled by ``fill``: nearest valid cell, or harmonic (Laplace) interpolation.
* **Units.** PDS3 ``UNIT`` (``METER``/``KILOMETER``); with none, an ``OFFSET`` equal to
  the radius in km means km (SLDEM2015), else metres (noted). ISIS3 DEMs are metres; a
  GeoTIFF is metres unless its band unit (VerticalUnitsGeoKey via GDAL) says otherwise.
* **Cell size.** GeoTIFF: the transform's pixel size in the CRS's linear unit (degrees ×
  π·R/180 for a geographic CRS, R its semi-major axis); PDS3 ``MAP_SCALE`` (km/px unless
  its unit says m) or ``MAP_RESOLUTION`` (px/deg, with ``A_AXIS_RADIUS``); ISIS3
  ``PixelResolution`` or ``Scale`` (px/deg, with ``EquatorialRadius``): the true scale
  at the equator only, for a global cylindrical map. ``cell_m=`` overrides them; cells
  outside 1 mm – 100 km are refused.
* **Safety.** Before GDAL opens a PDS3/ISIS3 label, every file it names (``^POINTER``s,
  ``FILE_NAME``) must lie beside it or below its folder; detached ISIS3 labels (``^Core``)
  are refused. GDAL runs with PAM and sibling scans off: no ``.aux.xml``, ``.ovr`` or
  world file beside a DEM changes what is read.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from .dem_fetch import KNOWN_DEMS, cache_dir, fetch
from .dem_fill import fill_harmonic, fill_nearest
from .terrain import HeightMap, Provenance, TerrainError, check_memory

__all__ = ["DemError", "KNOWN_DEMS", "LUNAR_RADIUS_M", "cache_dir", "fetch", "read_dem", "save_npy"]


class DemError(TerrainError):
    """A DEM file cannot be read or used; the message names the file, the problem and the fix."""


LUNAR_RADIUS_M = 1_737_400.0  # IAU mean lunar radius, the reference sphere of LOLA products [m]
Fill = Literal["nearest", "interpolate"]
# Cell sizes read [m]: finer than 1 mm is no terrain model, and coarser than 100 km is
# fewer than ~110 cells around the Moon (global LOLA/WAC products at 1-4 px/deg are
# 8-30 km, and stay readable). Outside it the georeferencing is wrong.
CELL_RANGE_M = (1e-3, 1e5)
# Largest single hole fill="interpolate" solves: a sparse direct solve of 250k unknowns
# takes about 4 s and ~0.5 GB; 1M takes ~18 s and 2.3 GB.
_HOLE_MAX = 250_000
_SMALL_HOLE = 2_000  # [cells] holes up to this size share one sparse solve


def read_dem(path: str | os.PathLike[str], *, fill: Fill | None = "nearest", memory_budget_mb: float = 512.0,
             cell_m: float | None = None, band: int | None = None) -> HeightMap:
    """Read a real DEM file into a height map.

    The format comes from the magic bytes, then the extension: ``.tif``/``.tiff``
    GeoTIFF; ``.img`` PDS3 image (attached label, or a detached ``.lbl`` beside it, any
    case); ``.lbl`` PDS3 label; ``.cub`` ISIS3 cube; ``.npy`` + ``.json``/``.yaml`` sidecar.

    Args:
        path: the DEM file.
        fill: no-data filling: ``"nearest"`` valid cell, ``"interpolate"`` (harmonic,
            from the hole's rim), or ``None`` to refuse a map with any no-data.
        memory_budget_mb: refuse a grid whose float32 heights exceed this [MB].
        cell_m: cell size [m] overriding (or supplying) the file's own.
        band: band of a multi-band file (0-based); required when there are several.

    Returns:
        Float32 metres, origin (0, 0) unless a ``.npy`` sidecar gives one, provenance
        ``kind="real"`` (or the kind a ``.npy`` sidecar records).

    Raises:
        DemError: with the file, the problem and the fix, for any file this cannot
            read faithfully (see the module docstring and the checks below).
    """
    p = Path(path).expanduser()
    if fill not in ("nearest", "interpolate", None):
        raise DemError(f"{p}: unknown fill {fill!r}; use 'nearest', 'interpolate' or None")
    if cell_m is not None and not (isinstance(cell_m, (int, float)) and math.isfinite(cell_m) and cell_m > 0):
        raise DemError(f"{p}: cell_m must be a positive number of metres, got {cell_m!r}")
    if cell_m is not None:
        _check_cell(p, float(cell_m), "the cell size given")
    if band is not None and (not isinstance(band, (int, np.integer)) or band < 0):
        raise DemError(f"{p}: band must be a non-negative integer, got {band!r}")
    opts = _Options(fill, float(memory_budget_mb), cell_m, band)
    kind = _sniff(p, _read_head(p, 64 << 10))
    if kind == "npy":
        from .dem_sidecar import read_npy  # imported here: the sidecar reader uses this module's checks

        hm = read_npy(p, opts)
    else:
        hm = _finish(p, _read_raster(p, kind, opts), opts)
    _check_cell(p, hm.cell, "its cell size")
    return hm


def _check_cell(path: Path, cell: float, what: str) -> None:
    if not (math.isfinite(cell) and CELL_RANGE_M[0] <= cell <= CELL_RANGE_M[1]):
        raise DemError(
            f"{path}: {what} is {cell:g} m, outside the range this lab reads (1 mm to 100 km per cell); the file's "
            "georeferencing (pixel scale, MAP_SCALE or sidecar cell_m) is wrong, or pass cell_m=<metres> in that range")


# ================================================================== common finishing
class _Options(NamedTuple):
    fill: Fill | None
    budget_mb: float
    cell_m: float | None
    band: int | None


@dataclass
class _Raster:
    """What a raster reader found: raw samples and how to turn them into metres."""

    raw: np.ndarray = field(default_factory=lambda: np.empty((0, 0)))  # as stored, first line = top (north)
    invalid: np.ndarray = field(default_factory=lambda: np.empty((0, 0), bool))  # True where no-data
    cell_m: float = 0.0  # [m] from the file; 0 when it gives none (then the caller's cell_m is used)
    fmt: str = ""  # e.g. "GeoTIFF float32"
    scale: float = 1.0  # raw → file units
    offset: float = 0.0  # [file units]
    unit_m: float = 1.0  # metres per file unit
    radius_m: float = LUNAR_RADIUS_M  # reference radius [m]
    radius_from: str = "lunar default"
    flip: bool = True  # first stored line is the top of the map
    notes: list[str] = field(default_factory=list)
    nodata: list[tuple[str, float]] = field(default_factory=list)  # (key, raw value) marking no-data


def _finish(path: Path, r: _Raster, opts: _Options) -> HeightMap:
    """Scale to metres, subtract the radius for radius files, fill no-data, flip, wrap."""
    notes, invalid = [f"read {r.fmt}"] + r.notes, r.invalid
    if invalid.all():
        raise DemError(f"{path}: every one of its {invalid.size} cells is no-data; the file holds no "
                       "heights (check the no-data value, or pick another band or tile)")
    offset_m, ref = r.offset * r.unit_m, 0.0  # radius-valued data: by the label (offset) or by the data
    if abs(offset_m - r.radius_m) < 0.01 * r.radius_m:
        ref, why = r.radius_m, f"offset {offset_m:.10g} m equals the reference radius"
    else:
        step = max(1, int(math.sqrt(r.raw.size / 250_000)))  # a cheap, even subsample
        sub = r.raw[::step, ::step][~invalid[::step, ::step]]
        median = float(np.median(sub.astype(np.float64))) * r.scale * r.unit_m + offset_m if sub.size else 0.0
        if math.isfinite(median) and median > 0.5 * r.radius_m:
            ref, why = r.radius_m, f"median value {median / 1000:.6g} km is a radius"
    if ref:
        notes.append(f"values are planetary radii ({why}); subtracted the reference radius "
                     f"{ref:.10g} m ({r.radius_from}), heights are relative to that sphere")
    heights = _scale_to_metres(r.raw, r.scale * r.unit_m, offset_m - ref)
    heights[invalid] = np.nan
    _check_finite(path, heights, invalid, f"(raw × {r.scale:g} + {r.offset:g}, × {r.unit_m:g} m/unit); the file "
                  "holds undeclared no-data or its scaling keys are wrong; fix the label / tags, or declare that "
                  "value as no-data")
    heights, frac, fill_note = _fill(path, heights, invalid, opts.fill)
    notes += [fill_note] if fill_note else []
    if r.flip:
        heights = np.ascontiguousarray(heights[::-1])
        notes.append("rows flipped: the file's first line (north/top) is the map's last row (+y)")
    cell = r.cell_m
    if opts.cell_m is not None:
        notes.append(f"cell size {opts.cell_m:g} m given by the caller" + (f" (file: {r.cell_m:g} m)" if r.cell_m else ""))
        cell = float(opts.cell_m)
    prov = Provenance(source=str(path), kind="real", resolution_m=float(cell), nodata_fraction=frac, notes=tuple(notes))
    return HeightMap(heights, float(cell), (0.0, 0.0), prov)


def _check_finite(path: Path, heights: np.ndarray, invalid: np.ndarray, why: str) -> None:
    bad = ~np.isfinite(heights) & ~invalid
    if bad.any():
        raise DemError(f"{path}: {int(bad.sum())} cells are NaN or ±inf after scaling {why}")


def _scale_to_metres(raw: np.ndarray, gain: float, offset: float) -> np.ndarray:
    """``raw * gain + offset`` as float32, computed in float64 blocks of rows.

    float64 keeps radius arithmetic exact (1737400 + 0.5·DN has a 0.125 m ulp in
    float32); blocks keep the temporary to a few MB however large the grid.
    """
    out = np.empty(raw.shape, dtype=np.float32)
    rows = max(1, (1 << 20) // max(1, raw.shape[1]))
    with np.errstate(over="ignore", invalid="ignore"):
        for r0 in range(0, raw.shape[0], rows):
            out[r0 : r0 + rows] = raw[r0 : r0 + rows].astype(np.float64) * gain + offset
    return out


def _fill(path: Path, heights: np.ndarray, invalid: np.ndarray, fill: Fill | None) -> tuple[np.ndarray, float, str | None]:
    """Fill no-data cells; returns (heights, no-data fraction, note)."""
    n_bad = int(invalid.sum())
    if n_bad == 0:
        return heights, 0.0, None
    frac = n_bad / invalid.size
    if fill is None:
        raise DemError(f"{path}: {100 * frac:.3g}% of the cells ({n_bad} of {invalid.size}) are no-data; "
                       "pass fill='nearest' or fill='interpolate', or crop to a part without gaps")
    from scipy import ndimage

    if fill == "nearest":
        out = fill_nearest(heights, invalid)
        how = "the nearest valid cell"
    else:
        labels, n_holes = ndimage.label(invalid)  # 4-connected holes
        biggest = int(np.bincount(labels.ravel())[1:].max())
        if biggest > _HOLE_MAX:
            raise DemError(f"{path}: one no-data region has {biggest} cells, over the {_HOLE_MAX} that "
                           "fill='interpolate' solves (memory grows fast with hole size); use fill='nearest' "
                           "or crop the gap away")
        out = fill_harmonic(heights, labels, n_holes, _SMALL_HOLE)
        how = f"harmonic interpolation across {n_holes} hole(s)"
    return np.ascontiguousarray(out, dtype=np.float32), frac, f"filled {n_bad} no-data cells ({100 * frac:.3g}%) with {how}"


def _check_grid(path: Path, lines: int, samples: int, nbands: int, opts: _Options) -> int:
    """Size and band checks before any pixel is read (so a huge file costs nothing); returns the band."""
    if lines < 2 or samples < 2:
        raise DemError(f"{path}: the map is {lines} × {samples} cells (lines × samples); a height map needs "
                       "at least 2 × 2; use a larger crop of the DEM")
    try:
        check_memory(samples, lines, opts.budget_mb, f"DEM {path}")
    except TerrainError as exc:
        raise DemError(f"{exc} (read_dem(..., memory_budget_mb=...)), or crop the file first") from None
    if opts.band is None and nbands > 1:
        raise DemError(f"{path}: the file has {nbands} bands and a height map is one 2-D grid; "
                       f"pass band=0 … band={nbands - 1} to choose one")
    if (opts.band or 0) >= nbands:
        raise DemError(f"{path}: band={opts.band} asked for, but the file has {nbands} band(s); use 0 … {nbands - 1}")
    return int(opts.band or 0)


def _equals(data: np.ndarray, value: float) -> np.ndarray:
    """Cells equal to a no-data value, compared in the data's own type (as GDAL does)."""
    if data.dtype.kind in "iu":
        info = np.iinfo(data.dtype)
        if value != int(value) or not (info.min <= value <= info.max):
            return np.zeros(data.shape, dtype=bool)
        return data == data.dtype.type(int(value))
    return data == data.dtype.type(value)


# =========================================================================== sniffing
def _read_head(path: Path, nbytes: int = 4 << 20) -> bytes:
    """The file's first bytes (4 MB: enough for any whole label), with clear errors."""
    if not path.exists():
        raise DemError(f"{path}: file not found; check the path, or download the DEM with "
                       "`lunar-demo terrain fetch URL` (lunar_env.dem.fetch)")
    if path.is_dir():
        raise DemError(f"{path}: is a folder, not a DEM file; give the path of the .tif/.img/.lbl/.cub/.npy file")
    try:
        with open(path, "rb") as f:
            head = f.read(nbytes)
    except OSError as exc:
        raise DemError(f"{path}: cannot be read ({exc.strerror or exc}); check its permissions") from exc
    if not head:
        raise DemError(f"{path}: the file is empty (0 bytes); the download failed or was cut; fetch it again (force=True)")
    return head


def _sniff(path: Path, head: bytes) -> str:
    """Format from magic bytes first (a misnamed file still reads), extension second."""
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "GTiff"
    if head[:6] == b"\x93NUMPY":
        return "npy"
    text, ext = head[:512].lstrip().upper(), path.suffix.lower()
    if text.startswith(b"OBJECT") and b"ISISCUBE" in text.split(b"\n", 1)[0]:
        return "ISIS3"
    if text.startswith((b"PDS_VERSION_ID", b"ODL_VERSION_ID", b"CCSD")) or (ext == ".lbl" and b"=" in text[:200]):
        return "PDS"
    if text.startswith((b"<!DOCTYPE HTML", b"<HTML", b"<?XML")):
        raise DemError(f"{path}: is a web page / XML document, not a DEM; the download probably returned an "
                       "error page; fetch it again (force=True) or download it by hand")
    if ext == ".img":
        return "PDS-detached"
    known = {".tif": "a TIFF (no II*/MM* magic)", ".tiff": "a TIFF (no II*/MM* magic)", ".lbl": "a PDS3 label",
             ".cub": "an ISIS3 cube (no 'Object = IsisCube' label at the start)",
             ".npy": "a NumPy .npy file (no \\x93NUMPY magic)"}
    if ext in known:
        raise DemError(f"{path}: is not {known[ext]}; the file is corrupt or misnamed; fetch it again or check its format")
    raise DemError(f"{path}: unknown DEM format (extension {ext or 'none'!r}, starts with {head[:8]!r}); "
                   "supported: GeoTIFF .tif/.tiff, PDS3 .img + .lbl, ISIS3 .cub, .npy + .json/.yaml sidecar")


def _siblings(path: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Files beside ``path`` with the same stem and one of ``suffixes``, case-insensitively."""
    try:
        entries = sorted(path.parent.iterdir())
    except OSError:
        return []
    stem = path.stem.lower()
    return [q for q in entries if q.is_file() and q.stem.lower() == stem and q.suffix.lower() in suffixes and q != path]


# A label is data from the internet: every file it names is checked before GDAL opens it.
_POINTER = re.compile(r"""^[ \t]*(\^\w+|FILE_NAME)[ \t]*=[ \t]*\(?\s*(?:"([^"]*)"|'([^']*)'|([^\s,()/]+))""", re.M | re.I)


def _check_label(label: Path, isis: bool) -> None:
    """Refuse a label naming a file outside its folder, a missing ^IMAGE file, or (ISIS3) any data file."""
    head = _read_head(label)
    end = re.search(rb"^[ \t]*END[ \t]*\r?$", head, re.M | re.I)
    for m in _POINTER.finditer(head[: end.end() if end else len(head)].decode("latin-1")):
        key, fname = m.group(1), next(g for g in m.groups()[1:] if g is not None)
        if isis and key.upper() == "^CORE":
            raise DemError(f"{label}: a detached ISIS3 label (^Core); attach it with ISIS `cubeatt`, or give the data cube")
        if not fname or re.fullmatch(r"[+-]?\d+", fname):
            continue  # ^IMAGE = 21: a record in this file
        folder, exact = label.parent, label.parent / fname
        try:
            inside = not Path(fname).is_absolute() and exact.parent.resolve().is_relative_to(folder.resolve())
        except (OSError, RuntimeError, ValueError):
            inside = False
        if not inside:
            raise DemError(f"{label}: the label's {key} names {fname!r}, which is outside the label's folder; only a "
                           "data file beside the label (or below its folder) is read: put the .IMG next to the label "
                           "and name it there")
        if key.upper() == "^IMAGE" and not isis and not any(  # GDAL tries the name as given, upper and lower case
                q.is_file() for q in (exact, exact.with_name(exact.name.upper()), exact.with_name(exact.name.lower()))):
            raise DemError(f"{label}: the label's ^IMAGE names {fname}, which is not beside the label; "
                           "download the .IMG into the same folder")


# ============================================================================== GDAL rasters
def _read_raster(path: Path, driver: str, opts: _Options) -> _Raster:
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioError

    label = path
    if driver == "PDS-detached":
        labels, driver = _siblings(path, (".lbl",)), "PDS"
        if not labels:
            raise DemError(f"{path}: a PDS3 image without an attached label, and no detached label "
                           f"{path.stem}.LBL beside it; download the .LBL next to the .IMG (fetch() does this)")
        label = ([q for q in labels if q.stem == path.stem] or labels)[0]
    if driver != "GTiff":
        _check_label(label, isis=driver == "ISIS3")
    # No PAM (.aux.xml), no sibling scan (.ovr, .msk, world files): the file alone decides.
    with rasterio.Env(GDAL_PAM_ENABLED="NO", GDAL_DISABLE_READDIR_ON_OPEN="EMPTY_DIR"), warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        try:
            ds = rasterio.open(str(label), driver=driver)
        except RasterioError as exc:
            raise DemError(_OPEN_ERRORS[driver].format(label=label, exc=exc)) from None
        with ds:
            band = _check_grid(path, ds.height, ds.width, ds.count, opts)
            dtype = np.dtype(ds.dtypes[band])
            if dtype.kind not in "iuf":
                raise DemError(f"{path}: unknown sample type {dtype}; a DEM needs integer or float samples; "
                               "convert it, e.g. `gdal_translate -ot Float32`")
            r = _Raster(scale=float(ds.scales[band]), offset=float(ds.offsets[band]))
            r.notes += [f"band {band} of {ds.count}"] if ds.count > 1 else []
            if driver == "GTiff":
                _geotiff_rules(path, ds, band, r, opts)
            else:
                (_isis_rules if driver == "ISIS3" else _pds3_rules)(path, label, ds, _gdal_label(ds), band, r, opts)
            try:
                r.raw = ds.read(band + 1)
                mask = ds.read_masks(band + 1) == 0 if driver == "ISIS3" else np.zeros(r.raw.shape, bool)
            except RasterioError as exc:
                raise DemError(f"{path}: cannot decode the image data (GDAL: {exc.__cause__ or exc}); the file is "
                               "truncated or corrupt (a download cut short?); fetch it again (force=True)") from None
    r.invalid = (np.isnan(r.raw) if dtype.kind == "f" else np.zeros(r.raw.shape, bool)) | mask
    r.notes += ["ISIS special pixels (NULL, LRS, LIS, HIS, HRS) are no-data"] if mask.any() else []
    for key, value in r.nodata:
        hit = _equals(r.raw, value)
        r.notes += [f"no-data {key} = {value:.10g}"] if hit.any() or key in ("MISSING_CONSTANT", "GDAL_NODATA") else []
        r.invalid |= hit
    return r


_OPEN_ERRORS = {
    "GTiff": "{label}: not a readable TIFF (GDAL: {exc}); the file is corrupt or truncated; fetch it again",
    "ISIS3": "{label}: not a readable ISIS3 cube (GDAL: {exc}); the label is corrupt or has an unknown pixel Type, "
             "Format or ByteOrder; fetch it again, or convert the cube (gdal_translate -of GTiff)",
    "PDS": "{label}: cannot parse its PDS3 label as an image (GDAL: {exc}); the label is corrupt, incomplete "
           "(no ^IMAGE or OBJECT = IMAGE) or not a PDS3 label; download it again",
}


def _gdal_label(ds: Any) -> dict[str, Any]:
    """The PVL label GDAL parsed, as JSON (rasterio splits its one item at the first ':')."""
    items = ds.tags(ns="json:ISIS3" if ds.driver == "ISIS3" else "json:PDS")
    return json.loads("".join(k if v is None else f"{k}:{v}" for k, v in items.items()) or "{}")


def _get(block: Any, key: str, default: Any = None) -> Any:
    """A label value by key, case-insensitively (PVL keys are)."""
    return next((v for k, v in block.items() if k.upper() == key.upper()), default) if isinstance(block, dict) else default


def _num(value: Any) -> float | None:
    """The number in a label value (units dropped), or None for N/A, strings, sequences."""
    value = _get(value, "value", value)
    if isinstance(value, str) and re.fullmatch(r"\s*\d+\s*<\s*BYTES\s*>\s*", value, re.I):
        value = int(value.split("<")[0])  # "33 <BYTES>" inside a pointer's sequence
    return None if isinstance(value, bool) or not isinstance(value, (int, float)) else float(value)


def _unit(value: Any) -> str:
    return str(_get(value, "unit", "") if isinstance(value, dict) else "BYTES" if "<" in str(value) else "").upper()


def _length_m(value: Any, default_unit_m: float) -> float | None:
    """A length (or length per pixel) in metres from a label value with optional units."""
    v, unit = _num(value), _unit(value)
    if v is None:
        return None
    return v * (1000.0 if unit.startswith(("KM", "KILOMET")) else 1.0 if unit.startswith("M") else default_unit_m)


# Vertical units [m]: GeoTIFF band units (VerticalUnitsGeoKey as GDAL names it), PDS3 UNIT, sidecar units.
_UNITS_M = {"m": 1.0, "metre": 1.0, "meter": 1.0, "metres": 1.0, "meters": 1.0, "km": 1000.0, "kilometre": 1000.0,
            "kilometer": 1000.0, "kilometres": 1000.0, "kilometers": 1000.0, "ft": 0.3048, "foot": 0.3048,
            "us survey foot": 1200.0 / 3937.0}


def _geotiff_rules(path: Path, ds: Any, band: int, r: _Raster, opts: _Options) -> None:
    """GeoTIFF: GDAL nodata, vertical unit, the CRS's radius, and the cell from the transform."""
    r.fmt, t, crs = f"GeoTIFF {ds.dtypes[band]}", ds.transform, ds.crs
    r.nodata = [] if ds.nodata is None or math.isnan(ds.nodata) else [("GDAL_NODATA", float(ds.nodata))]
    r.notes += [f"GDAL scale {r.scale:g}, offset {r.offset:g}"] if (r.scale, r.offset) != (1.0, 0.0) else []
    unit = (ds.units[band] or "m").strip().lower()
    if unit not in _UNITS_M:
        raise DemError(f"{path}: unknown vertical unit {unit!r} (VerticalUnitsGeoKey); convert the heights to metres")
    r.unit_m = _UNITS_M[unit]
    axis = re.search(r'(?:SPHEROID|ELLIPSOID)\["[^"]*",\s*([0-9.eE+-]+)', crs.to_wkt()) if crs else None
    if axis:
        r.radius_m, r.radius_from = float(axis.group(1)), "the CRS's semi-major axis"
    if t.is_identity and not ds.gcps[0]:
        if opts.cell_m is None:
            raise DemError(f"{path}: has no pixel size (no ModelPixelScaleTag 33550 or ModelTransformationTag); "
                           "pass cell_m=<metres per pixel> to read_dem")
        r.notes.append("no georeferencing tags")
        return  # cell 0: the file gives none; _finish uses the caller's
    if (t.b or t.d) and opts.cell_m is None:
        raise DemError(f"{path}: the grid is rotated (ModelTransformationTag); warp it north-up first (gdalwarp)")
    sx, sy, r.flip = abs(t.a), abs(t.e), t.e < 0  # north-up rasters have y decreasing down the rows
    r.notes.append(f"georeferenced: upper-left corner at projected ({t.c:.10g}, {t.f:.10g}); map origin set to (0, 0)")
    if crs is not None and crs.is_geographic:
        per_deg = math.pi * r.radius_m / 180.0
        sx, sy = sx * per_deg, sy * per_deg
        r.notes.append(f"geographic grid: degrees × {per_deg:.6g} m/deg (equatorial; x shrinks with cos(latitude))")
    elif crs is not None and crs.is_projected:
        sx, sy = sx * crs.linear_units_factor[1], sy * crs.linear_units_factor[1]
    if abs(sx - sy) > 1e-6 * max(sx, sy) and opts.cell_m is None:
        raise DemError(f"{path}: pixels are not square ({sx:g} × {sy:g} m); resample to square pixels "
                       "(gdalwarp -tr) or pass cell_m=<metres> to accept one size")
    r.cell_m = sx


# ============================================================================== PDS3 rules
_PDS_REAL = ("IEEE_REAL", "FLOAT", "REAL", "SUN_REAL", "MAC_REAL", "PC_REAL")
_PDS_INT = re.compile(r"((MSB|SUN|MAC|LSB|PC|VAX)_)?(UNSIGNED_)?INTEGER")
# Keys whose (raw) values mark no-data in PDS3 images, ISIS exports' included.
_PDS_NODATA_KEYS = ("MISSING_CONSTANT", "MISSING", "NULL", "INVALID_CONSTANT", "CORE_NULL",
                    "CORE_LOW_REPR_SATURATION", "CORE_LOW_INSTR_SATURATION", "CORE_HIGH_REPR_SATURATION",
                    "CORE_HIGH_INSTR_SATURATION", "LOW_REPR_SATURATION", "LOW_INSTR_SATURATION",
                    "HIGH_REPR_SATURATION", "HIGH_INSTR_SATURATION")


def _pds3_rules(path: Path, label: Path, ds: Any, lab: dict, band: int, r: _Raster, opts: _Options) -> None:
    """PDS3: what GDAL does not check (sample type, sizes against the file), units, radius, cell."""
    image, proj, data = _get(lab, "IMAGE"), _get(lab, "IMAGE_MAP_PROJECTION"), Path(ds.files[-1])
    if not isinstance(image, dict):
        raise DemError(f"{label}: the PDS3 label has no OBJECT = IMAGE (ISIS2 QUBEs and tables are not "
                       "supported); give the label of a PDS3 image, or convert the file to GeoTIFF")
    detached = data.resolve() != label.resolve()
    where = f"{data} (label {label.name})" if detached else f"{label}"
    stype = str(_get(image, "SAMPLE_TYPE", "")).upper().replace(" ", "_")
    real, got, bits = stype in _PDS_REAL, np.dtype(ds.dtypes[band]), _num(_get(image, "SAMPLE_BITS"))
    if not (real or _PDS_INT.fullmatch(stype)):
        hint = " (VAX floats are not supported; convert to IEEE_REAL)" if stype == "VAX_REAL" else ""
        raise DemError(f"{where}: unknown SAMPLE_TYPE {stype or 'missing'!r}{hint}; supported: "
                       f"{', '.join(_PDS_REAL)} and [MSB_|LSB_|PC_|...][UNSIGNED_]INTEGER")
    if (got.kind == "f") != real or bits != got.itemsize * 8:
        raise DemError(f"{where}: unknown sample type: SAMPLE_TYPE {stype} with SAMPLE_BITS {bits} (GDAL would read "
                       f"{got}); the label is wrong")
    lines, samples, nbands, bps = ds.height, ds.width, ds.count, got.itemsize
    offset, size = _pds3_offset(label, lab, r.notes), data.stat().st_size
    interleaved = str(_get(image, "BAND_STORAGE_TYPE", "")).upper() == "SAMPLE_INTERLEAVED"
    line_bytes = int((_num(_get(image, "LINE_PREFIX_BYTES")) or 0) + (_num(_get(image, "LINE_SUFFIX_BYTES")) or 0)
                     + samples * bps * (nbands if interleaved else 1))
    total = lines * line_bytes * (1 if interleaved else nbands)
    if size < offset + total:
        raise DemError(f"{where}: truncated: the label says the image needs {total} bytes from byte {offset} "
                       f"({lines} lines × {samples} samples × {bps} B{f' × {nbands} bands' if nbands > 1 else ''}), "
                       f"but the file has {size} bytes; the download was cut short (fetch again with force=True) "
                       "or the label belongs to another file")
    pointers = {k.upper() for k in lab if k.startswith("^")}
    if detached and pointers <= {"^IMAGE", "^IMAGE_HEADER"} and size - offset - total >= line_bytes:
        raise DemError(f"{where}: the label's sizes do not match the data: LINES {lines} × LINE_SAMPLES {samples} × "
                       f"{bps} B = {total} bytes, but the file holds {size - offset} bytes after the image offset; "
                       "the label belongs to another product or its sizes are wrong; get the matching .LBL")
    r.nodata = [(k, v) for k in _PDS_NODATA_KEYS if (v := _nodata_value(_get(image, k), got)) is not None]
    radius = _length_m(_get(proj, "A_AXIS_RADIUS"), 1000.0)  # PDS3 radii are km by the data dictionary
    if radius:
        r.radius_m, r.radius_from = radius, "A_AXIS_RADIUS"
    r.notes.insert(0, f"{stype} {int(bits)}-bit, {lines} × {samples}, height = raw × {r.scale:g} + {r.offset:.10g}")
    r.notes += [f"the label names {data.name}: read that, not {path.name}"] if data.name.lower() != path.name.lower() \
        and path != label else []
    r.unit_m = _pds3_unit(where, _get(image, "UNIT"), r.offset, r.radius_m, r.notes)
    r.fmt = "PDS3 image" + (f" {data.name} + {label.name}" if detached else "")
    ms, mr = _get(proj, "MAP_SCALE"), _num(_get(proj, "MAP_RESOLUTION"))
    if _num(ms):
        r.notes += [] if _unit(ms) else ["MAP_SCALE has no unit; km/pixel assumed (PDS3 standard)"]
        r.cell_m = _length_m(ms, 1000.0) or 0.0
    if not r.cell_m > 0 and mr and mr > 0:
        r.notes.append(f"cell from MAP_RESOLUTION {mr:g} px/deg at radius {r.radius_m:.10g} m")
        r.cell_m = 2.0 * math.pi * r.radius_m / 360.0 / mr
    if not r.cell_m > 0 and opts.cell_m is None:
        raise DemError(f"{where}: the label gives no pixel size (no MAP_SCALE or MAP_RESOLUTION in "
                       "IMAGE_MAP_PROJECTION); pass cell_m=<metres per pixel> to read_dem")


def _pds3_offset(label: Path, lab: dict, notes: list[str]) -> int:
    """Byte offset of the image from ``^IMAGE`` (records are 1-based, as are <BYTES>)."""
    ptr = _get(lab, "^IMAGE")
    loc = ptr[1] if isinstance(ptr, list) and len(ptr) > 1 else None if isinstance(ptr, (str, list)) else ptr
    if loc is None:
        return 0
    n, rec_bytes = _num(loc), _num(_get(lab, "RECORD_BYTES"))
    if n is None or n < 1 or n != int(n):
        raise DemError(f"{label}: ^IMAGE = {ptr!r} is not a valid pointer; the label is corrupt")
    if _unit(loc) == "BYTES":
        return int(n) - 1
    if not rec_bytes or rec_bytes <= 0:
        raise DemError(f"{label}: ^IMAGE points to record {int(n)} but the label has no valid RECORD_BYTES; "
                       "the label is incomplete; download it again")
    notes.append(f"image at record {int(n)} × RECORD_BYTES {int(rec_bytes)}")
    return (int(n) - 1) * int(rec_bytes)


def _pds3_unit(where: str, unit: Any, offset: float, radius_m: float, notes: list[str]) -> float:
    u = unit.strip().lower() if isinstance(unit, str) else ""
    if u in _UNITS_M:
        notes += [f"heights in {u} (UNIT), converted to metres"] if _UNITS_M[u] != 1.0 else []
        return _UNITS_M[u]
    if u not in ("", "n/a", "none", "unk"):
        raise DemError(f"{where}: unknown vertical UNIT {unit!r}; a DEM needs METER or KILOMETER heights; fix the label's UNIT")
    if abs(offset * 1000.0 - radius_m) < 0.01 * radius_m:
        notes.append(f"no UNIT in the label; OFFSET {offset:g} is the radius in km, so heights are km")
        return 1000.0
    notes.append("no UNIT in the label; heights taken as metres")
    return 1.0


def _nodata_value(v: Any, dtype: np.dtype) -> float | None:
    """A label's no-data constant as a raw sample value; based integers are bit patterns."""
    v = _get(v, "value", v)
    m = re.fullmatch(r"\s*([+-]?)(\d+)#([0-9A-Za-z]+)#\s*", v) if isinstance(v, str) else None
    if not m:
        return _num(v)
    try:
        n = int(m.group(3), int(m.group(2)))
    except ValueError:
        return None
    bits = (-n if m.group(1) == "-" else n) & ((1 << (8 * dtype.itemsize)) - 1)
    return float(np.array([bits], dtype=f"u{dtype.itemsize}").view(dtype.newbyteorder("="))[0])


# ============================================================================= ISIS3 rules
def _isis_rules(path: Path, label: Path, ds: Any, lab: dict, band: int, r: _Raster, opts: _Options) -> None:
    """ISIS3: sizes against the file (GDAL does not check them) and the cell rule."""
    cube = _get(lab, "IsisCube")
    core, mapping = _get(cube, "Core"), _get(cube, "Mapping")
    pixels, start = _get(core, "Pixels"), int(_num(_get(core, "StartByte")) or 1) - 1  # ISIS bytes are 1-based
    fmt, bps, lines, samples = str(_get(core, "Format", "Tile")).upper(), np.dtype(ds.dtypes[band]).itemsize, ds.height, ds.width
    ts, tl = (int(_num(_get(core, k)) or 1) for k in ("TileSamples", "TileLines")) if fmt == "TILE" else (samples, lines)
    core_bytes = ds.count * -(-samples // ts) * -(-lines // tl) * tl * ts * bps  # edge tiles are padded to full size
    if path.stat().st_size < start + core_bytes:
        raise DemError(f"{path}: truncated: the label says the cube needs {core_bytes} bytes from byte {start + 1} "
                       f"({lines} lines × {samples} samples × {bps} B, {fmt.title()} layout), but the file has "
                       f"{path.stat().st_size} bytes; the download was cut short; fetch it again (force=True)")
    # Other objects (History, Table, OriginalLabel) and the label itself must lie outside
    # the pixel data; one inside it means the label's sizes are wrong for this file.
    for name, b in lab.items():
        sb = _num(_get(b, "StartByte")) if b is not cube else None
        label_end = _num(_get(b, "Bytes")) if name.upper() == "LABEL" else None
        if (sb is not None and start <= sb - 1 < start + core_bytes) or (label_end is not None and label_end > start):
            raise DemError(f"{path}: the label's sizes do not match the data: Object {name} starts or ends inside the "
                           f"{core_bytes}-byte pixel data from byte {start + 1}; the label's Samples/Lines/Type are "
                           "wrong for this file")
    r.fmt = "ISIS3 cube"
    r.notes += [f"{_get(pixels, 'Type')} {str(_get(pixels, 'ByteOrder', 'Lsb')).title()}, {fmt.title()} layout, "
                f"{lines} × {samples}, height = {r.offset:.10g} + {r.scale:g} × DN",
                "vertical unit: metres (ISIS DEM convention)"]
    radius = _length_m(_get(mapping, "EquatorialRadius"), 1.0)
    if radius:
        r.radius_m, r.radius_from = radius, "Mapping EquatorialRadius"
    res, ppd = _get(mapping, "PixelResolution"), _num(_get(mapping, "Scale"))
    if _num(res):
        r.cell_m = _length_m(res, 1.0) or 0.0
        proj = _get(mapping, "ProjectionName")
        r.notes += [f"{proj} projection; PixelResolution is the true scale at its centre"] if proj else []
    elif ppd and ppd > 0:
        r.cell_m = 2.0 * math.pi * r.radius_m / 360.0 / ppd
        r.notes.append(f"cell from Scale {ppd:g} px/deg at radius {r.radius_m:.10g} m")
    if not r.cell_m > 0 and opts.cell_m is None:
        raise DemError(f"{path}: the cube has no Group = Mapping PixelResolution or Scale; pass "
                       "cell_m=<metres per pixel> to read_dem")


def __getattr__(name: str) -> Any:
    """``save_npy`` lives in :mod:`lunar_env.dem_sidecar` with the reader of that format;
    ``from lunar_env.dem import save_npy`` still works (imported lazily: the sidecar
    module uses this one's checks)."""
    if name == "save_npy":
        from .dem_sidecar import save_npy

        return save_npy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
