"""The one agent interface: every driver of the rover, learned or planned, speaks it.

Trained policies (:class:`agents.store.PolicyAgent`, :class:`agents.evaluate.TrainedViewAgent`),
A* (:class:`agents.astar.AStarAgent`, the ``astar`` and ``astar-safe`` specs), the
baselines (:class:`agents.baselines.StraightAgent`, :class:`agents.baselines.LocalPlannerAgent`),
:class:`agents.evaluate.RandomAgent`, the lab's teleop and the hierarchical
:class:`agents.hierarchical.WaypointPolicyAgent` all implement :class:`Agent`; the
evaluator, the imitation expert and the lab drive them the same way::

    obs, info = env.reset(seed=s)
    agent.reset(env, s)
    while not done:
        obs, r, term, trunc, info = env.step(agent.act(obs, env))

Optional capabilities are attributes, never names: an agent that follows a planned path
exposes it as ``path_xy`` (:class:`PlannedAgent`; the lab draws it, the evaluator records
it), and an expert that may fail to plan says why in ``plan_error``.
"""

from __future__ import annotations

from typing import Any, Optional, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Agent(Protocol):
    """Drives a :class:`lunar_env.env.LunarRoverEnv` with its Table-1 actions."""

    name: str  # label in tables, plots and the lab's agent list

    def reset(self, env: Any, seed: Optional[int] = None) -> None:
        """Called after ``env.reset(seed=seed)``: plan, clear memory, seed any sampling."""

    def act(self, obs: Any, env: Any) -> int:
        """The action (an int in [0, 9]) for this observation of ``env``."""


@runtime_checkable
class PlannedAgent(Agent, Protocol):
    """An agent that follows a planned path."""

    path_xy: Optional[np.ndarray]  # (N, 2) waypoints of this episode's plan [m]


def planned_path(agent: Any) -> Optional[np.ndarray]:
    """The agent's planned path (``path_xy``), or None for an agent without one."""
    return getattr(agent, "path_xy", None)
