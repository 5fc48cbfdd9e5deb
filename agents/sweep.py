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

import dataclasses
import hashlib
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

#: The figures each trial reports, in ``--json`` order (agents.metrics.aggregate's names).
METRICS = ("success_rate", "slip_rate_measured", "slip_angle_measured_deg", "path_length_m",
           "max_pitch_deg", "max_roll_deg")
#: Keys of one trial in the ``--json`` report (issue 14).
TRIAL_KEYS = ("number", "params", "seed", *METRICS, "wall_s", "agent")
#: What ``objective`` may be for a search: "success" (TPE) or "both" (NSGA-II: success vs slip).
OBJECTIVES = ("success", "both")
BACKENDS = ("local", "ray")
EVAL_SEED = 0  # every trial is evaluated on tasks 0 … E-1 (held-out maps, see module docstring)


class SweepError(ValueError):
    """Bad sweep input: an unknown parameter, an empty grid, a bad range, an unreachable Ray."""


@dataclass(frozen=True)
class Range:
    """A searched interval (``--search name=lo:hi[:log]``)."""

    low: float
    high: float
    log: bool = False
    integer: bool = False  # the setting is an int (suggest_int)


@dataclass
class SweepSpec:
    """What ``lunar-demo sweep`` was asked to do. Parameter values are already typed and checked."""

    stages: list[str]
    timesteps: int
    grid: dict[str, list[Any]] = field(default_factory=dict)  # full name → values
    search: dict[str, Range] = field(default_factory=dict)  # full name → interval
    kinds: dict[str, str] = field(default_factory=dict)  # full name → "env" (an env setting) or "hp" (a preset field)
    trials: int = 8  # points a search samples (each on every seed)
    objective: str = "success"  # search only, see OBJECTIVES
    seeds: int = 2  # training seeds 0 … seeds-1 per point
    eval_episodes: int = 20
    eval_stage: str = ""  # default: the last training stage
    eval_mode: str = "physics"  # measured slip needs physics
    mode: str = "kinematic"  # training dynamics
    small: bool = False
    algo: str = "ppo"
    preset: str = "fast"
    n_envs: Optional[int] = None  # envs per trial (the preset's by default); a Ray task asks this many CPUs
    init: str = ""  # fine-tune every trial from this agent folder
    overrides: dict[str, Any] = field(default_factory=dict)  # fixed env settings (--set), nested
    hyper: dict[str, Any] = field(default_factory=dict)  # fixed preset overrides (--hp)
    set_items: list[str] = field(default_factory=list)  # --set as typed, for the commands
    hp_items: list[str] = field(default_factory=list)  # --hp as typed
    runs_dir: str = "runs"
    storage: str = ""  # default: sqlite:///<runs_dir>/sweeps.db
    study: str = ""  # default: the parameters' names and a hash of the settings
    backend: str = "local"
    ray_address: str = ""
    jobs: Optional[int] = None  # trials at once (local default 1; Ray default: the cluster's CPUs / per-trial CPUs)

    def __post_init__(self) -> None:
        self.eval_stage = self.eval_stage or self.stages[-1]
        self.storage = self.storage or default_storage(self.runs_dir)
        self.study = self.study or default_study_name(self)

    @property
    def names(self) -> list[str]:
        return list(self.grid) + list(self.search)

    @property
    def points(self) -> int:
        """How many points the sweep has (grid combinations or searched points)."""
        return math.prod(len(v) for v in self.grid.values()) if self.grid else self.trials

    def study_dir(self) -> Path:
        return Path(self.runs_dir) / "sweeps" / self.study


# ---------------------------------------------------------------- parameters
def env_setting_names() -> dict[str, list[str]]:
    """Every env setting's last name → its full dotted names (``alpha_s`` → ``reward.alpha_s``)."""
    from lunar_env.config import EnvConfig

    out: dict[str, list[str]] = {}

    def walk(obj: Any, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, f"{prefix}{f.name}.")
            else:
                out.setdefault(f.name, []).append(prefix + f.name)

    walk(EnvConfig(), "")
    return out


def env_default(name: str) -> Any:
    """The default of a dotted env setting (its type decides int or float)."""
    from lunar_env.config import EnvConfig

    node: Any = EnvConfig()
    for part in name.split("."):
        node = getattr(node, part)
    return node


def resolve_name(name: str, algo: str, preset_name: str) -> tuple[str, str]:
    """A swept name → ``(kind, full name)``: "env" for a setting ``--set`` accepts, "hp" for a
    field ``--hp`` accepts. A plain name is first an env setting's last part, when only one
    setting has it (``alpha_s`` → ``reward.alpha_s``), then a preset field (``ent_coef``)."""
    if "." in name:
        return "env", name
    # Env names first: a preset field needs agents.algos (torch, seconds to import), and
    # no preset field shares its name with an env setting.
    full = env_setting_names().get(name, [])
    if len(full) == 1:
        return "env", full[0]
    if len(full) > 1:
        raise SweepError(f"parameter '{name}' is ambiguous: it may be {', '.join(full)}; give the full name")
    from .algos import preset

    fields = {f.name for f in dataclasses.fields(preset(algo, preset_name))}
    if name in fields:
        return "hp", name
    raise SweepError(
        f"unknown parameter '{name}': sweep an env setting by the name --set accepts (section.key, e.g. "
        f"reward.alpha_s or reward.theta_max) or a {algo} {preset_name} hyperparameter by the name --hp accepts "
        f"({', '.join(sorted(fields))})")


# -------------------------------------------------------------------- names
def default_storage(runs_dir: str | Path) -> str:
    return f"sqlite:///{Path(runs_dir) / 'sweeps.db'}"


def fingerprint(spec: SweepSpec) -> dict[str, Any]:
    """What makes two sweeps' trials comparable (not: seeds and the number of search points,
    so a re-run with more of either extends the same study)."""
    space = ({"grid": {k: list(v) for k, v in spec.grid.items()}} if spec.grid else
             {"search": {k: dataclasses.asdict(r) for k, r in spec.search.items()}, "objective": spec.objective})
    return {
        "algo": spec.algo, "preset": spec.preset, "stages": list(spec.stages), "timesteps": spec.timesteps,
        "init": spec.init, "n_envs": spec.n_envs, "mode": spec.mode, "small": spec.small,
        "eval_stage": spec.eval_stage, "eval_mode": spec.eval_mode, "eval_episodes": spec.eval_episodes,
        "eval_seed": EVAL_SEED, "overrides": spec.overrides, "hyper": spec.hyper, **space,
    }


def default_study_name(spec: SweepSpec) -> str:
    """``<params>-<hash of the settings>``: the same command gives the same study."""
    digest = hashlib.sha1(json.dumps(fingerprint(spec), sort_keys=True, default=str).encode()).hexdigest()[:8]
    return f"{'+'.join(spec.names) or 'sweep'}-{digest}"


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def sweep_command(spec: SweepSpec) -> str:
    """The ``lunar-demo sweep`` command that makes (or resumes) this study."""
    parts = [f"lunar-demo sweep --stages {','.join(spec.stages)} --timesteps {spec.timesteps}"]
    parts += [f"--grid {k}={','.join(_fmt_value(x) for x in v)}" for k, v in spec.grid.items()]
    parts += [f"--search {k}={r.low:g}:{r.high:g}{':log' if r.log else ''}" for k, r in spec.search.items()]
    if spec.search:
        parts.append(f"--trials {spec.trials} --objective {spec.objective}")
    parts.append(f"--seeds {spec.seeds} --eval-episodes {spec.eval_episodes} --eval-stage {spec.eval_stage} "
                 f"--eval-mode {spec.eval_mode} --mode {spec.mode} --algo {spec.algo} --preset {spec.preset}")
    if spec.n_envs:
        parts.append(f"--n-envs {spec.n_envs}")
    if spec.small:
        parts.append("--small")
    if spec.init:
        parts.append(f"--init {spec.init}")
    parts += [f"--set {s}" for s in spec.set_items] + [f"--hp {h}" for h in spec.hp_items]
    parts.append(f"--storage {spec.storage} --study {spec.study} --runs-dir {spec.runs_dir}")
    return " ".join(parts)


# -------------------------------------------------------------------- trials
def _nest(dotted: str, value: Any, into: dict[str, Any]) -> dict[str, Any]:
    node = into
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return into


def _merged(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = json.loads(json.dumps(base))
    for k, v in extra.items():
        out[k] = _merged(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def make_job(spec: SweepSpec, number: int, params: dict[str, Any], seed: int) -> dict[str, Any]:
    """Everything a worker needs for one trial, as plain values (it pickles, and ships to Ray)."""
    out = (spec.study_dir() / f"trial-{number:04d}").resolve()
    env: dict[str, Any] = {}
    hyper = dict(spec.hyper)
    for name, value in params.items():
        if spec.kinds[name] == "env":
            _nest(name, value, env)
        else:
            hyper[name] = value
    overrides = _merged(spec.overrides, env)
    sets = spec.set_items + [f"{k}={_fmt_value(v)}" for k, v in params.items() if spec.kinds[k] == "env"]
    hps = spec.hp_items + [f"{k}={_fmt_value(v)}" for k, v in params.items() if spec.kinds[k] == "hp"]
    train_cmd = (f"lunar-demo train --algo {spec.algo} --stages {','.join(spec.stages)} --timesteps {spec.timesteps} "
                 f"--preset {spec.preset}" + (f" --n-envs {spec.n_envs}" if spec.n_envs else "")
                 + f" --seed {seed} --out {out} --mode {spec.mode}" + (" --small" if spec.small else "")
                 + "".join(f" --set {s}" for s in sets) + "".join(f" --hp {h}" for h in hps)
                 + (f" --init {spec.init}" if spec.init else ""))
    eval_cmd = (f"lunar-demo eval --agent {out} --stage {spec.eval_stage} --episodes {spec.eval_episodes} "
                f"--seed {EVAL_SEED} --mode {spec.eval_mode}" + (" --small" if spec.small else "") + " --json")
    return {
        "number": number, "params": params, "seed": seed, "out": str(out),
        "log": str(out.parent / f"{out.name}.log"),
        "command": f"{train_cmd} && {eval_cmd} > {out / 'eval.json'}",
        "train": {"algo": spec.algo, "stages": list(spec.stages), "timesteps": spec.timesteps, "preset": spec.preset,
                  "n_envs": spec.n_envs, "seed": seed, "out": str(out), "mode": spec.mode, "small": spec.small,
                  "overrides": overrides, "hyper": hyper, "init": spec.init, "command": train_cmd},
        "eval": {"stage": spec.eval_stage, "episodes": spec.eval_episodes, "seed": EVAL_SEED,
                 "mode": spec.eval_mode, "small": spec.small},
    }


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


# ------------------------------------------------------------------ backends
_PRELOAD = ["torch", "stable_baselines3", "lunar_demo.agents.train", "lunar_demo.agents.evaluate", "lunar_env.env"]


def _local_entry(fn: Callable[[dict], dict], job: dict[str, Any], conn) -> None:
    """A local trial process: its own process group (the driver stops the whole trial,
    vec-env workers included; the terminal's Ctrl-C reaches only the driver)."""
    os.setsid()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        conn.send(("ok", fn(job)))
    except BaseException as exc:  # noqa: BLE001 - reported to the driver, which marks the trial failed
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class LocalPool:
    """Each trial a fresh process forked from a forkserver that has the stack imported
    (a clean process per trial at a fraction of a second, not an interpreter start)."""

    def __init__(self, fn: Callable[[dict], dict]) -> None:
        import multiprocessing as mp

        self.fn = fn
        self.ctx = mp.get_context("forkserver")
        self.ctx.set_forkserver_preload(_PRELOAD)  # ignored if this process's forkserver already runs
        self.procs: dict[int, tuple[Any, Any]] = {}

    def submit(self, job: dict[str, Any]) -> None:
        recv, send = self.ctx.Pipe(duplex=False)
        p = self.ctx.Process(target=_local_entry, args=(self.fn, job, send), daemon=False)
        p.start()
        send.close()
        self.procs[job["number"]] = (p, recv)

    def wait(self, timeout: float) -> list[tuple[int, bool, Any]]:
        from multiprocessing.connection import wait

        if not self.procs:
            return []
        ready = wait([r for _, r in self.procs.values()] + [p.sentinel for p, _ in self.procs.values()], timeout)
        done = []
        for number, (p, recv) in list(self.procs.items()):
            if recv not in ready and p.sentinel not in ready:
                continue
            try:
                status, payload = recv.recv()
            except (EOFError, OSError):
                p.join(5)
                status, payload = "error", f"the trial process died (exit code {p.exitcode})"
            p.join(10)
            recv.close()
            del self.procs[number]
            done.append((number, status == "ok", payload))
        return done

    def cancel_all(self) -> None:
        for p, recv in self.procs.values():
            try:
                os.killpg(p.pid, signal.SIGKILL)  # the trial and the env workers it started
            except (ProcessLookupError, PermissionError):
                p.kill()
        for p, recv in self.procs.values():
            p.join(10)
            recv.close()
        self.procs.clear()

    def close(self) -> None:
        self.cancel_all()


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Fail fast, with the fix, when a ``host:port`` (or ``ray://host:port``) is not reachable."""
    if address in ("", "auto", "local"):
        return
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise SweepError(f"--ray-address {address!r} must look like HOST:PORT (the head node's GCS port, e.g. "
                         "10.0.0.5:6379), ray://HOST:10001, or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise SweepError(f"--ray-address {address}: cannot reach it ({exc.strerror or exc}); start the cluster "
                         "with `ray start --head` on that machine, check the address and firewall, or leave "
                         "--ray-address out to run on a local Ray") from None


class RayPool:
    """Each trial a Ray task asking for as many CPUs as it runs envs (``max_retries=0``:
    a failed trial is Optuna's to retry, on the next run)."""

    def __init__(self, fn: Callable[[dict], dict], cpus: int, address: str = "", local_cpus: Optional[int] = None) -> None:
        import ray

        check_ray_address(address)
        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
            try:
                if address:
                    ray.init(address=address, **kw)
                else:
                    ray.init(num_cpus=local_cpus, **kw)
            except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
                raise SweepError(f"--backend ray: could not connect to Ray at {address or 'a new local instance'}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
            self.started = True
        self.task = ray.remote(num_cpus=cpus, max_retries=0)(fn)
        self.refs: dict[Any, int] = {}

    def capacity(self, cpus: int) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1) // max(1, cpus)))

    def submit(self, job: dict[str, Any]) -> None:
        self.refs[self.task.remote(job)] = job["number"]

    def wait(self, timeout: float) -> list[tuple[int, bool, Any]]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=timeout)
        done = []
        for ref in ready:
            number = self.refs.pop(ref)
            try:
                done.append((number, True, self.ray.get(ref)))
            except Exception as exc:  # noqa: BLE001 - RayTaskError and friends: the trial failed
                lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
                done.append((number, False, lines[-1] if lines else type(exc).__name__))
        return done

    def cancel_all(self) -> None:
        for ref in self.refs:
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already finished
                pass
        self.refs.clear()

    def close(self) -> None:
        self.cancel_all()
        if self.started:
            self.ray.shutdown()


# --------------------------------------------------------------------- study
def _storage(url: str):
    import optuna

    if url.startswith("sqlite:///"):
        path = Path(url[len("sqlite:///"):])
        path.parent.mkdir(parents=True, exist_ok=True)
        # A viewer may read while the driver writes: wait for SQLite's lock instead of failing.
        return optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 30}})
    return url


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


def _directions(spec: SweepSpec) -> list[str]:
    if spec.search and spec.objective == "success":
        return ["maximize"]
    return ["maximize", "minimize"]  # success rate up, measured slip rate down


def open_study(spec: SweepSpec):
    """Create or load the study; refuse a named study made by a different sweep."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(storage=_storage(spec.storage), study_name=spec.study, sampler=_sampler(spec),
                                directions=_directions(spec), load_if_exists=True)
    want = json.loads(json.dumps(fingerprint(spec), default=str))
    have = study.user_attrs.get("sweep")
    if have is None:
        if hasattr(study, "set_metric_names"):  # the dashboard's labels for the objectives
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # experimental in some Optuna versions
                study.set_metric_names(["success_rate", "slip_rate_measured"][:len(_directions(spec))])
        study.set_user_attr("sweep", want)
        study.set_user_attr("command", sweep_command(spec))
        study.set_user_attr("runs_dir", str(Path(spec.runs_dir).resolve()))
    elif have != want:
        diff = [f"{k} {have.get(k)!r} → {want.get(k)!r}" for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)]
        raise SweepError(f"study '{spec.study}' in {spec.storage} was made by another sweep (it differs in "
                         f"{'; '.join(diff)}); give the same settings to resume it, or name another --study")
    if [d.name.lower() for d in study.directions] != _directions(spec):
        raise SweepError(f"study '{spec.study}' optimises {[d.name.lower() for d in study.directions]}; "
                         f"name another --study for this objective")
    return study


def _pkey(params: dict[str, Any]) -> str:
    return json.dumps(params, sort_keys=True, default=str)


def _trial_params(t) -> dict[str, Any]:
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
        params = _trial_params(t)
        if set(params) != set(spec.names):
            continue  # not this sweep's (a trial enqueued by hand, say)
        k = _pkey(params)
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


def _suggest(trial, spec: SweepSpec) -> dict[str, Any]:
    params: dict[str, Any] = {}
    for name, values in spec.grid.items():
        params[name] = trial.suggest_categorical(name, values)
    for name, r in spec.search.items():
        if r.integer:
            params[name] = trial.suggest_int(name, int(r.low), int(r.high), log=r.log)
        else:
            params[name] = trial.suggest_float(name, r.low, r.high, log=r.log)
    return params


def _values(spec: SweepSpec, metrics: dict[str, Any]) -> list[float]:
    vals = [float(metrics["success_rate"]), float(metrics["slip_rate_measured"])]
    return vals[:len(_directions(spec))]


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
    from optuna.trial import TrialState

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
    pool: Any = None
    try:
        if spec.backend == "ray":
            pool = RayPool(trial_fn, cpus, spec.ray_address, local_cpus=(spec.jobs * cpus) if spec.jobs else None)
            jobs = spec.jobs or pool.capacity(cpus)
        else:
            pool = LocalPool(trial_fn)
            jobs = spec.jobs or 1
    except BaseException:
        _restore_signals(handlers)
        raise
    run["jobs"] = jobs
    if progress:
        progress({"event": "plan", **todo, "jobs": jobs, "backend": spec.backend, "study": spec.study,
                  "storage": spec.storage})
    driver = {"host": socket.gethostname(), "pid": os.getpid()}
    inflight: dict[int, tuple[Any, dict[str, Any], float]] = {}
    new_left = todo["new_points"]
    walls: list[float] = []
    overheads: list[float] = []
    total = todo["to_run"]
    t_loop = time.perf_counter()

    def report(row: Optional[dict[str, Any]] = None) -> None:
        if not progress:
            return
        done = run["ran"] + run["failed"]
        left = total - done
        eta = None
        if walls:
            eta = left * (sum(walls) / len(walls)) / max(1, min(jobs, left)) if left else 0.0
        progress({"done": done, "total": total, "failed": run["failed"], "running": len(inflight), "eta_s": eta,
                  "elapsed_s": time.perf_counter() - t_loop, "trial": row})

    def start_one() -> bool:
        nonlocal new_left
        waiting = len(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))
        if not waiting and not new_left:
            return False
        trial = study.ask()
        params = _suggest(trial, spec)
        if "seed" in trial.user_attrs:
            seed = int(trial.user_attrs["seed"])
        else:  # a point the sampler just picked: its first seed here, the others queued
            seed = 0
            trial.set_user_attr("seed", 0)
            for s in range(1, spec.seeds):
                study.enqueue_trial(params, user_attrs={"seed": s})
            if not waiting:
                new_left -= 1
        job = make_job(spec, trial.number, params, seed)
        for k in ("command", "out", "log"):
            trial.set_user_attr("run" if k == "out" else k, job[k])
        trial.set_user_attr("driver", driver)
        pool.submit(job)
        inflight[trial.number] = (trial, job, time.perf_counter())
        report()
        return True

    def finish(number: int, ok: bool, payload: Any) -> None:
        trial, job, t0 = inflight.pop(number)
        wall = time.perf_counter() - t0
        trial.set_user_attr("wall_s", wall)
        if ok:
            for k, v in payload.items():
                trial.set_user_attr(k, v)
            study.tell(trial, _values(spec, payload["metrics"]))
            run["ran"] += 1
            walls.append(wall)
            overheads.append(wall - payload["train_s"] - payload["eval_s"])
        else:
            trial.set_user_attr("error", str(payload)[-2000:])
            study.tell(trial, state=TrialState.FAIL)
            run["failed"] += 1
            run["errors"].append({"number": number, "error": str(payload)[-500:], "log": job["log"]})
        report(_row_from(trial.number, job, ok, payload, wall))

    try:
        while True:
            # Stop asking after a failure before any success: a broken setup fails once, not N times.
            halted = (stop is not None and stop.is_set()) or (run["failed"] and not run["ran"])
            while not halted and len(inflight) < jobs and start_one():
                pass
            if not inflight:
                break
            for number, ok, payload in pool.wait(timeout=1.0):
                finish(number, ok, payload)
    except KeyboardInterrupt:
        n_running = len(inflight)
        _stop_running(study, pool, inflight)
        raise KeyboardInterrupt({"study": spec.study, "storage": spec.storage, "ran": run["ran"],
                                 "failed": run["failed"] + n_running,
                                 "signal": stopped_by[0] if stopped_by else "SIGINT"}) from None
    finally:
        pool.close()
        _restore_signals(handlers)
    run["wall_s"] = time.perf_counter() - t_start
    run["loop_s"] = time.perf_counter() - t_loop
    run["trial_wall_s"] = walls
    run["overhead_per_trial_s"] = (sum(overheads) / len(overheads)) if overheads else None
    return {**sweep_report(study, spec.storage), "run": run}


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


def _stop_running(study, pool, inflight: dict[int, tuple[Any, dict, float]]) -> None:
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


# -------------------------------------------------------------------- reading
def read_trials(storage: str, study: str) -> list[dict[str, Any]]:
    """Every trial of a study, oldest first: ``number``, ``state`` (COMPLETE, RUNNING,
    FAIL, WAITING), ``params`` (without the seed), ``seed``, the figures (None until it
    completes), ``wall_s``, ``agent`` (its run folder: ``eval --agent`` and the lab load
    it), ``command``, ``log``, ``error``. Safe to call while a sweep runs."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    st = optuna.load_study(study_name=study, storage=_storage(storage))
    rows = []
    for t in st.get_trials(deepcopy=False):
        ua = t.user_attrs
        m = ua.get("metrics") or {}
        rows.append({
            "number": t.number, "state": t.state.name, "params": _trial_params(t), "seed": ua.get("seed", 0),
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
            summaries = optuna.get_all_study_summaries(_storage(url), include_best_trial=False)
        except Exception:  # noqa: BLE001 - not an Optuna database
            continue
        for s in summaries:
            st = optuna.load_study(study_name=s.study_name, storage=_storage(url))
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


def pareto_front(rows: Sequence[dict[str, Any]]) -> list[int]:
    """Trial numbers not dominated in (success rate up, measured slip rate down)."""
    pts = [(r["number"], r["success_rate"], r["slip_rate_measured"]) for r in rows
           if r["success_rate"] is not None and r["slip_rate_measured"] is not None]
    front = []
    for n, s, p in pts:
        if not any((s2 >= s and p2 <= p) and (s2 > s or p2 < p) for _, s2, p2 in pts):
            front.append(n)
    return sorted(front)


def summarize(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per point (one set of parameter values): the seeds and each figure's mean ± sd over
    them (sample sd; None with one seed)."""
    import numpy as np

    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(_pkey(r["params"]), []).append(r)
    out = []
    for rs in groups.values():
        entry: dict[str, Any] = {"params": rs[0]["params"], "seeds": sorted(r["seed"] for r in rs), "n": len(rs)}
        for k in METRICS:
            vals = [float(r[k]) for r in rs if r[k] is not None]
            entry[k] = {"mean": float(np.mean(vals)) if vals else None,
                        "sd": float(np.std(vals, ddof=1)) if len(vals) > 1 else None}
        out.append(entry)
    out.sort(key=lambda e: [(_sortable(e["params"][k])) for k in sorted(e["params"])])
    return out


def _sortable(v: Any) -> tuple[int, Any]:
    return (0, float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, str(v))


def sweep_report(study, storage: str) -> dict[str, Any]:
    """The ``--json`` report of a study (issue 14): its complete trials, the Pareto front, the summary."""
    name = study if isinstance(study, str) else study.study_name
    rows = [r for r in read_trials(storage, name) if r["state"] == "COMPLETE"]
    trials = [{k: r[k] for k in TRIAL_KEYS} for r in rows]
    return {"study": name, "storage": storage, "trials": trials, "pareto": pareto_front(rows),
            "summary": summarize(rows)}


def format_sweep(res: dict[str, Any]) -> str:
    """A table of the complete trials, the Pareto front and the per-point means."""
    def f(v: Any, fmt: str) -> str:
        return "—" if v is None else format(v, fmt)

    lines = [f"study {res['study']} in {res['storage']}: {len(res['trials'])} complete trial(s)"]
    run = res.get("run")
    if run:
        extra = (f", {run['failed']} failed" if run["failed"] else "") + (
            f", {run['running_elsewhere']} running in another sweep" if run.get("running_elsewhere") else "")
        lines.append(f"this run: {run['ran']} trial(s) run{extra} in {run['wall_s']:.1f} s"
                     + ("" if run["ran"] or run["failed"] else " (nothing left to run)"))
        for e in run["errors"][:5]:
            lines.append(f"  trial {e['number']} failed: {e['error'].splitlines()[-1] if e['error'] else ''} (log {e['log']})")
    texts = {t["number"]: ", ".join(f"{k}={_fmt_value(v)}" for k, v in t["params"].items()) for t in res["trials"]}
    w = min(60, max([len("params"), *map(len, texts.values())]))
    lines.append(f"{'#':>4} {'params':{w}} {'seed':>4} {'success':>8} {'slip':>7} {'slip°':>6} {'path m':>7} "
                 f"{'pitch°':>6} {'roll°':>6} {'wall s':>7}  agent")
    front = set(res["pareto"])
    for t in res["trials"]:
        lines.append(f"{t['number']:>4} {texts[t['number']]:{w}.{w}} {t['seed']:>4} {f(t['success_rate'], '.0%'):>8} "
                     f"{f(t['slip_rate_measured'], '.4f'):>7} {f(t['slip_angle_measured_deg'], '.2f'):>6} "
                     f"{f(t['path_length_m'], '.1f'):>7} {f(t['max_pitch_deg'], '.1f'):>6} {f(t['max_roll_deg'], '.1f'):>6} "
                     f"{t['wall_s'] or 0:>7.1f}{' *' if t['number'] in front else '  '}{t['agent']}")
    lines.append("* on the Pareto front (success up, measured slip down): " + (", ".join(map(str, res["pareto"])) or "—"))
    for e in res["summary"]:
        p = ", ".join(f"{k}={_fmt_value(v)}" for k, v in e["params"].items())

        def ms(k: str, fmt: str) -> str:
            m = e[k]
            return f(m["mean"], fmt) + ("" if m["sd"] is None else f" ± {format(m['sd'], fmt)}")

        lines.append(f"{p} over {e['n']} seed(s): success {ms('success_rate', '.2f')}, slip "
                     f"{ms('slip_rate_measured', '.4f')}, max pitch {ms('max_pitch_deg', '.1f')}°")
    lines.append(f"view: optuna-dashboard {res['storage']}")
    if res.get("plots"):
        lines.append("plots: " + ", ".join(res["plots"]))
    return "\n".join(lines)


# ---------------------------------------------------------------------- plots
def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)


def plot_sweep(res: dict[str, Any], folder: str | Path) -> list[Path]:
    """``tradeoff.png`` (success vs measured slip, a point per trial coloured by the first
    swept value, the Pareto front drawn) and ``metrics_vs_<param>.png`` per swept parameter
    (each figure against it, mean ± sd over seeds, a line per value of the other parameters)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    trials = res["trials"]
    names = list(trials[0]["params"]) if trials else []
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    if trials:
        first = names[0] if names else None
        vals = [t["params"].get(first) for t in trials] if first else [0] * len(trials)
        xs = [t["slip_rate_measured"] for t in trials]
        ys = [t["success_rate"] for t in trials]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
        if numeric:
            sc = ax.scatter(xs, ys, c=[float(v) for v in vals], cmap="viridis", s=46, edgecolors="k", zorder=3)
            fig.colorbar(sc, ax=ax, label=first)
        else:
            cats = sorted({str(v) for v in vals})
            cmap = plt.get_cmap("tab10")
            for i, c in enumerate(cats):
                sel = [j for j, v in enumerate(vals) if str(v) == c]
                ax.scatter([xs[j] for j in sel], [ys[j] for j in sel], color=cmap(i % 10), s=46, edgecolors="k",
                           zorder=3, label=f"{first}={c}")
            ax.legend(fontsize=8)
        for t, x, y in zip(trials, xs, ys):
            ax.annotate(str(t["number"]), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        front = sorted((t for t in trials if t["number"] in set(res["pareto"])),
                       key=lambda t: (t["slip_rate_measured"], t["success_rate"]))
        if front:
            fx, fy = [t["slip_rate_measured"] for t in front], [t["success_rate"] for t in front]
            ax.plot(fx, fy, "r--", drawstyle="steps-post", lw=1.2, zorder=2)
            ax.scatter(fx, fy, s=150, facecolors="none", edgecolors="r", lw=1.5, zorder=4, label="Pareto front")
            ax.legend(fontsize=8)
    ax.set_xlabel("slip rate, measured (mean per step)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{res['study']}: safety vs success ({len(trials)} trials)", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = folder / "tradeoff.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    labels = {"success_rate": "success rate", "slip_rate_measured": "slip rate (measured)",
              "slip_angle_measured_deg": "slip angle [deg]", "path_length_m": "path length [m] (successes)",
              "max_pitch_deg": "max pitch [deg]", "max_roll_deg": "max roll [deg]"}
    for name in names:
        others = [n for n in names if n != name]
        groups: dict[str, list[dict[str, Any]]] = {}
        for e in res["summary"]:
            groups.setdefault(", ".join(f"{o}={_fmt_value(e['params'][o])}" for o in others), []).append(e)
        xs_all = sorted({_sortable(e["params"][name]) for e in res["summary"]})
        categorical = any(kind == 1 for kind, _ in xs_all)
        pos = {v: i for i, (_, v) in enumerate(xs_all)}
        fig, axes = plt.subplots(2, 3, figsize=(12, 6.4))
        for ax, key in zip(axes.flat, METRICS):
            for label, es in groups.items():
                es = sorted(es, key=lambda e: _sortable(e["params"][name]))
                pts = [(e["params"][name], e[key]["mean"], e[key]["sd"] or 0.0) for e in es if e[key]["mean"] is not None]
                if not pts:
                    continue
                x = [pos[_sortable(v)[1]] if categorical else float(v) for v, _, _ in pts]
                ax.errorbar(x, [m for _, m, _ in pts], yerr=[s for _, _, s in pts], marker="o", capsize=3,
                            label=label or None)
            if categorical:
                ax.set_xticks(range(len(xs_all)), [str(v) for _, v in xs_all])
            ax.set_xlabel(name)
            ax.set_ylabel(labels[key])
            ax.grid(alpha=0.3)
        if others:
            axes.flat[0].legend(fontsize=7)
        fig.suptitle(f"{res['study']}: mean ± sd over seeds", fontsize=10)
        fig.tight_layout()
        p = folder / f"metrics_vs_{_safe(name)}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths
