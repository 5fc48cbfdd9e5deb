"""``LabSession``: one rover, one agent, episode after episode, for every browser at once.

The session is the lab's front desk. It puts together, each in its own module:

- :class:`app.playback.Playback`, the only thread that touches the env: it takes
  commands from one queue and publishes :class:`~app.playback.Frame` s;
- :class:`app.lab_settings.LabSettings`, the one pending ``EnvConfig`` that the playback
  hands to the env at every reset;
- :class:`app.catalog.AgentCatalog`, the agents by label, their loading and hot-reload;
- :class:`app.jobs.Jobs`, the comparison, saving and training.

The viewer's callbacks call the methods here: each validates its input, queues a command
or changes the pending settings, and returns a one-line message ("applies at the next
reset"). Nothing slow runs in a callback.

Agents come only from the shipped folder and from the server's runs folder; the browser
picks them by label from :meth:`LabSession.agent_options`, never by path.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Optional

from lunar_demo.curricula import TRAIN_STAGES
from lunar_env.config import ConfigError, EnvConfig, merge_overrides, validate

from . import playback as pb
from .bulletin import Bulletin
from .catalog import ASTAR, TELEOP_ACTIONS, AgentCatalog, TeleopAgent
from .jobs import Jobs
from .lesson_view import LessonDesk, apply_lesson
from .lab_settings import CHOICES, SETTINGS, LabSettings, value_of  # noqa: F401 - the lab's view of the table
from .playback import Frame  # noqa: F401 - what the viewer draws

DEM_STAGE = "loaded DEM"
__all__ = ["ASTAR", "CHOICES", "DEM_STAGE", "SETTINGS", "Frame", "LabSession"]


class LabSession:
    """The lab's single run: env, agent, playback, settings, agents, jobs.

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

    def __init__(self, stage: str = "scene2", agent: str = "auto", mode: str = "physics", small: bool = False,
                 dem=None, runs_dir: Path | str = "runs/serve", rate_hz: float = 20.0, seed: int = 0,
                 map_seed: Optional[int] = 0, trainer=None) -> None:
        from lunar_demo.curricula import stage_names
        from lunar_env.env import LunarRoverEnv

        self.small = bool(small)
        self.runs_dir = Path(runs_dir)
        self.dem = dem
        self.stages = list(stage_names()) + ([DEM_STAGE] if dem is not None else [])
        if stage not in self.stages:
            raise ConfigError(f"unknown stage '{stage}'; valid stages are: {', '.join(self.stages)}")
        if mode not in CHOICES["mode"]:
            raise ConfigError(f"unknown mode '{mode}'; use physics or kinematic")
        self.bulletin = Bulletin()
        self.versions, self.messages, self.say = self.bulletin.versions, self.bulletin.messages, self.bulletin.say

        # The env and its first episode are made here, synchronously: the viewer draws
        # the terrain and the rover from them before anything slow (torch) is imported.
        cfg = validate(dataclasses.replace(self._stage_config(stage), mode=mode))
        env = LunarRoverEnv(config=cfg, heightmap=self._dem_map() if stage == DEM_STAGE else None, map_seed=map_seed)
        self.settings_model = LabSettings(cfg)
        obs, info = env.reset(seed=int(seed))
        self.catalog = AgentCatalog(self.runs_dir, env, self.bulletin,
                                    deliver=lambda label, agent, live: self.playback.put(pb.UseAgent(label, agent, live)))
        self.playback = pb.Playback(env, obs, info, int(seed), stage, self.settings_model, self.bulletin,
                                    on_agent=self.catalog.driving, every_s=self.catalog.watch_live, rate_hz=rate_hz)
        self.jobs = Jobs(self.runs_dir, self.catalog, self.bulletin, trainer)
        self.initial_agent = self.catalog.initial(agent, stage)
        self._preloaded = False
        self.lesson_desk = LessonDesk(self.stages)  # which lesson is on (app/lesson_view.py)
        self.plots_since: Optional[int] = None  # Metrics → Clear plots: plot the episodes after this one
        self.say(f"{self.stage_label()} ready: {self.heightmap.provenance.describe()}")

    # ================================================================ what the viewer reads
    env = property(lambda self: self.playback.env)
    frame = property(lambda self: self.playback.frame)
    heightmap = property(lambda self: self.playback.heightmap)
    stage = property(lambda self: self.playback.stage)
    history = property(lambda self: self.playback.history)
    agent = property(lambda self: self.playback.agent)
    agent_label = property(lambda self: self.playback.agent_label)
    action = property(lambda self: self.playback.action)
    paused = property(lambda self: self.playback.paused)
    speed = property(lambda self: self.playback.speed)
    seed = property(lambda self: self.playback.seed)
    next_seed = property(lambda self: self.playback.next_seed)
    show_astar = property(lambda self: self.playback.show_astar)
    astar_path = property(lambda self: self.playback.astar_path)
    trainer = property(lambda self: self.jobs.trainer)
    compare_result = property(lambda self: self.jobs.compare_result)
    compare_state = property(lambda self: self.jobs.compare_state)

    @property
    def drive_live(self) -> bool:
        return self.catalog.drive_live

    @drive_live.setter
    def drive_live(self, on: bool) -> None:
        self.catalog.drive_live = bool(on)

    def wait_frame(self, seq: int, timeout: float) -> Frame:
        return self.playback.wait_frame(seq, timeout)

    def steps_per_s(self) -> float:
        return self.playback.steps_per_s()

    def stage_label(self, stage: Optional[str] = None) -> str:
        s = stage or self.stage
        return f"{s} (small)" if self.small and s != DEM_STAGE else s

    # ================================================================ lifecycle
    def preload_agent(self) -> None:
        """Load the starting agent now, in this thread, so a corrupt one fails before serving.

        Raises:
            AgentError: its files are missing or corrupt, or it was made for other spaces.
        """
        self.playback.put(pb.UseAgent(self.initial_agent, self.catalog.build(self.initial_agent, self.seed)))
        self._preloaded = True

    def start(self) -> None:
        """Start the playback thread (the starting agent loads in the background unless preloaded)."""
        if not self._preloaded:
            self._preloaded = True
            self.catalog.request(self.initial_agent, self.seed)
        self.playback.start()

    def close(self) -> None:
        """Stop playback, jobs and training; release the env."""
        self.stop_ab()
        if self.__dict__.get("_sweeps") is not None:
            self._sweeps.close()
        if self.__dict__.get("_rescore") is not None:
            self._rescore.close()
        self.playback.stop()
        self.jobs.close()
        self.catalog.close()
        try:
            self.env.close()
        except Exception:  # noqa: BLE001 - closing twice is harmless
            pass

    # ================================================================ stages
    def _stage_config(self, stage: str) -> EnvConfig:
        from lunar_demo.curricula import load_stage

        if stage == DEM_STAGE:
            # A loaded DEM drives with scene3's task (the paper's real-terrain stage), the
            # goal shortened where the DEM is smaller than 1 km.
            cfg = load_stage("scene3")
            goal = min(cfg.goal_distance_m, 0.35 * min(self.dem.size_m))
            return validate(merge_overrides(cfg, {"name": "dem", "goal_distance_m": float(goal),
                                                  "description": f"loaded DEM: {self.dem.provenance.source}"}))
        return load_stage(stage, small=self.small)

    def _dem_map(self):
        """The loaded DEM as the env drives it: centred, heights relative to the mean."""
        hm = self.dem
        if hm.origin != (-hm.size_m[0] / 2, -hm.size_m[1] / 2):
            hm = hm.centered()
        return hm

    def set_stage(self, stage: str, settings: Optional[dict[str, Any]] = None) -> str:
        """Switch stage: a new map and a new episode (the old episode is abandoned); ``settings``
        (short name → value, e.g. a lesson's) go into the new stage's config."""
        if stage not in self.stages:
            return self.say(f"unknown stage '{stage}'; valid: {', '.join(self.stages)}", "warn")
        if stage == self.stage and self.settings_model.pending.name == self.env.cfg.name:
            return f"already on {self.stage_label(stage)}"
        try:
            cfg = validate(dataclasses.replace(self._stage_config(stage), mode=self.settings_model.pending.mode))
            if settings:
                staged = LabSettings(cfg)
                staged.change(settings)
                cfg = staged.pending
        except ConfigError as exc:
            return self.say(f"could not switch to {stage}: {exc}", "error")
        dem = stage == DEM_STAGE
        self.playback.put(pb.SwitchStage(stage, self.stage_label(stage), cfg, self._dem_map() if dem else None))
        return self.say(f"switching to {self.stage_label(stage)}: building its map, then a new episode…")

    # ================================================================ settings
    def settings(self) -> dict[str, Any]:
        """The settings that apply at the next reset (what the controls show)."""
        return self.settings_model.values()

    def configure(self, name: str, value: Any) -> str:
        """Change one setting from the next reset on; returns the message that says so."""
        if name not in SETTINGS:
            return self.say(f"unknown setting '{name}'", "warn")
        try:
            changed = self.settings_model.change({name: value})
        except ConfigError as exc:
            return self.say(str(exc), "warn")
        if not changed:
            return ""
        self.versions.settings += 1
        value = changed[name]
        shown = f"{value:g}" if isinstance(value, float) else value
        when = ("applies at the next reset" if value_of(self.env.cfg, SETTINGS[name][0]) != value
                else "back to the running value")
        return self.say(f"{name} = {shown}: {when} (episode {self.episode} keeps its settings; Reset applies it now)")

    def restore_paper(self) -> str:
        """Every lab setting back to the paper's value (from the next reset on)."""
        changed = self.settings_model.change(self.settings_model.paper_values())
        if not changed:
            return "the settings already are the paper's"
        self.versions.settings += 1
        shown = ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in changed.items())
        return self.say(f"the paper's values: {shown}; they apply at the next reset (Reset applies them now)")

    def user_overrides(self) -> dict[str, Any]:
        """The reward settings changed from the stage's defaults (passed on to training)."""
        return self.settings_model.reward_overrides(self._stage_config(self.stage))

    @property
    def episode(self) -> int:
        return self.playback.episode

    # ================================================================ playback control
    def set_paused(self, paused: bool) -> str:
        self.playback.put(pb.Pause(bool(paused)))
        return self.say("paused" if paused else "playing")

    def step_once(self) -> str:
        self.playback.put(pb.StepOnce())
        return "one step"

    def set_speed(self, steps_per_s: float) -> str:
        steps_per_s = float(steps_per_s)
        if not math.isfinite(steps_per_s) or not 0.5 <= steps_per_s <= 200:
            return self.say("speed must be between 0.5 and 200 steps/s", "warn")
        self.playback.put(pb.Speed(steps_per_s))
        return f"playback at {steps_per_s:g} control steps/s ({steps_per_s * 0.2:g}× real time)"

    def reset(self, seed: Optional[int] = None) -> str:
        """End the episode now and start a new one (applying pending settings)."""
        if seed is not None:
            seed = int(seed)
            if not 0 <= seed < 2**31:
                return self.say("seed must be between 0 and 2³¹ − 1", "warn")
        self.playback.put(pb.Reset(seed))
        return self.say(f"reset{'' if seed is None else f' with seed {seed}'}: new episode with the current settings")

    def teleop(self, command: str) -> str:
        if command not in TELEOP_ACTIONS:
            return self.say(f"unknown teleop command {command!r}", "warn")
        if not isinstance(self.agent, TeleopAgent):
            return self.say("pick 'keyboard / teleop' as the agent to drive by hand", "warn")
        self.playback.put(pb.Teleop(TELEOP_ACTIONS[command]))
        return f"teleop: {command}"

    def set_show_astar(self, on: bool) -> str:
        self.playback.put(pb.ShowPath(bool(on)))
        return "A* path shown" if on else "A* path hidden"

    # ================================================================ agents
    def refresh_agents(self) -> None:
        self.catalog.refresh()

    def agent_options(self) -> list[str]:
        return self.catalog.options()

    def set_agent(self, label: str) -> str:
        """Drive with the agent of this catalog label from the next tick (it loads in the background)."""
        self.catalog.refresh()
        if label not in self.catalog:
            return self.say(f"unknown agent '{label}'", "warn")
        self.catalog.request(label, self.seed)
        return self.say(f"agent {label}: loading, drives from its next step")

    # ================================================================ lessons and plots
    def apply_lesson(self, number: Any) -> str:
        """Set up lesson ``number``'s stage, agent, settings and camera (queued; app/lesson_view.py)."""
        return apply_lesson(self, number)

    def clear_plots(self) -> str:
        """Metrics → Clear plots: the charts start again from the next episode that ends."""
        h = self.history
        self.plots_since = int(h[-1]["episode"]) if h else 0
        return self.say("plots cleared: they start again with the next episode that ends")

    # ================================================================ jobs
    def train(self, algo: str, preset: str, timesteps: int, stages: str = "current", n_envs: Optional[int] = None) -> str:
        """Start training beside the server (a child process); returns the message."""
        if stages == "current":
            st = ["scene3" if self.stage == DEM_STAGE else self.stage]
        elif stages == "curriculum":
            st = list(TRAIN_STAGES)
        else:
            return self.say(f"unknown stages choice {stages!r}; use current or curriculum", "warn")
        note = " (a loaded DEM cannot be trained on from here: training on scene3)" if self.stage == DEM_STAGE else ""
        return self.jobs.train(algo, preset, timesteps, st, note, self.small, self.user_overrides(), self.seed, n_envs)

    def stop_training(self) -> str:
        return self.jobs.stop_training()

    def save_agent(self, name: str) -> str:
        """Copy the current policy agent (or the last trained one) into ``<runs>/agents/<name>``."""
        return self.jobs.save_agent(name, self.agent_label)

    def compare(self) -> str:
        """PPO, DQN and A* from this episode's start and goal, in the background (own env)."""
        if not self.jobs.start_compare():
            return "a comparison is already running"
        label, current = self.stage_label(), self.agent_label
        self.playback.put(pb.Capture(lambda task: self.jobs.compare(task, label, current)))
        return self.say("compare: PPO, DQN and A* from this episode's start and goal…")

    # ================================================================ side by side (app/ab.py)
    ab = None  # the A/B pair (app.ab.ABRun) last started, or None

    def start_ab(self, label: str, settings: Optional[dict[str, Any]] = None) -> str:
        """Run a second rover B (agent ``label``, ``settings`` on top of A's) on the same tasks."""
        from . import ab

        return ab.start(self, label, settings)

    def stop_ab(self) -> str:
        from . import ab

        return ab.stop(self)

    @property
    def sweeps(self):
        """The lab's sweep studies and the page's sweep (app/sweep_lab.py; made on first use)."""
        from .sweep_lab import lab_of

        return lab_of(self)

    # ================================================================ what-if re-scoring (app/rescore.py)
    rescore_paths_shown = True  # the candidate paths are drawn in the 3D view

    @property
    def rescore(self):
        """The what-if re-scorer (made on first use; its own thread plans and scores)."""
        if self.__dict__.get("_rescore") is None:
            from .rescore import Rescorer

            self._rescore = Rescorer(lambda: self.settings_model.pending, lambda: self.versions.settings)
        return self._rescore

    def rescore_observe(self, frame: Frame) -> None:
        """The viewer's frame for the re-scorer (an ended episode becomes its task unless pinned)."""
        self.rescore.observe(frame, self.heightmap, self.versions.map, self.stage_label())

    def set_rescore_pin(self, on: bool) -> str:
        self.rescore.pinned = bool(on)
        return ("re-scoring keeps this task: move α_s or A–D and watch the ranking" if on
                else "re-scoring takes each episode as it ends")

    def set_rescore_paths(self, on: bool) -> str:
        self.rescore_paths_shown = bool(on)
        return "re-scored paths drawn" if on else "re-scored paths hidden"

    # ================================================================ no silent switch, fine-tune (app/finetune.py)
    def drive_choice(self, choice: str) -> str:
        """The Train tab's 'Switch the rover to': the trained agent, the previous one, the stage's shipped one."""
        if choice == "trained agent":
            label = self.jobs.latest_trained()
            if label is None:
                return self.say("nothing trained here yet: Train or Fine-tune first", "warn")
        elif choice == "previous agent":
            label = self.catalog.previous
            if label is None:
                return self.say("no previous agent: the rover has driven only this one", "warn")
        elif choice == "stage's shipped agent":
            label = self.catalog.stage_agent("scene3" if self.stage == DEM_STAGE else self.stage)
            if label is None:
                return self.say(f"no shipped agent is made for {self.stage_label()}; A* (planner) drives any stage",
                                "warn")
        else:
            return self.say(f"unknown choice {choice!r}", "warn")
        if label == self.agent_label:
            return self.say(f"the rover already drives {label}")
        was = self.agent_label
        self.catalog.previous = was
        self.catalog.request(label, self.seed)
        return self.say(f"the rover drives {label} from its next step (was {was}; 'previous agent' brings it back)")

    def agent_stage_note(self) -> str:
        """'' when the driving agent suits the stage in view; else what it was trained on and the stage's agent."""
        stage = "scene3" if self.stage == DEM_STAGE else self.stage
        made = self.catalog.trained_for(self.agent_label)
        if not made or stage in made:
            return ""
        own = self.catalog.stage_agent(stage)
        offer = (f"{own} was made for it (Train tab: 'Switch the rover to' → stage's shipped agent)" if own
                 else "no shipped agent is made for it; A* (planner) drives any stage")
        return f"{self.agent_label} was trained on {', '.join(made)}, not on {self.stage_label()}: {offer}"

    def fine_tune(self, minutes: float, n_envs: Optional[int] = None) -> str:
        """Train the driving agent on for ``minutes`` on this stage under the pending settings (a new agent)."""
        stage = "scene3" if self.stage == DEM_STAGE else self.stage
        cfg = self.settings_model.pending if self.stage != DEM_STAGE else validate(merge_overrides(
            dataclasses.replace(self._stage_config("scene3"), mode=self.settings_model.pending.mode),
            self.user_overrides()))
        return self.jobs.fine_tune(self.agent_label, minutes, stage, self.small, self.user_overrides(), cfg, None,
                                   self.seed, n_envs)
