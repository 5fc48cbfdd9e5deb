"""Quick fine-tune: the driving agent trained on for N minutes under the lab's settings.

"Fine-tune the current agent for N minutes" (Train tab) becomes ``train --init <agent>``
on the current stage with the pending reward settings, in the lab's training child
process (:class:`app.trainer.TrainingManager`), with a step budget of minutes × the
training rate this lab measured (or serve-bench's figure). The result is a new agent in
the runs folder, named ``<agent>-ft-alpha<α_s>-<n>``. When it is done the parent and the
fine-tuned agent drive the same fixed seeds (:data:`EVAL_SEEDS`) in the background with
:func:`agents.evaluate.run_episode` and the before/after card compares them.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path
from typing import Any, Optional

from .trainer import MAX_TIMESTEPS, MIN_TIMESTEPS

log = logging.getLogger("lunar_demo.serve")

#: The before/after card's tasks: fixed reset seeds, the same for parent and child.
EVAL_SEEDS = (9001, 9002, 9003)
MAX_MINUTES = 120.0


def budget(minutes: float, rate: float) -> int:
    """Training steps for ``minutes`` at ``rate`` steps/s, within the trainer's limits."""
    return int(min(max(round(minutes * 60.0 * rate), MIN_TIMESTEPS), MAX_TIMESTEPS))


def whole_rollouts(steps: int, info: dict[str, Any], n_envs: Optional[int]) -> int:
    """``steps`` rounded up to whole rollouts of the parent's recipe (``agent.json``'s
    preset: PPO n_steps, DQN train_freq, per env), as ``agents.train.planned_timesteps`` rounds."""
    p = info.get("preset", {})
    per_env = int(p.get("n_steps" if info.get("algo", "ppo") == "ppo" else "train_freq", 1) or 1)
    unit = max(1, per_env * int(n_envs or p.get("n_envs") or 1))
    return int(min(-(-steps // unit) * unit, MAX_TIMESTEPS))


def duration(seconds: float) -> str:
    """``95`` → "1 min 35 s"; ``4000`` → "1 h 07 min"."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def eta(steps: int, rate: float, source: str, startup_s: float = 0.0) -> str:
    """"≈ 4 min 10 s (20,000 steps at 80 steps/s, <source>)", plus the start-up when given."""
    start = f" + {duration(startup_s)} to start" if startup_s > 0 else ""
    return f"≈ {duration(steps / max(rate, 1e-9) + startup_s)} ({steps:,} steps at {rate:.0f} steps/s, {source}{start})"


def run_name(runs_dir: Path, parent: str, alpha_s: float) -> str:
    """``<agent>-ft-alpha<α_s>-<n>``: the parent's folder name, the α_s it is tuned under, the first free n."""
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", parent).strip("._-")[:48] or "agent"
    stem = f"{base}-ft-alpha{alpha_s:g}"
    n = 1
    while (Path(runs_dir) / f"{stem}-{n}").exists():
        n += 1
    return f"{stem}-{n}"


def check_minutes(minutes: Any) -> Optional[str]:
    """Why ``minutes`` is not a fine-tune length (None when it is)."""
    try:
        m = float(minutes)
    except (TypeError, ValueError):
        return f"minutes must be a number, got {minutes!r}"
    if not math.isfinite(m) or not 0 < m <= MAX_MINUTES:
        return f"fine-tune minutes must be above 0 and at most {MAX_MINUTES:g}, got {minutes}"
    return None


def evaluate_pair(parent: Path, child: Path, cfg, heightmap=None, seeds=EVAL_SEEDS) -> dict[str, Any]:
    """Parent and child on the same seeds, one env (so the same maps and tasks): aggregates per agent."""
    from lunar_demo.agents.evaluate import make_agent, run_episode
    from lunar_demo.agents.metrics import aggregate
    from lunar_env.env import LunarRoverEnv

    env = LunarRoverEnv(config=cfg, heightmap=heightmap)
    try:
        out = {}
        for key, folder in (("parent", parent), ("child", child)):
            agent = make_agent(str(folder), env, seed=0)
            recs = [run_episode(env, agent, int(s), None) for s in seeds]
            out[key] = {**aggregate(recs), "terminations": [r["termination"] for r in recs]}
        return out
    finally:
        env.close()


class FineTune:
    """One fine-tune: its run, its parent and (when done) the before/after evaluation."""

    def __init__(self, run: str, parent: str, parent_folder: Path, child_folder: Path, cfg, heightmap, steps: int,
                 eta_text: str, stage: str) -> None:
        self.run, self.parent, self.parent_folder, self.child_folder = run, parent, parent_folder, child_folder
        self.cfg, self.heightmap, self.steps, self.eta_text, self.stage = cfg, heightmap, steps, eta_text, stage
        self.state = "training"  # training | evaluating | done | error
        self.result: Optional[dict[str, Any]] = None
        self.error = ""

    def evaluate(self) -> None:
        """Run the before/after evaluation (a job thread)."""
        self.state = "evaluating"
        try:
            self.result = evaluate_pair(self.parent_folder, self.child_folder, self.cfg, self.heightmap)
            self.state = "done"
        except Exception as exc:  # noqa: BLE001 - the card says what went wrong; the lab runs on
            log.exception("fine-tune evaluation failed")
            self.error, self.state = f"{type(exc).__name__}: {exc}", "error"
