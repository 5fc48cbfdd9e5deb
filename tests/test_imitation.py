"""Behaviour cloning of A* (train --bc-episodes): demonstrations, the cloning loss, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv
from typer.testing import CliRunner

from lunar_demo.curricula import make_env as stage_env
from lunar_demo.agents.algos import make_model, preset
from lunar_demo.agents.imitation import CloneConfig, CloneError, clone_policy, collect_demonstrations, merge_demonstrations
from lunar_demo.agents.store import load_policy, read_agent_info
from lunar_demo.app.cli import app
from lunar_env.env import ACTIONS

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env():
    e = stage_env("scene1", small=True)
    yield e
    e.close()


def _same(a, b):
    assert np.array_equal(a["actions"], b["actions"])
    assert np.array_equal(a["returns"], b["returns"])
    for k in a["obs"]:
        assert np.array_equal(a["obs"][k], b["obs"][k])


def test_demonstrations_are_reproducible_and_do_not_depend_on_the_split(env):
    cfg = CloneConfig(episodes=4, noise=0.3)
    whole = collect_demonstrations(env, cfg, seed=5)
    again = collect_demonstrations(env, cfg, seed=5)
    halves = merge_demonstrations([collect_demonstrations(env, cfg, seed=5, first=0, count=2),
                                   collect_demonstrations(env, cfg, seed=5, first=2, count=2)])
    _same(whole, again)
    _same(whole, halves)
    n = len(whole["actions"])
    assert n > 20 and whole["episodes"] + whole["dropped"] == 4
    assert all(len(v) == n for v in whole["obs"].values()) and len(whole["returns"]) == n
    assert whole["actions"].min() >= 0 and whole["actions"].max() < len(ACTIONS)
    assert np.isfinite(whole["returns"]).all()
    other = collect_demonstrations(env, cfg, seed=6)
    assert not np.array_equal(other["actions"][:50], whole["actions"][:50])


def test_noise_free_demonstrations_are_the_expert_reaching_its_goals(env):
    d = collect_demonstrations(env, CloneConfig(episodes=3, noise=0.0), seed=0)
    assert d["successes"] == d["episodes"] == 3  # A* reaches every scene1 goal
    # the return of an episode's first step includes the goal reward, discounted
    starts = np.flatnonzero(np.r_[True, np.diff(d["obs"]["state"][:, 1]) > 0.5])
    assert (d["returns"][starts] > 0).all()


def test_bad_cloning_settings_are_refused(env):
    with pytest.raises(CloneError, match="bc-noise"):
        collect_demonstrations(env, CloneConfig(episodes=2, noise=1.0), seed=0)
    with pytest.raises(CloneError, match="bc-episodes"):
        collect_demonstrations(env, CloneConfig(episodes=0), seed=0)


def test_cloning_makes_the_policy_imitate_the_expert():
    """Cloning fits A*'s actions, and amplifying the heading error (--hp heading_gain=10) is what lets it."""
    import torch as th

    env = stage_env("scene1", small=True, overrides={"start_yaw_jitter_deg": 180.0})
    demos = collect_demonstrations(env, CloneConfig(episodes=6, noise=0.2), seed=1)
    obs = {k: th.as_tensor(v) for k, v in demos["obs"].items()}
    acts = th.as_tensor(demos["actions"])
    majority = np.bincount(demos["actions"]).max() / len(acts)
    cfg = CloneConfig(episodes=6, epochs=20, lr=3e-3, batch_size=64)
    fitted = {}
    for gain in (10.0, 1.0):
        th.manual_seed(0)
        pcfg = preset("ppo", "fast", network="light", heading_gain=gain)
        model = make_model("ppo", pcfg, DummyVecEnv([lambda: env]), seed=0, device="cpu")
        res = clone_policy(model.policy, demos, cfg, seed=0)
        assert res["samples"] == len(acts) and len(res["epochs"]) == 20
        with th.no_grad():
            best = model.policy.get_distribution(obs).distribution.probs.argmax(dim=1)
        fitted[gain] = float((best == acts).float().mean())
        assert abs(fitted[gain] - res["epochs"][-1]["accuracy"]) < 0.1
    env.close()
    assert majority < 0.8
    assert fitted[10.0] > 0.9, fitted  # with the gain the network follows the expert
    assert fitted[1.0] < majority + 0.05, fitted  # at gain 1 it still picks the commonest action


def test_train_cli_clones_then_trains_and_records_it(tmp_path):
    out = tmp_path / "bc"
    r = runner.invoke(app, ["train", "--algo", "ppo", "--stages", "scene1", "--timesteps", "200", "--small",
                            "--n-envs", "1", "--seed", "2", "--out", str(out), "--bc-episodes", "3",
                            "--bc-epochs", "1", "--hp", "heading_gain=10", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "train.json").read_text())
    bc = summary["behaviour_cloning"]
    assert bc["episodes"] == 3 and bc["samples"] > 20 and bc["stage"] == "scene1"
    assert 0.0 <= bc["final"]["accuracy"] <= 1.0
    assert read_agent_info(out)["behaviour_cloning"]["samples"] == bc["samples"]
    assert "--bc-episodes 3" in read_agent_info(out)["command"]
    assert json.loads((out / "bc.json").read_text())["epochs"][0]["epoch"] == 1
    # the gain travels with the agent, and fine-tuning it under another gain is refused
    e = stage_env("scene1", small=True)
    agent = load_policy(out, e.observation_space, e.action_space)
    assert float(agent.model.policy.features_extractor.state_gain[0]) == 10.0
    e.close()
    p = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "train", "--stages", "scene1", "--small", "--timesteps", "64",
                        "--n-envs", "1", "--out", str(tmp_path / "ft"), "--init", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and "--hp heading_gain=10" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "ft").exists()  # refused before the run folder was made
    # a gain given with --hp is a deliberate rescale of the heading input: the weights carry over
    r = runner.invoke(app, ["train", "--stages", "scene1", "--small", "--timesteps", "64", "--n-envs", "1",
                            "--out", str(tmp_path / "ft1"), "--init", str(out), "--hp", "heading_gain=1"])
    assert r.exit_code == 0, r.output
    e = stage_env("scene1", small=True)
    child = load_policy(tmp_path / "ft1", e.observation_space, e.action_space)
    assert float(child.model.policy.features_extractor.state_gain[0]) == 1.0
    e.close()


def test_train_cli_refuses_cloning_into_dqn(tmp_path):
    p = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "train", "--algo", "dqn", "--stages", "scene1", "--small",
                        "--timesteps", "100", "--out", str(tmp_path / "d"), "--bc-episodes", "2"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and "PPO" in p.stderr and "dqn" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "d").exists()


def test_clone_only_run_makes_an_agent_without_rl(tmp_path):
    out = tmp_path / "c"
    r = runner.invoke(app, ["train", "--stages", "scene1", "--timesteps", "0", "--small", "--n-envs", "1",
                            "--out", str(out), "--bc-episodes", "2", "--bc-epochs", "1"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "train.json").read_text())
    assert summary["timesteps"] == 0 and summary["episodes"] == 0 and summary["behaviour_cloning"]["samples"] > 0
    e = stage_env("scene1", small=True)
    obs, _ = e.reset(seed=0)
    assert 0 <= load_policy(out, e.observation_space, e.action_space).act(obs) < len(ACTIONS)
    e.close()


@pytest.mark.parametrize("extra, says", [
    (["--algo", "ppo", "--stages", "scene2", "--bc-episodes", "5000"], "demonstrations of up to"),
    (["--algo", "dqn", "--stages", "scene1", "--hp", "buffer_size=1000000"], "replay buffer"),
])
def test_runs_that_would_not_fit_in_memory_are_refused_before_anything_is_written(tmp_path, extra, says):
    p = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "train", "--timesteps", "100", "--out", str(tmp_path / "m"),
                        *extra], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and says in p.stderr and "--max-buffer-gb" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "m").exists()


def test_ctrl_c_while_cloning_exits_cleanly_and_says_there_is_nothing_to_resume(tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "int"
    p = subprocess.Popen([sys.executable, "-m", "lunar_demo.app.cli", "train", "--stages", "scene1", "--small", "--timesteps", "0",
                          "--n-envs", "2", "--out", str(out), "--bc-episodes", "2000", "--max-buffer-gb", "20"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env={**os.environ, "COLUMNS": "200"})
    try:
        t_end = time.monotonic() + 120
        seen = ""
        while "collecting" not in seen:
            assert time.monotonic() < t_end, seen
            line = p.stderr.readline()
            assert line or p.poll() is None, seen
            seen += line
        time.sleep(2.0)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "no checkpoint to resume" in err and "Traceback" not in err


class _AlwaysLeft:
    name = "left"

    def reset(self, env, seed=None):
        pass

    def act(self, obs, env=None):
        return 0


def test_dagger_collection_drives_the_learner_and_keeps_the_experts_labels(env):
    cfg = CloneConfig(episodes=2, noise=0.0, expert="local")
    plain = collect_demonstrations(env, cfg, seed=4)
    beta1 = collect_demonstrations(env, cfg, seed=4, learner=_AlwaysLeft(), beta=1.0)
    _same(plain, beta1)  # the expert always drives at β = 1: the learner is never asked
    driven = collect_demonstrations(env, cfg, seed=4, learner=_AlwaysLeft(), beta=0.0)
    # the learner drove (circling left, the goal is not reached) while the expert labelled
    # the states it reached: mostly not "hard left"
    assert driven["successes"] == 0 and plain["successes"] == 2
    assert (driven["actions"] != 0).mean() > 0.5


def _drive(env, agent, seed, map_seed):
    obs, _ = env.reset(seed=seed, options={"map_seed": map_seed})
    agent.reset(env, seed)
    acts = []
    while True:
        a = int(agent.act(obs, env))
        acts.append(a)
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            return acts, bool(info.get("is_success"))


def test_the_seen_expert_labels_what_the_planner_on_its_own_sensors_drives():
    """``--bc-expert local-seen`` labels with the planner that knows only what depth and lidar returned."""
    from lunar_demo.agents.baselines import LocalPlannerAgent, SeenLocalPlannerAgent
    from lunar_demo.agents.imitation import DEMO_MAP_SEED_BASE

    env = stage_env("hazards", small=True)
    try:
        cfg = CloneConfig(episodes=2, noise=0.0, expert="local-seen", episodes_per_map=1)
        d = collect_demonstrations(env, cfg, seed=3)
        seen, local, done = [], [], 0
        for k in range(2):
            acts, ok = _drive(env, SeenLocalPlannerAgent(), 3 + k, DEMO_MAP_SEED_BASE + 3 + k)
            seen += acts
            done += ok
            local += _drive(env, LocalPlannerAgent(), 3 + k, DEMO_MAP_SEED_BASE + 3 + k)[0]
        assert d["actions"].tolist() == seen and d["successes"] == done
        assert seen != local  # it is not the planner that sees the true map
    finally:
        env.close()


@pytest.mark.parametrize("expert", ["local", "local-seen"])
def test_train_cli_dagger_with_a_local_expert_records_its_rounds(tmp_path, expert):
    out = tmp_path / "dg"
    r = runner.invoke(app, ["train", "--stages", "scene1", "--timesteps", "0", "--small", "--n-envs", "1",
                            "--out", str(out), "--bc-episodes", "2", "--bc-epochs", "1", "--bc-expert", expert,
                            "--dagger-iters", "1", "--hp", "heading_gain=10"])
    assert r.exit_code == 0, r.output
    bc = json.loads((out / "bc.json").read_text())
    assert bc["config"]["expert"] == expert and [x["beta"] for x in bc["rounds"]] == [1.0, 0.5]
    assert bc["samples"] == sum(x["steps"] for x in bc["rounds"]) and bc["episodes"] == 4
    assert (out / "dagger" / "policy.pt").is_file()  # the clone that drove round 1
    assert f"--bc-expert {expert} --dagger-iters 1" in read_agent_info(out)["command"]


def test_an_unknown_expert_is_refused_before_anything_is_written(tmp_path):
    p = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "train", "--stages", "scene1", "--small", "--timesteps", "0",
                        "--out", str(tmp_path / "x"), "--bc-episodes", "2", "--bc-expert", "oracle"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and "astar, local, local-seen" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "x").exists()


def test_soft_labels_spread_over_the_clear_headings_and_never_onto_a_blocked_one():
    """``action_distribution`` (``--bc-soft``): weight exp(−Δscore/T) per clear heading, summed per action."""
    from lunar_demo.agents.baselines import LocalDecision, LocalPlannerConfig, action_distribution, steer_action

    cfg = LocalPlannerConfig()
    offs = np.radians([-10.0, -5.0, 0.0, 5.0, 10.0])
    goal = np.radians(1.0)  # the goal a little to the left
    score = np.abs(goal - offs) + cfg.turn_weight * np.abs(offs)
    straight = steer_action(0.0)
    d = LocalDecision(action=steer_action(offs[3]), heading_err_rad=float(offs[3]), goal_err_rad=float(goal),
                      feasible=True, corridor_max_deg=5.0, offsets_rad=offs,
                      max_slope_deg=np.array([5.0, 5.0, 30.0, 5.0, 5.0]), score=score, blocked_near=False)
    p = action_distribution(d, cfg, 0.1)
    assert p.shape == (len(ACTIONS),) and abs(p.sum() - 1.0) < 1e-9
    assert p[straight] == 0.0  # the only straight heading is blocked
    left, right = steer_action(offs[3]), steer_action(offs[1])
    assert p[left] > p[right] > 0.0 and p.argmax() == d.action  # goal-ward side first, the other side kept
    assert np.array_equal(action_distribution(d, cfg, 0.0), np.eye(len(ACTIONS))[d.action])
    boxed = d._replace(max_slope_deg=np.full(5, 30.0), feasible=False)
    assert np.array_equal(action_distribution(boxed, cfg, 0.1), np.eye(len(ACTIONS))[d.action])
    with pytest.raises(ValueError, match="≥ 0"):
        action_distribution(d, cfg, -1.0)


def test_soft_demonstrations_hold_the_hard_labels_and_spread_them_only_with_temperature(env):
    hard = collect_demonstrations(env, CloneConfig(episodes=2, noise=0.2, expert="local"), seed=4)
    cold = collect_demonstrations(env, CloneConfig(episodes=2, noise=0.2, expert="local", soft=1e-4), seed=4)
    warm = collect_demonstrations(env, CloneConfig(episodes=2, noise=0.2, expert="local", soft=0.1), seed=4)
    assert "probs" not in hard
    _same(hard, cold)  # the same drive and labels; soft labels change only what the policy fits
    _same(hard, warm)
    n = len(hard["actions"])
    assert cold["probs"].shape == warm["probs"].shape == (n, len(ACTIONS))
    np.testing.assert_allclose(warm["probs"].sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(cold["probs"].argmax(axis=1), hard["actions"])
    # a near-zero temperature is the hard label, but for headings that score alike within it
    assert (cold["probs"].max(axis=1) > 0.999).mean() > 0.9
    assert (warm["probs"][np.arange(n), hard["actions"]] > 0).all()  # the expert's own choice keeps weight
    assert (warm["probs"].max(axis=1) < 0.9).mean() > 0.2  # neighbouring headings share many labels
    merged = merge_demonstrations([warm, warm])
    assert merged["probs"].shape == (2 * n, len(ACTIONS))


def test_cloning_fits_soft_labels_and_the_cli_records_them(tmp_path):
    out = tmp_path / "soft"
    r = runner.invoke(app, ["train", "--stages", "scene1", "--timesteps", "0", "--small", "--n-envs", "1",
                            "--out", str(out), "--bc-episodes", "2", "--bc-epochs", "2", "--bc-expert", "local",
                            "--bc-soft", "0.1", "--hp", "heading_gain=10"])
    assert r.exit_code == 0, r.output
    bc = json.loads((out / "bc.json").read_text())
    assert bc["config"]["soft"] == 0.1 and bc["samples"] > 0
    # soft targets: the cross-entropy cannot fall below the labels' own entropy, which is above 0
    assert bc["epochs"][-1]["ce"] > 0.05
    assert "--bc-expert local --bc-soft 0.1" in read_agent_info(out)["command"]
    r = runner.invoke(app, ["train", "--stages", "scene1", "--timesteps", "0", "--small", "--out", str(tmp_path / "a"),
                            "--bc-episodes", "2", "--bc-soft", "0.1"])
    assert r.exit_code != 0 and "--bc-expert local" in str(r.exception) and not (tmp_path / "a").exists()
    # every cloning check (imitation.check_clone) runs before the run folder is made, also for
    # input the CLI's own ranges would stop (the Python API, the lab's trainer)
    from lunar_demo.agents.train import check_run
    from lunar_demo.agents.train_spec import TrainError, TrainSpec

    with pytest.raises(TrainError, match="epochs"):
        check_run(TrainSpec(stages=["scene1"], timesteps=0, small=True, out=str(tmp_path / "b"), bc_episodes=2,
                            bc_epochs=0), resume=False)
    assert not (tmp_path / "b").exists()


def test_the_train_help_shows_its_units_in_brackets():
    """Rich reads "[steps]" as a markup tag and drops it unless escaped (app/cli.py help texts)."""
    r = runner.invoke(app, ["train", "--help"], terminal_width=200)
    assert r.exit_code == 0, r.output
    for unit in ("[steps]", "[s]", "[rad]", "[GB]"):
        assert unit in r.output, unit
