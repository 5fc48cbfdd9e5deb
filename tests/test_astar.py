"""A* baseline: the search on hand-made grids, traversability, planning, the follower."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunar_demo.curricula import make_env as stage_env
from lunar_demo.agents.astar import (
    AStarAgent,
    PlanningError,
    TraversabilityConfig,
    astar,
    hazards,
    plan,
    planning_grid,
    traversability,
)
from lunar_env.env import ACTIONS, LunarRoverEnv
from lunar_env.terrain import flat, from_function

from .conftest import make_env, plane_map

SQRT2 = math.sqrt(2.0)


def grid_length(path: list[tuple[int, int]], cell: float = 1.0) -> float:
    p = np.asarray(path, dtype=np.float64)
    return float(np.hypot(*np.diff(p, axis=0).T).sum()) * cell


def assert_valid(path, free: np.ndarray) -> None:
    """Every cell free, every move to one of the 8 neighbours, no corner cutting."""
    for (i0, j0), (i1, j1) in zip(path[:-1], path[1:]):
        assert max(abs(i1 - i0), abs(j1 - j0)) == 1
        if i1 != i0 and j1 != j0:
            assert free[j0, i1] and free[j1, i0], f"corner cut at {(i0, j0)} → {(i1, j1)}"
    assert all(free[j, i] for i, j in path)


# ------------------------------------------------------------------- search
def test_open_grid_corner_to_corner_is_nine_diagonals():
    free = np.ones((10, 10), bool)
    path = astar(free, (0, 0), (9, 9), cell=0.5)
    assert path[0] == (0, 0) and path[-1] == (9, 9)
    assert grid_length(path, 0.5) == pytest.approx(9 * SQRT2 * 0.5)
    assert path == [(k, k) for k in range(10)]  # 8-connected: straight down the diagonal


def test_open_grid_knight_move_mixes_straight_and_diagonal():
    path = astar(np.ones((10, 10), bool), (0, 0), (9, 4))
    assert grid_length(path) == pytest.approx(5 + 4 * SQRT2)  # octile distance


def test_wall_with_one_gap_forces_the_gap():
    free = np.ones((11, 11), bool)
    free[:, 5] = False  # a wall along column i = 5 ...
    free[8, 5] = True  # ... with one gap at j = 8
    path = astar(free, (0, 0), (10, 0))
    assert (5, 8) in path
    assert_valid(path, free)
    # No corner cutting into the one-cell gap: (4, 8) → (5, 8) → (6, 8) straight, and
    # octile legs (0, 0) → (4, 8) and (6, 8) → (10, 0): 2 · (4√2 + 4) + 2.
    assert grid_length(path) == pytest.approx(8 * SQRT2 + 10)


def test_no_corner_cutting_between_two_diagonal_blocks():
    free = np.array([[1, 0], [0, 1]], bool)  # free (0, 0) and (1, 1) touch only at a corner
    with pytest.raises(PlanningError, match="no connected path"):
        astar(free, (0, 0), (1, 1))


def test_no_corner_cutting_past_a_single_block():
    # The rule: a diagonal move needs BOTH orthogonal cells it brushes free.
    free = np.ones((3, 3), bool)
    free[0, 1] = False  # cell (i=1, j=0)
    path = astar(free, (0, 0), (1, 1))
    assert path == [(0, 0), (0, 1), (1, 1)]
    assert grid_length(path) == pytest.approx(2.0)


def test_start_equals_goal():
    assert astar(np.ones((4, 4), bool), (2, 1), (2, 1)) == [(2, 1)]


def test_unreachable_blocked_and_outside_are_refused_with_reasons():
    free = np.ones((9, 9), bool)
    free[3:6, 3:6] = False
    free[4, 4] = True  # an enclosed pocket
    with pytest.raises(PlanningError, match="no connected path.*relax the thresholds"):
        astar(free, (0, 0), (4, 4))
    with pytest.raises(PlanningError, match="start cell .* is blocked"):
        astar(free, (3, 3), (0, 0))
    with pytest.raises(PlanningError, match="goal cell .* outside"):
        astar(free, (0, 0), (9, 0))


def test_matches_dijkstra_on_random_grids_with_and_without_cost():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(3)
    for trial in range(6):
        ny, nx = 25, 30
        free = rng.random((ny, nx)) > 0.3
        cost = rng.random((ny, nx)).astype(np.float32) * 2.0 if trial % 2 else None
        free[0, 0] = free[-1, -1] = True
        rows, cols, w = [], [], []
        for j in range(ny):
            for i in range(nx):
                if not free[j, i]:
                    continue
                for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
                    i2, j2 = i + di, j + dj
                    if not (0 <= i2 < nx and 0 <= j2 < ny and free[j2, i2]):
                        continue
                    if di and dj and not (free[j, i2] and free[j2, i]):
                        continue
                    d = math.hypot(di, dj)
                    if cost is not None:
                        d *= 1 + 0.5 * (cost[j, i] + cost[j2, i2])
                    rows.append(j * nx + i)
                    cols.append(j2 * nx + i2)
                    w.append(d)
        graph = coo_matrix((w, (rows, cols)), shape=(nx * ny, nx * ny))
        best = dijkstra(graph, directed=False, indices=0)[-1]
        if not np.isfinite(best):
            with pytest.raises(PlanningError):
                astar(free, (0, 0), (nx - 1, ny - 1), cost=cost)
            continue
        path = astar(free, (0, 0), (nx - 1, ny - 1), cost=cost)
        assert_valid(path, free)
        p = np.asarray(path)
        d = np.hypot(*np.diff(p, axis=0).T)
        if cost is not None:
            d = d * (1 + 0.5 * (cost[p[:-1, 1], p[:-1, 0]] + cost[p[1:, 1], p[1:, 0]]))
        assert d.sum() == pytest.approx(best, rel=1e-6)  # float32 costs


def test_search_on_a_million_cells_finds_a_valid_shortest_route():
    """A big random grid (75 % free, far above the percolation threshold): the path runs
    start to goal through free cells in 8-neighbour steps without cutting corners, and no
    shorter than the octile bound. Its speed is the benchmarks' business (``lunar-demo eval`` of astar), not a timed test's."""
    rng = np.random.default_rng(0)
    free = rng.random((1001, 1001)) > 0.25
    free[0, 0] = free[-1, -1] = True
    path = np.asarray(astar(free, (0, 0), (1000, 1000), cell=0.5))
    assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (1000, 1000)
    step = np.diff(path, axis=0)
    assert np.abs(step).max() == 1 and (np.abs(step).sum(axis=1) >= 1).all()
    assert free[path[:, 1], path[:, 0]].all()
    diag = np.abs(step).sum(axis=1) == 2
    a = path[:-1][diag]
    # No corner cutting: both orthogonal cells a diagonal step brushes are free.
    assert free[a[:, 1], a[:, 0] + step[diag, 0]].all() and free[a[:, 1] + step[diag, 1], a[:, 0]].all()
    length = 0.5 * (np.count_nonzero(~diag) + math.sqrt(2) * np.count_nonzero(diag))
    assert length >= 0.5 * 1000 * math.sqrt(2) - 1e-9  # never shorter than the octile bound


# ----------------------------------------------------------- traversability
def test_steep_plane_blocked_gentle_plane_free():
    cfg = TraversabilityConfig()
    steep = traversability(plane_map(20.0, 0.25, 20.0), cfg)
    gentle = traversability(plane_map(20.0, 0.25, 10.0), cfg)
    e = 4  # edge_margin_m = 1 m = 4 cells, always blocked
    assert not steep.any()
    assert gentle[e:-e, e:-e].all()
    assert not gentle[:e].any() and not gentle[:, -e:].any()


def test_rock_is_blocked_with_its_inflation_radius():
    hm = flat(20.0, 0.25)
    h = hm.heights.copy()
    c = hm.nx // 2
    h[c, c] = 0.3  # a 0.3 m rock on one cell
    hm = hm.with_heights(h)
    cfg = TraversabilityConfig(inflate_m=0.8)
    hz = hazards(hm, cfg)
    haz = hz["slope"] | hz["roughness"] | hz["step"]
    assert haz[c, c] and hz["step"][c, c]
    free = traversability(hm, cfg)
    # Distance from every cell centre to the nearest hazard cell centre.
    jj, ii = np.nonzero(haz)
    J, I = np.mgrid[: hm.ny, : hm.nx]
    d = np.min(np.hypot(I[..., None] - ii, J[..., None] - jj), axis=-1) * hm.cell
    interior = np.zeros_like(free)
    interior[4:-4, 4:-4] = True
    assert not free[(d <= 0.8) & interior].any()  # everything within inflate_m is blocked
    assert free[(d > 0.8 + 1e-6) & interior].all()  # and nothing else
    assert (d <= 0.8).sum() > 9  # the inflation is visible beyond the rock's own cells


def test_scene_fbm_roughness_is_not_an_obstacle():
    cfg = TraversabilityConfig()
    env = stage_env("scene1")
    env.reset(seed=0)
    hz = hazards(env.hm, cfg)
    assert not (hz["slope"] | hz["roughness"] | hz["step"]).any()


# ------------------------------------------------------------------ planning
def gap_wall_map(gap: bool = True):
    """Flat 40 m map with a 2 m high wall at x ∈ [5, 6] m, a 3 m gap at y ∈ [2, 5] m."""

    def fn(x, y):
        wall = (x >= 5.0) & (x <= 6.0)
        if gap:
            wall &= ~((y >= 2.0) & (y <= 5.0))
        return np.where(wall, 2.0, 0.0)

    return from_function(40.0, 0.25, fn)


def test_plan_goes_through_the_gap():
    hm = gap_wall_map()
    cfg = TraversabilityConfig()
    p = plan(hm, (-10.0, -6.0), (15.0, -6.0), cfg)
    wp = p.waypoints
    assert np.allclose(wp[0], (-10, -6)) and np.allclose(wp[-1], (15, -6))
    # Where the polyline crosses the wall's centre line, it is inside the gap.
    k = int(np.flatnonzero(wp[:, 0] >= 5.5)[0])
    t = (5.5 - wp[k - 1, 0]) / (wp[k, 0] - wp[k - 1, 0])
    y = wp[k - 1, 1] + t * (wp[k, 1] - wp[k - 1, 1])
    assert 2.0 < y < 5.0
    # The shortcut polyline stays on free cells, and is no longer than the grid path.
    free = planning_grid(hm, cfg).free
    for a, b in zip(wp[:-1], wp[1:]):
        for s in np.linspace(0, 1, 200):
            i, j = hm.index_of_xy(*(a + s * (b - a)))
            assert free[j, i]
    assert len(wp) <= 5
    assert p.length_m <= p.grid_length_m + 1e-9
    assert p.length_m > math.hypot(25.0, 0.0)


def test_plan_on_a_coarse_grid_is_conservative_and_still_finds_the_gap():
    hm = gap_wall_map()
    fine = planning_grid(hm, TraversabilityConfig())
    cfg = TraversabilityConfig(planning_cell_m=0.5)
    coarse = planning_grid(hm, cfg)
    assert coarse.factor == 2 and coarse.cell == 0.5
    ny, nx = fine.free.shape
    blocks = np.zeros((coarse.shape[0] * 2, coarse.shape[1] * 2), bool)
    blocks[:ny, :nx] = ~fine.free
    any_blocked = blocks.reshape(coarse.shape[0], 2, coarse.shape[1], 2).any(axis=(1, 3))
    assert np.array_equal(coarse.free, ~any_blocked)
    p = plan(hm, (-10.0, -6.0), (15.0, -6.0), cfg)
    assert p.cell_m == 0.5 and p.length_m > 25.0


def test_plan_refuses_with_reasons_and_snaps_blocked_endpoints():
    with pytest.raises(PlanningError, match="no connected path.*raise max_slope_deg"):
        plan(gap_wall_map(gap=False), (-10.0, 0.0), (15.0, 0.0))
    with pytest.raises(PlanningError, match="goal .* outside the map"):
        plan(gap_wall_map(), (-10.0, 0.0), (25.0, 0.0))
    with pytest.raises(PlanningError, match="start lies on blocked ground"):
        plan(gap_wall_map(), (5.5, -10.0), (15.0, 0.0), TraversabilityConfig(snap_radius_m=0.5))
    # Just beside the wall's inflation: snapped to the nearest free cell.
    p = plan(gap_wall_map(), (4.6, -10.0), (15.0, -10.0))
    assert p.notes and "start was on a blocked cell" in p.notes[0]


def test_planning_grid_is_cached_per_map_and_config():
    hm = gap_wall_map()
    a = planning_grid(hm, TraversabilityConfig())
    assert planning_grid(hm, TraversabilityConfig()) is a
    assert planning_grid(hm, TraversabilityConfig(inflate_m=0.3)) is not a


def test_slope_cost_detours_around_a_hill():
    # A 2 m Gaussian hill, max slope ≈ 12° (< 15°, so it is traversable), on the line.
    hm = from_function(40.0, 0.25, lambda x, y: 2.0 * np.exp(-(x * x + y * y) / (2 * 5.0**2)))
    slope = hm.slope_deg()

    def mean_slope(p) -> float:  # along the path, per metre
        xy = p.waypoints
        pts = np.concatenate([np.linspace(a, b, int(np.hypot(*(b - a)) / 0.05) + 2) for a, b in zip(xy[:-1], xy[1:])])
        i, j = hm.index_of_xy(pts[:, 0], pts[:, 1])
        return float(slope[j, i].mean())

    short = plan(hm, (-15.0, 0.0), (15.0, 0.0), TraversabilityConfig(slope_cost=0.0))
    safe = plan(hm, (-15.0, 0.0), (15.0, 0.0), TraversabilityConfig(slope_cost=4.0))
    assert short.length_m == pytest.approx(30.0, abs=0.01)  # straight over the top
    assert safe.length_m > short.length_m + 1.0
    assert mean_slope(safe) < 0.7 * mean_slope(short)


# ------------------------------------------------------------------ follower
def run_episode(env: LunarRoverEnv, agent: AStarAgent, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    agent.reset(env)
    done = False
    while not done:
        a = agent.act(obs, env)
        assert a in range(len(ACTIONS))
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
    return info


def test_follower_reaches_the_goal_on_scene1():
    env = stage_env("scene1", mode="kinematic")
    agent = AStarAgent()
    causes = [run_episode(env, agent, s)["termination"] for s in range(5)]
    # Seed 2 starts 100° off the goal direction and arrives on step 100 of T = 100:
    # the fastest possible drive (turn at 1 rad/s, then straight) needs 99.
    assert causes == ["goal"] * 5
    assert agent.name == "astar" and agent.path_xy.shape[1] == 2


def test_follower_reaches_the_goal_on_small_scene2():
    env = stage_env("scene2", small=True, mode="kinematic")
    agent = AStarAgent()
    causes = [run_episode(env, agent, s)["termination"] for s in range(5)]
    assert causes.count("goal") >= 4, causes  # 5 of 5 when written


def test_follower_goes_through_the_gap_and_falls_back_when_no_path():
    env = make_env(gap_wall_map(), max_steps=300)  # the detour is ~30 m
    agent = AStarAgent()
    obs, _ = env.reset(seed=0, options={"start": (-10.0, -6.0, 0.0), "goal": (12.0, -6.0)})
    assert agent.reset(env) is not None
    done, info = False, {}
    ys = []
    while not done:
        obs, _, term, trunc, info = env.step(agent.act(obs, env))
        done = term or trunc
        if abs(info["position"][0] - 5.5) < 0.5:
            ys.append(info["position"][1])
    assert info["termination"] == "goal"
    assert ys and all(2.0 < y < 5.0 for y in ys)

    env = make_env(gap_wall_map(gap=False))
    obs, _ = env.reset(seed=0, options={"start": (-10.0, 0.0, 0.0), "goal": (12.0, 0.0)})
    assert agent.reset(env) is None and "no connected path" in agent.plan_error
    assert agent.act(obs, env) in range(len(ACTIONS))  # heads for the goal anyway
    with pytest.raises(PlanningError):
        AStarAgent(fallback=False).reset(env)


def test_predict_replans_for_a_new_episode_without_reset():
    env = make_env()
    agent = AStarAgent()
    obs, _ = env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (10.0, 0.0)})
    agent.reset(env)
    env.step(agent.act(obs, env))
    obs, _ = env.reset(seed=1, options={"start": (0.0, 0.0, 0.0), "goal": (0.0, 12.0)})
    assert agent.act(obs, env) == 0  # goal to the left: hardest left turn at 1 m/s
    assert np.allclose(agent.path_xy[-1], (0.0, 12.0))


@pytest.mark.slow
def test_follower_reaches_most_goals_on_the_full_scene2():
    # scene2 is meant to be passable for a planner that knows the map (its YAML says
    # how it was calibrated): A* reached 19 of 20 goals there in physics mode.
    env = stage_env("scene2", mode="kinematic")
    agent = AStarAgent()
    causes = [run_episode(env, agent, s)["termination"] for s in range(6)]
    assert causes.count("goal") >= 5, causes
