"""Side by side (A/B, app/ab.py) without a browser: B follows A's tasks in lock-step, the
card counts the pairs, and the paired verdict on a known table; the card's text."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunar_demo.app import ab as ab_mod
from lunar_demo.app.ab import MIN_PAIRS, ABRun, PairCard
from lunar_demo.app.ab_view import card_markdown
from lunar_demo.app.catalog import ASTAR, RANDOM


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from lunar_demo.app.session import LabSession

    s = LabSession(stage="scene1", agent="astar", mode="kinematic", small=True,
                   runs_dir=tmp_path_factory.mktemp("ab-runs"), seed=3)
    s.preload_agent()  # no threads: the test ticks the playback and the A/B stepper itself
    s.playback.speed = 200.0  # 10 control steps per tick
    yield s
    s.close()


def drive(session, ab: ABRun, pairs: int, max_ticks: int = 4000) -> list[tuple]:
    """Tick A and B in turn until ``pairs`` pairs are on the card; returns every (A task, B task) seen."""
    seen = []
    for _ in range(max_ticks):
        session.playback.tick()
        ab.tick()
        t = ab.task()
        if t is not None and t["episode"] == session.episode:
            env = session.env
            seen.append((session.seed, env.start.copy(), env.goal.copy(), t))
        if len(ab.card) >= pairs:
            return seen
    raise AssertionError(f"only {len(ab.card)} pairs after {max_ticks} ticks")


def test_b_drives_a_s_tasks_in_lock_step_and_the_card_counts_the_pairs(session):
    ab = ABRun(session, RANDOM, session.catalog.build(RANDOM, 0), {"alpha_s": 0.0})
    first = session.episode
    seen = drive(session, ab, pairs=3)
    # Same task seeds: whenever B is on A's episode, it has A's seed, start and goal.
    assert {t["episode"] for *_, t in seen} == {first, first + 1, first + 2}
    for seed, start, goal, t in seen:
        assert t["seed"] == seed
        np.testing.assert_array_equal(t["start"], start)
        np.testing.assert_array_equal(t["goal"], goal)
    assert ab.env.hm is session.env.hm  # the same map object, its own env
    assert ab.env is not session.env
    assert ab.env.cfg.reward.alpha_s == 0.0 and session.env.cfg.reward.alpha_s != 0.0  # B's settings on top
    # The card's pairs are A's episode records beside B's, task by task.
    by_ep = {r["episode"]: r for r in session.history}
    c = ab.card.counts()
    assert c["episodes"] == len(ab.card.pairs) == 3
    for p in ab.card.pairs:
        rec = next(r for r in by_ep.values() if r["seed"] == p["seed"])
        assert p["a"]["success"] == float(rec["success"])
        assert p["a"]["path_length_m"] == pytest.approx(rec["path_length_m"])
        assert p["a"]["slip"] == pytest.approx(rec["slip_rate_model"])  # kinematic: the Eq. 6 model
    assert c["success_a"] == sum(p["a"]["success"] > 0 for p in ab.card.pairs)
    assert c["success_b"] == sum(p["b"]["success"] > 0 for p in ab.card.pairs)
    assert c["both"] + c["only_a"] + c["only_b"] + c["neither"] == 3
    text = card_markdown(ab, session.agent_label)
    assert "3 paired episodes" in text and "more to go" in text and "α\\_s = 0" in text
    ab.close()


def test_a_reset_drops_the_abandoned_task(session):
    ab = ABRun(session, ASTAR, session.catalog.build(ASTAR), {})
    for _ in range(400):  # until B is on A's episode, both under way and A not yet done
        session.playback.tick()
        ab.tick()
        t = ab.task()
        if (t is not None and t["episode"] == session.episode and ab.env.step_count > 2
                and not any(r["episode"] == session.episode for r in session.history)):
            break
    abandoned, before = ab.task(), len(ab.card)
    session.reset(seed=77)  # A abandons that task
    drive(session, ab, pairs=before + 1)
    assert [p["seed"] for p in ab.card.pairs[before:]] == [77]  # the abandoned task is not paired
    assert abandoned["episode"] not in {r["episode"] for r in session.history}
    ab.close()


def _card(both: int, only_a: int, only_b: int, neither: int) -> PairCard:
    card = PairCard()
    rec = {"path_length_m": 20.0, "slip_rate_measured": 0.01, "slip_angle_measured_deg": 1.0,
           "slip_rate_model": 0.02, "slip_angle_model_deg": 2.0, "max_pitch_deg": 5.0, "max_roll_deg": 3.0}
    k = 0
    for sa, sb, n in ((True, True, both), (True, False, only_a), (False, True, only_b), (False, False, neither)):
        for _ in range(n):
            a = {**rec, "success": sa, "path_length_m": 20.0 + k}
            b = {**rec, "success": sb, "path_length_m": 18.0 + k}
            card.add("scene1", k, "physics", a, b)
            k += 1
    return card


def test_the_paired_verdict_on_a_known_table():
    card = _card(both=2, only_a=8, only_b=0, neither=2)
    assert card.counts() == {"episodes": 12, "success_a": 10, "success_b": 2, "both": 2, "only_a": 8,
                             "only_b": 0, "neither": 2}
    v = card.verdict()
    assert v["table"] == [[2, 8], [0, 2]]
    assert v["p_value"] == pytest.approx(2 * 0.5 ** 8)  # exact McNemar: 8 discordant, all one way
    m = card.means()
    assert m["success"]["diff"] == pytest.approx(8 / 12)
    assert m["path_length_m"]["diff"] == pytest.approx(2.0) and m["path_length_m"]["se"] == pytest.approx(0.0)
    # Balanced discordance: no difference (p = 1); below MIN_PAIRS: no verdict yet.
    assert _card(both=3, only_a=4, only_b=4, neither=1).verdict()["p_value"] == pytest.approx(1.0)
    assert _card(both=1, only_a=MIN_PAIRS - 3, only_b=0, neither=1).verdict() is None
    assert math.isnan(PairCard().means()["slip"]["diff"])


def test_the_card_text_gives_the_verdict():
    class Run:  # what card_markdown reads of an ABRun
        label, settings, running, error = "shipped: ppo_scene1", {"alpha_s": 0.0}, True, ""

    run = Run()
    run.card = _card(both=2, only_a=8, only_b=0, neither=2)
    text = card_markdown(run, "A* (planner)")
    assert "**A reaches the goal more often** (McNemar exact p = 0.00781 < 0.05)" in text
    assert "| success | 10/12 | 2/12 | +67 points |" in text
    assert "slip rate (measured)" in text
    run.card = _card(both=3, only_a=4, only_b=4, neither=1)
    assert "no significant difference in success" in card_markdown(run, "A* (planner)")


def test_start_refuses_bad_input_with_a_message(session):
    assert "unknown agent" in session.start_ab("no such agent")
    assert "by hand" in session.start_ab("keyboard / teleop")
    assert "B's settings" in session.start_ab(ASTAR, {"alpha_s": 99.0})
    same = session.settings()["alpha_s"]
    assert "B would be A" in session.start_ab(session.agent_label, {"alpha_s": same})  # nothing to compare
    assert session.ab is None or not session.ab.running
    assert "not running" in ab_mod.stop(session)
