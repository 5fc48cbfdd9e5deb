"""A* waypoints + a learned local planner (agents/hierarchical.py)."""

from __future__ import annotations

import numpy as np
import pytest

from lunar_demo.curricula import make_env as stage_env
from lunar_demo.agents.evaluate import make_agent
from lunar_demo.agents.hierarchical import WaypointPolicyAgent, project_onto_path

from .conftest import goal_seeker, make_env
from .test_astar import gap_wall_map


class Scripted:
    """The scripted goal seeker with the agent interface (it steers by obs["state"][0])."""

    def reset(self, env, seed=None):
        pass

    def act(self, obs, env=None):
        return goal_seeker(obs)


def drive(env, agent, start, goal):
    obs, _ = env.reset(seed=0, options={"start": start, "goal": goal})
    agent.reset(env, 0)
    done, info, xs = False, {}, []
    while not done:
        obs, _, term, trunc, info = env.step(agent.act(obs, env))
        done = term or trunc
        xs.append(info["position"][:2].copy())
    return info, np.array(xs)


def test_projection_is_monotonic_and_the_subgoal_leads_along_the_path():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    k, q = project_onto_path(path, np.array([5.0, 0.5]))
    assert k == 0 and np.allclose(q, [5.0, 0.0])
    k, q = project_onto_path(path, np.array([10.3, 3.0]), first=k)
    assert k == 1 and np.allclose(q, [10.0, 3.0])
    # Searching from segment 1 on, a point beside segment 0 projects onto segment 1.
    k, q = project_onto_path(path, np.array([4.0, 0.2]), first=1)
    assert k == 1 and np.allclose(q, [10.0, 0.2])

    agent = WaypointPolicyAgent(Scripted(), lookahead_m=4.0)
    agent.path_xy = path
    assert np.allclose(agent.subgoal(np.array([5.0, 0.5])), [9.0, 0.0])
    assert np.allclose(agent.subgoal(np.array([9.5, 0.0])), [10.0, 3.5])  # round the corner
    with pytest.raises(ValueError, match="lookahead_m"):
        WaypointPolicyAgent(Scripted(), lookahead_m=0.0)


def test_waypoints_lead_a_goal_seeker_through_the_gap_it_would_hit_alone():
    start, goal = (-10.0, -6.0, 0.0), (12.0, -6.0)
    env = make_env(gap_wall_map(), max_steps=300)
    info, _ = drive(env, Scripted(), start, goal)  # straight at the wall
    assert info["termination"] == "collision"

    agent = WaypointPolicyAgent(Scripted())
    info, xs = drive(env, agent, start, goal)
    assert agent.plan_error is None and len(agent.path_xy) >= 3
    assert info["termination"] == "goal"
    at_wall = xs[np.abs(xs[:, 0] - 5.5) < 0.5]
    assert len(at_wall) and np.all((at_wall[:, 1] > 2.0) & (at_wall[:, 1] < 5.0))


def test_no_path_falls_back_to_the_goal_and_specs_resolve():
    env = make_env(gap_wall_map(gap=False))
    agent = WaypointPolicyAgent(Scripted())
    env.reset(seed=0, options={"start": (-10.0, 0.0, 0.0), "goal": (12.0, 0.0)})
    agent.reset(env, 0)
    assert "no connected path" in agent.plan_error
    assert np.allclose(agent.subgoal(np.array([-10.0, 0.0])), [-8.0, 0.0])  # on the line to the goal

    env = stage_env("scene1", mode="kinematic", small=True)
    a = make_agent("astar+ppo_scene1", env)
    assert isinstance(a, WaypointPolicyAgent) and a.name == "astar+ppo_scene1"
    from lunar_demo.agents.traversability import SAFE_ASTAR

    safe = make_agent("astar-safe+ppo_scene1", env)  # the waypoints of astar-safe: 15° and a slope cost
    assert isinstance(safe, WaypointPolicyAgent) and safe.name == "astar-safe+ppo_scene1"
    assert safe.planner.cfg == SAFE_ASTAR and a.planner.cfg != SAFE_ASTAR
    with pytest.raises(ValueError, match="astar\\+NAME"):
        make_agent("astar+no_such_agent", env)
