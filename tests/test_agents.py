"""Agents: networks, PPO/DQN through the CLI, save/load, determinism, resume, eval fields."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch as th
from typer.testing import CliRunner

from lunar_demo.curricula import make_env as stage_env
from lunar_demo.agents.algos import preset
from lunar_demo.agents.networks import LightExtractor, PaperExtractor
from lunar_demo.agents.store import AgentError, load_policy
from lunar_demo.agents.train import TrainError, TrainSpec, train
from lunar_demo.app.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def space():
    return stage_env("scene1", small=True).observation_space


def test_extractor_shapes(space):
    batch = {k: th.as_tensor(np.stack([space[k].sample() for _ in range(5)])).float() for k in ("depth", "lidar", "state")}
    paper = PaperExtractor(space)
    out = paper(batch)
    assert out.shape == (5, paper.features_dim) == (5, 128 + 128 + 4)
    light = LightExtractor(space)
    assert light(batch).shape == (5, 128 + 4)
    # the light variant really ignores depth; the paper's does not
    b2 = {**batch, "depth": th.zeros_like(batch["depth"])}
    assert th.equal(light(batch), light(b2))
    assert not th.equal(paper(batch), paper(b2))


def test_paper_preset_is_table2():
    p = preset("ppo", "paper")
    assert (p.clip_range, p.gamma, p.gae_lambda, p.n_epochs, p.batch_size) == (0.1, 0.99, 0.95, 10, 64)
    assert (p.actor_lr, p.critic_lr) == (2e-5, 1e-3)
    d = preset("dqn", "paper")
    assert (d.learning_rate, d.buffer_size, d.batch_size) == (5e-4, 10_000, 64)


def _spec(tmp_path, name, **kw):
    base = dict(algo="ppo", stages=["scene1"], timesteps=256, preset="fast", n_envs=1, seed=3,
                out=str(tmp_path / name), small=True, checkpoint_every=10_000)
    base.update(kw)
    return TrainSpec(**base)


def test_ppo_paper_preset_has_two_learning_rates(tmp_path):
    s = train(_spec(tmp_path, "p", preset="paper", timesteps=128, network="light"))
    assert s["timesteps"] >= 128
    from lunar_demo.agents.algos import ALGO_CLASSES

    model = ALGO_CLASSES["ppo"].load(tmp_path / "p" / "checkpoint" / "model.zip", device="cpu")
    lrs = sorted(g["lr"] for g in model.policy.optimizer.param_groups)
    assert lrs == pytest.approx([2e-5, 1e-3])


@pytest.mark.parametrize("algo", ["ppo", "dqn"])
def test_train_via_cli_and_roundtrip(tmp_path, algo):
    out = tmp_path / algo
    extra = ["--network", "light"] if algo == "dqn" else []
    res = runner.invoke(app, ["train", "--algo", algo, "--stages", "scene1", "--timesteps", "300", "--small",
                              "--n-envs", "1", "--out", str(out), "--json", "--hp", "gamma=0.98", *extra])
    assert res.exit_code == 0, res.output
    info = json.loads((out / "agent.json").read_text())
    assert info["preset"]["gamma"] == 0.98 and "--hp gamma=0.98" in info["command"]
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    assert summary["timesteps"] >= 300 and summary["algo"] == algo
    for f in ("agent.json", "policy.pt", "config.yaml", "episodes.csv", "checkpoint/model.zip", "progress.json"):
        assert (out / f).exists(), f
    assert any((out / "tb").rglob("events.out.tfevents*"))
    assert os.path.getsize(out / "policy.pt") < 8 * 2**20  # weights only, no optimizer state
    cfg = (out / "config.yaml").read_text()
    assert "git_revision" in cfg and "alpha_s" in cfg and "lunar-demo train" in cfg
    # reload: same greedy actions as the trained model on the same observations
    from lunar_demo.agents.algos import ALGO_CLASSES

    full = ALGO_CLASSES[algo].load(out / "checkpoint" / "model.zip", device="cpu")
    env = stage_env("scene1", small=True)
    agent = load_policy(out, env.observation_space, env.action_space, greedy=True)
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        a = agent.act(obs)
        assert a == int(full.predict(obs, deterministic=True)[0])
        obs, *_ = env.step(a)
    # the default for PPO samples its distribution, reproducibly per seed
    sampler = load_policy(out, env.observation_space, env.action_space)
    assert sampler.greedy == (algo == "dqn")
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=1)
        sampler.reset(env, seed=1)
        acts = []
        for _ in range(15):
            acts.append(sampler.act(obs))
            obs, *_ = env.step(acts[-1])
        runs.append(acts)
    assert runs[0] == runs[1]


def test_bad_hyperparameter_override_is_refused_with_the_valid_names(tmp_path):
    base = [sys.executable, "-m", "lunar_demo.app.cli", "train", "--stages", "scene1", "--small", "--timesteps", "10",
            "--out", str(tmp_path / "h"), "--hp"]
    p = subprocess.run(base + ["ent_coeff=0.1"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and "ent_coeff" in p.stderr and "ent_coef," in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(base + ["ent_coef"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and "name=value" in p.stderr
    p = subprocess.run(base + ["n_epochs=many"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and "expected int" in p.stderr
    from lunar_demo.app.cli import parse_hyper

    assert parse_hyper("ppo", "fast", ["actor_lr=1e-4", "n_steps=512", "separate_networks=true"]) == {
        "actor_lr": 1e-4, "n_steps": 512, "separate_networks": True}
    assert not (tmp_path / "h").exists()


def test_training_twice_same_seed_identical(tmp_path):
    a = train(_spec(tmp_path, "a"))
    b = train(_spec(tmp_path, "b"))
    sa = th.load(tmp_path / "a" / "policy.pt")
    sb = th.load(tmp_path / "b" / "policy.pt")
    assert sa.keys() == sb.keys()
    for k in sa:
        assert th.equal(sa[k], sb[k]), k
    assert (tmp_path / "a" / "episodes.csv").read_text() == (tmp_path / "b" / "episodes.csv").read_text()
    assert a["episodes"] == b["episodes"]


def test_stop_then_resume_to_the_same_total(tmp_path):
    stop = threading.Event()

    def on_progress(d):
        if d["timesteps"] >= 200:
            stop.set()

    spec = _spec(tmp_path, "r", timesteps=1024)
    s1 = train(spec, progress=on_progress, stop=stop)
    assert s1["stopped"] and not s1["done"] and s1["timesteps"] < 1024
    s2 = train(TrainSpec(out=str(tmp_path / "r")), resume=True)
    assert s2["done"] and s2["timesteps"] >= 1024
    state = json.loads((tmp_path / "r" / "progress.json").read_text())
    assert state["done"] and state["timesteps"] == s2["timesteps"]
    with pytest.raises(TrainError, match="already finished"):
        train(TrainSpec(out=str(tmp_path / "r")), resume=True)


def test_curriculum_promotes_and_raises_alpha(tmp_path):
    # Budget promotion: 2 stages, each gets half; after promotion the envs run scene2 (α_s 1).
    s = train(_spec(tmp_path, "c", stages=["scene1", "scene2"], timesteps=600, window=1000))
    assert [p["to"] for p in s["promotions"]] == ["scene2"] and s["promotions"][0]["reason"] == "budget"
    assert (tmp_path / "c" / "after_scene1" / "agent.json").exists()
    rows = (tmp_path / "c" / "episodes.csv").read_text().splitlines()[1:]
    assert {r.split(",")[1] for r in rows} == {"scene1", "scene2"}
    import yaml

    cfg = yaml.safe_load((tmp_path / "c" / "config.yaml").read_text())
    assert cfg["stages"]["scene1"]["reward"]["alpha_s"] == 0.5 and cfg["stages"]["scene2"]["reward"]["alpha_s"] == 1.0


def test_refuses_nonempty_out_and_unknown_stage(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "junk").write_text("")
    with pytest.raises(TrainError, match="not empty"):
        train(_spec(tmp_path, "x"))
    from lunar_env.config import ConfigError

    with pytest.raises(ConfigError, match="unknown stage"):
        train(_spec(tmp_path, "y", stages=["scene9"]))


def test_agent_for_another_observation_space_is_refused(tmp_path):
    train(_spec(tmp_path, "o", timesteps=64))
    env = stage_env("scene1", small=True, overrides={"lidar": {"beams": 90}})
    with pytest.raises(AgentError, match=r"trained for observation space .*180.* this env has observation space .*90"):
        load_policy(tmp_path / "o", env.observation_space, env.action_space)
    with pytest.raises(AgentError, match="no agent.json"):
        load_policy(tmp_path, env.observation_space, env.action_space)


EVAL_FIELDS = {"agent", "stage", "episodes", "seed", "success_rate", "path_length_m", "slip_rate_measured",
               "slip_angle_measured_deg", "slip_rate_model", "slip_angle_model_deg", "max_pitch_deg",
               "max_roll_deg", "episode_time_s", "failures"}


def test_eval_json_fields_clean_stdout_and_exit_codes(tmp_path):
    cmd = [sys.executable, "-m", "lunar_demo.app.cli", "eval", "--agent", "random", "--stage", "scene1", "--small",
           "--episodes", "2", "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)  # nothing but JSON on stdout (PyBullet's banner goes elsewhere)
    assert EVAL_FIELDS <= set(res)
    assert res["episodes"] == 2 and 0.0 <= res["success_rate"] <= 1.0
    assert sum(res["failures"].values()) + round(res["success_rate"] * 2) == 2
    bad = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "eval", "--agent", str(tmp_path), "--stage", "scene1"],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert bad.returncode == 2 and "agent.json" in bad.stderr and "Traceback" not in bad.stderr
    rng = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "eval", "--agent", "straight", "--stage",
                          "test1..test5"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert rng.returncode == 2 and "compare --agents NAME=straight --stage test1..test5" in rng.stderr


def test_same_seeds_same_tasks_for_every_agent():
    from lunar_demo.agents.evaluate import evaluate

    a = evaluate("random", "scene2", episodes=3, seed=5, mode="kinematic", small=True, record_paths=True)
    b = evaluate("astar", "scene2", episodes=3, seed=5, mode="kinematic", small=True, record_paths=True)
    for ea, eb in zip(a["episodes_detail"], b["episodes_detail"]):
        np.testing.assert_array_equal(ea["start"], eb["start"])
        np.testing.assert_array_equal(ea["goal"], eb["goal"])
        assert ea["map_seed"] == eb["map_seed"]


@pytest.mark.slow
def test_ctrl_c_saves_and_exits_cleanly(tmp_path):
    out = tmp_path / "int"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lunar_demo.app.cli", "train", "--stages", "scene1", "--small", "--timesteps", "200000",
         "--n-envs", "2", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.time() + 300  # generous: CI shares two cores
    while time.time() < deadline:
        csv = out / "episodes.csv"
        if csv.exists() and len(csv.read_text().splitlines()) > 3:
            break
        time.sleep(0.5)
    else:
        proc.kill()
        pytest.fail("training wrote no episodes within 300 s")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    state = json.loads((out / "progress.json").read_text())
    assert state["timesteps"] > 0 and not state["done"]
    assert (out / "checkpoint" / "model.zip").exists() and (out / "agent.json").exists()


def test_init_from_a_saved_agent(tmp_path):
    train(_spec(tmp_path, "base", timesteps=64))
    s = train(_spec(tmp_path, "ft", timesteps=64, init=str(tmp_path / "base"), mode="physics"))
    assert s["timesteps"] >= 64
    import yaml

    assert yaml.safe_load((tmp_path / "ft" / "config.yaml").read_text())["spec"]["init"].endswith("base")
    with pytest.raises(AgentError, match="same algorithm, network and preset"):
        train(_spec(tmp_path, "bad", timesteps=64, init=str(tmp_path / "base"), network="light"))
