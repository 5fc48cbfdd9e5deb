"""``AgentCatalog``: the agents the lab may drive, by label; loading and hot-reload.

Labels are all the browser ever sends: built-ins (A*, random, teleop), ``shipped: NAME``
(the package's agents), ``trained: RUN`` and ``saved: NAME`` (this server's runs
folder), ``training: RUN (live)`` (the policy a running training run snapshots) and,
from the command line only, ``cli: NAME``. No label is a path.

Listing is torch-free (:func:`agents.store.list_agents`): torch costs seconds to import
and would sit between ``lunar-demo serve`` and the first view. Policies load on a
loader thread, which hands each loaded agent to a callback (the playback's queue).
"""

from __future__ import annotations

import json
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Optional

from lunar_demo.agents.store import LIVE, AgentError, list_agents, read_agent_info, shipped_agents_dir

from .bulletin import Bulletin

log = logging.getLogger("lunar_demo.serve")

#: Agent labels for the built-in agents (the browser's agent picker).
ASTAR, RANDOM, TELEOP = "A* (planner)", "random", "keyboard / teleop"
BUILTIN_NAMES = {"astar": ASTAR, "random": RANDOM, "teleop": TELEOP, "keyboard": TELEOP}
#: Teleop: Table-1 actions by command name.
TELEOP_ACTIONS = {"forward": 2, "left": 0, "gentle left": 1, "gentle right": 3, "right": 4, "slow": 7}
TELEOP_STEPS = 5  # control steps (1 s of rover time) each teleop command drives
#: The lab starts with a shipped agent only if its evaluation on the stage reached this.
INITIAL_AGENT_MIN_SUCCESS = 0.9
#: Where a policy of an algorithm is looked for after the driving agent (compare): the
#: shipped agents first (made for the stage, then any), so a run trained here joins a
#: comparison only when the operator drives it (nothing changes silently); newest first
#: within each source.
_POLICY_SOURCES = ("shipped: ", "saved: ", "trained: ", "training: ")


class TeleopAgent:
    """Drives the last commanded Table-1 action for a few steps, then stands still (an Agent)."""

    name = "teleop"

    def __init__(self) -> None:
        self.action = 2
        self.steps_left = 0  # control steps left to drive (the playback plays no more)

    def reset(self, env, seed: Optional[int] = None) -> None:
        self.steps_left = 0

    def command(self, action: int, steps: int = TELEOP_STEPS) -> None:
        self.action = int(action)
        self.steps_left = steps

    def act(self, obs, env=None) -> int:
        self.steps_left = max(0, self.steps_left - 1)
        return self.action


def agent_info(folder: Optional[Path]) -> dict[str, Any]:
    """A saved agent's ``agent.json`` ({} when missing or corrupt: listing must not fail)."""
    if folder is None:
        return {}
    try:
        return read_agent_info(Path(folder))
    except AgentError:
        return {}


def mtime(folder: Optional[Path]) -> float:
    try:
        return (Path(folder) / "agent.json").stat().st_mtime
    except (OSError, TypeError):
        return 0.0


def eval_success(folder: Any, stage: str) -> float:
    """Best success rate in the agent folder's ``eval_<stage>_*.json`` files (0 if none)."""
    best = 0.0
    for f in Path(folder).glob(f"eval_{stage}_*.json"):
        try:
            best = max(best, float(json.loads(f.read_text()).get("success_rate", 0.0)))
        except (OSError, ValueError, TypeError, AttributeError):
            continue
    return best


class AgentCatalog:
    """Label → (kind, folder) of every agent the lab may drive, and their loading.

    Args:
        runs_dir: this server's runs folder (trained runs; saved agents under ``agents/``).
        env: the lab's env. A policy must match its spaces; one trained with pitch and roll
            in its state or with another depth camera is adapted to it, as ``eval`` does
            (:class:`lunar_demo.agents.evaluate.TrainedViewAgent`: it sees through its own camera).
        bulletin: where messages and the agent-list version go.
        deliver: called on the loader thread with ``(label, agent, live)`` for each agent
            loaded, ``live`` = (label, folder, mtime) for a training run's live policy.
    """

    def __init__(self, runs_dir: Path, env: Any, bulletin: Bulletin,
                 deliver: Callable[[str, Any, Optional[tuple[str, Path, float]]], None]) -> None:
        self.runs_dir = Path(runs_dir)
        self.env = env
        self.bulletin = bulletin
        self.deliver = deliver
        self.trainer: Any = None  # set by the jobs once training starts
        # A training run's live policy drives as it trains only when the operator asks
        # (the Train tab's checkbox): the lesson keeps its agent otherwise.
        self.drive_live = False
        self.previous: Optional[str] = None  # the agent before the last 'Switch the rover to' (the way back)
        self._cat: dict[str, tuple[str, Any]] = {}
        self._cli: dict[str, tuple[str, Any]] = {}
        self._live: Optional[tuple[str, Path, float]] = None  # the live policy driving: (label, folder, mtime)
        self._auto_live_for: Optional[str] = None
        self._lock = threading.RLock()
        self._loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lab-loader")
        self.refresh()

    # ------------------------------------------------------------------ listing
    def refresh(self) -> None:
        """Rebuild the catalog: built-ins, shipped, trained here, saved here, live."""
        cat: dict[str, tuple[str, Any]] = {ASTAR: ("astar", None), RANDOM: ("random", None), TELEOP: ("teleop", None)}
        for prefix, root in (("shipped: ", shipped_agents_dir()), ("trained: ", self.runs_dir),
                             ("saved: ", self.runs_dir / "agents")):
            for name, folder in list_agents(root).items():
                cat[prefix + name] = ("folder", folder)
        from .sweep_lab import trial_agents

        cat.update(trial_agents(self.runs_dir))  # sweep trials: "sweep: STUDY #N" (app/sweep_lab.py)
        tr = self.trainer
        if tr is not None and tr.status.active and (tr.run_folder() / LIVE / "agent.json").is_file():
            cat[f"training: {tr.status.run} (live)"] = ("live", tr.run_folder() / LIVE)
        with self._lock:
            cat.update(self._cli)
            if cat != self._cat:
                self._cat = cat
                self.bulletin.versions.agents += 1

    def options(self) -> list[str]:
        return list(self._cat)

    def __contains__(self, label: str) -> bool:
        return label in self._cat

    def entry(self, label: str) -> tuple[str, Optional[Path]]:
        """(kind, folder) of a label: kind is astar, random, teleop, folder or live."""
        return self._cat.get(label, ("", None))

    def folder(self, label: str) -> Optional[Path]:
        return self.entry(label)[1]

    def initial(self, agent: str, stage: str) -> str:
        """The label to start with for ``--agent``: see :meth:`app.session.LabSession`."""
        if agent == "auto":
            return self._auto(stage)
        if agent in BUILTIN_NAMES:
            return BUILTIN_NAMES[agent]
        if f"shipped: {agent}" in self._cat:
            return f"shipped: {agent}"
        p = Path(agent).expanduser()
        if p.is_dir() and (p / "agent.json").is_file():
            # A folder given on the command line (the operator's own shell) is trusted;
            # the browser can only pick labels from the catalog.
            label = f"cli: {p.name}"
            with self._lock:
                self._cli[label] = ("folder", p.resolve())
            self.refresh()
            return label
        shipped = ", ".join(k[len("shipped: "):] for k in self._cat if k.startswith("shipped: ")) or "none shipped yet"
        raise AgentError(f"agent '{agent}' is not astar, random, teleop, a shipped agent ({shipped}) "
                         "or a folder with agent.json")

    def _auto(self, stage: str) -> str:
        # A newcomer must see the rover succeed: an agent trained on another stage
        # (scene1's agents on scene2's craters) would not, nor one whose shipped
        # evaluation on this stage fell short, so A* drives instead. Among the rest:
        # an agent made for this stage, then any PPO, then the best evaluated there.
        def score(label: str) -> tuple[int, int, float]:
            info = agent_info(self.folder(label))
            stages = info.get("stages") or [info.get("stage")]
            return (int(stage in stages), int(info.get("algo") == "ppo"), eval_success(self.folder(label), stage))

        scores = {k: score(k) for k in self._cat if k.startswith("shipped: ")}
        made_here = [k for k, (here, _, success) in scores.items()
                     if here and success >= INITIAL_AGENT_MIN_SUCCESS]
        return max(made_here, key=scores.__getitem__) if made_here else ASTAR

    def pick_policy(self, algo: str, current: str, stage: Optional[str] = None) -> tuple[Optional[str], Optional[Path]]:
        """The agent of this algorithm to compare: the one driving, else a shipped one (made
        for ``stage`` first), saved here, trained here, live (newest first within each)."""
        self.refresh()
        kind, folder = self.entry(current)
        if kind in ("folder", "live") and agent_info(folder).get("algo") == algo:
            return current, Path(folder)
        stage = (stage or "").removesuffix("-small")  # a small variant's agents are the stage's
        for prefix in _POLICY_SOURCES:
            cands = [(k, v[1]) for k, v in self._cat.items()
                     if k.startswith(prefix) and agent_info(v[1]).get("algo") == algo]
            if cands:
                return max(cands, key=lambda kv: (stage in self.trained_for(kv[0]), mtime(kv[1])))
        return None, None

    def trained_for(self, label: str) -> list[str]:
        """The stages the agent of a label was trained on ([] for built-ins and unknown)."""
        kind, folder = self.entry(label)
        if kind not in ("folder", "live"):
            return []
        info = agent_info(folder)
        return [s for s in (info.get("stages") or [info.get("stage")]) if s]

    def stage_agent(self, stage: str) -> Optional[str]:
        """The shipped agent made for ``stage`` that the lab would start with there (None: none ships)."""
        label = self._auto(stage)
        return None if label == ASTAR else label

    # ------------------------------------------------------------------ loading
    def build(self, label: str, seed: int = 0):
        """The agent of a label, loaded now in this thread (torch only for a policy).

        Raises:
            AgentError: its files are missing or corrupt, or it was made for other spaces.
        """
        kind, folder = self.entry(label)
        if kind == "astar":
            from lunar_demo.agents.follower import AStarAgent
            from lunar_demo.agents.traversability import PAPER_ASTAR

            return AStarAgent(cfg=PAPER_ASTAR)
        if kind == "random":
            from lunar_demo.agents.evaluate import RandomAgent

            return RandomAgent(seed)
        if kind == "teleop":
            return TeleopAgent()
        import torch

        torch.set_num_threads(1)  # the playback's forward pass must not fight training for cores
        from lunar_demo.agents.evaluate import load_for_env

        return load_for_env(Path(folder), self.env)

    def request(self, label: str, seed: int = 0) -> None:
        """Load ``label`` on the loader thread and deliver it (a failure is a message)."""
        kind, folder = self.entry(label)

        def load() -> None:
            try:
                agent = self.build(label, seed)
            except Exception as exc:  # noqa: BLE001 - a corrupt agent is a message, not a crash
                log.exception("agent %s failed to load", label)
                self.bulletin.say(f"agent {label} did not load: {exc}", "error")
                return
            self.deliver(label, agent, (label, folder, mtime(folder)) if kind == "live" else None)

        self._loader.submit(load)

    def driving(self, live: Optional[tuple[str, Path, float]]) -> None:
        """The playback took an agent: ``live`` says whether it is a training run's live policy."""
        with self._lock:
            self._live = live

    def watch_live(self) -> None:
        """Hot-load the training run's latest policy (its ``live/`` folder) when it changes."""
        tr = self.trainer
        if tr is None or not tr.status.active or not tr.status.run:
            return
        live_dir = tr.run_folder() / LIVE
        if not (live_dir / "agent.json").is_file():
            return
        label = f"training: {tr.status.run} (live)"
        if label not in self._cat:
            self.refresh()
        with self._lock:
            if self._live is not None and self._live[0] == label:
                t = mtime(live_dir)
                if t > self._live[2]:
                    self._live = (label, live_dir, t)  # asked for once per new snapshot
                    self.request(label)
            elif self.drive_live and self._auto_live_for != tr.status.run:
                self._auto_live_for = tr.status.run
                self.request(label)
                self.bulletin.say(f"the rover now drives the latest policy of {tr.status.run} (reloaded as it trains)")

    def training_finished(self, run: str) -> None:
        """A run ended: if the operator had its live policy driving, its final policy takes
        over; otherwise the rover keeps its agent and the message says how to switch."""
        self.refresh()
        final = f"trained: {run}"
        with self._lock:
            if self._live is not None and self._live[0].startswith(f"training: {run}"):
                if final in self._cat:
                    self.request(final)
                    self.bulletin.say(f"the rover now drives the final policy {final}")
                self._live = None
            elif final in self._cat:
                self.bulletin.say(f"{final} is ready; the rover keeps its agent. To drive it: Train tab, "
                                  "'Switch the rover to' → trained agent (and → previous agent to come back)")

    def close(self) -> None:
        self._loader.shutdown(wait=False, cancel_futures=True)
