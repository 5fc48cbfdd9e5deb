"""The lab's slow work, off the playback thread: compare, save, fine-tune (train).

- :meth:`Jobs.compare` drives PPO, DQN and A* from the current episode's start and goal
  on a job thread, in its own env (the playback captures the task for it);
- :meth:`Jobs.save_agent` copies a trained policy into ``<runs>/agents/<name>``;
- :meth:`Jobs.train` trains beside the server in a child process
  (:class:`app.trainer.TrainingManager`), from scratch or on from the lab's settings;
- :meth:`Jobs.fine_tune` trains the driving agent on for N minutes (``--init``) and then
  evaluates parent and child on the same seeds (:mod:`app.finetune`).
"""

from __future__ import annotations

import json
import logging
import re
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Optional

from .bulletin import Bulletin
from .catalog import ASTAR, AgentCatalog

log = logging.getLogger("lunar_demo.serve")

SAVE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,39}$")
_NAMES = {"ppo": "PPO", "dqn": "DQN", "astar": "A*"}


class Jobs:
    """Comparison, saving and training for one lab.

    Args:
        runs_dir: where training runs and saved agents go.
        catalog: the lab's agents (what compare drives, what save copies, what training adds).
        bulletin: counters and messages.
        trainer: a TrainingManager (made on demand when None).
    """

    def __init__(self, runs_dir: Path, catalog: AgentCatalog, bulletin: Bulletin, trainer: Any = None) -> None:
        self.runs_dir = Path(runs_dir)
        self.catalog = catalog
        self.bulletin = bulletin
        self.compare_result: Optional[dict[str, Any]] = None
        self.compare_state = "idle"
        self.finetune = None  # the last fine-tune (app.finetune.FineTune), or None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lab-jobs")
        self.trainer = None
        if trainer is not None:
            self._attach(trainer)

    def close(self) -> None:
        if self.trainer is not None:
            self.trainer.shutdown()
        self._pool.shutdown(wait=False, cancel_futures=True)

    # ================================================================ training
    def _attach(self, trainer) -> None:
        self.trainer = trainer
        self.catalog.trainer = trainer
        if trainer.on_change is None:
            trainer.on_change = self._training_changed

    def ensure_trainer(self):
        """The training manager (made on first use)."""
        if self.trainer is None:
            from .trainer import TrainingManager

            self._attach(TrainingManager(self.runs_dir))
        elif self.trainer.on_change is None:
            self.trainer.on_change = self._training_changed
        return self.trainer

    def _training_changed(self, status) -> None:
        """TrainingManager listener (its watcher thread): bump versions, refresh agents at the end."""
        self.bulletin.versions.training += 1
        if status.state not in ("done", "stopped", "error"):
            return
        self.catalog.refresh()
        ft = self.finetune
        if ft is not None and ft.run == status.run and ft.state == "training":
            if status.state == "error":
                ft.state, ft.error = "error", status.error
            else:
                self._pool.submit(self._evaluate_finetune, ft)
        if status.state == "error":
            self.bulletin.say(f"training {status.run} crashed: {status.error} (the lab keeps running; see the log)",
                              "error")
        else:
            self.bulletin.say(f"training {status.run}: {status.message}")
        self.catalog.training_finished(status.run)

    def train(self, algo: str, preset: str, timesteps: int, stages: list[str], note: str, small: bool,
              overrides: dict[str, Any], seed: int, n_envs: Optional[int] = None) -> str:
        """Start training beside the server (a child process, kinematic mode); returns the message."""
        from .finetune import eta

        tr = self.ensure_trainer()
        try:
            run = tr.start(algo, preset, int(timesteps), stages, mode="kinematic", small=small,
                           overrides=overrides, seed=seed, n_envs=n_envs)
        except ValueError as exc:
            return self.bulletin.say(str(exc), "warn")
        return self.bulletin.say(f"training {run}: {algo} ({preset}) for {int(timesteps):,} steps on "
                                 f"{', '.join(stages)}, kinematic mode, in a separate process{note}; ETA "
                                 f"{eta(int(timesteps), *tr.measured_rate(), tr.startup_s)}; the rover keeps its agent")

    def fine_tune(self, label: str, minutes: float, stage: str, small: bool, overrides: dict[str, Any], cfg,
                  heightmap, seed: int, n_envs: Optional[int] = None) -> str:
        """Train the agent of ``label`` on for ``minutes`` on ``stage`` under ``overrides``
        (``train --init``), as a new agent; then the before/after card on ``cfg``."""
        from . import finetune as ft

        say = self.bulletin.say
        why = ft.check_minutes(minutes)
        if why:
            return say(why, "warn")
        kind, folder = self.catalog.entry(label)
        if kind not in ("folder", "live"):
            return say(f"fine-tune needs a trained policy driving ({label} is not one): pick a PPO or DQN agent "
                       "in the Run tab first", "warn")
        from .catalog import agent_info

        info = agent_info(folder)
        tr = self.ensure_trainer()
        rate, source = tr.measured_rate()
        # Whole rollouts of the parent's recipe (SB3 never stops inside one), so the ETA is the run's.
        steps = ft.whole_rollouts(ft.budget(float(minutes), rate), info, n_envs)
        name = ft.run_name(self.runs_dir, Path(folder).name if kind == "folder" else "live", cfg.reward.alpha_s)
        try:
            run = tr.start(info.get("algo", "ppo"), info.get("preset_name") or "fast", steps, [stage],
                           mode="kinematic", small=small, overrides=overrides, seed=seed, n_envs=n_envs,
                           network=info.get("network"), init=str(folder), parent=label, name=name)
        except ValueError as exc:
            return say(str(exc), "warn")
        eta_text = ft.eta(steps, rate, source, tr.startup_s)
        self.finetune = ft.FineTune(run, label, Path(folder), tr.run_folder(run), cfg, heightmap, steps, eta_text,
                                    stage)
        self.bulletin.versions.training += 1
        return say(f"fine-tuning {label} as '{run}' on {stage} for {float(minutes):g} min: ETA {eta_text}; then "
                   f"both drive seeds {', '.join(map(str, ft.EVAL_SEEDS))} for the before/after card")

    def _evaluate_finetune(self, ft) -> None:
        if not (ft.child_folder / "agent.json").is_file():
            ft.state, ft.error = "error", f"{ft.run} saved no agent"
        else:
            self.bulletin.say(f"fine-tune {ft.run}: parent and fine-tuned agent drive the same seeds…")
            ft.evaluate()
            if ft.state == "done":
                self.bulletin.say(f"fine-tune {ft.run}: the before/after card is ready (Train tab)")
            else:
                self.bulletin.say(f"fine-tune {ft.run}: the evaluation failed: {ft.error}", "error")
        self.bulletin.versions.training += 1

    def latest_trained(self, refresh: bool = True) -> Optional[str]:
        """The label of this server's newest trained agent: the last finished run, else the running run's live policy."""
        tr = self.trainer
        if tr is None:
            return None
        if refresh:
            self.catalog.refresh()
        for run in reversed(tr.finished_runs):
            if f"trained: {run}" in self.catalog:
                return f"trained: {run}"
        live = f"training: {tr.status.run} (live)"
        return live if tr.status.active and live in self.catalog else None

    def stop_training(self) -> str:
        if self.trainer is None:
            return "no training is running"
        return self.bulletin.say(self.trainer.stop())

    # ================================================================ saving
    def save_agent(self, name: str, current: str) -> str:
        """Copy the driving policy (or the last trained one) into ``<runs>/agents/<name>``."""
        name = str(name).strip()
        say = self.bulletin.say
        if not SAVE_NAME.match(name):
            return say("a name is 1-40 letters, digits, '-' or '_', starting with a letter or digit", "warn")
        dest = self.runs_dir / "agents" / name
        if dest.exists():
            return say(f"an agent named '{name}' already exists; choose another name", "warn")
        src: Optional[Path] = None
        kind, folder = self.catalog.entry(current)
        if kind in ("folder", "live") and not current.startswith(("shipped: ", "saved: ")):
            src = Path(folder)
        elif self.trainer is not None and self.trainer.finished_runs:
            src = self.trainer.run_folder(self.trainer.finished_runs[-1])
        if src is None or not (src / "agent.json").is_file():
            return say("nothing to save yet: train an agent first (Train tab)", "warn")
        self._pool.submit(self._copy, src, dest, name)
        return f"saving '{name}'…"

    def _copy(self, src: Path, dest: Path, name: str) -> None:
        """Write the copy in a hidden folder and rename it into place (never half an agent)."""
        from lunar_demo.agents.store import atomic_write_text

        try:
            tmp = dest.with_name(f".{name}.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            shutil.copy2(src / "policy.pt", tmp / "policy.pt")
            info = json.loads((src / "agent.json").read_text())
            info["saved_as"] = name
            info["saved_from"] = src.name if src.name != "live" else f"{src.parent.name}/live"
            atomic_write_text(tmp / "agent.json", json.dumps(info, indent=2) + "\n")
            tmp.rename(dest)
            self.catalog.refresh()
            self.bulletin.say(f"saved agent '{name}' (from {info['saved_from']}); pick it as 'saved: {name}'")
        except Exception as exc:  # noqa: BLE001
            log.exception("save failed")
            self.bulletin.say(f"saving '{name}' failed: {exc}", "error")

    # ================================================================ compare
    def start_compare(self) -> bool:
        """Mark a comparison as running; False when one already is."""
        if self.compare_state == "running":
            return False
        self.compare_state = "running"
        self.bulletin.versions.compare += 1
        return True

    def compare(self, task: dict[str, Any], stage_label: str, current: str) -> None:
        """Queue a comparison of this task (called with the playback's capture)."""
        self._pool.submit(self._run_compare, task, stage_label, current)

    def _run_compare(self, task: dict[str, Any], stage_label: str, current: str) -> None:
        from lunar_demo.agents.evaluate import run_episode
        from lunar_demo.agents.metrics import aggregate
        from lunar_env.env import LunarRoverEnv

        from .compare_card import paper_figures

        out: dict[str, Any] = {"agents": {}, "paths": {}, "planned": None, "missing": {},
                               "paper": paper_figures(task["cfg"].name),
                               "stage": stage_label, "start": task["start"], "goal": task["goal"],
                               "episode": task.get("episode"),
                               "mode": task["cfg"].mode}
        env = None
        try:
            env = LunarRoverEnv(config=task["cfg"], heightmap=task["hm"])
            for key in ("ppo", "dqn", "astar"):
                got = self._compare_agent(key, env, current)
                if isinstance(got, str):
                    out["missing"][key] = got
                    continue
                label, agent = got
                self.bulletin.say(f"compare: {_NAMES[key]} ({label}) driving…")
                rec = run_episode(env, agent, task["seed"], None,
                                  options={"start": task["start"], "goal": task["goal"]}, record_path=True)
                out["agents"][key] = {"label": label, **aggregate([rec]), "termination": rec["termination"]}
                out["paths"][key] = rec["path"]
                if key == "astar" and "planned_path" in rec:
                    out["planned"] = rec["planned_path"]
            self.compare_result = out
            done = ", ".join(f"{_NAMES[k]} {v['termination']}" for k, v in out["agents"].items())
            self.bulletin.say(f"compare done: {done}")
        except Exception as exc:  # noqa: BLE001
            log.exception("compare failed")
            self.bulletin.say(f"compare failed: {exc}", "error")
        finally:
            if env is not None:
                env.close()
            self.compare_state = "idle"
            self.bulletin.versions.compare += 1

    def _compare_agent(self, key: str, env, current: str):
        """(label, agent) to compare for ``key``, or why there is none."""
        if key == "astar":
            return ASTAR, self.catalog.build(ASTAR)
        label, folder = self.catalog.pick_policy(key, current, env.cfg.name)
        if folder is None:
            return f"no {key.upper()} agent yet: train one (Train tab, algorithm {key})"
        from lunar_demo.agents.evaluate import load_for_env

        return label, load_for_env(folder, env)
