"""The Optuna study behind a sweep: its storage and sampler, opening (or refusing) a named
study, planning what is left to run, and reading any study's trials back (for the
report and for a viewer, while a sweep runs)."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from .sweep_spec import METRICS, SweepError, SweepSpec, fingerprint, sweep_command


def open_storage(url: str):
    """The storage behind ``url``; for SQLite, an RDBStorage that waits for the file's lock.

    Opening a new SQLite storage creates its tables, and Optuna checks for each table and
    then creates it: two processes opening one new file at once (a sweep and a viewer
    polling it, two sweeps) can both find a table missing, and the second then fails with
    "table ... already exists". The creation is therefore serialised by an advisory lock
    on the file (``flock``, which SQLite's own POSIX locks do not touch), and a process
    that opens the file without this function still only costs a retry."""
    import optuna

    if not url.startswith("sqlite:///"):
        return url
    path = Path(url[len("sqlite:///"):])
    path.parent.mkdir(parents=True, exist_ok=True)
    def storage():
        # A viewer may read while the driver writes: wait for SQLite's lock instead of failing.
        return optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 30}})

    with _creation_lock(path):
        for attempt in range(STORAGE_TRIES - 1):
            try:
                return storage()
            except Exception as e:  # noqa: BLE001 - SQLAlchemy's OperationalError or Optuna's wrapper of it
                if not _creation_race(e):
                    raise
                time.sleep(0.2 * (attempt + 1))
        return storage()  # the last try raises what it meets


STORAGE_TRIES = 5


def _creation_race(e: BaseException) -> bool:
    """Whether ``e`` is what a concurrent creation of the same tables raises."""
    text = f"{e} {e.__cause__ or ''}".lower()
    return "already exists" in text or "unique constraint" in text or "database is locked" in text


@contextlib.contextmanager
def _creation_lock(path: Path):
    try:
        import fcntl
    except ImportError:  # not POSIX: the retries alone
        yield
        return
    with open(path, "ab") as fh:  # an empty file is an empty SQLite database
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _grid_sampler_class():
    import optuna

    class GridSampler(optuna.samplers.GridSampler):
        """Optuna's grid sampler, minus its ``study.stop()`` when the grid is used up: that
        works only inside ``study.optimize``, and here the driver (ask and tell) knows when
        the sweep is done."""

        def after_trial(self, study, trial, state, values) -> None:
            return None

    return GridSampler


def _sampler(spec: SweepSpec):
    import optuna

    if spec.grid:
        return _grid_sampler_class()(spec.grid, seed=0)
    if spec.objective == "both":
        return optuna.samplers.NSGAIISampler(population_size=max(4, min(50, spec.trials // 2)), seed=0)
    return optuna.samplers.TPESampler(seed=0)


def directions(spec: SweepSpec) -> list[str]:
    if spec.search and spec.objective == "success":
        return ["maximize"]
    return ["maximize", "minimize"]  # success rate up, measured slip rate down


def open_study(spec: SweepSpec):
    """Create or load the study; refuse a named study made by a different sweep."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(storage=open_storage(spec.storage), study_name=spec.study, sampler=_sampler(spec),
                                directions=directions(spec), load_if_exists=True)
    want = json.loads(json.dumps(fingerprint(spec), default=str))
    have = study.user_attrs.get("sweep")
    if have is None:
        if hasattr(study, "set_metric_names"):  # the dashboard's labels for the objectives
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # experimental in some Optuna versions
                study.set_metric_names(["success_rate", "slip_rate_measured"][:len(directions(spec))])
        study.set_user_attr("sweep", want)
        study.set_user_attr("command", sweep_command(spec))
        study.set_user_attr("runs_dir", str(Path(spec.runs_dir).resolve()))
    elif have != want:
        diff = [f"{k} {have.get(k)!r} → {want.get(k)!r}" for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)]
        raise SweepError(f"study '{spec.study}' in {spec.storage} was made by another sweep (it differs in "
                         f"{'; '.join(diff)}); give the same settings to resume it, or name another --study")
    if [d.name.lower() for d in study.directions] != directions(spec):
        raise SweepError(f"study '{spec.study}' optimises {[d.name.lower() for d in study.directions]}; "
                         f"name another --study for this objective")
    return study


def params_key(params: dict[str, Any]) -> str:
    return json.dumps(params, sort_keys=True, default=str)


def trial_params(t) -> dict[str, Any]:
    from optuna.trial import TrialState

    if t.state == TrialState.WAITING:
        return dict(t.system_attrs.get("fixed_params", {}))
    return dict(t.params)


def _alive(driver: Any) -> bool:
    """Is the sweep process that runs this trial still running (on this machine)?"""
    if not isinstance(driver, dict):
        return False
    if driver.get("host") != socket.gethostname():
        return True  # another machine's sweep: not ours to judge
    try:
        os.kill(int(driver.get("pid", -1)), 0)
    except (ProcessLookupError, ValueError, OverflowError):
        return False
    except PermissionError:
        return True
    return int(driver["pid"]) != os.getpid()


def plan(study, spec: SweepSpec) -> dict[str, Any]:
    """Mark trials whose sweep process is gone as failed, queue the missing seeds and
    retries of existing points, and count what is left to run."""
    from optuna.trial import TrialState

    stale = 0
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if not _alive(t.user_attrs.get("driver")):
            study.tell(t.number, state=TrialState.FAIL)
            stale += 1
    rank = {TrialState.COMPLETE: 3, TrialState.RUNNING: 2, TrialState.WAITING: 1}
    best: dict[tuple[str, int], int] = {}
    points: dict[str, dict[str, Any]] = {}
    for t in study.get_trials(deepcopy=False):
        params = trial_params(t)
        if set(params) != set(spec.names):
            continue  # not this sweep's (a trial enqueued by hand, say)
        k = params_key(params)
        points.setdefault(k, params)
        key = (k, int(t.user_attrs.get("seed", 0)))
        best[key] = max(best.get(key, 0), rank.get(t.state, 0))
    queued = 0
    for k, params in points.items():
        for s in range(spec.seeds):
            if best.get((k, s), 0) == 0:  # never ran, or only failed
                study.enqueue_trial(params, user_attrs={"seed": s})
                queued += 1
    waiting = len(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))
    new_points = max(0, spec.points - len(points))
    complete = sum(1 for v in best.values() if v == 3)
    elsewhere = sum(1 for v in best.values() if v == 2)
    return {"stale_failed": stale, "queued": queued, "waiting": waiting, "new_points": new_points,
            "to_run": waiting + new_points * spec.seeds, "complete": complete, "running_elsewhere": elsewhere}


def suggest(trial, spec: SweepSpec) -> dict[str, Any]:
    params: dict[str, Any] = {}
    for name, values in spec.grid.items():
        params[name] = trial.suggest_categorical(name, values)
    for name, r in spec.search.items():
        if r.integer:
            params[name] = trial.suggest_int(name, int(r.low), int(r.high), log=r.log)
        else:
            params[name] = trial.suggest_float(name, r.low, r.high, log=r.log)
    return params


def objective_values(spec: SweepSpec, metrics: dict[str, Any]) -> list[float]:
    vals = [float(metrics["success_rate"]), float(metrics["slip_rate_measured"])]
    return vals[:len(directions(spec))]


# -------------------------------------------------------------------- reading
def read_trials(storage: str, study: str) -> list[dict[str, Any]]:
    """Every trial of a study, oldest first: ``number``, ``state`` (COMPLETE, RUNNING,
    FAIL, WAITING), ``params`` (without the seed), ``seed``, the figures (None until it
    completes), ``wall_s``, ``agent`` (its run folder: ``eval --agent`` and the lab load
    it), ``command``, ``log``, ``error``. Safe to call while a sweep runs."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    st = optuna.load_study(study_name=study, storage=open_storage(storage))
    rows = []
    for t in st.get_trials(deepcopy=False):
        ua = t.user_attrs
        m = ua.get("metrics") or {}
        rows.append({
            "number": t.number, "state": t.state.name, "params": trial_params(t), "seed": ua.get("seed", 0),
            **{k: m.get(k) for k in METRICS}, "wall_s": ua.get("wall_s"), "agent": ua.get("run"),
            "command": ua.get("command"), "log": ua.get("log"), "error": ua.get("error"),
        })
    return rows


def list_studies(folder: str | Path) -> list[dict[str, Any]]:
    """The sweep studies in a runs folder's SQLite files (``*.db``): for each, ``storage``,
    ``study``, ``command``, the swept ``params``, the trial counts per state and when it
    started, newest first. A viewer lists these and reads one with :func:`read_trials`."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    out = []
    for db in sorted(Path(folder).glob("*.db")):
        url = f"sqlite:///{db}"
        try:
            summaries = optuna.get_all_study_summaries(open_storage(url), include_best_trial=False)
        except Exception:  # noqa: BLE001 - not an Optuna database
            continue
        for s in summaries:
            st = optuna.load_study(study_name=s.study_name, storage=open_storage(url))
            counts: dict[str, int] = {}
            for t in st.get_trials(deepcopy=False):
                counts[t.state.name.lower()] = counts.get(t.state.name.lower(), 0) + 1
            sweep = s.user_attrs.get("sweep", {})
            out.append({"storage": url, "study": s.study_name, "command": s.user_attrs.get("command"),
                        "params": list(sweep.get("grid", sweep.get("search", {}))), "trials": s.n_trials,
                        **{k: counts.get(k, 0) for k in ("complete", "running", "fail", "waiting")},
                        "start": s.datetime_start.isoformat() if s.datetime_start else None})
    out.sort(key=lambda d: d["start"] or "", reverse=True)
    return out
