"""``Playback``: the only thread that touches the lab's env.

It ticks at a fixed rate (20 Hz). Each tick it applies the commands waiting in its one
queue (reset, stage switch, a newly loaded agent, pause, step, speed, teleop, the A*
overlay, a task capture for a comparison), steps the env with the agent's action (one
control step per tick by default, i.e. 4× real time), records the episode's metrics with
:class:`agents.metrics.EpisodeStats` and publishes a :class:`Frame`
(``env.snapshot()`` plus a few labels). Everything else in the lab only puts commands in
the queue and reads frames.

At every reset the playback hands the env the settings model's pending config
(:class:`app.lab_settings.LabSettings`): a change made during an episode applies from the
next one on.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import queue
import threading
import time
from typing import Any, Callable, Optional

import numpy as np

from lunar_demo.agents.agent import planned_path
from lunar_demo.agents.metrics import EpisodeStats
from lunar_env.config import EnvConfig

from .bulletin import Bulletin
from .lab_settings import LabSettings

log = logging.getLogger("lunar_demo.serve")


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


# ---------------------------------------------------------------------- commands
@dataclasses.dataclass(frozen=True)
class Reset:
    """End the episode now and start one with the pending settings (and this seed)."""

    seed: Optional[int] = None


@dataclasses.dataclass(frozen=True)
class SwitchStage:
    """Drive ``stage`` from a new episode on: its config, and a fixed map for a loaded DEM."""

    stage: str
    label: str  # how messages name it ("scene1 (small)")
    cfg: EnvConfig  # the stage's resolved config (scene3's for a loaded DEM)
    heightmap: Any = None  # a loaded DEM, or None for the stage's own maps


@dataclasses.dataclass(frozen=True)
class UseAgent:
    """Drive with this freshly loaded agent from the next step."""

    label: str
    agent: Any
    live: Optional[tuple] = None  # a training run's live policy: (label, folder, mtime)


@dataclasses.dataclass(frozen=True)
class Pause:
    paused: bool


@dataclasses.dataclass(frozen=True)
class StepOnce:
    pass


@dataclasses.dataclass(frozen=True)
class Speed:
    steps_per_s: float


@dataclasses.dataclass(frozen=True)
class Teleop:
    action: int


@dataclasses.dataclass(frozen=True)
class ShowPath:
    on: bool


@dataclasses.dataclass(frozen=True)
class Capture:
    """Hand ``reply`` this episode's task (config, map, start, goal, seed): a comparison's input."""

    reply: Callable[[dict[str, Any]], None]


class Playback:
    """The env, its agent and the episode loop; see the module docstring.

    Args:
        env: the lab's env, already reset once (its first episode is episode 1).
        obs, info: that first reset's observation and info.
        seed: the first episode's seed (episode k uses seed + k - 1 unless reset with another).
        stage: the stage the env is on.
        settings: the settings model whose pending config each reset applies.
        bulletin: counters and messages.
        on_agent: told ``live`` when an agent starts driving (the catalog's hot-reload).
        every_s: called about once a second from the loop (the catalog's live watch).
        rate_hz: ticks per second.
    """

    def __init__(self, env, obs, info, seed: int, stage: str, settings: LabSettings, bulletin: Bulletin,
                 on_agent: Callable[[Optional[tuple]], None] = lambda live: None,
                 every_s: Callable[[], None] = lambda: None, rate_hz: float = 20.0) -> None:
        self.env = env
        self.obs = obs
        self.settings = settings
        self.bulletin = bulletin
        self.versions = bulletin.versions
        self.on_agent, self.every_s = on_agent, every_s
        self.rate_hz = float(rate_hz)
        self.speed = self.rate_hz  # control steps per second
        self.stage = stage
        self.commands: queue.SimpleQueue = queue.SimpleQueue()
        self.history: list[dict[str, Any]] = []
        self.astar_path: Optional[np.ndarray] = None  # (N, 3) drawn A* path, or None
        self.show_astar = False
        self.paused = False
        self.error = ""
        self.building = ""  # the label of the stage whose map is being built ("" when none)
        self.agent: Any = None
        self.agent_label = "loading…"
        self.action: Optional[int] = None
        self.seed, self.next_seed, self.episode = int(seed), int(seed) + 1, 1
        self.heightmap = env.hm
        self.versions.map += 1
        self.stats = EpisodeStats(env.cfg.control_dt)
        self.stats.start(info)
        self._path_src = None
        self._steps_requested = 0
        self._budget = 0.0
        self._hold = 0
        self._seq = 0
        self._step_times: collections.deque[float] = collections.deque()
        self._frame_cv = threading.Condition()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._handlers = {Reset: self._on_reset, SwitchStage: self._on_stage, UseAgent: self._on_agent,
                          Pause: self._on_pause, StepOnce: self._on_step_once, Speed: self._on_speed,
                          Teleop: self._on_teleop, ShowPath: self._on_show_path, Capture: self._on_capture}
        self.publish()

    # ------------------------------------------------------------------ thread
    def put(self, command: Any) -> None:
        """Queue a command (any thread); the playback applies it at its next tick."""
        self.commands.put(command)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="lab-playback", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        last_watch = 0.0
        while not self._stop.is_set():
            try:
                self.tick()
                now = time.monotonic()
                if now - last_watch > 1.0:
                    last_watch = now
                    self.every_s()
            except Exception as exc:  # noqa: BLE001 - playback must survive anything an agent does
                log.exception("playback tick failed")
                self.paused = True
                self.error = f"{type(exc).__name__}: {exc}"
                self.bulletin.say(f"playback stopped by an error: {self.error}; paused (Reset to continue)", "error")
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()  # fell behind (a map build, say): don't try to catch up

    # ------------------------------------------------------------------ one tick
    def apply_commands(self) -> None:
        """Apply every queued command, in order."""
        while True:
            try:
                cmd = self.commands.get_nowait()
            except queue.Empty:
                return
            self._handlers[type(cmd)](cmd)

    def tick(self) -> None:
        """Apply the queued commands, then play this tick's control steps."""
        self.apply_commands()
        if self.agent is None:
            return
        if self._hold > 0:  # linger on the last frame of an episode so viewers see how it ended
            self._hold -= 1
            if self._hold == 0:
                self.new_episode()
            return
        n = 0
        if self._steps_requested > 0:
            n, self._steps_requested = 1, self._steps_requested - 1
        elif not self.paused:
            self._budget = min(self._budget + self.speed / self.rate_hz, 10.0)
            n = int(self._budget)
            self._budget -= n
        n = min(n, getattr(self.agent, "steps_left", n))  # teleop drives only the steps it was told
        for _ in range(n):
            self._count_step()
            if self.step():
                break
        if n:
            if planned_path(self.agent) is not self._path_src:
                self.update_path()  # the agent replanned
            self.publish()

    def step(self) -> bool:
        """One control step; returns True when the episode ended."""
        action = int(self.agent.act(self.obs, self.env))
        self.obs, reward, term, trunc, info = self.env.step(action)
        self.action = action
        self.stats.add(info, reward)
        if not (term or trunc):
            return False
        rec = self.stats.finish(info)
        rec.update(episode=self.episode, seed=self.seed, agent=self.agent_label, stage=self.env.cfg.name,
                   mode=self.env.cfg.mode, reward=dataclasses.asdict(self.env.cfg.reward))  # reward: app/series.py
        self.history.append(rec)
        del self.history[:-1000]
        self.versions.episode += 1
        ok = "reached the goal" if rec["success"] else f"ended: {rec['termination']}"
        self.bulletin.say(f"episode {self.episode} ({self.agent_label}) {ok} after {rec['steps']} steps, "
                          f"path {rec['path_length_m']:.1f} m, return {rec['return']:.1f}")
        self._hold = max(1, int(0.5 * self.rate_hz))
        return True

    def new_episode(self) -> None:
        """Reset the env with the pending settings and the next seed."""
        self._hold = 0
        old_hm = self.env.hm
        # The settings model's pending config goes to the env at the reset.
        self.obs, info = self.env.reset(seed=self.next_seed, options={"config": self.settings.pending})
        self.seed = self.next_seed
        self.next_seed += 1
        self.episode += 1
        if self.env.hm is not old_hm:
            self.heightmap = self.env.hm
            self.versions.map += 1
        self.stats.start(info)
        if self.agent is not None:
            self.agent.reset(self.env)  # no seed: the lab's agents sample as they always did
        self.update_path()
        self.publish()

    def _count_step(self) -> None:
        """Control steps per second actually played (the header shows it)."""
        now = time.monotonic()
        self._step_times.append(now)
        while self._step_times and now - self._step_times[0] > 5.0:
            self._step_times.popleft()

    def steps_per_s(self) -> float:
        t = list(self._step_times)
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 2 and t[-1] > t[0] else 0.0

    # ------------------------------------------------------------------ commands
    def _on_reset(self, cmd: Reset) -> None:
        if cmd.seed is not None:
            self.next_seed = cmd.seed
        self.new_episode()

    def _on_stage(self, cmd: SwitchStage) -> None:
        self.building = cmd.label  # the header says so while the new map is built
        try:
            self.env.configure(config=cmd.cfg, new_map=True)  # forgets the old stage's map
            if cmd.heightmap is not None:
                self.env.set_heightmap(cmd.heightmap)
            self.settings.replace(cmd.cfg)
            self.stage = cmd.stage
            self.versions.settings += 1
            self.new_episode()
            self.bulletin.say(f"stage {cmd.label}: {self.heightmap.provenance.describe()}")
        except Exception as exc:  # noqa: BLE001 - a bad DEM/stage must not stop playback
            log.exception("stage switch failed")
            self.bulletin.say(f"could not switch to {cmd.stage}: {exc}", "error")
        finally:
            self.building = ""

    def _on_agent(self, cmd: UseAgent) -> None:
        fresh = self.agent is None
        same = cmd.label == self.agent_label
        self.agent, self.agent_label = cmd.agent, cmd.label
        self.on_agent(cmd.live)
        cmd.agent.reset(self.env)
        self.update_path()
        if fresh:
            self.bulletin.say(f"driving with {cmd.label}")
        elif not (same and cmd.live is not None):  # a hot-reloaded live policy is not news
            self.bulletin.say(f"now driving with {cmd.label}")
        self.versions.agents += 1

    def _on_pause(self, cmd: Pause) -> None:
        self.paused = cmd.paused

    def _on_step_once(self, cmd: StepOnce) -> None:
        self._steps_requested += 1
        self.paused = True

    def _on_speed(self, cmd: Speed) -> None:
        self.speed = cmd.steps_per_s

    def _on_teleop(self, cmd: Teleop) -> None:
        if hasattr(self.agent, "command"):
            self.agent.command(cmd.action)

    def _on_show_path(self, cmd: ShowPath) -> None:
        self.show_astar = cmd.on
        self.update_path()

    def _on_capture(self, cmd: Capture) -> None:
        env = self.env
        cmd.reply(dict(cfg=env.cfg, hm=env.hm, start=env.start.copy(), goal=env.goal.copy(), seed=self.seed,
                        episode=self.episode))

    # ------------------------------------------------------------------ drawing
    def update_path(self) -> None:
        """The A* path to draw: the agent's own plan (``path_xy``), or a plan made for display."""
        path = planned_path(self.agent)
        self._path_src = path
        if path is None and self.show_astar:
            from lunar_demo.agents.astar import PlanningError, plan

            try:
                path = plan(self.env.hm, self.env.state_rover.position[:2], self.env.goal).waypoints
            except PlanningError as exc:
                self.bulletin.say(f"A*: {exc}", "warn")
                path = None
        if path is None or len(path) < 2:
            self.astar_path = None
        else:
            self.astar_path = drape(self.env.hm, np.asarray(path, np.float64), 0.12)
        self.versions.paths += 1

    def wait_frame(self, seq: int, timeout: float) -> Frame:
        """The latest frame, waiting up to ``timeout`` s for one newer than ``seq``."""
        with self._frame_cv:
            self._frame_cv.wait_for(lambda: self.frame.seq != seq, timeout)
            return self.frame

    def publish(self) -> None:
        self._seq += 1
        cfg = self.env.cfg
        snap = self.env.snapshot()
        own = getattr(self.agent, "depth_m", None)  # an agent with its own camera: show what it sees
        if own is not None and own.shape == snap["depth_m"].shape:
            snap["depth_m"] = own.copy()
        frame = Frame(seq=self._seq, snap=snap, episode=self.episode, seed=self.seed,
                      agent=self.agent_label, action=self.action, paused=self.paused, max_steps=cfg.max_steps,
                      reward=dataclasses.asdict(cfg.reward), map_version=self.versions.map)
        with self._frame_cv:
            self.frame = frame
            self._frame_cv.notify_all()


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
