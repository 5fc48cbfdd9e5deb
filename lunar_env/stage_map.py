"""A stage's height map, from its terrain recipe: procedural, or a real DEM made rover-scale."""

from __future__ import annotations

import math
import os
from pathlib import Path

from .config import EnvConfig, TerrainConfig
from .terrain import HeightMap, TerrainError, check_memory


def find_dem(dem_path: str) -> Path | None:
    """Resolve a DEM setting: an existing path, or a file name in the DEM cache."""
    if not dem_path:
        return None
    p = Path(os.path.expanduser(dem_path))
    if p.is_file():
        return p
    if p.name == dem_path:  # a bare name: look in the cache that `terrain fetch` fills
        from .dem import cache_dir

        q = cache_dir() / dem_path
        if q.is_file():
            return q
    return None


def build_heightmap(cfg: TerrainConfig, seed: int, dem: HeightMap | None = None) -> HeightMap:
    """The height map for ``cfg``, centred on world (0, 0).

    Args:
        cfg: the terrain recipe.
        seed: procedural seed (also seeds the detail added on top of a DEM).
        dem: an already-read DEM to use instead of ``cfg.dem_path`` (the viewer's upload
            of a file given on the command line, say).

    Raises:
        TerrainError: a DEM that is named but missing (with ``dem_fallback`` off), too
            small, or over the memory budget.
    """
    n = int(math.floor(cfg.size_m / cfg.cell_m + 1e-9)) + 1
    check_memory(n, n, cfg.memory_budget_mb, f"a {cfg.size_m:g} m map at {cfg.cell_m:g} m cells")
    if dem is None and cfg.source == "dem":
        path = find_dem(cfg.dem_path)
        if path is not None:
            from .dem import read_dem

            dem = read_dem(path, memory_budget_mb=cfg.memory_budget_mb)
        elif not cfg.dem_fallback:
            raise TerrainError(
                f"DEM '{cfg.dem_path}' was not found as a path or in the DEM cache; "
                "fetch it with `lunar-demo terrain fetch URL`, give a path, or set "
                "terrain.dem_fallback: true to use the procedural recipe"
            )
    from .procedural import add_detail, generate

    if dem is None:
        hm = generate(cfg, seed)
        if cfg.source == "dem":
            hm = hm.with_heights(
                hm.heights, f"DEM '{cfg.dem_path}' not available: procedural stand-in (not real data)"
            )
        return hm
    return dem_to_stage(dem, cfg, seed, add_detail)


def dem_to_stage(dem: HeightMap, cfg: TerrainConfig, seed: int, add_detail=None) -> HeightMap:
    """Scale, crop (centred), resample to rover scale and optionally add procedural detail."""
    hm = dem
    if cfg.dem_horizontal_scale != 1.0 or cfg.dem_vertical_scale != 1.0:
        hm = hm.scale(cfg.dem_horizontal_scale, cfg.dem_vertical_scale)
    w, h = hm.size_m
    if min(w, h) + 1e-6 < cfg.size_m:
        raise TerrainError(
            f"DEM {dem.provenance.source} covers {w:g} × {h:g} m, smaller than the stage's "
            f"{cfg.size_m:g} m map; lower terrain.size_m, raise terrain.dem_horizontal_scale, "
            "or use a larger DEM"
        )
    x0, x1, y0, y1 = hm.extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = cfg.size_m / 2
    hm = hm.crop(cx - half, cx + half, cy - half, cy + half)
    if abs(hm.cell - cfg.cell_m) > 1e-9:
        hm = hm.resample(cfg.cell_m, memory_budget_mb=cfg.memory_budget_mb)
    hm = hm.centered()
    hm = HeightMap(hm.heights - hm.heights.mean(), hm.cell, hm.origin, hm.provenance.with_note("heights relative to the mean"))
    if cfg.dem_add_detail and add_detail is not None:
        hm = add_detail(hm, cfg, seed)
    return hm


def check_fits(hm: HeightMap, cfg: EnvConfig) -> None:
    """Refuse a map on which the stage's start/goal pair cannot be placed."""
    xmin, xmax, ymin, ymax = hm.extent
    half = min(xmax, -xmin, ymax, -ymin) - cfg.map_margin_m
    # The goal lies goal_distance_m from a start near the origin: the farthest point of
    # the usable square from the origin is its corner.
    reach = half * math.sqrt(2.0) + cfg.start_radius_m
    if half <= cfg.start_radius_m or reach < cfg.goal_distance_m * 1.05:
        raise TerrainError(
            f"the map ({xmax - xmin:g} × {ymax - ymin:g} m) is too small for stage "
            f"'{cfg.name}': a goal {cfg.goal_distance_m:g} m from a start within "
            f"{cfg.start_radius_m:g} m of the centre does not fit with a {cfg.map_margin_m:g} m "
            "margin; use a larger map or a shorter goal_distance_m"
        )
