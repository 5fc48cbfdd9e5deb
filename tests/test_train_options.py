"""Training options beyond the paper (issue 10's ablations), each at a tiny budget."""

from __future__ import annotations

import csv
import json
import pickle
import threading

import numpy as np
import pytest
import torch as th

from lunar_demo.curricula import make_env as stage_env
from lunar_demo.agents.algos import ALGO_CLASSES
from lunar_demo.agents.store import AgentError
from lunar_demo.agents.train import TrainSpec, train

from .test_agents import _spec


def _returns(folder):
    with open(folder / "episodes.csv") as f:
        return [float(r["return"]) for r in csv.DictReader(f)]


def test_reward_normalisation_logs_the_original_rewards_and_keeps_its_statistics(tmp_path):
    # One rollout (n_steps 256 = the budget): both runs act with the same untrained
    # policy, so their episodes are the same and the log must show the env's rewards.
    train(_spec(tmp_path, "plain"))
    train(_spec(tmp_path, "norm", hyper={"normalize_reward": True}))
    plain, norm = _returns(tmp_path / "plain"), _returns(tmp_path / "norm")
    assert plain and norm == pytest.approx(plain)
    stats = pickle.loads((tmp_path / "norm" / "checkpoint" / "reward_stats.pkl").read_bytes())
    assert stats["ret_rms"].count > 200
    assert not (tmp_path / "plain" / "checkpoint" / "reward_stats.pkl").exists()


def test_reward_statistics_survive_a_resume(tmp_path):
    stop = threading.Event()
    spec = _spec(tmp_path, "r", timesteps=768, hyper={"normalize_reward": True})
    train(spec, progress=lambda d: stop.set() if d["timesteps"] >= 300 else None, stop=stop)
    first = json.loads((tmp_path / "r" / "progress.json").read_text())["timesteps"]
    before = pickle.loads((tmp_path / "r" / "checkpoint" / "reward_stats.pkl").read_bytes())["ret_rms"].count
    assert before == pytest.approx(first, abs=1)  # one return update per step
    s = train(TrainSpec(out=str(tmp_path / "r")), resume=True)
    after = pickle.loads((tmp_path / "r" / "checkpoint" / "reward_stats.pkl").read_bytes())["ret_rms"].count
    # the resumed run went on from the saved statistics, not from scratch
    assert s["done"] and after == pytest.approx(before + s["timesteps"] - first, abs=1)


def test_entropy_bonus_anneals_to_zero(tmp_path):
    train(_spec(tmp_path, "e", timesteps=768, hyper={"ent_coef": 0.05, "ent_anneal": True}))
    model = ALGO_CLASSES["ppo"].load(tmp_path / "e" / "checkpoint" / "model.zip", device="cpu")
    assert model.ent_coef == pytest.approx(0.0, abs=1e-9)
    train(_spec(tmp_path, "k", timesteps=768, hyper={"ent_coef": 0.05}))
    model = ALGO_CLASSES["ppo"].load(tmp_path / "k" / "checkpoint" / "model.zip", device="cpu")
    assert model.ent_coef == pytest.approx(0.05)


def test_a_shared_extractor_seeds_separate_actor_and_critic_extractors(tmp_path):
    train(_spec(tmp_path, "shared", timesteps=64))  # the fast preset shares one extractor
    parent = th.load(tmp_path / "shared" / "policy.pt")
    spec = _spec(tmp_path, "sep", timesteps=2, init=str(tmp_path / "shared"),
                 hyper={"separate_networks": True, "n_steps": 2, "batch_size": 2, "n_epochs": 1})
    train(spec)
    from lunar_demo.agents.store import load_policy

    env = stage_env("scene1", small=True)
    child = load_policy(tmp_path / "sep", env.observation_space, env.action_space).model.policy
    assert child.vf_features_extractor is not child.pi_features_extractor
    # one update of one sample moved the weights a little; both started from the parent's
    k = "depth.fc.0.weight"
    for fx in (child.pi_features_extractor, child.vf_features_extractor):
        assert th.allclose(fx.state_dict()[k], parent["features_extractor." + k], atol=1e-2)
    # the other way round cannot work: two extractors do not merge into one
    train(_spec(tmp_path, "sep2", timesteps=64, hyper={"separate_networks": True}))
    with pytest.raises(AgentError, match="same algorithm, network and preset"):
        train(_spec(tmp_path, "bad", timesteps=64, init=str(tmp_path / "sep2")))


def test_a_paper_state_parent_seeds_a_state_attitude_child_that_acts_alike(tmp_path):
    from lunar_demo.agents.store import load_policy

    train(_spec(tmp_path, "paper", timesteps=64))
    child_spec = _spec(tmp_path, "att", timesteps=2, init=str(tmp_path / "paper"),
                       overrides={"state_attitude": True}, hyper={"n_steps": 2, "batch_size": 2, "n_epochs": 1,
                                                                   "actor_lr": 1e-12, "critic_lr": 1e-12})
    train(child_spec)
    e4 = stage_env("scene1", small=True)
    e6 = stage_env("scene1", small=True, overrides={"state_attitude": True})
    parent = load_policy(tmp_path / "paper", e4.observation_space, e4.action_space, greedy=True)
    child = load_policy(tmp_path / "att", e6.observation_space, e6.action_space, greedy=True)
    obs, _ = e6.reset(seed=5)
    for pitch_roll in ([0.0, 0.0], [1.5, -1.2]):
        o6 = {**obs, "state": np.concatenate([obs["state"][:4], np.float32(pitch_roll)])}
        o4 = {**obs, "state": obs["state"][:4]}
        with th.no_grad():
            v6, lp6, _ = child.model.policy.evaluate_actions(*_batch(child, o6))
            v4, lp4, _ = parent.model.policy.evaluate_actions(*_batch(parent, o4))
        # the new inputs start with zero weight: the child's value and policy are the parent's
        assert float(v6) == pytest.approx(float(v4), abs=1e-4)
        assert float(lp6) == pytest.approx(float(lp4), abs=1e-4)
    e4.close()
    e6.close()


def _batch(agent, obs):
    policy = agent.model.policy
    t, _ = policy.obs_to_tensor(obs)
    return t, th.zeros(1, dtype=th.long)


def test_a_state_attitude_agent_drives_a_paper_state_env_as_it_drives_its_own(tmp_path):
    from lunar_demo.agents.evaluate import TrainedViewAgent, make_agent
    from lunar_demo.agents.store import load_policy

    train(_spec(tmp_path, "att", timesteps=64, overrides={"state_attitude": True}))
    e4 = stage_env("scene2", small=True)
    e6 = stage_env("scene2", small=True, overrides={"state_attitude": True})
    adapted = make_agent(str(tmp_path / "att"), e4, greedy=True)
    assert isinstance(adapted, TrainedViewAgent) and adapted.attitude and adapted.depth_cfg is None
    own = load_policy(tmp_path / "att", e6.observation_space, e6.action_space, greedy=True)
    _drives_alike(adapted, e4, own, e6)
    e4.close()
    e6.close()


def _drives_alike(adapted, shared, own, own_env):
    """Drive ``adapted`` in ``shared`` and ``own`` in its own env on one task; assert the same path and
    ending, and return the depth stacks the adapted policy was given."""
    from lunar_demo.agents.evaluate import run_episode

    seen = []
    inner_act = adapted.policy.act
    adapted.policy.act = lambda obs, env=None: (seen.append(obs["depth"].copy()), inner_act(obs, env))[1]
    a = run_episode(shared, adapted, seed=3, map_seed=11, record_path=True)
    b = run_episode(own_env, own, seed=3, map_seed=11, record_path=True)
    assert np.array_equal(a["path"], b["path"]) and a["termination"] == b["termination"]
    return seen


def test_an_agent_trained_with_another_camera_sees_through_its_own_in_a_shared_env(tmp_path):
    """A camera ablation is compared on the same env as every other agent: the adapter
    renders the agent's own camera, so it drives exactly as in its own env."""
    from lunar_demo.agents.evaluate import TrainedViewAgent, make_agent
    from lunar_demo.agents.store import load_policy

    tilt = {"depth": {"tilt_deg": 8.0, "mount_height_m": 0.4}}
    train(_spec(tmp_path, "cam", timesteps=64, overrides=tilt))
    shared = stage_env("scene2", small=True)
    own_env = stage_env("scene2", small=True, overrides=tilt)
    adapted = make_agent(str(tmp_path / "cam"), shared, greedy=True)
    assert isinstance(adapted, TrainedViewAgent) and not adapted.attitude
    assert adapted.depth_cfg == own_env.cfg.depth != shared.cfg.depth
    # The policy as it left its stage is a saved agent too, and carries the same camera.
    snap = make_agent(str(tmp_path / "cam" / "after_scene1"), shared, greedy=True)
    assert isinstance(snap, TrainedViewAgent) and snap.depth_cfg == own_env.cfg.depth
    own = load_policy(tmp_path / "cam", own_env.observation_space, own_env.action_space, greedy=True)
    seen = _drives_alike(adapted, shared, own, own_env)
    # What it saw was its own camera's frames, not the shared env's.
    obs, _ = own_env.reset(seed=3, options={"map_seed": 11})
    assert np.array_equal(seen[0], obs["depth"])
    obs_shared, _ = shared.reset(seed=3, options={"map_seed": 11})
    assert not np.array_equal(seen[0], obs_shared["depth"])
    # The lab loads it the same way: its catalog adapts it to the lab's env.
    from lunar_demo.app.bulletin import Bulletin
    from lunar_demo.app.catalog import AgentCatalog

    catalog = AgentCatalog(tmp_path, shared, Bulletin(), deliver=lambda *a: None)
    lab = catalog.build("trained: cam")
    assert isinstance(lab, TrainedViewAgent) and lab.depth_cfg == own_env.cfg.depth
    # ... and its depth panel shows the frame the agent drove by, not the lab camera's.
    from lunar_demo.app.session import LabSession

    s = LabSession(stage="scene2", small=True, agent=str(tmp_path / "cam"), mode="kinematic", runs_dir=tmp_path, seed=3)
    try:
        s.preload_agent()
        for _ in range(3):
            s.playback.tick()
        agent, snap = s.playback.agent, s.playback.frame.snap
        assert isinstance(agent, TrainedViewAgent) and agent.depth_m is not None
        np.testing.assert_array_equal(snap["depth_m"], agent.depth_m)
        assert not np.array_equal(snap["depth_m"], s.env.snapshot()["depth_m"])
    finally:
        s.close()
    shared.close()
    own_env.close()


def test_a_four_frame_parent_seeds_a_longer_depth_stack_child_that_acts_alike(tmp_path):
    from lunar_demo.agents.store import load_policy

    train(_spec(tmp_path, "four", timesteps=64, hyper={"separate_networks": True}))
    train(_spec(tmp_path, "eight", timesteps=2, init=str(tmp_path / "four"), overrides={"depth": {"stack": 8}},
                hyper={"separate_networks": True, "n_steps": 2, "batch_size": 2, "n_epochs": 1,
                       "actor_lr": 1e-12, "critic_lr": 1e-12}))
    e4 = stage_env("scene2", small=True)
    e8 = stage_env("scene2", small=True, overrides={"depth": {"stack": 8}})
    assert e8.observation_space["depth"].shape == (8, 80, 80)
    parent = load_policy(tmp_path / "four", e4.observation_space, e4.action_space, greedy=True)
    child = load_policy(tmp_path / "eight", e8.observation_space, e8.action_space, greedy=True)
    obs, _ = e4.reset(seed=5)
    rng = np.random.default_rng(0)
    older = rng.integers(0, 256, (4, 80, 80), dtype=np.uint8)
    o8 = {**obs, "depth": np.concatenate([obs["depth"], older])}
    with th.no_grad():
        v8, lp8, _ = child.model.policy.evaluate_actions(*_batch(child, o8))
        v4, lp4, _ = parent.model.policy.evaluate_actions(*_batch(parent, obs))
    # the older frames start with zero weight: the child's value and policy are the parent's
    assert float(v8) == pytest.approx(float(v4), abs=1e-4)
    assert float(lp8) == pytest.approx(float(lp4), abs=1e-4)
    w = child.model.policy.pi_features_extractor.depth.conv[0].weight.detach()
    assert w.shape[1] == 8 and float(w[:, 4:].abs().max()) < 1e-6 < float(w[:, :4].abs().max())
    # the other way round is refused, naming both spaces
    with pytest.raises(AgentError, match="observation space"):
        train(_spec(tmp_path, "back", timesteps=64, init=str(tmp_path / "eight"), hyper={"separate_networks": True}))
    e4.close()
    e8.close()


def test_a_longer_stack_agent_drives_a_four_frame_env_as_it_drives_its_own(tmp_path):
    """The env's camera, more frames: the adapter stacks the env's newest frame itself."""
    from lunar_demo.agents.evaluate import TrainedViewAgent, make_agent
    from lunar_demo.agents.store import load_policy

    longer = {"depth": {"stack": 6}}
    train(_spec(tmp_path, "six", timesteps=64, overrides=longer))
    shared = stage_env("scene2", small=True)
    own_env = stage_env("scene2", small=True, overrides=longer)
    adapted = make_agent(str(tmp_path / "six"), shared, greedy=True)
    assert isinstance(adapted, TrainedViewAgent) and adapted._env_camera and adapted.depth_cfg.stack == 6
    own = load_policy(tmp_path / "six", own_env.observation_space, own_env.action_space, greedy=True)
    seen = _drives_alike(adapted, shared, own, own_env)
    assert seen[0].shape == (6, 80, 80) and adapted.depth_m is None  # no second camera rendered
    shared.close()
    own_env.close()


def test_a_depth_stack_outside_its_range_is_refused_with_the_range():
    from lunar_env.config import ConfigError

    with pytest.raises(ConfigError, match=r"depth.stack must be .*between 1 and 16"):
        stage_env("scene1", small=True, overrides={"depth": {"stack": 40}})
