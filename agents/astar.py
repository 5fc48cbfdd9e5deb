"""The paper's classical baseline: A* on a traversability map, driven by a path follower.

Paper §5.3: "A* uses the terrain processing of ref. [9] to pre-convert the elevation
map into a traversability binary map and search for the optimal path in the feasible
region". Here that is three steps, each a function that can be tested alone:

1. :func:`traversability` turns a :class:`~lunar_env.terrain.HeightMap` into a boolean
   map (True = the rover's centre may be there): slope, detrended roughness and step
   height thresholds, inflated by the rover's footprint, the map edge kept clear;
2. :func:`astar` searches an 8-connected grid for the shortest (optionally slope-
   weighted) path, with a compiled (numba) core: a 4 M-cell map in well under a second;
3. :func:`plan` ties them together in world coordinates, snaps a start or goal that lies
   on a blocked cell, and shortcuts the staircase grid path by line of sight.

:class:`AStarAgent` then drives :class:`~lunar_env.env.LunarRoverEnv` along the path
with the env's own Table-1 actions (pure pursuit), so A* is scored by exactly the
metrics the learned agents are. It reads the map (A* is the map-based method), which
the learned agents never do.

Two named configurations are the evaluator's two A* agents: :data:`PAPER_ASTAR`
(``astar``: the paper's shortest path, blocking only what exceeds the attitude limits)
and :data:`SAFE_ASTAR` (``astar-safe``: a stricter 15° limit and a slope cost).
``TraversabilityConfig()``'s own defaults (15°, no slope cost) are what the hierarchical
agent (``astar+NAME``) and the A* demonstrations for behaviour cloning plan with.

Grid convention, as the height map's: arrays are indexed ``[j, i]`` with column ``i``
along +x and row ``j`` along +y; cells and paths are given as ``(i, j)``.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import numpy as np
from numba import njit

from lunar_env.config import RewardConfig
from lunar_env.env import ACTIONS
from lunar_env.geometry import wrap_angle
from lunar_env.terrain import HeightMap

__all__ = [
    "PAPER_ASTAR",
    "SAFE_ASTAR",
    "AStarAgent",
    "PlannedPath",
    "PlanningError",
    "PlanningGrid",
    "TraversabilityConfig",
    "astar",
    "hazards",
    "plan",
    "planning_grid",
    "traversability",
]

SQRT2 = math.sqrt(2.0)
REPLAN_COOLDOWN = 10  # [steps] the follower tries to replan at most this often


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


# ------------------------------------------------------------------ search core
@njit(cache=True)
def _heap_less(fa: float, ga: float, fb: float, gb: float) -> bool:
    # Equal f: prefer the deeper node (larger g), which expands far fewer nodes on open
    # ground, where thousands of cells tie.
    return fa < fb or (fa == fb and ga > gb)


@njit(cache=True)
def _sift_up(heap, hf, hg, pos, k):
    node, f, g = heap[k], hf[k], hg[k]
    while k > 0:
        p = (k - 1) >> 1
        if not _heap_less(f, g, hf[p], hg[p]):
            break
        heap[k], hf[k], hg[k] = heap[p], hf[p], hg[p]
        pos[heap[k]] = k
        k = p
    heap[k], hf[k], hg[k] = node, f, g
    pos[node] = k


@njit(cache=True)
def _sift_down(heap, hf, hg, pos, k, size):
    node, f, g = heap[k], hf[k], hg[k]
    while True:
        c = 2 * k + 1
        if c >= size:
            break
        if c + 1 < size and _heap_less(hf[c + 1], hg[c + 1], hf[c], hg[c]):
            c += 1
        if not _heap_less(hf[c], hg[c], f, g):
            break
        heap[k], hf[k], hg[k] = heap[c], hf[c], hg[c]
        pos[heap[k]] = k
        k = c
    heap[k], hf[k], hg[k] = node, f, g
    pos[node] = k


@njit(cache=True)
def _octile(i: int, j: int, gi: int, gj: int, cell: float) -> float:
    dx = abs(i - gi)
    dy = abs(j - gj)
    if dx > dy:
        return cell * (dx + (SQRT2 - 1.0) * dy)
    return cell * (dy + (SQRT2 - 1.0) * dx)


@njit(cache=True)
def _search(free, cost, use_cost, si, sj, gi, gj, cell):
    """A* from (si, sj) to (gi, gj); returns (path as (N, 2) int64 (i, j), expansions).

    An indexed binary heap with decrease-key, so memory is O(cells) with small
    constants (no duplicate entries). Empty path = unreachable.
    """
    ny, nx = free.shape
    n = ny * nx
    g = np.full(n, np.inf)
    parent = np.full(n, -1, np.int32)
    state = np.zeros(n, np.uint8)  # 0 unseen, 1 open, 2 closed
    pos = np.empty(n, np.int32)
    cap = 1 << 14
    heap = np.empty(cap, np.int32)
    hf = np.empty(cap)
    hg = np.empty(cap)
    di = np.array([1, -1, 0, 0, 1, 1, -1, -1])
    dj = np.array([0, 0, 1, -1, 1, -1, 1, -1])
    start = sj * nx + si
    goal = gj * nx + gi
    g[start] = 0.0
    heap[0], hf[0], hg[0] = start, _octile(si, sj, gi, gj, cell), 0.0
    pos[start] = 0
    state[start] = 1
    size = 1
    expanded = 0
    found = False
    while size > 0:
        u = heap[0]
        size -= 1
        if size > 0:
            heap[0], hf[0], hg[0] = heap[size], hf[size], hg[size]
            pos[heap[0]] = 0
            _sift_down(heap, hf, hg, pos, 0, size)
        state[u] = 2
        expanded += 1
        if u == goal:
            found = True
            break
        uj = u // nx
        ui = u - uj * nx
        gu = g[u]
        cu = cost[uj, ui] if use_cost else 0.0
        for k in range(8):
            vi = ui + di[k]
            vj = uj + dj[k]
            if vi < 0 or vi >= nx or vj < 0 or vj >= ny or not free[vj, vi]:
                continue
            if k >= 4:
                # No corner cutting: a diagonal step needs both cells it brushes free.
                if not free[uj, vi] or not free[vj, ui]:
                    continue
                step = SQRT2 * cell
            else:
                step = cell
            v = vj * nx + vi
            if state[v] == 2:
                continue
            if use_cost:
                step *= 1.0 + 0.5 * (cu + cost[vj, vi])
            gv = gu + step
            if gv >= g[v]:
                continue
            g[v] = gv
            parent[v] = u
            fv = gv + _octile(vi, vj, gi, gj, cell)
            if state[v] == 1:
                k2 = pos[v]
                hf[k2], hg[k2] = fv, gv
                _sift_up(heap, hf, hg, pos, k2)
            else:
                if size == cap:
                    cap *= 2
                    nh = np.empty(cap, np.int32)
                    nh[:size] = heap[:size]
                    heap = nh
                    nf = np.empty(cap)
                    nf[:size] = hf[:size]
                    hf = nf
                    ng = np.empty(cap)
                    ng[:size] = hg[:size]
                    hg = ng
                heap[size], hf[size], hg[size] = v, fv, gv
                state[v] = 1
                _sift_up(heap, hf, hg, pos, size)
                size += 1
    if not found:
        return np.empty((0, 2), np.int64), expanded
    m = 0
    u = goal
    while u != -1:
        m += 1
        u = parent[u]
    out = np.empty((m, 2), np.int64)
    u = goal
    for k in range(m - 1, -1, -1):
        out[k, 0] = u % nx
        out[k, 1] = u // nx
        u = parent[u]
    return out, expanded


@njit(cache=True)
def _line_ok(free, cost, use_cost, i0, j0, i1, j1, cell, budget):
    """Is the straight segment between two cell centres collision-free (and cheap enough)?

    Walks every cell the segment passes through (a supercover line, in exact integer
    arithmetic); where it passes exactly through a cell corner both side cells must be
    free, the same rule as the search's diagonal steps. With ``use_cost`` the segment's
    cost, length × (1 + mean over the walk's steps of (c_a + c_b) / 2), the search's
    edge rule spread evenly along it, must not exceed ``budget`` (the grid path's cost).
    """
    nx_ = abs(i1 - i0)
    ny_ = abs(j1 - j0)
    sx = 1 if i1 > i0 else -1
    sy = 1 if j1 > j0 else -1
    i, j = i0, j0
    ix, iy = 0, 0
    cprev = cost[j, i] if use_cost else 0.0
    csum = 0.0  # Σ over the walk's steps of (c_prev + c_next) / 2, as the search's edges
    nc = 0
    while ix < nx_ or iy < ny_:
        a = (1 + 2 * ix) * ny_
        b = (1 + 2 * iy) * nx_
        if a == b:
            if not free[j, i + sx] or not free[j + sy, i]:
                return False
            i += sx
            j += sy
            ix += 1
            iy += 1
        elif a < b:
            i += sx
            ix += 1
        else:
            j += sy
            iy += 1
        if not free[j, i]:
            return False
        if use_cost:
            csum += 0.5 * (cprev + cost[j, i])
            cprev = cost[j, i]
            nc += 1
    if use_cost and nc > 0:
        length = cell * math.sqrt(nx_ * nx_ + ny_ * ny_)
        return length * (1.0 + csum / nc) <= budget * (1.0 + 1e-6)
    return True


@njit(cache=True)
def _shortcut(free, cost, use_cost, path, cell):
    """Indices of the grid path kept after greedy line-of-sight shortcutting."""
    n = path.shape[0]
    # Cost of the grid path up to each node, the budget a shortcut must beat.
    pc = np.zeros(n)
    for k in range(1, n):
        d = cell * math.sqrt((path[k, 0] - path[k - 1, 0]) ** 2 + (path[k, 1] - path[k - 1, 1]) ** 2)
        if use_cost:
            d *= 1.0 + 0.5 * (cost[path[k - 1, 1], path[k - 1, 0]] + cost[path[k, 1], path[k, 0]])
        pc[k] = pc[k - 1] + d
    keep = np.empty(n, np.int64)
    m = 0
    keep[m] = 0
    m += 1
    a = 0
    while a < n - 1:
        best = a + 1
        k = a + 2
        while k < n and _line_ok(
            free, cost, use_cost, path[a, 0], path[a, 1], path[k, 0], path[k, 1], cell, pc[k] - pc[a]
        ):
            best = k
            k += 1
        keep[m] = best
        m += 1
        a = best
    return keep[:m]


# ---------------------------------------------------------------------- public
def _as_grid(trav: np.ndarray) -> np.ndarray:
    t = np.asarray(trav)
    if t.ndim != 2 or t.dtype != np.bool_:
        raise PlanningError(f"traversability must be a 2-D bool array, got {t.dtype} with shape {t.shape}")
    return np.ascontiguousarray(t)


_NO_COST = np.zeros((1, 1), np.float32)  # the numba kernels' stand-in when use_cost is False


def _cost_arg(cost: Optional[np.ndarray], shape: tuple[int, ...]) -> tuple[np.ndarray, bool]:
    if cost is None:
        return _NO_COST, False
    c = np.ascontiguousarray(cost, dtype=np.float32)
    if c.shape != shape:
        raise PlanningError(f"cost shape {c.shape} differs from the traversability map's {shape}")
    if not (np.all(np.isfinite(c)) and c.min() >= 0.0):
        raise PlanningError("cost must be finite and ≥ 0 (it is added to the path length per metre)")
    return c, True


def _check_cell(free: np.ndarray, ij: Sequence[int], what: str) -> tuple[int, int]:
    i, j = int(ij[0]), int(ij[1])
    ny, nx = free.shape
    if not (0 <= i < nx and 0 <= j < ny):
        raise PlanningError(f"{what} cell (i={i}, j={j}) is outside the {nx}×{ny} grid")
    if not free[j, i]:
        raise PlanningError(
            f"{what} cell (i={i}, j={j}) is blocked on the traversability map; move it, or relax "
            "the thresholds (raise max_slope_deg / max_roughness_m, lower inflate_m)"
        )
    return i, j


def astar(
    trav: np.ndarray,
    start_ij: Sequence[int],
    goal_ij: Sequence[int],
    cell: float = 1.0,
    cost: Optional[np.ndarray] = None,
) -> list[tuple[int, int]]:
    """Shortest 8-connected path on a boolean grid.

    Moves go to the 8 neighbours, √2·cell on diagonals. A diagonal move is allowed only
    when both orthogonal cells it brushes are free (no corner cutting, not even past a
    single blocked cell), so the path never touches a blocked cell's corner. The
    heuristic is the octile distance, admissible because every step costs at least its
    length.

    Args:
        trav: ``[j, i]`` bool grid, True = traversable.
        start_ij: start cell (i, j).
        goal_ij: goal cell (i, j).
        cell: [m] grid spacing, the unit of the path cost.
        cost: optional ``[j, i]`` extra cost per metre (≥ 0); a step of length d from
            cell a to b costs d · (1 + (cost[a] + cost[b]) / 2).

    Returns:
        The cells (i, j) from start to goal inclusive (one cell if start == goal).

    Raises:
        PlanningError: start or goal outside the grid or blocked, or no connected path.
    """
    free = _as_grid(trav)
    si, sj = _check_cell(free, start_ij, "start")
    gi, gj = _check_cell(free, goal_ij, "goal")
    c, use_cost = _cost_arg(cost, free.shape)
    path, _ = _search(free, c, use_cost, si, sj, gi, gj, float(cell))
    if len(path) == 0:
        raise PlanningError(
            f"no connected path from (i={si}, j={sj}) to (i={gi}, j={gj}): the goal lies in a region "
            "the traversability map cuts off from the start; relax the thresholds (raise "
            "max_slope_deg / max_roughness_m, lower inflate_m) or pick another goal"
        )
    return [(int(i), int(j)) for i, j in path]


@dataclass(frozen=True)
class PlannedPath:
    """A planned path in world coordinates."""

    waypoints: np.ndarray  # (N, 2) [m] world (x, y) after shortcutting, start to goal
    length_m: float  # [m] length of the waypoint polyline
    grid_path: np.ndarray  # (M, 2) int (i, j) planning-grid cells of the A* path
    grid_length_m: float  # [m] length of the A* grid path (before shortcutting)
    cell_m: float  # [m] planning cell size
    notes: tuple[str, ...] = ()  # what plan() adjusted (snapped start/goal)


def _polyline_length(xy: np.ndarray) -> float:
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0


def _snap(grid: PlanningGrid, ij: tuple[int, int], radius_m: float, what: str) -> tuple[tuple[int, int], str]:
    i, j = ij
    if grid.free[j, i]:
        return ij, ""
    r = int(math.ceil(radius_m / grid.cell))
    ny, nx = grid.shape
    j0, j1, i0, i1 = max(j - r, 0), min(j + r + 1, ny), max(i - r, 0), min(i + r + 1, nx)
    jj, ii = np.nonzero(grid.free[j0:j1, i0:i1])
    if len(ii):
        d2 = (ii + i0 - i) ** 2 + (jj + j0 - j) ** 2
        k = int(np.argmin(d2))
        if d2[k] * grid.cell**2 <= radius_m**2 + 1e-9:
            new = (int(ii[k] + i0), int(jj[k] + j0))
            return new, f"{what} was on a blocked cell: moved {math.sqrt(d2[k]) * grid.cell:.2f} m to the nearest free one"
    raise PlanningError(
        f"{what} lies on blocked ground (too steep, rough, near a rock or within edge_margin_m of the "
        f"edge) with no traversable cell within snap_radius_m = {radius_m:g} m; move the {what}, raise "
        "snap_radius_m, or relax the thresholds (raise max_slope_deg / max_roughness_m, lower inflate_m)"
    )


def plan(
    hm: HeightMap,
    start_xy: Sequence[float],
    goal_xy: Sequence[float],
    cfg: TraversabilityConfig = TraversabilityConfig(),
) -> PlannedPath:
    """Plan a collision-free path over ``hm`` from ``start_xy`` to ``goal_xy`` [m].

    A start or goal on a blocked cell moves to the nearest free cell within
    ``cfg.snap_radius_m``. The A* grid path is then shortcut by line of sight on the
    traversability grid (and, with a slope cost, only where the straight segment is no
    costlier), so the follower gets a few smooth waypoints instead of a staircase.

    Returns:
        A :class:`PlannedPath`; its first waypoint is ``start_xy`` itself, its last ``goal_xy``
        unless the goal was snapped (then the snapped cell's centre).

    Raises:
        PlanningError: start or goal outside the map or blocked beyond snapping, or no
            connected path; the message says which and what to relax.
    """
    sx, sy = float(start_xy[0]), float(start_xy[1])
    gx, gy = float(goal_xy[0]), float(goal_xy[1])
    for what, (x, y) in (("start", (sx, sy)), ("goal", (gx, gy))):
        if not hm.contains(x, y):
            xmin, xmax, ymin, ymax = hm.extent
            raise PlanningError(
                f"{what} ({x:.2f}, {y:.2f}) m is outside the map [{xmin:g}, {xmax:g}] × [{ymin:g}, {ymax:g}] m; "
                "give a point on the map"
            )
    grid = planning_grid(hm, cfg)
    notes = []
    s_ij, note = _snap(grid, grid.index_of_xy(sx, sy), cfg.snap_radius_m, "start")
    notes += [note] if note else []
    g_ij, note = _snap(grid, grid.index_of_xy(gx, gy), cfg.snap_radius_m, "goal")
    goal_snapped = bool(note)
    notes += [note] if note else []
    c, use_cost = _cost_arg(grid.cost, grid.shape)
    cells, _ = _search(grid.free, c, use_cost, s_ij[0], s_ij[1], g_ij[0], g_ij[1], grid.cell)
    if len(cells) == 0:
        raise PlanningError(
            f"no connected path from ({sx:.1f}, {sy:.1f}) to ({gx:.1f}, {gy:.1f}) m: hazards (slopes over "
            f"{cfg.max_slope_deg:g}°, rocks, crater walls) inflated by {cfg.inflate_m:g} m cut the goal off "
            "from the start; raise max_slope_deg or max_roughness_m, lower inflate_m, or pick another goal"
        )
    keep = _shortcut(grid.free, c, use_cost, cells, grid.cell)
    xy = grid.xy_of_index(cells[keep])
    xy[0] = (sx, sy)
    if not goal_snapped:
        xy[-1] = (gx, gy)
    if len(xy) == 1:  # start and goal in one cell: still a segment to drive along
        xy = np.array([[sx, sy], xy[-1]])
    return PlannedPath(
        waypoints=xy,
        length_m=_polyline_length(xy),
        grid_path=cells,
        grid_length_m=_polyline_length(grid.xy_of_index(cells)),
        cell_m=grid.cell,
        notes=tuple(notes),
    )


# --------------------------------------------------------------------- follower
class AStarAgent:
    """A* planning plus a pure-pursuit follower that speaks the env's Table-1 actions.

    An :class:`agents.agent.Agent`::

        agent = AStarAgent()
        obs, info = env.reset(seed=s)
        agent.reset(env, s)
        while not done:
            obs, r, term, trunc, info = env.step(agent.act(obs, env))

    Steering, each step:

    1. Re-shortcut from where the rover is: head for the farthest waypoint ahead that is
       in line of sight on the traversability grid (after a turn or a drift the rover
       goes straight for the next corner instead of back onto the old segment).
    2. Target the point ``lookahead_m`` along that polyline; e = heading error to it.
    3. |e| > ``hard_turn_rad``: the hardest turn, |ω| = 1 rad/s, at 1 m/s (radius 1 m)
       where ``open_clearance_m`` of free ground is around the rover, at 0.5 m/s
       (radius 0.5 m) when the turn is sharp (|e| > ``sharp_turn_rad``) in a tight spot.
       Turning slowly in the open would waste steps: scene1's T = 100 steps for 20 m
       leaves one to spare for a start facing 100° away.
    4. Otherwise pure pursuit: the 1 m/s action whose curvature ω/v is nearest the arc
       through the target, κ = 2 sin(e)/L.

    If nothing ahead is in sight (the rover clipped a hazard's inflation zone) it keeps
    to the last line it had in sight, and replans from where it is when more than
    ``replan_m`` off it. When no path exists at all and ``fallback`` is on, it records
    why in :attr:`plan_error` and heads straight for the goal, so the evaluator scores
    the episode (a failure, usually) rather than crashing.

    Attributes:
        name: its label in tables ("astar"; the safe variant is "astar-safe").
        path: the current :class:`PlannedPath` (None before ``reset`` or when planning failed).
        path_xy: its (N, 2) waypoints, for drawing.
        replans: how many times this episode the path was replanned.
        plan_error: why planning failed this episode, or None.
    """

    name = "astar"

    def __init__(
        self,
        cfg: TraversabilityConfig = TraversabilityConfig(),
        lookahead_m: float = 1.5,
        hard_turn_rad: float = 0.35,
        sharp_turn_rad: float = 0.8,
        open_clearance_m: float = 2.0,
        replan_m: float = 2.0,
        fallback: bool = True,
        name: str = "astar",
    ) -> None:
        if not lookahead_m > 0:
            raise ValueError(f"lookahead_m must be positive, got {lookahead_m}")
        self.cfg = cfg
        self.lookahead_m = float(lookahead_m)
        self.hard_turn_rad = float(hard_turn_rad)
        self.sharp_turn_rad = float(sharp_turn_rad)
        self.open_clearance_m = float(open_clearance_m)
        self.replan_m = float(replan_m)
        self.fallback = bool(fallback)
        self.name = name
        self.plan_error: Optional[str] = None
        self.path: Optional[PlannedPath] = None
        self.path_xy: np.ndarray = np.zeros((0, 2))
        self.replans = 0
        self._env: Any = None
        self._grid: Optional[PlanningGrid] = None
        self._next = 1  # index of the waypoint the rover is heading for
        self._wp_ij = np.zeros((0, 2), np.int64)  # planning cells of the waypoints
        self._anchor = np.zeros(2)  # [m] where the rover last had waypoint _next in sight
        self._steps = 0  # act() calls this episode
        self._replan_at = -(10**9)  # step of the last replanning attempt
        # The 1 m/s Table-1 actions as (k, κ = ω / v): pure pursuit's choices.
        self._fast = tuple((k, w / v) for k, (v, w) in enumerate(ACTIONS) if v == 1.0)
        # The hardest turns, keyed by (slow, left).
        self._hard = {(v < 1.0, w > 0): k for k, (v, w) in enumerate(ACTIONS) if abs(w) == 1.0}

    # ------------------------------------------------------------------ planning
    def reset(self, env: Any, seed: Optional[int] = None) -> Optional[PlannedPath]:
        """Plan on ``env.hm`` from the rover's position to ``env.goal`` (call after env.reset).

        ``seed`` is unused: the plan is deterministic.

        Returns:
            The planned :class:`PlannedPath`, or None when planning failed and ``fallback`` is
            on: then :attr:`plan_error` says why and the rover heads straight for the
            goal, so the episode ends (and is scored) like any other failure.

        Raises:
            PlanningError: planning failed and ``fallback`` is off.
        """
        env = getattr(env, "unwrapped", env)  # gym.make() wrappers do not forward hm/goal
        self._env = env
        self.replans = 0
        self.plan_error = None
        self._steps = 0
        self._replan_at = -(10**9)
        self._grid = planning_grid(env.hm, self.cfg)
        start = np.asarray(env.state_rover.position[:2], dtype=np.float64)
        try:
            return self._plan_from(start, env)
        except PlanningError as exc:
            if not self.fallback:
                raise
            self.plan_error = str(exc)
            self._set_path(np.array([start, np.asarray(env.goal, dtype=np.float64)]), None)
            return None

    def _plan_from(self, xy: np.ndarray, env: Any) -> PlannedPath:
        path = plan(env.hm, xy, env.goal, self.cfg)
        self._set_path(path.waypoints, path)
        return path

    def _set_path(self, waypoints: np.ndarray, path: Optional[PlannedPath]) -> None:
        assert self._grid is not None
        self.path = path
        self.path_xy = waypoints
        self._wp_ij = np.array([self._grid.index_of_xy(x, y) for x, y in waypoints], np.int64)
        self._next = 1
        self._anchor = waypoints[0]

    # ------------------------------------------------------------------ control
    def _visible_ahead(self, p: np.ndarray) -> int:
        """Index of the farthest waypoint ahead in line of sight of the rover, or -1.

        Re-shortcutting from where the rover actually is, every step, lets it head
        straight for the next corner (or the goal) after a turn or a drift instead of
        first steering back onto the old segment; scene1's T = 100 steps for 20 m
        leaves no time for that detour. With a slope cost only the next waypoint is
        considered, so the rover cannot cut across the hill the planner went around;
        it becomes the one after once the rover is within ``lookahead_m`` of it.
        """
        grid = self._grid
        assert grid is not None
        i0, j0 = grid.index_of_xy(p[0], p[1])
        wp = self._wp_ij
        if grid.cost is None:
            last = len(wp) - 1
        else:
            # Waypoint by waypoint, moving on once within lookahead_m of the current one
            # (without this the rover circled its first waypoint: astar-safe reached 1 of
            # 40 scene2 goals).
            while self._next < len(wp) - 1 and math.hypot(*(p - self.path_xy[self._next])) < self.lookahead_m:
                self._next += 1
                # Off sight, keep to the planned segment, not a line from where the rover
                # last saw the old waypoint (that one cut corners into hazards).
                self._anchor = self.path_xy[self._next - 1]
            last = self._next
        for k in range(last, self._next - 1, -1):
            if _line_ok(grid.free, _NO_COST, False, i0, j0, int(wp[k, 0]), int(wp[k, 1]), grid.cell, 0.0):
                return k
        return -1

    def act(self, obs: Any = None, env: Any = None) -> int:
        """The Table-1 action (an int in [0, 9]) that tracks the path from the rover's state.

        Args:
            obs: the env's observation (unused: the follower reads ``env.state_rover``).
            env: the env being driven; may be left out after :meth:`reset`. A new env, or
                the first step of a new episode (``env.step_count == 0``) that
                :meth:`reset` was not called for, plans afresh first.
        """
        env = getattr(env, "unwrapped", env) if env is not None else self._env
        if env is None:
            raise RuntimeError("pass the env to act(obs, env), or call AStarAgent.reset(env) first")
        if env is not self._env or self._grid is None or (env.step_count == 0 and self._steps > 0):
            self.reset(env)
        self._steps += 1
        st = env.state_rover
        p = np.asarray(st.position[:2], dtype=np.float64)
        k = self._visible_ahead(p)
        if k >= 0:
            self._next = k
            self._anchor = p
            poly = np.vstack([p, self.path_xy[k:]])
        else:
            # Nothing ahead in sight (the rover clipped a hazard's inflation zone): keep
            # to the last line it had in sight, from its nearest point, or replan from
            # here if it is far off that line.
            a, b = self._anchor, self.path_xy[self._next]
            ab = b - a
            t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
            q = a + t * ab
            if np.hypot(*(p - q)) > self.replan_m and self._replan(p, env):
                q = p  # the new path starts at the rover
            poly = np.vstack([q, self.path_xy[self._next :]])
        target = _point_along(poly, self.lookahead_m)
        dx, dy = target - p
        dist = max(math.hypot(dx, dy), 1e-6)
        e = wrap_angle(math.atan2(dy, dx) - st.yaw)
        grid = self._grid
        i, j = grid.index_of_xy(p[0], p[1])
        if abs(e) > self.hard_turn_rad:
            # Big error: the hardest turn. Radius 1 m (1 m/s) where there is room for it,
            # radius 0.5 m (0.5 m/s) for a sharp turn in a tight spot.
            tight = abs(e) > self.sharp_turn_rad and grid.clearance_m()[j, i] < self.open_clearance_m
            return self._hard[(bool(tight), e > 0)]
        # Small error: pure pursuit, the arc through the target, κ = 2 sin(e) / L, and
        # the 1 m/s action of nearest curvature.
        kappa = 2.0 * math.sin(e) / dist
        return int(min(self._fast, key=lambda a: abs(a[1] - kappa))[0])

    def _replan(self, p: np.ndarray, env: Any) -> bool:
        # At most once every REPLAN_COOLDOWN steps: a replan on a 4 M-cell map can take
        # half a second, and one that fails would otherwise be retried every step.
        if self._steps - self._replan_at < REPLAN_COOLDOWN:
            return False
        self._replan_at = self._steps
        self.replans += 1
        try:
            self._plan_from(p, env)
        except PlanningError:
            return False  # keep following the old path: better than giving up
        return True


def _point_along(poly: np.ndarray, s: float) -> np.ndarray:
    """The point ``s`` metres along polyline ``poly`` (its end if shorter)."""
    seg = np.hypot(*np.diff(poly, axis=0).T)
    for k, d in enumerate(seg):
        if s <= d:
            return poly[k] + (poly[k + 1] - poly[k]) * (s / max(d, 1e-12))
        s -= d
    return poly[-1]
