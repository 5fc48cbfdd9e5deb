"""Side by side (A/B): a second rover on the same map and the same tasks, and a paired card.

The lab's own rover is A (the session's playback drives it). :class:`ABRun` adds B: its
own agent (any catalog label, the same one included) under its own settings (α_s, say),
in its own env on the *same* height map object, on the same tasks: every time A starts
an episode, B resets with A's seed, start and goal. One owner per env: the playback
thread keeps A's env, the A/B thread owns B's (made, stepped and closed there). The two
talk only through what the lab already has: A's published frames (read-only), A's
episode records, and the playback's ``Capture`` command, which hands over A's task.

Lock-step: B steps until it has taken as many control steps as A has in the episode
(so both rovers move together, paused when A is paused); once A's episode has ended, B
plays the rest of its own at up to ``catch_up`` steps per tick. When both episodes of a
task have ended, the pair goes on the :class:`PairCard`: success, path length, slip,
slip angle and max pitch/roll for A and for B, and once there are :data:`MIN_PAIRS`
pairs a verdict: McNemar's exact test on success (the one ``eval --against`` uses,
:func:`agents.stratify.paired`) and the mean paired differences with their standard
errors. A task A abandons (a reset, a stage switch) is dropped from the card.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import threading
import time
from typing import Any, Callable, Optional

import numpy as np

from .lab_settings import LabSettings

log = logging.getLogger("lunar_demo.serve")

#: Pairs before the card gives a verdict (fewer discordant tasks say nothing).
MIN_PAIRS = 10
#: The card's figures: (record key, label, format); slip and slip angle as measured in
#: physics mode, from the Eq. 6 model in kinematic mode (which measures no slip).
FIGURES = (("path_length_m", "path length [m]", ".1f"), ("slip", "slip rate", ".4f"),
           ("slip_angle", "slip angle [deg]", ".3f"), ("max_pitch_deg", "max pitch [deg]", ".2f"),
           ("max_roll_deg", "max roll [deg]", ".2f"))


def figures(rec: dict[str, Any], mode: str) -> dict[str, float]:
    """The card's figures of one episode record (slip measured in physics, model in kinematic)."""
    src = "measured" if mode == "physics" else "model"
    return {"success": float(bool(rec["success"])), "path_length_m": float(rec["path_length_m"]),
            "slip": float(rec[f"slip_rate_{src}"]), "slip_angle": float(rec[f"slip_angle_{src}_deg"]),
            "max_pitch_deg": float(rec["max_pitch_deg"]), "max_roll_deg": float(rec["max_roll_deg"])}


class PairCard:
    """A and B's episodes on the same tasks, pair by pair, and the paired verdict."""

    def __init__(self) -> None:
        self.pairs: list[dict[str, Any]] = []  # {"stage", "seed", "mode", "a", "b"} (figures)
        self._lock = threading.Lock()

    def add(self, stage: str, seed: int, mode: str, rec_a: dict[str, Any], rec_b: dict[str, Any]) -> None:
        with self._lock:
            self.pairs.append({"stage": stage, "seed": int(seed), "mode": mode,
                               "a": figures(rec_a, mode), "b": figures(rec_b, mode)})

    def __len__(self) -> int:
        return len(self.pairs)

    def counts(self) -> dict[str, Any]:
        """Episodes, successes of each and the 2×2 table of the pairs so far."""
        with self._lock:
            pairs = list(self.pairs)
        sa = [p["a"]["success"] > 0 for p in pairs]
        sb = [p["b"]["success"] > 0 for p in pairs]
        return {"episodes": len(pairs), "success_a": sum(sa), "success_b": sum(sb),
                "both": sum(a and b for a, b in zip(sa, sb)), "only_a": sum(a and not b for a, b in zip(sa, sb)),
                "only_b": sum(b and not a for a, b in zip(sa, sb)),
                "neither": sum(not a and not b for a, b in zip(sa, sb))}

    def means(self) -> dict[str, dict[str, float]]:
        """Per figure: mean of A, of B, the mean paired difference A − B and its standard error."""
        with self._lock:
            pairs = list(self.pairs)
        out: dict[str, dict[str, float]] = {}
        for key in ("success",) + tuple(k for k, _, _ in FIGURES):
            a = np.array([p["a"][key] for p in pairs], np.float64)
            b = np.array([p["b"][key] for p in pairs], np.float64)
            d = a - b
            se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan
            out[key] = {"a": float(a.mean()) if len(a) else math.nan, "b": float(b.mean()) if len(b) else math.nan,
                        "diff": float(d.mean()) if len(d) else math.nan, "se": se}
        return out

    def verdict(self, min_pairs: int = MIN_PAIRS) -> Optional[dict[str, Any]]:
        """McNemar's exact test on success (``agents.stratify.paired``), or None below ``min_pairs``."""
        from lunar_demo.agents.stratify import paired

        with self._lock:
            pairs = list(self.pairs)
        if len(pairs) < min_pairs:
            return None
        # Pair k is its own task (the same seed may come back after a reset with that seed).
        recs_a = [{"stage": p["stage"], "seed": p["seed"], "map_seed": k, "success": p["a"]["success"] > 0}
                  for k, p in enumerate(pairs)]
        recs_b = [{**r, "success": p["b"]["success"] > 0} for r, p in zip(recs_a, pairs)]
        return paired(recs_a, recs_b)


def b_config(cfg, settings: dict[str, Any]):
    """A's config with B's lab settings on top (short names: alpha_s, theta_max, …).

    Raises:
        ConfigError: an unknown name or a value out of range (the message says which).
    """
    model = LabSettings(cfg)
    model.change(settings)
    return model.pending


@dataclasses.dataclass(frozen=True)
class BFrame:
    """What the viewer draws of B: its pose and trail (plain arrays), and labels."""

    seq: int
    episode: int  # A's episode number this B episode shares
    position: np.ndarray
    rotation: np.ndarray
    path: np.ndarray  # (N, 3)
    done: bool
    termination: str


@dataclasses.dataclass
class _Episode:
    episode: int  # A's episode number (the task's)
    seed: int
    stage: str
    done: bool = False
    closed: bool = False
    rec: Optional[dict[str, Any]] = None


class ABRun:
    """B's env, agent and episode loop, in lock-step with the lab's rover; see the module docstring.

    Args:
        session: the lab (its latest ``frame``, its episode ``history``, its ``playback``'s queue).
        label: B's agent label (shown on the card).
        agent: B's agent (an :class:`agents.agent.Agent`), or None to ``build`` it on the A/B thread.
        build: makes B's agent (a policy loads torch: seconds, off the browser's callback).
        settings: B's lab settings on top of A's config (``{"alpha_s": 0.0}``).
        catch_up: most B steps per tick once A's episode has ended.
        rate_hz: ticks per second of the A/B thread.
    """

    def __init__(self, session, label: str, agent=None, settings: Optional[dict[str, Any]] = None,
                 catch_up: int = 10, rate_hz: float = 20.0, build: Optional[Callable[[], Any]] = None) -> None:
        self.session = session
        self.label = label
        self.agent = agent
        self.build = build
        self.settings = dict(settings or {})
        self.catch_up = int(catch_up)
        self.rate_hz = float(rate_hz)
        self.card = PairCard()
        self.env = None
        self.obs = None
        self.ep: Optional[_Episode] = None
        self.frame: Optional[BFrame] = None
        self.error = ""
        self.version = 0  # bumps when the card changes
        self._stats = None
        self._tasks: queue.SimpleQueue = queue.SimpleQueue()
        self._pending: Optional[tuple[int, dict[str, Any]]] = None
        self._asked: Optional[int] = None
        self._seq = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="lab-ab", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        else:
            self.close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        try:
            if self.agent is None:
                self.agent = self.build()
            while not self._stop.is_set():
                t = time.monotonic()
                self.tick()
                self._stop.wait(max(0.0, period - (time.monotonic() - t)))
        except Exception as exc:  # noqa: BLE001 - B's failure must not take the lab down
            log.exception("A/B stepping failed")
            self.error = f"{type(exc).__name__}: {exc}"
            self.session.say(f"A/B stopped by an error: {self.error}", "error")
        finally:
            self.close()

    def close(self) -> None:
        if self.env is not None:
            try:
                self.env.close()
            except Exception:  # noqa: BLE001 - closing twice is harmless
                pass
            self.env = None

    # ------------------------------------------------------------------ one tick
    def tick(self) -> None:
        """Ask for A's task when A starts an episode, step B towards A's step, pair finished tasks."""
        f = self.session.frame
        self._ask_task(f)
        self._take_tasks()
        ep = self.ep
        if ep is not None and not ep.closed:
            rec_a = self._a_record(ep)
            if f.episode != ep.episode and rec_a is None:
                ep.closed = True  # A abandoned this task (a reset, a stage switch): no pair
            elif self._pending is not None and self._pending[1]["hm"] is not self.env.hm:
                ep.closed = True  # A is on another map now
            else:
                if not ep.done:
                    target = self.env.cfg.max_steps if (rec_a is not None or f.episode != ep.episode) \
                        else int(f.snap["step"])
                    self._play(min(max(0, target - self.env.step_count), self.catch_up))
                if ep.done and rec_a is not None:
                    self.card.add(ep.stage, ep.seed, self.env.cfg.mode, rec_a, ep.rec)
                    ep.closed = True
                    self.version += 1
        if (self.ep is None or self.ep.closed) and self._pending is not None:
            episode, task = self._pending
            self._pending = None
            self._new_episode(episode, task)

    def _ask_task(self, f) -> None:
        """Have the playback hand over A's task (on its thread) once per A episode."""
        if self.ep is not None and self.ep.episode == f.episode:
            return
        if self._pending is not None and self._pending[0] == f.episode:
            return
        if self._asked == f.episode:
            return
        from .playback import Capture

        self._asked = f.episode
        episode, seed = f.episode, f.seed
        self.session.playback.put(Capture(lambda task: self._tasks.put((episode, seed, task))))

    def _take_tasks(self) -> None:
        while True:
            try:
                episode, seed, task = self._tasks.get_nowait()
            except queue.Empty:
                return
            if task["seed"] != seed:  # A had moved on when the playback answered: ask again
                self._asked = None
                continue
            if self._pending is None or episode > self._pending[0]:
                self._pending = (episode, task)

    def _a_record(self, ep: _Episode) -> Optional[dict[str, Any]]:
        """A's record of this task, once A's episode has ended (None before, or if abandoned)."""
        for rec in reversed(self.session.history[-20:]):
            if rec.get("episode") == ep.episode and rec.get("seed") == ep.seed:
                return rec
        return None

    def _new_episode(self, episode: int, task: dict[str, Any]) -> None:
        """Reset B on A's task: the same map object, seed, start and goal; B's settings on top."""
        from lunar_demo.agents.metrics import EpisodeStats
        from lunar_env.env import LunarRoverEnv

        cfg = b_config(task["cfg"], self.settings)
        if self.env is None or self.env.hm is not task["hm"] or self.env.cfg.mode != cfg.mode:
            self.close()
            self.env = LunarRoverEnv(config=cfg, heightmap=task["hm"])
        self.obs, info = self.env.reset(seed=int(task["seed"]), options={
            "config": cfg, "start": np.asarray(task["start"]), "goal": np.asarray(task["goal"])})
        self._stats = EpisodeStats(cfg.control_dt)
        self._stats.start(info)
        self.agent.reset(self.env)
        self.ep = _Episode(episode, int(task["seed"]), cfg.name)
        self._publish("")

    def _play(self, n: int) -> None:
        term = ""
        for _ in range(n):
            action = int(self.agent.act(self.obs, self.env))
            self.obs, reward, done, trunc, info = self.env.step(action)
            self._stats.add(info, reward)
            if done or trunc:
                self.ep.rec = self._stats.finish(info)
                self.ep.done = True
                term = self.ep.rec["termination"]
                break
        if n:
            self._publish(term)

    def _publish(self, termination: str) -> None:
        st = self.env.state_rover
        self._seq += 1
        self.frame = BFrame(seq=self._seq, episode=self.ep.episode, position=st.position.copy(),
                            rotation=st.rotation.copy(), path=np.array(self.env.path), done=self.ep.done,
                            termination=termination)

    # ------------------------------------------------------------------ reading
    def task(self) -> Optional[dict[str, Any]]:
        """B's current task (seed, start, goal) for checks; None before its first episode."""
        if self.env is None or self.ep is None:
            return None
        return {"episode": self.ep.episode, "seed": self.ep.seed, "start": self.env.start.copy(),
                "goal": self.env.goal.copy()}


# ---------------------------------------------------------------------- the session's A/B
def start(session, label: str, settings: Optional[dict[str, Any]] = None) -> str:
    """Start (or restart) A/B with B = ``label`` under ``settings``; returns the message."""
    from lunar_env.config import ConfigError

    from .catalog import TELEOP

    session.catalog.refresh()
    if label not in session.catalog:
        return session.say(f"unknown agent '{label}' for B", "warn")
    if label == TELEOP:
        return session.say("B cannot be driven by hand: pick a policy, A* or random for B", "warn")
    lab = session.settings()
    try:
        b_config(session.settings_model.pending, dict(settings or {}))
    except ConfigError as exc:
        return session.say(f"B's settings: {exc}", "warn")
    settings = {k: v for k, v in (settings or {}).items() if lab.get(k) != v}  # what B changes
    if label == session.agent_label and not settings:
        return session.say(f"B would be A: the same agent ({label}) with the same settings drives A's path exactly, "
                           "and its cyan rover would hide A's. Pick another agent for B or change B's α_s", "warn")
    stop(session, quiet=True)
    seed = session.seed
    run = ABRun(session, label, None, settings, build=lambda: session.catalog.build(label, seed))
    session.ab = run
    run.start()
    shown = settings_text(settings)
    return session.say(f"A/B: B = {label}" + (f" with {shown}" if shown else "") +
                       " joins from the rover's next episode, on the same tasks (cyan rover)")


def settings_text(settings: dict[str, Any]) -> str:
    """``{"alpha_s": 0.0}`` → ``"α_s = 0"``."""
    name = {"alpha_s": "α_s", "theta_max": "θ_max", "phi_max": "φ_max"}
    return ", ".join(f"{name.get(k, k)} = {v:g}" if isinstance(v, float) else f"{name.get(k, k)} = {v}"
                     for k, v in settings.items())


def stop(session, quiet: bool = False) -> str:
    """Stop A/B (the card stays until the next start)."""
    run = getattr(session, "ab", None)
    if run is None or not run.running:
        return "" if quiet else "A/B is not running"
    run.stop()
    return "" if quiet else session.say(f"A/B stopped after {len(run.card)} paired episodes")
