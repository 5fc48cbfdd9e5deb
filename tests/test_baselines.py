"""Reference agents: straight (the floor), local (privileged local planner), the two A*s."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunar_demo.curricula import make_env as stage_env
from lunar_demo.agents.agent import Agent
from lunar_demo.agents.astar import PAPER_ASTAR, SAFE_ASTAR, AStarAgent, TraversabilityConfig, plan
from lunar_demo.agents.baselines import (
    LocalPlannerAgent,
    LocalPlannerConfig,
    SeenLocalPlannerAgent,
    StraightAgent,
    corridor_slope,
    local_action,
    local_decision,
    steer_action,
)
from lunar_demo.agents.evaluate import RandomAgent, evaluate, make_agent
from lunar_demo.agents.stratify import slope_map
from lunar_env.config import RewardConfig
from lunar_env.env import ACTIONS
from lunar_env.procedural import crater_profile
from lunar_env.terrain import from_function

from .conftest import make_env

CRATER_XY = (8.0, 0.0)
CRATER_D = 5.0  # [m] a fresh crater: 1 m deep, walls up to ~45°


def crater_map(cx: float = CRATER_XY[0], cy: float = CRATER_XY[1], d: float = CRATER_D, size: float = 40.0):
    """Flat 40 m map with one fresh crater (Fassett & Thomson profile, procedural.crater_profile)."""

    def fn(x, y):
        r = np.hypot(x - cx, y - cy) / (d / 2)
        return crater_profile(r, depth=0.2 * d, rim=0.04 * d, floor_ratio=0.2, flank_exponent=3.0, flank_extent=2.0)

    return from_function(size, 0.25, fn)


def drive(env, agent, start, goal, seed: int = 0):
    obs, info = env.reset(seed=seed, options={"start": start, "goal": goal})
    agent.reset(env, seed)
    while True:
        obs, _, term, trunc, info = env.step(agent.act(obs, env))
        if term or trunc:
            return info, np.array(env.path)


# ------------------------------------------------------------------- steering
def test_steer_action_speaks_table_1():
    assert ACTIONS[steer_action(0.0)] == (1.0, 0.0)
    assert ACTIONS[steer_action(0.1)] == (1.0, 0.5)
    assert ACTIONS[steer_action(-0.1)] == (1.0, -0.5)
    assert ACTIONS[steer_action(1.0)] == (1.0, 1.0)
    assert ACTIONS[steer_action(-1.0, slow=True)] == (0.5, -1.0)


def test_straight_reaches_goals_on_flat_ground():
    res = evaluate("straight", "scene1", episodes=3, seed=0, mode="physics", small=True)
    assert res["agent"] == "straight" and res["actions"] == "planner"
    assert res["success_rate"] == 1.0, res["failures"]


# --------------------------------------------------------------- local planner
@pytest.mark.parametrize("mode", ["kinematic", "physics"])
def test_local_avoids_a_single_crater_where_straight_fails(mode):
    hm = crater_map()
    start, goal = (0.0, 0.0, 0.0), (16.0, 0.0)  # the crater sits on the line, halfway
    env = make_env(hm, mode=mode, max_steps=200)
    try:
        info, _ = drive(env, StraightAgent(), start, goal)
        assert info["termination"] == "attitude"  # straight into the crater
        info, path = drive(env, LocalPlannerAgent(), start, goal)
        assert info["termination"] == "goal"
        # It went round: never over the crater's bowl (rim radius 2.5 m).
        d = np.hypot(path[:, 0] - CRATER_XY[0], path[:, 1] - CRATER_XY[1])
        assert d.min() > 0.5 * CRATER_D
        assert max(abs(info["pitch_deg"]), abs(info["roll_deg"])) < 10.0
    finally:
        env.close()


def test_corridor_reaches_the_cells_the_wheels_can_touch():
    """On 0.5 m cells a 0.35 m half-width still covers the neighbouring cell's wall.

    A 0.4 m step rises between y = 0.5 and 1.0 m, so central differences read the row
    y = 0.5 as 22° and the row y = 0 as flat. A rover centred anywhere in the y = 0
    cell (|y| < 0.25) with its wheels 0.185 m out reaches into the y = 0.5 cell.
    """
    hm = from_function(20.0, 0.5, lambda x, y: np.where(y >= 1.0, 0.4, 0.0))
    i, j = hm.index_of_xy(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.5, -1.0]))
    raw = slope_map(hm)[j, i]
    assert raw[0] < 1.0 and raw[1] > 20.0  # the path's row reads flat, the wall's steep
    corr = corridor_slope(hm, LocalPlannerConfig().half_width_m)[j, i]
    assert corr[0] == pytest.approx(raw[1])  # the wall one cell over counts
    assert corr[2] < 1.0  # two cells (1 m) over it does not


@pytest.mark.slow
def test_local_passes_scene3_crests_and_walls():
    """scene3's 0.5 m cells: a corridor of crossed cells only reached 2 of these 4 goals."""
    res = evaluate("local", "scene3", episodes=4, seed=5000, mode="kinematic")
    assert res["success_rate"] >= 0.75, res["failures"]


def test_local_action_is_a_function_of_the_state_only():
    """An expert label at any state, also ones it never drove into (DAgger)."""
    env = make_env(crater_map(), mode="kinematic")
    obs, _ = env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (16.0, 0.0)})
    rng = np.random.default_rng(0)
    for _ in range(15):  # somewhere a random driver took it
        obs, *_ = env.step(int(rng.integers(10)))
    a = LocalPlannerAgent().act(obs, env)
    assert a == local_action(env) == LocalPlannerAgent().act(obs, env)  # fresh agents agree
    assert a in range(len(ACTIONS))

    # Facing the crater with its steep wall 1.25 m ahead, goal beyond it: swerve, and
    # slowly (the wall is within slow_near_m).
    env.reset(seed=0, options={"start": (4.0, 0.0, 0.0), "goal": (16.0, 0.0)})
    d = local_decision(env)
    v, w = ACTIONS[d.action]
    assert d.feasible and abs(d.heading_err_rad) > math.radians(20) and w != 0.0
    assert v == 0.5
    # Facing away from the goal on open ground: turn toward it, hardest turn.
    env.reset(seed=0, options={"start": (-10.0, 10.0, math.pi / 2), "goal": (-10.0, -5.0)})
    v, w = ACTIONS[local_action(env)]
    assert abs(w) == 1.0
    env.close()


def test_local_planner_settings_are_validated_and_override():
    with pytest.raises(ValueError, match="lookahead_m"):
        LocalPlannerConfig(lookahead_m=0.0)
    with pytest.raises(ValueError, match="fan_deg"):
        LocalPlannerConfig(fan_deg=270.0)
    agent = LocalPlannerAgent(lookahead_m=2.0)
    assert agent.cfg.lookahead_m == 2.0 and agent.name == "local"


def test_local_seen_knows_only_what_its_camera_returned():
    """The crater 40° to the left is outside the camera's 57° view: `local` sees its wall
    in the candidates that turn toward it, `local-seen` does not, and it knows no cell
    behind the rover or outside the camera's wedge."""
    env = make_env(crater_map(), mode="kinematic")
    try:
        env.reset(seed=0, options={"start": (4.0, -3.5, 0.0), "goal": (16.0, -3.5)})
        agent = SeenLocalPlannerAgent()
        agent.reset(env, 0)
        true, seen = local_decision(env), agent.decide(env)
        toward = np.degrees(true.offsets_rad) >= 35.0  # headings at the crater, out of view
        assert (true.max_slope_deg[toward] > 40.0).all()
        assert (seen.max_slope_deg[toward] < 15.0).all()
        ahead = np.abs(true.offsets_rad) <= math.radians(20.0)  # in view: the same belief
        np.testing.assert_allclose(seen.max_slope_deg[ahead], true.max_slope_deg[ahead])
        jj, ii = np.nonzero(agent.seen())
        x, y = env.hm.xy_of_index(ii, jj)
        bearing = np.degrees(np.arctan2(y + 3.5, x - 4.0))
        assert len(x) > 100 and x.min() > 4.0 and np.abs(bearing).max() < 40.0
    finally:
        env.close()


def test_local_seen_remembers_the_last_steps_only():
    env = make_env(crater_map(), mode="kinematic")
    try:
        counts = {}
        for memory in (1, 4, 0):
            env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (16.0, 0.0)})
            agent = SeenLocalPlannerAgent(memory_steps=memory)
            agent.reset(env, 0)
            known = []
            for k in range(12):  # an arc to the left: each frame sees other ground
                agent.decide(env)
                agent.decide(env)  # a second look at the same step marks nothing new
                known.append(agent.seen().copy())
                env.step(ACTIONS.index((1.0, 1.0)))
            counts[memory] = [int(m.sum()) for m in known]
            if memory == 0:  # the whole episode: what was seen stays known
                assert all((a <= b).all() for a, b in zip(known, known[1:]))
        assert counts[1][-1] < counts[4][-1] < counts[0][-1]
        assert counts[1][0] == counts[4][0] == counts[0][0]  # the first frame is all any knows
    finally:
        env.close()
    with pytest.raises(ValueError, match="memory_steps"):
        SeenLocalPlannerAgent(memory_steps=-1)


def test_local_seen_avoids_a_crater_it_sees():
    env = make_env(crater_map(), mode="kinematic", max_steps=200)
    try:
        info, path = drive(env, SeenLocalPlannerAgent(), (0.0, 0.0, 0.0), (16.0, 0.0))
    finally:
        env.close()
    assert info["termination"] == "goal"
    assert np.hypot(path[:, 0] - CRATER_XY[0], path[:, 1] - CRATER_XY[1]).min() > 0.5 * CRATER_D


@pytest.mark.slow
def test_local_reaches_most_scene2_goals():
    # A previous ad-hoc local planner reached 90 % of held-out scene2 goals; this one
    # 87.5 % (seed 1000) and 92.5 % (seed 2000) of 40 in physics mode when written.
    res = evaluate("local", "scene2", episodes=8, seed=3000, mode="physics", stratify=True)
    assert res["success_rate"] >= 0.75, res["failures"]


# ---------------------------------------------------------------------- A*s
def mound_map(slope_deg: float = 17.0):
    """Flat 40 m map with a flat-topped mound, flanks at ``slope_deg``, across y ∈ [-4, 4] at x = 0."""
    g = math.tan(math.radians(slope_deg))

    def fn(x, y):
        d = np.hypot(x, np.maximum(np.abs(y) - 4.0, 0.0))  # distance from the segment x = 0, |y| ≤ 4
        return np.minimum(0.6, g * np.maximum(2.5 - d, 0.0))

    return from_function(40.0, 0.25, fn)


def test_paper_astar_crosses_a_17_degree_mound_and_safe_goes_round():
    assert PAPER_ASTAR.max_slope_deg == RewardConfig().theta_max == 20.0 and PAPER_ASTAR.slope_cost == 0.0
    assert SAFE_ASTAR.max_slope_deg == TraversabilityConfig().max_slope_deg == 15.0 and SAFE_ASTAR.slope_cost > 0
    hm = mound_map()
    assert 16.0 < float(hm.slope_deg().max()) < 18.0
    paper = plan(hm, (-10.0, 0.0), (10.0, 0.0), PAPER_ASTAR)
    safe = plan(hm, (-10.0, 0.0), (10.0, 0.0), SAFE_ASTAR)
    assert paper.length_m == pytest.approx(20.0, abs=0.01)  # straight over it
    assert safe.length_m > 22.0
    assert np.abs(safe.waypoints[:, 1]).max() > 6.5  # round the mound's end (|y| ≤ 4 + 2.5 m)


def test_both_astars_drive_their_plans_over_and_round_the_mound():
    # The slope-cost follower goes waypoint by waypoint (it once circled its first one).
    hm = mound_map()
    env = make_env(hm, max_steps=200)
    try:
        over = drive(env, make_agent("astar", env), (-10.0, 0.0, 0.0), (10.0, 0.0))
        round_ = drive(env, make_agent("astar-safe", env), (-10.0, 0.0, 0.0), (10.0, 0.0))
    finally:
        env.close()
    assert over[0]["termination"] == round_[0]["termination"] == "goal"
    assert np.abs(over[1][:, 1]).max() < 1.0  # straight over the top
    assert np.abs(round_[1][:, 1]).max() > 6.0  # round the end
    i, j = hm.index_of_xy(round_[1][:, 0], round_[1][:, 1])
    assert hm.slope_deg()[j, i].max() < 15.0


def test_make_agent_resolves_every_built_in(flat_map):
    env = make_env(flat_map)
    a, s = make_agent("astar", env), make_agent("astar-safe", env)
    assert isinstance(a, AStarAgent) and a.name == "astar" and a.cfg == PAPER_ASTAR
    assert isinstance(s, AStarAgent) and s.name == "astar-safe" and s.cfg == SAFE_ASTAR
    assert isinstance(make_agent("straight", env), StraightAgent)
    assert isinstance(make_agent("local", env), LocalPlannerAgent)
    assert isinstance(make_agent("local-seen", env), SeenLocalPlannerAgent)
    whole = make_agent("local-seen:0", env)
    assert whole.memory_steps == 0 and whole.name == "local-seen:0"
    with pytest.raises(ValueError, match="local-seen:K needs K"):
        make_agent("local-seen:x", env)
    # one interface: every built-in is an Agent (reset(env, seed), act(obs, env), name)
    for spec in ("astar", "astar-safe", "straight", "local", "local-seen", "random"):
        assert isinstance(make_agent(spec, env), Agent), spec
    assert isinstance(RandomAgent(0), Agent)
    with pytest.raises(ValueError, match="astar-safe, local, local-seen, straight, random"):
        make_agent("no_such_agent", env)


def test_both_astars_reach_the_goal_on_scene1():
    env = stage_env("scene1", mode="kinematic")
    res = {}
    for spec in ("astar", "astar-safe"):
        agent = make_agent(spec, env)
        causes = []
        for seed in range(3):
            info, _ = drive_seeded(env, agent, seed)
            causes.append(info["termination"])
        res[spec] = causes
    assert res == {"astar": ["goal"] * 3, "astar-safe": ["goal"] * 3}


def drive_seeded(env, agent, seed: int):
    obs, info = env.reset(seed=seed)
    agent.reset(env, seed)
    while True:
        obs, _, term, trunc, info = env.step(agent.act(obs, env))
        if term or trunc:
            return info, np.array(env.path)


def test_compare_and_eval_drive_the_planners_with_the_sensors_set():
    """``--set depth.*`` reaches the env every agent of a comparison drives: with the
    camera off, ``local-seen`` knows only the lidar's returns and drives other paths."""
    from lunar_demo.agents.evaluate import compare

    kw = dict(episodes=2, small=True, mode="kinematic", record_paths=True)
    seen = compare({"seen": "local-seen"}, ["hazards"], **kw)
    blind = compare({"seen": "local-seen"}, ["hazards"], overrides={"depth": {"enabled": False}}, **kw)
    assert seen["overrides"] == {} and blind["overrides"] == {"depth": {"enabled": False}}
    a, b = (r["_detail"]["hazards"]["seen"] for r in (seen, blind))
    assert any(len(x["path"]) != len(y["path"]) or not np.allclose(x["path"], y["path"]) for x, y in zip(a, b))
    one = evaluate("local-seen", "hazards", episodes=1, small=True, mode="kinematic", record_paths=True,
                   overrides={"depth": {"enabled": False}})
    assert one["overrides"] == {"depth": {"enabled": False}}
    np.testing.assert_allclose(one["episodes_detail"][0]["path"], b[0]["path"])  # eval: the same blind rover


def test_eval_and_compare_refuse_a_bad_sensor_setting():
    from typer.testing import CliRunner

    from lunar_demo.app.cli import UserError, app

    for cmd in (["eval", "--agent", "local-seen"], ["compare", "--agents", "local-seen"]):
        res = CliRunner().invoke(app, [*cmd, "--stage", "scene1", "--episodes", "1", "--set", "depth.tilt_deg=-300"])
        assert isinstance(res.exception, UserError), res.output  # the CLI prints it as one line, exit 2
        assert "--set: depth.tilt_deg must be between -30 and 80" in str(res.exception)
        res = CliRunner().invoke(app, [*cmd, "--stage", "scene1", "--episodes", "1", "--set", "depth.tilt=3"])
        assert isinstance(res.exception, UserError) and "unknown setting 'depth.tilt'" in str(res.exception)
        res = CliRunner().invoke(app, [cmd[0], cmd[1], "local-seen:-1", "--stage", "scene1", "--episodes", "1"])
        assert isinstance(res.exception, UserError) and "local-seen:K needs K" in str(res.exception)
