"""The curriculum loader: every stage as the SPEC's table, overrides, errors."""

from __future__ import annotations

import pytest

from lunar_demo.curricula import STAGES, load_stage, stage_names
from lunar_env.config import ConfigError, EnvConfig

# SPEC "Curriculum" table (paper Table 2 and §5.1, §5.3).
TABLE = {
    "scene1": (50.0, 20.0, 100, 0.5),
    "scene2": (200.0, 50.0, 300, 1.0),
    "scene3": (1000.0, 200.0, 3000, 1.0),
}


@pytest.mark.parametrize("name", list(TABLE))
def test_training_stages_match_table(name):
    cfg = load_stage(name)
    size, goal, t, alpha = TABLE[name]
    assert (cfg.terrain.size_m, cfg.goal_distance_m, cfg.max_steps, cfg.reward.alpha_s) == (size, goal, t, alpha)
    assert cfg.start_radius_m == 5.0


@pytest.mark.parametrize("name", [f"test{i}" for i in range(1, 6)])
def test_test_scenes(name):
    cfg = load_stage(name)
    assert cfg.goal_distance_m > 500 and cfg.max_steps == 3000 and cfg.reward.alpha_s == 1.0


def test_scene_terrain_recipes():
    assert load_stage("scene1").terrain.craters.density_scale == 0.0  # very flat
    s2 = load_stage("scene2").terrain
    assert s2.craters.density_scale > 0 and s2.rocks.density_scale > 0  # complex
    assert load_stage("scene3").terrain.source == "dem"  # real-like


def test_all_stages_listed_and_small_variants():
    assert stage_names()[: len(STAGES)] == list(STAGES)
    for name in STAGES:
        small = load_stage(name, small=True)
        assert small.terrain.size_m <= 50 and small.name == f"{name}-small"
        assert small.goal_distance_m < small.terrain.size_m / 2
        assert small.terrain.source == "procedural"


def test_defaults_are_paper_values():
    r = EnvConfig().reward
    assert (r.slip_a, r.slip_b, r.slip_c, r.slip_d) == (0.07, 0.10, 1.32, 0.16)
    assert (r.d_goal, r.d_min, r.theta_max, r.phi_max) == (1.0, 0.5, 20.0, 20.0)
    assert EnvConfig().control_dt == 0.2


def test_overrides_merge_nested():
    cfg = load_stage("scene2", overrides={"reward": {"alpha_s": 0.0}, "terrain": {"rocks": {"density_scale": 2.0}}})
    assert cfg.reward.alpha_s == 0.0 and cfg.terrain.rocks.density_scale == 2.0
    assert cfg.terrain.craters.d_max == 40.0  # untouched siblings keep the stage's value


def test_unknown_stage_lists_valid_ones():
    with pytest.raises(ConfigError, match=r"unknown stage 'scene9'.*scene1, hazards, scene2, scene3, test1"):
        load_stage("scene9")


def test_unknown_key_lists_valid_keys():
    with pytest.raises(ConfigError, match=r"unknown setting 'reward.alpha'.*alpha_s"):
        load_stage("scene1", overrides={"reward": {"alpha": 1.0}})


def test_wrong_types_refused():
    with pytest.raises(ConfigError, match="must be a number"):
        load_stage("scene1", overrides={"reward": {"alpha_s": "high"}})
    with pytest.raises(ConfigError, match="must be an integer"):
        load_stage("scene1", overrides={"max_steps": 1.5})
    with pytest.raises(ConfigError, match="mode must be"):
        load_stage("scene1", overrides={"mode": "warp"})


def test_stage_file_from_path(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("goal_distance_m: 7.5\nterrain: {size_m: 30.0}\n")
    cfg = load_stage(str(p))
    assert cfg.name == "mine" and cfg.goal_distance_m == 7.5
    bad = tmp_path / "bad.yaml"
    bad.write_text("terrain: {sizes: 3}\n")
    with pytest.raises(ConfigError, match="terrain.sizes"):
        load_stage(str(bad))
    (tmp_path / "broken.yaml").write_text("a: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_stage(str(tmp_path / "broken.yaml"))
