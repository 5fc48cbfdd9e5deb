"""Instant what-if: the returns of candidate paths under the pending reward constants.

For one task (an episode's map, start and goal) the lab scores four paths without
driving or training anything: the agent's own (what the rover drove), A*'s (``astar``,
the paper's shortest path avoiding only what exceeds θ_max/φ_max), A*-safe's (a 15°
limit and a slope cost) and the straight line from start to goal. Moving α_s or A–D
re-scores them in milliseconds, so the ranking visibly changes with the constants.

Scoring a path (:func:`score_path`) replays it as the env would reward it:

1. the path is resampled at the rover's step length, ``v_max · control_dt`` (Table 1's
   top speed held for one 0.2 s control step);
2. at each point the rover rests on the height map with the heading of the step that
   brought it there: :func:`lunar_env.rover.terrain_pose` fits the chassis plane to the
   four wheel contacts (the rover's footprint, as the kinematic mode and the env do);
   its pitch and roll come from :func:`lunar_env.rover.attitude_from_rotation`;
3. the slip and slip angle are Eq. 6's (:func:`lunar_env.reward.slip_model`,
   :func:`~lunar_env.reward.slip_angle_model`) and every step's terms are
   :func:`lunar_env.reward.reward_terms` (Eqs. 3-5): r_dis = progress (+10 at the goal),
   r_safe = −slip·β (−10 past θ_max/φ_max); the path ends where
   :func:`lunar_env.reward.termination` says the env would end the episode.

Collisions (Eq. 4's lidar distance d_min) are not scored: no lidar is traced along a
path (the planners keep clear of rocks by construction; the straight line may not).

Planning (A* on the traversability map, 0.1-2 s on a big map) runs on the
:class:`Rescorer`'s own thread, never in a viser callback or the publisher; re-scoring
after a settings change reuses the plans.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from typing import Any, Callable, Optional

import numpy as np

from lunar_env import reward as rw
from lunar_env.config import EnvConfig, RewardConfig, RoverConfig
from lunar_env.rover import attitude_from_rotation, terrain_pose
from lunar_env.terrain import HeightMap

log = logging.getLogger("lunar_demo.serve")

#: The env ends an episode this close to the map edge (``lunar_env.env.EDGE_MARGIN_M``;
#: not imported: that module pulls in PyBullet).
EDGE_MARGIN_M = 0.5
#: Candidate paths: key → (label, RGB colour in the 3D view).
CANDIDATES: dict[str, tuple[str, tuple[int, int, int]]] = {
    "agent": ("agent's path", (40, 200, 255)),
    "astar": ("A*", (255, 225, 40)),
    "astar-safe": ("A*-safe", (90, 230, 120)),
    "straight": ("straight line", (255, 90, 200)),
}


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """What is re-scored: one episode's map, start pose, goal and the agent's path on it."""

    episode: int
    seed: int
    stage: str
    hm: HeightMap
    start: np.ndarray  # (3,) x [m], y [m], yaw [rad]
    goal: np.ndarray  # (2,) [m]
    agent_path: Optional[np.ndarray]  # (N, 2) [m] the rover's positions, or None
    agent_label: str = ""
    finished: bool = True  # False: the agent's path is the episode so far


@dataclasses.dataclass(frozen=True, eq=False)
class PathScore:
    """One path's return under one reward config, with its terms summed over the steps."""

    key: str
    label: str
    steps: int  # control steps scored (up to the end)
    length_m: float  # [m] length scored (up to the end)
    r_dis: float  # Σ r_dis: progress plus the goal's +10 (Eq. 4)
    r_safe: float  # Σ r_safe: −slip·β plus −10 at the attitude limit (Eq. 5)
    attitude: float  # the attitude penalty part of r_safe (0 or −10)
    slip_mean: float  # [-] mean Eq. 6 slip ratio
    beta_mean: float  # [deg] mean Eq. 6 slip angle
    max_pitch_deg: float
    max_roll_deg: float
    total: float  # the return: Σ (r_dis + α_s · r_safe) (Eq. 3)
    end: str  # goal, attitude, out_of_map, time_limit or "path end" (stopped short of the goal)
    points: np.ndarray  # (M, 3) [m] the scored points on the terrain (for drawing)


def resample(xy: np.ndarray, step_m: float) -> np.ndarray:
    """Points every ``step_m`` m along the polyline ``xy`` (N, 2), its first and last point kept."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return xy
    seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 1e-9:
        return xy[:1].copy()
    n = int(math.ceil(s[-1] / step_m - 1e-9))
    at = np.minimum(np.arange(n + 1) * step_m, s[-1])
    return np.column_stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])])


def score_path(hm: HeightMap, xy: np.ndarray, goal: np.ndarray, reward: RewardConfig,
               rover: RoverConfig = RoverConfig(), control_dt: float = 0.2, max_steps: int = 10**9,
               key: str = "", label: str = "") -> PathScore:
    """The return of driving along ``xy`` (N, 2) towards ``goal``, step by step (module docstring).

    Args:
        hm: the height map the path lies on.
        xy: the path [m], from the start.
        goal: (2,) the goal [m].
        reward: the constants (α_s, A-D, θ_max, φ_max, d_goal, the terminal rewards).
        rover: geometry (wheelbase, track for the footprint) and v_max (the step length).
        control_dt: [s] one control step.
        max_steps: T: the path ends with ``time_limit`` after this many steps.
    """
    pts = resample(xy, rover.v_max * control_dt)
    goal = np.asarray(goal, np.float64).reshape(2)
    d_prev = float(np.hypot(*(goal - pts[0])))
    sums = dict(r_dis=0.0, r_safe=0.0, attitude=0.0, slip=0.0, beta=0.0, total=0.0, length=0.0)
    pitch_max = roll_max = 0.0
    end, k = "path end", 0
    zs = [float(hm.height_at(*pts[0]))]
    for k in range(1, len(pts)):
        (x0, y0), (x, y) = pts[k - 1], pts[k]
        yaw = math.atan2(y - y0, x - x0)
        pos, rot, _ = terrain_pose(hm, float(x), float(y), yaw, rover)
        _, pitch, roll = attitude_from_rotation(rot)
        slip = rw.slip_model(pitch, reward.slip_a, reward.slip_b)
        beta = rw.slip_angle_model(roll, reward.slip_c, reward.slip_d)
        d_now = float(math.hypot(goal[0] - x, goal[1] - y))
        out = not hm.contains(x, y, EDGE_MARGIN_M)
        terms = rw.reward_terms(d_prev, d_now, math.inf, pitch, roll, slip, beta, out, reward)
        cause = rw.termination(d_now, math.inf, pitch, roll, out, k, max_steps, reward)
        for name in ("r_dis", "r_safe", "attitude", "total"):
            sums[name] += terms[name]
        sums["slip"] += slip
        sums["beta"] += beta
        sums["length"] += math.hypot(x - x0, y - y0)
        pitch_max, roll_max = max(pitch_max, abs(pitch)), max(roll_max, abs(roll))
        zs.append(float(pos[2]))
        d_prev = d_now
        if cause is not None:
            end = cause
            break
    n = max(k, 1)
    points = np.column_stack([pts[: len(zs)], zs])
    return PathScore(key=key, label=label, steps=k, length_m=sums["length"], r_dis=sums["r_dis"],
                     r_safe=sums["r_safe"], attitude=sums["attitude"], slip_mean=sums["slip"] / n,
                     beta_mean=sums["beta"] / n, max_pitch_deg=pitch_max, max_roll_deg=roll_max,
                     total=sums["total"], end=end, points=points)


def plan_candidates(task: Task) -> dict[str, Any]:
    """Key → the candidate's path (N, 2), or a string saying why there is none (A* may find none)."""
    from lunar_demo.agents.astar import PlanningError, plan
    from lunar_demo.agents.traversability import PAPER_ASTAR, SAFE_ASTAR

    start, goal = task.start[:2], task.goal
    out: dict[str, Any] = {}
    ap = task.agent_path
    out["agent"] = (np.asarray(ap, np.float64)[:, :2] if ap is not None and len(ap) >= 2
                    else "the agent has not moved yet")
    for key, cfg in (("astar", PAPER_ASTAR), ("astar-safe", SAFE_ASTAR)):
        try:
            out[key] = plan(task.hm, start, goal, cfg).waypoints
        except PlanningError as exc:
            out[key] = f"no path: {exc}"
    out["straight"] = np.array([start, goal], np.float64)
    return out


def score_all(task: Task, plans: dict[str, Any], cfg: EnvConfig) -> tuple[list[PathScore], dict[str, str]]:
    """Every planned candidate scored under ``cfg`` (its reward, rover, control step and T),
    best return first; and the candidates without a path, with why."""
    scores, missing = [], {}
    for key, (label, _colour) in CANDIDATES.items():
        p = plans.get(key)
        if isinstance(p, str) or p is None:
            missing[key] = p or "not planned"
            continue
        scores.append(score_path(task.hm, p, task.goal, cfg.reward, cfg.rover, cfg.control_dt, cfg.max_steps,
                                 key=key, label=label))
    scores.sort(key=lambda s: -s.total)
    return scores, missing


@dataclasses.dataclass(frozen=True, eq=False)
class RescoreResult:
    """A ranking the view shows: the task, the constants used, the scores, and how long scoring took."""

    task: Task
    reward: RewardConfig
    scores: list[PathScore]
    missing: dict[str, str]
    settings_version: int  # the session's settings version the constants are from
    score_s: float  # [s] time to score every path
    done_at: float  # time.monotonic() when finished


class Rescorer:
    """Keeps the task to re-score, plans its candidates and scores them, on its own thread.

    Args:
        pending: returns the lab's pending config (whose reward constants are scored).
        settings_version: returns the session's settings version (changes on every change).
        on_result: called on the rescorer's thread after each new result.
    """

    def __init__(self, pending: Callable[[], EnvConfig], settings_version: Callable[[], int],
                 on_result: Callable[[], None] = lambda: None) -> None:
        self.pending, self.settings_version, self.on_result = pending, settings_version, on_result
        self.pinned = False  # True: keep the task; only setting changes re-score
        self.result: Optional[RescoreResult] = None
        self.state = "waiting for an episode"
        self._task: Optional[Task] = None
        self._plans: Optional[tuple[Task, dict[str, Any]]] = None
        self._scored = (None, -1)  # (task, settings version) of the last result
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="lab-rescore", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()

    @property
    def task(self) -> Optional[Task]:
        return self._task

    def offer(self, task: Task) -> bool:
        """A new task (an episode that ended): taken unless pinned (or the same episode); returns whether."""
        with self._lock:
            old = self._task
            if old is not None and (self.pinned or (old.episode == task.episode and old.finished
                                                    and old.hm is task.hm)):
                return False
            self._task = task
        self._wake.set()
        return True

    def observe(self, frame, hm: HeightMap, map_version: int, stage: str) -> None:
        """Take the task of a frame: an episode's last frame (its whole path), or the first
        frame seen when there is no task yet (the agent's path so far). Cheap: no planning."""
        if frame.map_version != map_version or (frame.snap["info"].get("termination") is None and self._task):
            self.poke()
            return
        snap = frame.snap
        ended = snap["info"].get("termination") is not None
        path = np.asarray(snap["path"], np.float64)
        self.offer(Task(episode=frame.episode, seed=frame.seed, stage=stage, hm=hm,
                        start=np.asarray(snap["start"], np.float64).copy(),
                        goal=np.asarray(snap["goal"], np.float64)[:2].copy(),
                        agent_path=path[:, :2] if len(path) >= 2 else None, agent_label=frame.agent,
                        finished=ended))
        self.poke()

    def poke(self) -> None:
        """Check the settings version now (the view calls it at its rate; cheap)."""
        if self._task is not None and self._scored[1] != self.settings_version():
            self._wake.set()

    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self._work()
            except Exception as exc:  # noqa: BLE001 - a failed plan is a message on the panel
                log.exception("re-scoring failed")
                self.state = f"re-scoring failed: {type(exc).__name__}: {exc}"

    def _work(self) -> None:
        task = self._task
        if task is None:
            return
        if self._plans is None or self._plans[0] is not task:
            self.state = f"planning A* and A*-safe for episode {task.episode}…"
            self._plans = (task, plan_candidates(task))
        version = self.settings_version()
        if self._scored == (task, version):
            return
        cfg = self.pending()
        t0 = time.perf_counter()
        scores, missing = score_all(task, self._plans[1], cfg)
        now = time.perf_counter()
        self.result = RescoreResult(task, cfg.reward, scores, missing, version, now - t0, time.monotonic())
        self._scored = (task, version)
        self.state = "ready"
        self.on_result()
