"""The Lessons tab's and the Metrics series' logic, without a browser (the browser side:
tests/test_browser_lessons.py)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from lunar_demo.app import series as ser
from lunar_demo.app.catalog import ASTAR
from lunar_demo.app.lesson_view import LessonDesk, apply_lesson, lab_agent_label, step, top_down_pose
from lunar_demo.app.lessons import load_lessons
from lunar_demo.app.panels import elevation_legend, every_nth
from lunar_demo.app.scene import LIDAR_EVERY, LIDAR_MISS_DRAWN_M, lidar_segments
from lunar_demo.app.session import LabSession
from lunar_env.config import RewardConfig
from lunar_env.terrain import flat


def rec(episode, agent="shipped: ppo_scene2", stage="scene2", **reward):
    r = {**RewardConfig().__dict__, **reward}
    return {"episode": episode, "agent": agent, "stage": stage, "mode": "physics", "reward": r, "success": True}


def test_a_series_starts_at_each_agent_stage_or_reward_change_and_names_it():
    h = [rec(1), rec(2), rec(3, alpha_s=0.0), rec(4, alpha_s=0.0, slip_b=0.2), rec(5, agent=ASTAR), rec(6)]
    segs = ser.segments(h)
    assert [(s.first, s.last) for s in segs] == [(0, 1), (2, 2), (3, 3), (4, 4), (5, 5)]
    assert [s.label for s in segs] == [
        "ppo_scene2 · scene2 · α_s=1", "ppo_scene2 · scene2 · α_s=0", "ppo_scene2 · scene2 · α_s=0 · B=0.2",
        "A* (planner) · scene2 · α_s=1", "ppo_scene2 · scene2 · α_s=1 (2)"]  # the same what-if again: its own line
    y = ser.split(np.arange(6.0), segs[:2])
    assert np.isnan(y[0][2:]).all() and list(y[0][:2]) == [0.0, 1.0] and list(np.isnan(y[1])) == [1, 1, 0, 1, 1, 1]
    assert len(ser.segments(h, limit=2)) == 2


def test_the_success_rate_restarts_with_each_series_and_clear_plots_drops_old_episodes():
    h = [rec(1), rec(2), rec(3, alpha_s=2.0), rec(4, alpha_s=2.0)]
    h[1]["success"] = False
    segs = ser.segments(h)
    rate = ser.rolling_success(np.array([float(r["success"]) for r in h]), segs)
    assert list(rate) == [1.0, 0.5, 1.0, 1.0]
    assert [r["episode"] for r in ser.since(h, 2, last=200)] == [3, 4]
    assert ser.since(h, None, last=3)[0]["episode"] == 2


def test_the_header_and_legends_read_as_words():
    assert [every_nth(n) for n in (1, 2, 3, 4, 11, 12, 13, 21, 22, 23, 111)] == [
        "every", "every 2nd", "every 3rd", "every 4th", "every 11th", "every 12th", "every 13th", "every 21st",
        "every 22nd", "every 23rd", "every 111th"]

    def labels(lo, hi):
        html = elevation_legend(lo, hi)
        return re.findall(r"<b>(.*?)</b>", html)[0], re.findall(r"<span>(.*?)</span>", html)

    title, ticks = labels(-0.012, 0.011)  # scene1: a flat plain
    assert title == "terrain elevation: flat (±1.1 cm)" and ticks == ["-1.2 cm", "1.1 cm"]
    title, ticks = labels(-0.3, 0.5)
    assert len(set(ticks)) == 5 and ticks[0] == "-30 cm" and ticks[-1] == "50 cm"
    assert labels(-3.0, 5.0)[1] == ["-3 m", "-1", "1", "3", "5 m"]


def test_the_lidar_fan_is_light_by_default_and_whole_on_request():
    n = 180
    origin = np.zeros(3)
    ends = np.column_stack([np.full(n, 20.0), np.zeros(n), np.zeros(n)])
    ends[0] = (4.0, 0.0, 0.0)
    hits = np.zeros(n, bool)
    hits[0] = True
    light = lidar_segments(origin, ends, hits)
    length = np.linalg.norm(light[:, 1] - light[:, 0], axis=1)
    assert length[0] == pytest.approx(4.0)  # a hit is drawn to where it hit
    assert length[LIDAR_EVERY] == pytest.approx(LIDAR_MISS_DRAWN_M)  # no return: a short stub
    assert (length[1:LIDAR_EVERY] == 0).all() and np.count_nonzero(length) == n // LIDAR_EVERY
    whole = lidar_segments(origin, ends, hits, every_ray=True)
    assert np.allclose(np.linalg.norm(whole[:, 1] - whole[:, 0], axis=1)[1:], 20.0)


def test_the_top_down_view_sees_the_whole_map_left_of_the_panel():
    hm = flat(50.0, 0.25)
    fov = math.radians(75)
    (x, y, z), (lx, ly, lz) = top_down_pose(hm, fov)
    cx, cy = hm.origin[0] + 25.0, hm.origin[1] + 25.0
    assert z * 2 * math.tan(fov / 2) > 50.0  # the map's height fits the view
    assert lx > cx and ly == pytest.approx(cy) and y < ly  # looks north, the map left of the centre


def test_every_shipped_lesson_drives_an_agent_this_lab_has(tmp_path):
    s = LabSession(stage="scene1", small=True, agent="astar", mode="kinematic", runs_dir=tmp_path / "runs")
    try:
        for lesson in load_lessons():
            assert lab_agent_label(lesson.agent, s.agent_options()) is not None, lesson.source
        assert lab_agent_label("astar", s.agent_options()) == ASTAR
        assert lab_agent_label("straight", s.agent_options()) is None
        assert "no lesson 99" in apply_lesson(s, 99) and s.lesson_desk.current == 0
        s.configure("alpha_s", 2.0)
        msg = step(s, +1)  # from no lesson, Next is lesson 1: scene1, ppo_scene1
        assert msg.startswith("Lesson 1: ") and s.lesson_desk.current == 1 and s.lesson_desk.version == 1
        assert s.settings()["alpha_s"] == 0.5  # scene1's own value, not the 2 set before
        assert s.settings()["mode"] == "kinematic"  # the lab's dynamics stay
        s.playback.apply_commands()  # the queued reset takes the settings
        assert s.env.cfg.reward.alpha_s == 0.5
        assert step(s, -1) == "this is the first lesson"
    finally:
        s.close()


def test_a_lesson_with_b_starts_the_ab_view_and_the_next_lesson_stops_it(tmp_path):
    from lunar_demo.app.lessons import lessons_dir

    folder = tmp_path / "lessons"
    folder.mkdir()
    one = (lessons_dir() / "01-mdp.md").read_text()
    (folder / "01.md").write_text(one.replace("agent: ppo_scene1", "agent: astar\nab: random", 1))
    (folder / "02.md").write_text(one.replace("number: 1", "number: 2", 1).replace("agent: ppo_scene1", "agent: astar", 1))
    s = LabSession(stage="scene1", small=True, agent="astar", mode="kinematic", runs_dir=tmp_path / "runs")
    try:
        s.start()
        s.lesson_desk = LessonDesk(s.stages, folder=folder)
        assert s.lesson_desk.lessons[0].ab == "random", s.lesson_desk.error
        msg = apply_lesson(s, 1)
        assert "B = random in the A/B view" in msg
        assert s.ab is not None and s.ab.running and s.ab.label == "random" and s.ab.settings == {}
        msg = apply_lesson(s, 2)
        assert "A/B stopped" in msg and not s.ab.running
        (folder / "01.md").write_text(one.replace("agent: ppo_scene1", "agent: astar\nab: ppo_nowhere", 1))
        s.lesson_desk = LessonDesk(s.stages, folder=folder)
        assert "which this lab does not have" in apply_lesson(s, 1) and s.lesson_desk.current == 0
    finally:
        s.close()


def test_a_broken_lesson_folder_is_a_message_not_a_crash(tmp_path):
    (tmp_path / "01-x.md").write_text("no front matter")
    desk = LessonDesk(["scene1"], folder=tmp_path)
    assert desk.lessons == [] and "01-x.md" in desk.error and desk.options() == ("choose a lesson…",)
