"""What-if sweeps (issue 14): a grid or a search over env settings and preset
hyperparameters; each trial is a ``train`` followed by an ``eval`` on held-out tasks.

Nothing here schedules or stores work by itself: Optuna holds the study (its trials,
parameters, states and samplers, in a SQLite file by default, so a sweep resumes and
``optuna-dashboard sqlite:///runs/sweeps.db`` shows it), and each trial runs either as a
fresh local process (``backend="local"``, ``jobs`` at once) or as a Ray task
(``backend="ray"``, on a cluster or a local Ray). The driver is the only writer of the
study: it asks Optuna for a trial, hands the trial's plain job to a worker, and tells
Optuna the worker's figures (or ``FAIL``). Workers need no access to the storage, so a
Ray cluster needs only the package installed on its nodes (and, to keep the trials'
run folders, a file system the driver can read).

A *point* is one set of swept values; a *trial* is a point on one training seed.
``GridSampler`` (``--grid``), ``TPESampler`` (``--search``, one objective: success) or
``NSGAIISampler`` (``--search``, success vs measured slip) picks each point's first
trial; the point's other seeds, and retries of failed trials, are queued with
``enqueue_trial`` (as Optuna's ``RetryFailedTrialCallback`` does). Running the same
sweep again therefore runs only what is missing or failed.

Evaluation: every trial's agent is evaluated with ``agents.evaluate.evaluate`` on the
same tasks (episode seeds ``0 … E-1``, map seeds from ``EVAL_MAP_SEED_BASE``, above
every training map seed), so trials are compared on identical held-out tasks.

Layout: ``<runs>/sweeps.db`` (the default storage), and per trial
``<runs>/sweeps/<study>/trial-NNNN/`` (a ``train`` run folder: ``agent.json``,
``policy.pt``, ``episodes.csv``, ``config.yaml``; plus ``eval.json`` and ``trial.json``
with the trial's commands) and ``trial-NNNN.log`` beside it (the worker's output).

For a viewer: :func:`list_studies` lists the studies of a runs folder,
:func:`read_trials` reads any study's trials (running and failed ones included, so a
page can poll it while a sweep runs), :func:`sweep_report` gives the ``--json`` report.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

from .pools import LocalPool, RayPool, check_ray_address
from .study import list_studies, objective_values, open_study, plan, read_trials, suggest
from .sweep_report import format_sweep, pareto_front, plot_sweep, summarize, sweep_report
from .sweep_spec import (BACKENDS, EVAL_SEED, METRICS, OBJECTIVES, TRIAL_KEYS, Range, SweepError, SweepSpec,
                         default_storage, default_study_name, env_default, env_setting_names, fingerprint,
                         make_job, resolve_name, sweep_command)

__all__ = ["BACKENDS", "EVAL_SEED", "METRICS", "OBJECTIVES", "TRIAL_KEYS", "LocalPool", "Range", "RayPool",
           "SweepError", "SweepSpec", "check_ray_address", "default_storage", "default_study_name", "env_default",
           "env_setting_names", "fingerprint", "format_sweep", "list_studies", "make_job", "open_study",
           "pareto_front", "plan", "plot_sweep", "read_trials", "resolve_name", "run_sweep", "run_trial",
           "summarize", "sweep_command", "sweep_report"]


class _OutputTo:
    """Send this process's stdout and stderr (file descriptors too) to a log file, then restore."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __enter__(self) -> "_OutputTo":
        sys.stdout.flush()
        sys.stderr.flush()
        self.saved = (os.dup(1), os.dup(2))
        self.file = open(self.path, "a", buffering=1)
        os.dup2(self.file.fileno(), 1)
        os.dup2(self.file.fileno(), 2)
        return self

    def __exit__(self, *exc: Any) -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(self.saved[0], 1)
        os.dup2(self.saved[1], 2)
        for fd in self.saved:
            os.close(fd)
        self.file.close()


def run_trial(job: dict[str, Any]) -> dict[str, Any]:
    """One trial, in a worker: the project's own ``train`` then ``evaluate``; writes
    ``eval.json`` and ``trial.json`` into the run folder and returns the figures."""
    from .store import atomic_write_text

    t0 = time.perf_counter()
    out = Path(job["out"])
    out.parent.mkdir(parents=True, exist_ok=True)
    with _OutputTo(job["log"]):
        print(f"trial {job['number']}: {job['command']}", flush=True)
        from .evaluate import evaluate
        from .train import TrainSpec, train

        t1 = time.perf_counter()
        summary = train(TrainSpec(**job["train"], checkpoint_every=10**9))
        t2 = time.perf_counter()
        ev = job["eval"]
        res = evaluate(str(out), ev["stage"], episodes=ev["episodes"], seed=ev["seed"], mode=ev["mode"],
                       small=ev["small"])
        t3 = time.perf_counter()
        atomic_write_text(out / "eval.json", json.dumps(res, indent=2, default=_plain) + "\n")
    figures = {k: res.get(k) for k in (*METRICS, "slip_rate_model", "slip_angle_model_deg", "episodes")}
    result = {"metrics": figures, "timesteps": summary["timesteps"], "train_s": t2 - t1, "eval_s": t3 - t2,
              "worker_s": time.perf_counter() - t0, "host": socket.gethostname(), "pid": os.getpid()}
    atomic_write_text(out / "trial.json", json.dumps(
        {k: job[k] for k in ("number", "params", "seed", "command")} | result, indent=2, default=_plain) + "\n")
    return result


def _plain(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)



def run_sweep(spec: SweepSpec, progress: Optional[Callable[[dict[str, Any]], None]] = None,
              trial_fn: Callable[[dict], dict] = run_trial, stop: Optional[threading.Event] = None) -> dict[str, Any]:
    """Run what is missing of the sweep; return :func:`sweep_report` plus ``run`` (what this
    call did: trials run, failed, seconds, overhead per trial).

    Args:
        progress: called once with ``{"event": "plan", ...}`` (:func:`plan`'s counts, ``jobs``),
            then with ``{"done", "total", "failed", "running", "eta_s", "elapsed_s", "trial"}``
            when a trial starts or ends (``trial``: the ended one's row, see :func:`read_trials`).
        trial_fn: what a worker runs for a job (:func:`run_trial`; tests pass a stand-in).
            It must be importable by name (a module-level function).
        stop: when set, no new trial starts; running ones finish.

    Raises:
        SweepError: the study exists with other settings, or Ray cannot be reached.
        KeyboardInterrupt: after cancelling the running trials and marking them failed
            (finished ones are kept; the next run re-runs the failed ones).
    """
    t_start = time.perf_counter()
    if spec.backend not in BACKENDS:
        raise SweepError(f"unknown backend '{spec.backend}'; use {' or '.join(BACKENDS)}")
    if spec.backend == "ray":
        check_ray_address(spec.ray_address)  # a bad address is bad input even when nothing is left to run
    study = open_study(spec)
    todo = plan(study, spec)
    run: dict[str, Any] = {**todo, "ran": 0, "failed": 0, "errors": [], "backend": spec.backend}
    if todo["to_run"] == 0:
        run["wall_s"] = time.perf_counter() - t_start
        return {**sweep_report(study, spec.storage), "run": run}

    cpus = max(1, spec.n_envs or _preset_envs(spec))
    stopped_by: list[str] = []
    handlers = _take_signals(stopped_by)
    try:
        pool, jobs = _open_pool(spec, trial_fn, cpus)
    except BaseException:
        _restore_signals(handlers)
        raise
    run["jobs"] = jobs
    if progress:
        progress({"event": "plan", **todo, "jobs": jobs, "backend": spec.backend, "study": spec.study,
                  "storage": spec.storage})
    sweep = _SweepRun(spec, study, pool, jobs, run, todo, progress)
    try:
        sweep.loop(stop)
    except KeyboardInterrupt:
        n_running = len(sweep.inflight)
        _stop_running(study, pool, sweep.inflight)
        raise KeyboardInterrupt({"study": spec.study, "storage": spec.storage, "ran": run["ran"],
                                 "failed": run["failed"] + n_running,
                                 "signal": stopped_by[0] if stopped_by else "SIGINT"}) from None
    finally:
        pool.close()
        _restore_signals(handlers)
    run["wall_s"] = time.perf_counter() - t_start
    run["loop_s"] = time.perf_counter() - sweep.t_loop
    run["trial_wall_s"] = sweep.walls
    run["overhead_per_trial_s"] = (sum(sweep.overheads) / len(sweep.overheads)) if sweep.overheads else None
    return {**sweep_report(study, spec.storage), "run": run}


def _open_pool(spec: SweepSpec, trial_fn: Callable[[dict], dict], cpus: int) -> tuple[Any, int]:
    """The backend's pool and how many trials run at once."""
    if spec.backend == "ray":
        pool: Any = RayPool(trial_fn, cpus, spec.ray_address, local_cpus=(spec.jobs * cpus) if spec.jobs else None)
        return pool, spec.jobs or pool.capacity(cpus)
    return LocalPool(trial_fn), spec.jobs or 1


class _SweepRun:
    """One call of :func:`run_sweep` between its plan and its report: asks the study for
    trials, hands their jobs to the pool, and tells the study each trial's figures."""

    def __init__(self, spec: SweepSpec, study: Any, pool: Any, jobs: int, run: dict[str, Any], todo: dict[str, Any],
                 progress: Optional[Callable[[dict[str, Any]], None]]) -> None:
        self.spec, self.study, self.pool, self.jobs, self.run, self.progress = spec, study, pool, jobs, run, progress
        self.driver = {"host": socket.gethostname(), "pid": os.getpid()}
        #: trial number → (trial, its job or None before it is submitted, start time)
        self.inflight: dict[int, tuple[Any, Optional[dict[str, Any]], float]] = {}
        self.new_left = todo["new_points"]
        self.walls: list[float] = []
        self.overheads: list[float] = []
        self.total = todo["to_run"]
        self.t_loop = time.perf_counter()

    def loop(self, stop: Optional[threading.Event]) -> None:
        run = self.run
        while True:
            # Stop asking after a failure before any success: a broken setup fails once, not N times.
            halted = (stop is not None and stop.is_set()) or (run["failed"] and not run["ran"])
            while not halted and len(self.inflight) < self.jobs and self.start_one():
                pass
            if not self.inflight:
                break
            for number, ok, payload in self.pool.wait(timeout=1.0):
                self.finish(number, ok, payload)

    def report(self, row: Optional[dict[str, Any]] = None) -> None:
        if not self.progress:
            return
        done = self.run["ran"] + self.run["failed"]
        left = self.total - done
        eta = None
        if self.walls:
            eta = left * (sum(self.walls) / len(self.walls)) / max(1, min(self.jobs, left)) if left else 0.0
        self.progress({"done": done, "total": self.total, "failed": self.run["failed"], "running": len(self.inflight),
                       "eta_s": eta, "elapsed_s": time.perf_counter() - self.t_loop, "trial": row})

    def start_one(self) -> bool:
        from optuna.trial import TrialState

        spec, study = self.spec, self.study
        waiting = len(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))
        if not waiting and not self.new_left:
            return False
        trial = study.ask()
        # Registered at once: a Ctrl-C from here on (the attributes below are storage writes, slow
        # under load) marks it failed instead of leaving it RUNNING (seen in session 14's CI).
        self.inflight[trial.number] = (trial, None, time.perf_counter())
        params = suggest(trial, spec)
        if "seed" in trial.user_attrs:
            seed = int(trial.user_attrs["seed"])
        else:  # a point the sampler just picked: its first seed here, the others queued
            seed = 0
            trial.set_user_attr("seed", 0)
            for s in range(1, spec.seeds):
                study.enqueue_trial(params, user_attrs={"seed": s})
            if not waiting:
                self.new_left -= 1
        job = make_job(spec, trial.number, params, seed)
        for k in ("command", "out", "log"):
            trial.set_user_attr("run" if k == "out" else k, job[k])
        trial.set_user_attr("driver", self.driver)
        self.pool.submit(job)
        self.inflight[trial.number] = (trial, job, time.perf_counter())  # its wall time from the submit
        self.report()
        return True

    def finish(self, number: int, ok: bool, payload: Any) -> None:
        from optuna.trial import TrialState

        run = self.run
        trial, job, t0 = self.inflight.pop(number)
        wall = time.perf_counter() - t0
        trial.set_user_attr("wall_s", wall)
        if ok:
            for k, v in payload.items():
                trial.set_user_attr(k, v)
            self.study.tell(trial, objective_values(self.spec, payload["metrics"]))
            run["ran"] += 1
            self.walls.append(wall)
            self.overheads.append(wall - payload["train_s"] - payload["eval_s"])
        else:
            trial.set_user_attr("error", str(payload)[-2000:])
            self.study.tell(trial, state=TrialState.FAIL)
            run["failed"] += 1
            run["errors"].append({"number": number, "error": str(payload)[-500:], "log": job["log"]})
        self.report(_row_from(trial.number, job, ok, payload, wall))


def _take_signals(stopped_by: list[str]) -> Optional[tuple[Any, Any]]:
    """In the main thread: Ctrl-C raises KeyboardInterrupt, and so does SIGTERM (``kill``),
    so either leaves the study consistent. Returns the old handlers (None elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_term(signum: int, frame: Any) -> None:
        stopped_by.append("SIGTERM")
        raise KeyboardInterrupt("SIGTERM")

    # A process started in the background of a non-interactive shell inherits SIGINT
    # ignored (see agents/train.py); a sweep must still stop on Ctrl-C / kill -INT.
    return signal.signal(signal.SIGINT, signal.default_int_handler), signal.signal(signal.SIGTERM, on_term)


def _restore_signals(handlers: Optional[tuple[Any, Any]]) -> None:
    if handlers is not None:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


def _stop_running(study, pool, inflight: dict[int, tuple[Any, Optional[dict], float]]) -> None:
    """Ctrl-C: stop the running trials and mark them failed, ignoring further signals meanwhile."""
    from optuna.trial import TrialState

    main = threading.current_thread() is threading.main_thread()
    old = (signal.signal(signal.SIGINT, signal.SIG_IGN), signal.signal(signal.SIGTERM, signal.SIG_IGN)) if main else None
    try:
        if pool is not None:
            pool.cancel_all()
        for trial, job, _ in inflight.values():
            trial.set_user_attr("error", "interrupted (Ctrl-C or kill); re-run the sweep to run it again")
            study.tell(trial, state=TrialState.FAIL)
        inflight.clear()
    finally:
        _restore_signals(old)


def _preset_envs(spec: SweepSpec) -> int:
    from .algos import preset

    return int(preset(spec.algo, spec.preset).n_envs)


def _row_from(number: int, job: dict[str, Any], ok: bool, payload: Any, wall: float) -> dict[str, Any]:
    m = payload["metrics"] if ok else {}
    return {"number": number, "state": "COMPLETE" if ok else "FAIL", "params": job["params"], "seed": job["seed"],
            **{k: m.get(k) for k in METRICS}, "wall_s": wall, "agent": job["out"], "command": job["command"],
            "log": job["log"], "error": None if ok else str(payload)}
