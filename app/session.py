"""``LabSession``: one rover, one agent, episode after episode, for every browser at once.

The session owns a :class:`lunar_env.env.LunarRoverEnv` and the agent driving it. A
playback thread ticks at a fixed rate (20 Hz): it applies queued commands, steps the env
with the agent's action (one control step per tick by default, i.e. 4× real time),
records the episode's metrics with :class:`agents.metrics.EpisodeStats` and publishes a
:class:`Frame` (``env.snapshot()`` plus a few labels). Only that thread touches the env.

Everything else is a request: the viewer's callbacks call methods here that validate
their input, queue a command and return a one-line message ("applies at the next
reset"). Slow work runs elsewhere: agents load on a loader thread (and hot-reload the
live policy of a training run), the three-agent comparison runs on a job thread with
its own env, and training runs in a child process (:class:`app.trainer.TrainingManager`).

Agents come only from the shipped folder and from the server's runs folder; the browser
picks them by label from :meth:`LabSession.agent_options`, never by path.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import re
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from curricula import TRAIN_STAGES
from lunar_env.config import ConfigError, EnvConfig, merge_overrides, validate
from lunar_env.settings import BROWSER as BROWSER_SETTINGS

log = logging.getLogger("lunar_demo.serve")

#: Settings the browser may change: name → (config path, type, min, max), a view of the one
#: table in :mod:`lunar_env.settings` (its ``BROWSER`` env settings). Numbers outside the
#: range are refused with a message (the sliders cannot produce them; a crafted message can).
SETTINGS: dict[str, tuple[tuple[str, ...], type, Optional[float], Optional[float]]] = {
    s.key: (s.path, s.type, s.lo, s.hi) for s in BROWSER_SETTINGS if s.path[0] != "train"
}
CHOICES = {s.key: s.choices for s in BROWSER_SETTINGS if s.choices}

#: Agent labels for the built-in agents (the browser's agent picker).
ASTAR, RANDOM, TELEOP = "A* (planner)", "random", "keyboard / teleop"
#: Teleop: Table-1 actions by command name.
TELEOP_ACTIONS = {"forward": 2, "left": 0, "gentle left": 1, "gentle right": 3, "right": 4, "slow": 7}
TELEOP_STEPS = 5  # control steps (1 s of rover time) each teleop command drives

_NAMES = {"ppo": "PPO", "dqn": "DQN", "astar": "A*"}
SAVE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,39}$")
DEM_STAGE = "loaded DEM"


def _get(cfg: Any, path: tuple[str, ...]) -> Any:
    for p in path:
        cfg = getattr(cfg, p)
    return cfg


def _nest(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    d: Any = value
    for p in reversed(path):
        d = {p: d}
    return d


@dataclasses.dataclass(frozen=True)
class Frame:
    """What the viewer draws for one tick: the env's plain snapshot and labels."""

    seq: int  # increases with every published frame
    snap: dict[str, Any]  # LunarRoverEnv.snapshot()
    episode: int  # episode number since the server started (1-based)
    seed: int  # this episode's reset seed
    agent: str  # label of the driving agent
    action: Optional[int]  # last action taken
    paused: bool
    max_steps: int  # T of the active config
    reward: dict[str, Any]  # active reward settings (α_s, limits, constants, slip source)
    map_version: int  # changes when the height map changes


@dataclasses.dataclass
class Versions:
    """Counters the viewer watches to redraw only what changed."""

    map: int = 0
    episode: int = 0  # finished episodes (plots)
    settings: int = 0  # pending settings (controls, slip-model plot)
    agents: int = 0  # agent list
    compare: int = 0
    training: int = 0
    messages: int = 0
    paths: int = 0  # A* path


class TeleopAgent:
    """Drives the last commanded Table-1 action for a few steps, then stands still."""

    name = "teleop"

    def __init__(self) -> None:
        self.action = 2
        self.pending = 0  # control steps left to drive

    def reset(self, env) -> None:
        self.pending = 0

    def command(self, action: int, steps: int = TELEOP_STEPS) -> None:
        self.action = int(action)
        self.pending = steps

    def act(self, obs, env=None) -> int:
        self.pending = max(0, self.pending - 1)
        return self.action


class LabSession:
    """The lab's single run: env, agent, playback loop, settings, metrics, jobs.

    Args:
        stage: curriculum stage to start on (scene1-3, test1-5).
        agent: "auto" (a shipped agent if one exists, else A*), "astar", "random",
            "teleop", a shipped agent's name, or (from the command line only) a folder.
        mode: dynamics, "physics" (measured slip, what the paper's tables report) or "kinematic".
        small: use the stages' small variants (quick demos, tests).
        dem: a real DEM read at start (``--dem FILE``); offered as the "loaded DEM" stage.
        runs_dir: the folder this server trains and saves agents into.
        rate_hz: playback ticks per second.
        seed: first episode seed (episode k uses seed + k).
        map_seed: procedural map seed of the first stage.
        trainer: a TrainingManager (made on demand when None).
    """

    def __init__(
        self,
        stage: str = "scene2",
        agent: str = "auto",
        mode: str = "physics",
        small: bool = False,
        dem=None,
        runs_dir: Path | str = "runs/serve",
        rate_hz: float = 20.0,
        seed: int = 0,
        map_seed: Optional[int] = 0,
        trainer=None,
    ) -> None:
        from curricula import load_stage, stage_names
        from lunar_env.env import LunarRoverEnv

        self.small = bool(small)
        self.runs_dir = Path(runs_dir)
        self.rate_hz = float(rate_hz)
        self.speed = self.rate_hz  # control steps per second
        self.dem = dem
        self.stages = list(stage_names()) + ([DEM_STAGE] if dem is not None else [])
        if stage not in self.stages:
            raise ConfigError(f"unknown stage '{stage}'; valid stages are: {', '.join(self.stages)}")
        if mode not in CHOICES["mode"]:
            raise ConfigError(f"unknown mode '{mode}'; use physics or kinematic")
        self.versions = Versions()
        self.messages: collections.deque[tuple[float, str, str]] = collections.deque(maxlen=50)
        self.history: list[dict[str, Any]] = []
        self.compare_result: Optional[dict[str, Any]] = None
        self.compare_state = "idle"
        self.astar_path: Optional[np.ndarray] = None  # (N, 3) drawn A* path, or None
        self._astar_src = None
        self.show_astar = False
        self.drive_live = True
        self.paused = False
        self._cmds: collections.deque[Callable[[], None]] = collections.deque()
        self._steps_requested = 0
        self._budget = 0.0
        self._hold = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lab-loader")
        self._jobs = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lab-jobs")
        self._loaded: collections.deque[tuple[str, Any]] = collections.deque()
        self._live: Optional[tuple[str, Path, float]] = None  # (label, folder, mtime loaded)
        self._seq = 0
        self._step_times: collections.deque[float] = collections.deque()
        self._frame_cv = threading.Condition()
        self.seed = int(seed)
        self.next_seed = int(seed)
        self.episode = 0
        self.action: Optional[int] = None
        self.error: str = ""

        # The env and its first episode are made here, synchronously: the viewer draws
        # the terrain and the rover from them before anything slow (torch) is imported.
        self.stage = stage
        cfg = self._stage_config(stage)
        cfg = validate(dataclasses.replace(cfg, mode=mode))
        hm = self._dem_map(cfg) if stage == DEM_STAGE else None
        self.env = LunarRoverEnv(config=cfg, heightmap=hm, map_seed=map_seed)
        self.pending_cfg: EnvConfig = cfg  # what applies at the next reset
        self.obs, info = self.env.reset(seed=self.next_seed)
        self.seed = self.next_seed
        self.next_seed += 1
        self.episode = 1
        self.heightmap = self.env.hm
        self.versions.map += 1
        from agents.metrics import EpisodeStats

        self.stats = EpisodeStats(cfg.control_dt)
        self.stats.start(info)

        self.trainer = trainer
        self.agent: Any = None
        self.agent_label = "loading…"
        self._agent_catalog: dict[str, tuple[str, Any]] = {}
        self._cli_agents: dict[str, tuple[str, Any]] = {}
        self.refresh_agents()
        self._initial_agent = self._resolve_initial_agent(agent)
        self._publish()
        self.say(f"{self.stage_label()} ready: {self.heightmap.provenance.describe()}")

    # ================================================================ lifecycle
    def preload_agent(self) -> None:
        """Load the starting agent now, in this thread, so a corrupt one fails before serving.

        Raises:
            AgentError: its files are missing or corrupt, or it was made for other spaces.
        """
        kind, folder = self._agent_catalog[self._initial_agent]
        agent = self._build_agent(kind, folder)
        self._loaded.append((self._initial_agent, agent, None))
        self._preloaded = True

    def start(self) -> None:
        """Start the playback thread (the default agent loads in the background unless preloaded)."""
        if self._thread is not None:
            return
        if not getattr(self, "_preloaded", False):
            self._request_agent(self._initial_agent, quiet=True)
        self._thread = threading.Thread(target=self._loop, name="lab-playback", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop playback, jobs and training; release the env."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.trainer is not None:
            self.trainer.shutdown()
        self._loader.shutdown(wait=False, cancel_futures=True)
        self._jobs.shutdown(wait=False, cancel_futures=True)
        try:
            self.env.close()
        except Exception:  # noqa: BLE001 - closing twice is harmless
            pass

    # ================================================================ messages
    def say(self, text: str, level: str = "info") -> str:
        """Record a one-line message for the browser (and the log); returns it."""
        self.messages.append((time.time(), text, level))
        self.versions.messages += 1
        {"warn": log.warning, "error": log.error}.get(level, log.info)(text)
        return text

    def stage_label(self, stage: Optional[str] = None) -> str:
        s = stage or self.stage
        return f"{s} (small)" if self.small and s != DEM_STAGE else s

    # ================================================================ stages
    def _stage_config(self, stage: str) -> EnvConfig:
        from curricula import load_stage

        if stage == DEM_STAGE:
            # A loaded DEM drives with scene3's task (the paper's real-terrain stage), the
            # goal shortened where the DEM is smaller than 1 km.
            cfg = load_stage("scene3")
            hm = self.dem
            side = min(hm.size_m)
            goal = min(cfg.goal_distance_m, 0.35 * side)
            return validate(merge_overrides(cfg, {"name": "dem", "goal_distance_m": float(goal),
                                                  "description": f"loaded DEM: {hm.provenance.source}"}))
        return load_stage(stage, small=self.small)

    def _dem_map(self, cfg: EnvConfig):
        """The loaded DEM as the env drives it: centred, heights relative to the mean."""
        hm = self.dem
        if hm.origin != (-hm.size_m[0] / 2, -hm.size_m[1] / 2):
            hm = hm.centered()
        return hm

    def set_stage(self, stage: str) -> str:
        """Switch stage: a new map and a new episode (the old episode is abandoned)."""
        if stage not in self.stages:
            return self.say(f"unknown stage '{stage}'; valid: {', '.join(self.stages)}", "warn")
        if stage == self.stage and self.pending_cfg.name == self.env.cfg.name:
            return f"already on {self.stage_label(stage)}"

        def apply() -> None:
            try:
                cfg = validate(dataclasses.replace(self._stage_config(stage), mode=self.pending_cfg.mode))
                if stage == DEM_STAGE:
                    self.env.set_stage("scene3")
                    self.env.configure(config=cfg)
                    self.env.set_heightmap(self._dem_map(cfg))
                else:
                    self.env.set_stage(stage, small=self.small)
                    self.env.configure(config=cfg)
                self.pending_cfg = cfg
                self.stage = stage
                self.versions.settings += 1
                self._new_episode(abandon=True)
                self.say(f"stage {self.stage_label()}: {self.heightmap.provenance.describe()}")
            except Exception as exc:  # noqa: BLE001 - a bad DEM/stage must not stop playback
                log.exception("stage switch failed")
                self.say(f"could not switch to {stage}: {exc}", "error")

        self._cmds.append(apply)
        return self.say(f"switching to {self.stage_label(stage)}: building its map, then a new episode…")

    # ================================================================ settings
    def settings(self) -> dict[str, Any]:
        """The settings that apply at the next reset (what the controls show)."""
        return {k: _get(self.pending_cfg, path) for k, (path, *_rest) in SETTINGS.items()}

    def active_settings(self) -> dict[str, Any]:
        """The settings the current episode runs with."""
        return {k: _get(self.env.cfg, path) for k, (path, *_rest) in SETTINGS.items()}

    def configure(self, name: str, value: Any) -> str:
        """Change one setting from the next reset on; returns the message that says so."""
        if name not in SETTINGS:
            return self.say(f"unknown setting '{name}'", "warn")
        path, typ, lo, hi = SETTINGS[name]
        try:
            if typ is float:
                value = float(value)
                if not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
                    raise ConfigError(f"{name} must be between {lo:g} and {hi:g}, got {value:g}")
            else:
                value = str(value)
                if value not in CHOICES[name]:
                    raise ConfigError(f"{name} must be one of {', '.join(CHOICES[name])}, got {value!r}")
            if _get(self.pending_cfg, path) == value:
                return ""
            cfg = validate(merge_overrides(self.pending_cfg, _nest(path, value)))
        except ConfigError as exc:
            return self.say(str(exc), "warn")
        self.pending_cfg = cfg
        self.versions.settings += 1
        self._cmds.append(lambda: self.env.configure(config=cfg))
        shown = f"{value:g}" if isinstance(value, float) else value
        when = "applies at the next reset" if _get(self.env.cfg, path) != value else "back to the running value"
        return self.say(f"{name} = {shown}: {when} (episode {self.episode} keeps its settings; Reset applies it now)")

    def user_overrides(self) -> dict[str, Any]:
        """The reward settings changed from the stage's defaults (passed on to training)."""
        base = self._stage_config(self.stage)
        out: dict[str, Any] = {}
        for k, (path, *_r) in SETTINGS.items():
            if path[0] == "reward" and _get(self.pending_cfg, path) != _get(base, path):
                out.setdefault("reward", {})[path[1]] = _get(self.pending_cfg, path)
        return out

    # ================================================================ playback control
    def set_paused(self, paused: bool) -> str:
        self.paused = bool(paused)
        return self.say("paused" if self.paused else "playing")

    def step_once(self) -> str:
        self._steps_requested += 1
        if not self.paused:
            self.paused = True
        return "one step"

    def set_speed(self, steps_per_s: float) -> str:
        steps_per_s = float(steps_per_s)
        if not math.isfinite(steps_per_s) or not 0.5 <= steps_per_s <= 200:
            return self.say("speed must be between 0.5 and 200 steps/s", "warn")
        self.speed = steps_per_s
        return f"playback at {steps_per_s:g} control steps/s ({steps_per_s * 0.2:g}× real time)"

    def reset(self, seed: Optional[int] = None) -> str:
        """End the episode now and start a new one (applying pending settings)."""
        if seed is not None:
            seed = int(seed)
            if not 0 <= seed < 2**31:
                return self.say("seed must be between 0 and 2³¹ − 1", "warn")

        def apply() -> None:
            if seed is not None:
                self.next_seed = seed
            self._new_episode(abandon=True)

        self._cmds.append(apply)
        return self.say(f"reset{'' if seed is None else f' with seed {seed}'}: new episode with the current settings")

    def teleop(self, command: str) -> str:
        if command not in TELEOP_ACTIONS:
            return self.say(f"unknown teleop command {command!r}", "warn")
        if not isinstance(self.agent, TeleopAgent):
            return self.say("pick 'keyboard / teleop' as the agent to drive by hand", "warn")
        self.agent.command(TELEOP_ACTIONS[command])
        return f"teleop: {command}"

    def set_show_astar(self, on: bool) -> str:
        self.show_astar = bool(on)
        self._cmds.append(self._update_astar_path)
        return "A* path shown" if on else "A* path hidden"

    # ================================================================ agents
    def refresh_agents(self) -> None:
        """Rebuild the agent catalog: built-ins, shipped, trained here, saved here, live."""
        cat: dict[str, tuple[str, Any]] = {ASTAR: ("astar", None), RANDOM: ("random", None), TELEOP: ("teleop", None)}
        for name, folder in list_agents(shipped_agents_dir()).items():
            cat[f"shipped: {name}"] = ("folder", folder)
        for name, folder in list_agents(self.runs_dir).items():
            cat[f"trained: {name}"] = ("folder", folder)
        for name, folder in list_agents(self.runs_dir / "agents").items():
            cat[f"saved: {name}"] = ("folder", folder)
        tr = self.trainer
        if tr is not None and tr.status.active and (tr.run_folder() / "live" / "agent.json").is_file():
            cat[f"training: {tr.status.run} (live)"] = ("live", tr.run_folder() / "live")
        cat.update(self._cli_agents)
        if cat != self._agent_catalog:
            self._agent_catalog = cat
            self.versions.agents += 1

    def agent_options(self) -> list[str]:
        return list(self._agent_catalog)

    def _resolve_initial_agent(self, agent: str) -> str:
        if agent == "auto":
            shipped = [k for k in self._agent_catalog if k.startswith("shipped: ")]
            # Prefer an agent made for this stage, then any PPO, then any shipped agent.
            def score(label: str) -> tuple[int, int]:
                info = _agent_info(self._agent_catalog[label][1])
                stages = info.get("stages") or [info.get("stage")]
                return (int(self.stage in stages), int(info.get("algo") == "ppo"))

            # A newcomer must see the rover succeed: an agent trained on another stage
            # (scene1's agents on scene2's craters) would not, nor one whose shipped
            # evaluation on this stage fell short, so A* drives instead.
            made_here = [k for k in shipped if score(k)[0]
                         and _eval_success(self._agent_catalog[k][1], self.stage) >= INITIAL_AGENT_MIN_SUCCESS]
            return max(made_here, key=score) if made_here else ASTAR
        names = {"astar": ASTAR, "random": RANDOM, "teleop": TELEOP, "keyboard": TELEOP}
        if agent in names:
            return names[agent]
        if f"shipped: {agent}" in self._agent_catalog:
            return f"shipped: {agent}"
        p = Path(agent).expanduser()
        if p.is_dir() and (p / "agent.json").is_file():
            # A folder given on the command line (the operator's own shell) is trusted;
            # the browser can only pick labels from the catalog.
            label = f"cli: {p.name}"
            self._cli_agents[label] = ("folder", p.resolve())
            self.refresh_agents()
            return label
        from agents.store import AgentError

        shipped = ", ".join(k[len("shipped: "):] for k in self._agent_catalog if k.startswith("shipped: ")) or "none shipped yet"
        raise AgentError(f"agent '{agent}' is not astar, random, teleop, a shipped agent ({shipped}) "
                         "or a folder with agent.json")

    def set_agent(self, label: str) -> str:
        """Drive with the agent of this catalog label from the next tick (it loads in the background)."""
        self.refresh_agents()
        if label not in self._agent_catalog:
            return self.say(f"unknown agent '{label}'", "warn")
        return self._request_agent(label)

    def _request_agent(self, label: str, quiet: bool = False) -> str:
        kind, folder = self._agent_catalog[label]

        def load() -> None:
            try:
                agent = self._build_agent(kind, folder)
            except Exception as exc:  # noqa: BLE001 - a corrupt agent is a message, not a crash
                log.exception("agent %s failed to load", label)
                self.say(f"agent {label} did not load: {exc}", "error")
                return
            mtime = _mtime(folder) if kind == "live" else 0.0
            self._loaded.append((label, agent, (label, folder, mtime) if kind == "live" else None))

        self._loader.submit(load)
        return "" if quiet else self.say(f"agent {label}: loading, drives from its next step")

    def _build_agent(self, kind: str, folder: Optional[Path]):
        from agents.astar import PAPER_ASTAR, AStarAgent
        from agents.evaluate import RandomAgent

        if kind == "astar":
            return AStarAgent(cfg=PAPER_ASTAR)
        if kind == "random":
            return RandomAgent(self.seed)
        if kind == "teleop":
            return TeleopAgent()
        import torch

        torch.set_num_threads(1)  # the playback's forward pass must not fight training for cores
        from agents.store import load_policy

        return load_policy(Path(folder), self.env.observation_space, self.env.action_space, name=Path(folder).name)

    def _swap_agent(self) -> None:
        """In the playback thread: take a freshly loaded agent."""
        while self._loaded:
            label, agent, live = self._loaded.popleft()
            fresh = self.agent is None
            self.agent = agent
            same = label == self.agent_label
            self.agent_label = label
            self._live = live
            agent.reset(self.env)
            self._update_astar_path()
            if fresh:
                self.say(f"driving with {label}")
            elif same and live is not None:
                pass  # a hot-reloaded live policy: no need to say so every time
            else:
                self.say(f"now driving with {label}")
            self.versions.agents += 1

    def _watch_live(self) -> None:
        """Hot-load the training run's latest policy (its ``live/`` folder) when it changes."""
        tr = self.trainer
        if tr is None or not tr.status.active or not tr.status.run:
            return
        live_dir = tr.run_folder() / "live"
        if not (live_dir / "agent.json").is_file():
            return
        label = f"training: {tr.status.run} (live)"
        if label not in self._agent_catalog:
            self.refresh_agents()
        if self._live is not None and self._live[0] == label:
            mtime = _mtime(live_dir)
            if mtime > self._live[2]:
                self._live = (label, live_dir, mtime)  # asked for once per new snapshot
                self._request_agent(label, quiet=True)
        elif self.drive_live and getattr(self, "_auto_live_for", None) != tr.status.run:
            self._auto_live_for = tr.status.run
            self._request_agent(label, quiet=True)
            self.say(f"the rover now drives the latest policy of {tr.status.run} (reloaded as it trains)")

    # ================================================================ training
    def _training_changed(self, status) -> None:
        """TrainingManager listener (its watcher thread): bump versions, refresh agents at the end."""
        self.versions.training += 1
        if status.state in ("done", "stopped", "error"):
            self._cmds.append(self._training_finished)

    def _training_finished(self) -> None:
        tr = self.trainer
        self.refresh_agents()
        st = tr.status
        if st.state == "error":
            self.say(f"training {st.run} crashed: {st.error} (the lab keeps running; see the log)", "error")
        else:
            self.say(f"training {st.run}: {st.message}")
        final = f"trained: {st.run}"
        if self._live is not None and self._live[0].startswith(f"training: {st.run}"):
            if final in self._agent_catalog:
                self._request_agent(final, quiet=True)
                self.say(f"the rover now drives the final policy {final}")
            self._live = None
        self.refresh_agents()

    def _ensure_trainer(self):
        if self.trainer is None:
            from .trainer import TrainingManager

            self.trainer = TrainingManager(self.runs_dir)
        if self.trainer.on_change is None:
            self.trainer.on_change = self._training_changed
        return self.trainer

    def train(self, algo: str, preset: str, timesteps: int, stages: str = "current", n_envs: Optional[int] = None) -> str:
        """Start training beside the server (a child process); returns the message."""
        tr = self._ensure_trainer()
        if stages == "current":
            st = ["scene3" if self.stage == DEM_STAGE else self.stage]
        elif stages == "curriculum":
            st = list(TRAIN_STAGES)
        else:
            return self.say(f"unknown stages choice {stages!r}; use current or curriculum", "warn")
        try:
            run = tr.start(algo, preset, int(timesteps), st, mode="kinematic", small=self.small,
                           overrides=self.user_overrides(), seed=self.seed, n_envs=n_envs)
        except ValueError as exc:
            return self.say(str(exc), "warn")
        note = " (a loaded DEM cannot be trained on from here: training on scene3)" if self.stage == DEM_STAGE else ""
        return self.say(f"training {run}: {algo} ({preset}) for {int(timesteps):,} steps on {', '.join(st)}, "
                        f"kinematic mode, in a separate process{note}")

    def stop_training(self) -> str:
        if self.trainer is None:
            return "no training is running"
        return self.say(self.trainer.stop())

    def save_agent(self, name: str) -> str:
        """Copy the current policy agent (or the last trained one) into ``<runs>/agents/<name>``."""
        name = str(name).strip()
        if not SAVE_NAME.match(name):
            return self.say("a name is 1-40 letters, digits, '-' or '_', starting with a letter or digit", "warn")
        dest = self.runs_dir / "agents" / name
        if dest.exists():
            return self.say(f"an agent named '{name}' already exists; choose another name", "warn")
        src: Optional[Path] = None
        kind, folder = self._agent_catalog.get(self.agent_label, ("", None))
        if kind in ("folder", "live") and not self.agent_label.startswith(("shipped: ", "saved: ")):
            src = Path(folder)
        elif self.trainer is not None and self.trainer.finished_runs:
            src = self.trainer.run_folder(self.trainer.finished_runs[-1])
        if src is None or not (src / "agent.json").is_file():
            return self.say("nothing to save yet: train an agent first (Train tab)", "warn")

        def copy() -> None:
            try:
                tmp = dest.with_name(f".{name}.tmp")
                shutil.rmtree(tmp, ignore_errors=True)
                tmp.mkdir(parents=True)
                shutil.copy2(src / "policy.pt", tmp / "policy.pt")
                info = json.loads((src / "agent.json").read_text())
                info["saved_as"] = name
                info["saved_from"] = src.name if src.name != "live" else f"{src.parent.name}/live"
                (tmp / "agent.json").write_text(json.dumps(info, indent=2) + "\n")
                tmp.rename(dest)
                self.refresh_agents()
                self.say(f"saved agent '{name}' (from {info['saved_from']}); pick it as 'saved: {name}'")
            except Exception as exc:  # noqa: BLE001
                log.exception("save failed")
                self.say(f"saving '{name}' failed: {exc}", "error")

        self._jobs.submit(copy)
        return f"saving '{name}'…"

    # ================================================================ compare
    def compare(self) -> str:
        """PPO, DQN and A* from this episode's start and goal, in the background (own env)."""
        if self.compare_state == "running":
            return "a comparison is already running"
        self.compare_state = "running"
        self.versions.compare += 1

        def capture() -> None:
            env = self.env
            task = dict(cfg=env.cfg, hm=env.hm, start=env.start.copy(), goal=env.goal.copy(), seed=self.seed)
            self._jobs.submit(self._run_compare, task)

        self._cmds.append(capture)
        return self.say("compare: PPO, DQN and A* from this episode's start and goal…")

    def _pick_policy(self, algo: str) -> tuple[Optional[str], Optional[Path]]:
        """The most recent agent of this algorithm: trained here, saved here, then shipped."""
        self.refresh_agents()
        kind, folder = self._agent_catalog.get(self.agent_label, ("", None))
        if kind in ("folder", "live") and _agent_info(folder).get("algo") == algo:
            return self.agent_label, Path(folder)
        for prefix in ("trained: ", "saved: ", "shipped: ", "training: "):
            cands = [(k, v[1]) for k, v in self._agent_catalog.items()
                     if k.startswith(prefix) and _agent_info(v[1]).get("algo") == algo]
            if cands:
                return max(cands, key=lambda kv: _mtime(kv[1]))
        return None, None

    def _run_compare(self, task: dict[str, Any]) -> None:
        from agents.astar import PAPER_ASTAR, AStarAgent
        from agents.evaluate import PAPER_TABLE5, run_episode
        from agents.metrics import aggregate
        from agents.store import load_policy
        from lunar_env.env import LunarRoverEnv

        out: dict[str, Any] = {"agents": {}, "paths": {}, "planned": None, "missing": {}, "paper": PAPER_TABLE5,
                               "stage": self.stage_label(), "start": task["start"], "goal": task["goal"],
                               "mode": task["cfg"].mode}
        env = None
        try:
            env = LunarRoverEnv(config=task["cfg"], heightmap=task["hm"])
            for key, algo in (("ppo", "ppo"), ("dqn", "dqn"), ("astar", None)):
                if algo is None:
                    agent, label = AStarAgent(cfg=PAPER_ASTAR), ASTAR
                else:
                    label, folder = self._pick_policy(algo)
                    if folder is None:
                        out["missing"][key] = f"no {algo.upper()} agent yet: train one (Train tab, algorithm {algo})"
                        continue
                    agent = load_policy(folder, env.observation_space, env.action_space, name=folder.name)
                self.say(f"compare: {_NAMES[key]} ({label}) driving…")
                rec = run_episode(env, agent, task["seed"], None,
                                  options={"start": task["start"], "goal": task["goal"]}, record_path=True)
                out["agents"][key] = {"label": label, **aggregate([rec]), "termination": rec["termination"]}
                out["paths"][key] = rec["path"]
                if key == "astar" and "planned_path" in rec:
                    out["planned"] = rec["planned_path"]
            self.compare_result = out
            done = ", ".join(f"{_NAMES[k]} {v['termination']}" for k, v in out["agents"].items())
            self.say(f"compare done: {done}")
        except Exception as exc:  # noqa: BLE001
            log.exception("compare failed")
            self.say(f"compare failed: {exc}", "error")
        finally:
            if env is not None:
                env.close()
            self.compare_state = "idle"
            self.versions.compare += 1

    # ================================================================ playback loop
    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        last_live_check = 0.0
        while not self._stop.is_set():
            try:
                self._tick()
                now = time.monotonic()
                if now - last_live_check > 1.0:
                    last_live_check = now
                    self._watch_live()
            except Exception as exc:  # noqa: BLE001 - playback must survive anything an agent does
                log.exception("playback tick failed")
                self.paused = True
                self.error = f"{type(exc).__name__}: {exc}"
                self.say(f"playback stopped by an error: {self.error}; paused (Reset to continue)", "error")
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()  # fell behind (a map build, say): don't try to catch up

    def _tick(self) -> None:
        while self._cmds:
            self._cmds.popleft()()
        self._swap_agent()
        if self.agent is None:
            return
        if self._hold > 0:  # linger on the last frame of an episode so viewers see how it ended
            self._hold -= 1
            if self._hold == 0:
                self._new_episode()
            return
        n = 0
        if self._steps_requested > 0:
            n, self._steps_requested = 1, self._steps_requested - 1
        elif not self.paused:
            self._budget = min(self._budget + self.speed / self.rate_hz, 10.0)
            n = int(self._budget)
            self._budget -= n
        if isinstance(self.agent, TeleopAgent):
            n = min(n, self.agent.pending)
        for _ in range(n):
            self._count_step()
            if self._step():
                break
        if n:
            if getattr(self.agent, "name", "") == "astar" and getattr(self.agent, "path_xy", None) is not self._astar_src:
                self._update_astar_path()  # A* replanned
            self._publish()

    def _count_step(self) -> None:
        """Control steps per second actually played (the header shows it)."""
        now = time.monotonic()
        self._step_times.append(now)
        while self._step_times and now - self._step_times[0] > 5.0:
            self._step_times.popleft()

    def steps_per_s(self) -> float:
        t = list(self._step_times)
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 2 and t[-1] > t[0] else 0.0

    def _step(self) -> bool:
        """One control step; returns True when the episode ended."""
        action = int(self.agent.act(self.obs, self.env))
        self.obs, reward, term, trunc, info = self.env.step(action)
        self.action = action
        self.stats.add(info, reward)
        if term or trunc:
            rec = self.stats.finish(info)
            rec.update(episode=self.episode, seed=self.seed, agent=self.agent_label, stage=self.env.cfg.name,
                       mode=self.env.cfg.mode)
            self.history.append(rec)
            del self.history[:-1000]
            self.versions.episode += 1
            ok = "reached the goal" if rec["success"] else f"ended: {rec['termination']}"
            self.say(f"episode {self.episode} ({self.agent_label}) {ok} after {rec['steps']} steps, "
                     f"path {rec['path_length_m']:.1f} m, return {rec['return']:.1f}")
            self._hold = max(1, int(0.5 * self.rate_hz))
            return True
        return False

    def _new_episode(self, abandon: bool = False) -> None:
        self._hold = 0
        old_hm = self.env.hm
        self.obs, info = self.env.reset(seed=self.next_seed)
        self.seed = self.next_seed
        self.next_seed += 1
        self.episode += 1
        if self.env.hm is not old_hm:
            self.heightmap = self.env.hm
            self.versions.map += 1
        self.stats.start(info)
        if self.agent is not None:
            self.agent.reset(self.env)
        self._update_astar_path()
        self._publish()

    def _update_astar_path(self) -> None:
        """The A* path to draw: the A* agent's own plan, or a plan made for display."""
        path = getattr(self.agent, "path_xy", None) if getattr(self.agent, "name", "") == "astar" else None
        self._astar_src = path
        if path is None and self.show_astar:
            from agents.astar import PlanningError, plan

            try:
                path = plan(self.env.hm, self.env.state_rover.position[:2], self.env.goal).waypoints
            except PlanningError as exc:
                self.say(f"A*: {exc}", "warn")
                path = None
        if path is None or len(path) < 2:
            self.astar_path = None
        else:
            self.astar_path = drape(self.env.hm, np.asarray(path, np.float64), 0.12)
        self.versions.paths += 1

    def wait_frame(self, seq: int, timeout: float) -> "Frame":
        """The latest frame, waiting up to ``timeout`` s for one newer than ``seq``."""
        with self._frame_cv:
            self._frame_cv.wait_for(lambda: self.frame.seq != seq, timeout)
            return self.frame

    def _publish(self) -> None:
        self._seq += 1
        r = self.env.cfg.reward
        frame = Frame(
            seq=self._seq,
            snap=self.env.snapshot(),
            episode=self.episode,
            seed=self.seed,
            agent=self.agent_label,
            action=self.action,
            paused=self.paused,
            max_steps=self.env.cfg.max_steps,
            reward=dataclasses.asdict(r),
            map_version=self.versions.map,
        )
        with self._frame_cv:
            self.frame = frame
            self._frame_cv.notify_all()


# ---------------------------------------------------------------------- helpers
def drape(hm, xy: np.ndarray, lift: float, spacing: float = 1.0) -> np.ndarray:
    """Polyline ``xy`` (N, 2) resampled every ``spacing`` m and set ``lift`` m above the terrain."""
    pts = [xy[0]]
    for a, b in zip(xy[:-1], xy[1:]):
        n = max(1, int(math.ceil(math.hypot(*(b - a)) / spacing)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        pts.extend(a + (b - a) * t)
    p = np.asarray(pts)
    z = np.asarray(hm.height_at(p[:, 0], p[:, 1])) + lift
    return np.column_stack([p, z])


def list_agents(root: Path) -> dict[str, Path]:
    """Saved agents directly under ``root`` (name → folder), as ``agents.store.list_agents``.

    Not imported from there: ``agents.store`` imports torch, 2-7 s on a 2-core laptop,
    which would sit between ``lunar-demo serve`` and the first view. Torch loads later,
    on the loader thread, when a policy is picked.
    """
    root = Path(root)
    if not root.is_dir():
        return {}
    return {m.parent.name: m.parent for m in sorted(root.glob("*/agent.json"))}


def shipped_agents_dir() -> Path:
    from importlib import resources

    return Path(str(resources.files("assets").joinpath("agents")))


def _mtime(folder: Optional[Path]) -> float:
    try:
        return (Path(folder) / "agent.json").stat().st_mtime
    except (OSError, TypeError):
        return 0.0


#: The lab starts with a shipped agent only if its evaluation on the stage reached this.
INITIAL_AGENT_MIN_SUCCESS = 0.9


def _eval_success(folder: Any, stage: str) -> float:
    """Best success rate in the agent folder's ``eval_<stage>_*.json`` files (0 if none)."""
    best = 0.0
    for f in Path(folder).glob(f"eval_{stage}_*.json"):
        try:
            best = max(best, float(json.loads(f.read_text()).get("success_rate", 0.0)))
        except (OSError, ValueError, TypeError, AttributeError):
            continue
    return best


def _agent_info(folder: Optional[Path]) -> dict[str, Any]:
    if folder is None:
        return {}
    try:
        return json.loads((Path(folder) / "agent.json").read_text())
    except (OSError, ValueError):
        return {}
