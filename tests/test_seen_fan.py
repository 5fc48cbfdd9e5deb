"""The hazard fan (``--hp seen_fan=K``, agents/seen_fan.py): measured slopes, the fan, and training with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from lunar_demo.agents.baselines import SeenLocalPlannerAgent, fitted_slope, point_moments
from lunar_demo.agents.seen_fan import FAN_MAX, FanPerception, SeenFanState
from lunar_demo.agents.train import TrainError, train
from lunar_demo.curricula import make_env as stage_env
from lunar_env.config import ConfigError
from lunar_env.env import LunarRoverEnv
from lunar_env.terrain import flat

from .test_agents import _spec
from .test_train_options import _batch


def _ramp_points(n, deg, rng, extent=(0.0, 4.0)):
    """Random points on the plane z = tan(deg)·x + 0.3 (rising along x)."""
    xy = rng.uniform(*extent, size=(n, 2))
    return np.column_stack([xy, np.tan(np.radians(deg)) * xy[:, 0] + 0.3])


def _fitted(pts, hm):
    cells, m = point_moments(pts, hm)
    grid = np.zeros((hm.ny * hm.nx, 9))
    grid[cells] = m
    return fitted_slope(grid.reshape(hm.ny, hm.nx, 9), hm.cell)


def test_the_plane_fitted_to_the_returns_reads_a_ramps_slope_and_a_line_of_returns_as_level():
    rng = np.random.default_rng(0)
    hm = flat(8.0, 0.5)
    i, j = (int(v[0]) for v in hm.index_of_xy(np.array([0.0]), np.array([0.0])))
    for deg in (0.0, 10.0, 20.0, 35.0):
        s = _fitted(_ramp_points(4000, deg, rng, (-2.0, 2.0)), hm)
        assert s[j, i] == pytest.approx(deg, abs=0.2)
        assert np.isnan(s[0, 0])  # no returns there
    # the returns of one scan line along y: nothing says how the ground rises across the line
    line = np.column_stack([np.zeros(50), np.linspace(-1.5, 1.5, 50), np.full(50, 0.3)])
    assert np.nanmax(_fitted(line, hm)) < 1.0


def _crater_ahead_env(**kw):
    """A rover on flat ground facing a 30° wall 3 m ahead (the wall rises along +x)."""
    hm = flat(40.0, 0.25)
    x = hm.origin[0] + np.arange(hm.nx) * hm.cell
    wall = np.clip(x - 2.5, 0.0, None) * np.tan(np.radians(30.0))
    hm.heights[:] = np.minimum(wall, 1.5)[None, :]
    env = LunarRoverEnv(heightmap=hm, mode="kinematic", overrides={"depth": {"mount_height_m": 1.0, "tilt_deg": 35}},
                        **kw)
    env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (15.0, 0.0)})
    return env


def test_the_fan_reads_a_wall_ahead_from_the_returns_and_flat_ground_as_clear():
    env = _crater_ahead_env()
    fan = FanPerception(4)
    fan.reset(env)
    f = fan.fan(env)
    assert f.shape == (25,) and f.dtype == np.float32
    ahead = f[12]
    assert ahead > 1.0  # the wall (30°) is steeper than the planner's 15°
    # the measured planner agrees with the true-slope one on what it saw
    true = SeenLocalPlannerAgent(memory_steps=4)
    true.reset(env)
    d = true.decide(env)
    assert d.max_slope_deg[12] > 15.0
    # without depth returns (the flat-depth probe's blind fan) the lidar's plane alone misses the wall's foot
    blind = FanPerception(4)
    blind.reset(env)
    assert blind.fan(env, camera=False)[12] < ahead
    env.close()
    clear = LunarRoverEnv(heightmap=flat(40.0, 0.25), mode="kinematic")
    clear.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (15.0, 0.0)})
    fan.reset(clear)
    assert np.all(fan.fan(clear) <= 0.01)
    clear.close()


def test_the_fan_forgets_returns_older_than_its_memory():
    env = _crater_ahead_env()
    seen = SeenLocalPlannerAgent(memory_steps=2, measured=True)
    seen.reset(env)
    seen.decide(env)
    first = seen.seen().copy()
    env.step(7)  # turn away (0.5 m/s, ω = -0.5 rad/s) for three steps
    seen.decide(env)
    env.step(7)
    seen.decide(env)
    env.step(7)
    seen.decide(env)
    assert (first & ~seen.seen()).any()  # cells only the first frame returned are forgotten
    assert len(seen._moments) == 2  # and so are their returns' moments
    env.close()


@pytest.mark.parametrize("camera", [{}, {"depth": {"mount_height_m": 1.0, "tilt_deg": 35.0}}], ids=["env", "mast"])
def test_a_fan_policy_seeded_by_a_paper_state_parent_acts_alike_and_drives_a_plain_env_as_its_own(tmp_path, camera):
    """With the env's camera or one of its own (the 1 m / 35° mast), the adapter builds the fan from the
    camera the agent was trained with."""
    from lunar_demo.agents.evaluate import TrainedViewAgent, make_agent
    from lunar_demo.agents.store import load_policy

    train(_spec(tmp_path, "paper", timesteps=64, stages=["scene2"], overrides=camera))
    train(_spec(tmp_path, "fan", timesteps=2, stages=["scene2"], init=str(tmp_path / "paper"), overrides=camera,
                hyper={"seen_fan": 4, "n_steps": 2, "batch_size": 2, "n_epochs": 1, "actor_lr": 1e-12,
                       "critic_lr": 1e-12}))
    plain = stage_env("scene2", small=True)
    own_env = SeenFanState(stage_env("scene2", small=True, overrides=camera or None), 4)
    assert own_env.observation_space["state"].shape == (29,)
    parent = load_policy(tmp_path / "paper", own_env.env.observation_space, plain.action_space, greedy=True)
    child = load_policy(tmp_path / "fan", own_env.observation_space, own_env.action_space, greedy=True)
    obs, _ = own_env.reset(seed=5)
    for fan in (obs["state"][4:], np.full(25, FAN_MAX, np.float32)):
        o = {**obs, "state": np.concatenate([obs["state"][:4], fan])}
        with th.no_grad():
            v, lp, _ = child.model.policy.evaluate_actions(*_batch(child, o))
            v4, lp4, _ = parent.model.policy.evaluate_actions(*_batch(parent, {**obs, "state": obs["state"][:4]}))
        # the fan's inputs start with zero weight: the child's value and policy are the parent's
        assert float(v) == pytest.approx(float(v4), abs=1e-4)
        assert float(lp) == pytest.approx(float(lp4), abs=1e-4)
    # a plain env (eval, compare, the lab): the adapter builds the fan itself, exactly as its own env did
    adapted = make_agent(str(tmp_path / "fan"), plain, greedy=True)
    assert isinstance(adapted, TrainedViewAgent) and adapted.fan is not None and adapted.fan.memory == 4
    assert adapted.own_camera == bool(camera)
    obs_p, _ = plain.reset(seed=3, options={"map_seed": 11})
    obs_o, _ = own_env.reset(seed=3, options={"map_seed": 11})
    adapted.reset(plain, 3)
    states = []
    inner = adapted.policy.act
    adapted.policy.act = lambda o, env=None: (states.append(o["state"].copy()), inner(o, env))[1]
    for _ in range(40):
        a = adapted.act(obs_p, plain)
        np.testing.assert_array_equal(states[-1], obs_o["state"])  # the fan it was given is its own env's
        assert a == child.act(obs_o, own_env.unwrapped)
        obs_p, _, done_p, trunc_p, _ = plain.step(a)
        obs_o, _, done_o, trunc_o, _ = own_env.step(a)
        assert (done_p, trunc_p) == (done_o, trunc_o)
        if done_p or trunc_p:
            break
    assert states[0].shape == (29,) and len(states) > 5
    plain.close()
    own_env.close()


def test_fan_options_that_cannot_work_are_refused_with_the_fix(tmp_path):
    with pytest.raises(ConfigError, match="mirror_symmetry"):
        train(_spec(tmp_path, "m", hyper={"seen_fan": 4, "mirror_symmetry": 1.0}))
    with pytest.raises(TrainError, match="add --hp seen_fan"):
        train(_spec(tmp_path, "bc", timesteps=0, bc_episodes=2, bc_expert="local-seen-fan"))
    with pytest.raises(ConfigError, match="seen_fan"):
        train(_spec(tmp_path, "big", hyper={"seen_fan": 100}))
    with pytest.raises(ValueError, match="at least 1"):
        FanPerception(0)


def test_a_whole_episode_memory_folds_its_returns_without_changing_the_slopes():
    env = _crater_ahead_env()
    every = SeenLocalPlannerAgent(memory_steps=0, measured=True)
    long = SeenLocalPlannerAgent(memory_steps=1000, measured=True)
    every.reset(env)
    long.reset(env)
    for _ in range(40):
        a, b = every.decide(env), long.decide(env)
        np.testing.assert_allclose(a.max_slope_deg, b.max_slope_deg, atol=1e-6)
        env.step(7)
    assert len(every._moments) <= 33 < len(long._moments)
    env.close()


def test_demonstrations_carry_the_fan_and_the_fan_expert_labels_what_the_planner_on_that_fan_drives():
    """``--bc-expert local-seen-fan`` with ``--hp seen_fan=K``: the demonstrations' states end with the fan
    the env's returns give, and each label is the measured planner's own decision on them."""
    from lunar_demo.agents.imitation import DEMO_MAP_SEED_BASE, CloneConfig, _collect_shard

    from .test_imitation import _drive

    cfg = CloneConfig(episodes=2, noise=0.0, expert="local-seen-fan", episodes_per_map=1, fan=4)
    d = _collect_shard("hazards", "kinematic", True, {}, cfg, 3, 0, 2)
    assert d["obs"]["state"].shape[1] == 4 + 25 and d["episodes"] == 2
    env = SeenFanState(stage_env("hazards", small=True, mode="kinematic"), 4)
    try:
        acts, states, done = [], [], 0
        for k in range(2):
            obs, _ = env.reset(seed=3 + k, options={"map_seed": DEMO_MAP_SEED_BASE + 3 + k})
            states.append(obs["state"])
            a, ok = _drive(env, SeenLocalPlannerAgent(memory_steps=4, measured=True), 3 + k, DEMO_MAP_SEED_BASE + 3 + k)
            acts += a
            done += ok
        assert d["actions"].tolist() == acts and d["successes"] == done
        np.testing.assert_array_equal(d["obs"]["state"][0], states[0])  # the fan as the wrapper builds it
        assert d["obs"]["state"][:, 4:].max() > 0.0  # the hazards course's craters show in the fan
    finally:
        env.close()


def test_cloning_the_fan_expert_into_a_fan_policy_with_a_dagger_round(tmp_path):
    from lunar_demo.agents.store import load_policy

    s = train(_spec(tmp_path, "bc", stages=["hazards"], timesteps=0, bc_episodes=2, bc_epochs=1,
                    bc_expert="local-seen-fan", dagger_iters=1, hyper={"seen_fan": 4}))
    bc = s["behaviour_cloning"]
    assert bc["config"]["expert"] == "local-seen-fan" and bc["config"]["fan"] == 4
    assert [r["beta"] for r in bc["rounds"]] == [1.0, 0.5] and bc["samples"] > 0
    env = SeenFanState(stage_env("hazards", small=True), 4)
    try:
        obs, _ = env.reset(seed=0)
        pol = load_policy(tmp_path / "bc", env.observation_space, env.action_space)
        assert 0 <= pol.act(obs) < env.action_space.n  # the clone acts on the fan-widened state
    finally:
        env.close()
