"""A* waypoints + a learned local planner (SPEC "beyond the paper"; the paper's §6).

The paper's PPO sees the goal only as a heading error and a distance in its state
vector, and its sensors reach a few metres: it cannot know that the straight line to a
goal 200 m away runs into a crater 40 m wide. A* on the traversability map can. This
agent plans once with A* (:mod:`agents.astar`) and hands the learned policy a moving
sub-goal: the point ``lookahead_m`` further along the planned path than the rover's
projection onto it. Only the state vector's heading error is rewritten (the distance
ratio keeps telling the policy how far the real goal is); depth and lidar are untouched,
so the policy still reacts to what it sees, e.g. a rock the coarse map missed.

Use it like any agent in the evaluator: the spec ``astar+NAME`` (``NAME`` a shipped
agent or a saved-agent folder) in ``lunar-demo eval --agent`` and ``compare --agents``.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from lunar_env.geometry import wrap_angle

from .follower import AStarAgent, _point_along
from .traversability import TraversabilityConfig


def project_onto_path(path_xy: np.ndarray, p: np.ndarray, first: int = 0, window: int = 8) -> tuple[int, np.ndarray]:
    """The nearest point to ``p`` on segments ``first .. first + window`` of a polyline.

    Returns ``(segment index, point)``. Searching forward from the last segment keeps the
    projection monotonic, so a path that doubles back near itself is not short-cut.
    """
    best_k, best_q, best_d = first, path_xy[min(first, len(path_xy) - 1)], math.inf
    last = min(len(path_xy) - 1, first + window)
    for k in range(first, last):
        a, b = path_xy[k], path_xy[k + 1]
        ab = b - a
        t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
        q = a + t * ab
        d = float(np.hypot(*(p - q)))
        if d < best_d:
            best_k, best_q, best_d = k, q, d
    return best_k, best_q


class WaypointPolicyAgent:
    """A* plans, a trained PPO/DQN policy drives toward a sub-goal on the plan.

    Args:
        policy: a :class:`agents.store.PolicyAgent` (anything with ``reset(env, seed)`` and
            ``act(obs, env)``).
        name: label in tables and plots.
        lookahead_m: how far along the path, past the rover's projection, the sub-goal is.
        cfg: the traversability map the planner uses.

    Attributes:
        path_xy: the planned waypoints (N, 2) for drawing; the straight start-goal line
            when planning failed (then the policy simply drives to the goal).
        plan_error: why planning failed this episode, or None.
    """

    def __init__(self, policy: Any, name: str = "astar+ppo", lookahead_m: float = 2.0,
                 cfg: TraversabilityConfig = TraversabilityConfig()) -> None:
        if not lookahead_m > 0:
            raise ValueError(f"lookahead_m must be positive, got {lookahead_m}")
        self.policy = policy
        self.name = name
        self.lookahead_m = float(lookahead_m)
        self.planner = AStarAgent(cfg=cfg, fallback=True)
        self.path_xy: np.ndarray = np.zeros((0, 2))
        self.plan_error: Optional[str] = None
        self._seg = 0
        self._env: Any = None

    def reset(self, env: Any, seed: int | None = None) -> None:
        env = getattr(env, "unwrapped", env)
        self._env = env
        self.planner.reset(env)
        self.plan_error = self.planner.plan_error
        self.path_xy = np.asarray(self.planner.path_xy, dtype=np.float64)
        self._seg = 0
        self.policy.reset(env, seed)

    def subgoal(self, p: np.ndarray) -> np.ndarray:
        """The sub-goal for a rover at ``p`` (and advance along the path)."""
        if len(self.path_xy) < 2:
            return np.asarray(self._env.goal, dtype=np.float64)
        self._seg, q = project_onto_path(self.path_xy, p, self._seg)
        poly = np.vstack([q, self.path_xy[self._seg + 1:]])
        return _point_along(poly, self.lookahead_m)

    def act(self, obs: dict, env: Any = None) -> int:
        env = getattr(env, "unwrapped", env) if env is not None else self._env
        if env is not self._env or (env.step_count == 0 and self._seg > 0):
            self.reset(env)
        st = env.state_rover
        p = np.asarray(st.position[:2], dtype=np.float64)
        target = self.subgoal(p)
        e = wrap_angle(math.atan2(target[1] - p[1], target[0] - p[0]) - st.yaw)
        obs = dict(obs)
        state = np.array(obs["state"], dtype=np.float32, copy=True)
        state[0] = e / math.pi  # the env's own encoding of the heading error
        obs["state"] = state
        return int(self.policy.act(obs, env))
