"""The paper's classical baseline: A* on a traversability map, driven by a path follower.

Paper §5.3: "A* uses the terrain processing of ref. [9] to pre-convert the elevation
map into a traversability binary map and search for the optimal path in the feasible
region". Here that is three steps, each a function that can be tested alone:

1. :func:`~lunar_demo.agents.traversability.traversability` (``agents/traversability.py``)
   turns a :class:`~lunar_env.terrain.HeightMap` into a boolean map (True = the rover's
   centre may be there): slope, detrended roughness and step height thresholds,
   inflated by the rover's footprint, the map edge kept clear;
2. :func:`astar` searches an 8-connected grid for the shortest (optionally slope-
   weighted) path, with a compiled (numba) core: a 4 M-cell map in well under a second;
3. :func:`plan` ties them together in world coordinates, snaps a start or goal that lies
   on a blocked cell, and shortcuts the staircase grid path by line of sight.

:class:`~lunar_demo.agents.follower.AStarAgent` (``agents/follower.py``) then drives
:class:`~lunar_env.env.LunarRoverEnv` along the path with the env's own Table-1 actions
(pure pursuit), so A* is scored by exactly the metrics the learned agents are. It reads the map (A* is the map-based method), which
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
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np
from numba import njit

from lunar_env.terrain import HeightMap

from .traversability import (PAPER_ASTAR, SAFE_ASTAR, PlanningError, PlanningGrid, TraversabilityConfig, hazards,
                             planning_grid, traversability)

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


def __getattr__(name: str) -> Any:
    """``AStarAgent`` (and its helper) moved to :mod:`lunar_demo.agents.follower`; the old
    import path still works (imported lazily: the follower itself imports :func:`plan`)."""
    if name in ("AStarAgent", "_point_along"):
        from . import follower

        return getattr(follower, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
