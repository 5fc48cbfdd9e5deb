"""LunarRoverEnv: spaces, determinism, Table 1, golden kinematics, reward, terminations."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import lunar_env  # noqa: F401  (registers LunarRover-v0)
from lunar_demo.curricula import STAGES
from lunar_demo.curricula import make_env as stage_env
from lunar_env.config import ConfigError
from lunar_env.env import ACTIONS, LunarRoverEnv
from lunar_env.terrain import TerrainError, flat

from .conftest import goal_seeker, make_env, plane_map, wall_map

MODES = ("kinematic", "physics")


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("stage", STAGES)
def test_check_env_every_stage_small(stage, mode):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = stage_env(stage, mode=mode, small=True)
    gym_check(env, skip_render_check=True)
    sb3_check(env, warn=True)
    env.close()


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("stage", ["scene1", "scene2"])
def test_check_env_full_size(stage, mode):
    from gymnasium.utils.env_checker import check_env as gym_check

    env = gym.make("LunarRover-v0", stage=stage, mode=mode)
    gym_check(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["scene3", "test1"])
def test_check_env_large_stages(stage):
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = stage_env(stage, mode="kinematic")
    sb3_check(env, warn=True)
    env.close()


def test_spaces_are_the_papers():
    env = stage_env("scene2", small=True)
    sp = env.observation_space
    assert sp["depth"].shape == (4, 80, 80) and sp["depth"].dtype == np.uint8
    assert sp["lidar"].shape == (3, 180) and sp["lidar"].dtype == np.float32
    assert sp["state"].shape == (4,)
    assert env.action_space.n == 10
    # spaces never change between stages
    for s in STAGES:
        assert stage_env(s, small=True).observation_space == sp


@pytest.mark.parametrize("mode", MODES)
def test_determinism_same_seed(mode):
    a = stage_env("scene2", mode=mode, small=True)
    b = stage_env("scene2", mode=mode, small=True)
    oa, ia = a.reset(seed=7)
    ob, ib = b.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(50):
        act = int(rng.integers(10))
        ra, rb = a.step(act), b.step(act)
        for key in ("depth", "lidar", "state"):
            np.testing.assert_array_equal(ra[0][key], rb[0][key])
        assert ra[1:4] == rb[1:4]
        ia, ib = ra[4], rb[4]
        assert set(ia) == set(ib)
        for k in ia:
            if isinstance(ia[k], np.ndarray):
                np.testing.assert_array_equal(ia[k], ib[k])
            else:
                assert ia[k] == ib[k], k
        if ra[2] or ra[3]:
            a.reset(seed=8)
            b.reset(seed=8)
    a.close()
    b.close()


def test_different_seeds_differ():
    a = stage_env("scene2", small=True)
    o1, _ = a.reset(seed=1)
    s1 = a.start.copy()
    o2, _ = a.reset(seed=2)
    assert not np.allclose(s1, a.start)


def test_table1_action_by_action(flat_map):
    env = make_env(flat_map)
    for k, (v, w) in enumerate(ACTIONS):
        env.reset(seed=k, options={"start": (0, 0, 0), "goal": (15, 0)})
        _, _, _, _, info = env.step(k)
        assert (info["v_cmd"], info["omega_cmd"]) == (v, w)
    assert ACTIONS[0] == (1.0, 1.0) and ACTIONS[4] == (1.0, -1.0)
    assert ACTIONS[5] == (0.5, 1.0) and ACTIONS[9] == (0.5, -1.0)


@pytest.mark.parametrize("mode", MODES)
def test_golden_straight_and_left_turn(flat_map, mode):
    env = make_env(flat_map, mode=mode)
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (15, 15)})
    for _ in range(10):  # action 2 for 2 s
        _, _, _, _, info = env.step(2)
    x, y, _ = info["position"]
    if mode == "kinematic":  # Eq. 2 exactly: 1 m/s for 2 s
        assert x == pytest.approx(2.0, abs=0.02) and abs(y) < 0.02
    else:  # from rest under lunar traction: the speed ramps at max_accel_mps2 first
        a = env.cfg.rover.max_accel_mps2
        assert x == pytest.approx(2.0 - 1.0 / (2 * a), rel=0.1) and abs(y) < 0.1
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (15, 15)})
    for _ in range(5):
        env.step(0)  # ω = +1 rad/s: turns left
    assert env.state_rover.yaw > 0.3 and env.state_rover.position[1] > 0.05  # left = +yaw, +y
    env.close()


def test_eq6_on_known_slope():
    hm = plane_map(slope_deg=10.0)
    env = make_env(hm)
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (18, 0)})  # heading uphill (+x)
    _, r, _, _, info = env.step(7)
    assert info["pitch_deg"] == pytest.approx(10.0, abs=0.05)
    assert info["slip_model"] == pytest.approx(0.07 * math.exp(0.10 * 10.0), rel=1e-2)
    assert info["slip_angle_model_deg"] == pytest.approx(1.32 * math.exp(0.16 * abs(info["roll_deg"])), rel=1e-6)
    t = info["reward_terms"]
    assert t["slip"] == pytest.approx(-info["slip_model"] * info["slip_angle_model_deg"])
    assert r == pytest.approx(t["r_dis"] + 0.5 * t["r_safe"])  # scene1 α_s = 0.5
    # downhill: slip shrinks (θ negative)
    env.reset(seed=0, options={"start": (0, 0, math.pi), "goal": (-18, 0)})
    _, _, _, _, down = env.step(7)
    assert down["slip_model"] == pytest.approx(0.07 * math.exp(-1.0), rel=1e-2)


def test_measured_slip_switch_for_reward():
    env = make_env(plane_map(slope_deg=10.0), reward={"slip_source": "measured"})
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (18, 0)})
    _, _, _, _, info = env.step(7)
    assert info["reward_terms"]["slip"] == pytest.approx(-info["slip_measured"] * info["slip_angle_measured_deg"])


def test_alpha_s_weights_safety(flat_map):
    rs = []
    for alpha in (0.0, 1.0):
        env = make_env(flat_map, reward={"alpha_s": alpha})
        env.reset(seed=0, options={"start": (0, 0, 0), "goal": (15, 0)})
        rs.append(env.step(2)[1])
    assert rs[0] - rs[1] == pytest.approx(0.07 * 1.32, rel=0.02)  # flat: slip·β = A·C


def test_termination_goal(flat_map):
    env = make_env(flat_map)
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (2.5, 0)})
    for _ in range(20):
        _, r, term, trunc, info = env.step(2)
        if term:
            break
    assert info["termination"] == "goal" and info["is_success"] and term and not trunc
    assert info["reward_terms"]["goal"] == 10.0


def test_termination_collision_with_wall():
    env = make_env(wall_map(4.0))
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (15, 0)})
    for _ in range(30):
        _, r, term, _, info = env.step(2)
        if term:
            break
    assert info["termination"] == "collision"
    assert info["nearest_obstacle"] < 0.5 and info["reward_terms"]["collision"] == -10.0
    assert info["position"][0] < 4.0


def test_termination_attitude_on_steep_slope():
    env = make_env(plane_map(slope_deg=25.0), max_spawn_slope_deg=30.0)
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (15, 0)})
    _, _, term, _, info = env.step(7)
    assert term and info["termination"] == "attitude" and info["reward_terms"]["attitude"] == -10.0


def test_termination_out_of_map(flat_map):
    env = make_env(flat_map)
    env.reset(seed=0, options={"start": (28.0, 0, 0), "goal": (0, 0)})
    for _ in range(10):
        _, _, term, _, info = env.step(2)
        if term:
            break
    assert info["termination"] == "out_of_map"


def test_truncation_at_T(flat_map):
    env = make_env(flat_map, max_steps=5)
    env.reset(seed=0, options={"start": (0, 0, 0), "goal": (0, 20)})
    for k in range(5):
        _, _, term, trunc, info = env.step(7)  # drives away from the goal
    assert trunc and not term and info["termination"] == "time_limit"


def test_info_fields_every_step():
    env = stage_env("scene2", small=True)
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(3)
    for k in ("v_cmd", "omega_cmd", "pitch_deg", "roll_deg", "slip_model", "slip_angle_model_deg",
              "slip_measured", "slip_angle_measured_deg", "position", "distance_to_goal",
              "nearest_obstacle", "reward_terms", "termination", "is_success"):
        assert k in info
    assert set(info["reward_terms"]) >= {"progress", "goal", "collision", "attitude", "slip", "r_dis", "r_safe"}


def test_spawn_rules():
    env = stage_env("scene2", small=True)
    for s in range(10):
        env.reset(seed=s)
        assert np.hypot(*env.start[:2]) <= 5.0 + 1e-9
        assert np.hypot(*(env.goal - env.start[:2])) == pytest.approx(15.0)
        assert env.hm.contains(*env.goal, 2.0)


def test_configure_applies_at_next_reset(flat_map):
    env = make_env(flat_map)
    env.reset(seed=0)
    msg = env.configure(reward={"alpha_s": 0.0})
    assert "next reset" in msg and env.cfg.reward.alpha_s == 0.5
    env.reset(seed=0)
    assert env.cfg.reward.alpha_s == 0.0


def test_a_new_stage_config_switches_the_map_at_reset():
    """Curriculum promotion (configure through env_method) and the lab (reset options) both
    hand the env a whole config; a new stage forgets the fixed map seed of the old one."""
    from lunar_demo.curricula import load_stage

    env = stage_env("scene1", small=True, map_seed=5)
    env.reset(seed=0)
    a = env.hm.size_m
    env.configure(load_stage("scene2", small=True), new_map=True)
    env.reset(seed=0)
    assert env.cfg.name == "scene2-small" and env.hm.size_m != a
    env.reset(seed=0, options={"config": load_stage("scene1", small=True)})
    assert env.cfg.name == "scene1-small" and env.hm.size_m == a
    with pytest.raises(ConfigError, match="takes an EnvConfig"):
        LunarRoverEnv("scene1")


def test_render_and_snapshot():
    env = stage_env("scene2", small=True, render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(2)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.std() > 5
    snap = env.snapshot()
    assert snap["lidar_endpoints"].shape == (180, 3) and snap["depth_m"].shape == (80, 80)
    assert snap["path"].shape == (6, 3) and snap["wheel_points"].shape == (4, 3)
    assert isinstance(snap["reward_terms"]["total"], float)


# hazards puts craters and rocks on the straight start-goal line by design, so the
# scripted goal-seeker is meant to fail there: tests/test_hazards.py drives it with A*.
@pytest.mark.parametrize("stage", [s for s in STAGES if s != "hazards"])
def test_random_rollout_and_scripted_drive_small(stage):
    env = stage_env(stage, small=True)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(40):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    causes = []
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        while True:
            obs, _, term, trunc, info = env.step(goal_seeker(obs))
            if term or trunc:
                causes.append(info["termination"])
                break
    assert "goal" in causes, causes


@pytest.mark.parametrize("slope", [0.0, 5.0])
def test_physics_and_kinematic_agree_on_gentle_ground(slope):
    # Tolerances: the physics rover ramps its speed at max_accel_mps2 from rest (a lag
    # of v²/2a = 0.5 m the kinematic model does not have) and skid-steer yaw rates are
    # within ~12 % of the command, so 0.5 m + 10 % of the distance, 15° of heading.
    hm = plane_map(slope_deg=slope)
    actions = [2] * 6 + [1] * 5 + [7] * 4 + [3] * 5
    out = {}
    for mode in MODES:
        env = make_env(hm, mode=mode)
        env.reset(seed=0, options={"start": (-5.0, -3.0, 0.3), "goal": (20.0, 20.0)})
        for a in actions:
            _, _, _, _, info = env.step(a)
        out[mode] = (info["position"], env.state_rover.yaw, info["pitch_deg"], info["roll_deg"])
        env.close()
    (pk, yk, thk, phk), (pp, yp, thp, php) = out["kinematic"], out["physics"]
    travelled = np.hypot(pk[0] + 5.0, pk[1] + 3.0)
    assert np.hypot(*(pk[:2] - pp[:2])) < 0.5 + 0.1 * travelled
    assert abs((yk - yp + math.pi) % (2 * math.pi) - math.pi) < math.radians(15)
    assert abs(pk[2] - pp[2]) < 0.05 + math.tan(math.radians(slope)) * (0.5 + 0.1 * travelled)
    # attitude depends on the heading on a slope: compare against the mode's own heading
    expect_pitch_k = math.degrees(math.atan(math.tan(math.radians(slope)) * math.cos(yk)))
    expect_pitch_p = math.degrees(math.atan(math.tan(math.radians(slope)) * math.cos(yp)))
    assert thk == pytest.approx(expect_pitch_k, abs=0.3)
    assert thp == pytest.approx(expect_pitch_p, abs=1.0)


def test_map_seed_selects_and_new_map_every():
    env = stage_env("scene2", small=True, overrides={"new_map_every": 2})
    env.reset(seed=0, options={"map_seed": 5})
    a = env.hm
    env.reset(seed=1, options={"map_seed": 5})
    assert env.hm is a  # same seed: no rebuild; the map's second episode
    env.reset(seed=2)
    assert env.hm is not a and env.map_seed != 5  # every 2 resets: a fresh map
    b = stage_env("scene2", small=True)
    b.reset(seed=0, options={"map_seed": 5})
    np.testing.assert_array_equal(b.hm.heights, a.heights)


def test_start_heading_faces_goal_within_jitter():
    env = stage_env("scene2", small=True)
    for s in range(20):
        env.reset(seed=s)
        bearing = math.atan2(env.goal[1] - env.start[1], env.goal[0] - env.start[0])
        err = (env.start[2] - bearing + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) <= math.radians(30.0) + 1e-9


def _ring_map(gap: bool):
    """Flat 60 m map with a 2 m high, 1 m thick ring wall of radius 8 m round the origin."""
    from lunar_env.terrain import from_function

    def fn(x, y):
        r = np.hypot(x, y)
        wall = (r > 8.0) & (r < 9.0)
        if gap:
            wall &= ~(np.abs(np.arctan2(y, x)) < 0.4)
        return np.where(wall, 2.0, 0.0)

    return from_function(60.0, 0.25, fn)


def test_tasks_are_connected_by_gentle_ground():
    # Start inside the ring (start_radius 5 m), goal 15 m away: only a gap makes it reachable.
    env = make_env(_ring_map(gap=True), goal_distance_m=15.0)
    for seed in range(5):
        env.reset(seed=seed)  # inside the ring, goal outside: reachable through the gap
        assert np.hypot(*env.start[:2]) < 8.0 and np.hypot(*env.goal) > 9.0
    assert env.reset(seed=0)[1]["task_connected"]
    walled = make_env(_ring_map(gap=False), goal_distance_m=15.0)
    _, info = walled.reset(seed=0)  # no connected task exists: one on gentle ground, flagged
    assert not info["task_connected"] and np.hypot(*walled.goal) > 9.0
    unchecked = make_env(_ring_map(gap=False), goal_distance_m=15.0, connected_task_slope_deg=0)
    unchecked.reset(seed=0)
    assert np.hypot(*unchecked.goal) > 9.0  # placed behind the wall, as asked


def test_a_map_with_its_centre_in_a_crater_is_replaced_by_the_next_seed():
    # scene3's procedural map 5 has no ground under 12° within 5 m of its centre.
    env = stage_env("scene3", mode="kinematic")
    _, info = env.reset(seed=0, options={"map_seed": 5})
    assert env.map_seed == 6 and info["task_connected"]
    # The replaced map leaves no trace: the same seed on map 6 itself draws the same task
    # and leaves the same random state (gymnasium's check_env asks this of reset(seed=)).
    first = (env.start.copy(), env.goal.copy(), env.np_random.bit_generator.state)
    env.reset()
    env.reset(seed=0)  # map 6 is kept
    assert env.map_seed == 6
    np.testing.assert_array_equal(first[0], env.start)
    np.testing.assert_array_equal(first[1], env.goal)
    assert first[2] == env.np_random.bit_generator.state
    fixed = make_env(plane_map(60.0, slope_deg=30.0))  # a given map is never replaced
    with pytest.raises(TerrainError, match="gentler"):
        fixed.reset(seed=0)


def test_state_attitude_adds_pitch_and_roll_over_their_limits():
    paper = make_env(plane_map(slope_deg=10.0))
    assert paper.observation_space["state"].shape == (4,)
    env = make_env(plane_map(slope_deg=10.0), state_attitude=True)
    assert env.observation_space["state"].shape == (6,)
    # facing uphill (+x) the rover pitches 10° nose-up: 10/20 of θ_max; facing +y it rolls
    obs, info = env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (10.0, 0.0)})
    assert env.observation_space.contains(obs)
    assert abs(obs["state"][4]) == pytest.approx(0.5, abs=0.03) and abs(obs["state"][5]) < 0.03
    assert obs["state"][4] * info["pitch_deg"] > 0  # same sign as the env's pitch
    obs, _ = env.reset(seed=0, options={"start": (0.0, 0.0, math.pi / 2), "goal": (0.0, 10.0)})
    assert abs(obs["state"][5]) == pytest.approx(0.5, abs=0.03) and abs(obs["state"][4]) < 0.03
    # the first four components are the paper's, unchanged
    p_obs, _ = paper.reset(seed=0, options={"start": (0.0, 0.0, math.pi / 2), "goal": (0.0, 10.0)})
    assert np.array_equal(p_obs["state"], obs["state"][:4])
    with pytest.raises(ConfigError, match="state_attitude"):
        env.configure(state_attitude=False)
    env.close()
    paper.close()
