"""The auxiliary hazard head (agents/aux_hazard.py): its labels, its phase, and what ships."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import torch as th

from lunar_demo.agents.algos import ALGO_CLASSES, make_model, preset
from lunar_demo.agents.aux_hazard import (GOAL_KEY, GUIDE_KEY, HAZARD_KEY, STRAIGHT_KEY, HazardLabels, agent_space, auc,
                                        mirror_actions, mirror_obs, n_labels, training_signals, turn_sides)
from lunar_demo.agents.store import load_policy
from lunar_demo.agents.train import TrainSpec, train
from lunar_demo.curricula import make_env as stage_env
from lunar_env.config import ConfigError
from lunar_env.settings import check_hyper
from lunar_env.terrain import flat

from .conftest import make_env
from .test_agents import _spec
from .test_baselines import crater_map


def _labels_at(hm, start, goal):
    env = HazardLabels(make_env(hm, mode="kinematic"))
    try:
        obs, _ = env.reset(seed=0, options={"start": start, "goal": goal})
        assert env.observation_space[HAZARD_KEY].contains(obs[HAZARD_KEY])
        return obs[HAZARD_KEY]
    finally:
        env.close()


def test_labels_mark_the_headings_that_cross_a_crater_and_only_those():
    assert n_labels() == 25  # the local planner's fan: ±60° every 5°
    assert not _labels_at(flat(40.0, 0.25), (0.0, 0.0, 0.0), (16.0, 0.0)).any()
    # the crater (5 m wide) starts 5.5 m ahead: straight on, its rim is within 3 m only from 3 m off
    near = _labels_at(crater_map(), (3.0, 0.0, 0.0), (16.0, 0.0))
    assert near[12] == 1.0  # straight ahead crosses the wall
    assert near[0] == 0.0 and near[-1] == 0.0  # ±60° pass beside it
    assert _labels_at(crater_map(), (3.0, 0.0, np.pi), (-16.0, 0.0)).sum() == 0  # facing away


@pytest.mark.parametrize("separate", [False, True], ids=["shared", "separate"])
def test_the_aux_phase_learns_the_labels_and_keeps_the_policy(tmp_path, separate):
    env = HazardLabels(stage_env("hazards", small=True))
    cfg = preset("ppo", "fast", n_envs=1, n_steps=256, network="light", aux_hazard=1.0, separate_networks=separate)
    model = make_model("ppo", cfg, env, seed=0, device="cpu", tensorboard_log=str(tmp_path / "tb"))
    model.learn(256)  # one rollout and one update, its aux phase included
    assert model.aux_head is not None
    first = model.aux_phase()
    assert 0.0 < first["positive"] < 1.0  # the hazards course has blocked and open headings
    for _ in range(15):
        last = model.aux_phase()
    assert last["bce"] < 0.9 * first["bce"]
    assert last["auc"] > max(0.65, first["auc"] + 0.05)  # it ranks blocked headings above open ones
    assert last["kl"] < 0.05  # each phase is held to the policy it started from
    assert (last["value_drift"] == 0.0) is separate  # the critic moves only through a shared extractor
    rows = (tmp_path / "aux_hazard.csv").read_text().splitlines()
    assert rows[0].split(",") == ["timesteps", "bce", "positive", "auc", "kl", "value_drift"] and len(rows) == 18


def test_auc_is_the_rank_statistic():
    labels = th.tensor([0.0, 0.0, 1.0, 1.0])
    assert auc(th.tensor([0.1, 0.2, 0.3, 0.4]), labels) == 1.0
    assert auc(th.tensor([0.4, 0.3, 0.2, 0.1]), labels) == 0.0
    assert auc(th.tensor([0.1, 0.3, 0.2, 0.4]), labels) == 0.75
    assert np.isnan(auc(th.tensor([0.1, 0.2]), th.tensor([1.0, 1.0])))


def test_a_run_with_the_head_ships_a_policy_for_the_plain_sensors_and_resumes(tmp_path):
    stop = threading.Event()
    spec = _spec(tmp_path, "a", timesteps=512, hyper={"aux_hazard": 1.0})
    train(spec, progress=lambda d: stop.set() if d["timesteps"] >= 256 else None, stop=stop)
    saved = ALGO_CLASSES["ppo"].load(tmp_path / "a" / "checkpoint" / "model.zip", device="cpu")
    assert saved.aux_hazard == 1.0 and saved.aux_head is not None
    assert saved.aux_optimizer.state_dict()["state"]  # Adam's moments came back with it
    fresh = make_model("ppo", preset("ppo", "fast", n_envs=1, aux_hazard=1.0), HazardLabels(stage_env("scene1", small=True)),
                       seed=3, device="cpu")
    assert not th.equal(saved.aux_head.weight, fresh.aux_head.weight)  # the head trained and was checkpointed
    s = train(TrainSpec(out=str(tmp_path / "a")), resume=True)
    assert s["done"] and s["timesteps"] >= 512
    info = json.loads((tmp_path / "a" / "agent.json").read_text())
    assert HAZARD_KEY not in info["observation_space"]
    assert not any(k.startswith("aux") for k in th.load(tmp_path / "a" / "policy.pt"))
    plain = stage_env("scene1", small=True)
    agent = load_policy(tmp_path / "a", plain.observation_space, plain.action_space)
    obs, _ = plain.reset(seed=1)
    assert 0 <= agent.act(obs, plain) < plain.action_space.n  # acts on the paper's sensors alone
    assert agent_space(HazardLabels(plain).observation_space) == plain.observation_space


def test_an_agent_without_the_head_seeds_a_run_with_it(tmp_path):
    train(_spec(tmp_path, "p", timesteps=64))
    s = train(_spec(tmp_path, "c", timesteps=256, init=str(tmp_path / "p"), hyper={"aux_hazard": 0.5}))
    assert s["done"]
    parent = th.load(tmp_path / "p" / "policy.pt")
    child = th.load(tmp_path / "c" / "policy.pt")
    assert parent.keys() == child.keys()


def test_the_settings_table_refuses_a_negative_weight():
    with pytest.raises(ConfigError, match="aux_hazard"):
        check_hyper("ppo", {"aux_hazard": -1.0})


def _straight_on(env, start, steps=60):
    """Drive straight on from ``start`` towards (16, 0); the shaping of each step and the env's end."""
    from lunar_demo.agents.baselines import steer_action

    env.reset(seed=0, options={"start": start, "goal": (16.0, 0.0)})
    first, shaped = env._ahead, []
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(steer_action(0.0, slow=False))
        shaped.append(info["shaping"])
        if terminated or truncated:
            break
    return first, np.array(shaped), terminated


def test_hazard_shaping_is_potential_based_and_charges_for_facing_a_crater_wall():
    env = HazardLabels(make_env(crater_map(), mode="kinematic"), labels=False, shaping=2.0, gamma=1.0)
    try:
        assert HAZARD_KEY not in env.observation_space.spaces  # shaping alone adds no observation
        first, shaped, terminated = _straight_on(env, (0.0, 0.0, 0.0))
        assert first == 0.0 and terminated  # the wall is 8.5 m off, beyond the planner's 3 m; the rover drives into it
        assert shaped.min() < -0.5  # driving on once the wall is within 3 m costs at once
        assert shaped[-1] > 0.5  # and the episode's end gives the potential back
        near, _, _ = _straight_on(env, (3.0, 0.0, 0.0), steps=1)
        assert near > 0.5  # 5.5 m off, the corridor straight ahead crosses the wall
        # γ = 1: the shaping telescopes to Φ(s_end) − Φ(s_0), with Φ = 0 once the episode ends
        assert shaped.sum() == pytest.approx(2.0 * (first - (0.0 if terminated else env._ahead)), abs=1e-9)
        away, shaped_away, _ = _straight_on(env, (3.0, 0.0, np.pi), steps=10)
        assert away == 0.0 and not shaped_away.any()  # facing away from the crater: nothing
    finally:
        env.close()


def _first_rollout_returns(tmp_path, name, shaping):
    spec = _spec(tmp_path, name, stages=["hazards"], timesteps=256, mode="kinematic", network="light",
                 hyper={"n_steps": 256, "hazard_shaping": shaping})
    train(spec)
    import csv

    with open(tmp_path / name / "episodes.csv") as fh:
        return [float(r["return"]) for r in csv.DictReader(fh)]


def test_the_episode_log_records_the_env_reward_without_the_shaping(tmp_path):
    # One rollout before any update: the same seed drives the same actions with and without
    # the shaping, so the env's returns must match to the last digit.
    plain = _first_rollout_returns(tmp_path, "plain", 0.0)
    shaped = _first_rollout_returns(tmp_path, "shaped", 50.0)
    assert plain and shaped == pytest.approx(plain, abs=1e-4)  # float32 reward buffers


def test_the_settings_table_refuses_a_negative_shaping_weight():
    with pytest.raises(ConfigError, match="hazard_shaping"):
        check_hyper("ppo", {"hazard_shaping": -1.0})


def _guides_driving_straight_on(hm, start, goal, steps=40):
    """obs["guide"] at each step of driving straight on, as a string: L (+1), R (−1), . (0)."""
    from lunar_demo.agents.baselines import steer_action

    env = HazardLabels(make_env(hm, mode="kinematic"), labels=False, guide=True)
    try:
        obs, _ = env.reset(seed=0, options={"start": start, "goal": goal})
        assert HAZARD_KEY not in obs and env.observation_space[GUIDE_KEY].contains(obs[GUIDE_KEY])
        out = [obs[GUIDE_KEY][0]]
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(steer_action(0.0))
            out.append(obs[GUIDE_KEY][0])
            if terminated or truncated:
                break
        return "".join({1: "L", -1: "R", 0: "."}[int(g)] for g in out)
    finally:
        env.close()


def test_the_guide_turns_away_from_a_crater_the_sensors_have_seen_and_is_silent_elsewhere():
    assert set(_guides_driving_straight_on(flat(40.0, 0.25), (0.0, 0.0, 0.0), (16.0, 0.0))) == {"."}
    assert set(_guides_driving_straight_on(crater_map(), (3.0, 0.0, np.pi), (-16.0, 0.0))) == {"."}  # facing away
    # the crater is centred on y = 0: passing it on the left (y > 0) the guide says turn left, on the right right
    left = _guides_driving_straight_on(crater_map(), (0.0, 1.5, 0.0), (16.0, 1.5))
    right = _guides_driving_straight_on(crater_map(), (0.0, -1.5, 0.0), (16.0, -1.5))
    assert left.startswith("....") and "LLLLL" in left and "R" not in left
    assert right.startswith("....") and "RRRRR" in right and "L" not in right
    # inside the crater no heading is open: the guide falls silent rather than pick a side
    assert left.endswith(".")


def test_the_guide_term_turns_the_guided_steps_and_holds_each_phase_to_the_policy(tmp_path):
    env = HazardLabels(stage_env("hazards", small=True), labels=False, guide=True)
    cfg = preset("ppo", "fast", n_envs=1, n_steps=256, network="light", guide_turn=1.0)
    model = make_model("ppo", cfg, env, seed=0, device="cpu", tensorboard_log=str(tmp_path / "tb"))
    model.learn(256)
    assert model.aux_head is None and model.aux_optimizer is not None  # the guide alone needs no head
    buf = model.rollout_buffer
    n = buf.buffer_size * buf.n_envs
    if not buf.generator_ready:
        next(buf.get(n))
    sides = th.as_tensor(turn_sides())
    with th.no_grad():
        before = model._snapshot(buf, n)[0]
    # guide a third of the steps to the side the policy's most likely action does not turn to
    guided = np.random.default_rng(0).random(n) < 1 / 3
    want = np.where(sides[before.argmax(-1)].numpy() > 0, -1.0, 1.0)
    buf.observations[GUIDE_KEY] = np.where(guided, want, 0.0).astype(np.float32).reshape(buf.observations[GUIDE_KEY].shape)

    def p_side(logp):  # mean probability of turning to the guide's side, over the guided steps
        return float((logp.exp() * (sides[None, :] == th.as_tensor(want)[:, None])).sum(-1)[th.as_tensor(guided)].mean())

    phases = [model.aux_phase() for _ in range(10)]
    with th.no_grad():
        after = model._snapshot(buf, n)[0]
    assert phases[0]["agree_before"] == 0.0 and 0.25 < phases[0]["guided"] < 0.42
    assert phases[-1]["agree_after"] > 0.6  # most guided steps now turn the guide's way
    assert p_side(after) > p_side(before) + 0.1
    assert phases[-1]["guide_nll"] < phases[0]["guide_nll"]
    assert max(p["kl"] for p in phases) < 0.05  # each phase is held to the policy it started from
    rows = (tmp_path / "aux_hazard.csv").read_text().splitlines()
    assert rows[0].split(",") == ["timesteps", "guide_nll", "guided", "agree_before", "agree_after", "kl", "value_drift"]
    assert len(rows) == 12  # the learn() call's phase and the ten above


def test_a_run_with_the_guide_ships_a_policy_for_the_plain_sensors_and_resumes(tmp_path):
    stop = threading.Event()
    spec = _spec(tmp_path, "g", timesteps=512, hyper={"guide_turn": 1.0})
    train(spec, progress=lambda d: stop.set() if d["timesteps"] >= 256 else None, stop=stop)
    saved = ALGO_CLASSES["ppo"].load(tmp_path / "g" / "checkpoint" / "model.zip", device="cpu")
    assert saved.guide_turn == 1.0 and saved.aux_head is None
    assert saved.aux_optimizer.state_dict()["state"]  # the phase ran and its Adam moments were checkpointed
    s = train(TrainSpec(out=str(tmp_path / "g")), resume=True)
    assert s["done"] and s["timesteps"] >= 512
    info = json.loads((tmp_path / "g" / "agent.json").read_text())
    assert GUIDE_KEY not in info["observation_space"]
    plain = stage_env("scene1", small=True)
    agent = load_policy(tmp_path / "g", plain.observation_space, plain.action_space)
    obs, _ = plain.reset(seed=1)
    assert 0 <= agent.act(obs, plain) < plain.action_space.n
    assert agent_space(HazardLabels(plain, guide=True).observation_space) == plain.observation_space


# --------------------------------------------------------------- mirror symmetry (session 17)
def test_mirror_actions_swap_left_and_right_at_the_same_speed():
    from lunar_env.env import ACTIONS

    perm = mirror_actions()
    assert perm == [4, 3, 2, 1, 0, 9, 8, 7, 6, 5]
    for k, j in enumerate(perm):
        assert ACTIONS[j] == (ACTIONS[k][0], -ACTIONS[k][1])


def test_the_mirrored_observation_is_what_the_sensors_return_in_the_mirror_world():
    """Depth and lidar of a pose on rough ground, mirrored, equal those of the mirror pose on the mirrored map."""
    from lunar_env.config import DepthConfig, LidarConfig
    from lunar_env.sensors import DepthCamera, Lidar
    from lunar_env.terrain import HeightMap, Provenance

    from .test_sensors import rotation, rough_map

    hm = rough_map(60.0, 0.25, seed=3)
    assert np.isclose(hm.origin[1], -(hm.heights.shape[0] - 1) * hm.cell / 2)  # y = 0 is the middle row
    mirrored = HeightMap(hm.heights[::-1].copy(), hm.cell, hm.origin, Provenance("test: mirrored", seed=3))
    flip_y = np.diag([1.0, -1.0, 1.0])
    cfg_d, cfg_l = DepthConfig(mount_height_m=1.0, tilt_deg=35.0), LidarConfig()
    for x, y, yaw, pitch, roll in ((0.0, 0.0, 0.0, 0.0, 0.0), (3.0, 2.5, 0.6, 0.05, -0.08)):
        pose = np.array([x, y, float(hm.height_at(np.array([x]), np.array([y]))[0]) + 0.3])
        R = rotation(yaw, pitch, roll)
        pose_m, R_m = flip_y @ pose, flip_y @ R @ flip_y  # the mirror pose: y, yaw and roll negated
        obs, obs_m = {}, {}
        for out, h, p, r in ((obs, hm, pose, R), (obs_m, mirrored, pose_m, R_m)):
            cam, lidar = DepthCamera(cfg_d, h), Lidar(cfg_l, h)
            out["depth"] = cam.frame(p, r)[None, None]
            out["lidar"] = lidar.scan(p, r)[None, None]
            out["state"] = np.array([[0.2, 0.9, 1.0, -0.5]], np.float32)
        got = mirror_obs(obs)
        close = np.isclose(got["depth"], obs_m["depth"], atol=0.02)
        assert close.mean() > 0.99, close.mean()
        # a few beams graze the interpolated ground, where the tracer's steps are not mirror-exact (≤ 0.15 m here)
        assert np.isclose(got["lidar"], obs_m["lidar"], atol=0.02).mean() > 0.95
        assert np.abs(got["lidar"] - obs_m["lidar"]).max() < 0.3
        np.testing.assert_allclose(got["state"], [[-0.2, 0.9, 1.0, 0.5]], rtol=1e-6)
        assert not np.allclose(got["depth"], obs["depth"], atol=0.02)  # rough ground: the flip is not a no-op
    six = mirror_obs({"state": np.array([[0.1, 1.0, 1.0, 0.5, 0.3, -0.4]], np.float32)})["state"]
    np.testing.assert_allclose(six, [[-0.1, 1.0, 1.0, -0.5, 0.3, 0.4]], rtol=1e-6)  # state_attitude: roll flips, pitch not


def test_the_mirror_term_makes_a_one_sided_policy_symmetric_and_holds_each_phase_near_ppo(tmp_path):
    env = stage_env("hazards", small=True)
    cfg = preset("ppo", "fast", n_envs=1, n_steps=256, network="light", mirror_symmetry=1.0)
    model = make_model("ppo", cfg, env, seed=0, device="cpu", tensorboard_log=str(tmp_path / "tb"))
    model.learn(256)
    assert model.aux_head is None and model.aux_optimizer is not None  # the mirror term alone needs no head
    with th.no_grad():  # a policy with a side: soft left most likely everywhere, on a view and its mirror image
        model.policy.action_net.bias[1] += 3.0
    phases = [model.aux_phase() for _ in range(10)]
    assert phases[0]["mirror_js"] > 0.3 and phases[0]["mirror_agree_before"] == 0.0
    assert phases[-1]["mirror_js"] < 0.1 * phases[0]["mirror_js"]  # the two distributions now agree
    assert max(p["kl"] for p in phases) < 0.05  # each phase is held to the policy it started from
    rows = (tmp_path / "aux_hazard.csv").read_text().splitlines()
    assert rows[0].split(",") == ["timesteps", "mirror_js", "mirror_agree_before", "mirror_agree_after", "kl",
                                  "value_drift"]
    plain = make_model("ppo", preset("ppo", "fast", n_envs=1, n_steps=256, network="light"), env, seed=0, device="cpu")
    assert plain.aux_optimizer is None  # weight 0: PPO unchanged
    env.close()


def test_the_settings_table_refuses_a_negative_mirror_weight():
    with pytest.raises(ConfigError, match="mirror_symmetry"):
        check_hyper("ppo", {"mirror_symmetry": -1.0})


def test_a_run_with_the_mirror_term_ships_a_plain_policy(tmp_path):
    s = train(_spec(tmp_path, "m", timesteps=256, hyper={"mirror_symmetry": 1.0}))
    assert s["done"]
    assert "mirror_js" in (tmp_path / "m" / "aux_hazard.csv").read_text().splitlines()[0]
    assert "mirror_symmetry: 1.0" in (tmp_path / "m" / "config.yaml").read_text()  # recorded with the run
    plain = stage_env("scene1", small=True)
    agent = load_policy(tmp_path / "m", plain.observation_space, plain.action_space)
    obs, _ = plain.reset(seed=1)
    assert 0 <= agent.act(obs, plain) < plain.action_space.n


# --------------------------------------------------------------- straight-on guidance (session 18)
def _guidance_driving(hm, start, goal, steps=40, to_goal=False):
    """What the guide and the straight label (and with ``to_goal`` the goal label) say at each step
    of driving straight on, as a string: S (straight on), L / R (turn), l / r (turn to the goal), . (none)."""
    from lunar_demo.agents.baselines import steer_action

    env = HazardLabels(make_env(hm, mode="kinematic"), labels=False, guide=True, straight=True, goal=to_goal)
    try:
        obs, _ = env.reset(seed=0, options={"start": start, "goal": goal})
        out = []
        for _ in range(steps):
            assert env.observation_space[STRAIGHT_KEY].contains(obs[STRAIGHT_KEY])
            s, g = obs[STRAIGHT_KEY][0], obs[GUIDE_KEY][0]
            c = obs[GOAL_KEY][0] if to_goal else 0.0
            assert (s != 0) + (g != 0) + (c != 0) <= 1  # at most one term labels a step
            out.append("S" if s else {1: "L", -1: "R"}[int(g)] if g else {1: "l", -1: "r", 0: "."}[int(c)])
            obs, _, terminated, truncated, _ = env.step(steer_action(0.0))
            if terminated or truncated:
                break
        return "".join(out)
    finally:
        env.close()


def test_the_straight_label_marks_clear_ground_the_planner_drives_straight_on_and_only_that():
    assert set(_guidance_driving(flat(40.0, 0.25), (0.0, 0.0, 0.0), (16.0, 0.0))) == {"S"}  # aligned, clear
    assert set(_guidance_driving(flat(40.0, 0.25), (0.0, 0.0, 0.5), (16.0, 0.0))) == {"."}  # the planner would turn
    # towards the crater's rim: straight on while the frames show clear ground, then the turn, never straight again
    seq = _guidance_driving(crater_map(), (0.0, 1.5, 0.0), (16.0, 1.5))
    first_turn = seq.index("L")
    assert seq.startswith("SSSS") and "S" not in seq[first_turn:]


def _phases_with_labels(model, key, labels, phases=10):
    """The policy's log-probabilities over the model's rollout before and after ``phases`` aux phases
    with ``obs[key]`` set to ``labels`` (one per step), and each phase's figures."""
    buf = model.rollout_buffer
    n = buf.buffer_size * buf.n_envs
    buf.observations[key] = labels.reshape(buf.observations[key].shape)
    with th.no_grad():
        before = model._snapshot(buf, n)[0]
    out = [model.aux_phase() for _ in range(phases)]
    with th.no_grad():
        after = model._snapshot(buf, n)[0]
    return before, out, after


def test_the_straight_term_raises_straight_on_the_labelled_steps_and_holds_the_rest(tmp_path):
    env = HazardLabels(stage_env("hazards", small=True), labels=False, straight=True)
    cfg = preset("ppo", "fast", n_envs=1, n_steps=256, network="light", guide_straight=1.0)
    model = make_model("ppo", cfg, env, seed=0, device="cpu", tensorboard_log=str(tmp_path / "tb"))
    model.learn(256)
    assert model.aux_head is None and model.aux_optimizer is not None
    buf = model.rollout_buffer
    n = buf.buffer_size * buf.n_envs
    if not buf.generator_ready:
        next(buf.get(n))
    straight = th.as_tensor(turn_sides() == 0)
    labelled = np.random.default_rng(1).random(n) < 1 / 3
    before, phases, after = _phases_with_labels(model, STRAIGHT_KEY, labelled.astype(np.float32))

    def p_straight(logp, mask):
        return float(logp.exp()[:, straight].sum(-1)[th.as_tensor(mask)].mean())

    assert p_straight(after, labelled) > p_straight(before, labelled) + 0.2
    assert phases[-1]["straight_after"] > 0.6 and phases[-1]["straight_nll"] < phases[0]["straight_nll"]
    assert 0.25 < phases[0]["straight_guided"] < 0.42
    assert max(p["kl"] for p in phases) < 0.05  # each phase is held to the policy it started from
    header = (tmp_path / "aux_hazard.csv").read_text().splitlines()[0].split(",")
    assert header == ["timesteps", "straight_nll", "straight_guided", "straight_before", "straight_after", "kl",
                      "value_drift"]


def test_the_settings_table_refuses_a_negative_straight_weight():
    with pytest.raises(ConfigError, match="guide_straight"):
        check_hyper("ppo", {"guide_straight": -1.0})


def test_a_run_with_both_guides_ships_a_plain_policy(tmp_path):
    s = train(_spec(tmp_path, "s", timesteps=256, hyper={"guide_turn": 1.0, "guide_straight": 1.0}))
    assert s["done"]
    header = (tmp_path / "s" / "aux_hazard.csv").read_text().splitlines()[0].split(",")
    assert {"guide_nll", "straight_nll", "agree_after", "straight_after"} <= set(header)
    assert "guide_straight: 1.0" in (tmp_path / "s" / "config.yaml").read_text()
    info = json.loads((tmp_path / "s" / "agent.json").read_text())
    assert STRAIGHT_KEY not in info["observation_space"] and GUIDE_KEY not in info["observation_space"]
    plain = stage_env("scene1", small=True)
    agent = load_policy(tmp_path / "s", plain.observation_space, plain.action_space)
    obs, _ = plain.reset(seed=1)
    assert 0 <= agent.act(obs, plain) < plain.action_space.n
    assert agent_space(HazardLabels(plain, straight=True).observation_space) == plain.observation_space


# --------------------------------------------------------------- turn-to-the-goal guidance (session 19)
def test_the_goal_label_marks_clear_ground_where_the_planner_turns_to_the_goal():
    # yawed 0.5 rad left of the goal on flat ground: the planner turns right, and that is the label
    seq = _guidance_driving(flat(40.0, 0.25), (0.0, 0.0, 0.5), (16.0, 0.0), to_goal=True)
    assert set(seq) == {"r"}
    assert set(_guidance_driving(flat(40.0, 0.25), (0.0, 0.0, -0.5), (16.0, 0.0), to_goal=True)) == {"l"}
    assert set(_guidance_driving(flat(40.0, 0.25), (0.0, 0.0, 0.0), (16.0, 0.0), to_goal=True)) == {"S"}
    # at the crater the turn guide labels the blocked steps, never the goal term
    seq = _guidance_driving(crater_map(), (0.0, 1.5, 0.0), (16.0, 1.5), to_goal=True)
    first_turn = seq.index("L")
    assert seq.startswith("SSSS") and "l" not in seq[:first_turn] and "r" not in seq[:first_turn]


def test_the_goal_term_turns_the_labelled_steps_to_their_side_and_holds_the_rest(tmp_path):
    env = HazardLabels(stage_env("hazards", small=True), labels=False, goal=True)
    cfg = preset("ppo", "fast", n_envs=1, n_steps=256, network="light", guide_goal=1.0)
    model = make_model("ppo", cfg, env, seed=0, device="cpu", tensorboard_log=str(tmp_path / "tb"))
    model.learn(256)
    buf = model.rollout_buffer
    n = buf.buffer_size * buf.n_envs
    if not buf.generator_ready:
        next(buf.get(n))
    rng = np.random.default_rng(2)
    side = rng.choice([0.0, 1.0], n)  # half the steps labelled "turn left" (a side the policy can learn for any step)
    before, phases, after = _phases_with_labels(model, GOAL_KEY, side.astype(np.float32))
    sides = th.as_tensor(turn_sides())

    def p_side(logp):
        p = logp.exp()
        toward = sides[None, :] == th.as_tensor(side, dtype=th.float32)[:, None]
        return float((p * toward).sum(-1)[th.as_tensor(side != 0)].mean())

    assert p_side(after) > p_side(before) + 0.2
    assert phases[-1]["goal_after"] > 0.6 and phases[-1]["goal_nll"] < phases[0]["goal_nll"]
    assert 0.4 < phases[0]["goal_guided"] < 0.6
    assert max(p["kl"] for p in phases) < 0.05
    header = (tmp_path / "aux_hazard.csv").read_text().splitlines()[0].split(",")
    assert header == ["timesteps", "goal_nll", "goal_guided", "goal_before", "goal_after", "kl", "value_drift"]


def test_the_settings_table_refuses_a_negative_goal_weight():
    with pytest.raises(ConfigError, match="guide_goal"):
        check_hyper("ppo", {"guide_goal": -1.0})


def test_training_signals_map_the_presets_weights_to_the_env_wrapper():
    assert training_signals(preset("ppo", "fast")) is None  # no term: no wrapper, the env unchanged
    sig = training_signals(preset("ppo", "fast", guide_turn=1.0, guide_goal=0.5))
    assert sig == dict(labels=False, shaping=0.0, gamma=preset("ppo", "fast").gamma, guide=True, straight=False,
                       goal=True)
    assert training_signals(preset("ppo", "fast", hazard_shaping=2.0))["shaping"] == 2.0


def test_a_run_with_all_three_guides_ships_a_plain_policy(tmp_path):
    s = train(_spec(tmp_path, "g", timesteps=256, hyper={"guide_turn": 1.0, "guide_straight": 1.0, "guide_goal": 1.0}))
    assert s["done"]
    header = (tmp_path / "g" / "aux_hazard.csv").read_text().splitlines()[0].split(",")
    assert {"guide_nll", "straight_nll", "goal_nll", "goal_before", "goal_after"} <= set(header)
    assert "guide_goal: 1.0" in (tmp_path / "g" / "config.yaml").read_text()
    info = json.loads((tmp_path / "g" / "agent.json").read_text())
    assert not {GOAL_KEY, STRAIGHT_KEY, GUIDE_KEY} & set(info["observation_space"])
    plain = stage_env("scene1", small=True)
    agent = load_policy(tmp_path / "g", plain.observation_space, plain.action_space)
    obs, _ = plain.reset(seed=1)
    assert 0 <= agent.act(obs, plain) < plain.action_space.n
