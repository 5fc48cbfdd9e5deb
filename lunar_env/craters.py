"""Craters: drawn from their size-frequency distribution, each a fresh-crater radial
profile made shallower by degradation, stamped onto a height map oldest first (see
:mod:`lunar_env.procedural` for the laws behind the defaults)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import CraterConfig
from .sfd import Extent, box_distance, check_sfd, scatter
from .terrain import TerrainError

# The pre-impact surface under a crater is read on this rim annulus [r/R].
_BASE_ANNULUS = (0.75, 1.25)


@dataclass(frozen=True)
class Craters:
    """A crater population, one entry per crater, ordered oldest first."""

    x: np.ndarray  # [m] world x of the centre
    y: np.ndarray  # [m] world y of the centre
    diameter: np.ndarray  # [m] rim-to-rim diameter D
    depth: np.ndarray  # [m] floor depth below the pre-impact surface (after degradation)
    rim: np.ndarray  # [m] rim height above the pre-impact surface (after degradation)
    age: np.ndarray  # [-] relative age in [0, 1], 1 = oldest
    degradation: np.ndarray  # [-] fraction of depth and rim lost, in [0, degradation_max]

    def __len__(self) -> int:
        return int(self.diameter.size)


def draw_craters(cfg: CraterConfig, rng: np.random.Generator, extent: Extent) -> Craters:
    """Draw the craters that reach into ``extent`` = (xmin, xmax, ymin, ymax) [m].

    Centres are uniform (a Poisson process) over the extent grown by the largest
    crater's reach (flank_extent·R), then only craters whose own reach touches the
    extent are kept. That is the exact Poisson process seen through the map window:
    the edges get their share of craters centred just outside, with no bias toward
    big craters at the edge.

    Args:
        cfg: the crater recipe.
        rng: the generator for this layer.
        extent: the map window [m].

    Returns:
        The kept craters, oldest first (the stamping order).
    """
    check_sfd("craters", cfg.d_min, cfg.d_max, cfg.exponent, cfg.density_scale)
    if not (0.0 <= cfg.floor_ratio < 1.0):
        raise TerrainError(f"terrain.craters.floor_ratio must be in [0, 1), got {cfg.floor_ratio}")
    if cfg.flank_extent < 1.0:
        raise TerrainError(f"terrain.craters.flank_extent must be ≥ 1 crater radius, got {cfg.flank_extent}")
    if not (0.0 <= cfg.degradation_max <= 1.0):
        raise TerrainError(f"terrain.craters.degradation_max must be in [0, 1], got {cfg.degradation_max}")
    xmin, xmax, ymin, ymax = extent
    # Trask (1966) equilibrium by default: k = 10^-1.1 ≈ 0.079 per m², b = 2 (D in m).
    n, d, x, y = scatter(rng, cfg, extent, cfg.flank_extent * cfg.d_max / 2.0, "craters",
                         "raise terrain.craters.d_min or lower density_scale")
    jitter = rng.uniform(-cfg.depth_ratio_jitter, cfg.depth_ratio_jitter, n)
    age = rng.random(n)
    keep = box_distance(x, y, extent) < cfg.flank_extent * d / 2.0
    d, x, y, jitter, age = d[keep], x[keep], y[keep], jitter[keep], age[keep]
    # Older craters have had longer to diffuse: degradation grows with age, so the
    # craters stamped first (and overprinted most) are also the shallowest.
    degradation = cfg.degradation_max * age
    fresh = 1.0 - degradation
    # Fresh depth/diameter ≈ 0.10-0.13 for rover-scale craters (Stopar et al. 2017) and
    # rim height ≈ 0.036·D (Pike 1977), both scaled down together as the crater degrades.
    depth = np.maximum(cfg.depth_ratio + jitter, 0.0) * d * fresh
    rim = cfg.rim_ratio * d * fresh
    order = np.argsort(-age, kind="stable")
    return Craters(x[order], y[order], d[order], depth[order], rim[order], age[order], degradation[order])


def _unit(a: np.ndarray) -> np.ndarray:
    """Clip to [0, 1] (np.minimum/np.maximum: np.clip's overhead shows across thousands of craters)."""
    return np.minimum(np.maximum(a, 0.0), 1.0)


def crater_profile(
    r_over_R: np.ndarray | float,
    depth: float,
    rim: float,
    floor_ratio: float,
    flank_exponent: float,
    flank_extent: float,
) -> np.ndarray:
    """Height [m] of a fresh crater relative to the pre-impact surface, by radius.

    The shape follows the fresh simple-crater profile of Fassett & Thomson (2014):

    * floor, r ≤ f (f = floor_ratio): flat at −depth;
    * wall, f < r ≤ 1: a parabolic bowl −depth + (depth + rim)·s², s = (r − f)/(1 − f),
      tangent to the floor (no kink at its edge) and steepest at the rim crest;
    * flank, 1 < r < e (e = flank_extent): rim·r^-n (n = flank_exponent), times a
      cosine taper over the outer half of the flank so it meets 0 at r = e with zero
      slope (no step where the crater's window ends);
    * beyond e: 0.

    The profile is continuous everywhere (value rim at r = 1 from both sides) and
    smooth except at the rim crest, which is sharp as on a fresh crater.

    Args:
        r_over_R: radius from the centre in crater radii (array or scalar).
        depth: floor depth below the pre-impact surface [m] (≥ 0).
        rim: rim height above the pre-impact surface [m] (≥ 0).
        floor_ratio: flat floor diameter / D [-], in [0, 1).
        flank_exponent: power-law decay of the flank [-].
        flank_extent: where the flank ends [R], ≥ 1.

    Returns:
        Heights [m], same shape as ``r_over_R`` (float32 for float32 input).
    """
    r = np.asarray(r_over_R)
    if not np.issubdtype(r.dtype, np.floating):
        r = r.astype(np.float64)
    one = r.dtype.type(1.0)
    f = r.dtype.type(floor_ratio)
    # Wall (and floor, where s clips to 0); for r > 1, s clips to 1.
    s = _unit((r - f) / (one - f))
    wall = r.dtype.type(depth + rim) * (s * s) - r.dtype.type(depth)
    # Flank: evaluated with r clipped into [1, e] so the power stays finite at r = 0.
    e = max(float(flank_extent), 1.0)
    rr = np.minimum(np.maximum(r, one), r.dtype.type(e))
    flank = r.dtype.type(rim) * rr ** r.dtype.type(-flank_exponent)
    if e > 1.0:
        r_taper = 0.5 * (1.0 + e)
        t = _unit((rr - r.dtype.type(r_taper)) / r.dtype.type(e - r_taper))
        flank = flank * (r.dtype.type(0.5) + r.dtype.type(0.5) * np.cos(r.dtype.type(math.pi) * t))
    flank = np.where(r < e, flank, r.dtype.type(0.0))
    return np.where(r <= one, wall, flank)


def stamp_crater(
    heights: np.ndarray,
    cell: float,
    origin: tuple[float, float],
    x: float,
    y: float,
    diameter: float,
    depth: float,
    rim: float,
    floor_ratio: float,
    flank_exponent: float,
    flank_extent: float,
) -> None:
    """Stamp one crater into ``heights`` in place, on its bounding window only.

    Superposition (why it is not a plain sum): an impact excavates what was there,
    so the new crater's cavity replaces the old surface rather than adding to it,
    while its ejecta flank is laid on top of whatever was outside. With
    ``base`` = mean of the existing surface on the rim annulus (the local pre-impact
    level) and the inheritance weight w(r) = smoothstep((r − f)/(1 − f)) (0 on the
    floor, 1 at and beyond the rim):

        h_new = h_old + P(r) + (1 − w)·(base − h_old)

    i.e. ``base + P`` on the floor (a clean bowl, its full depth below the local
    surface: a young crater on an old floor sits depth_new below that floor, and a
    crater on top of an equal one is not twice as deep), blending into
    ``h_old + P`` up the wall, and exactly ``h_old + P`` (flank added) from the rim
    crest outward, so the result is continuous across the rim.

    Args:
        heights: (ny, nx) float array, modified in place.
        cell: grid spacing [m].
        origin: world (x, y) of ``heights[0, 0]`` [m].
        x, y: crater centre [m] (may lie outside the grid).
        diameter: rim-to-rim diameter D [m].
        depth, rim: floor depth and rim height [m], see :func:`crater_profile`.
        floor_ratio, flank_exponent, flank_extent: shape, see :func:`crater_profile`.
    """
    R = 0.5 * float(diameter)
    if R <= 0:
        return
    reach = max(float(flank_extent), 1.0) * R
    ny, nx = heights.shape
    i0 = max(math.ceil((x - reach - origin[0]) / cell), 0)
    i1 = min(math.floor((x + reach - origin[0]) / cell), nx - 1)
    j0 = max(math.ceil((y - reach - origin[1]) / cell), 0)
    j1 = min(math.floor((y + reach - origin[1]) / cell), ny - 1)
    if i1 < i0 or j1 < j0:
        return
    dt = heights.dtype.type if np.issubdtype(heights.dtype, np.floating) else np.float64
    # Radii of the window's nodes in crater radii, from separable squared offsets.
    u = ((origin[0] + np.arange(i0, i1 + 1) * cell - x) / R).astype(dt)
    v = ((origin[1] + np.arange(j0, j1 + 1) * cell - y) / R).astype(dt)
    r = np.sqrt(v[:, None] ** 2 + u[None, :] ** 2)
    win = heights[j0 : j1 + 1, i0 : i1 + 1]
    ring = (r >= _BASE_ANNULUS[0]) & (r <= _BASE_ANNULUS[1])
    if ring.any():
        base = win[ring].mean()
    else:  # crater below a cell: read the surface at the nearest node
        jc = min(max(round((y - origin[1]) / cell), j0), j1) - j0
        ic = min(max(round((x - origin[0]) / cell), i0), i1) - i0
        base = win[jc, ic]
    profile = crater_profile(r, depth, rim, floor_ratio, flank_exponent, flank_extent)
    f = dt(floor_ratio)
    s = _unit((r - f) / (dt(1.0) - f))
    keep_old = s * s * (dt(3.0) - dt(2.0) * s)  # smoothstep: 0 on the floor, 1 from the rim out
    win += profile + (dt(1.0) - keep_old) * (dt(base) - win)


def stamp_craters(
    heights: np.ndarray, cell: float, origin: tuple[float, float], craters: Craters, cfg: CraterConfig
) -> int:
    """Stamp a crater population in place, in its order (oldest first); returns how many touched the grid."""
    ny, nx = heights.shape
    extent = (origin[0], origin[0] + (nx - 1) * cell, origin[1], origin[1] + (ny - 1) * cell)
    count = 0
    reach = cfg.flank_extent * craters.diameter / 2.0
    touches = box_distance(craters.x, craters.y, extent) < reach
    for idx in np.flatnonzero(touches):
        stamp_crater(
            heights,
            cell,
            origin,
            float(craters.x[idx]),
            float(craters.y[idx]),
            float(craters.diameter[idx]),
            float(craters.depth[idx]),
            float(craters.rim[idx]),
            cfg.floor_ratio,
            cfg.flank_exponent,
            cfg.flank_extent,
        )
        count += 1
    return count
