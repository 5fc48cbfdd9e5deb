"""The lab's sweeps (issue 14): the studies in its runs folder, their trials, their agents,
and a small sweep started from the page.

- :func:`trial_agents` lists every finished trial's agent folder
  (``<runs>/sweeps/<study>/trial-NNNN/agent.json``) under a label, ``sweep: STUDY #N``,
  for the agent catalog: the browser picks a trial's agent by that label, never by path.
- :class:`SweepLab` polls the studies (:func:`agents.study.list_studies`,
  :func:`agents.study.read_trials`) on its own thread, at a low rate, and renders the
  success-vs-slip trade-off of the study in view (:mod:`agents.sweep_report`'s own
  plot: a point per trial coloured by the swept value, the Pareto front) whenever a
  trial finishes; the viewer only copies the finished text and image into the page.
- :class:`SweepProcess` runs ``lunar-demo sweep …`` as a child process (an α_s grid on
  the lab's stage, a small budget), with an ETA, and stops it with SIGINT, which leaves
  the study consistent (finished trials kept, running ones marked failed).
"""

from __future__ import annotations

import io
import logging
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

log = logging.getLogger("lunar_demo.serve")

TRIAL_PREFIX = "sweep: "
_TRIAL_DIR = re.compile(r"^trial-(\d+)$")
#: Page sweeps: the α_s values, the budget and the evaluation episodes a browser may ask for.
MAX_VALUES = 6
STEPS_RANGE = (512, 200_000)
EPISODES_RANGE = (2, 50)
#: ETA before the first trial ends: start-up, training at about this rate, evaluation.
_TRIAL_START_S, _TRAIN_STEPS_PER_S, _EVAL_EPISODE_S = 6.0, 400.0, 2.0


def trial_label(study: str, number: int) -> str:
    return f"{TRIAL_PREFIX}{study} #{int(number)}"


def trial_agents(runs_dir: Path | str) -> dict[str, tuple[str, Path]]:
    """``{"sweep: STUDY #N": ("folder", path)}`` for every trial folder with an agent (no Optuna, no torch)."""
    out: dict[str, tuple[str, Path]] = {}
    root = Path(runs_dir) / "sweeps"
    if not root.is_dir():
        return out
    for meta in sorted(root.glob("*/trial-*/agent.json")):
        m = _TRIAL_DIR.match(meta.parent.name)
        if m:
            out[trial_label(meta.parent.parent.name, int(m.group(1)))] = ("folder", meta.parent)
    return out


def parse_values(text: str) -> list[float]:
    """``"0, 0.5, 1"`` → ``[0.0, 0.5, 1.0]`` (α_s values for a page sweep).

    Raises:
        ValueError: not numbers, out of α_s's range, repeated, or too many (the message says which).
    """
    from .lab_settings import BY_KEY

    parts = [p for p in re.split(r"[,\s;]+", str(text).strip()) if p]
    if not parts:
        raise ValueError("give the α_s values to sweep, e.g. 0, 0.5, 1")
    if len(parts) > MAX_VALUES:
        raise ValueError(f"at most {MAX_VALUES} α_s values in a sweep from the page, got {len(parts)}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"α_s values must be numbers, got {text!r}") from None
    s = BY_KEY["alpha_s"]
    for v in vals:
        if not (math.isfinite(v) and s.lo <= v <= s.hi):
            raise ValueError(f"α_s = {v:g} is outside its range {s.lo:g} … {s.hi:g}")
    if len(set(vals)) != len(vals):
        raise ValueError(f"α_s values repeat: {text!r}")
    return vals


def _fmt_s(s: float) -> str:
    s = max(0.0, float(s))
    return f"{s:.0f} s" if s < 90 else f"{s / 60:.0f} min" if s < 5400 else f"{s / 3600:.1f} h"


# ====================================================================== a sweep child process
class SweepProcess:
    """One ``lunar-demo sweep`` child at a time: start, ETA from its study's trials, stop."""

    def __init__(self, runs_dir: Path) -> None:
        self.runs_dir = Path(runs_dir)
        self.proc: Optional[subprocess.Popen] = None
        self.study = ""
        self.total = 0
        self.started = 0.0
        self.prior_s = 0.0  # ETA per trial before one has finished [s]
        self.command = ""
        self.log_path: Optional[Path] = None
        self.stopping = False
        self._log = None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, stage: str, small: bool, values: list[float], timesteps: int, episodes: int,
              eval_mode: str) -> str:
        """Start the sweep; returns its study name. Raises ValueError when one is running."""
        if self.running:
            raise ValueError(f"sweep {self.study} is still running; stop it first")
        study = f"lab-{stage}-alpha_s-{time.strftime('%Y%m%d-%H%M%S')}"
        grid = ",".join(f"{v:g}" for v in values)
        args = ["sweep", "--stages", stage, "--timesteps", str(int(timesteps)), "--grid", f"reward.alpha_s={grid}",
                "--seeds", "1", "--eval-episodes", str(int(episodes)), "--mode", "kinematic",
                "--eval-mode", eval_mode, "--n-envs", "1", "--jobs", "1", "--runs-dir", str(self.runs_dir),
                "--study", study] + (["--small"] if small else [])
        (self.runs_dir / "sweeps").mkdir(parents=True, exist_ok=True)
        self.log_path = self.runs_dir / "sweeps" / f"{study}.log"
        if self._log is not None:
            self._log.close()
        self._log = open(self.log_path, "w")
        # nice 10 as the trainer: the lab's playback keeps its share of the cores.
        self.proc = subprocess.Popen([sys.executable, "-m", "lunar_demo.app.cli", *args], stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     preexec_fn=lambda: os.nice(10))
        self.study, self.total, self.started, self.stopping = study, len(values), time.monotonic(), False
        self.prior_s = _TRIAL_START_S + timesteps / _TRAIN_STEPS_PER_S + episodes * _EVAL_EPISODE_S
        self.command = "lunar-demo " + " ".join(args)
        return study

    def eta(self, done: int) -> tuple[float, str]:
        """(seconds left, how it is estimated) from the trials finished so far."""
        elapsed = time.monotonic() - self.started
        left = max(self.total - done, 0)
        if done:
            return elapsed / done * left, f"from the {done} trial{'s' if done > 1 else ''} so far"
        return max(self.prior_s * self.total - elapsed, 0.0), "estimated from the budget"

    def stop(self, grace_s: float = 30.0) -> str:
        """SIGINT (the sweep keeps finished trials, marks running ones failed), then wait; kill if it hangs."""
        if not self.running:
            return "no sweep is running"
        self.stopping = True
        os.killpg(self.proc.pid, signal.SIGINT)
        threading.Thread(target=self._reap, args=(grace_s,), name="lab-sweep-stop", daemon=True).start()
        return f"stopping sweep {self.study}: its finished trials stay in the study"

    def _reap(self, grace_s: float) -> None:
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            log.warning("sweep %s did not stop within %.0f s: killing it", self.study, grace_s)
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def close(self) -> None:
        if self.running:
            self.stop(grace_s=10.0)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                pass
        if self._log is not None:
            self._log.close()
            self._log = None


# ====================================================================== the studies
class SweepLab:
    """The lab's studies, the one in view, its trade-off plot, the page's sweep.

    Args:
        session: the lab (its runs folder, stage, mode, catalog, bulletin; A/B for "use as B").
        poll_s: seconds between looks at the studies while a sweep runs (4× that otherwise).
    """

    def __init__(self, session, poll_s: float = 2.0) -> None:
        self.session = session
        self.runs_dir = Path(session.runs_dir)
        self.poll_s = float(poll_s)
        self.process = SweepProcess(self.runs_dir)
        self.studies: list[dict[str, Any]] = []
        self.selected = ""  # the study in view (every browser sees it; the operator picks it)
        self.rows: list[dict[str, Any]] = []  # its trials (agents.study.read_trials)
        self.image: Optional[np.ndarray] = None  # its trade-off plot (RGB)
        self.version = 0  # bumps when the studies, the trials or the plot change
        self._plotted: Optional[tuple] = None
        self._follow = ""  # the page's sweep: shown once its study exists
        self._was_running = False
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="lab-sweeps", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ polling (own thread)
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll()
            except Exception:  # noqa: BLE001 - a half-written database must not end the watch
                log.exception("reading the sweep studies failed")
            self._wake.wait(self.poll_s if self.process.running else 4 * self.poll_s)
            self._wake.clear()

    def poll(self) -> None:
        """Look at the studies now: the list, the trials of the one in view, a new plot when a trial finished."""
        from lunar_demo.agents.study import list_studies, read_trials

        studies = list_studies(self.runs_dir) if any(self.runs_dir.glob("*.db")) else []
        names = {st["study"] for st in studies}
        with self._lock:
            if self._follow in names:  # a sweep started from the page comes into view when it has a study
                self.selected, self._follow = self._follow, ""
            selected = self.selected if self.selected in names else (studies[0]["study"] if studies else "")
        storage = next((s["storage"] for s in studies if s["study"] == selected), None)
        rows = read_trials(storage, selected) if storage else []
        key = (selected, tuple((r["number"], r["state"]) for r in rows))
        image = self.image
        if key != self._plotted:
            image = self._render(selected, storage, rows) if rows else None
            self._plotted = key
        running = self.process.running
        if self._was_running and not running:
            self._finished()
        changed = (studies != self.studies or selected != self.selected or rows != self.rows
                   or image is not self.image or running != self._was_running)
        with self._lock:
            self.studies, self.selected, self.rows, self.image = studies, selected, rows, image
            self._was_running = running
        if changed:
            self.session.catalog.refresh()  # finished trials' agents become pickable
            self.version += 1

    def _render(self, study: str, storage: str, rows: list[dict[str, Any]]) -> Optional[np.ndarray]:
        """The study's trade-off plot (the CLI's ``--plot`` figure), as an RGB array."""
        import tempfile

        import matplotlib

        matplotlib.use("Agg")  # no display: the plot is a PNG for the page
        import matplotlib.pyplot as plt
        from PIL import Image

        from lunar_demo.agents.sweep_report import TRIAL_KEYS, _plot_tradeoff, pareto_front

        done = [r for r in rows if r["state"] == "COMPLETE"]
        res = {"study": study, "storage": storage, "trials": [{k: r[k] for k in TRIAL_KEYS} for r in done],
               "pareto": pareto_front(done)}
        names = list(done[0]["params"]) if done else []
        with tempfile.TemporaryDirectory() as d:  # the CLI's own --plot figure, one per change
            p = _plot_tradeoff(plt, res, names, Path(d))
            img = Image.open(io.BytesIO(Path(p).read_bytes())).convert("RGB")
        return np.asarray(img)

    def _finished(self) -> None:
        p = self.process
        code = p.proc.returncode if p.proc is not None else None
        if p.stopping:
            self.session.say(f"sweep {p.study} stopped; its finished trials stay in the study")
        elif code == 0:
            self.session.say(f"sweep {p.study} finished: pick a trial's agent in the Sweeps tab")
        else:
            self.session.say(f"sweep {p.study} failed (exit {code}); see {p.log_path}", "error")

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self.process.close()
        self._thread.join(5.0)

    # ------------------------------------------------------------------ what the page shows
    def study_options(self) -> list[str]:
        return [s["study"] for s in self.studies]

    def trial_options(self) -> list[str]:
        """The study in view's finished trials with an agent: ``#N α_s=… seed S: success …``."""
        out = []
        for r in self.rows:
            if r["state"] != "COMPLETE" or trial_label(self.selected, r["number"]) not in self.session.catalog:
                continue
            params = ", ".join(f"{k.split('.')[-1]}={v:g}" if isinstance(v, float) else f"{k.split('.')[-1]}={v}"
                               for k, v in r["params"].items())
            out.append(f"#{r['number']} {params} seed {r['seed']}: success {100 * (r['success_rate'] or 0):.0f} %")
        return out

    def status_text(self) -> str:
        """The Sweeps card: the studies, the one in view's trials, the running sweep and its ETA."""
        from .sweeps_view import status_markdown

        return status_markdown(self)

    # ------------------------------------------------------------------ operator actions
    def select(self, study: str) -> str:
        if study not in self.study_options():
            return self.session.say(f"unknown study '{study}'", "warn")
        with self._lock:
            self.selected = study
        self._wake.set()
        return f"study {study} in view"

    def use_trial(self, option: str, as_b: bool) -> str:
        """Drive the rover with a trial's agent, or start A/B with it as B (by its catalog label)."""
        m = re.match(r"^#(\d+) ", str(option))
        if m is None:
            return self.session.say("pick a finished trial first", "warn")
        label = trial_label(self.selected, int(m.group(1)))
        self.session.catalog.refresh()
        if label not in self.session.catalog:
            return self.session.say(f"trial {label} has no agent (yet)", "warn")
        return self.session.start_ab(label) if as_b else self.session.set_agent(label)

    def start(self, values_text: str, timesteps: Any, episodes: Any) -> str:
        """Start an α_s grid on the lab's stage (kinematic training, the lab's mode for evaluation)."""
        from .session import DEM_STAGE

        say = self.session.say
        try:
            values = parse_values(values_text)
            steps, eps = int(timesteps), int(episodes)
        except (ValueError, TypeError) as exc:
            return say(str(exc), "warn")
        if not STEPS_RANGE[0] <= steps <= STEPS_RANGE[1]:
            return say(f"a page sweep trains {STEPS_RANGE[0]:,} … {STEPS_RANGE[1]:,} steps per trial", "warn")
        if not EPISODES_RANGE[0] <= eps <= EPISODES_RANGE[1]:
            return say(f"a page sweep evaluates {EPISODES_RANGE[0]} … {EPISODES_RANGE[1]} episodes per trial", "warn")
        stage = self.session.stage
        if stage == DEM_STAGE:
            return say("a sweep trains on a curriculum stage; switch from the loaded DEM first", "warn")
        try:
            study = self.process.start(stage, self.session.small, values, steps, eps, self.session.env.cfg.mode)
        except (ValueError, OSError) as exc:
            return say(str(exc), "warn")
        self._follow = study
        self._wake.set()
        eta, _ = self.process.eta(0)
        return say(f"sweep {study}: α_s = {', '.join(f'{v:g}' for v in values)} on {self.session.stage_label()}, "
                   f"{steps:,} steps and {eps} evaluation episodes per trial, in a separate process; "
                   f"about {_fmt_s(eta)}")

    def stop(self) -> str:
        msg = self.process.stop()
        self._wake.set()
        return self.session.say(msg) if msg.startswith("stopping") else msg


_LABS_LOCK = threading.Lock()


def lab_of(session) -> SweepLab:
    """The session's SweepLab, made once (browsers connecting and the publisher may ask together)."""
    with _LABS_LOCK:
        lab = session.__dict__.get("_sweeps")
        if lab is None:
            lab = session.__dict__["_sweeps"] = SweepLab(session)
        return lab
