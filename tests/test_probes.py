"""Causal probes: the flat-ground depth frame and the agent wrapper that feeds it."""

from __future__ import annotations

import numpy as np

from lunar_demo.curricula import make_env as stage_env
from lunar_demo.agents.probes import FlatDepthAgent, flat_ground_depth
from lunar_env.terrain import flat


class _Recorder:
    name = "rec"

    def reset(self, env, seed=None):
        self.seen = []

    def act(self, obs, env=None):
        self.seen.append(obs)
        return 2


def test_flat_frame_is_what_the_camera_sees_on_flat_ground_anywhere():
    env = stage_env("scene1", small=True, heightmap=flat(40.0, 0.25))
    frame = flat_ground_depth(env)
    obs, _ = env.reset(seed=1, options={"start": (3.0, -2.0, 1.1), "goal": (10.0, 5.0)})
    assert np.array_equal(obs["depth"][0], frame)
    # it sees ground below the horizon and sky above it
    assert (frame[-1] < 255).all() and (frame[0] == 255).all()
    env.close()


def test_wrapper_replaces_depth_only():
    env = stage_env("scene2", small=True, mode="kinematic")
    inner = _Recorder()
    agent = FlatDepthAgent(inner)
    obs, _ = env.reset(seed=3)
    agent.reset(env, 3)
    frame = flat_ground_depth(env)
    for _ in range(5):
        a = agent.act(obs, env)
        last = inner.seen[-1]
        assert np.array_equal(last["lidar"], obs["lidar"]) and np.array_equal(last["state"], obs["state"])
        assert last["depth"].shape == obs["depth"].shape and (last["depth"] == frame).all()
        obs, *_ = env.step(a)
    env.close()


def test_flatdepth_agents_resolve_and_evaluate_through_the_cli():
    import json

    from typer.testing import CliRunner

    from lunar_demo.agents.evaluate import make_agent, stochastic_policy
    from lunar_demo.app.cli import app

    env = stage_env("scene1", small=True)
    agent = make_agent("flatdepth+ppo_scene1", env, greedy=True)
    assert isinstance(agent, FlatDepthAgent) and stochastic_policy(agent) is agent.policy
    env.close()
    r = CliRunner().invoke(app, ["eval", "--agent", "flatdepth+ppo_scene1", "--stage", "scene1", "--small",
                                 "--episodes", "1", "--mode", "kinematic", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["agent"] == "flatdepth+ppo_scene1"
    bad = CliRunner().invoke(app, ["eval", "--agent", "flatdepth+nope", "--stage", "scene1", "--small"])
    # refused before any env is built, naming the bad part (the CLI entry point exits 2 on it)
    assert bad.exit_code != 0 and "nope" in str(bad.exception) and "flatdepth+AGENT" in str(bad.exception)


def test_flatdepth_feeds_an_agent_with_its_own_camera_that_cameras_flat_frame():
    """The shipped ppo_scene2 sees through its own 1 m / 35° camera: the probe must flatten
    the frames that camera renders, not the env's (which the agent never reads)."""
    from lunar_demo.agents.evaluate import TrainedViewAgent, make_agent, run_episode

    env = stage_env("scene2", small=True, mode="kinematic")
    agent = make_agent("flatdepth+ppo_scene2", env, greedy=True)
    view = agent.inner
    assert isinstance(view, TrainedViewAgent) and view.depth_cfg != env.cfg.depth
    seen = []
    inner_act = view.policy.act
    view.policy.act = lambda obs, env=None: (seen.append(obs["depth"].copy()), inner_act(obs, env))[1]
    run_episode(env, agent, seed=3, map_seed=11)
    own_flat = flat_ground_depth(env, view.depth_cfg)
    assert not np.array_equal(own_flat, flat_ground_depth(env))  # another camera, another flat frame
    assert len(seen) > 3 and all((d == own_flat).all() for d in seen)
    env.close()
