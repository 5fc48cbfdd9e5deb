"""The curriculum callback (paper §4.5): logs each training episode, promotes to the next
stage on success or on the stage's share of the budget, checkpoints, reports progress
and stops when asked."""

from __future__ import annotations

import csv
import dataclasses
import math
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from lunar_demo.curricula import load_stage

from .checkpoint import write_checkpoint
from .metrics import EPISODE_KEYS, EpisodeStats
from .store import LIVE, atomic_write_text, save_policy
from .train_spec import TrainSpec, TrainState
from .vec_env import vec_normalize


def _stage_budget(spec: TrainSpec, index: int) -> int:
    """Timesteps a stage may use before it is promoted on budget (an equal share)."""
    return int(math.ceil(spec.timesteps / len(spec.stages)))

class CurriculumCallback(BaseCallback):
    """Episode log, promotion, checkpoints, progress reports and stopping."""

    def __init__(self, spec: TrainSpec, state: TrainState, out: Path, model_meta: dict[str, Any],
                 progress: Optional[Callable[[dict[str, Any]], None]], stop: Optional[threading.Event],
                 preset_cfg) -> None:
        super().__init__()
        self.spec, self.state, self.out = spec, state, out
        self.meta = model_meta
        self.progress_fn, self.stop = progress, stop
        self.preset_cfg = preset_cfg
        self.window: list[bool] = []
        self.stats: list[EpisodeStats] = []
        self.t_last_report = 0.0
        self.t_start = time.perf_counter()
        self.steps_at_start = 0
        self.last_ckpt = state.timesteps
        self.t_last_ckpt = time.monotonic()
        self.last_snapshot = state.timesteps
        self.total = spec.timesteps  # the steps the run will end at (set by train(): whole rollouts)
        self.recent: list[dict[str, Any]] = []
        self._norm = None  # the VecNormalize wrapper, if any (set at training start)
        csv_path = out / "episodes.csv"
        new = not csv_path.exists()
        self._csv_file = open(csv_path, "a", newline="")
        self._csv = csv.writer(self._csv_file)
        if new:
            self._csv.writerow(["timesteps", "stage", *EPISODE_KEYS])

    # -- SB3 hooks
    def _on_training_start(self) -> None:
        self.stats = [EpisodeStats() for _ in range(self.training_env.num_envs)]
        self._norm = vec_normalize(self.training_env)  # looked up once, not every step
        self.steps_at_start = self.model.num_timesteps
        self.t_start = time.perf_counter()

    def _on_step(self) -> bool:
        infos, dones, rewards = self.locals["infos"], self.locals["dones"], self.locals["rewards"]
        if self._norm is not None:  # log the env's rewards, not the learner's scaled ones
            rewards = self._norm.get_original_reward()
        self.state.timesteps = int(self.model.num_timesteps)
        stage = self.spec.stages[self.state.stage_index]
        for i, (info, done) in enumerate(zip(infos, dones)):
            if "position" not in info:
                continue
            # the env's own reward: the training-only shaping (agents/aux_hazard.py) taken out
            self.stats[i].add(info, float(rewards[i]) - float(info.get("shaping", 0.0)))
            if done:
                final = info  # SB3 puts the last step's info here (terminal obs aside)
                rec = self.stats[i].finish(final)
                self.stats[i].start(None)
                self._log_episode(stage, rec)
        if self._should_promote():
            self._promote()
        if (self.state.timesteps - self.last_ckpt >= self.spec.checkpoint_every
                or time.monotonic() - self.t_last_ckpt >= self.spec.checkpoint_every_s):
            self.save_checkpoint()
        if self.spec.snapshot_every and self.state.timesteps - self.last_snapshot >= self.spec.snapshot_every:
            self.last_snapshot = self.state.timesteps
            self.save_policy_snapshot(self.out / LIVE, stage)
        now = time.perf_counter()
        if self.progress_fn and now - self.t_last_report > 0.5:
            self.t_last_report = now
            self.progress_fn(self.report())
        if self.stop is not None and self.stop.is_set():
            return False
        return True

    def _on_rollout_end(self) -> None:
        if getattr(self.preset_cfg, "ent_anneal", False):
            # Linear decay of the entropy bonus to 0 at the run's last step (PPO reads
            # ``ent_coef`` at each update).
            left = max(0.0, 1.0 - self.state.timesteps / max(1, self.spec.timesteps))
            self.model.ent_coef = float(self.preset_cfg.ent_coef) * left
            self.logger.record("train/ent_coef", self.model.ent_coef)

    def _on_training_end(self) -> None:
        self._csv_file.flush()

    # -- internals
    def _log_episode(self, stage: str, rec: dict[str, Any]) -> None:
        self.state.episodes += 1
        self.window.append(rec["success"])
        self.window = self.window[-self.spec.window:]
        self._csv.writerow([self.state.timesteps, stage, *[rec[k] for k in EPISODE_KEYS]])
        rec = {**rec, "stage": stage, "timesteps": self.state.timesteps}
        self.recent.append(rec)
        self.recent = self.recent[-500:]
        self.logger.record_mean("curriculum/success_rate", float(rec["success"]))
        self.logger.record_mean("curriculum/slip_rate_model", rec["slip_rate_model"])
        self.logger.record_mean("curriculum/path_length_m", rec["path_length_m"])
        self.logger.record("curriculum/stage_index", self.state.stage_index)

    def success_rate(self) -> float:
        return float(np.mean(self.window)) if self.window else 0.0

    def _should_promote(self) -> bool:
        if self.state.stage_index >= len(self.spec.stages) - 1:
            return False
        on_success = len(self.window) >= self.spec.window and self.success_rate() >= self.spec.promote_at
        on_budget = self.state.timesteps - self.state.stage_start >= _stage_budget(self.spec, self.state.stage_index)
        if on_success or on_budget:
            self._reason = "success" if on_success else "budget"
            return True
        return False

    def _promote(self) -> None:
        old = self.spec.stages[self.state.stage_index]
        self.save_policy_snapshot(self.out / f"after_{old}", old)
        self.state.promotions.append({
            "from": old, "to": self.spec.stages[self.state.stage_index + 1], "timesteps": self.state.timesteps,
            "success_rate": self.success_rate(), "reason": self._reason,
        })
        self.state.stage_index += 1
        self.state.stage_start = self.state.timesteps
        new = self.spec.stages[self.state.stage_index]
        ov = {"new_map_every": self.spec.new_map_every, **self.spec.overrides}
        cfg = dataclasses.replace(load_stage(new, small=self.spec.small, overrides=ov), mode=self.spec.mode)
        self.training_env.env_method("configure", cfg, new_map=True)
        self.window = []
        if self.progress_fn:
            self.progress_fn({**self.report(), "event": f"promoted {old} → {new} ({self._reason})"})

    def save_policy_snapshot(self, folder: Path, stage: str) -> None:
        """The policy now, as a saved agent in ``folder``, with the run's ``config.yaml``
        beside it: eval, compare and the lab read the sensors it was trained with from it
        (without it, an agent trained on another camera would be fed the default one)."""
        meta = {**self.meta, "stage": stage, "timesteps": self.state.timesteps,
                "wall_s": self.state.wall_s + time.perf_counter() - self.t_start}
        save_policy(self.model, folder, self.spec.algo, self.preset_cfg, meta)
        config = self.out / "config.yaml"
        if config.is_file():
            atomic_write_text(folder / "config.yaml", config.read_text(encoding="utf-8"))

    def save_checkpoint(self) -> None:
        self._csv_file.flush()
        write_checkpoint(self.model, self.training_env, self.out, self.state,
                         extra_wall=time.perf_counter() - self.t_start)
        # and the policy as an agent, so a run still going (or killed) can be evaluated
        self.save_policy_snapshot(self.out / LIVE, self.spec.stages[self.state.stage_index])
        self.last_ckpt = self.state.timesteps
        self.t_last_ckpt = time.monotonic()

    def report(self) -> dict[str, Any]:
        el = max(time.perf_counter() - self.t_start, 1e-9)
        logger_vals = getattr(self.model.logger, "name_to_value", {})
        return {
            "timesteps": self.state.timesteps,
            "total": self.total,
            "stage": self.spec.stages[self.state.stage_index],
            "episodes": self.state.episodes,
            "success_rate": self.success_rate(),
            "fps": (self.model.num_timesteps - self.steps_at_start) / el,
            "loss": logger_vals.get("train/loss"),
        }
