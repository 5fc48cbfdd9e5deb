"""The hazards stage: a seeded, mirrored course of craters and rocks on the start-goal line."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lunar_demo.curricula import TRAIN_STAGES, load_stage
from lunar_demo.curricula import make_env as stage_env
from lunar_env.config import ConfigError
from lunar_env.env import LunarRoverEnv
from lunar_env.procedural import hazard_course
from lunar_env.stage_map import build_heightmap

from .conftest import goal_seeker

SEEDS = range(20)


@pytest.fixture(scope="module")
def small_terrain():
    return load_stage("hazards", small=True).terrain


def _line_max_slope(hm, course) -> float:
    """Steepest slope [deg] under the straight start-goal line."""
    t = np.linspace(0.0, 1.0, 400)
    x = course.start[0] + t * (course.goal[0] - course.start[0])
    y = course.start[1] + t * (course.goal[1] - course.start[1])
    i, j = hm.index_of_xy(x, y)
    return float(hm.slope_deg()[j, i].max())


def test_stage_sits_between_scene1_and_scene2():
    assert TRAIN_STAGES.index("scene1") < TRAIN_STAGES.index("hazards") < TRAIN_STAGES.index("scene2")
    cfg = load_stage("hazards")
    c = cfg.terrain.course
    assert cfg.task == "line" and cfg.goal_distance_m == c.length_m == 25.0
    assert (cfg.max_steps, cfg.reward.alpha_s) == (150, 1.0)
    assert (c.crater_d_min, c.crater_d_max) == (2.0, 6.0) and c.craters > 0 and c.rocks > 0
    # every other stage keeps the random task and has no course
    for s in TRAIN_STAGES:
        if s != "hazards":
            other = load_stage(s, small=True)
            assert other.task == "random" and other.terrain.course.length_m == 0
            assert hazard_course(other.terrain, 3) is None


def test_seeded_map_and_task(small_terrain):
    a, b = build_heightmap(small_terrain, 4), build_heightmap(small_terrain, 4)
    np.testing.assert_array_equal(a.heights, b.heights)
    assert not np.array_equal(a.heights, build_heightmap(small_terrain, 6).heights)
    tasks = []
    for _ in range(2):
        env = stage_env("hazards", small=True)
        env.reset(seed=11, options={"map_seed": 4})
        tasks.append((env.start.copy(), env.goal.copy()))
        env.close()
    np.testing.assert_array_equal(tasks[0][0], tasks[1][0])
    np.testing.assert_array_equal(tasks[0][1], tasks[1][1])
    env = stage_env("hazards", small=True)
    env.reset(seed=11, options={"map_seed": 6})
    assert not np.array_equal(env.goal, tasks[0][1])
    env.close()


def test_course_layout_is_mirrored_by_seed_pairs(small_terrain):
    for k in range(10):
        even, odd = hazard_course(small_terrain, 2 * k), hazard_course(small_terrain, 2 * k + 1)
        assert not even.mirrored and odd.mirrored
        assert even.heading == odd.heading and even.start == odd.start and even.goal == odd.goal
        for hz_e, hz_o in ((even.craters, odd.craters), (even.rocks, odd.rocks)):
            assert len(hz_e) == len(hz_o) > 0
            np.testing.assert_array_equal(hz_e.diameter, hz_o.diameter)
            np.testing.assert_allclose(even.along(hz_e.x, hz_e.y), odd.along(hz_o.x, hz_o.y), atol=1e-9)
            np.testing.assert_allclose(even.lateral(hz_e.x, hz_e.y), -odd.lateral(hz_o.x, hz_o.y), atol=1e-9)
    # different pairs, different layouts and headings
    assert hazard_course(small_terrain, 0).heading != hazard_course(small_terrain, 2).heading


def test_steep_ground_balanced_left_and_right(small_terrain):
    left = right = 0
    for s in SEEDS:
        hm = build_heightmap(small_terrain, s)
        course = hazard_course(small_terrain, s)
        xs = hm.origin[0] + np.arange(hm.heights.shape[1]) * hm.cell
        ys = hm.origin[1] + np.arange(hm.heights.shape[0]) * hm.cell
        v = course.lateral(*np.meshgrid(xs, ys))
        steep = hm.slope_deg() > 20.0
        left += int((steep & (v > hm.cell)).sum())
        right += int((steep & (v < -hm.cell)).sum())
    assert left > 0 and right > 0
    assert abs(left - right) / (left + right) < 0.05, (left, right)


def test_craters_are_fresh_and_steeper_than_the_attitude_limit(small_terrain):
    hm = build_heightmap(small_terrain, 0)
    course = hazard_course(small_terrain, 0)
    slope = hm.slope_deg()
    for x, y, d in zip(course.craters.x, course.craters.y, course.craters.diameter):
        i, j = hm.index_of_xy(x, y)
        w = int(math.ceil(0.5 * d / hm.cell))
        assert slope[j - w : j + w + 1, i - w : i + w + 1].max() > 20.0
    assert np.all(course.craters.degradation == 0.0)
    assert hm.provenance.counts["course_craters"] == len(course.craters)


def test_line_crosses_steep_ground_for_most_seeds(small_terrain):
    steep = [_line_max_slope(build_heightmap(small_terrain, s), hazard_course(small_terrain, s)) > 20.0 for s in SEEDS]
    assert sum(steep) >= 0.6 * len(steep), steep


@pytest.mark.parametrize("small", [True, False])
def test_every_task_connected_and_on_the_course(small):
    env = stage_env("hazards", small=small)
    cfg = env.cfg
    ends = set()
    for k in range(20):
        _, info = env.reset(seed=k, options={"map_seed": 300 + k})
        assert info["task_connected"] and env.map_seed == 300 + k  # no redraw was needed
        course = hazard_course(cfg.terrain, env.map_seed)
        goal = tuple(env.goal)
        assert goal in (course.start, course.goal)
        other = np.array(course.start if goal == course.goal else course.goal)
        assert np.hypot(*(env.start[:2] - other)) <= cfg.start_radius_m + 1e-9
        bearing = math.atan2(env.goal[1] - env.start[1], env.goal[0] - env.start[0])
        err = (env.start[2] - bearing + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) <= math.radians(cfg.start_yaw_jitter_deg) + 1e-9
        ends.add(goal == course.goal)
    assert ends == {True, False}  # driven both ways along the line
    env.close()


def test_astar_arrives_where_driving_straight_fails():
    from lunar_demo.agents.evaluate import evaluate

    res = evaluate("astar", "hazards", episodes=6, seed=1000, mode="kinematic", small=True)
    assert res["success_rate"] >= 5 / 6
    env = stage_env("hazards", small=True)
    arrived = 0
    for k in range(12):
        obs, _ = env.reset(seed=k, options={"map_seed": 500 + k})
        while True:
            obs, _, term, trunc, info = env.step(goal_seeker(obs))
            if term or trunc:
                arrived += info["termination"] == "goal"
                break
    env.close()
    assert arrived <= 6, arrived  # heading straight for the goal meets a hazard on most maps


def test_line_task_refused_without_a_matching_course():
    with pytest.raises(ConfigError, match="course.length_m"):
        load_stage("hazards", overrides={"goal_distance_m": 30.0})
    with pytest.raises(ConfigError, match="task must be"):
        load_stage("hazards", overrides={"task": "spiral"})
    with pytest.raises(ConfigError, match="does not fit"):
        load_stage("hazards", overrides={"terrain": {"size_m": 28.0}})
    # a course on a random-task stage is allowed (a what-if, or a preview)
    cfg = load_stage("scene1", overrides={"terrain": {"course": {"length_m": 20.0, "craters": 1}}})
    assert hazard_course(cfg.terrain, 0) is not None


def test_line_task_on_a_given_map_uses_its_seed(small_terrain):
    hm = build_heightmap(small_terrain, 8)
    cfg = dataclasses.replace(load_stage("hazards", small=True), mode="kinematic")
    env = LunarRoverEnv(config=cfg, heightmap=hm)
    env.reset(seed=0)
    course = hazard_course(small_terrain, 8)
    assert tuple(env.goal) in (course.start, course.goal)
    env.close()
