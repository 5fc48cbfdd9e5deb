"""One import root: the package installs as lunar_demo.* (no top-level app/agents/curricula/
assets), lunar_env imports nothing above it, and what was saved before the rename still loads."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "lunar_demo.app.cli"]


def test_generic_top_level_names_are_not_importable_from_outside_the_repo(tmp_path):
    code = ("import importlib.util as u, lunar_demo.app.cli, lunar_env\n"
            "print([n for n in ('app', 'agents', 'curricula', 'assets') if u.find_spec(n) is not None])")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_lunar_env_imports_nothing_above_it():
    bad = re.compile(r"^\s*(from|import)\s+(lunar_demo|app|agents|curricula)\b", re.M)
    hits = [f"{p.relative_to(ROOT)}: {m.group(0).strip()}" for p in (ROOT / "lunar_env").rglob("*.py")
            for m in bad.finditer(p.read_text(encoding="utf-8"))]
    assert hits == []


def test_a_run_checkpointed_before_the_rename_resumes(tmp_path):
    """Its model.zip pickles agents.algos / agents.networks; they are mapped, not retrained."""
    run = tmp_path / "run"
    shutil.copytree(ROOT / "tests" / "data" / "run_before_rename", run)
    r = subprocess.run([*CLI, "train", "--resume", str(run)], capture_output=True, text=True, cwd=tmp_path,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (run / "policy.pt").exists() and "1024 steps" in r.stderr
    # The old names were only borrowed for the load.
    code = ("import sys; from lunar_demo.agents.store import old_module_paths\n"
            "with old_module_paths(): assert sys.modules['agents.algos'].__name__ == 'lunar_demo.agents.algos'\n"
            "print('agents' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "False", r.stderr
