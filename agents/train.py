"""Curriculum training (paper §4.5, Figure 6): PPO or DQN through stages, promoting on success.

Reads top to bottom: build the vectorised env on the first stage → build (or resume)
the model → ``model.learn`` with a callback that logs episodes, promotes to the next
stage when the success rate over a window reaches a threshold (or the stage's share
of the budget is spent), and checkpoints atomically. Stage changes go through
``VecEnv.env_method("configure", cfg, new_map=True)`` and apply at each env's next reset.

A run folder holds:
- ``agent.json`` + ``policy.pt``: the final policy, weights only (what ships);
- ``after_<stage>/``: the policy as it left each stage;
- ``checkpoint/`` (``model.zip``, ``reward_stats.pkl``, ``state.json``): the full state
  for ``--resume``, and ``checkpoint.prev/``, the one before it. A checkpoint is written
  whole into a temporary folder and then renamed into place, so a kill -9 at any moment
  leaves at least one intact; ``--resume`` takes the newest intact one and says so when
  that is not the newest. ``progress.json`` mirrors the newest checkpoint's state;
- ``config.yaml``: the resolved settings of every stage, the preset, the command and
  the git revision; ``episodes.csv``: one row per training episode (Figure 7);
- ``tb/``: TensorBoard logs.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback

from lunar_demo.curricula import TRAIN_STAGES, load_stage

from .algos import ALGO_CLASSES, make_model, preset, transition_bytes
from .metrics import EPISODE_KEYS, EpisodeStats
from .store import atomic_save_model, atomic_write_text, git_revision, old_module_paths, save_policy


class TrainError(ValueError):
    """Bad training input (unknown stage, impossible budget, a run folder in the way)."""


@dataclass
class TrainSpec:
    """What ``lunar-demo train`` was asked to do (saved in the run folder)."""

    algo: str = "ppo"
    stages: list[str] = field(default_factory=lambda: list(TRAIN_STAGES))
    timesteps: int = 100_000  # total env steps over all stages
    preset: str = "fast"
    network: Optional[str] = None  # override the preset's network ("paper" | "light")
    n_envs: Optional[int] = None  # override the preset's env count
    seed: int = 0
    out: str = "runs/ppo"
    mode: str = "kinematic"  # dynamics for training
    small: bool = False  # the stages' small variants
    promote_at: float = 0.9  # success rate over the window that promotes
    window: int = 50  # episodes in the promotion window
    new_map_every: int = 10  # fresh procedural map every N resets (generalisation)
    checkpoint_every: int = 20_000  # [steps]
    checkpoint_every_s: float = 300.0  # [s] also checkpoint after this much wall time (SIGKILL loses at most this)
    snapshot_every: int = 0  # [steps] also write the live policy to <out>/live/ (0 = never; the viewer uses it)
    max_buffer_gb: float = 4.0  # refuse DQN replay buffers larger than this
    overrides: dict[str, Any] = field(default_factory=dict)  # env settings for every stage
    hyper: dict[str, Any] = field(default_factory=dict)  # preset field overrides (--hp)
    init: str = ""  # start from this saved agent's weights (fine-tuning, e.g. in physics mode)
    bc_episodes: int = 0  # PPO: clone the expert from this many demonstrations on the first stage before RL (0 = off)
    bc_noise: float = 0.2  # DART noise of the demonstrations (agents/imitation.py)
    bc_epochs: int = 4  # passes over the demonstrations
    bc_expert: str = "astar"  # who demonstrates: astar or local (agents/imitation.py EXPERTS)
    dagger_iters: int = 0  # DAgger rounds after the first demonstrations (0 = plain cloning)
    command: str = ""
    device: str = "auto"
    torch_threads: int = 1  # intra-op threads of the learner; more only pays on idle cores


@dataclass
class TrainState:
    """Progress through the curriculum (``progress.json``)."""

    stage_index: int = 0
    timesteps: int = 0
    stage_start: int = 0  # timestep at which the current stage began
    episodes: int = 0
    promotions: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    done: bool = False


def _stage_budget(spec: TrainSpec, index: int) -> int:
    """Timesteps a stage may use before it is promoted on budget (an equal share)."""
    return int(math.ceil(spec.timesteps / len(spec.stages)))


def _worker_env(stage: str, mode: str, small: bool, overrides: dict[str, Any]):
    """An env for a worker process (vec-env worker or demonstration collector)."""
    # Workers ignore Ctrl-C: the trainer stops and closes them itself.
    if threading.current_thread() is threading.main_thread():
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        except ValueError:
            pass
    import torch

    torch.set_num_threads(1)  # workers only step the env; the learner owns the cores
    from lunar_demo.curricula import make_env

    return make_env(stage, mode=mode, small=small, overrides=overrides or None)


def _env_factory(stage: str, mode: str, small: bool, overrides: dict[str, Any], seed: int):
    def make():
        # A SIGTERM to the whole process group (systemd, a closing terminal) must leave
        # the workers running until the trainer has saved; it then kills them itself.
        try:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        except ValueError:
            pass
        env = _worker_env(stage, mode, small, overrides)
        env.reset(seed=seed)
        return env

    return make


def make_vec_env(spec: TrainSpec, stage: str, n_envs: int, normalize_reward: bool = False, gamma: float = 0.99):
    """The training envs: ``n_envs`` workers (subprocesses when > 1), monitored, and with
    ``normalize_reward`` wrapped in VecNormalize on rewards only (the learner sees
    scaled rewards; the callback logs the original ones)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor, VecNormalize

    ov = {"new_map_every": spec.new_map_every, **spec.overrides}
    fns = [_env_factory(stage, spec.mode, spec.small, ov, spec.seed + 1000 * i) for i in range(n_envs)]
    if n_envs > 1:
        vec = SubprocVecEnv(fns, start_method="forkserver")
    else:
        # in-process env keeps Ctrl-C for the trainer: don't ignore SIGINT here
        from lunar_demo.curricula import make_env

        vec = DummyVecEnv([lambda: make_env(stage, mode=spec.mode, small=spec.small, overrides=ov)])
    vec = VecMonitor(vec)
    vec.seed(spec.seed)
    if normalize_reward:
        vec = VecNormalize(vec, norm_obs=False, norm_reward=True, gamma=gamma)
    return vec


def _vec_normalize(vec):
    """The VecNormalize wrapper of a training vec env, or None."""
    from stable_baselines3.common.vec_env import VecNormalize

    return vec if isinstance(vec, VecNormalize) else None


def _save_reward_stats(vec, path: Path) -> None:
    """VecNormalize's running return statistics, written atomically (for --resume)."""
    norm = _vec_normalize(vec)
    if norm is None:
        return
    import pickle

    from .store import atomic_write_bytes

    atomic_write_bytes(path, pickle.dumps({"ret_rms": norm.ret_rms, "returns": norm.returns}))


def _load_reward_stats(vec, path: Path) -> None:
    norm = _vec_normalize(vec)
    if norm is None or not path.is_file():
        return
    import pickle

    d = pickle.loads(path.read_bytes())
    norm.ret_rms = d["ret_rms"]
    if len(d["returns"]) == norm.num_envs:
        norm.returns = d["returns"]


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
        self._norm = _vec_normalize(self.training_env)  # looked up once, not every step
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
            self.stats[i].add(info, float(rewards[i]))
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
            self.save_policy_snapshot(self.out / "live", stage)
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
        meta = {**self.meta, "stage": stage, "timesteps": self.state.timesteps,
                "wall_s": self.state.wall_s + time.perf_counter() - self.t_start}
        save_policy(self.model, folder, self.spec.algo, self.preset_cfg, meta)

    def save_checkpoint(self) -> None:
        self._csv_file.flush()
        write_checkpoint(self.model, self.training_env, self.out, self.state,
                         extra_wall=time.perf_counter() - self.t_start)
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


def _check_memory(spec: TrainSpec, pcfg, resume: bool) -> None:
    """Refuse a DQN replay buffer, or A* demonstrations, that would not fit ``max_buffer_gb``.

    Both hold whole observations in memory (about 26 kB each with the uint8 depth
    stack); the demonstrations' bound assumes every episode runs to the stage's T.
    """
    clone = spec.bc_episodes > 0 and not resume
    if spec.algo != "dqn" and not clone:
        return
    from lunar_demo.curricula import make_env

    env = make_env(spec.stages[0], mode=spec.mode, small=spec.small, overrides=spec.overrides or None)
    per, t = transition_bytes(env.observation_space), env.cfg.max_steps
    env.close()
    if spec.algo == "dqn":
        need = pcfg.buffer_size * per / 2**30
        if need > spec.max_buffer_gb:
            raise TrainError(
                f"DQN replay buffer of {pcfg.buffer_size} transitions needs {need:.1f} GB "
                f"(> --max-buffer-gb {spec.max_buffer_gb}); lower buffer_size or raise the limit"
            )
    if clone:
        need = spec.bc_episodes * (1 + spec.dagger_iters) * t * (per / 2) / 2**30
        if need > spec.max_buffer_gb:
            raise TrainError(
                f"{spec.bc_episodes * (1 + spec.dagger_iters)} demonstrations of up to {t} steps on {spec.stages[0]} may need "
                f"{need:.1f} GB (> --max-buffer-gb {spec.max_buffer_gb}); use fewer --bc-episodes or raise the limit"
            )


def _check_init(spec: TrainSpec, pcfg) -> None:
    """Refuse an ``--init`` agent of another algorithm, network or heading gain (before the run folder is made)."""
    from .store import AgentError, read_agent_info

    info = read_agent_info(Path(spec.init))
    # A shared extractor may seed separate ones (both start as copies of it: SB3 names
    # the actor's and critic's extractors alike either way); separate ones cannot be merged.
    parent_sep = info.get("preset", {}).get("separate_networks")
    child_sep = getattr(pcfg, "separate_networks", None)
    if (info.get("algo"), info.get("network")) != (spec.algo, pcfg.network) or (
        parent_sep != child_sep and not (parent_sep is False and child_sep is True)
    ):
        raise AgentError(
            f"--init {spec.init} is a {info.get('algo')} agent with the {info.get('network')} network "
            f"(preset {info.get('preset_name')}); this run trains {spec.algo} with the {pcfg.network} network "
            f"and preset {spec.preset}: use the same algorithm, network and preset"
        )
    gain = float(info.get("preset", {}).get("heading_gain", 1.0))
    if gain != float(pcfg.heading_gain):
        raise AgentError(
            f"--init {spec.init} was trained with heading_gain {gain:g}; this run's preset has "
            f"{float(pcfg.heading_gain):g}: add --hp heading_gain={gain:g} to fine-tune it"
        )


def _init_from(model, spec: TrainSpec, vec) -> None:
    """Load a saved agent's weights into ``model`` (checked by :func:`_check_init`)."""
    from .store import AgentError, load_policy

    from .store import read_agent_info

    space = vec.observation_space
    parent_state = read_agent_info(Path(spec.init)).get("observation_space", {}).get("state", {}).get("shape")
    n_new = int(space["state"].shape[0])
    if parent_state and int(parent_state[0]) < n_new:
        # A parent trained on the paper's 4-d state seeds a policy whose state has more
        # components (state_attitude): the first layer after the extractor gets zero
        # weights on them, so the child starts acting exactly as its parent did.
        import gymnasium as gym

        n_old = int(parent_state[0])
        st = space["state"]
        old_space = gym.spaces.Dict({**space.spaces, "state": gym.spaces.Box(st.low[:n_old], st.high[:n_old],
                                                                             dtype=st.dtype)})
        src = load_policy(Path(spec.init), old_space, vec.action_space).model.policy.state_dict()
        dst = model.policy.state_dict()
        for k, v in src.items():
            if dst[k].shape != v.shape:
                if not (v.ndim == 2 and dst[k].shape[0] == v.shape[0] and dst[k].shape[1] == v.shape[1] + n_new - n_old):
                    raise AgentError(f"--init {spec.init}: cannot widen {k} from {tuple(v.shape)} to {tuple(dst[k].shape)}")
                w = dst[k].new_zeros(dst[k].shape)
                w[:, :v.shape[1]] = v  # the state is the last block of the extractor's output
                src[k] = w
        model.policy.load_state_dict(src)
    else:
        src = load_policy(Path(spec.init), space, vec.action_space)
        model.policy.load_state_dict(src.model.policy.state_dict())
    if spec.algo == "dqn":
        model.q_net_target.load_state_dict(model.q_net.state_dict())


def _collect_shard(stage: str, mode: str, small: bool, overrides: dict[str, Any], cfg, seed: int,
                   first: int, count: int, learner_dir: str = "", beta: float = 1.0) -> dict[str, Any]:
    """One worker's share of the demonstrations (module level, so it pickles).

    ``learner_dir``: a saved policy that drives (sampled) when the expert does not (DAgger).
    """
    from .imitation import collect_demonstrations

    env = _worker_env(stage, mode, small, overrides)
    try:
        learner = None
        if learner_dir:
            from .store import load_policy

            learner = load_policy(Path(learner_dir), env.observation_space, env.action_space, greedy=False)
        return collect_demonstrations(env, cfg, seed, first=first, count=count, learner=learner, beta=beta)
    finally:
        env.close()


def clone_expert(model, spec: TrainSpec, pcfg, workers: int = 1, out: Optional[Path] = None,
                 report: Optional[Callable[[str], None]] = None) -> dict[str, Any]:
    """Behaviour-clone the expert into ``model``'s policy on the first stage (``--bc-episodes``).

    Demonstrations are collected in ``spec.mode`` on procedural maps no training or
    evaluation episode uses, split over ``workers`` processes (the data does not depend
    on the split). With ``--dagger-iters N``, N more rounds of ``bc_episodes`` episodes
    each are driven by the clone so far (saved to ``out/dagger/`` for the workers),
    labelled by the expert, and added to the data before retraining. Returns what was
    done, for train.json and agent.json.
    """
    from .imitation import CloneConfig, clone_policy, dagger_beta, merge_demonstrations

    cfg = CloneConfig(episodes=spec.bc_episodes, noise=spec.bc_noise, epochs=spec.bc_epochs, gamma=pcfg.gamma,
                      expert=spec.bc_expert, dagger_iters=spec.dagger_iters)
    stage = spec.stages[0]
    t0 = time.perf_counter()
    workers = max(1, min(int(workers), cfg.episodes))
    data: list[dict[str, Any]] = []
    rounds: list[dict[str, Any]] = []
    res: dict[str, Any] = {}
    t_collect = 0.0
    for r in range(cfg.dagger_iters + 1):
        beta = dagger_beta(r)
        learner_dir = ""
        if r > 0:
            assert out is not None, "DAgger rounds need a run folder for the clone"
            learner_dir = str(out / "dagger")
            save_policy(model, Path(learner_dir), spec.algo, pcfg, {"stage": stage, "dagger_round": r})
        base = r * cfg.episodes  # every round has episodes (and maps) of its own
        bounds = np.linspace(0, cfg.episodes, workers + 1).astype(int)
        jobs = [(stage, spec.mode, spec.small, dict(spec.overrides), cfg, spec.seed, base + int(a), int(b - a),
                 learner_dir, beta) for a, b in zip(bounds[:-1], bounds[1:])]
        tag = f"cloning {cfg.expert}" + (f" (DAgger round {r}/{cfg.dagger_iters}, expert drives {100 * beta:.0f}%)"
                                          if cfg.dagger_iters else "")
        if report:
            report(f"{tag}: collecting {cfg.episodes} episodes on {stage} ({spec.mode}, {workers} worker(s))")
        tc = time.perf_counter()
        if workers == 1:
            parts = [_collect_shard(*jobs[0])]
        else:
            import multiprocessing as mp

            # Pool's exit terminates the workers: after Ctrl-C they stop at once instead of
            # finishing their shards (they ignore SIGINT themselves).
            with mp.get_context("forkserver").Pool(workers) as pool:
                parts = pool.starmap(_collect_shard, jobs)
        part = merge_demonstrations(parts)
        del parts
        t_collect += time.perf_counter() - tc
        data.append(part)
        demos = merge_demonstrations(data) if len(data) > 1 else part
        if report:
            report(f"{tag}: {len(part['actions'])} steps from {part['episodes']} episodes "
                   f"({part['successes']} reached the goal, {part['dropped']} had no path); "
                   f"training {cfg.epochs} epoch(s) on {len(demos['actions'])} steps")
        res = clone_policy(model.policy, demos, cfg, spec.seed + r,
                           progress=(lambda e, st: report(f"{tag}: epoch {e}/{cfg.epochs}, accuracy "
                                                          f"{100 * st['accuracy']:.1f}%, cross-entropy {st['ce']:.3f}"))
                           if report else None)
        rounds.append({"round": r, "beta": beta, "episodes": part["episodes"], "successes": part["successes"],
                       "steps": int(len(part["actions"])), "final": res["epochs"][-1]})
        del demos
    return {
        "config": dataclasses.asdict(cfg), "stage": stage, "mode": spec.mode,
        "episodes": sum(d["episodes"] for d in data), "successes": sum(d["successes"] for d in data),
        "dropped": sum(d["dropped"] for d in data), "samples": res["samples"], "epochs": res["epochs"],
        "rounds": rounds, "collect_s": t_collect, "wall_s": time.perf_counter() - t0,
    }


def write_state(out: Path, state: TrainState, extra_wall: float = 0.0) -> None:
    d = dataclasses.asdict(state)
    d["wall_s"] = state.wall_s + extra_wall
    atomic_write_text(out / "progress.json", json.dumps(d, indent=2) + "\n")


CHECKPOINT, PREVIOUS = "checkpoint", "checkpoint.prev"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_checkpoint(model, vec, out: Path, state: TrainState, extra_wall: float = 0.0) -> None:
    """Write a whole checkpoint and rotate: ``checkpoint/`` becomes ``checkpoint.prev/``.

    The files go into a temporary folder first (each written atomically and synced),
    which is then renamed into place: at every instant, a kill -9 leaves the newest
    complete checkpoint in ``checkpoint/`` or, between the two renames, in
    ``checkpoint.prev/``. ``progress.json`` is then updated for readers.
    """
    out = Path(out)
    tmp = out / f".checkpoint-{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    atomic_save_model(model, tmp / "model.zip")
    _save_reward_stats(vec, tmp / "reward_stats.pkl")
    d = dataclasses.asdict(state)
    d["wall_s"] = state.wall_s + extra_wall
    atomic_write_text(tmp / "state.json", json.dumps(d, indent=2) + "\n")
    _fsync_dir(tmp)
    cur, prev = out / CHECKPOINT, out / PREVIOUS
    if cur.exists():
        if prev.exists():
            shutil.rmtree(prev)
        os.replace(cur, prev)
    os.replace(tmp, cur)
    _fsync_dir(out)
    write_state(out, state, extra_wall=extra_wall)


def _checkpoint_problem(ck: Path, legacy_state: Optional[Path] = None) -> tuple[Optional[str], Optional[TrainState]]:
    """(None, state) for an intact checkpoint folder, else (what is wrong, None)."""
    import pickle
    import zipfile

    model = ck / "model.zip"
    if not model.is_file():
        return f"{ck.name}/model.zip is missing", None
    try:
        with zipfile.ZipFile(model) as z:
            bad = z.testzip()  # reads every member and checks its CRC
            if bad is not None:
                return f"{ck.name}/model.zip is corrupt ({bad} fails its checksum)", None
            if "data" not in z.namelist():
                return f"{ck.name}/model.zip is not an SB3 model (no 'data' member)", None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        return f"{ck.name}/model.zip is truncated or corrupt ({type(exc).__name__}: {exc})", None
    stats = ck / "reward_stats.pkl"
    if stats.is_file():
        try:
            pickle.loads(stats.read_bytes())
        except Exception as exc:  # noqa: BLE001 - any unpickling failure means corrupt
            return f"{ck.name}/reward_stats.pkl is corrupt ({type(exc).__name__})", None
    st = ck / "state.json"
    if not st.is_file():
        st = legacy_state  # a run folder from before rotation: progress.json goes with checkpoint/
    if st is None or not st.is_file():
        return f"{ck.name}/state.json is missing", None
    try:
        return None, TrainState(**json.loads(st.read_text()))
    except (OSError, ValueError, TypeError) as exc:
        return f"{st.relative_to(ck.parent)} is unreadable ({type(exc).__name__}: {exc})", None


def find_checkpoint(out: Path) -> tuple[Path, TrainState, list[str]]:
    """The newest intact checkpoint of a run: (folder, its state, problems with newer ones).

    Raises:
        TrainError: none is intact (one paragraph naming what is wrong with each).
    """
    out = Path(out)
    problems: list[str] = []
    for name in (CHECKPOINT, PREVIOUS):
        why, state = _checkpoint_problem(out / name, out / "progress.json" if name == CHECKPOINT else None)
        if why is None and state is not None:
            return out / name, state, problems
        problems.append(why or f"{name} is unusable")
    raise TrainError(
        f"{out} holds no intact checkpoint to resume: {'; '.join(problems)}. The run cannot continue; "
        f"start it again in a new folder (its command is in {out / 'config.yaml'})"
    )


def _trim_episodes(out: Path, timesteps: int) -> None:
    """Drop episodes.csv rows logged after the checkpoint a run resumes from."""
    path = out / "episodes.csv"
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    keep = lines[:1]
    for line in lines[1:]:
        head = line.split(",", 1)[0]
        if head.isdigit() and int(head) <= timesteps:
            keep.append(line)
    if len(keep) != len(lines):
        atomic_write_text(path, "".join(keep))


def rollout_steps(algo: str, pcfg) -> int:
    """Env steps SB3 takes between two checks of the budget: PPO collects whole rollouts
    (n_steps per env), DQN ``train_freq`` steps per env."""
    per_env = int(pcfg.n_steps) if algo == "ppo" else int(pcfg.train_freq)
    return max(1, per_env * int(pcfg.n_envs))


def planned_timesteps(spec: TrainSpec, pcfg, done: int = 0) -> int:
    """The step count a run that has ``done`` steps will end at: the budget rounded up to
    whole rollouts (SB3 never stops inside one)."""
    unit = rollout_steps(spec.algo, pcfg)
    left = max(0, int(spec.timesteps) - int(done))
    return int(done) + -(-left // unit) * unit


def _check_out(out: Path, resume: bool) -> None:
    """An unusable run folder fails now, before any long work, with what to do."""
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out} is a file, not a folder; choose a folder for the run (it is created if missing)")
    probe_in = out
    while not probe_in.exists():  # the nearest existing ancestor must be a writable folder
        if probe_in.parent == probe_in:
            break
        probe_in = probe_in.parent
    if not probe_in.is_dir():
        raise TrainError(f"--out {out}: {probe_in} is not a folder, so the run folder cannot be made there; "
                         "choose another --out")
    import tempfile

    try:
        tempfile.TemporaryDirectory(prefix=".lunar-probe-", dir=probe_in).cleanup()
    except OSError as exc:
        raise TrainError(f"--out {out}: cannot write in {probe_in} ({type(exc).__name__}: "
                         f"{exc.strerror or exc}); choose a folder you can write to") from None


def _check_spec(spec: TrainSpec) -> None:
    """Every training option and preset override within the settings table's range."""
    from lunar_env.settings import check, check_hyper

    for name in ("timesteps", "seed", "checkpoint_every", "checkpoint_every_s", "promote_at", "window",
                 "max_buffer_gb", "torch_threads"):
        check(f"train.{name}", getattr(spec, name), where=f"--{name.replace('_', '-')}")
    check("new_map_every", spec.new_map_every, where="--new-map-every")
    if spec.n_envs is not None:
        check("train.n_envs", spec.n_envs, where="--n-envs")
    check_hyper(spec.algo, spec.hyper)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so training saves as it does on Ctrl-C."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated("SIGTERM")


def _resolved_config(spec: TrainSpec, preset_cfg) -> dict[str, Any]:
    from lunar_demo.curricula import load_stage
    from lunar_env.config import to_dict

    ov = {"new_map_every": spec.new_map_every, **spec.overrides}
    return {
        "spec": dataclasses.asdict(spec),
        "preset": dataclasses.asdict(preset_cfg),
        "stages": {s: to_dict(load_stage(s, small=spec.small, overrides=ov)) for s in spec.stages},
        "git_revision": git_revision(),
        "command": spec.command,
        "python": sys.version.split()[0],
    }


def check_run(spec: TrainSpec, resume: bool = False) -> tuple[TrainSpec, TrainState, Path, list[str]]:
    """The quick checks of a run, before anything slow: the run folder, every option's
    range, the stages, and (``resume``) the newest intact checkpoint.

    Returns:
        (the spec to run, i.e. the saved one when resuming; the state to start from; the
        checkpoint folder to resume from; problems found with newer checkpoints).

    Raises:
        TrainError, ConfigError: what is wrong and what to do, in one paragraph.
    """
    from lunar_demo.curricula import load_stage

    out = Path(spec.out)
    ckpt, skipped = out / CHECKPOINT, []
    if resume:
        saved = out / "config.yaml"
        if not saved.is_file() or not any((out / f).exists() for f in ("progress.json", CHECKPOINT, PREVIOUS)):
            raise TrainError(f"{out} holds no resumable run (no progress.json/config.yaml); start one without --resume")
        old = yaml.safe_load(saved.read_text())["spec"]
        spec = TrainSpec(**{**old, "out": str(out), "command": spec.command or old.get("command", "")})
        ckpt, state, skipped = find_checkpoint(out)
        if state.done or state.timesteps >= spec.timesteps:
            raise TrainError(f"the run in {out} already finished {state.timesteps} of {spec.timesteps} steps")
    else:
        _check_out(out, resume)
        if out.exists() and any(out.iterdir()):
            raise TrainError(f"run folder {out} is not empty; choose another --out, or pass --resume {out} to continue it")
        state = TrainState()
    _check_spec(spec)
    for s in spec.stages:
        load_stage(s, small=spec.small)  # unknown stages fail here, with the list of valid ones
    if spec.timesteps < (0 if spec.bc_episodes > 0 else 1):
        raise TrainError("--timesteps must be at least 1 (0 only with --bc-episodes: clone A* and stop)")
    if spec.bc_episodes > 0 and spec.algo != "ppo":
        raise TrainError(f"--bc-episodes clones an expert into a PPO policy; {spec.algo} is not supported")
    if spec.bc_episodes > 0:
        from .imitation import EXPERTS

        if spec.bc_expert not in EXPERTS:
            raise TrainError(f"unknown --bc-expert {spec.bc_expert!r}; valid experts are: {', '.join(EXPERTS)}")
        if spec.dagger_iters < 0:
            raise TrainError(f"--dagger-iters must be ≥ 0, got {spec.dagger_iters}")
    return spec, state, ckpt, skipped


def train(spec: TrainSpec, resume: bool = False, progress: Optional[Callable[[dict[str, Any]], None]] = None,
          stop: Optional[threading.Event] = None) -> dict[str, Any]:
    """Train through ``spec.stages``; returns the summary written to ``train.json``.

    Raises:
        TrainError: bad stage names, a non-empty run folder without ``resume``, or a
            replay buffer over ``max_buffer_gb``.
        KeyboardInterrupt: after saving a checkpoint (resume with ``resume=True``).
    """
    spec, state, ckpt, skipped = check_run(spec, resume)
    out = Path(spec.out)

    import torch

    # OpenMP threads that spin-wait on a busy 2-core machine (env workers, the viewer)
    # slowed the learner ~10x here; one thread is the safe default.
    torch.set_num_threads(max(1, int(spec.torch_threads)))
    overrides = {k: v for k, v in (("network", spec.network), ("n_envs", spec.n_envs)) if v is not None}
    pcfg = preset(spec.algo, spec.preset, **{**spec.hyper, **overrides})
    if spec.init and not resume:
        _check_init(spec, pcfg)
    _check_memory(spec, pcfg, resume)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tb").mkdir(exist_ok=True)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(_resolved_config(spec, pcfg), sort_keys=False))

    old_term: Any = None  # the SIGTERM handler to restore (None: not ours to change)
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C must reach the trainer (cloning included). A process started in the
        # background of a non-interactive shell (`cmd &` in a script, as CI runs)
        # inherits SIGINT ignored, and Python then keeps SIG_IGN instead of installing its
        # handler: `bash -c 'python -c "import signal; print(signal.getsignal(2))" &'` prints 1.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        old_term = signal.signal(signal.SIGTERM, _on_sigterm) or signal.SIG_DFL  # SIGTERM saves as Ctrl-C does
    if resume:
        _trim_episodes(out, state.timesteps)
        for stale in out.glob(".checkpoint-*.tmp"):  # a checkpoint a kill -9 cut short
            shutil.rmtree(stale, ignore_errors=True)
        if skipped and progress:
            progress({"timesteps": state.timesteps, "total": spec.timesteps, "stage": spec.stages[state.stage_index],
                      "episodes": state.episodes, "success_rate": 0.0, "fps": 0.0,
                      "event": f"resuming from the previous checkpoint ({ckpt.name}/, {state.timesteps:,} steps): "
                               + "; ".join(skipped)})
    stage = spec.stages[state.stage_index]
    try:
        vec = make_vec_env(spec, stage, pcfg.n_envs, normalize_reward=bool(getattr(pcfg, "normalize_reward", False)),
                           gamma=float(getattr(pcfg, "gamma", 0.99)))
    except BaseException:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        raise
    try:
        if resume:
            try:
                with old_module_paths():  # checkpoints from before the lunar_demo import root
                    model = ALGO_CLASSES[spec.algo].load(ckpt / "model.zip", env=vec, device=spec.device,
                                                         tensorboard_log=str(out / "tb"))
            except Exception as exc:  # noqa: BLE001 - SB3/torch raise many kinds on a bad file
                raise TrainError(f"{ckpt / 'model.zip'} passed its checksums but does not load "
                                 f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
                                 "start the run again in a new folder") from None
            _load_reward_stats(vec, ckpt / "reward_stats.pkl")
        else:
            model = make_model(spec.algo, pcfg, vec, spec.seed, tensorboard_log=str(out / "tb"), device=spec.device)
            if spec.init:
                _init_from(model, spec, vec)
        bc = None
        if not resume and spec.bc_episodes > 0:
            def say(msg: str) -> None:
                if progress:
                    progress({"timesteps": 0, "total": spec.timesteps, "stage": spec.stages[0],
                              "episodes": 0, "success_rate": 0.0, "fps": 0.0, "event": msg})

            bc = clone_expert(model, spec, pcfg, workers=pcfg.n_envs, out=out, report=say)
            state.wall_s += bc["wall_s"]
            atomic_write_text(out / "bc.json", json.dumps(bc, indent=2) + "\n")
        elif (out / "bc.json").is_file():
            bc = json.loads((out / "bc.json").read_text())
        meta = {"command": spec.command, "git_revision": git_revision(), "stages": spec.stages,
                "mode": spec.mode, "seed": spec.seed, "preset_name": spec.preset}
        if bc is not None:
            meta["behaviour_cloning"] = {k: bc[k] for k in ("config", "stage", "mode", "episodes", "successes",
                                                            "samples", "wall_s")} | {"final": bc["epochs"][-1], "rounds": bc.get("rounds", [])}
        cb = CurriculumCallback(spec, state, out, meta, progress, stop, pcfg)
        # SB3 checks the budget only between rollouts: say now where the run will end.
        cb.total = planned_timesteps(spec, pcfg, state.timesteps)
        if cb.total != spec.timesteps and state.timesteps < spec.timesteps:
            unit = rollout_steps(spec.algo, pcfg)
            how = (f"n_steps {pcfg.n_steps}" if spec.algo == "ppo" else f"train_freq {pcfg.train_freq}")
            msg = (f"budget: {spec.algo.upper()} learns from whole rollouts of {unit:,} steps ({how} × "
                   f"{pcfg.n_envs} env(s)), so the run ends at {cb.total:,} steps, not {spec.timesteps:,}")
            if progress:
                progress({"timesteps": state.timesteps, "total": cb.total, "stage": stage, "episodes": state.episodes,
                          "success_rate": 0.0, "fps": 0.0, "event": msg})
        t0 = time.perf_counter()
        steps0 = int(model.num_timesteps)
        interrupted, signal_name = False, ""
        try:
            model.learn(total_timesteps=spec.timesteps - state.timesteps, callback=cb,
                        reset_num_timesteps=not resume, tb_log_name="run", progress_bar=False)
        except KeyboardInterrupt as exc:
            interrupted, signal_name = True, ("SIGTERM" if isinstance(exc, Terminated) else "SIGINT")
        if old_term is not None:  # a second SIGTERM must not cut the final save short
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        state.timesteps = int(model.num_timesteps)
        elapsed = time.perf_counter() - t0
        cb.t_start = time.perf_counter()  # wall time is now in `elapsed`
        state.wall_s += elapsed
        stopped = stop is not None and stop.is_set()
        state.done = not interrupted and not stopped and state.timesteps >= spec.timesteps
        write_checkpoint(model, vec, out, state)
        last = spec.stages[state.stage_index]
        cb.save_policy_snapshot(out / f"after_{last}", last)
        meta_final = {**meta, "stage": last, "timesteps": state.timesteps, "wall_s": state.wall_s,
                      "promotions": state.promotions}
        save_policy(model, out, spec.algo, pcfg, meta_final)
        cb._csv_file.close()
        summary = {
            "out": str(out), "algo": spec.algo, "preset": spec.preset, "network": pcfg.network,
            "timesteps": state.timesteps, "total": cb.total, "requested": spec.timesteps, "episodes": state.episodes,
            "stage": last, "promotions": state.promotions, "wall_s": state.wall_s,
            "fps": (state.timesteps - steps0) / max(elapsed, 1e-9),
            "done": state.done, "interrupted": interrupted, "stopped": stopped,
            "success_rate_window": cb.success_rate(),
        }
        if interrupted:
            summary["signal"] = signal_name
        if resume:
            summary["resumed_from"] = {"checkpoint": ckpt.name, "timesteps": steps0, "skipped": skipped}
        if bc is not None:
            summary["behaviour_cloning"] = meta["behaviour_cloning"]
        atomic_write_text(out / "train.json", json.dumps(summary, indent=2) + "\n")
        if interrupted:
            raise KeyboardInterrupt(summary)
        return summary
    finally:
        close_vec_env(vec, force=interrupted if "interrupted" in locals() else True)
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def training_throughput(stage: str = "scene2", mode: str = "physics", timesteps: int = 8192, preset_name: str = "fast",
                        hyper: Optional[dict[str, Any]] = None, init: str = "", seed: int = 0,
                        small: bool = False) -> dict[str, Any]:
    """``lunar-demo bench --train``: env steps per second of a whole training recipe
    (rollouts and PPO updates), measured by a real run of ``timesteps`` steps in a
    temporary folder. The rate is over the learning loop only (start-up excluded).
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="lunar-bench-") as tmp:
        spec = TrainSpec(stages=[stage], timesteps=int(timesteps), preset=preset_name, seed=seed, mode=mode, small=small,
                         out=str(Path(tmp) / "run"), hyper=dict(hyper or {}), init=init,
                         checkpoint_every=10**9, checkpoint_every_s=86_400.0, command="lunar-demo bench --train")
        s = train(spec)
    pcfg = preset(spec.algo, preset_name, **spec.hyper)
    return {"stage": stage, "mode": mode, "preset": preset_name, "hyper": dict(hyper or {}), "init": init,
            "timesteps": s["timesteps"], "n_envs": pcfg.n_envs, "steps_per_s": s["fps"], "wall_s": s["wall_s"]}


def close_vec_env(vec, force: bool = False) -> None:
    """Close a (monitored) vec env; ``force`` terminates workers instead of asking them.

    After Ctrl-C the main process may have been interrupted half-way through reading a
    worker's reply, so the pipes can no longer be trusted: asking the workers to close
    would block forever. Terminating them is safe: they hold no state worth saving.
    """
    inner = getattr(vec, "venv", vec)
    procs = getattr(inner, "processes", None)
    if force and procs:
        for proc in procs:
            proc.kill()  # the workers ignore SIGTERM (see _env_factory)
        for proc in procs:
            proc.join(timeout=5)
        inner.closed = True
        return
    try:
        vec.close()
    except (EOFError, BrokenPipeError, ConnectionResetError, OSError):
        for proc in procs or []:
            proc.kill()
