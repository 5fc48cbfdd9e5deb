"""Real lunar DEM readers: GeoTIFF, PDS3 ``.IMG`` + ``.LBL``, ISIS3 ``.cub``, ``.npy`` + sidecar.

Every reader returns a :class:`~lunar_env.terrain.HeightMap` (float32 metres, cell
size in metres) whose provenance says ``kind="real"``, the file it came from, the
native resolution and what was done to the data on the way (unit conversion,
reference radius subtracted, no-data filled, rows flipped).

Conventions, chosen once here so every format agrees:

* **Orientation.** Map rasters (GeoTIFF, PDS3, ISIS3) store the northern / top line
  first. A :class:`HeightMap` has row ``j`` running along +y, so raster rows are
  flipped: +x is east (samples), +y is north (lines), and the map is not mirrored.
  ``.npy`` files are stored in the HeightMap convention and read as they are.
* **Origin.** Raster maps get a local origin (0, 0) at the lower-left cell centre; a
  georeferenced file's projected coordinates are kept in ``provenance.notes`` only,
  because kilometre-scale world coordinates cost float32 precision downstream.
* **Heights.** ``height = raw * scale + offset`` in the file's units, converted to
  metres. When the values are planetary *radii* (an offset within 1 % of the
  reference radius, as LOLA's ``OFFSET = 1737400`` or ISIS's ``Base = 1737400``, or
  values whose median exceeds half the radius), the reference radius is subtracted
  so heights are relative to the reference sphere; the note says so.
* **Units.** PDS3 ``UNIT`` gives the vertical unit (``METER`` / ``KILOMETER``); with
  no ``UNIT``, an ``OFFSET`` that equals the radius in km means km (SLDEM2015 style),
  otherwise metres are assumed and noted. ISIS3 DEMs and GeoTIFFs are metres unless
  a GeoTIFF's ``VerticalUnitsGeoKey`` says otherwise.
* **Cell size.** GeoTIFF ``ModelPixelScaleTag``; PDS3 ``MAP_SCALE`` (km/px unless
  its unit says metres) or ``MAP_RESOLUTION`` (px/deg, with ``A_AXIS_RADIUS``);
  ISIS3 ``PixelResolution`` or ``Scale`` (px/deg, with ``EquatorialRadius``). For a
  global cylindrical map this is the true scale at the equator only. The
  ``cell_m`` keyword of :func:`read_dem` overrides any of them.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Literal, NamedTuple

import numpy as np

from .terrain import HeightMap, Provenance, TerrainError, check_memory

__all__ = [
    "DemError",
    "KNOWN_DEMS",
    "LUNAR_RADIUS_M",
    "cache_dir",
    "fetch",
    "read_dem",
    "save_npy",
]


class DemError(TerrainError):
    """A DEM file cannot be read or used; the message names the file, the problem and the fix."""


# IAU mean lunar radius, the reference sphere of LOLA products [m].
LUNAR_RADIUS_M = 1_737_400.0

# Public DEMs a user can fetch (see ../shared/dem/README.md). The SLDEM2015 entry is a
# folder of tiles: pick a tile file from it; fetch() refuses the folder itself.
KNOWN_DEMS: dict[str, str] = {
    # NASA GSFC PGDA, LOLA 5 m/px south-pole site (Barker et al. 2021), GeoTIFF, ~61 MB.
    "shoemaker_5mpp": "https://pgda.gsfc.nasa.gov/data/LOLA_5mpp/Shoemaker/Shoemaker_final_adj_5mpp_surf.tif",
    # LOLA LDEM_16, global 16 px/deg (~1.9 km/px), PDS3 .IMG (+ .LBL fetched beside it), ~33 MB.
    "ldem_16": "https://imbrium.mit.edu/DATA/LOLA_GDR/CYLINDRICAL/IMG/LDEM_16.IMG",
    # SLDEM2015 512 px/deg (~59 m/px) equatorial tiles, PDS3 float32 km, a folder of tiles.
    "sldem2015_512ppd_tiles": "https://pds-geosciences.wustl.edu/lro/lro-l-lola-3-rdr-v1/lrolol_1xxx/data/sldem2015/tiles/float_img/",
}

Fill = Literal["nearest", "interpolate"]
_FILLS = ("nearest", "interpolate", None)

# Enough of a file's head to tell its format, and (larger) to hold any whole label.
_SNIFF_BYTES = 64 << 10
_LABEL_HEAD_BYTES = 4 << 20


# =============================================================================== public API
def read_dem(
    path: str | os.PathLike[str],
    *,
    fill: Fill | None = "nearest",
    memory_budget_mb: float = 512.0,
    cell_m: float | None = None,
    band: int | None = None,
) -> HeightMap:
    """Read a real DEM file into a height map.

    The format is chosen from the file's magic bytes first (TIFF, NumPy, ISIS3 or
    PDS3 label text) and its extension second: ``.tif``/``.tiff`` GeoTIFF,
    ``.img`` PDS3 image (attached label, or a detached ``.lbl`` beside it, matched
    case-insensitively), ``.lbl`` PDS3 detached label, ``.cub`` ISIS3 cube,
    ``.npy`` with a ``.json``/``.yaml``/``.yml`` sidecar of the same stem.

    Args:
        path: the DEM file.
        fill: how no-data cells are filled: ``"nearest"`` (value of the nearest valid
            cell), ``"interpolate"`` (harmonic interpolation from the hole's rim), or
            ``None`` to refuse a map with any no-data.
        memory_budget_mb: refuse a grid whose float32 heights exceed this [MB].
        cell_m: cell size [m] overriding (or supplying) the file's own.
        band: band to read from a multi-band file (0-based); required when there is
            more than one.

    Returns:
        The height map: float32 metres, origin (0, 0) unless a ``.npy`` sidecar gives
        one, provenance ``kind="real"`` (or the kind a ``.npy`` sidecar records).

    Raises:
        DemError: the file is missing, unreadable, truncated, inconsistent with its
            label, of an unknown sample type, all no-data, not 2-D, smaller than 2×2,
            over the memory budget, or has no-data with ``fill=None``; its cell size is
            outside 1 mm – 100 km; a PDS3 label's ``^IMAGE`` names a file outside the
            label's folder.
    """
    p = Path(path).expanduser()
    if fill not in _FILLS:
        raise DemError(f"{p}: unknown fill {fill!r}; use 'nearest', 'interpolate' or None")
    if cell_m is not None and not (isinstance(cell_m, (int, float)) and math.isfinite(cell_m) and cell_m > 0):
        raise DemError(f"{p}: cell_m must be a positive number of metres, got {cell_m!r}")
    if cell_m is not None:
        _check_cell(p, float(cell_m), "the cell size given")
    if band is not None and (not isinstance(band, (int, np.integer)) or band < 0):
        raise DemError(f"{p}: band must be a non-negative integer, got {band!r}")
    head = _read_head(p, _SNIFF_BYTES)
    opts = _Options(fill=fill, budget_mb=float(memory_budget_mb), cell_m=cell_m, band=band)
    hm = _read_any(p, head, opts)
    _check_cell(p, hm.cell, "its cell size")
    return hm


# Cell sizes read [m]: finer than 1 mm is no terrain model, and coarser than 100 km is
# fewer than ~110 cells around the Moon (global LOLA/WAC products at 1-4 px/deg are
# 8-30 km, and stay readable). Outside it the georeferencing is wrong.
CELL_RANGE_M = (1e-3, 1e5)


def _check_cell(path: Path, cell: float, what: str) -> None:
    lo, hi = CELL_RANGE_M
    if not (math.isfinite(cell) and lo <= cell <= hi):
        raise DemError(
            f"{path}: {what} is {cell:g} m, outside the range this lab reads (1 mm to 100 km per cell); the file's "
            "georeferencing (pixel scale, MAP_SCALE or sidecar cell_m) is wrong, or pass cell_m=<metres> in that range"
        )


def _read_any(p: Path, head: bytes, opts: "_Options") -> HeightMap:
    kind = _sniff(p, head)
    if kind == "tiff":
        return _finish(p, _read_geotiff(p, opts), opts)
    if kind == "npy":
        return _read_npy(p, opts)
    if kind == "isis":
        return _finish(p, _read_isis(p, opts), opts)
    if kind == "pds3-attached":
        return _finish(p, _read_pds3(p, p, data_hint=p, opts=opts), opts)
    if kind == "pds3-label":
        return _finish(p, _read_pds3(p, p, data_hint=None, opts=opts), opts)
    if kind == "pds3-detached":
        return _finish(p, _read_pds3(p, _find_label(p), data_hint=p, opts=opts), opts)
    raise AssertionError(kind)  # _sniff raises for anything else


def save_npy(hm: HeightMap, path: str | os.PathLike[str]) -> Path:
    """Write a height map as ``<stem>.npy`` + ``<stem>.json`` that :func:`read_dem` reads back.

    Both files are written to temporary files beside the targets and moved into place
    with ``os.replace``, so a crash never leaves a half-written file under the real
    name. The JSON sidecar records the cell, origin and the whole provenance (kind
    included), so procedural terrain saved here is never read back as real data.

    Args:
        hm: the height map.
        path: target path; ``.npy`` is appended when it has another suffix.

    Returns:
        The path of the ``.npy`` file.

    Raises:
        DemError: a ``.yaml``/``.yml`` sidecar of the same stem exists (two sidecars
            would make the file ambiguous), or the files cannot be written.
    """
    p = Path(path).expanduser()
    if p.suffix.lower() != ".npy":
        p = p.with_name(p.name + ".npy")
    side = p.with_suffix(".json")
    others = [q for q in _sidecars(p) if q.suffix.lower() != ".json"]
    if others:
        raise DemError(
            f"{p}: a sidecar {others[0]} already describes this file; remove it first, so "
            f"that {side.name} is the only sidecar"
        )
    prov = hm.provenance
    meta = {
        "cell_m": float(hm.cell),
        "origin": [float(hm.origin[0]), float(hm.origin[1])],
        "units": "m",
        "source": prov.source,
        "kind": prov.kind,
        "resolution_m": float(prov.resolution_m),
        "vertical_scale": float(prov.vertical_scale),
        "horizontal_scale": float(prov.horizontal_scale),
        "nodata_fraction": float(prov.nodata_fraction),
        "seed": prov.seed,
        "notes": list(prov.notes),
        "counts": {str(k): int(v) for k, v in prov.counts.items()},
    }
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp_npy = _write_temp(p, lambda f: np.save(f, np.ascontiguousarray(hm.heights, dtype=np.float32)))
        try:
            tmp_json = _write_temp(side, lambda f: f.write(json.dumps(meta, indent=2).encode("utf-8")))
        except BaseException:
            tmp_npy.unlink(missing_ok=True)
            raise
        # The two renames are back to back, so the window with a new array beside an
        # old sidecar is as short as it can be without a directory swap.
        os.replace(tmp_npy, p)
        os.replace(tmp_json, side)
    except OSError as exc:
        raise DemError(f"{p}: cannot write the height map ({exc}); check the folder exists and is writable") from exc
    return p


def cache_dir() -> Path:
    """The user data folder DEM downloads are cached in (not created here).

    ``$LUNAR_DEMO_DATA/dem`` when set, else ``$XDG_DATA_HOME/lunar-demo/dem``, else
    ``~/.local/share/lunar-demo/dem``.
    """
    root = os.environ.get("LUNAR_DEMO_DATA")
    if root:
        return Path(root).expanduser() / "dem"
    xdg = os.environ.get("XDG_DATA_HOME")
    if xdg:
        return Path(xdg).expanduser() / "lunar-demo" / "dem"
    return Path.home() / ".local" / "share" / "lunar-demo" / "dem"


def fetch(url: str, cache_dir: str | os.PathLike[str] | None = None, *, force: bool = False, timeout_s: float = 60.0) -> Path:
    """Download a public DEM file into the cache, or return the cached copy.

    The download streams into a temporary ``.part`` file in the cache folder and is
    renamed to its final name only when complete, so an interrupted download is never
    mistaken for a cached file. For a PDS3 ``.IMG`` URL the detached ``.LBL`` beside
    it is fetched too (best effort: a missing label is not an error here, but
    :func:`read_dem` will ask for it). A cached file is returned without any download.
    ``file://`` URLs work, for offline use and tests.

    Args:
        url: the file's URL, or a name in :data:`KNOWN_DEMS`.
        cache_dir: folder to store the file in; default :func:`cache_dir`.
        force: download again even when the file is cached.
        timeout_s: network timeout per read [s].

    Returns:
        The path of the cached file.

    Raises:
        DemError: the URL names no file, or the download fails or is incomplete.
    """
    url = KNOWN_DEMS.get(url, url)
    folder = Path(cache_dir).expanduser() if cache_dir is not None else _default_cache_dir()
    name = _url_file_name(url)
    dest = folder / name
    if dest.is_file() and not force:
        # A cache hit touches no network, even for a missing .LBL (offline it would
        # stall for the timeout): read_dem names the missing label; force=True gets both.
        return dest
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DemError(
            f"{folder}: cannot create the DEM cache folder ({exc}); set LUNAR_DEMO_DATA to a writable folder"
        ) from exc
    _download(url, dest, timeout_s)
    _fetch_label_sibling(url, dest, force=force, timeout_s=timeout_s)
    return dest


_default_cache_dir = cache_dir  # fetch()'s parameter shadows the function's name


# ================================================================== common finishing
@dataclass(frozen=True)
class _Options:
    fill: Fill | None
    budget_mb: float
    cell_m: float | None
    band: int | None


@dataclass
class _Raster:
    """What a label-based reader found: raw samples and how to turn them into metres."""

    raw: np.ndarray  # (lines, samples) as stored, first line = top (north)
    invalid: np.ndarray  # bool, True where the raw sample is no-data
    cell_m: float  # [m] from the file; 0 when it gives none (then the caller's cell_m is used)
    fmt: str  # e.g. "GeoTIFF float32"
    scale: float = 1.0  # raw → file units
    offset: float = 0.0  # [file units]
    unit_m: float = 1.0  # metres per file unit
    radius_m: float = LUNAR_RADIUS_M  # reference radius [m]
    radius_from: str = "lunar default"
    flip: bool = True  # first stored line is the top of the map
    notes: list[str] = field(default_factory=list)


def _finish(path: Path, r: _Raster, opts: _Options) -> HeightMap:
    """Scale to metres, subtract the radius for radius files, fill no-data, flip, wrap."""
    notes = [f"read {r.fmt}"] + r.notes
    invalid = r.invalid
    n_bad = int(invalid.sum())
    if n_bad == invalid.size:
        raise DemError(
            f"{path}: every one of its {invalid.size} cells is no-data; the file holds no "
            "heights (check the no-data value, or pick another band or tile)"
        )
    # Radius-valued data: by the label (offset ≈ radius) or, failing that, by the data.
    offset_m = r.offset * r.unit_m
    ref = 0.0
    if abs(offset_m - r.radius_m) < 0.01 * r.radius_m:
        ref = r.radius_m
        why = f"offset {offset_m:.10g} m equals the reference radius"
    else:
        step = max(1, int(math.sqrt(r.raw.size / 250_000)))  # a cheap, even subsample
        sub = r.raw[::step, ::step][~invalid[::step, ::step]]
        median = float(np.median(sub.astype(np.float64))) * r.scale * r.unit_m + offset_m if sub.size else 0.0
        if math.isfinite(median) and median > 0.5 * r.radius_m:
            ref = r.radius_m
            why = f"median value {median / 1000:.6g} km is a radius"
    if ref:
        notes.append(
            f"values are planetary radii ({why}); subtracted the reference radius "
            f"{ref:.10g} m ({r.radius_from}), heights are relative to that sphere"
        )
    heights = _scale_to_metres(r.raw, r.scale * r.unit_m, offset_m - ref)
    heights[invalid] = np.nan
    nonfinite = ~np.isfinite(heights) & ~invalid
    if nonfinite.any():
        raise DemError(
            f"{path}: {int(nonfinite.sum())} cells are NaN or ±inf after scaling "
            f"(raw × {r.scale:g} + {r.offset:g}, × {r.unit_m:g} m/unit); the file holds undeclared "
            "no-data or its scaling keys are wrong; fix the label / tags, or declare that value as no-data"
        )
    hm_heights, frac, fill_note = _fill(path, heights, invalid, opts.fill)
    if fill_note:
        notes.append(fill_note)
    if r.flip:
        hm_heights = np.ascontiguousarray(hm_heights[::-1])
        notes.append("rows flipped: the file's first line (north/top) is the map's last row (+y)")
    cell = r.cell_m
    if opts.cell_m is not None:
        file_says = f" (file: {r.cell_m:g} m)" if r.cell_m else ""
        notes.append(f"cell size {opts.cell_m:g} m given by the caller{file_says}")
        cell = float(opts.cell_m)
    prov = Provenance(
        source=str(path),
        kind="real",
        resolution_m=float(cell),
        nodata_fraction=frac,
        notes=tuple(notes),
    )
    return HeightMap(hm_heights, float(cell), (0.0, 0.0), prov)


def _scale_to_metres(raw: np.ndarray, gain: float, offset: float) -> np.ndarray:
    """``raw * gain + offset`` as float32, computed in float64 blocks of rows.

    float64 keeps radius arithmetic exact (1737400 + 0.5·DN has a 0.125 m ulp in
    float32); blocks keep the temporary to a few MB however large the grid.
    """
    out = np.empty(raw.shape, dtype=np.float32)
    rows = max(1, (1 << 20) // max(1, raw.shape[1]))
    with np.errstate(over="ignore", invalid="ignore"):
        for r0 in range(0, raw.shape[0], rows):
            block = raw[r0 : r0 + rows].astype(np.float64)
            out[r0 : r0 + rows] = block * gain + offset
    return out


def _fill(path: Path, heights: np.ndarray, invalid: np.ndarray, fill: Fill | None) -> tuple[np.ndarray, float, str | None]:
    """Fill no-data cells; returns (heights, no-data fraction, note)."""
    n_bad = int(invalid.sum())
    if n_bad == 0:
        return heights, 0.0, None
    frac = n_bad / invalid.size
    if fill is None:
        raise DemError(
            f"{path}: {100 * frac:.3g}% of the cells ({n_bad} of {invalid.size}) are no-data; "
            "pass fill='nearest' or fill='interpolate', or crop to a part without gaps"
        )
    from scipy import ndimage

    if fill == "nearest":
        idx = ndimage.distance_transform_edt(invalid, return_distances=False, return_indices=True)
        out = heights[tuple(idx)]
        how = "the nearest valid cell"
    else:
        labels, n_holes = ndimage.label(invalid)  # 4-connected holes
        biggest = int(np.bincount(labels.ravel())[1:].max())
        if biggest > _HOLE_MAX:
            raise DemError(
                f"{path}: one no-data region has {biggest} cells, over the {_HOLE_MAX} that "
                "fill='interpolate' solves (memory grows fast with hole size); use fill='nearest' "
                "or crop the gap away"
            )
        out = _fill_harmonic(heights, labels, n_holes)
        how = f"harmonic interpolation across {n_holes} hole(s)"
    return np.ascontiguousarray(out, dtype=np.float32), frac, f"filled {n_bad} no-data cells ({100 * frac:.3g}%) with {how}"


# Largest single hole fill="interpolate" solves: a sparse direct solve of 250k unknowns
# takes about 4 s and ~0.5 GB; 1M takes ~18 s and 2.3 GB.
_HOLE_MAX = 250_000


def _fill_harmonic(heights: np.ndarray, labels: np.ndarray, n_holes: int) -> np.ndarray:
    """Solve Laplace's equation over each no-data hole, valid cells held fixed.

    The smoothest surface through a hole's rim: linear ramps are reproduced exactly
    inside a hole, and nothing overshoots the rim's range (maximum principle). Grid
    edges are zero-gradient. A 4-connected hole's equations involve only the hole and
    its rim, so holes are independent: small ones are solved together (a block-
    diagonal system, cheap to factor), large ones each on its bounding box grown by
    one cell, so one large hole never makes the whole grid's system expensive.
    """
    from scipy import ndimage

    out = heights.astype(np.float64)
    ny, nx = heights.shape
    sizes = np.bincount(labels.ravel(), minlength=n_holes + 1)
    small = (sizes <= _SMALL_HOLE)[labels] & (labels > 0)
    if small.any():
        out[small] = _solve_hole(out, small)
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None or sizes[k] <= _SMALL_HOLE:
            continue
        js, is_ = box
        grown = (slice(max(js.start - 1, 0), min(js.stop + 1, ny)), slice(max(is_.start - 1, 0), min(is_.stop + 1, nx)))
        hole = labels[grown] == k
        sub = out[grown]  # a view: the solution lands in out
        sub[hole] = _solve_hole(sub, hole)
    return out


_SMALL_HOLE = 2_000  # [cells] holes up to this size share one sparse solve


def _solve_hole(h: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """Harmonic values at the ``hole`` cells of ``h``; every other cell is a fixed value.

    ``hole`` may hold several holes; cells of ``h`` that are not 4-neighbours of a
    hole cell are never read (so other, NaN, holes in ``h`` do no harm).
    """
    from scipy import sparse
    from scipy.sparse import linalg

    ny, nx = h.shape
    unknown = np.flatnonzero(hole.ravel())
    n = unknown.size
    index = np.full(h.size, -1, dtype=np.int64)
    index[unknown] = np.arange(n)
    jj, ii = np.divmod(unknown, nx)
    flat = h.ravel()
    diag = np.zeros(n)
    rhs = np.zeros(n)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    for dj, di in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nj, ni = jj + dj, ii + di
        ok = (nj >= 0) & (nj < ny) & (ni >= 0) & (ni < nx)
        src = np.flatnonzero(ok)
        nb = nj[ok] * nx + ni[ok]
        nb_idx = index[nb]
        diag[src] += 1.0
        unk = nb_idx >= 0
        rows.append(src[unk])
        cols.append(nb_idx[unk])
        rhs[src[~unk]] += flat[nb[~unk]]  # each src once per direction: no duplicates
    if n == 1:
        return rhs / diag
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    # Non-singular: every hole touches a valid cell (all-no-data was refused).
    a = sparse.csc_matrix((-np.ones(r.size), (r, c)), shape=(n, n)) + sparse.diags(diag, format="csc")
    return np.atleast_1d(linalg.spsolve(a, rhs))


def _check_grid(path: Path, lines: int, samples: int, opts: _Options) -> None:
    """Size checks done before any pixel is read (so a huge file costs nothing)."""
    if lines < 2 or samples < 2:
        raise DemError(
            f"{path}: the map is {lines} × {samples} cells (lines × samples); a height map needs "
            "at least 2 × 2; use a larger crop of the DEM"
        )
    try:
        check_memory(samples, lines, opts.budget_mb, f"DEM {path}")
    except TerrainError as exc:
        raise DemError(f"{exc} (read_dem(..., memory_budget_mb=...)), or crop the file first") from None


def _pick_band(path: Path, nbands: int, opts: _Options, what: str) -> int:
    if nbands < 1:
        raise DemError(f"{path}: the {what} says it has {nbands} bands; the label's sizes are wrong")
    if opts.band is None:
        if nbands > 1:
            raise DemError(
                f"{path}: the file has {nbands} bands and a height map is one 2-D grid; "
                f"pass band=0 … band={nbands - 1} to choose one"
            )
        return 0
    if opts.band >= nbands:
        raise DemError(f"{path}: band={opts.band} asked for, but the file has {nbands} band(s); use 0 … {nbands - 1}")
    return int(opts.band)


# =========================================================================== sniffing
def _read_head(path: Path, nbytes: int = _LABEL_HEAD_BYTES) -> bytes:
    if not path.exists():
        raise DemError(
            f"{path}: file not found; check the path, or download the DEM with "
            "`lunar-demo terrain fetch URL` (lunar_env.dem.fetch)"
        )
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
        return "tiff"
    if head[:6] == b"\x93NUMPY":
        return "npy"
    text = head[:512].lstrip().upper()
    if text.startswith(b"OBJECT") and b"ISISCUBE" in text.split(b"\n", 1)[0]:
        return "isis"
    ext = path.suffix.lower()
    if text.startswith((b"PDS_VERSION_ID", b"ODL_VERSION_ID", b"CCSD")) or (ext == ".lbl" and b"=" in text[:200]):
        return "pds3-label" if ext == ".lbl" else "pds3-attached"
    if text.startswith((b"<!DOCTYPE HTML", b"<HTML", b"<?XML")):
        raise DemError(
            f"{path}: is a web page / XML document, not a DEM; the download probably returned an "
            "error page; fetch it again (force=True) or download it by hand"
        )
    if ext == ".img":
        return "pds3-detached"
    known = {
        ".tif": "a TIFF (no II*/MM* magic)",
        ".tiff": "a TIFF (no II*/MM* magic)",
        ".cub": "an ISIS3 cube (no 'Object = IsisCube' label at the start)",
        ".npy": "a NumPy .npy file (no \\x93NUMPY magic)",
        ".lbl": "a PDS3 label",
    }
    if ext in known:
        raise DemError(f"{path}: is not {known[ext]}; the file is corrupt or misnamed; fetch it again or check its format")
    raise DemError(
        f"{path}: unknown DEM format (extension {ext or 'none'!r}, starts with {head[:8]!r}); "
        "supported: GeoTIFF .tif/.tiff, PDS3 .img + .lbl, ISIS3 .cub, .npy + .json/.yaml sidecar"
    )


def _siblings(path: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Files beside ``path`` with the same stem and one of ``suffixes``, case-insensitively."""
    stem = path.stem.lower()
    try:
        entries = sorted(path.parent.iterdir())
    except OSError:
        return []
    return [q for q in entries if q.is_file() and q.stem.lower() == stem and q.suffix.lower() in suffixes and q != path]


def _find_label(img: Path) -> Path:
    labels = _siblings(img, (".lbl",))
    if not labels:
        raise DemError(
            f"{img}: a PDS3 image without an attached label, and no detached label "
            f"{img.stem}.LBL beside it; download the .LBL next to the .IMG (fetch() does this)"
        )
    exact = [q for q in labels if q.stem == img.stem]
    return (exact or labels)[0]


# ========================================================================= PVL labels
class _Q(NamedTuple):
    """A PVL value with units, e.g. ``0.118 <KM/PIXEL>``."""

    value: Any
    unit: str


class _Radix(int):
    """A based integer such as ``16#FF7FFFFB#``: a bit pattern, reinterpreted per sample type."""


class _Block:
    """A PVL OBJECT/GROUP: ordered (key, value) items, nested blocks among them."""

    def __init__(self, kind: str, name: str) -> None:
        self.kind = kind
        self.name = name
        self.items: list[tuple[str, Any]] = []

    def get(self, key: str, default: Any = None) -> Any:
        k = key.upper()
        for name, value in self.items:
            if name.upper() == k and not isinstance(value, _Block):
                return value
        return default

    def has(self, key: str) -> bool:
        return self.get(key, _MISSING) is not _MISSING

    def blocks(self) -> Iterator[_Block]:
        for _, value in self.items:
            if isinstance(value, _Block):
                yield value

    def find(self, name: str) -> _Block | None:
        """First nested block called ``name`` (depth first), or None."""
        n = name.upper()
        for b in self.blocks():
            if b.name.upper() == n:
                return b
            hit = b.find(name)
            if hit is not None:
                return hit
        return None

    def find_key(self, key: str) -> Any:
        """First value of ``key`` here or in any nested block."""
        v = self.get(key, _MISSING)
        if v is not _MISSING:
            return v
        for b in self.blocks():
            v = b.find_key(key)
            if v is not _MISSING:
                return v
        return _MISSING

    def keys_deep(self) -> Iterator[str]:
        for name, value in self.items:
            if isinstance(value, _Block):
                yield from value.keys_deep()
            else:
                yield name.upper()


_MISSING: Any = object()

_TOKEN = re.compile(
    r"""(?P<ws>\s+)
      |(?P<comment>/\*.*?\*/|\#[^\n]*|//[^\n]*)
      |(?P<str>"[^"]*")
      |(?P<lit>'[^']*')
      |(?P<unit><[^<>]*>)
      |(?P<punct>[=(){},])
      |(?P<word>[^\s=(){},"'<>]+)""",
    re.S | re.X,
)


class _Tokens:
    def __init__(self, text: str) -> None:
        self.text = text
        self.pos = 0
        self._peeked: tuple[str, str] | None = None

    def _next_raw(self) -> tuple[str, str] | None:
        while self.pos < len(self.text):
            m = _TOKEN.match(self.text, self.pos)
            if m is None:
                raise ValueError(f"unexpected character {self.text[self.pos]!r}")
            self.pos = m.end()
            kind = m.lastgroup or ""
            if kind in ("ws", "comment"):
                continue
            return kind, m.group()
        return None

    def peek(self) -> tuple[str, str] | None:
        if self._peeked is None:
            self._peeked = self._next_raw()
        return self._peeked

    def next(self) -> tuple[str, str] | None:
        tok = self.peek()
        self._peeked = None
        return tok

    def line(self) -> int:
        return self.text.count("\n", 0, self.pos) + 1


def _parse_pvl(text: str, path: Path) -> _Block:
    """Parse a PDS3 ODL / ISIS3 PVL label up to its ``END``; binary after it is never read."""
    toks = _Tokens(text)
    root = _Block("ROOT", "")
    stack = [root]
    try:
        while True:
            tok = toks.next()
            if tok is None:
                raise ValueError("the label ends without an END line")
            kind, word = tok
            if kind != "word":
                raise ValueError(f"expected a keyword, got {word!r}")
            up = word.upper()
            if up == "END":
                break
            if up in ("END_OBJECT", "END_GROUP", "ENDOBJECT", "ENDGROUP"):
                nxt = toks.peek()
                if nxt is not None and nxt[1] == "=":
                    toks.next()
                    toks.next()
                if len(stack) == 1:
                    raise ValueError(f"{word} without a matching OBJECT/GROUP")
                stack.pop()
                continue
            eq = toks.next()
            if eq is None or eq[1] != "=":
                raise ValueError(f"expected '=' after {word!r}")
            if up in ("OBJECT", "GROUP", "BEGIN_OBJECT", "BEGIN_GROUP"):
                name = toks.next()
                if name is None:
                    raise ValueError(f"{word} without a name")
                block = _Block(up, _unquote(name))
                stack[-1].items.append((block.name, block))
                stack.append(block)
                continue
            stack[-1].items.append((word, _parse_value(toks)))
    except ValueError as exc:
        raise DemError(
            f"{path}: cannot parse its PVL label near line {toks.line()} ({exc}); the label is corrupt "
            "or not a PDS3/ISIS3 label; download it again"
        ) from None
    return root


def _unquote(tok: tuple[str, str]) -> str:
    kind, text = tok
    return text[1:-1] if kind in ("str", "lit") else text


def _parse_value(toks: _Tokens) -> Any:
    tok = toks.next()
    if tok is None:
        raise ValueError("a value is missing at the end of the label")
    kind, text = tok
    if kind == "punct" and text in "({":
        close = ")" if text == "(" else "}"
        items: list[Any] = []
        while True:
            nxt = toks.peek()
            if nxt is None:
                raise ValueError(f"unclosed {text!r}")
            if nxt[1] == close:
                toks.next()
                break
            if nxt[1] == ",":
                toks.next()
                continue
            items.append(_parse_value(toks))
        value: Any = items
    elif kind in ("str", "lit"):
        value = text[1:-1]
    elif kind == "word":
        value = _scalar(text)
    else:
        raise ValueError(f"unexpected {text!r} where a value should be")
    nxt = toks.peek()
    if nxt is not None and nxt[0] == "unit":
        toks.next()
        return _Q(value, nxt[1][1:-1].strip())
    return value


def _scalar(word: str) -> Any:
    m = re.fullmatch(r"([+-]?)(\d+)#([0-9A-Za-z]+)#", word)
    if m:
        try:
            v = int(m.group(3), int(m.group(2)))
            return _Radix(-v if m.group(1) == "-" else v)
        except ValueError:
            return word
    try:
        return int(word)
    except ValueError:
        pass
    try:
        return float(word)
    except ValueError:
        return word


def _num(value: Any) -> float | None:
    """The number in a PVL value (units dropped), or None for N/A, strings, sequences."""
    if isinstance(value, _Q):
        value = value.value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _unit(value: Any) -> str:
    return value.unit.upper() if isinstance(value, _Q) else ""


def _label_text(head: bytes) -> str:
    # latin-1 maps every byte, so binary after END never raises while decoding.
    return head.decode("latin-1")


def _length_m(value: Any, default_unit_m: float) -> float | None:
    """A length (or length per pixel) in metres from a PVL value with optional units."""
    v = _num(value)
    if v is None:
        return None
    unit = _unit(value)
    if unit.startswith(("KM", "KILOMET")):
        return v * 1000.0
    if unit.startswith(("M", "METER", "METRE")):
        return v
    return v * default_unit_m


# ============================================================================== GeoTIFF
# EPSG linear unit codes a GeoTIFF may use, in metres.
_LINEAR_UNITS_M = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0, 9036: 1000.0}


def _read_geotiff(path: Path, opts: _Options) -> _Raster:
    import tifffile

    try:
        tif = tifffile.TiffFile(path)
    except Exception as exc:  # tifffile raises several types for a corrupt header
        raise DemError(f"{path}: not a readable TIFF ({exc}); the file is corrupt or truncated; fetch it again") from None
    with tif:
        try:
            page = tif.pages[0]
        except Exception:  # IndexError from an empty / bad first-IFD offset
            raise DemError(
                f"{path}: a TIFF header with no readable image (bad first IFD offset); the file is corrupt; fetch it again"
            ) from None
        dtype = page.dtype
        if dtype is None or dtype.kind not in "iuf":
            raise DemError(
                f"{path}: unknown sample type {dtype} (BitsPerSample/SampleFormat); a DEM needs integer "
                "or float samples; convert it, e.g. `gdal_translate -ot Float32`"
            )
        lines, samples = int(page.imagelength), int(page.imagewidth)
        nbands = int(page.samplesperpixel)
        band = _pick_band(path, nbands, opts, "TIFF")
        if int(getattr(page, "imagedepth", 1) or 1) > 1:
            raise DemError(f"{path}: a 3-D (volumetric) TIFF; a DEM is one 2-D grid; export a single slice")
        _check_grid(path, lines, samples, opts)
        size = path.stat().st_size
        ends = [int(o) + int(c) for o, c in zip(page.dataoffsets, page.databytecounts) if c]
        if not ends or max(ends) > size:
            need = max(ends) if ends else 0
            raise DemError(
                f"{path}: truncated: its tags say the image data ends at byte {need}, but the file has "
                f"{size} bytes; the download was cut short; fetch it again (force=True)"
            )
        try:
            data = page.asarray()
        except Exception as exc:  # decoder errors: corrupt strips/tiles
            raise DemError(f"{path}: cannot decode the image data ({exc}); the file is corrupt; fetch it again") from None
        notes: list[str] = []
        if len(tif.pages) > 1:
            notes.append(f"read the first of {len(tif.pages)} images (the others are overviews/masks)")
        data = np.asarray(data)
        if nbands > 1:
            axis = page.axes.find("S")
            data = np.take(data, band, axis=axis if axis >= 0 else data.ndim - 1)
            notes.append(f"band {band} of {nbands}")
        if data.ndim != 2:
            raise DemError(
                f"{path}: image data has shape {data.shape}, not one 2-D grid; export a single band"
            )
        # Tag values are read while the file is open (tifffile reads some lazily).
        tags = {code: page.tags[code].value for code in (33550, 33922, 34264, 42112, 42113) if code in page.tags}
        geo: dict[str, Any] = {}
        if tif.is_geotiff:
            try:
                geo = dict(tif.geotiff_metadata or {})
            except Exception:  # a broken GeoKey directory: fall back to the raw tags
                notes.append("GeoKey directory unreadable; assumed metres")
    invalid = np.zeros(data.shape, dtype=bool)
    if data.dtype.kind == "f":
        invalid |= np.isnan(data)
    nodata_tag = tags.get(42113)  # GDAL_NODATA, ASCII
    if nodata_tag is not None:
        text = str(nodata_tag).strip().strip("\x00")
        try:
            nodata = float(text)
        except ValueError:
            notes.append(f"GDAL_NODATA {text!r} is not a number; ignored")
        else:
            if not math.isnan(nodata):
                invalid |= _equals(data, nodata)
            notes.append(f"no-data value {text} (GDAL_NODATA)")
    scale, offset = _gdal_scale_offset(tags.get(42112), band)
    if (scale, offset) != (1.0, 0.0):
        notes.append(f"GDAL scale {scale:g}, offset {offset:g}")
    cell, flip, cell_notes = _geotiff_cell(path, tags, geo, opts)
    notes += cell_notes
    unit_m = 1.0
    vunit = geo.get("VerticalUnitsGeoKey")
    if vunit is not None:
        code = int(vunit)
        if code not in _LINEAR_UNITS_M:
            raise DemError(f"{path}: unknown vertical unit code {code} (VerticalUnitsGeoKey); convert the heights to metres")
        unit_m = _LINEAR_UNITS_M[code]
    radius = geo.get("GeogSemiMajorAxisGeoKey")
    kind = {"i": "int", "u": "uint", "f": "float"}[data.dtype.kind] + str(8 * data.dtype.itemsize)
    return _Raster(
        raw=data,
        invalid=invalid,
        cell_m=cell,
        fmt=f"GeoTIFF {kind}",
        scale=scale,
        offset=offset,
        unit_m=unit_m,
        radius_m=float(radius) if radius else LUNAR_RADIUS_M,
        radius_from="GeogSemiMajorAxisGeoKey" if radius else "lunar default",
        flip=flip,
        notes=notes,
    )


def _geotiff_cell(path: Path, tags: dict[int, Any], geo: dict[str, Any], opts: _Options) -> tuple[float, bool, list[str]]:
    """(cell [m], flip rows?, notes) from ModelPixelScale or ModelTransformation."""
    notes: list[str] = []
    flip = True
    scale_tag = tags.get(33550)  # ModelPixelScaleTag
    trans_tag = tags.get(34264)  # ModelTransformationTag
    tie_tag = tags.get(33922)  # ModelTiepointTag
    if scale_tag is not None:
        sx, sy = float(scale_tag[0]), float(scale_tag[1])
        if tie_tag is not None and len(tie_tag) >= 6:
            notes.append(
                f"georeferenced: upper-left corner at projected ({tie_tag[3]:.10g}, {tie_tag[4]:.10g}); "
                "map origin set to (0, 0)"
            )
    elif trans_tag is not None:
        m = [float(v) for v in trans_tag]
        if abs(m[1]) > 1e-12 * abs(m[0]) or abs(m[4]) > 1e-12 * abs(m[5]):
            if opts.cell_m is None:
                raise DemError(f"{path}: the grid is rotated (ModelTransformationTag); warp it north-up first (gdalwarp)")
        sx, sy = abs(m[0]), abs(m[5])
        flip = m[5] < 0  # the usual north-up raster has y decreasing down the rows
    else:
        if opts.cell_m is None:
            raise DemError(
                f"{path}: has no pixel size (no ModelPixelScaleTag 33550 or ModelTransformationTag); "
                "pass cell_m=<metres per pixel> to read_dem"
            )
        notes.append("no georeferencing tags")
        return 0.0, True, notes  # 0: the file gives none; _finish uses the caller's
    model = int(geo.get("GTModelTypeGeoKey", 1) or 1)
    if model == 2:  # geographic: pixel scale in degrees
        radius = float(geo.get("GeogSemiMajorAxisGeoKey") or LUNAR_RADIUS_M)
        per_deg = math.pi * radius / 180.0
        sx, sy = sx * per_deg, sy * per_deg
        notes.append(f"geographic grid: degrees × {per_deg:.6g} m/deg (equatorial; x shrinks with cos(latitude))")
    else:
        code = int(geo.get("ProjLinearUnitsGeoKey", 9001) or 9001)
        if code not in _LINEAR_UNITS_M:
            if opts.cell_m is None:
                raise DemError(
                    f"{path}: unknown linear unit code {code} (ProjLinearUnitsGeoKey); pass cell_m=<metres per pixel>"
                )
        else:
            sx, sy = sx * _LINEAR_UNITS_M[code], sy * _LINEAR_UNITS_M[code]
    if not (sx > 0 and math.isfinite(sx)):
        if opts.cell_m is None:
            raise DemError(f"{path}: pixel size {sx} is not a positive number; pass cell_m=<metres per pixel>")
        return 0.0, flip, notes
    if abs(sx - sy) > 1e-6 * max(sx, sy) and opts.cell_m is None:
        raise DemError(
            f"{path}: pixels are not square ({sx:g} × {sy:g} m); resample to square pixels "
            "(gdalwarp -tr) or pass cell_m=<metres> to accept one size"
        )
    return sx, flip, notes


def _gdal_scale_offset(tag: Any, band: int) -> tuple[float, float]:
    """SCALE / OFFSET items of GDAL's XML metadata tag (42112), for ``band``."""
    if tag is None:
        return 1.0, 0.0
    xml = str(tag)
    found: dict[str, float] = {}
    for role in ("scale", "offset"):
        best: float | None = None
        for m in re.finditer(r"<Item\s+([^>]*)>([^<]*)</Item>", xml):
            attrs = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
            if attrs.get("role", attrs.get("name", "")).lower() != role:
                continue
            try:
                v = float(m.group(2))
            except ValueError:
                continue
            if attrs.get("sample", "0") == str(band) or best is None:
                best = v
        if best is not None:
            found[role] = best
    return found.get("scale", 1.0), found.get("offset", 0.0)


def _equals(data: np.ndarray, value: float) -> np.ndarray:
    """Cells equal to a no-data value, compared in the data's own type (as GDAL does)."""
    if data.dtype.kind in "iu":
        info = np.iinfo(data.dtype)
        if value != int(value) or not (info.min <= value <= info.max):
            return np.zeros(data.shape, dtype=bool)
        return data == data.dtype.type(int(value))
    return data == data.dtype.type(value)


# ================================================================================= PDS3
_PDS_TYPES: dict[str, tuple[str, str]] = {
    # SAMPLE_TYPE → (byte order, kind)
    "MSB_INTEGER": (">", "i"),
    "SUN_INTEGER": (">", "i"),
    "MAC_INTEGER": (">", "i"),
    "INTEGER": (">", "i"),
    "LSB_INTEGER": ("<", "i"),
    "PC_INTEGER": ("<", "i"),
    "VAX_INTEGER": ("<", "i"),
    "MSB_UNSIGNED_INTEGER": (">", "u"),
    "SUN_UNSIGNED_INTEGER": (">", "u"),
    "MAC_UNSIGNED_INTEGER": (">", "u"),
    "UNSIGNED_INTEGER": (">", "u"),
    "LSB_UNSIGNED_INTEGER": ("<", "u"),
    "PC_UNSIGNED_INTEGER": ("<", "u"),
    "VAX_UNSIGNED_INTEGER": ("<", "u"),
    "IEEE_REAL": (">", "f"),
    "FLOAT": (">", "f"),
    "REAL": (">", "f"),
    "SUN_REAL": (">", "f"),
    "MAC_REAL": (">", "f"),
    "PC_REAL": ("<", "f"),
}

# Keys whose (raw) values mark no-data in PDS3 images, ISIS exports' included.
_PDS_NODATA_KEYS = (
    "MISSING_CONSTANT",
    "MISSING",
    "NULL",
    "INVALID_CONSTANT",
    "CORE_NULL",
    "CORE_LOW_REPR_SATURATION",
    "CORE_LOW_INSTR_SATURATION",
    "CORE_HIGH_REPR_SATURATION",
    "CORE_HIGH_INSTR_SATURATION",
    "LOW_REPR_SATURATION",
    "LOW_INSTR_SATURATION",
    "HIGH_REPR_SATURATION",
    "HIGH_INSTR_SATURATION",
)


def _read_pds3(path: Path, label_path: Path, *, data_hint: Path | None, opts: _Options) -> _Raster:
    """Read a PDS3 IMAGE, from an attached label (label_path == data) or a detached one."""
    head = _read_head(label_path)
    label = _parse_pvl(_label_text(head), label_path)
    image = label.find("IMAGE")
    if image is None:
        raise DemError(
            f"{label_path}: the PDS3 label has no OBJECT = IMAGE (ISIS2 QUBEs and tables are not "
            "supported); give the label of a PDS3 image, or convert the file to GeoTIFF"
        )
    data_path, offset, notes = _pds3_pointer(label_path, label, data_hint)
    where = f"{label_path}" if data_path == label_path else f"{data_path} (label {label_path.name})"

    def need_int(key: str, default: int | None = None) -> int:
        v = image.get(key, _MISSING)
        if v is _MISSING:
            if default is not None:
                return default
            raise DemError(f"{where}: the IMAGE object has no {key}; the label is incomplete; download it again")
        n = _num(v)
        if n is None or n != int(n):
            raise DemError(f"{where}: {key} = {v!r} is not an integer; the label is corrupt")
        return int(n)

    lines, samples = need_int("LINES"), need_int("LINE_SAMPLES")
    bits = need_int("SAMPLE_BITS")
    nbands = need_int("BANDS", 1)
    prefix, suffix = need_int("LINE_PREFIX_BYTES", 0), need_int("LINE_SUFFIX_BYTES", 0)
    if lines <= 0 or samples <= 0 or prefix < 0 or suffix < 0:
        raise DemError(
            f"{where}: the label's sizes (LINES {lines}, LINE_SAMPLES {samples}) do not describe an image; "
            "the label is wrong"
        )
    stype = str(image.get("SAMPLE_TYPE", "")).upper().replace(" ", "_")
    if stype not in _PDS_TYPES:
        hint = " (VAX floats are not supported; convert to IEEE_REAL)" if stype == "VAX_REAL" else ""
        raise DemError(
            f"{where}: unknown SAMPLE_TYPE {stype or 'missing'!r}{hint}; supported: "
            + ", ".join(sorted(_PDS_TYPES))
        )
    order, kind = _PDS_TYPES[stype]
    if bits not in ((32, 64) if kind == "f" else (8, 16, 32, 64)):
        raise DemError(f"{where}: unknown sample type: SAMPLE_TYPE {stype} with SAMPLE_BITS {bits}; the label is wrong")
    dtype = np.dtype(f"{order if bits > 8 else '|'}{kind}{bits // 8}")
    band = _pick_band(path, nbands, opts, "label")
    _check_grid(data_path, lines, samples, opts)

    storage = str(image.get("BAND_STORAGE_TYPE", "BAND_SEQUENTIAL")).upper()
    bps = dtype.itemsize
    if storage == "SAMPLE_INTERLEAVED":
        line_bytes = prefix + samples * nbands * bps + suffix
        total = lines * line_bytes
    else:
        line_bytes = prefix + samples * bps + suffix
        total = lines * nbands * line_bytes
    size = data_path.stat().st_size
    if size < offset + total:
        raise DemError(
            f"{where}: truncated: the label says the image needs {total} bytes from byte {offset} "
            f"({lines} lines × {samples} samples × {bps} B{f' × {nbands} bands' if nbands > 1 else ''}), "
            f"but the file has {size} bytes; the download was cut short (fetch again with force=True) "
            "or the label belongs to another file"
        )
    pointers = [k for k in label.keys_deep() if k.startswith("^")]
    detached = data_path != label_path
    if detached and set(pointers) <= {"^IMAGE", "^IMAGE_HEADER"} and size - offset - total >= line_bytes:
        raise DemError(
            f"{where}: the label's sizes do not match the data: LINES {lines} × LINE_SAMPLES {samples} × "
            f"{bps} B = {total} bytes, but the file holds {size - offset} bytes after the image offset; "
            "the label belongs to another product or its sizes are wrong; get the matching .LBL"
        )
    try:
        with open(data_path, "rb") as f:
            if storage == "BAND_SEQUENTIAL":
                f.seek(offset + band * lines * line_bytes)
                buf = f.read(lines * line_bytes)
                rows = np.frombuffer(buf, np.uint8).reshape(lines, line_bytes)[:, prefix : prefix + samples * bps]
                raw = np.ascontiguousarray(rows).view(dtype).reshape(lines, samples)
            elif storage == "LINE_INTERLEAVED":
                f.seek(offset)
                buf = f.read(total)
                rows = np.frombuffer(buf, np.uint8).reshape(lines, nbands, line_bytes)[:, band, prefix : prefix + samples * bps]
                raw = np.ascontiguousarray(rows).view(dtype).reshape(lines, samples)
            elif storage == "SAMPLE_INTERLEAVED":
                f.seek(offset)
                buf = f.read(total)
                rows = np.frombuffer(buf, np.uint8).reshape(lines, line_bytes)[:, prefix : prefix + samples * nbands * bps]
                raw = np.ascontiguousarray(np.ascontiguousarray(rows).view(dtype).reshape(lines, samples, nbands)[:, :, band])
            else:
                raise DemError(f"{where}: unknown BAND_STORAGE_TYPE {storage!r}; the label is wrong")
    except OSError as exc:
        raise DemError(f"{data_path}: cannot be read ({exc.strerror or exc}); check its permissions") from exc

    invalid = np.isnan(raw) if kind == "f" else np.zeros(raw.shape, dtype=bool)
    for key in _PDS_NODATA_KEYS:
        v = image.get(key, _MISSING)
        if v is _MISSING:
            continue
        value = _nodata_value(v, dtype)
        if value is None:
            continue
        hit = _equals(raw, value)
        if hit.any() or key == "MISSING_CONSTANT":
            notes.append(f"no-data {key} = {_fmt_raw(v)}")
        invalid |= hit

    scale = _num(image.get("SCALING_FACTOR", 1.0))
    offset_v = _num(image.get("OFFSET", 0.0))
    scale = 1.0 if scale is None else scale
    offset_v = 0.0 if offset_v is None else offset_v
    proj = label.find("IMAGE_MAP_PROJECTION")
    radius_m, radius_from = LUNAR_RADIUS_M, "lunar default"
    if proj is not None:
        # PDS3 gives radii in km (A_AXIS_RADIUS unit KM by the data dictionary).
        r = _length_m(proj.get("A_AXIS_RADIUS"), 1000.0)
        if r:
            radius_m, radius_from = r, "A_AXIS_RADIUS"
    unit_m = _pds3_unit(where, image.get("UNIT"), offset_v, radius_m, notes)
    cell = _pds3_cell(where, proj, radius_m, opts, notes)
    notes.insert(0, f"{stype} {bits}-bit, {lines} × {samples}, height = raw × {scale:g} + {offset_v:.10g}")
    return _Raster(
        raw=raw,
        invalid=invalid,
        cell_m=cell,
        fmt="PDS3 image" + (f" {data_path.name} + {label_path.name}" if detached else ""),
        scale=scale,
        offset=offset_v,
        unit_m=unit_m,
        radius_m=radius_m,
        radius_from=radius_from,
        notes=notes,
    )


def _pds3_pointer(label_path: Path, label: _Block, data_hint: Path | None) -> tuple[Path, int, list[str]]:
    """(data file, byte offset, notes) from ``^IMAGE`` (records are 1-based, as are <BYTES>)."""
    notes: list[str] = []
    ptr = label.find_key("^IMAGE")
    rec_bytes = _num(label.find_key("RECORD_BYTES"))  # None when absent
    fname: str | None = None
    loc: Any = None
    if ptr is _MISSING:
        if data_hint is None or data_hint == label_path:
            raise DemError(
                f"{label_path}: the PDS3 label has no ^IMAGE pointer, so the image cannot be found; the label is incomplete"
            )
        notes.append("no ^IMAGE pointer: image at the start of the data file")
        return data_hint, 0, notes
    if isinstance(ptr, str):
        fname = ptr
    elif isinstance(ptr, list) and ptr and isinstance(ptr[0], str):
        fname = ptr[0]
        loc = ptr[1] if len(ptr) > 1 else None
    else:
        loc = ptr
    if data_hint is not None:
        data = data_hint  # the file the caller named wins over the label's name for it
    elif fname is not None:
        data = _resolve_data_file(label_path, fname)
    else:
        data = label_path
    if fname is not None and data.name.lower() != Path(fname).name.lower():
        notes.append(f"label names {fname}; read {data.name}")
    if loc is None:
        return data, 0, notes
    n = _num(loc)
    if n is None or n < 1 or n != int(n):
        raise DemError(f"{label_path}: ^IMAGE = {ptr!r} is not a valid pointer; the label is corrupt")
    if _unit(loc) == "BYTES":
        return data, int(n) - 1, notes
    if not rec_bytes or rec_bytes <= 0:
        raise DemError(
            f"{label_path}: ^IMAGE points to record {int(n)} but the label has no valid RECORD_BYTES; "
            "the label is incomplete; download it again"
        )
    notes.append(f"image at record {int(n)} × RECORD_BYTES {int(rec_bytes)}")
    return data, (int(n) - 1) * int(rec_bytes), notes


def _resolve_data_file(label_path: Path, fname: str) -> Path:
    """The data file a label names: beside it or below its folder, never elsewhere.

    A label is data from the internet; ``^IMAGE = "../../../etc/passwd"`` (or an absolute
    path, or a sub-folder that is a link out of the label's folder) must not open that file.
    """
    folder = label_path.parent
    exact = folder / fname
    try:
        inside = not Path(fname).is_absolute() and exact.parent.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError, ValueError):
        inside = False
    if not inside:
        raise DemError(
            f"{label_path}: the label's ^IMAGE names {fname!r}, which is outside the label's folder; only a data "
            "file beside the label (or below its folder) is read: put the .IMG next to the label and name it there"
        )
    if exact.is_file():
        return exact
    low = Path(fname).name.lower()
    try:
        for q in sorted(label_path.parent.iterdir()):
            if q.name.lower() == low and q.is_file():
                return q
    except OSError:
        pass
    raise DemError(
        f"{label_path}: the label's ^IMAGE names {fname}, which is not beside the label; "
        "download the .IMG into the same folder"
    )


def _pds3_unit(where: str, unit: Any, offset: float, radius_m: float, notes: list[str]) -> float:
    if isinstance(unit, str) and unit.strip().upper() not in ("", "N/A", "NONE", "UNK"):
        u = unit.strip().upper()
        if u in ("M", "METER", "METERS", "METRE", "METRES"):
            return 1.0
        if u in ("KM", "KILOMETER", "KILOMETERS", "KILOMETRE", "KILOMETRES"):
            notes.append("heights in km (UNIT), converted to metres")
            return 1000.0
        raise DemError(f"{where}: unknown vertical UNIT {unit!r}; a DEM needs METER or KILOMETER heights; fix the label's UNIT")
    if abs(offset * 1000.0 - radius_m) < 0.01 * radius_m:
        notes.append(f"no UNIT in the label; OFFSET {offset:g} is the radius in km, so heights are km")
        return 1000.0
    notes.append("no UNIT in the label; heights taken as metres")
    return 1.0


def _pds3_cell(where: str, proj: _Block | None, radius_m: float, opts: _Options, notes: list[str]) -> float:
    if proj is not None:
        ms = proj.get("MAP_SCALE")
        if _num(ms):
            if not _unit(ms):
                notes.append("MAP_SCALE has no unit; km/pixel assumed (PDS3 standard)")
            cell = _length_m(ms, 1000.0)
            if cell and cell > 0:
                return cell
        mr = _num(proj.get("MAP_RESOLUTION"))
        if mr and mr > 0:
            notes.append(f"cell from MAP_RESOLUTION {mr:g} px/deg at radius {radius_m:.10g} m")
            return 2.0 * math.pi * radius_m / 360.0 / mr
    if opts.cell_m is None:
        raise DemError(
            f"{where}: the label gives no pixel size (no MAP_SCALE or MAP_RESOLUTION in "
            "IMAGE_MAP_PROJECTION); pass cell_m=<metres per pixel> to read_dem"
        )
    return 0.0  # the label gives none; _finish uses the caller's cell_m


def _nodata_value(v: Any, dtype: np.dtype) -> float | None:
    """A label's no-data constant as a raw sample value; based integers are bit patterns."""
    if isinstance(v, list):
        return None
    if isinstance(v, _Radix):
        bits = int(v) & ((1 << (8 * dtype.itemsize)) - 1)
        pattern = np.array([bits], dtype=f"u{dtype.itemsize}")
        return float(pattern.view(dtype.newbyteorder("="))[0])
    return _num(v)


def _fmt_raw(v: Any) -> str:
    return f"16#{int(v):X}#" if isinstance(v, _Radix) else f"{_num(v):g}"


# ================================================================================ ISIS3
# ISIS3 pixel types → (numpy kind+size, valid min, valid max); values outside are the
# special pixels NULL, LRS, LIS, HIS, HRS (ISIS SpecialPixel.h).
_ISIS_TYPES: dict[str, tuple[str, float, float]] = {
    "UNSIGNEDBYTE": ("u1", 1, 254),
    "SIGNEDWORD": ("i2", -32752, 32767),
    "UNSIGNEDWORD": ("u2", 3, 65522),
    "SIGNEDINTEGER": ("i4", -8388614, 2147483647),
    "UNSIGNEDINTEGER": ("u4", 3, 4294967292),
    # Real: VALID_MIN4 is the float with bits 0xFF7FFFFA; the specials lie below it.
    "REAL": ("f4", float(np.array([0xFF7FFFFA], np.uint32).view(np.float32)[0]), float(np.finfo(np.float32).max)),
    "DOUBLE": ("f8", float(np.array([0xFFEFFFFFFFFFFFFA], np.uint64).view(np.float64)[0]), float(np.finfo(np.float64).max)),
}


def _read_isis(path: Path, opts: _Options) -> _Raster:
    label = _parse_pvl(_label_text(_read_head(path)), path)
    cube = label.find("IsisCube")
    core = cube.find("Core") if cube is not None else None
    if cube is None or core is None:
        raise DemError(f"{path}: the ISIS3 label has no Object = IsisCube / Object = Core; the label is corrupt")
    dims = core.find("Dimensions")
    pixels = core.find("Pixels")
    if dims is None or pixels is None:
        raise DemError(f"{path}: the ISIS3 Core has no Group = Dimensions / Group = Pixels; the label is corrupt")
    if core.has("^Core"):
        raise DemError(f"{path}: a detached ISIS3 label (^Core); attach it with ISIS `cubeatt`, or give the data cube")

    def need_int(block: _Block, key: str, default: int | None = None) -> int:
        v = block.get(key, _MISSING)
        if v is _MISSING:
            if default is not None:
                return default
            raise DemError(f"{path}: the ISIS3 label has no {key} in {block.name}; the label is incomplete")
        n = _num(v)
        if n is None or n != int(n):
            raise DemError(f"{path}: {key} = {v!r} in {block.name} is not an integer; the label is corrupt")
        return int(n)

    samples, lines = need_int(dims, "Samples"), need_int(dims, "Lines")
    nbands = need_int(dims, "Bands", 1)
    start = need_int(core, "StartByte") - 1  # ISIS byte positions are 1-based
    if samples <= 0 or lines <= 0 or start < 0:
        raise DemError(
            f"{path}: the label's sizes (Samples {samples}, Lines {lines}, StartByte {start + 1}) do not describe a cube"
        )
    ptype = str(pixels.get("Type", "")).upper()
    if ptype not in _ISIS_TYPES:
        raise DemError(
            f"{path}: unknown pixel Type {pixels.get('Type')!r}; supported: UnsignedByte, SignedWord, "
            "UnsignedWord, SignedInteger, UnsignedInteger, Real, Double"
        )
    code, vmin, vmax = _ISIS_TYPES[ptype]
    order = str(pixels.get("ByteOrder", "Lsb")).upper()
    if order not in ("LSB", "MSB"):
        raise DemError(f"{path}: unknown ByteOrder {pixels.get('ByteOrder')!r}; expected Lsb or Msb")
    dtype = np.dtype(("<" if order == "LSB" else ">") + code)
    band = _pick_band(path, nbands, opts, "label")
    _check_grid(path, lines, samples, opts)

    fmt = str(core.get("Format", "Tile")).upper()
    bps = dtype.itemsize
    if fmt == "TILE":
        ts, tl = need_int(core, "TileSamples"), need_int(core, "TileLines")
        if ts <= 0 or tl <= 0:
            raise DemError(f"{path}: TileSamples {ts} / TileLines {tl} are not positive; the label is corrupt")
        ntc, ntr = -(-samples // ts), -(-lines // tl)  # edge tiles are padded to full size
        band_bytes = ntr * ntc * tl * ts * bps
    elif fmt == "BANDSEQUENTIAL":
        ts = tl = ntc = ntr = 0
        band_bytes = lines * samples * bps
    else:
        raise DemError(f"{path}: unknown cube Format {core.get('Format')!r}; expected Tile or BandSequential")
    core_bytes = nbands * band_bytes
    size = path.stat().st_size
    if size < start + core_bytes:
        raise DemError(
            f"{path}: truncated: the label says the cube needs {core_bytes} bytes from byte {start + 1} "
            f"({lines} lines × {samples} samples × {bps} B{f', {fmt.title()} layout' if fmt == 'TILE' else ''}), "
            f"but the file has {size} bytes; the download was cut short; fetch it again (force=True)"
        )
    # Other objects (History, Table, OriginalLabel) must lie outside the pixel data;
    # one inside it means the label's sizes are wrong for this file.
    for b in label.blocks():
        sb = _num(b.get("StartByte"))
        if b is not cube and sb is not None and start <= sb - 1 < start + core_bytes:
            raise DemError(
                f"{path}: the label's sizes do not match the data: Object {b.name} starts at byte "
                f"{int(sb)}, inside the {core_bytes}-byte pixel data from byte {start + 1}; "
                "the label's Samples/Lines/Type are wrong for this file"
            )
    label_bytes = _num(label.find("Label").get("Bytes")) if label.find("Label") is not None else None
    if label_bytes is not None and label_bytes > start:
        raise DemError(
            f"{path}: the label's sizes do not match the data: the label ({int(label_bytes)} bytes) overlaps "
            f"the pixels at byte {start + 1}"
        )
    try:
        with open(path, "rb") as f:
            f.seek(start + band * band_bytes)
            buf = f.read(band_bytes)
    except OSError as exc:
        raise DemError(f"{path}: cannot be read ({exc.strerror or exc}); check its permissions") from exc
    arr = np.frombuffer(buf, dtype=dtype)
    if fmt == "TILE":
        # Tiles run left to right, top to bottom; each tile is tl lines of ts samples.
        raw = arr.reshape(ntr, ntc, tl, ts).transpose(0, 2, 1, 3).reshape(ntr * tl, ntc * ts)[:lines, :samples]
        raw = np.ascontiguousarray(raw)
    else:
        raw = arr.reshape(lines, samples)
    invalid = (raw < vmin) | (raw > vmax)
    if dtype.kind == "f":
        invalid |= np.isnan(raw)

    base = _num(pixels.get("Base", 0.0)) or 0.0
    mult = _num(pixels.get("Multiplier", 1.0))
    mult = 1.0 if mult is None else mult
    notes = [
        f"{pixels.get('Type')} {order.title()}, {fmt.title()} layout, {lines} × {samples}, "
        f"height = {base:.10g} + {mult:g} × DN"
    ]
    if invalid.any():
        notes.append("ISIS special pixels (NULL, LRS, LIS, HIS, HRS) are no-data")
    notes.append("vertical unit: metres (ISIS DEM convention)")
    mapping = cube.find("Mapping")
    radius_m, radius_from = LUNAR_RADIUS_M, "lunar default"
    cell: float | None = None
    if mapping is not None:
        r = _length_m(mapping.get("EquatorialRadius"), 1.0)
        if r:
            radius_m, radius_from = r, "Mapping EquatorialRadius"
        res = mapping.get("PixelResolution")
        if _num(res):
            cell = _length_m(res, 1.0)
            if mapping.get("ProjectionName"):
                notes.append(f"{mapping.get('ProjectionName')} projection; PixelResolution is the true scale at its centre")
        else:
            ppd = _num(mapping.get("Scale"))
            if ppd and ppd > 0:
                cell = 2.0 * math.pi * radius_m / 360.0 / ppd
                notes.append(f"cell from Scale {ppd:g} px/deg at radius {radius_m:.10g} m")
    if not cell or cell <= 0:
        if opts.cell_m is None:
            raise DemError(
                f"{path}: the cube has no Group = Mapping PixelResolution or Scale; pass "
                "cell_m=<metres per pixel> to read_dem"
            )
        cell = 0.0  # the label gives none; _finish uses the caller's cell_m
    return _Raster(
        raw=raw,
        invalid=invalid,
        cell_m=float(cell),
        fmt="ISIS3 cube",
        scale=mult,
        offset=base,
        unit_m=1.0,
        radius_m=radius_m,
        radius_from=radius_from,
        notes=notes,
    )


# ============================================================================ .npy
_SIDECAR_SUFFIXES = (".json", ".yaml", ".yml")
_SIDECAR_KEYS = {
    "cell_m": "[m] grid spacing (required)",
    "origin": "[m] world [x, y] of heights[0, 0]",
    "source": "where the data came from",
    "nodata": "raw value marking no-data (NaN always is)",
    "units": "vertical units: m (default) or km",
    "kind": "real, procedural or real+procedural (default real)",
    "resolution_m": "[m/px] native resolution of the source",
    "vertical_scale": "heights already multiplied by this",
    "horizontal_scale": "cell already multiplied by this",
    "nodata_fraction": "fraction of cells filled earlier",
    "seed": "procedural seed",
    "notes": "list of processing notes",
    "counts": "feature counts, e.g. {craters: 12}",
    "description": "free text",
}


_NPY_UNITS = {"m": 1.0, "metre": 1.0, "meter": 1.0, "metres": 1.0, "meters": 1.0, "km": 1000.0, "kilometre": 1000.0, "kilometer": 1000.0}


def _sidecars(npy: Path) -> list[Path]:
    return _siblings(npy, _SIDECAR_SUFFIXES)


def _read_npy(path: Path, opts: _Options) -> HeightMap:
    sides = _sidecars(path)
    if not sides:
        raise DemError(
            f"{path}: a .npy DEM needs a sidecar {path.stem}.json (or .yaml) giving at least "
            '{"cell_m": <metres per cell>}; write one, or save the map with lunar_env.dem.save_npy'
        )
    if len(sides) > 1:
        raise DemError(f"{path}: several sidecars ({', '.join(q.name for q in sides)}); keep exactly one")
    side = sides[0]
    meta = _load_sidecar(path, side)
    # Header first: sizes and type are checked before any data is touched.
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = reader(f)
            data_start = f.tell()
    except (ValueError, OSError, SyntaxError) as exc:
        raise DemError(f"{path}: not a readable .npy file ({exc}); the file is corrupt; save it again") from None
    if dtype.hasobject or dtype.fields is not None or dtype.kind not in "iuf":
        raise DemError(f"{path}: unknown sample type {dtype}; a DEM .npy holds integer or float heights; save it as float32")
    if len(shape) == 3:
        band = _pick_band(path, int(shape[0]), opts, ".npy array")
    elif len(shape) != 2:
        raise DemError(f"{path}: the array has shape {shape}; a height map is one 2-D (rows, cols) array")
    else:
        band = None
    ny, nx = int(shape[-2]), int(shape[-1])
    _check_grid(path, ny, nx, opts)
    need = data_start + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    size = path.stat().st_size
    if size < need:
        raise DemError(
            f"{path}: truncated: its header says {shape} {dtype} ({need} bytes), but the file has "
            f"{size} bytes; save or copy it again"
        )
    arr = np.load(path, mmap_mode="r", allow_pickle=False)
    raw = np.array(arr[band] if band is not None else arr)
    del arr  # release the memory map (Windows cannot replace a mapped file)

    cell = meta.get("cell_m") if opts.cell_m is None else opts.cell_m
    if isinstance(cell, bool) or not isinstance(cell, (int, float)) or not (math.isfinite(cell) and cell > 0):
        raise DemError(f"{side}: cell_m must be a positive number of metres, got {cell!r}; set it in the sidecar")
    origin = meta.get("origin", [0.0, 0.0])
    if (
        not isinstance(origin, (list, tuple))
        or len(origin) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)
    ):
        raise DemError(f"{side}: origin must be [x, y] in metres, got {origin!r}")
    units = str(meta.get("units", "m")).strip().lower()
    unit_m = _NPY_UNITS.get(units)
    if unit_m is None:
        raise DemError(f"{side}: units {meta.get('units')!r} unknown; use 'm' or 'km'")

    invalid = np.isnan(raw) if raw.dtype.kind == "f" else np.zeros(raw.shape, dtype=bool)
    nodata = meta.get("nodata")
    if nodata is not None:
        try:
            nd = float(nodata)
        except (TypeError, ValueError):
            raise DemError(f"{side}: nodata {nodata!r} is not a number; use a number or 'nan'") from None
        if not math.isnan(nd):
            invalid |= _equals(raw, nd)
    if invalid.all():
        raise DemError(f"{path}: every one of its {raw.size} cells is no-data; the file holds no heights")
    if raw.dtype == np.float32 and unit_m == 1.0:
        heights = raw.copy()  # the save_npy round trip: bit for bit
    else:
        heights = _scale_to_metres(raw, unit_m, 0.0)
    heights[invalid] = np.nan
    nonfinite = ~np.isfinite(heights) & ~invalid
    if nonfinite.any():
        raise DemError(
            f"{path}: {int(nonfinite.sum())} cells are NaN or ±inf after scaling; "
            "declare their value as 'nodata' in the sidecar or fix the array"
        )
    heights, frac, fill_note = _fill(path, heights, invalid, opts.fill)

    kind = str(meta.get("kind", "real"))
    if kind not in ("real", "procedural", "real+procedural"):
        raise DemError(f"{side}: kind {kind!r} unknown; use real, procedural or real+procedural")
    notes = [str(n) for n in meta.get("notes", []) or []]
    src = meta.get("source")
    if src and str(src) != str(path):
        notes.append(f"sidecar source: {src}")
    if units != "m" and unit_m != 1.0:
        notes.append("heights in km (sidecar units), converted to metres")
    if opts.cell_m is not None:
        notes.append(f"cell size {opts.cell_m:g} m given by the caller")
    if fill_note:
        notes.append(fill_note)
    counts = meta.get("counts") or {}
    prov = Provenance(
        source=str(path),
        kind=kind,
        resolution_m=float(meta.get("resolution_m", cell) or cell),
        vertical_scale=float(meta.get("vertical_scale", 1.0)),
        horizontal_scale=float(meta.get("horizontal_scale", 1.0)),
        nodata_fraction=frac if frac else float(meta.get("nodata_fraction", 0.0) or 0.0),
        seed=None if meta.get("seed") is None else int(meta["seed"]),
        notes=tuple(notes),
        counts={str(k): int(v) for k, v in dict(counts).items()},
    )
    return HeightMap(heights, float(cell), (float(origin[0]), float(origin[1])), prov)


def _load_sidecar(npy: Path, side: Path) -> dict[str, Any]:
    try:
        text = side.read_text(encoding="utf-8")
    except OSError as exc:
        raise DemError(f"{side}: the sidecar of {npy.name} cannot be read ({exc.strerror or exc})") from exc
    try:
        if side.suffix.lower() == ".json":
            meta = json.loads(text)
        else:
            import yaml

            meta = yaml.safe_load(text)
    except Exception as exc:  # json.JSONDecodeError / yaml.YAMLError
        raise DemError(f"{side}: the sidecar of {npy.name} is not valid {side.suffix[1:].upper()} ({exc}); fix it") from None
    if not isinstance(meta, dict):
        raise DemError(f"{side}: the sidecar must be a mapping with at least cell_m, got {type(meta).__name__}")
    unknown = sorted(set(meta) - set(_SIDECAR_KEYS))
    if unknown:
        raise DemError(f"{side}: unknown sidecar key(s) {', '.join(map(str, unknown))}; valid keys: {', '.join(_SIDECAR_KEYS)}")
    if "cell_m" not in meta:
        raise DemError(f"{side}: the sidecar has no cell_m; add 'cell_m: <metres per cell>'")
    return meta


def _write_temp(target: Path, write: Any) -> Path:
    """Write through ``write(file)`` into a temp file beside ``target``; returns its path."""
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        _chmod_like_open(Path(tmp))
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def _chmod_like_open(path: Path) -> None:
    """Give a mkstemp file (always 0600) the mode ``open()`` would have: 0666 less the umask."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


# ============================================================================== fetch
def _url_file_name(url: str) -> str:
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme not in ("http", "https", "file"):
        raise DemError(f"{url}: not an http(s):// or file:// URL, nor a name in KNOWN_DEMS ({', '.join(KNOWN_DEMS)})")
    name = urllib.parse.unquote(parsed.path.rsplit("/", 1)[-1])
    if not name or name in (".", "..") or parsed.path.endswith("/"):
        raise DemError(f"{url}: names a folder, not a file; pick one DEM file (tile) inside it and fetch that URL")
    return name


def _download(url: str, dest: Path, timeout_s: float) -> None:
    """Stream ``url`` to a ``.part`` temp beside ``dest``, then rename it into place."""
    req = urllib.request.Request(url, headers={"User-Agent": "lunar-demo/0.1 (DEM fetch)"})
    fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".part")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as out:
            with urllib.request.urlopen(req, timeout=timeout_s) as resp:
                expected = resp.headers.get("Content-Length")
                shutil.copyfileobj(resp, out, length=1 << 20)
                got = out.tell()
            out.flush()
            os.fsync(out.fileno())
        _chmod_like_open(tmp)
        if expected is not None and expected.isdigit() and got != int(expected):
            raise DemError(f"{url}: download incomplete ({got} of {expected} bytes); fetch again")
        os.replace(tmp, dest)
    except DemError:
        tmp.unlink(missing_ok=True)
        raise
    except (urllib.error.URLError, OSError, ValueError) as exc:
        tmp.unlink(missing_ok=True)
        reason = getattr(exc, "reason", None) or exc
        raise DemError(
            f"{url}: download failed ({reason}); check the URL and the network, or download the file "
            f"by hand to {dest}"
        ) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _fetch_label_sibling(url: str, dest: Path, *, force: bool, timeout_s: float) -> None:
    """For a PDS3 ``.IMG``, fetch its detached ``.LBL`` too (best effort)."""
    if dest.suffix.lower() != ".img":
        return
    if not force and _siblings(dest, (".lbl",)):
        return
    parsed = urllib.parse.urlparse(url)
    stem = parsed.path[: -len(dest.suffix)]
    # Same case as the image's extension first: PDS archives are usually all upper case.
    exts = (".LBL", ".lbl") if dest.suffix.isupper() else (".lbl", ".LBL")
    for ext in exts:
        label_url = urllib.parse.urlunparse(parsed._replace(path=stem + ext))
        try:
            _download(label_url, dest.with_suffix(ext), timeout_s)
            return
        except DemError:
            continue
