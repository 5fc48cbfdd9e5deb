"""Stratified and paired evaluation: corridor slope, strata, McNemar's exact test, the CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from lunar_demo.agents.evaluate import evaluate
from lunar_demo.agents.stratify import (
    CLEAR,
    HAZARD,
    corridor_max_slope,
    mcnemar_exact,
    paired,
    paired_all,
    stratum,
    task_stratum,
)
from lunar_env.terrain import flat

from .conftest import make_env, plane_map
from .test_baselines import CRATER_D, CRATER_XY, crater_map

ROOT = Path(__file__).resolve().parents[1]


# -------------------------------------------------------------------- McNemar
def binom_two_sided(b: int, c: int) -> float:
    n, k = b + c, min(b, c)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0


def test_mcnemar_exact_on_known_tables():
    assert mcnemar_exact(0, 0) == 1.0  # no discordant pairs: no evidence
    assert mcnemar_exact(10, 0) == pytest.approx(2 / 1024)  # 2 · 0.5¹⁰
    assert mcnemar_exact(0, 10) == pytest.approx(2 / 1024)
    assert mcnemar_exact(5, 1) == pytest.approx(0.21875)  # 2 · (1 + 6) / 64
    assert mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(1, 0) == 1.0
    for b in range(12):
        for c in range(12):
            assert mcnemar_exact(b, c) == pytest.approx(binom_two_sided(b, c), rel=1e-9)
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)


def rec(seed: int, success: bool, map_seed=7, stage="s") -> dict:
    return {"seed": seed, "map_seed": map_seed, "stage": stage, "success": success}


def test_paired_builds_the_table_from_matched_tasks():
    a = [rec(0, True), rec(1, True), rec(2, False), rec(3, True), rec(4, False), rec(9, True)]
    b = [rec(0, True), rec(1, False), rec(2, True), rec(3, False), rec(4, False), rec(5, True)]
    p = paired(a, b)
    assert p["tasks"] == 5 and p["unmatched"] == 2  # seeds 9 and 5 have no partner
    assert (p["both"], p["only_a"], p["only_b"], p["neither"]) == (1, 2, 1, 1)
    assert p["table"] == [[1, 2], [1, 1]]
    assert p["success_a"] == pytest.approx(0.6) and p["success_b"] == pytest.approx(0.4)
    assert p["difference"] == pytest.approx(0.2)
    assert p["p_value"] == pytest.approx(mcnemar_exact(2, 1)) == 1.0
    # Same seed on another map or stage is another task.
    assert paired([rec(0, True, map_seed=1)], [rec(0, True, map_seed=2)])["tasks"] == 0
    assert paired([rec(0, True, stage="x")], [rec(0, True, stage="y")])["tasks"] == 0
    runs = {"A": a, "B": b, "C": b}
    assert list(paired_all(runs)) == ["A vs B", "A vs C", "B vs C"]


# ------------------------------------------------------------ stratification
def test_crater_on_the_line_is_hazard_crossing_and_flat_is_clear():
    hm = crater_map()
    assert corridor_max_slope(hm, (0.0, 0.0), (16.0, 0.0)) > 40.0
    assert stratum(hm, (0.0, 0.0), (16.0, 0.0)) == HAZARD
    # The same crater well beside the line (rim 2.5 m, flank to 5 m from its centre).
    assert stratum(hm, (0.0, 8.0), (16.0, 8.0)) == CLEAR
    fl = flat(40.0, 0.25)
    assert corridor_max_slope(fl, (-10.0, 0.0), (10.0, 3.0)) == 0.0
    assert stratum(fl, (-10.0, 0.0), (10.0, 3.0)) == CLEAR
    # A 15° plane is clear under θ_max = 20°, hazard-crossing under 10°.
    pl = plane_map(40.0, 0.25, 15.0)
    assert corridor_max_slope(pl, (-5.0, 0.0), (5.0, 0.0)) == pytest.approx(15.0, abs=0.01)
    assert stratum(pl, (-5.0, 0.0), (5.0, 0.0)) == CLEAR
    assert stratum(pl, (-5.0, 0.0), (5.0, 0.0), theta_max_deg=10.0) == HAZARD


def test_corridor_is_rover_wide():
    # A line passing 0.4 m beside the crater's steep rim crest (radius 2.5 m; the wall
    # and flank just outside it are still steep): a narrow corridor misses the crest,
    # a 2 m wide one includes it.
    cx, cy = CRATER_XY
    y = cy + 0.5 * CRATER_D + 0.4
    s0 = corridor_max_slope(crater_map(), (0.0, y), (16.0, y), width_m=0.0)
    s2 = corridor_max_slope(crater_map(), (0.0, y), (16.0, y), width_m=2.0)
    assert s2 > s0 + 10.0 and s2 > 40.0


def test_task_stratum_reads_the_env_task():
    env = make_env(crater_map())
    env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (16.0, 0.0)})
    name, s = task_stratum(env)
    assert name == HAZARD and s > env.cfg.reward.theta_max
    env.reset(seed=0, options={"start": (0.0, 8.0, 0.0), "goal": (16.0, 8.0)})
    assert task_stratum(env)[0] == CLEAR
    env.close()


def test_evaluate_records_strata_and_pairs_agents():
    res = evaluate("straight", "scene1", episodes=2, seed=0, mode="kinematic", small=True, stratify=True,
                   against="random", record_paths=True)
    assert res["episodes_per_map"] == 4
    for r in res["episodes_detail"]:
        assert r["stratum"] in (CLEAR, HAZARD) and r["corridor_max_slope_deg"] >= 0.0
    st = res["strata"]
    assert set(st) == {CLEAR, HAZARD}
    assert st[CLEAR]["episodes"] + st[HAZARD]["episodes"] == 2
    assert res["against"]["agent"] == "random" and "strata" in res["against"]
    p = res["paired"]["straight vs random"]
    assert p["tasks"] == 2 and 0.0 < p["p_value"] <= 1.0


# ------------------------------------------------------------------------ CLI
def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)


def test_cli_eval_stratify_both_actions_json():
    p = cli("eval", "--agent", "ppo_light_scene1", "--stage", "scene1", "--small", "--episodes", "2",
            "--stratify", "--actions", "both", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)  # one JSON object, nothing else on stdout
    assert res["episodes"] == 2 and res["actions"] == "sampled" and res["actions_run"] == ["greedy", "sampled"]
    for v in ("greedy", "sampled"):
        assert res[v]["episodes"] == 2 and set(res[v]["strata"]) == {CLEAR, HAZARD}
    assert res["sampled"]["success_rate"] == res["success_rate"]
    pair = res["paired"]["greedy vs sampled"]
    assert pair["tasks"] == 2 and sum(map(sum, pair["table"])) == 2


def test_cli_eval_and_compare_refuse_bad_input_clearly():
    p = cli("eval", "--agent", "no_such_agent", "--stage", "scene1", "--small", "--episodes", "1")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    for name in ("astar-safe", "local", "straight", "random", "astar+NAME"):
        assert name in p.stderr
    p = cli("eval", "--agent", "local", "--stage", "scene1", "--actions", "both", "--greedy")
    assert p.returncode == 2 and "contradicts" in p.stderr
    p = cli("eval", "--agent", "local", "--stage", "scene1", "--actions", "most")
    assert p.returncode == 2 and "greedy, sampled, both" in p.stderr
    p = cli("eval", "--agent", "local", "--stage", "scene1", "--episodes-per-map", "0")
    assert p.returncode == 2
    p = cli("compare", "--agents", "a=local,b=nope", "--stage", "scene1")
    assert p.returncode == 2 and "--agents b" in p.stderr


def test_cli_compare_pairs_every_two_agents():
    p = cli("compare", "--agents", "local,straight,astar-safe", "--stage", "scene1", "--small", "--episodes", "2",
            "--mode", "kinematic", "--stratify", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert list(res["agents"]) == ["local", "straight", "astar-safe"] and res["episodes_per_map"] == 4
    assert set(res["paired"]) == {"local vs straight", "local vs astar-safe", "straight vs astar-safe"}
    assert all(v["tasks"] == 2 for v in res["paired"].values())
    assert "strata" in res["agents"]["local"]
    human = cli("compare", "--agents", "local,straight", "--stage", "scene1", "--small", "--episodes", "1",
                "--mode", "kinematic", "--stratify")
    assert human.returncode == 0, human.stderr
    assert "McNemar" in human.stdout and "hazard-crossing" in human.stdout


@pytest.mark.parametrize("mode", ["kinematic", "physics"])
def test_tasks_shared_by_workers_give_the_same_records(mode):
    kw = dict(stage="scene2", episodes=4, seed=7, mode=mode, small=True, episodes_per_map=2, actions="both",
              against="straight", stratify=True)
    one = evaluate("ppo_scene2", **kw)
    two = evaluate("ppo_scene2", workers=2, **kw)
    for key in ("success_rate", "slip_rate_measured", "path_length_m", "max_pitch_deg", "strata", "failures"):
        assert one[key] == two[key], key
        assert one["greedy"][key] == two["greedy"][key] and one["against"][key] == two["against"][key], key
    assert one["paired"] == two["paired"]


def test_both_actions_reach_a_policy_behind_waypoints_and_its_own_camera():
    # ppo_scene2 was trained on another camera, so astar-safe+ppo_scene2 is waypoints around a
    # TrainedViewAgent around the policy; --actions both once ran it greedy only, labelled "planner".
    from lunar_demo.agents.evaluate import TrainedViewAgent, _actions_label, _variants, stochastic_policy
    from lunar_demo.curricula import make_env as stage_env

    env = stage_env("scene2", small=True, mode="kinematic")
    try:
        runs = _variants("astar-safe+ppo_scene2", env, 0, "both", None)
        assert sorted(runs) == ["greedy", "sampled"]
        assert isinstance(runs["greedy"].policy, TrainedViewAgent)
        assert [_actions_label(runs[k]) for k in ("greedy", "sampled")] == ["greedy", "sampled"]
        assert stochastic_policy(runs["sampled"]) is runs["sampled"].policy.policy
        assert sorted(_variants("astar-safe", env, 0, "both", None)) == [""]  # a planner: one run
    finally:
        env.close()
