"""The traversability map A* plans on (paper §5.3, the terrain processing of ref. [9]):
slope, detrended roughness and step-height hazards, inflated by the rover's footprint,
the map edge kept clear, and the (cached) planning grid built from them. The two named
configurations, :data:`PAPER_ASTAR` and :data:`SAFE_ASTAR`, are the evaluator's A* agents.

Grid convention, as the height map's: arrays are indexed ``[j, i]`` with column ``i``
along +x and row ``j`` along +y.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from lunar_env.config import RewardConfig
from lunar_env.terrain import HeightMap


class PlanningError(ValueError):
    """No path can be planned; the message says why and which setting to change."""


@dataclass(frozen=True)
class TraversabilityConfig:
    """How the height map becomes a binary traversability map, and how A* weighs it."""

    # Below the env's 20° attitude limit (RewardConfig.theta_max/phi_max) with room for
    # the rover's pitch and roll swinging on rough ground and in turns.
    max_slope_deg: float = 15.0  # [deg] steeper cells are blocked
    # Residual height std about the local best-fit plane (so a smooth slope is not
    # "rough"). Scene2's fBm and relief alone score at most 0.012 m; a 0.7 m rock
    # (0.35 m high) over 0.08 m. Single rocks under ~0.7 m are caught by the
    # step height and slope tests instead; roughness adds rock clusters and rubble.
    max_roughness_m: float = 0.08  # [m] rougher cells are blocked
    roughness_window_m: float = 1.0  # [m] side of the window roughness is measured over (≈ 2 rover lengths)
    # Max |height difference| to any of the 8 neighbouring cells: catches rock edges and
    # walls too narrow for the slope's central differences on coarse maps. 0.2 m is two
    # wheel radii (0.098 m), and above the 0.19 m a 15° slope rises along a diagonal of
    # a 0.5 m cell, so legal slopes are never flagged on maps up to 0.5 m/cell.
    step_height_m: float = 0.2  # [m] bigger neighbour-to-neighbour steps are blocked
    # Half the rover's diagonal (hypot(0.51, 0.43) / 2 = 0.334 m) plus a margin for the
    # follower cutting corners and the lidar's 0.5 m collision distance (Eq. 4 d_min).
    inflate_m: float = 0.6  # [m] cells this close to a hazard are blocked (footprint inflation)
    # The env ends an episode 0.5 m from the edge (env.EDGE_MARGIN_M): keep clear of it.
    edge_margin_m: float = 1.0  # [m] cells this close to the map edge are blocked
    # Extra cost per metre = slope_cost · slope / max_slope_deg, so a metre on the
    # steepest allowed slope costs (1 + slope_cost) m; 0 = shortest path.
    slope_cost: float = 0.0  # [-] weight of the slope (slip) cost
    # Plan on a coarser grid for big maps (an integer multiple of the map's cell is
    # used); a coarse cell is blocked if any map cell under it is. None = the map's cell.
    planning_cell_m: Optional[float] = None  # [m] planning grid spacing
    snap_radius_m: float = 1.5  # [m] a blocked start/goal moves to the nearest free cell this close


#: ``astar``, the paper's baseline (§5.3): "leads directly to the target point, avoiding
#: obstacle areas ... that exceed the capability limit". The shortest path, blocking only
#: slopes beyond the env's attitude limits (θ_max = φ_max = 20°, RewardConfig) and no
#: slope cost. Roughness, step height and the footprint inflation stay: a rock or a
#: rock field is beyond the rover's capability too (a 0.2 m step is two wheel radii,
#: and a return within d_min = 0.5 m of the lidar ends the episode as a collision), and
#: central-difference slopes on 0.25 m cells miss narrow rock edges.
PAPER_ASTAR = TraversabilityConfig(
    max_slope_deg=min(RewardConfig().theta_max, RewardConfig().phi_max),
    slope_cost=0.0,
)

#: ``astar-safe``: the stricter planner (SPEC: "adds slope cost and a stricter slope
#: limit"): slopes over 15° blocked (room for the attitude swinging on rough ground
#: and in turns), and a metre on the steepest allowed slope costs 2 m, so the path
#: prefers flat ground and slips least.
SAFE_ASTAR = TraversabilityConfig(max_slope_deg=15.0, slope_cost=1.0)


# --------------------------------------------------------------------------- maps
def _detrended_roughness(h: np.ndarray, cell: float, window_m: float) -> np.ndarray:
    """Std [m] of heights about the least-squares plane over a square window.

    :meth:`HeightMap.roughness` measures about the local mean, which counts a smooth
    15° slope as 0.1 m "rough" over 1 m; removing the plane leaves rocks and pits.
    On a symmetric window the plane's x, y and constant terms are orthogonal, so the
    residual variance is var(h) − (a²Σdx² + b²Σdy²)/N, all from box filters.
    """
    from scipy.ndimage import correlate1d, uniform_filter, uniform_filter1d

    w = max(3, int(round(window_m / cell)) | 1)
    r = w // 2
    off = np.arange(-r, r + 1, dtype=np.float64)
    sxx = w * float((off * off).sum())  # Σ dx² over the window (same for dy)
    mean = uniform_filter(h, w, mode="nearest")
    var = uniform_filter(h * h, w, mode="nearest") - mean * mean
    a = uniform_filter1d(correlate1d(h, off, axis=1, mode="nearest"), w, axis=0, mode="nearest") * w / sxx
    b = uniform_filter1d(correlate1d(h, off, axis=0, mode="nearest"), w, axis=1, mode="nearest") * w / sxx
    res = var - (a * a + b * b) * sxx / (w * w)
    return np.sqrt(np.maximum(res, 0.0))


def _step_height(h: np.ndarray) -> np.ndarray:
    """Max |height difference| [m] between each cell and its 8 neighbours."""
    from scipy.ndimage import maximum_filter, minimum_filter

    return np.maximum(maximum_filter(h, 3, mode="nearest") - h, h - minimum_filter(h, 3, mode="nearest"))


def _disc(radius_cells: float) -> np.ndarray:
    r = int(math.floor(radius_cells + 1e-9))
    off = np.arange(-r, r + 1)
    return (off[:, None] ** 2 + off[None, :] ** 2) <= radius_cells * radius_cells + 1e-9


def _check_cfg(cfg: TraversabilityConfig) -> None:
    for name in ("max_slope_deg", "max_roughness_m", "roughness_window_m", "step_height_m"):
        if not getattr(cfg, name) > 0:
            raise PlanningError(f"TraversabilityConfig.{name} must be positive, got {getattr(cfg, name)}")
    for name in ("inflate_m", "edge_margin_m", "slope_cost", "snap_radius_m"):
        if not getattr(cfg, name) >= 0:
            raise PlanningError(f"TraversabilityConfig.{name} must be ≥ 0, got {getattr(cfg, name)}")
    if cfg.planning_cell_m is not None and not cfg.planning_cell_m > 0:
        raise PlanningError(f"planning_cell_m must be positive or None, got {cfg.planning_cell_m}")


def hazards(hm: HeightMap, cfg: TraversabilityConfig = TraversabilityConfig()) -> dict[str, np.ndarray]:
    """The per-criterion hazard masks (True = hazard) on the map's grid, before inflation.

    Returns:
        ``{"slope", "roughness", "step"}`` boolean arrays shaped like ``hm.heights``,
        for the viewer and for explaining why a cell is blocked.
    """
    _check_cfg(cfg)
    h = hm.heights.astype(np.float64)
    return {
        "slope": hm.slope_deg() > cfg.max_slope_deg,
        "roughness": _detrended_roughness(h, hm.cell, cfg.roughness_window_m) > cfg.max_roughness_m,
        "step": _step_height(h) > cfg.step_height_m,
    }


def traversability(hm: HeightMap, cfg: TraversabilityConfig = TraversabilityConfig()) -> np.ndarray:
    """Binary traversability map on the height map's own grid.

    A cell is blocked when its slope, detrended roughness or step height passes the
    threshold, when it lies within ``inflate_m`` (centre to centre) of such a cell (the
    rover's footprint, by ``scipy.ndimage.binary_dilation`` with a disc), or within
    ``edge_margin_m`` of the map edge.

    Args:
        hm: the height map.
        cfg: thresholds and inflation.

    Returns:
        bool array shaped like ``hm.heights`` (``[j, i]``), True = traversable.
    """
    from scipy.ndimage import binary_dilation

    hz = hazards(hm, cfg)
    blocked = hz["slope"] | hz["roughness"] | hz["step"]
    rad = cfg.inflate_m / hm.cell
    if rad >= 1.0 and blocked.any():
        blocked = binary_dilation(blocked, structure=_disc(rad))
    e = int(math.ceil(cfg.edge_margin_m / hm.cell - 1e-9))
    if e > 0:
        blocked[:e] = blocked[-e:] = True
        blocked[:, :e] = blocked[:, -e:] = True
    return ~blocked


@dataclass(frozen=True, eq=False)
class PlanningGrid:
    """The grid A* searches: traversability and cost at ``cell`` spacing, in world terms.

    Planning cell ``(I, J)`` covers map cells ``[I·f, (I+1)·f) × [J·f, (J+1)·f)`` with
    ``f = factor``; its centre is at world ``origin + (I, J) · cell``.
    """

    free: np.ndarray  # (ny, nx) bool, True = traversable
    cost: Optional[np.ndarray]  # (ny, nx) float32 extra cost per metre, None = pure length
    cell: float  # [m] planning cell size
    origin: tuple[float, float]  # [m] world (x, y) of cell (0, 0)'s centre
    factor: int  # [-] map cells per planning cell along each axis
    map_extent: tuple[float, float, float, float]  # [m] the height map's (xmin, xmax, ymin, ymax)
    _clearance: list = field(default_factory=list, repr=False)  # lazily computed, see clearance_m

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape  # type: ignore[return-value]

    def index_of_xy(self, x: float, y: float) -> tuple[int, int]:
        """Planning cell (i, j) containing world (x, y), clipped to the grid."""
        i = int(math.floor((x - self.origin[0]) / self.cell + 0.5))
        j = int(math.floor((y - self.origin[1]) / self.cell + 0.5))
        return min(max(i, 0), self.shape[1] - 1), min(max(j, 0), self.shape[0] - 1)

    def xy_of_index(self, ij: np.ndarray) -> np.ndarray:
        """World (x, y) of planning cell centres; ``ij`` is (N, 2) of (i, j)."""
        ij = np.asarray(ij, dtype=np.float64).reshape(-1, 2)
        return np.asarray(self.origin) + ij * self.cell

    def clearance_m(self) -> np.ndarray:
        """[m] distance from each cell centre to the nearest blocked cell (0 on blocked)."""
        if not self._clearance:
            from scipy.ndimage import distance_transform_edt

            self._clearance.append((distance_transform_edt(self.free) * self.cell).astype(np.float32))
        return self._clearance[0]


# Traversability per (map, config): repeated episodes on one map reuse it. Keyed weakly
# by the HeightMap object (identity-hashed), so a map that is dropped frees its grids.
_GRID_CACHE: "weakref.WeakKeyDictionary[HeightMap, dict[TraversabilityConfig, PlanningGrid]]" = (
    weakref.WeakKeyDictionary()
)


def planning_grid(hm: HeightMap, cfg: TraversabilityConfig = TraversabilityConfig()) -> PlanningGrid:
    """The (cached) grid A* plans on for ``hm`` under ``cfg``.

    With ``planning_cell_m`` set, ``f = round(planning_cell_m / hm.cell)`` map cells per
    side form one planning cell, blocked if any of them is (conservative), with the
    mean slope cost of its map cells.
    """
    per_map = _GRID_CACHE.setdefault(hm, {})
    grid = per_map.get(cfg)
    if grid is not None:
        return grid
    free = traversability(hm, cfg)
    cost = None
    if cfg.slope_cost > 0:
        cost = (cfg.slope_cost / cfg.max_slope_deg) * hm.slope_deg().astype(np.float32)
    f = 1 if cfg.planning_cell_m is None else max(1, int(round(cfg.planning_cell_m / hm.cell)))
    if f > 1:
        ny, nx = free.shape
        cy, cx = -(-ny // f), -(-nx // f)
        # Partial blocks at the far edges only count the map cells they hold.
        blk = np.zeros((cy * f, cx * f), dtype=bool)
        blk[:ny, :nx] = ~free
        free = ~blk.reshape(cy, f, cx, f).any(axis=(1, 3))
        if cost is not None:
            s = np.zeros((cy * f, cx * f), dtype=np.float64)
            n = np.zeros((cy * f, cx * f), dtype=np.float64)
            s[:ny, :nx] = cost
            n[:ny, :nx] = 1.0
            cost = (s.reshape(cy, f, cx, f).sum(axis=(1, 3)) / n.reshape(cy, f, cx, f).sum(axis=(1, 3))).astype(
                np.float32
            )
    off = 0.5 * (f - 1) * hm.cell  # a block's centre is (f − 1)/2 map cells in
    grid = PlanningGrid(
        free=free,
        cost=cost,
        cell=hm.cell * f,
        origin=(hm.origin[0] + off, hm.origin[1] + off),
        factor=f,
        map_extent=hm.extent,
    )
    per_map[cfg] = grid
    return grid
