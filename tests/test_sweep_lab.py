"""The lab's sweeps without a browser (app/sweep_lab.py): trial agents by label in the
catalog, listing a study and its trials, the trade-off plot, loading a trial's agent into
the rover or as B, the page sweep's input checks and ETA; and the Compare card's paper
figures only beside the stages they describe (app/compare_card.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import optuna
import pytest

from lunar_demo.agents.store import shipped_agents_dir
from lunar_demo.app.compare_card import compare_markdown, paper_figures
from lunar_demo.app.sweep_lab import SweepProcess, parse_values, trial_agents, trial_label

METRICS = {"success_rate": 0.5, "slip_rate_measured": 0.02, "slip_angle_measured_deg": 1.5, "path_length_m": 21.0,
           "max_pitch_deg": 6.0, "max_roll_deg": 4.0}


def make_study(runs: Path, name: str = "s") -> None:
    """A study as ``lunar-demo sweep`` leaves it (agents.study's attributes): two finished
    trials whose run folders hold an agent (a shipped one's files), and one still running."""
    storage = f"sqlite:///{runs / 'sweeps.db'}"
    study = optuna.create_study(storage=storage, study_name=name, directions=["maximize", "minimize"])
    study.set_user_attr("sweep", {"grid": {"reward.alpha_s": [0.0, 1.0, 0.5]}})
    dist = optuna.distributions.CategoricalDistribution([0.0, 1.0, 0.5])
    for number, alpha in enumerate((0.0, 1.0)):
        folder = runs / "sweeps" / name / f"trial-{number:04d}"
        shutil.copytree(shipped_agents_dir() / "ppo_scene1", folder)
        m = {**METRICS, "success_rate": 0.4 + 0.5 * alpha, "slip_rate_measured": 0.01 + 0.02 * alpha}
        study.add_trial(optuna.trial.create_trial(
            params={"reward.alpha_s": alpha}, distributions={"reward.alpha_s": dist},
            values=[m["success_rate"], m["slip_rate_measured"]],
            user_attrs={"seed": 0, "metrics": m, "run": str(folder), "wall_s": 5.0}))
    study.enqueue_trial({"reward.alpha_s": 0.5})


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from lunar_demo.app.session import LabSession

    runs = tmp_path_factory.mktemp("sweep-lab-runs")
    make_study(runs)
    s = LabSession(stage="scene1", agent="astar", mode="kinematic", small=True, runs_dir=runs)
    yield s
    s.close()


def test_trial_agents_are_listed_by_label(session):
    found = trial_agents(session.runs_dir)
    assert list(found) == [trial_label("s", 0), trial_label("s", 1)] == ["sweep: s #0", "sweep: s #1"]
    assert found["sweep: s #1"] == ("folder", session.runs_dir / "sweeps" / "s" / "trial-0001")
    session.refresh_agents()
    assert "sweep: s #0" in session.agent_options()
    agent = session.catalog.build("sweep: s #0")  # a real policy, loaded through the catalog
    assert agent.act is not None


def test_the_sweeps_view_lists_the_study_plots_it_and_loads_a_trial(session):
    lab = session.sweeps
    lab.poll()
    assert lab.study_options() == ["s"] and lab.selected == "s"
    assert [r["state"] for r in lab.rows] == ["COMPLETE", "COMPLETE", "WAITING"]
    opts = lab.trial_options()
    assert opts == ["#0 alpha_s=0 seed 0: success 40 %", "#1 alpha_s=1 seed 0: success 90 %"]
    assert lab.image is not None and lab.image.ndim == 3 and lab.image.shape[2] == 3  # the trade-off plot
    text = lab.status_text()
    assert "| **s** | reward.alpha\\_s | 2 / 0 / 0 |" in text and "| 1 | alpha\\_s = 1 | 0 | complete | 90 % |" in text
    assert "sweep: s #1: loading" in lab.use_trial(opts[1], as_b=False)
    assert "B = sweep: s #0" in lab.use_trial(opts[0], as_b=True)
    assert session.ab.label == "sweep: s #0"
    session.stop_ab()
    assert "pick a finished trial" in lab.use_trial("(no finished trial)", as_b=False)
    assert "unknown study" in lab.select("nope")


def test_a_page_sweep_checks_its_input():
    assert parse_values("0, 0.5 1") == [0.0, 0.5, 1.0]
    for bad, why in (("", "give the"), ("a, b", "must be numbers"), ("0, 0", "repeat"), ("99", "outside"),
                     ("0 1 2 3 4 5 6", "at most")):
        with pytest.raises(ValueError, match=why):
            parse_values(bad)


def test_a_page_sweep_refuses_bad_input_and_estimates_its_time(session):
    lab = session.sweeps
    assert "512" in lab.start("0, 1", 10, 2)  # below the least budget
    assert "evaluates" in lab.start("0, 1", 512, 1)
    assert "must be numbers" in lab.start("zero", 512, 2)
    assert not lab.process.running
    p = SweepProcess(session.runs_dir)
    p.total, p.prior_s, p.started = 4, 10.0, __import__("time").monotonic()
    assert p.eta(0)[0] == pytest.approx(40.0, abs=1.0) and "budget" in p.eta(0)[1]
    p.started -= 30.0
    assert p.eta(2)[0] == pytest.approx(30.0, abs=1.0)  # 15 s a trial so far, 2 left
    assert "no sweep is running" in p.stop()


def test_compare_puts_the_paper_beside_only_what_it_measures():
    assert paper_figures("scene1")["table"] == "Table 3" and list(paper_figures("scene1")["agents"]) == ["ppo"]
    assert paper_figures("test2")["table"] == "Table 5"
    assert paper_figures("scene1-small") == {} and paper_figures("hazards") == {} and paper_figures("dem") == {}
    rec = {"label": "x", "termination": "goal", "path_length_all_m": 20.0, "slip_rate_measured": 0.01}
    small = {"agents": {"ppo": rec}, "paper": paper_figures("scene1-small"), "stage": "scene1 (small)",
             "mode": "physics"}
    text = compare_markdown(small, "idle")
    assert "the paper has no figure for this stage" in text.lower() and "845.78" not in text
    full = {**small, "paper": paper_figures("scene1"), "stage": "scene1"}
    text = compare_markdown(full, "idle")
    assert "goal [99.5 % success]" in text and "20.0 [21.35]" in text and "Table 3" in text and "845.78" not in text
    test = {**small, "paper": paper_figures("test1"), "stage": "test1"}
    assert "20.0 [845.78]" in compare_markdown(test, "idle")
