"""``lunar-demo sweep`` (issue 14) at tiny budgets: scene1 --small, 512 steps, kinematic
training and evaluation, 2 held-out evaluation episodes, one env per trial."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from typer.testing import CliRunner

from lunar_demo.agents.study import open_storage
from lunar_demo.agents.sweep import (TRIAL_KEYS, Range, SweepSpec, list_studies, pareto_front, read_trials, run_sweep,
                          summarize)
from lunar_demo.app.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
TINY = ["--stages", "scene1", "--small", "--timesteps", "512", "--mode", "kinematic", "--eval-mode", "kinematic",
        "--eval-episodes", "2", "--n-envs", "1", "--seeds", "1"]
GRID = ["--grid", "reward.alpha_s=0,1"]


def _sweep(tmp: Path, *extra: str):
    return runner.invoke(app, ["sweep", *TINY, *GRID, "--runs-dir", str(tmp / "runs"), "--json", *extra])


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    """One real 2-value grid, two trials at once, with plots: several tests read it."""
    tmp = tmp_path_factory.mktemp("sweep")
    res = _sweep(tmp, "--jobs", "2", "--plot", str(tmp / "plots"))
    assert res.exit_code == 0, res.output
    return tmp, json.loads(res.stdout)


def test_a_two_value_grid_gives_two_trials_with_every_field(grid_run):
    tmp, out = grid_run
    assert list(out) == ["study", "storage", "trials", "pareto", "summary"]
    assert out["storage"] == f"sqlite:///{tmp / 'runs' / 'sweeps.db'}"
    assert len(out["trials"]) == 2
    for t in out["trials"]:
        assert tuple(t) == TRIAL_KEYS
        assert t["seed"] == 0 and 0.0 <= t["success_rate"] <= 1.0 and t["wall_s"] > 0
        agent = Path(t["agent"])  # the trial's run folder: agent, curve, evaluation, command
        for f in ("agent.json", "policy.pt", "episodes.csv", "eval.json", "trial.json"):
            assert (agent / f).is_file(), f
        rec = json.loads((agent / "trial.json").read_text())
        value = t["params"]["reward.alpha_s"]
        assert f"--set reward.alpha_s={value}" in rec["command"] and "lunar-demo eval" in rec["command"]
        ev = json.loads((agent / "eval.json").read_text())
        assert ev["episodes"] == 2 and ev["success_rate"] == t["success_rate"]
    assert sorted(t["params"]["reward.alpha_s"] for t in out["trials"]) == [0.0, 1.0]
    assert set(out["pareto"]) <= {t["number"] for t in out["trials"]} and out["pareto"]
    assert [len(e["seeds"]) for e in out["summary"]] == [1, 1]
    assert set(out["summary"][0]) == {"params", "seeds", "n", "success_rate", "slip_rate_measured",
                                      "slip_angle_measured_deg", "path_length_m", "max_pitch_deg", "max_roll_deg"}


def test_the_sqlite_study_holds_the_trials(grid_run):
    tmp, out = grid_run
    study = optuna.load_study(study_name=out["study"], storage=out["storage"])
    done = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len(study.trials) == len(done) == 2
    for t in done:
        assert t.values[0] == t.user_attrs["metrics"]["success_rate"]
        assert t.user_attrs["command"].startswith("lunar-demo train") and Path(t.user_attrs["run"]).is_dir()
    # the viewer's API lists it and reads its trials
    listed = list_studies(tmp / "runs")
    assert [(s["study"], s["complete"], s["params"]) for s in listed] == [(out["study"], 2, ["reward.alpha_s"])]
    assert {r["number"] for r in read_trials(out["storage"], out["study"])} == {t["number"] for t in out["trials"]}


def test_the_plots_are_written(grid_run):
    tmp, _ = grid_run
    for name in ("tradeoff.png", "metrics_vs_reward.alpha_s.png"):
        assert (tmp / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_finished_sweep_runs_nothing_again(grid_run):
    tmp, out = grid_run
    t0 = time.perf_counter()
    res = _sweep(tmp)
    assert res.exit_code == 0, res.output
    assert time.perf_counter() - t0 < 30  # no training (the target, 5 s, is measured on an idle machine)
    assert json.loads(res.stdout)["trials"] == out["trials"]
    assert len(optuna.load_study(study_name=out["study"], storage=out["storage"]).trials) == 2


def _open_at(url: str, start: float, plain: bool) -> str:
    while time.time() < start:  # every process opens the new file at the same moment
        time.sleep(0.001)
    try:
        storage = optuna.storages.RDBStorage(url) if plain else open_storage(url)
        optuna.create_study(storage=storage, study_name="s", load_if_exists=True)
        return "ok"
    except Exception as e:  # noqa: BLE001 - reported to the test
        return f"{type(e).__name__}: {e}".splitlines()[0]


def test_processes_opening_one_new_storage_at_once_all_get_it(tmp_path):
    """A sweep and a viewer polling its file (or two sweeps) may create one SQLite storage at
    once; Optuna's table creation races (CI once failed on "table ... already exists")."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(6) as pool:
        for i in range(3):
            url = f"sqlite:///{tmp_path / f'new{i}' / 'sweeps.db'}"
            start = time.time() + 1.0
            got = pool.starmap(_open_at, [(url, start, False)] * 6)
            assert got == ["ok"] * 6, got
            assert [s.study_name for s in optuna.get_all_study_summaries(url)] == ["s"]


@pytest.mark.slow
def test_an_interrupted_sweep_resumes_and_runs_only_what_is_missing(tmp_path):
    storage = f"sqlite:///{tmp_path / 'runs' / 'sweeps.db'}"
    cmd = [sys.executable, "-m", "lunar_demo.app.cli", "sweep", *TINY, *GRID, "--runs-dir", str(tmp_path / "runs"),
           "--study", "s", "--jobs", "1"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:  # Ctrl-C once the first trial is done and the second runs
            time.sleep(0.5)
            try:
                states = [t.state.name for t in optuna.load_study(study_name="s", storage=open_storage(storage)).trials]
            except Exception:  # noqa: BLE001 - the study is not made yet
                continue
            if states.count("COMPLETE") == 1 and "RUNNING" in states:
                break
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "run the same command again" in err
    before = {t.number: t.state.name for t in optuna.load_study(study_name="s", storage=storage).trials}
    assert sorted(before.values()) == ["COMPLETE", "FAIL"]  # the running trial is marked failed
    res = runner.invoke(app, ["sweep", *TINY, *GRID, "--runs-dir", str(tmp_path / "runs"), "--study", "s", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    (kept,) = [n for n, s in before.items() if s == "COMPLETE"]
    assert len(out["trials"]) == 2 and kept in [t["number"] for t in out["trials"]]
    after = optuna.load_study(study_name="s", storage=storage).trials
    assert len(after) == 3  # only the failed point ran again
    assert sorted(t["params"]["reward.alpha_s"] for t in out["trials"]) == [0.0, 1.0]


@pytest.mark.slow
def test_a_local_ray_gives_the_same_trials_and_params(grid_run, tmp_path):
    ray = pytest.importorskip("ray")
    _, local = grid_run
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        res = _sweep(tmp_path, "--backend", "ray", "--jobs", "2")
    finally:
        ray.shutdown()
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["study"] == local["study"]  # the same settings name the same study

    def points(o):
        return sorted((t["params"]["reward.alpha_s"], t["seed"]) for t in o["trials"])

    assert points(out) == points(local) == [(0.0, 0), (1.0, 0)]
    for t in out["trials"]:
        assert (Path(t["agent"]) / "eval.json").is_file()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("args, says", [
    (["--grid", "reward.nosuch=1,2"], "unknown setting 'reward.nosuch'"),
    (["--grid", "nosuch=1,2"], "unknown parameter 'nosuch'"),
    (["--grid", "reward.alpha_s="], "empty grid"),
    (["--search", "reward.alpha_s=2:1"], "bad range"),
    (["--grid", "reward.alpha_s=0,1", "--backend", "ray", "--ray-address", "127.0.0.1:PORT"], "cannot reach it"),
])
def test_bad_input_exits_2_with_one_paragraph(tmp_path, args, says):
    args = [a.replace("PORT", str(_free_port())) for a in args]
    p = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "sweep", "--stages", "scene1", "--timesteps", "512",
                        "--runs-dir", str(tmp_path), *args], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2, p.stderr
    err = "\n".join(ln for ln in p.stderr.splitlines() if not ln.startswith("pybullet build time"))
    assert err.startswith("error: ") and says in err and "\n" not in err.strip(), err
    assert not (tmp_path / "sweeps").exists()


def test_a_named_study_refuses_other_settings(grid_run):
    tmp, out = grid_run
    p = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "sweep", *TINY[:4], "1024", *TINY[5:], *GRID,
                        "--runs-dir", str(tmp / "runs"), "--study", out["study"]],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and "timesteps 512 → 1024" in p.stderr, p.stderr


# ----------------------------------------------- the driver with a stand-in trial
def fake_trial(job):
    """A trial in no time: success and slip both fall as α rises (a trade-off); fails where a flag file says."""
    out = Path(job["out"])
    out.mkdir(parents=True)
    if (out.parent / f"fail-seed{job['seed']}").exists():
        raise RuntimeError("injected failure")
    a = job["params"]["reward.alpha_s"]
    m = {"success_rate": 1.0 - a / 4 + 0.01 * job["seed"], "slip_rate_measured": 0.01 * (2 - a),
         "slip_angle_measured_deg": a, "path_length_m": 10.0, "max_pitch_deg": 5.0, "max_roll_deg": 2.0}
    return {"metrics": m, "timesteps": 1, "train_s": 0.0, "eval_s": 0.0, "worker_s": 0.0}


def _spec(tmp, **kw):
    base = dict(stages=["scene1"], timesteps=1, search={"reward.alpha_s": Range(0.0, 2.0)},
                kinds={"reward.alpha_s": "env"}, trials=3, seeds=2, runs_dir=str(tmp), study="s", jobs=2, n_envs=1)
    base.update(kw)
    return SweepSpec(**base)


@pytest.mark.parametrize("objective", ["success", "both"])
def test_a_search_runs_every_seed_of_each_point_and_retries_only_the_failed(tmp_path, objective):
    spec = _spec(tmp_path, objective=objective, jobs=1)  # one at a time: seed 0 of a point runs before seed 1
    flag = spec.study_dir() / "fail-seed1"
    flag.parent.mkdir(parents=True)
    flag.touch()
    first = run_sweep(spec, trial_fn=fake_trial)
    # the first failure comes after a success, so the sweep goes on: every point's seed 1 failed
    assert first["run"]["ran"] == 3 and first["run"]["failed"] == 3
    assert sorted(t["seed"] for t in first["trials"]) == [0, 0, 0]
    flag.unlink()
    second = run_sweep(spec, trial_fn=fake_trial)
    assert second["run"]["ran"] == 3 and second["run"]["failed"] == 0 and second["run"]["new_points"] == 0
    assert [g["seeds"] for g in summarize(second["trials"])] == [[0, 1]] * 3
    more = run_sweep(_spec(tmp_path, objective=objective, seeds=3), trial_fn=fake_trial)
    assert more["run"]["ran"] == 3 and len(more["trials"]) == 9  # one more seed per point
    assert run_sweep(_spec(tmp_path, objective=objective, seeds=3), trial_fn=fake_trial)["run"]["ran"] == 0


def test_a_broken_setup_stops_after_its_first_failure(tmp_path):
    spec = _spec(tmp_path, search={}, grid={"reward.alpha_s": [0.0, 0.5, 1.0, 2.0]}, seeds=1, jobs=1)
    flag = spec.study_dir() / "fail-seed0"
    flag.parent.mkdir(parents=True)
    flag.touch()
    res = run_sweep(spec, trial_fn=fake_trial)
    assert (res["run"]["ran"], res["run"]["failed"]) == (0, 1)
    flag.unlink()
    res = run_sweep(spec, trial_fn=fake_trial)
    assert res["run"]["ran"] == 4 and len(res["trials"]) == 4
    assert res["pareto"] == sorted(t["number"] for t in res["trials"])  # every α trades success for slip


def test_pareto_front():
    rows = [{"number": 0, "success_rate": 0.9, "slip_rate_measured": 0.02},
            {"number": 1, "success_rate": 0.8, "slip_rate_measured": 0.01},
            {"number": 2, "success_rate": 0.7, "slip_rate_measured": 0.03},  # dominated by both
            {"number": 3, "success_rate": 0.9, "slip_rate_measured": 0.02}]  # ties with 0: both kept
    assert pareto_front(rows) == [0, 1, 3]


def test_a_sweep_stops_on_ctrl_c_and_kill_even_when_started_with_ctrl_c_ignored():
    from lunar_demo.agents.sweep import _restore_signals, _take_signals

    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as for `cmd &` in a non-interactive shell
    try:
        stopped: list[str] = []
        handlers = _take_signals(stopped)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        assert stopped == ["SIGTERM"]
        _restore_signals(handlers)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)


def test_a_ctrl_c_between_asking_for_a_trial_and_submitting_it_marks_that_trial_failed(tmp_path, monkeypatch):
    """Session 14's CI: under load a Ctrl-C landed while a new trial's attributes were being written,
    before the driver had recorded it, and the trial stayed RUNNING."""
    import lunar_demo.agents.sweep as sweep_mod

    real = sweep_mod.make_job
    calls = []

    def interrupted_on_the_second(spec, number, params, seed):
        calls.append(number)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as Ctrl-C does, between study.ask() and the pool's submit
        return real(spec, number, params, seed)

    monkeypatch.setattr(sweep_mod, "make_job", interrupted_on_the_second)
    spec = _spec(tmp_path, search={}, grid={"reward.alpha_s": [0.0, 1.0]}, seeds=1, jobs=1)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, trial_fn=fake_trial)
    states = [t.state.name for t in optuna.load_study(study_name="s", storage=spec.storage).trials]
    assert sorted(states) == ["COMPLETE", "FAIL"]
    monkeypatch.setattr(sweep_mod, "make_job", real)
    assert run_sweep(spec, trial_fn=fake_trial)["run"]["ran"] == 1  # only the interrupted point runs again
