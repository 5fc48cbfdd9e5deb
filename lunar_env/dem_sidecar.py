"""The project's own DEM format: a ``.npy`` height map with a ``.json`` (or ``.yaml``)
sidecar giving its cell size, origin, units and provenance. :func:`save_npy` writes the
pair atomically and :func:`read_npy` reads it back bit for bit; :func:`lunar_env.dem.read_dem`
reads it like any other DEM (and ``lunar_env.dem.save_npy`` is this module's)."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .dem import (_UNITS_M, DemError, _check_finite, _check_grid, _equals, _fill, _Options, _scale_to_metres,
                  _siblings)
from .dem_fetch import chmod_like_open
from .terrain import HeightMap, Provenance

# ============================================================================ .npy + sidecar
_SIDECAR_SUFFIXES = (".json", ".yaml", ".yml")
# cell_m [m] (required); origin [m] world [x, y] of heights[0, 0]; nodata: raw value (NaN
# always is); units m (default) or km; kind real | procedural | real+procedural; the rest
# are the provenance fields save_npy writes; description is free text.
_SIDECAR_KEYS = ("cell_m", "origin", "source", "nodata", "units", "kind", "resolution_m", "vertical_scale",
                 "horizontal_scale", "nodata_fraction", "seed", "notes", "counts", "description")



def save_npy(hm: HeightMap, path: str | os.PathLike[str]) -> Path:
    """Write a height map as ``<stem>.npy`` + ``<stem>.json`` that :func:`read_dem` reads back.

    Both go to temporary files beside the targets, moved into place with ``os.replace``:
    a crash never leaves a half-written file under the real name. The sidecar records
    cell, origin and the whole provenance (kind included), so procedural terrain saved
    here is never read back as real data. Returns the ``.npy`` path (``.npy`` appended
    to another suffix).

    Raises:
        DemError: a ``.yaml``/``.yml`` sidecar of the same stem exists (two sidecars
            would be ambiguous), or the files cannot be written.
    """
    p = Path(path).expanduser()
    p = p if p.suffix.lower() == ".npy" else p.with_name(p.name + ".npy")
    side = p.with_suffix(".json")
    others = [q for q in _siblings(p, _SIDECAR_SUFFIXES) if q.suffix.lower() != ".json"]
    if others:
        raise DemError(f"{p}: a sidecar {others[0]} already describes this file; remove it first, so "
                       f"that {side.name} is the only sidecar")
    pv = hm.provenance
    meta = {"cell_m": float(hm.cell), "origin": [float(hm.origin[0]), float(hm.origin[1])], "units": "m",
            "source": pv.source, "kind": pv.kind, "resolution_m": float(pv.resolution_m),
            "vertical_scale": float(pv.vertical_scale), "horizontal_scale": float(pv.horizontal_scale),
            "nodata_fraction": float(pv.nodata_fraction), "seed": pv.seed, "notes": list(pv.notes),
            "counts": {str(k): int(v) for k, v in pv.counts.items()}}
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp_npy = _write_temp(p, lambda f: np.save(f, np.ascontiguousarray(hm.heights, dtype=np.float32)))
        try:
            tmp_json = _write_temp(side, lambda f: f.write(json.dumps(meta, indent=2).encode("utf-8")))
        except BaseException:
            tmp_npy.unlink(missing_ok=True)
            raise
        os.replace(tmp_npy, p)  # back to back: a new array beside an old sidecar only for an instant
        os.replace(tmp_json, side)
    except OSError as exc:
        raise DemError(f"{p}: cannot write the height map ({exc}); check the folder exists and is writable") from exc
    return p


def _write_temp(target: Path, write: Any) -> Path:
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        chmod_like_open(Path(tmp))
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)

def read_npy(path: Path, opts: _Options) -> HeightMap:
    sides = _siblings(path, _SIDECAR_SUFFIXES)
    if not sides:
        raise DemError(f"{path}: a .npy DEM needs a sidecar {path.stem}.json (or .yaml) giving at least "
                       '{"cell_m": <metres per cell>}; write one, or save the map with lunar_env.dem.save_npy')
    if len(sides) > 1:
        raise DemError(f"{path}: several sidecars ({', '.join(q.name for q in sides)}); keep exactly one")
    side = sides[0]
    meta = _load_sidecar(path, side)
    try:  # the header first: sizes and type are checked before any data is touched
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except ValueError as exc:
        why = "truncated" if "mmap length" in str(exc) else "not a readable .npy file"
        raise DemError(f"{path}: {why} ({exc}); the file is corrupt; save or copy it again") from None
    except OSError as exc:
        raise DemError(f"{path}: cannot be read ({exc}); check its permissions") from exc
    if arr.dtype.fields is not None or arr.dtype.kind not in "iuf":
        raise DemError(f"{path}: unknown sample type {arr.dtype}; a DEM .npy holds integer or float heights; save it as float32")
    if arr.ndim not in (2, 3):
        raise DemError(f"{path}: the array has shape {arr.shape}; a height map is one 2-D (rows, cols) array")
    band = _check_grid(path, arr.shape[-2], arr.shape[-1], arr.shape[0] if arr.ndim == 3 else 1, opts)
    band = band if arr.ndim == 3 else None
    raw = np.array(arr[band] if band is not None else arr)
    del arr  # release the memory map (Windows cannot replace a mapped file)

    cell = meta.get("cell_m") if opts.cell_m is None else opts.cell_m
    if isinstance(cell, bool) or not isinstance(cell, (int, float)) or not (math.isfinite(cell) and cell > 0):
        raise DemError(f"{side}: cell_m must be a positive number of metres, got {cell!r}; set it in the sidecar")
    origin = meta.get("origin", [0.0, 0.0])
    if not (isinstance(origin, (list, tuple)) and len(origin) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)):
        raise DemError(f"{side}: origin must be [x, y] in metres, got {origin!r}")
    units = str(meta.get("units", "m")).strip().lower()
    unit_m = _UNITS_M.get(units)
    if unit_m is None:
        raise DemError(f"{side}: units {meta.get('units')!r} unknown; use 'm' or 'km'")
    invalid = np.isnan(raw) if raw.dtype.kind == "f" else np.zeros(raw.shape, dtype=bool)
    if meta.get("nodata") is not None:
        try:
            nd = float(meta["nodata"])
        except (TypeError, ValueError):
            raise DemError(f"{side}: nodata {meta['nodata']!r} is not a number; use a number or 'nan'") from None
        if not math.isnan(nd):
            invalid |= _equals(raw, nd)
    if invalid.all():
        raise DemError(f"{path}: every one of its {raw.size} cells is no-data; the file holds no heights")
    # float32 metres are taken as they are: the save_npy round trip is bit for bit.
    heights = raw.copy() if raw.dtype == np.float32 and unit_m == 1.0 else _scale_to_metres(raw, unit_m, 0.0)
    heights[invalid] = np.nan
    _check_finite(path, heights, invalid, "; declare their value as 'nodata' in the sidecar or fix the array")
    heights, frac, fill_note = _fill(path, heights, invalid, opts.fill)
    kind = str(meta.get("kind", "real"))
    if kind not in ("real", "procedural", "real+procedural"):
        raise DemError(f"{side}: kind {kind!r} unknown; use real, procedural or real+procedural")
    notes = [str(n) for n in meta.get("notes", []) or []]
    src = meta.get("source")
    notes += [f"sidecar source: {src}"] if src and str(src) != str(path) else []
    notes += [f"heights in {units} (sidecar units), converted to metres"] if unit_m != 1.0 else []
    notes += [f"cell size {opts.cell_m:g} m given by the caller"] if opts.cell_m is not None else []
    notes += [fill_note] if fill_note else []
    prov = Provenance(
        source=str(path), kind=kind, resolution_m=float(meta.get("resolution_m", cell) or cell),
        vertical_scale=float(meta.get("vertical_scale", 1.0)), horizontal_scale=float(meta.get("horizontal_scale", 1.0)),
        nodata_fraction=frac if frac else float(meta.get("nodata_fraction", 0.0) or 0.0),
        seed=None if meta.get("seed") is None else int(meta["seed"]), notes=tuple(notes),
        counts={str(k): int(v) for k, v in dict(meta.get("counts") or {}).items()})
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
