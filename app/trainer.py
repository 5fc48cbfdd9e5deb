"""Training beside the lab server: ``agents.train.train`` in a child process.

Why a process and not a thread: PPO's gradient updates hold the GIL (and PyTorch's
threads hold the cores) for seconds at a time; in the server's process that froze the
3D view at 3-5 fps. In a child process the playback loop keeps its 20 Hz, and a crash
or a hang in training can never take the server down: the child catches every
exception and sends it back as a message; a child that dies without one is reported
with its exit code.

The child writes into a run folder that the server owns (``<runs_dir>/train-<n>-<algo>``)
with ``snapshot_every`` set, so ``<run>/live/`` always holds the latest policy for the
playback to hot-load. Progress comes back through a queue; Stop sets an event the
trainer's callback checks every env step (the run saves and exits at the next step,
after the current gradient update), and the child is terminated if it has not exited
``stop_grace_s`` later (SIGTERM: the run saves a checkpoint then, too).

A child killed outright (kill -9, out of memory) leaves a run folder whose newest
intact checkpoint (written whole, then renamed into place: ``agents/train.py``) is at
most ``checkpoint_every`` steps or ``checkpoint_every_s`` seconds old;
:meth:`TrainingManager.resume` continues it in a new child.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import os
import re
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Optional

log = logging.getLogger("lunar_demo.serve")

from lunar_env.settings import get as _setting

#: Budget limits the browser may ask for: the settings table's (``train.timesteps``), except
#: that a page always trains RL (0 means "clone only" on the CLI): at least one step of
#: the page's control (64).
MAX_TIMESTEPS = int(_setting("train.timesteps").hi)
MIN_TIMESTEPS = int(_setting("train.timesteps").step)
#: Training steps/s an ETA assumes before this lab has measured any: ``lunar-demo
#: serve-bench`` on scene2 measured 80 PPO steps/s (fast preset, kinematic) beside a
#: serving lab on 2 cores (README, "The browser lab"); a busy machine does 10-20.
BENCH_STEPS_PER_S = 80.0
RATE_FILE = "lab-train-rate.json"  # the last run's measured steps/s, kept in the runs folder
#: Only runs at least this long measure the rate (a one-rollout fine-tune is mostly warm-up).
RATE_MIN_STEPS = 2048
#: Seconds from Train to the first step (spawn, imports, envs, model) an ETA adds before any run measured it.
STARTUP_S = 30.0
#: A run name under runs_dir (what resume accepts: no paths).
_RUN_NAME = re.compile(r"^train-[0-9]+-(ppo|dqn)$")
#: A run name the lab chooses itself (a fine-tune: ``<agent>-ft-alpha0.5-<n>``).
_FREE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")


def _put(queue, msg: dict[str, Any]) -> None:
    try:
        queue.put_nowait(msg)
    except Exception:  # noqa: BLE001 - a full queue drops a progress report, nothing more
        pass


def train_worker(spec_fields: dict[str, Any], queue, stop_event) -> None:
    """Child-process entry point: run one training, report progress, errors and the summary."""
    try:
        # Lower priority than the server: the 20 Hz playback must get its share of a core
        # on time, and training takes everything else (nice 10: docs/decisions.md).
        os.nice(10)
    except (AttributeError, OSError):
        pass
    try:
        from lunar_demo.agents.train import TrainSpec, train

        fields = dict(spec_fields)
        resume = bool(fields.pop("resume", False))
        if fields.pop("inherit_preset", False) and fields.get("init"):
            fields["hyper"] = {**inherited_hyper(fields["algo"], fields["preset"], fields["init"]),
                               **dict(fields.get("hyper") or {})}
        spec = TrainSpec(**fields)
        last = [0.0]

        def progress(d: dict[str, Any]) -> None:
            now = time.monotonic()
            if "event" in d or now - last[0] >= 0.5:
                last[0] = now
                _put(queue, {"type": "progress", **{k: _plain(v) for k, v in d.items()}})

        try:
            summary = train(spec, resume=resume, progress=progress, stop=stop_event)
        except KeyboardInterrupt as exc:  # SIGTERM (Stop's last resort): saved, like a stop
            if not (exc.args and isinstance(exc.args[0], dict)):
                raise
            summary = {**exc.args[0], "stopped": True}
        queue.put({"type": "done", "summary": {k: _plain(v) for k, v in summary.items()}})
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the server as a message
        queue.put({
            "type": "error",
            "message": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(),
        })


def inherited_hyper(algo: str, preset_name: str, init: str) -> dict[str, Any]:
    """The ``--init`` agent's own preset fields that this preset has (its learning rates,
    network, heading gain…), so a fine-tune continues the recipe its parent was trained
    with; the env count stays the run's. Runs in the child (the presets import torch)."""
    from lunar_demo.agents.algos import PRESETS
    from lunar_demo.agents.store import read_agent_info

    valid = {f.name for f in dataclasses.fields(PRESETS[algo][preset_name])}
    parent = read_agent_info(Path(init)).get("preset", {})
    return {k: v for k, v in parent.items() if k in valid and k != "n_envs"}


def _plain(v: Any) -> Any:
    """numpy scalars → Python (the queue pickles, the browser shows)."""
    if hasattr(v, "item") and callable(v.item) and getattr(v, "shape", None) == ():
        return v.item()
    return v


@dataclasses.dataclass
class TrainingStatus:
    """What the browser shows about the current (or last) training run."""

    state: str = "idle"  # idle | starting | running | stopping | done | stopped | error
    run: str = ""  # run folder name under runs_dir
    algo: str = ""
    preset: str = ""
    stages: tuple[str, ...] = ()
    timesteps: int = 0
    total: int = 0
    episodes: int = 0
    fps: float = 0.0
    loss: Optional[float] = None
    success_rate: float = 0.0
    stage: str = ""
    message: str = ""  # last event or error, one line
    error: str = ""  # the error string of a crash ("" when none)
    started_at: float = 0.0
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)  # env settings the run trains with
    small: bool = False  # the stages' small variants
    parent: str = ""  # fine-tune: the label of the agent it starts from ("" = from scratch)
    #: (seconds since start, timesteps, success rate, loss) of each report, for the progress plot.
    history: list[tuple[float, int, float, Optional[float]]] = dataclasses.field(default_factory=list)

    @property
    def active(self) -> bool:
        return self.state in ("starting", "running", "stopping")


class TrainingManager:
    """Starts, watches and stops one training run at a time in a child process.

    Args:
        runs_dir: the server's runs folder; each run gets ``<runs_dir>/train-<n>-<algo>``.
        on_change: called (from the manager's watcher thread) after every status change.
        worker: the child's entry point (tests swap in one that misbehaves).
        start_method: multiprocessing start method; "spawn" works on every OS and gives
            the child a clean interpreter (no copies of the server's threads).
        stop_grace_s: how long Stop waits for a clean exit before terminating the child.
    """

    def __init__(
        self,
        runs_dir: Path,
        on_change: Optional[Callable[[TrainingStatus], None]] = None,
        worker: Callable[..., None] = train_worker,
        start_method: str = "spawn",
        stop_grace_s: float = 30.0,
    ) -> None:
        self.runs_dir = Path(runs_dir)
        self.on_change = on_change
        self.worker = worker
        self.ctx = mp.get_context(start_method)
        self.stop_grace_s = stop_grace_s
        self.status = TrainingStatus()
        self._lock = threading.Lock()
        self._proc = None
        self._queue = None
        self._stop_event = None
        self._watcher: Optional[threading.Thread] = None
        self._count = 0
        self.finished_runs: list[str] = []  # run names whose final agent.json exists
        self.last_rate: Optional[tuple[float, str]] = self._read_rate()  # (steps/s, which run measured it)
        self.startup_s = STARTUP_S  # [s] the last run's start-up (Train to its first report), for ETAs

    # ----------------------------------------------------------------- control
    def start(
        self,
        algo: str,
        preset: str,
        timesteps: int,
        stages: list[str],
        mode: str = "kinematic",
        small: bool = False,
        overrides: Optional[dict[str, Any]] = None,
        seed: int = 0,
        n_envs: Optional[int] = None,
        network: Optional[str] = None,
        init: str = "",
        parent: str = "",
        name: str = "",
    ) -> str:
        """Start a run; returns its folder name. Raises ValueError if one is running or input is bad.

        ``init`` (a saved agent's folder) fine-tunes that agent with its own preset fields
        (:func:`inherited_hyper`); ``parent`` is its label, ``name`` the run folder's name
        (default ``train-<n>-<algo>``; one already there gets ``-2``, ``-3``… appended).
        """
        if algo not in ("ppo", "dqn"):
            raise ValueError(f"unknown algorithm {algo!r}; use ppo or dqn")
        if preset not in ("fast", "paper"):
            # The child validates presets too; this only keeps the browser's choices honest.
            raise ValueError(f"unknown preset {preset!r}; use fast or paper")
        if n_envs is not None:
            _setting("train.n_envs").check(n_envs, where="parallel envs")  # the table's range (SettingError)
        timesteps = int(timesteps)
        if not MIN_TIMESTEPS <= timesteps <= MAX_TIMESTEPS:
            raise ValueError(f"timesteps must be between {MIN_TIMESTEPS} and {MAX_TIMESTEPS:,}, got {timesteps:,}")
        if name and not _FREE_NAME.match(name):
            raise ValueError(f"run name {name!r}: use 1-80 letters, digits, '.', '-' or '_'")
        fields = dict(algo=algo, preset=preset, timesteps=timesteps, stages=list(stages), mode=mode, small=small,
                      overrides=dict(overrides or {}), seed=int(seed), n_envs=n_envs, network=network)
        if init:
            fields.update(init=str(init), inherit_preset=True)
        return self._launch(fields, name=name, parent=parent)

    def _launch(self, fields: dict[str, Any], name: str = "", parent: str = "") -> str:
        with self._lock:
            if self.status.active:
                raise ValueError(f"training run {self.status.run} is still {self.status.state}; stop it first")
            if name:
                run, k = name, 1
                while (self.runs_dir / run).exists():
                    k += 1
                    run = f"{name}-{k}"
            else:
                self._count += 1
                run = f"train-{self._count}-{fields['algo']}"
                while (self.runs_dir / run).exists():
                    self._count += 1
                    run = f"train-{self._count}-{fields['algo']}"
            out = self.runs_dir / run
            total = fields["timesteps"]
            # Live snapshots often enough that the rover visibly improves, rarely enough
            # that writing them (a few MB) costs nothing.
            snapshot_every = max(128, min(4096, total // 20))
            stages = ",".join(fields["stages"])
            command = (
                f"lunar-demo train --algo {fields['algo']} --stages {stages} --timesteps {total} "
                f"--preset {fields['preset']} --seed {fields['seed']} --out {out} --mode {fields['mode']}"
                + (" --small" if fields["small"] else "")
                + (f" --n-envs {fields['n_envs']}" if fields.get("n_envs") else "")
                + (f" --network {fields['network']}" if fields.get("network") else "")
                + (f" --init {fields['init']}" if fields.get("init") else "")
                + (f"  # started from lunar-demo serve, env overrides {fields['overrides']}" if fields["overrides"] else
                   "  # started from lunar-demo serve")
            )
            spec = dict(fields, out=str(out), snapshot_every=snapshot_every, command=command,
                        checkpoint_every=max(1000, total // 5))
            what = f"fine-tuning {parent}" if parent else f"starting {fields['algo']} ({fields['preset']})"
            self._start_process(run, spec, fields, command, f"{what} for {total:,} steps on {stages}…", parent)
        self._changed()
        return run

    def resume(self, run: str) -> str:
        """Continue a run of this server whose training process died (kill -9, a crash) or
        was stopped, from its newest intact checkpoint; returns the run's name.

        Raises:
            ValueError: another run is active, ``run`` is not one of this server's runs,
                or it holds nothing to resume.
        """
        import yaml

        run = str(run)
        out = self.runs_dir / run
        if not _RUN_NAME.match(run) or not (out / "config.yaml").is_file():
            raise ValueError(f"no training run {run!r} to resume in {self.runs_dir}")
        old = yaml.safe_load((out / "config.yaml").read_text())["spec"]
        fields = dict(algo=old["algo"], preset=old["preset"], timesteps=int(old["timesteps"]),
                      stages=list(old["stages"]), mode=old["mode"], small=bool(old["small"]))
        with self._lock:
            if self.status.active:
                raise ValueError(f"training run {self.status.run} is still {self.status.state}; stop it first")
            spec = {"out": str(out), "resume": True, "command": old.get("command", "")}
            self._start_process(run, spec, fields, spec["command"], f"resuming {run} from its last checkpoint…")
        self._changed()
        return run

    def _start_process(self, run: str, spec: dict[str, Any], fields: dict[str, Any], command: str,
                       message: str, parent: str = "") -> None:
        """Start the child for ``spec`` and its watcher (the lock is held)."""
        total = fields["timesteps"]
        self._queue = self.ctx.Queue(maxsize=1000)
        self._stop_event = self.ctx.Event()
        self._proc = self.ctx.Process(target=self.worker, args=(spec, self._queue, self._stop_event),
                                      name=f"lunar-demo-{run}", daemon=False)  # its SubprocVecEnv has children
        self.status = TrainingStatus(
            state="starting", run=run, algo=fields["algo"], preset=fields["preset"],
            stages=tuple(fields["stages"]), total=total, started_at=time.time(),
            message=message, overrides=dict(fields.get("overrides") or {}), small=bool(fields.get("small")),
            parent=parent,
            # The curve starts at the origin: a run shorter than one progress report
            # would otherwise have a single point, and a single point draws no line.
            history=[(0.0, 0, 0.0, None)],
        )
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self._proc.start()
        log.info("training %s started (pid %s): %s", run, self._proc.pid, command)
        self._watcher = threading.Thread(target=self._watch, name=f"watch-{run}", daemon=True)
        self._watcher.start()

    def stop(self) -> str:
        """Ask the run to stop (it saves and exits after the current update); returns a message."""
        with self._lock:
            if not self.status.active or self._stop_event is None:
                return "no training is running"
            self._stop_event.set()
            self.status.state = "stopping"
            self.status.message = "stopping: the run saves and exits after the current update…"
            self._stop_asked = time.monotonic()
        self._changed()
        return self.status.message

    def shutdown(self, timeout: float = 10.0) -> None:
        """Stop any run and wait for the child (server exit)."""
        if self.status.active:
            self.stop()
        proc = self._proc
        if proc is not None:
            proc.join(timeout)
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)

    def measured_rate(self) -> tuple[float, str]:
        """(training steps/s, where the figure comes from) for an ETA: the running run's
        own rate once it reports one, else the last run's here, else serve-bench's figure."""
        st = self.status
        if st.active and st.fps > 0:
            return st.fps, f"measured by {st.run} now"
        if self.last_rate is not None:
            return self.last_rate[0], f"measured by {self.last_rate[1]} on this server"
        return BENCH_STEPS_PER_S, "serve-bench's figure beside a serving lab; no run measured here yet"

    def _read_rate(self) -> Optional[tuple[float, str]]:
        import json

        try:
            d = json.loads((self.runs_dir / RATE_FILE).read_text())
            rate = float(d["steps_per_s"])
            return (rate, str(d.get("run", "an earlier run"))) if rate > 0 else None
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def _keep_rate(self, rate: float, run: str) -> None:
        import json

        if not rate > 0 or self.status.timesteps < RATE_MIN_STEPS:
            return
        self.last_rate = (float(rate), run)
        try:
            (self.runs_dir / RATE_FILE).write_text(json.dumps({"steps_per_s": float(rate), "run": run}) + "\n")
        except OSError:
            pass  # the ETA falls back to this session's memory

    def run_folder(self, run: Optional[str] = None) -> Path:
        return self.runs_dir / (run or self.status.run)

    # ---------------------------------------------------------------- watching
    def _changed(self) -> None:
        if self.on_change is not None:
            try:
                self.on_change(self.status)
            except Exception:  # noqa: BLE001 - a display problem must not kill the watcher
                log.exception("training status listener failed")

    def _watch(self) -> None:
        import queue as queue_mod

        proc, q = self._proc, self._queue
        assert proc is not None and q is not None
        final = False
        while True:
            try:
                msg = q.get(timeout=0.2)
            except queue_mod.Empty:
                msg = None
            except (EOFError, OSError):
                msg = None
            if msg is not None:
                final = self._handle(msg) or final
                continue
            if not proc.is_alive():
                # Drain what is left, then decide how it ended.
                try:
                    while True:
                        final = self._handle(q.get_nowait()) or final
                except Exception:  # noqa: BLE001 - queue.Empty, or a broken pipe from a killed child
                    pass
                if not final:
                    with self._lock:
                        code = proc.exitcode
                        if self.status.state == "stopping":
                            self.status.state = "stopped"
                            self.status.message = f"stopped (training process ended with exit code {code})"
                        else:
                            self.status.state = "error"
                            self.status.error = f"training process died without a report (exit code {code})"
                            self.status.message = self.status.error
                            log.error("training %s: %s", self.status.run, self.status.error)
                    self._changed()
                return
            if self.status.state == "stopping" and time.monotonic() - getattr(self, "_stop_asked", 0.0) > self.stop_grace_s:
                log.warning("training %s did not stop within %.0f s; terminating it", self.status.run, self.stop_grace_s)
                proc.terminate()
                self._stop_asked = float("inf")

    def _handle(self, msg: dict[str, Any]) -> bool:
        """Apply one message from the child; returns True for a final one (done / error)."""
        kind = msg.get("type")
        with self._lock:
            st = self.status
            if kind == "progress":
                if st.state == "starting":
                    st.state = "running"
                    self.startup_s = max(0.0, time.time() - st.started_at)
                st.timesteps = int(msg.get("timesteps", st.timesteps))
                st.total = int(msg.get("total", st.total))
                st.episodes = int(msg.get("episodes", st.episodes))
                st.fps = float(msg.get("fps", st.fps) or 0.0)
                loss = msg.get("loss")
                st.loss = float(loss) if loss is not None else st.loss
                st.success_rate = float(msg.get("success_rate", st.success_rate) or 0.0)
                st.stage = str(msg.get("stage", st.stage))
                st.history.append((time.time() - st.started_at, st.timesteps, st.success_rate, st.loss))
                st.history = st.history[-2000:]
                if "event" in msg:
                    st.message = str(msg["event"])
                elif st.state == "running":
                    st.message = f"training on {st.stage}"
                final = False
            elif kind == "done":
                s = msg.get("summary", {})
                st.timesteps = int(s.get("timesteps", st.timesteps))
                st.total = int(s.get("total", st.total))  # the budget rounded to whole rollouts
                st.history.append((time.time() - st.started_at, st.timesteps, st.success_rate, st.loss))
                st.state = "stopped" if s.get("stopped") else "done"
                self._keep_rate(float(s.get("fps") or st.fps or 0.0), st.run)
                st.message = (f"{'stopped' if s.get('stopped') else 'finished'} after {st.timesteps:,} steps "
                              f"in {s.get('wall_s', 0):.0f} s; agent saved as '{st.run}'")
                self.finished_runs.append(st.run)
                log.info("training %s: %s", st.run, st.message)
                final = True
            elif kind == "error":
                st.state = "error"
                st.error = str(msg.get("message", "unknown error"))
                st.message = f"training crashed: {st.error}"
                log.error("training %s crashed: %s\n%s", st.run, st.error, msg.get("traceback", ""))
                final = True
            else:
                return False
        self._changed()
        return final
