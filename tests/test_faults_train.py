"""Fault injection for training and the CLI's inputs (issue 12, Reliability 1, 2, 4, 5).

Each test reproduces a fault found by probing: a truncated or missing checkpoint, kill -9
of ``train`` and of the lab's training worker, SIGTERM and SIGINT, unwritable outputs,
out-of-range settings and absurd or overshooting budgets. Training is real SB3 at tiny
budgets on scene1's small variant, in kinematic mode (as in tests/test_agents.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from lunar_demo.agents.train import TrainSpec, train

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "lunar_demo.app.cli"]


def _spec(out: Path, **kw) -> TrainSpec:
    base = dict(algo="ppo", stages=["scene1"], timesteps=1024, preset="fast", n_envs=1, seed=3, out=str(out),
                small=True, checkpoint_every=256)
    base.update(kw)
    return TrainSpec(**base)


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)


def _one_paragraph_error(p: subprocess.CompletedProcess) -> str:
    """The stderr of a refused command: exit 2, one paragraph, no traceback."""
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    err = "\n".join(line for line in p.stderr.splitlines() if not line.startswith("pybullet build time"))
    assert err.startswith("error: ") and "\n\n" not in err.strip(), err
    return err


def _stopped_run(out: Path, at: int = 600) -> dict:
    """A 1024-step run stopped after ``at`` steps: checkpoints at 256 and 512, then the stop's."""
    stop = threading.Event()
    s = train(_spec(out), progress=lambda d: stop.set() if d["timesteps"] >= at else None, stop=stop)
    assert s["stopped"] and s["timesteps"] < 1024
    return s


def _state(folder: Path) -> dict:
    return json.loads((folder / "state.json").read_text())


def _monotone_episodes(out: Path) -> list[int]:
    steps = [int(r.split(",")[0]) for r in (out / "episodes.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps), "episodes.csv holds episodes from after the checkpoint the run resumed from"
    return steps


# ------------------------------------------------------------------ checkpoints (Reliability 1)
@pytest.mark.parametrize("fault", ["truncated", "missing"])
def test_a_broken_newest_checkpoint_resumes_from_the_previous_one_and_says_so(tmp_path, fault):
    out = tmp_path / "run"
    stopped = _stopped_run(out)
    prev_steps = _state(out / "checkpoint.prev")["timesteps"]
    assert _state(out / "checkpoint")["timesteps"] == stopped["timesteps"] > prev_steps > 0
    model = out / "checkpoint" / "model.zip"
    if fault == "truncated":
        model.write_bytes(model.read_bytes()[: model.stat().st_size // 2])
    else:
        model.unlink()
    p = _cli("train", "--resume", str(out), "--json")
    assert p.returncode == 0, p.stderr
    assert "previous checkpoint" in p.stderr and f"{prev_steps:,} steps" in p.stderr and "Traceback" not in p.stderr
    s = json.loads(p.stdout[p.stdout.index("{"):])
    assert s["resumed_from"]["checkpoint"] == "checkpoint.prev" and s["resumed_from"]["timesteps"] == prev_steps
    assert s["done"] and s["timesteps"] == s["total"]
    _monotone_episodes(out)


def test_saving_the_same_step_again_keeps_the_earlier_checkpoint_as_prev(tmp_path):
    """A stop that lands on a periodic checkpoint's step (seen in CI: both at 768) must not
    turn checkpoint.prev into a copy of checkpoint: the fallback must stay an earlier point."""
    from lunar_demo.agents.checkpoint import write_checkpoint
    from lunar_demo.agents.train_spec import TrainState

    class Model:  # what write_checkpoint needs of an SB3 model: save(file)
        def __init__(self, tag: bytes):
            self.tag = tag

        def save(self, f):
            f.write(self.tag)

    for steps, tag in ((256, b"a"), (512, b"b"), (512, b"c")):
        write_checkpoint(Model(tag), None, tmp_path, TrainState(timesteps=steps))
    assert _state(tmp_path / "checkpoint")["timesteps"] == 512
    assert (tmp_path / "checkpoint" / "model.zip").read_bytes() == b"c"  # the newer save of step 512
    assert _state(tmp_path / "checkpoint.prev")["timesteps"] == 256
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".checkpoint")]  # no leftovers
    write_checkpoint(Model(b"d"), None, tmp_path, TrainState(timesteps=768))
    assert _state(tmp_path / "checkpoint.prev")["timesteps"] == 512


@pytest.mark.parametrize("fault", ["truncated", "missing"])
def test_no_intact_checkpoint_exits_2_with_one_paragraph(tmp_path, fault):
    out = tmp_path / "run"
    _stopped_run(out, at=300)
    for name in ("checkpoint", "checkpoint.prev"):
        model = out / name / "model.zip"
        if fault == "truncated":
            model.write_bytes(model.read_bytes()[:1000])
        else:
            model.unlink()
    err = _one_paragraph_error(_cli("train", "--resume", str(out)))
    assert "no intact checkpoint" in err and "checkpoint/model.zip" in err and "checkpoint.prev/model.zip" in err


def test_kill_9_of_train_then_resume(tmp_path):
    out = tmp_path / "k9"
    proc = subprocess.Popen([*CLI, "train", "--stages", "scene1", "--small", "--timesteps", "2048", "--n-envs", "1",
                             "--checkpoint-every", "256", "--seed", "5", "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:  # a checkpoint, and an episode logged after it
            try:
                ck = json.loads((out / "progress.json").read_text())["timesteps"]  # the last checkpoint's
                rows = (out / "episodes.csv").read_text().splitlines()[1:]
                if ck < 1500 and any(int(r.split(",")[0]) > ck for r in rows if r):
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.05)
        else:
            pytest.fail("no checkpoint followed by an episode within 240 s")
        proc.kill()  # SIGKILL: nothing runs in the child after this
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # The killed run has no final policy; eval says where its newest checkpoint's policy is,
    # and that folder is an agent eval can drive.
    live = out / "live"
    err = _one_paragraph_error(_cli("eval", "--agent", str(out), "--stage", "scene1", "--small", "--episodes", "1"))
    at = json.loads((live / "agent.json").read_text())["timesteps"]
    assert 0 < at <= json.loads((out / "progress.json").read_text())["timesteps"]
    assert "no final policy yet" in err and str(live) in err and f"at {at:,} steps" in err, err
    p = _cli("eval", "--agent", str(live), "--stage", "scene1", "--small", "--episodes", "1", "--json")
    assert p.returncode == 0, p.stderr
    p = _cli("train", "--resume", str(out), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout[p.stdout.index("{"):])
    assert s["done"] and s["timesteps"] == s["total"] == 2048
    steps = _monotone_episodes(out)
    assert len(steps) == s["episodes"]


def test_the_lab_training_worker_survives_kill_9_and_resumes(tmp_path):
    from lunar_demo.app.trainer import TrainingManager

    tr = TrainingManager(tmp_path / "runs")
    run = tr.start("ppo", "fast", 2000, ["scene1"], small=True, n_envs=1)
    out = tr.run_folder(run)
    deadline = time.time() + 240
    while not (out / "progress.json").is_file():  # the first checkpoint (checkpoint_every: 1000 steps)
        assert time.time() < deadline and tr.status.state in ("starting", "running"), tr.status
        time.sleep(0.1)
    os.kill(tr._proc.pid, signal.SIGKILL)
    while tr.status.active:
        assert time.time() < deadline, tr.status
        time.sleep(0.1)
    assert tr.status.state == "error" and "exit code -9" in tr.status.error
    assert tr.resume(run) == run
    deadline = time.time() + 240
    while tr.status.active:
        assert time.time() < deadline, tr.status
        time.sleep(0.2)
    st = tr.status
    assert st.state == "done", st
    # the page's "N / M": the run ends where it said it would (whole rollouts), never past it
    assert st.timesteps == st.total >= 2000 and (out / "agent.json").is_file()
    assert json.loads((out / "progress.json").read_text())["done"]
    with pytest.raises(ValueError, match="no training run"):
        tr.resume("../../etc")
    tr.shutdown()


# ------------------------------------------------------------------ signals (Reliability 4)
@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_to_the_whole_group_saves_a_resumable_run(tmp_path, sig, code):
    out = tmp_path / "sig"
    # Its own session, so the signal can go to the whole group (trainer and env workers),
    # as systemd or a closing terminal sends it.
    proc = subprocess.Popen([*CLI, "train", "--stages", "scene1", "--small", "--timesteps", "200000", "--n-envs", "2",
                             "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:
            csv = out / "episodes.csv"
            if csv.exists() and len(csv.read_text().splitlines()) > 2:
                break
            time.sleep(0.2)
        else:
            pytest.fail("training wrote no episodes within 240 s")
        assert not (out / "checkpoint").exists()  # nothing saved yet: the signal's save is what we test
        os.killpg(proc.pid, sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == code, err
    assert "--resume" in err and "Traceback" not in err
    state = json.loads((out / "progress.json").read_text())
    assert state["timesteps"] > 0 and not state["done"]
    assert _state(out / "checkpoint")["timesteps"] == state["timesteps"]
    assert (out / "agent.json").is_file() and (out / "policy.pt").is_file()


def test_checkpoints_by_wall_time_as_well_as_by_steps(tmp_path):
    out = tmp_path / "wall"
    seen: list[int] = []

    def watch(d):
        st = out / "checkpoint" / "state.json"
        if st.is_file():
            seen.append(_state(out / "checkpoint")["timesteps"])

    s = train(_spec(out, checkpoint_every=10**9, checkpoint_every_s=1.0), progress=watch)
    assert s["done"]
    mid = [t for t in seen if 0 < t < s["timesteps"]]
    assert mid, "no checkpoint was written during the run"


# ------------------------------------------------------------------ unwritable outputs (Reliability 2)
@pytest.mark.parametrize("args,words", [
    (["train", "--out", "/sys/x"], ["/sys", "cannot write"]),
    (["train", "--out", "{file}"], ["is a file, not a folder"]),
    (["terrain", "--stage", "scene1", "--small", "--out", "/sys/x.png"], ["/sys", "cannot write"]),
    (["terrain", "--stage", "scene1", "--small", "--out", "/dev/full/x.png"], ["/dev/full is not a folder"]),
    (["terrain", "--stage", "scene1", "--small", "--out", "/dev/full"], ["not a regular file"]),
])
def test_unwritable_outputs_exit_2_before_any_work(tmp_path, args, words):
    afile = tmp_path / "a-file"
    afile.write_text("")
    args = [a.replace("{file}", str(afile)) for a in args]
    if args[0] == "train":
        args += ["--stages", "scene1", "--small", "--timesteps", "256"]
    err = _one_paragraph_error(_cli(*args))
    for w in words:
        assert w in err, err
    # Before any work: no map was generated, no training started (no wall-clock assert: CI is shared).
    assert "generated in" not in err and "train:" not in err, err
    assert not Path("/sys/x").exists()


# ------------------------------------------------------------------ one settings table (Reliability 5)
@pytest.mark.parametrize("args,words", [
    (["--set", "reward.alpha_s=-5"], ["reward.alpha_s must be between 0 and 5"]),
    (["--set", "reward.theta_max=1e9"], ["reward.theta_max must be between 1 and 90 deg"]),
    (["--timesteps", "99999999999999999999"], ["--timesteps must be between 0 and 50,000,000 steps"]),
    (["--hp", "ent_coef=-1"], ["--hp ent_coef must be between 0 and 1"]),
    (["--hp", "gamma=2"], ["--hp gamma must be between 0 and 1"]),
    (["--n-envs", "1000"], ["--n-envs must be between 1 and 64"]),
])
def test_the_cli_refuses_what_the_browser_forbids(tmp_path, args, words):
    out = tmp_path / "r"
    err = _one_paragraph_error(_cli("train", "--stages", "scene1", "--small", "--out", str(out), *args))
    for w in words:
        assert w in err, err
    assert not out.exists()


def test_one_table_feeds_the_env_config_the_lab_and_the_browser():
    from lunar_demo.app import session
    from lunar_demo.curricula import load_stage, stage_names
    from lunar_env import settings
    from lunar_env.config import ConfigError, EnvConfig, merge_overrides, validate

    with pytest.raises(ConfigError, match=r"reward.alpha_s must be between 0 and 5"):
        validate(merge_overrides(EnvConfig(), {"reward": {"alpha_s": -5.0}}))
    with pytest.raises(ConfigError, match="between"):
        load_stage("scene2", overrides={"reward": {"slip_a": 3.0}})
    for name in stage_names():  # every shipped stage lies inside the table's ranges
        for small in (False, True):
            settings.check_config(load_stage(name, small=small))
    # the lab's settings are a view of the table: same ranges, same choices
    for key, (path, typ, lo, hi) in session.SETTINGS.items():
        s = settings.get(".".join(path))
        assert (s.key, s.type, s.lo, s.hi) == (key, typ, lo, hi)
    assert session.CHOICES == {"slip_source": ("model", "measured"), "mode": ("physics", "kinematic")}
    # what the viewer builds its controls from: a label, a range and a step for each number
    controls = {c["key"]: c for c in settings.browser_controls()}
    assert set(session.SETTINGS) <= set(controls) and {"timesteps", "n_envs"} <= set(controls)
    for c in controls.values():
        assert c["label"] and c["help"]
        if c["kind"] != "dropdown":
            assert c["lo"] < c["hi"] and c["step"] > 0
    from lunar_demo.app.trainer import MAX_TIMESTEPS

    assert MAX_TIMESTEPS == controls["timesteps"]["hi"]
    paper = settings.paper_values()
    assert (paper["reward.slip_a"], paper["reward.slip_b"], paper["reward.slip_c"], paper["reward.slip_d"]) == (
        0.07, 0.10, 1.32, 0.16)
    assert paper["reward.theta_max"] == 20.0  # the paper gives none: the project's default stands in


def test_the_budget_is_met_or_its_rounding_stated_before_training(tmp_path):
    out = tmp_path / "b"
    p = _cli("train", "--stages", "scene1", "--small", "--timesteps", "64", "--n-envs", "1", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout[p.stdout.index("{"):])
    # PPO (fast: n_steps 256) learns from whole rollouts: the run says so before it starts ...
    said = p.stderr.find("ends at 256 steps, not 64")
    assert said >= 0, p.stderr
    # ... and ends exactly there; the progress total agrees
    assert s["timesteps"] == s["total"] == 256 and s["requested"] == 64
    assert "0/256 steps" in p.stderr and "/64 steps" not in p.stderr
