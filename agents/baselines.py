"""Reference agents that bracket what a learned agent should reach (SPEC, "Agents").

* :class:`StraightAgent` (``straight``): steers at the goal from the state vector alone,
  never looking at the terrain. The floor: a learned agent that does not clearly beat
  it has not learned to avoid anything.
* :class:`LocalPlannerAgent` (``local``): a privileged local planner. It reads the true
  height map, but only ``lookahead_m`` ahead and within a fan of headings, about what
  the lidar (180°, paper §3.2) and depth camera cover, so it is the ceiling for what
  local sensing allows: a policy with a perfect hazard detector and no map.
* :class:`SeenLocalPlannerAgent` (``local-seen``): the same planner, but it knows the
  slope only of the cells its own depth camera and lidar returns landed on in the last
  ``memory_steps`` steps (the policy's 4-frame depth stack by default); ground behind a
  rim, outside the 57° field of view or left behind reads as flat. The ceiling for a
  policy that perceives perfectly what its sensors return and remembers what it stacks.

Both speak the env's Table-1 actions (``lunar_env.env.ACTIONS``: k < 5 drives at
1 m/s, else 0.5 m/s; ω = [1, 0.5, 0, −0.5, −1][k % 5] rad/s) and have the evaluator's
agent interface: ``reset(env, seed)``, ``act(obs, env) -> int``, ``name``.

The local planner is stateless: its action is a function of the env's current state
only (:func:`local_action`), so it can label any state an expert never drove into,
as DAgger needs (behaviour cloning from it: ``LocalPlannerAgent().act(obs, env)``).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from collections import deque
from typing import Any, Callable, NamedTuple

import numpy as np

from lunar_env.env import ACTIONS
from lunar_env.geometry import wrap_angle
from lunar_env.terrain import HeightMap

from .stratify import slope_map

__all__ = [
    "LocalDecision",
    "LocalPlannerAgent",
    "LocalPlannerConfig",
    "SeenLocalPlannerAgent",
    "StraightAgent",
    "local_action",
    "local_decision",
    "steer_action",
]


def _action(v: float, w: float) -> int:
    return ACTIONS.index((v, w))


def steer_action(err_rad: float, slow: bool = False, hard_rad: float = 0.25, soft_rad: float = 0.06) -> int:
    """The Table-1 action that turns toward a heading ``err_rad`` to the left (+) or right.

    One control step (0.2 s) turns 0.2 rad at |ω| = 1 and 0.1 rad at 0.5: beyond
    ``hard_rad`` the hardest turn, beyond ``soft_rad`` the half turn, else straight on.

    Args:
        err_rad: [rad] desired heading minus the rover's, wrapped to [−π, π).
        slow: drive at 0.5 m/s (half the turn radius) instead of 1 m/s.
    """
    a = abs(err_rad)
    w = 1.0 if a > hard_rad else 0.5 if a > soft_rad else 0.0
    return _action(0.5 if slow else 1.0, math.copysign(w, err_rad) if w else 0.0)


class StraightAgent:
    """Steers at the goal from the state vector only (``obs["state"][0]`` = heading error / π).

    It never reads the terrain, so it is the floor every other agent must clearly beat:
    it succeeds exactly where nothing is in the way.
    """

    name = "straight"

    def reset(self, env: Any = None, seed: int | None = None) -> None:
        pass

    def act(self, obs: Any, env: Any = None) -> int:
        return steer_action(float(obs["state"][0]) * math.pi)


# ------------------------------------------------------------------ local planner
@dataclass(frozen=True)
class LocalPlannerConfig:
    """What the privileged local planner sees and how it chooses."""

    # About what the sensors resolve: the depth camera reaches 10 m but its pixels
    # mostly see the first 2 m; the lidar scans a plane.
    lookahead_m: float = 3.0  # [m] how far ahead each candidate path is checked
    # Half the rover's width (0.43 m / 2) plus a margin for drift and the heading steps.
    half_width_m: float = 0.35  # [m] half-width of the corridor checked along each path
    # Below the 20° attitude limit (RewardConfig.theta_max): a wheel base on a 15° cell
    # slope can pitch past 20° on the lunar surface's bumps, and attitude climbs from
    # under 10° to over 20° within ~0.4 m at a fresh crater's wall.
    max_slope_deg: float = 15.0  # [deg] a candidate whose corridor is steeper is discarded
    fan_deg: float = 60.0  # [deg] candidate headings within ± this of the rover's heading
    step_deg: float = 5.0  # [deg] spacing of the candidate headings
    # Each candidate is "turn at this radius until on the heading, then straight": the
    # rover cannot turn on the spot (Table 1's slowest arc has a 0.5 m radius).
    turn_radius_m: float = 0.75  # [m]
    hard_turn_rad: float = 0.8  # [rad] turn at 0.5 m/s (radius 0.5 m) when the chosen heading is this far off
    slow_near_m: float = 1.5  # [m] also 0.5 m/s when the corridor straight ahead is blocked this close
    # The map's edge is a hazard too: the env ends the episode 0.5 m from it.
    edge_margin_m: float = 1.0  # [m]
    # Slight preference for the current heading among equally goal-ward candidates, so
    # the rover does not dither between two sides of an obstacle.
    turn_weight: float = 0.1  # [-] score = |heading − goal bearing| + this · |heading − rover heading|

    def __post_init__(self) -> None:
        for f in ("lookahead_m", "max_slope_deg", "step_deg", "turn_radius_m"):
            if not getattr(self, f) > 0:
                raise ValueError(f"LocalPlannerConfig.{f} must be positive, got {getattr(self, f)}")
        for f in ("half_width_m", "fan_deg", "hard_turn_rad", "slow_near_m", "edge_margin_m", "turn_weight"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"LocalPlannerConfig.{f} must be ≥ 0, got {getattr(self, f)}")
        if self.fan_deg > 180:
            raise ValueError(f"LocalPlannerConfig.fan_deg must be at most 180, got {self.fan_deg}")


class LocalDecision(NamedTuple):
    """What :func:`local_decision` chose, and why (for tests, plots and debugging)."""

    action: int  # the Table-1 action
    heading_err_rad: float  # chosen heading minus the rover's
    goal_err_rad: float  # goal bearing minus the rover's
    feasible: bool  # some candidate's corridor was below max_slope_deg
    corridor_max_deg: float  # max slope along the chosen candidate
    offsets_rad: np.ndarray  # (K,) the candidate headings relative to the rover's
    max_slope_deg: np.ndarray  # (K,) each candidate's corridor max slope (inf off the map)
    score: np.ndarray  # (K,) each candidate's |heading − goal bearing| + turn_weight · |turn| [rad]
    blocked_near: bool  # the corridor straight ahead is steeper than max_slope_deg within slow_near_m


# Corridor slope per (map, half-width): the map's slope dilated by a disc of the
# corridor's half-width, so the max along a path's centre line is the max over its
# corridor. Weakly keyed by the HeightMap (identity), computed once per map.
_CORRIDOR_CACHE: "weakref.WeakKeyDictionary[HeightMap, dict[float, np.ndarray]]" = weakref.WeakKeyDictionary()


def _dilate(slope: np.ndarray, half_width_m: float, cell: float) -> np.ndarray:
    """[deg] max of ``slope`` over the cells a corridor ``half_width_m`` either side can touch.

    The corridor's centre line is sampled cell by cell, and a sample may lie anywhere in
    its cell, up to half a cell from the centre; so every cell whose centre lies within
    ``half_width_m + cell / 2`` of the cell's centre counts (a disc footprint). With the
    radius ``half_width_m`` alone, a 0.35 m half-width on scene3's 0.5 m cells covered
    the crossed cells only, and the rover's wheels rolled onto neighbouring crests and
    walls the planner never looked at. On the same 40 scene3 tasks it reached 20 %
    (kinematic mode 50 %) with that radius and 87.5 % (kinematic 95 %) with this one.
    """
    from scipy.ndimage import maximum_filter

    r = half_width_m / cell + 0.5
    k = int(math.floor(r + 1e-9))
    if not k:
        return slope.copy()
    off = np.arange(-k, k + 1)
    disc = (off[:, None] ** 2 + off[None, :] ** 2) <= r * r + 1e-9
    return maximum_filter(slope, footprint=disc, mode="nearest")


def corridor_slope(hm: HeightMap, half_width_m: float) -> np.ndarray:
    """[deg] max slope within ``half_width_m`` of each cell (cached per map and width)."""
    per = _CORRIDOR_CACHE.setdefault(hm, {})
    out = per.get(half_width_m)
    if out is None:
        out = _dilate(slope_map(hm), half_width_m, hm.cell)
        out.setflags(write=False)
        per[half_width_m] = out
    return out


_SHAPES: dict[tuple[LocalPlannerConfig, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _candidates(cfg: LocalPlannerConfig, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate offsets (K,), sample points in the rover frame (K, N, 2), their arc length (N,)."""
    key = (cfg, cell)
    got = _SHAPES.get(key)
    if got is not None:
        return got
    n_side = int(math.floor(cfg.fan_deg / cfg.step_deg + 1e-9))
    offs = np.radians(np.arange(-n_side, n_side + 1) * cfg.step_deg)
    ds = min(cell, 0.25)
    s = np.arange(1, int(math.ceil(cfg.lookahead_m / ds)) + 1) * ds  # [m] along each path
    R = cfg.turn_radius_m
    pts = np.empty((len(offs), len(s), 2))
    for k, d in enumerate(offs):
        arc = abs(d) * R  # turn at radius R through |d|, then straight on
        sg = 1.0 if d >= 0 else -1.0
        on_arc = s <= arc
        phi = np.where(on_arc, s / R, abs(d))
        # On the arc: centre at (0, ±R) in (forward, left).
        xa = R * np.sin(phi)
        ya = sg * R * (1.0 - np.cos(phi))
        rest = np.maximum(s - arc, 0.0)
        pts[k, :, 0] = xa + rest * math.cos(d)
        pts[k, :, 1] = ya + rest * math.sin(d)
    got = (offs, pts, s)
    _SHAPES[key] = got
    return got


#: ``slope_at(i, j) -> deg``: the corridor slope the planner believes at cells (i, j).
SlopeAt = Callable[[np.ndarray, np.ndarray], np.ndarray]


def local_decision(env: Any, cfg: LocalPlannerConfig = LocalPlannerConfig(),
                   slope_at: SlopeAt | None = None) -> LocalDecision:
    """The local planner's choice for the env's current state (no memory of earlier steps).

    Each candidate heading (``fan_deg`` either side of the rover's, every ``step_deg``)
    is a path: turn at ``turn_radius_m`` onto it, then straight, ``lookahead_m`` long
    (cut off just past the goal). Its score is the max slope of the true map within
    ``half_width_m`` of the path. Of the candidates not steeper than ``max_slope_deg``
    (and clear of the map's edge) the one closest to the goal's bearing wins; when none
    is, the one with the gentlest mean slope (the way out of a hazard). The rover drives
    at 0.5 m/s when the chosen heading is more than ``hard_turn_rad`` off or the path
    straight ahead is blocked within ``slow_near_m``, else at 1 m/s.

    ``slope_at`` replaces the true map's corridor slope with what the planner believes
    (:class:`SeenLocalPlannerAgent`: only what its sensors returned).
    """
    env = getattr(env, "unwrapped", env)
    hm = env.hm
    st = env.state_rover
    if hm is None or st is None:
        raise RuntimeError("local planner: call env.reset() first")
    x, y, yaw = float(st.position[0]), float(st.position[1]), float(st.yaw)
    gx, gy = float(env.goal[0]), float(env.goal[1])
    goal_err = wrap_angle(math.atan2(gy - y, gx - x) - yaw)
    dist = math.hypot(gx - x, gy - y)

    offs, pts, s = _candidates(cfg, hm.cell)
    c, sn = math.cos(yaw), math.sin(yaw)
    wx = x + pts[..., 0] * c - pts[..., 1] * sn
    wy = y + pts[..., 0] * sn + pts[..., 1] * c
    i, j = hm.index_of_xy(wx, wy)
    if slope_at is None:
        slope = corridor_slope(hm, cfg.half_width_m)[j, i].astype(np.float64)
    else:
        slope = np.asarray(slope_at(i, j), np.float64)
    slope[~hm.contains(wx, wy, cfg.edge_margin_m)] = np.inf
    # Ground beyond the goal does not matter (the episode ends there).
    slope[:, s > dist + cfg.half_width_m] = 0.0
    worst = slope.max(axis=1)
    ok = worst <= cfg.max_slope_deg
    bearing = np.abs(wrap_angle(goal_err - offs))
    score = bearing + cfg.turn_weight * np.abs(offs)
    if ok.any():
        k = int(np.argmin(np.where(ok, score, np.inf)))
    else:
        # Boxed in (or already on steep ground): the gentlest way on, goal-ward on ties.
        mean = np.where(np.isfinite(slope), slope, 90.0).mean(axis=1)
        k = int(np.argmin(mean + 1e-3 * score))
    err = float(offs[k])
    ahead = int(np.argmin(np.abs(offs)))
    blocked = np.flatnonzero(slope[ahead] > cfg.max_slope_deg)
    near = len(blocked) > 0 and s[blocked[0]] <= cfg.slow_near_m
    slow = abs(err) > cfg.hard_turn_rad or near or not ok.any()
    return LocalDecision(
        action=steer_action(err, slow=slow),
        heading_err_rad=err,
        goal_err_rad=goal_err,
        feasible=bool(ok.any()),
        corridor_max_deg=float(worst[k]),
        offsets_rad=offs,
        max_slope_deg=worst,
        score=score,
        blocked_near=bool(near),
    )


def action_distribution(d: LocalDecision, cfg: LocalPlannerConfig, temperature_rad: float) -> np.ndarray:
    """(len(ACTIONS),) a soft form of the planner's choice, for cloning with soft labels.

    Each candidate heading not steeper than ``cfg.max_slope_deg`` weighs
    ``exp(−(score − best score) / temperature_rad)`` and lends it to the action that
    steers toward it (:func:`steer_action`, at the speed :func:`local_decision` would
    drive it). Neighbouring candidates 5° apart differ little in score but may map to
    different actions, so a hard label between them is near-arbitrary; this spreads it
    over both. With no feasible candidate, or ``temperature_rad`` 0, it is the decision's
    action alone.
    """
    if not temperature_rad >= 0:
        raise ValueError(f"the soft labels' temperature must be ≥ 0 rad, got {temperature_rad}")
    out = np.zeros(len(ACTIONS), np.float64)
    ok = d.max_slope_deg <= cfg.max_slope_deg
    if not ok.any() or temperature_rad == 0:
        out[d.action] = 1.0
        return out
    w = np.where(ok, np.exp(-(d.score - d.score[ok].min()) / temperature_rad), 0.0)
    for k in np.flatnonzero(w > 1e-6 * w.max()):
        off = float(d.offsets_rad[k])
        out[steer_action(off, slow=abs(off) > cfg.hard_turn_rad or d.blocked_near)] += w[k]
    return out / out.sum()


def local_action(env: Any, cfg: LocalPlannerConfig = LocalPlannerConfig()) -> int:
    """The local planner's Table-1 action for the env's current state (an expert label)."""
    return local_decision(env, cfg).action


class LocalPlannerAgent:
    """Privileged local planner: the true slope ``lookahead_m`` ahead, a fan of headings.

    Stateless (:func:`local_action`), so ``act`` is a valid expert label at any rover
    state, including ones it would never have driven into.

    Args:
        cfg: a :class:`LocalPlannerConfig`; keyword arguments override its fields, e.g.
            ``LocalPlannerAgent(lookahead_m=2.0)``.
    """

    name = "local"

    def __init__(self, cfg: LocalPlannerConfig | None = None, **overrides: Any) -> None:
        import dataclasses

        self.cfg = dataclasses.replace(cfg or LocalPlannerConfig(), **overrides)

    def reset(self, env: Any, seed: int | None = None) -> None:
        env = getattr(env, "unwrapped", env)
        if env.hm is not None:  # precompute the map's corridor slope before the first step
            corridor_slope(env.hm, self.cfg.half_width_m)

    def act(self, obs: Any, env: Any) -> int:
        return local_action(env, self.cfg)

    def decide(self, env: Any) -> LocalDecision:
        return local_decision(env, self.cfg)


def point_moments(xyz: np.ndarray, hm: HeightMap) -> tuple[np.ndarray, np.ndarray]:
    """The returns' moments per map cell, for plane fits (:func:`fitted_slope`).

    Args:
        xyz: (N, 3) [m] world points inside the map.
        hm: the map whose cells bin them.

    Returns:
        (cells (K,) flat indices j·nx + i, sorted; moments (K, 9): n, Σx, Σy, Σx², Σxy, Σy², Σz, Σxz, Σyz,
        with x, y relative to each cell's centre).
    """
    i, j = hm.index_of_xy(xyz[:, 0], xyz[:, 1])
    dx = xyz[:, 0] - (hm.origin[0] + i * hm.cell)
    dy = xyz[:, 1] - (hm.origin[1] + j * hm.cell)
    z = xyz[:, 2].astype(np.float64)
    cells, inv = np.unique(j * hm.nx + i, return_inverse=True)
    cols = np.stack((np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy, z, dx * z, dy * z), axis=1)
    return cells, _sum_rows(inv, cols, len(cells))


def _sum_rows(index: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """(n, k): the sum of the ``rows`` (N, k) that ``index`` (N,) sends to each of n slots."""
    return np.stack([np.bincount(index, weights=rows[:, k], minlength=n) for k in range(rows.shape[1])], axis=1)


def _merged(steps) -> tuple[np.ndarray, np.ndarray]:
    """Several steps' (cells, moments) as one: each cell once, its moments summed."""
    cells = np.concatenate([c for c, _ in steps])
    m = np.concatenate([m for _, m in steps])
    out, inv = np.unique(cells, return_inverse=True)
    return out, _sum_rows(inv, m, len(out))


#: [m²·returns] ridge on the fitted gradient: a direction the returns do not span reads as level
_RIDGE = 1e-4


def fitted_slope(moments: np.ndarray, cell: float) -> np.ndarray:
    """[deg] slope of the returns about each cell: the steepest of the planes fitted to the 4 blocks of
    2 × 2 cells that hold it.

    Args:
        moments: (h, w, 9) per-cell moments (:func:`point_moments`) of a window of the map.
        cell: [m] the cell size.

    Returns:
        (h, w) slopes; NaN where the cell itself holds no return. Each block's plane is the
        least-squares z = a·x + b·y + d through its points (each moved into the centre
        cell's frame), with a small ridge on (a, b), so a block whose returns lie on a line
        (a lidar scan) reads as level across it rather than as noise. A block spans two
        cells, as the central differences of the map's own slope do; a plane through 3 × 3
        cells flattened crater walls (on scene3, ground of 15–20° read 13° on average).
    """
    h, w, _ = moments.shape
    # Only the cells that hold a return get a slope, so the planes are fitted there alone (each
    # cell's solve is its own: the same figures as fitting every cell, at a fraction of the cost).
    held = moments[..., 0] != 0
    jj, ii = np.nonzero(held)
    pad = np.pad(moments, ((1, 1), (1, 1), (0, 0)))
    off = np.array([-1, 0, 1])
    # (3, 3, K, 9): the neighbour (oy, ox) of each held cell, its moments moved into that cell's frame
    n, sx, sy, sxx, sxy, syy, sz, sxz, syz = np.moveaxis(
        pad[1 + jj[None, None, :] + off[:, None, None], 1 + ii[None, None, :] + off[None, :, None]], -1, 0)
    ax, ay = off[None, :, None] * cell, off[:, None, None] * cell
    moved = np.stack([n, sx + ax * n, sy + ay * n, sxx + 2 * ax * sx + ax * ax * n,
                      sxy + ax * sy + ay * sx + ax * ay * n, syy + 2 * ay * sy + ay * ay * n,
                      sz, sxz + ax * sz, syz + ay * sz], axis=-1)
    blocks = np.stack([moved[1, 1] + moved[1 + oy, 1] + moved[1, 1 + ox] + moved[1 + oy, 1 + ox]
                       for oy in (-1, 1) for ox in (-1, 1)])  # (4, K, 9): the 2 × 2 blocks holding each cell
    n, sx, sy, sxx, sxy, syy, sz, sxz, syz = np.moveaxis(blocks, -1, 0)
    A = np.stack([np.stack([sxx + _RIDGE, sxy, sx], -1), np.stack([sxy, syy + _RIDGE, sy], -1),
                  np.stack([sx, sy, np.maximum(n, 1.0)], -1)], -2)
    rhs = np.stack([sxz, syz, sz], -1)[..., None]
    a, b = np.moveaxis(np.linalg.solve(A, rhs)[..., 0], -1, 0)[:2]
    steepest = np.zeros(len(jj))
    for block in np.degrees(np.arctan(np.hypot(a, b))):
        steepest = np.maximum(steepest, block)
    out = np.full((h, w), np.nan)
    out[held] = steepest
    return out


class SeenLocalPlannerAgent(LocalPlannerAgent):
    """The local planner limited to the ground its own sensors returned (``local-seen``).

    Each step it marks the map cells the env's depth frame and lidar scan landed on
    (returns short of the sensors' maximum range) and keeps the marks of the last
    ``memory_steps`` steps. The planner then sees the true slope of marked cells and
    flat ground everywhere else: behind a crater's rim, outside the camera's field of
    view, or passed more than ``memory_steps`` steps ago. With ``memory_steps`` at the
    depth stack's length (the default) it remembers what the policy's observation
    holds, so it bounds what a policy could reach with perfect perception of its own
    sensors; ``memory_steps=0`` keeps every mark of the episode (a mapping rover).

    With ``measured`` it knows no more than the returns themselves: a marked cell's slope
    is the steepest of the planes fitted to the returns (of the remembered steps) in the
    2 × 2 blocks of cells that hold it (:func:`fitted_slope`). This is what a rover can compute from its own
    point cloud (the policy's hazard-fan input, agents/seen_fan.py); without it the
    planner reads the true slope of the marked cells.

    Args:
        cfg, overrides: as :class:`LocalPlannerAgent`.
        memory_steps: steps whose returns are remembered, the current one included;
            None: the env's ``depth.stack``; 0: the whole episode.
        measured: slopes from the returns' heights instead of the true map.
    """

    name = "local-seen"

    def __init__(self, cfg: LocalPlannerConfig | None = None, memory_steps: int | None = None,
                 measured: bool = False, **overrides: Any) -> None:
        super().__init__(cfg, **overrides)
        if memory_steps is not None and memory_steps < 0:
            raise ValueError(f"memory_steps must be ≥ 0 (0: the whole episode), got {memory_steps}")
        self.memory_steps = memory_steps
        self.measured = bool(measured)
        self.name = ("local-seen" if memory_steps is None else f"local-seen:{memory_steps}") + ("m" if measured else "")
        self._hm: HeightMap | None = None

    def reset(self, env: Any, seed: int | None = None) -> None:
        u = getattr(env, "unwrapped", env)
        if u.hm is None:
            raise RuntimeError("local-seen planner: call env.reset() first")
        self._hm = u.hm
        self._keep = u.cfg.depth.stack if self.memory_steps is None else self.memory_steps
        self._count = np.zeros(u.hm.heights.shape, np.int32)  # marks per cell in the window
        #: (cells, moments) of each remembered step's returns (``measured``: :func:`point_moments`)
        self._moments: deque[tuple[np.ndarray, np.ndarray]] = deque()
        self._marks: deque[np.ndarray] = deque()
        self._seen_step = -1

    def seen(self) -> np.ndarray:
        """(ny, nx) bool: the cells the planner currently knows."""
        return self._count > 0

    def _look(self, u: Any, camera: Any = None, depth_m: np.ndarray | None = None) -> None:
        """Mark the cells this step's depth frame and lidar scan landed on (once per step).

        ``camera`` and ``depth_m``: a depth camera of the agent's own and its frame [m], in
        place of the env's (an agent trained on another camera, agents/evaluate.py);
        ``camera=False``: no depth returns at all, the lidar's only (the flat-depth probe)."""
        step = u.step_count
        if step == self._seen_step:
            return
        self._seen_step = step
        st = u.state_rover
        pts = [u._lidar.endpoints(st.position, st.rotation, u._ranges)[u._ranges < u.cfg.lidar.range_max_m - 1e-6]]
        if camera is None:
            camera, depth_m = (u._depth, u._depth_m) if u.cfg.depth.enabled else (False, None)
        if camera is not False:
            hit = depth_m < camera.cfg.range_max_m - 1e-6
            pts.append(camera.points(st.position, st.rotation, depth_m)[hit])
        xyz = np.concatenate(pts)
        xyz = xyz[u.hm.contains(xyz[:, 0], xyz[:, 1])]
        if self.measured:
            cells, m = point_moments(xyz, u.hm)
            self._moments.append((cells, m))
            if self._keep and len(self._moments) > self._keep:
                self._moments.popleft()
            elif not self._keep and len(self._moments) > 32:  # the whole episode: fold the steps into one
                self._moments = deque([_merged(self._moments)])
        else:
            i, j = u.hm.index_of_xy(xyz[:, 0], xyz[:, 1])
            cells = np.unique(j * u.hm.nx + i)
        self._count.reshape(-1)[cells] += 1
        self._marks.append(cells)
        if self._keep and len(self._marks) > self._keep:
            self._count.reshape(-1)[self._marks.popleft()] -= 1

    def _slope_at(self, u: Any) -> SlopeAt:
        """Corridor slope over the seen cells near the rover (a window the candidates fit in)."""
        hm, cfg = u.hm, self.cfg
        x, y = float(u.state_rover.position[0]), float(u.state_rover.position[1])
        reach = cfg.lookahead_m + cfg.half_width_m + 2 * hm.cell
        (i0, i1), (j0, j1) = hm.index_of_xy(np.array([x - reach, x + reach]), np.array([y - reach, y + reach]))
        seen = self._count[j0:j1 + 1, i0:i1 + 1] > 0
        if self.measured:
            slope = fitted_slope(self._window_moments(hm, i0, i1, j0, j1), hm.cell)
        else:
            slope = slope_map(hm)[j0:j1 + 1, i0:i1 + 1]
        window = np.where(seen, slope, 0.0)
        corr = _dilate(window, cfg.half_width_m, hm.cell)

        def slope_at(i: np.ndarray, j: np.ndarray) -> np.ndarray:
            return corr[np.clip(j - j0, 0, corr.shape[0] - 1), np.clip(i - i0, 0, corr.shape[1] - 1)]

        return slope_at

    def _window_moments(self, hm: HeightMap, i0: int, i1: int, j0: int, j1: int) -> np.ndarray:
        """(j1 − j0 + 1, i1 − i0 + 1, 9) the remembered returns' moments over a window of cells."""
        h, w = j1 - j0 + 1, i1 - i0 + 1
        if not self._moments:
            return np.zeros((h, w, 9))
        cells = np.concatenate([c for c, _ in self._moments])
        m = np.concatenate([m for _, m in self._moments])
        i, j = cells % hm.nx - i0, cells // hm.nx - j0
        inside = (i >= 0) & (i < w) & (j >= 0) & (j < h)
        return _sum_rows(j[inside] * w + i[inside], m[inside], h * w).reshape(h, w, 9)

    def decide(self, env: Any, camera: Any = None, depth_m: np.ndarray | None = None) -> LocalDecision:
        """The planner's decision on what it has seen (``camera``, ``depth_m``: see :meth:`_look`)."""
        u = getattr(env, "unwrapped", env)
        if u.hm is not self._hm:
            self.reset(env)
        self._look(u, camera, depth_m)
        return local_decision(u, self.cfg, slope_at=self._slope_at(u))

    def act(self, obs: Any, env: Any) -> int:
        return self.decide(env).action
