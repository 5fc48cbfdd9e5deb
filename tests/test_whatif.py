"""What-if re-scoring (app/rescore.py), the Train card and its ETA (app/train_card.py,
app/finetune.py, app/trainer.py), and that training never switches the lab's agent by
itself (app/catalog.py, app/session.py): plain values and a session without a browser."""

from __future__ import annotations

import math
import shutil
import time

import numpy as np
import pytest

from lunar_demo.agents.store import shipped_agents_dir
from lunar_demo.app import finetune, train_card
from lunar_demo.app.rescore import Rescorer, Task, resample, score_path
from lunar_demo.app.trainer import BENCH_STEPS_PER_S, MAX_TIMESTEPS, MIN_TIMESTEPS, TrainingManager
from lunar_env.config import EnvConfig, RewardConfig
from lunar_env.terrain import flat, from_function

R = RewardConfig()  # the paper's constants: A = 0.07, C = 1.32, θ_max = φ_max = 20°, d_goal = 1 m


# --------------------------------------------------------------------------- scoring
def test_resample_keeps_ends_and_spacing():
    pts = resample(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.5]]), 0.2)
    assert pts[0].tolist() == [0.0, 0.0] and pts[-1].tolist() == [1.0, 0.5]
    assert np.allclose(np.hypot(*np.diff(pts, axis=0).T)[:-1], 0.2)


def test_straight_path_on_flat_ground_scores_its_progress_and_the_goal():
    # 10.1 m to the goal in 0.2 m steps: inside d_goal = 1 m at step 46 (0.9 m left),
    # so progress counts steps 1-45 (10.1 - 1.1 = 9.0 m) and the goal step adds +10.
    s = score_path(flat(20.0, 0.25), np.array([[-5.0, 0.0], [5.1, 0.0]]), np.array([5.1, 0.0]), R)
    assert s.end == "goal" and s.steps == 46
    assert s.r_dis == pytest.approx(9.0 + 10.0)
    # Flat: θ = φ = 0, so every step slips A·e⁰ with β = C·e⁰ (Eq. 6): r_safe = −46·A·C.
    assert s.slip_mean == pytest.approx(R.slip_a) and s.beta_mean == pytest.approx(R.slip_c)
    assert s.r_safe == pytest.approx(-46 * R.slip_a * R.slip_c)
    assert s.total == pytest.approx(s.r_dis + R.alpha_s * s.r_safe)


def test_a_path_up_a_steep_slope_ends_at_the_attitude_limit():
    k = math.tan(math.radians(30.0))  # a 30° ramp along +x, past θ_max = 20°
    s = score_path(from_function(20.0, 0.25, lambda x, y: k * x), np.array([[-5.0, 0.0], [5.0, 0.0]]),
                   np.array([5.0, 0.0]), R)
    assert s.end == "attitude" and s.steps == 1
    assert s.max_pitch_deg == pytest.approx(30.0, abs=0.5)
    assert s.attitude == -10.0 and s.r_safe == -10.0  # Eq. 5: the penalty replaces the slip term
    assert s.r_dis == pytest.approx(0.2)


def test_raising_alpha_s_costs_a_slipping_path_more_and_flips_the_ranking():
    # y < 3 m is a 15° side slope (for a drive along x), y ≥ 3 m flat.
    k = math.tan(math.radians(15.0))
    hm = from_function(30.0, 0.25, lambda x, y: k * np.maximum(3.0 - y, 0.0))
    goal = np.array([6.0, 0.0])
    across = np.array([[-6.0, 0.0], [6.0, 0.0]])  # reaches the goal rolled 15°: β = C·e^{15D} ≈ 14.5°
    detour = np.array([[-6.0, 0.0], [-6.0, 5.0], [4.0, 5.0]])  # down to the flat, stops short of the goal
    score = {a: {name: score_path(hm, p, goal, RewardConfig(alpha_s=a)) for name, p in
                 (("across", across), ("detour", detour))} for a in (0.0, 1.0)}
    a0, a1 = score[0.0], score[1.0]
    assert a0["across"].end == "goal" and a0["detour"].end == "path end"
    assert a0["across"].max_roll_deg == pytest.approx(15.0, abs=0.5)
    drop = {n: a0[n].total - a1[n].total for n in a0}
    assert drop["across"] > 5 * drop["detour"] > 0  # α_s weighs the slipping path's r_safe
    assert a0["across"].total > a0["detour"].total  # α_s = 0: progress and the goal decide
    assert a1["across"].total < a1["detour"].total  # α_s = 1: the slip decides


def test_rescorer_rescoring_follows_the_settings_and_a_pin_keeps_the_task():
    box = {"cfg": EnvConfig(), "version": 0}
    rs = Rescorer(lambda: box["cfg"], lambda: box["version"])
    hm = flat(20.0, 0.25)

    def task(ep):
        return Task(episode=ep, seed=ep, stage="flat", hm=hm, start=np.array([-5.0, 0.0, 0.0]),
                    goal=np.array([5.0, 0.0]), agent_path=np.array([[-5.0, 0.0], [0.0, 1.0], [3.0, 0.0]]))

    def wait(pred, what):
        t_end = time.monotonic() + 60
        while not pred():
            assert time.monotonic() < t_end, f"no {what}"
            rs.poke()
            time.sleep(0.02)

    try:
        assert rs.offer(task(1))
        wait(lambda: rs.result is not None, "first result")
        first = rs.result
        assert {s.key for s in first.scores} == {"agent", "astar", "astar-safe", "straight"}
        assert [s.total for s in first.scores] == sorted((s.total for s in first.scores), reverse=True)
        box["cfg"], box["version"] = EnvConfig(reward=RewardConfig(alpha_s=5.0)), 1
        wait(lambda: rs.result.settings_version == 1, "re-score after the settings change")
        assert rs.result.task is first.task and rs.result.reward.alpha_s == 5.0
        by = {s.key: s for s in rs.result.scores}
        assert by["straight"].total == pytest.approx(by["straight"].r_dis + 5.0 * by["straight"].r_safe)
        rs.pinned = True
        assert not rs.offer(task(2)) and rs.task.episode == 1
        rs.pinned = False
        assert rs.offer(task(2)) and rs.task.episode == 2
    finally:
        rs.close()


# --------------------------------------------------------------------------- budgets and ETA
def test_fine_tune_budget_and_eta_text():
    assert finetune.budget(0.01, 80.0) == MIN_TIMESTEPS  # the trainer's least budget
    assert finetune.budget(2.0, 80.0) == 9600
    assert finetune.budget(120.0, 1e6) == MAX_TIMESTEPS
    info = {"algo": "ppo", "preset": {"n_steps": 256, "n_envs": 2}}
    assert finetune.whole_rollouts(64, info, 1) == 256 and finetune.whole_rollouts(600, info, None) == 1024
    assert finetune.duration(95) == "1 min 35 s" and finetune.duration(4000) == "1 h 06 min"
    assert finetune.eta(20_000, 80.0, "x") == "≈ 4 min 10 s (20,000 steps at 80 steps/s, x)"
    assert finetune.eta(800, 80.0, "x", 30.0) == "≈ 40 s (800 steps at 80 steps/s, x + 30 s to start)"
    assert finetune.check_minutes(0) and finetune.check_minutes("nan") and finetune.check_minutes(2.0) is None


def test_measured_rate_replaces_the_benchmark_figure_and_is_kept(tmp_path):
    tr = TrainingManager(tmp_path)
    rate, source = tr.measured_rate()
    assert rate == BENCH_STEPS_PER_S and "serve-bench" in source
    tr.status.timesteps = 256  # one rollout: mostly warm-up, not a rate
    tr._keep_rate(3.0, "ppo-ft-alpha1-1")
    assert tr.measured_rate()[0] == BENCH_STEPS_PER_S
    tr.status.timesteps = 4096
    tr._keep_rate(23.5, "train-1-ppo")
    assert TrainingManager(tmp_path).measured_rate() == (23.5, "measured by train-1-ppo on this server")
    tr.startup_s = 40.0
    assert "plus 40 s to start a run: 20,000 steps ≈ 14 min 51 s" in train_card.rate_text(tr)


# --------------------------------------------------------------------------- the session: nothing switches silently
@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from lunar_demo.app.session import LabSession

    runs = tmp_path_factory.mktemp("whatif-runs")
    # A finished run of this server: a copy of a shipped agent under a run's name.
    shutil.copytree(shipped_agents_dir() / "ppo_scene2", runs / "train-1-ppo")
    tr = TrainingManager(runs)
    s = LabSession(stage="scene1", agent="astar", mode="kinematic", small=True, runs_dir=runs, trainer=tr)
    s.preload_agent()
    s.playback.apply_commands()
    yield s
    s.close()


def _drain(s, label: str) -> None:
    """Apply the playback's commands until ``label`` drives (the catalog loads on its own thread)."""
    t_end = time.monotonic() + 60
    while s.agent_label != label:
        assert time.monotonic() < t_end, f"{label} never arrived (driving {s.agent_label})"
        time.sleep(0.05)
        s.playback.apply_commands()


def test_train_card_lists_the_changed_reward_settings_and_stage(lab):
    assert "all scene1 (small)'s own values" in train_card.settings_text(lab)
    lab.configure("alpha_s", 0.25)
    try:
        text = train_card.settings_text(lab)
        assert "**scene1 (small)**" in text and "α_s = 0.25 (the stage's 0.5)" in text
        assert "kinematic mode" in text
    finally:
        lab.configure("alpha_s", 0.5)


def test_a_finished_run_does_not_take_over_and_switching_is_reversible(lab):
    assert lab.drive_live is False  # the live policy drives only when the operator ticks it
    lab.trainer.finished_runs.append("train-1-ppo")
    lab.catalog.training_finished("train-1-ppo")
    lab.playback.apply_commands()
    assert lab.agent_label == "A* (planner)"
    assert "trained: train-1-ppo is ready; the rover keeps its agent" in lab.messages[-1][1]
    assert "trained: train-1-ppo is ready and not driving" in train_card.agent_text(lab)
    # Compare takes the shipped PPO, not the run the operator has not picked.
    assert lab.catalog.pick_policy("ppo", lab.agent_label, "scene1-small")[0].startswith("shipped: ")
    lab.drive_choice("trained agent")
    _drain(lab, "trained: train-1-ppo")
    assert lab.catalog.pick_policy("ppo", lab.agent_label, "scene1-small")[0] == "trained: train-1-ppo"
    # It was trained on scene2: the lab says so on scene1, and offers scene1's own agent if one ships.
    note = lab.agent_stage_note()
    assert note.startswith("trained: train-1-ppo was trained on scene2, not on scene1 (small)")
    own = lab.catalog.stage_agent("scene1")
    assert (own in note) if own else ("A* (planner) drives any stage" in note)
    assert "⚠ " + note.replace("*", "\\*") in train_card.agent_text(lab)
    lab.drive_choice("previous agent")
    _drain(lab, "A* (planner)")
    assert lab.agent_stage_note() == ""  # a planner suits every stage
