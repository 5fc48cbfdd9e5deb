"""The A* agent: plans with :func:`lunar_demo.agents.astar.plan` and follows the path with
a pure-pursuit controller that speaks the env's Table-1 actions, so A* is scored by exactly
the metrics the learned agents are. It reads the map (A* is the map-based method), which
the learned agents never do."""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from lunar_env.env import ACTIONS
from lunar_env.geometry import wrap_angle

from .astar import _NO_COST, PlannedPath, _line_ok, plan
from .traversability import PlanningError, PlanningGrid, TraversabilityConfig, planning_grid

REPLAN_COOLDOWN = 10  # [steps] the follower tries to replan at most this often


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
