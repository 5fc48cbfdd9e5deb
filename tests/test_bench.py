"""``lunar-demo bench --json``: the SPEC's fields, every part timed, for each mode."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_json_contract():
    p = subprocess.run(
        [sys.executable, "-m", "lunar_demo.app.cli", "bench", "--stages", "scene1", "--small", "--steps", "30", "--json"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    modes = {r["mode"] for r in rep["results"]}
    assert modes == {"physics", "kinematic"}
    for r in rep["results"]:
        assert r["steps_per_s"] > 0 and r["rss_mb"] > 0
        assert set(r["ms_per_step"]) == {"physics", "lidar", "depth", "reward", "other"}
        assert r["ms_per_step"]["depth"] > 0  # the camera was really traced
    assert {v["mode"] for v in rep["subproc"]} == {"physics", "kinematic"}


def test_bench_rejects_unknown_stage():
    p = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "bench", "--stages", "moon9"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and "moon9" in p.stderr and "scene1" in p.stderr


def test_bench_train_measures_a_recipe_with_its_updates():
    p = subprocess.run(
        [sys.executable, "-m", "lunar_demo.app.cli", "bench", "--train", "--stages", "scene1", "--small", "--modes", "kinematic",
         "--steps", "256", "--hp", "n_steps=64", "--hp", "ent_coef=0", "--json"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )
    assert p.returncode == 0, p.stderr
    (row,) = json.loads(p.stdout)["train"]
    assert row["timesteps"] >= 256 and row["steps_per_s"] > 0 and row["n_envs"] == 2
    assert row["hyper"] == {"n_steps": 64, "ent_coef": 0.0} and row["mode"] == "kinematic"
    bad = subprocess.run([sys.executable, "-m", "lunar_demo.app.cli", "bench", "--train", "--stages", "scene1", "--hp", "nope=1"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and "nope" in bad.stderr and "Traceback" not in bad.stderr
