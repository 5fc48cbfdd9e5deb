"""``lunar-demo sweep``: what-if sweeps on Optuna (and Ray). Thin: parses and checks the
input with the same validators as ``train --set/--hp``, then calls
:func:`agents.sweep.run_sweep`. Registered on the app by :func:`register`."""

from __future__ import annotations

import time
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, NoReturn, Optional

import typer

_CLI: Optional[ModuleType] = None  # the module that registered us (lunar_demo.app.cli, or __main__ under python -m lunar_demo.app.cli)


def _cli() -> ModuleType:
    """The CLI module's helpers and its UserError: from the registering module itself, so that under
    ``python -m lunar_demo.app.cli`` our errors are the class its ``main`` maps to exit status 2."""
    if _CLI is not None:
        return _CLI
    from lunar_demo.app import cli

    return cli

_GRID_HELP = ("Swept values, name=v1,v2,… (repeatable; every combination runs). A name is an env setting as "
              "--set spells it (reward.alpha_s; a unique last part such as alpha_s works too) or a preset "
              "hyperparameter as --hp spells it (ent_coef, network).")
_SEARCH_HELP = ("Searched interval, name=lo:hi or name=lo:hi:log (repeatable; numeric settings only): "
                "--trials points picked by TPE (--objective success) or NSGA-II (--objective both).")


def _value(kind: str, name: str, text: str, algo: str, preset_name: str, flag: str) -> Any:
    """One value of a swept setting, typed and checked by train's own --set/--hp parsers."""
    cli = _cli()
    UserError, parse_hyper, parse_settings = cli.UserError, cli.parse_hyper, cli.parse_settings

    if kind == "hp":
        return parse_hyper(algo, preset_name, [f"{name}={text}"])[name]
    node: Any = parse_settings([f"{name}={text}"])
    for part in name.split("."):
        node = node[part]
    from lunar_demo.agents.sweep import env_default

    default = env_default(name)
    if isinstance(default, float) and isinstance(node, int) and not isinstance(node, bool):
        node = float(node)  # 0 and 0.0 are one grid point
    if isinstance(default, (int, float)) and not isinstance(default, bool) and isinstance(node, str):
        raise UserError(f"{flag} {name}={text}: expected a number (the default is {default!r})")
    return node


def parse_grid(items: list[str], algo: str, preset_name: str) -> tuple[dict[str, list[Any]], dict[str, str]]:
    """``["reward.alpha_s=0,0.5,1"]`` → ``({"reward.alpha_s": [0.0, 0.5, 1.0]}, {"reward.alpha_s": "env"})``."""
    from lunar_demo.agents.sweep import SweepError, resolve_name

    UserError = _cli().UserError

    grid: dict[str, list[Any]] = {}
    kinds: dict[str, str] = {}
    for item in items:
        name, eq, text = item.partition("=")
        name = name.strip()
        if not eq or not name:
            raise UserError(f"--grid {item!r} must look like name=v1,v2,…, e.g. --grid reward.alpha_s=0,0.5,1")
        texts = [t.strip() for t in text.split(",") if t.strip()]
        if not texts:
            raise UserError(f"--grid {item!r} is an empty grid: give at least one value, e.g. --grid {name}=0,0.5,1")
        try:
            kind, full = resolve_name(name, algo, preset_name)
        except SweepError as exc:
            raise UserError(f"--grid {item}: {exc}") from None
        if full in grid:
            raise UserError(f"--grid {full} is given twice; list all its values in one --grid {full}=v1,v2")
        values: list[Any] = []
        for t in texts:
            v = _value(kind, full, t, algo, preset_name, "--grid")
            if v not in values:
                values.append(v)
        grid[full], kinds[full] = values, kind
    return grid, kinds


def parse_search(items: list[str], algo: str, preset_name: str):
    """``["reward.alpha_s=0:2"]`` → ``({"reward.alpha_s": Range(0.0, 2.0)}, {"reward.alpha_s": "env"})``."""
    from lunar_demo.agents.sweep import Range, SweepError, env_default, resolve_name

    UserError = _cli().UserError

    search: dict[str, Range] = {}
    kinds: dict[str, str] = {}
    for item in items:
        name, eq, text = item.partition("=")
        name = name.strip()
        parts = [p.strip() for p in text.split(":")]
        log = len(parts) == 3 and parts[2] == "log"
        if not eq or not name or len(parts) not in (2, 3) or (len(parts) == 3 and not log) or not all(parts[:2]):
            raise UserError(f"--search {item!r} must look like name=lo:hi or name=lo:hi:log, e.g. "
                            "--search reward.alpha_s=0:2 or --search ent_coef=1e-4:0.1:log")
        try:
            kind, full = resolve_name(name, algo, preset_name)
        except SweepError as exc:
            raise UserError(f"--search {item}: {exc}") from None
        if kind == "hp":
            from lunar_demo.agents.algos import preset

            default = getattr(preset(algo, preset_name), full)
        else:
            default = env_default(full)
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            raise UserError(f"--search {full}: a {type(default).__name__} setting has no range; "
                            f"sweep its values with --grid {full}=…")
        lo, hi = (_value(kind, full, t, algo, preset_name, "--search") for t in parts[:2])
        if not lo < hi:
            raise UserError(f"--search {item}: bad range, the low end {lo:g} must be below the high end {hi:g}")
        if log and lo <= 0:
            raise UserError(f"--search {item}: a log range needs a positive low end, got {lo:g}")
        search[full] = Range(float(lo), float(hi), log=log, integer=isinstance(default, int))
        kinds[full] = kind
    return search, kinds


def _duration(s: Optional[float]) -> str:
    if s is None:
        return "—"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def sweep(
    stages: str = typer.Option(..., help="Training stages of every trial, in order (as for train)."),
    timesteps: int = typer.Option(..., min=1, help="Training budget of every trial [env steps]."),
    init: Optional[Path] = typer.Option(None, help="Fine-tune every trial from this agent (folder or shipped name)."),
    grid: list[str] = typer.Option([], "--grid", help=_GRID_HELP),
    search: list[str] = typer.Option([], "--search", help=_SEARCH_HELP),
    trials: Optional[int] = typer.Option(None, min=1, help="With --search: points to try (default 8), each on every seed."),
    objective: str = typer.Option("success", help="With --search: success (TPE, maximise success) or both (NSGA-II: success up, measured slip down)."),
    seeds: int = typer.Option(2, min=1, help="Training seeds per point (0 … N-1); figures are mean ± sd over them."),
    eval_episodes: int = typer.Option(20, min=1, help="Held-out evaluation tasks per trial (the same tasks for every trial)."),
    eval_stage: Optional[str] = typer.Option(None, help="Stage to evaluate on (default: the last training stage)."),
    eval_mode: str = typer.Option("physics", help="Evaluation dynamics: physics (measured slip) or kinematic."),
    mode: str = typer.Option("kinematic", help="Training dynamics: kinematic (fast) or physics."),
    small: bool = typer.Option(False, help="Use the stages' small variants (tests, demos)."),
    algo: str = typer.Option("ppo", help="ppo or dqn."),
    preset: str = typer.Option("fast", help="Hyperparameter preset (as for train)."),
    n_envs: Optional[int] = typer.Option(None, min=1, help="Envs per trial (default: the preset's); a Ray task asks this many CPUs."),
    set_: list[str] = typer.Option([], "--set", help="Fixed env setting for every trial, as for train (repeatable)."),
    hp: list[str] = typer.Option([], "--hp", help="Fixed preset override for every trial, as for train (repeatable)."),
    storage: Optional[str] = typer.Option(None, help="Optuna storage URL (default sqlite:///<runs-dir>/sweeps.db)."),
    study: Optional[str] = typer.Option(None, help="Study name (default: the swept names and a hash of the settings, so the same command resumes it)."),
    runs_dir: Path = typer.Option(Path("runs"), help="Where the default storage and the trials' run folders go (<runs-dir>/sweeps/<study>/)."),
    backend: str = typer.Option("local", help="local (--jobs processes) or ray (a Ray task per trial)."),
    ray_address: Optional[str] = typer.Option(None, help="With --backend ray: the cluster (HOST:PORT, ray://HOST:PORT or auto); default a local Ray."),
    jobs: Optional[int] = typer.Option(None, min=1, help="Trials at once (local default 1; Ray default: CPUs / CPUs per trial; a local Ray gets jobs × n-envs CPUs)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    plot: Optional[Path] = typer.Option(None, help="Write tradeoff.png and metrics_vs_<param>.png into this folder."),
) -> None:
    """What-if sweep: a train + held-out eval per trial over a grid or search of env settings and
    hyperparameters, on an Optuna study (resumable; `optuna-dashboard STORAGE` shows it)."""
    from lunar_demo.agents.sweep import SweepError, SweepSpec, run_sweep
    cli = _cli()
    UserError, _check_mode, _log, _split = cli.UserError, cli._check_mode, cli._log, cli._split
    parse_hyper, parse_settings = cli.parse_hyper, cli.parse_settings
    st = _stages(UserError, _split(stages), stages, eval_stage)
    _check_mode(mode)
    _check_mode(eval_mode)
    _check_choices(UserError, algo, backend, ray_address, objective, grid, search, trials)
    g, kinds = parse_grid(grid, algo, preset)
    s, skinds = parse_search(search, algo, preset)
    kinds.update(skinds)
    overrides = parse_settings(set_)
    hyper = parse_hyper(algo, preset, hp) if hp else {}  # it imports torch (seconds) even for no --hp
    clash = [n for n in list(g) + list(s) if n in hyper or (kinds[n] == "env" and _has(overrides, n))]
    if clash:
        raise UserError(f"{', '.join(clash)} is both swept and fixed (--set/--hp); drop one of them")
    init_path = _init_path(init)
    if backend == "ray":
        _check_ray(UserError, ray_address or "")
    spec = SweepSpec(
        stages=st, timesteps=timesteps, grid=g, search=s, kinds=kinds, trials=trials or 8, objective=objective,
        seeds=seeds, eval_episodes=eval_episodes, eval_stage=eval_stage or "", eval_mode=eval_mode, mode=mode,
        small=small, algo=algo, preset=preset, n_envs=n_envs, init=init_path, overrides=overrides, hyper=hyper,
        set_items=list(set_), hp_items=list(hp), runs_dir=str(runs_dir), storage=storage or "", study=study or "",
        backend=backend, ray_address=ray_address or "", jobs=jobs,
    )

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    with Progress(TextColumn("[bold]sweep"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f} trials"),
                  TextColumn("{task.fields[running]} running  {task.fields[failed]} failed  ETA {task.fields[eta]}"),
                  TimeElapsedColumn(), console=console, transient=False, disable=not console.is_terminal) as bar:
        task = bar.add_task("sweep", total=None, running=0, failed=0, eta="—")

        on_progress = _progress_printer(console, bar, task, _log)

        t0 = time.perf_counter()
        try:
            res = run_sweep(spec, progress=on_progress)
        except SweepError as exc:
            raise UserError(str(exc)) from None
        except KeyboardInterrupt as exc:
            _interrupted(exc, spec, _log)
    _report(res, spec, plot, as_json, t0, cli)


def _stages(UserError, st: list[str], text: str, eval_stage: Optional[str]) -> list[str]:
    """The training stages (and the eval stage), each a known curriculum stage."""
    from lunar_demo.curricula import stage_names

    valid = stage_names()
    bad = [s for s in st + ([eval_stage] if eval_stage else []) if s not in valid]
    if not st or bad:
        raise UserError(f"unknown stage(s) {', '.join(bad) or repr(text)}; valid stages are: {', '.join(valid)}")
    return st


def _init_path(init: Optional[Path]) -> str:
    """The absolute folder of ``--init`` (a shipped name or a folder), or ""."""
    if init is None:
        return ""
    from lunar_demo.agents.evaluate import resolve_agent_path

    return str(resolve_agent_path(str(init)).resolve())


def _check_ray(UserError, address: str) -> None:
    """Ray installed (an extra) and, with ``--ray-address``, reachable."""
    import importlib.util

    from lunar_demo.agents.sweep import SweepError, check_ray_address

    if importlib.util.find_spec("ray") is None:
        raise UserError("--backend ray needs Ray, an extra: pip install \"lunar-demo[ray]\" (or pip install "
                        "\"ray[default]\"), or use --backend local")
    try:
        check_ray_address(address)
    except SweepError as exc:
        raise UserError(str(exc)) from None


def _interrupted(exc: KeyboardInterrupt, spec, _log: Callable[[str], None]) -> NoReturn:
    """Ctrl-C or SIGTERM: what was kept, and that the same command goes on; exit 130 / 143."""
    info = exc.args[0] if exc.args and isinstance(exc.args[0], dict) else {}
    term = info.get("signal") == "SIGTERM"
    _log(f"{'terminated (SIGTERM)' if term else 'interrupted'}: {info.get('ran', 0)} trial(s) finished and "
         f"kept, {info.get('failed', 0)} marked failed in study {spec.study} ({spec.storage}); run the same "
         "command again to run what is missing")
    raise SystemExit(143 if term else 130)


def _check_choices(UserError, algo, backend, ray_address, objective, grid, search, trials) -> None:
    """The flags that take one of a few values, and the combinations that make no sense."""
    from lunar_demo.agents.sweep import BACKENDS, OBJECTIVES

    if algo not in ("ppo", "dqn"):
        raise UserError(f"unknown algorithm '{algo}'; use ppo or dqn")
    if backend not in BACKENDS:
        raise UserError(f"unknown backend '{backend}'; use {' or '.join(BACKENDS)}")
    if ray_address and backend != "ray":
        raise UserError("--ray-address needs --backend ray")
    if objective not in OBJECTIVES:
        raise UserError(f"unknown objective '{objective}'; use {' or '.join(OBJECTIVES)}")
    if grid and search:
        raise UserError("give --grid or --search, not both: a grid runs every combination, a search samples --trials points")
    if not grid and not search:
        raise UserError("nothing to sweep: give --grid NAME=V1,V2 (e.g. --grid reward.alpha_s=0,0.5,1) or "
                        "--search NAME=LO:HI --trials K")
    if trials is not None and not search:
        raise UserError("--trials is for --search; a --grid runs every combination of its values")


def _progress_printer(console, bar, task, _log: Callable[[str], None]) -> Callable[[dict[str, Any]], None]:
    """The sweep's progress callback: the plan first, then a bar on a terminal and one line per
    finished trial (in a log, lines only)."""

    def on_progress(d: dict[str, Any]) -> None:
        if d.get("event") == "plan":
            line = (f"sweep: study {d['study']} ({d['storage']}): {d['to_run']} trial(s) to run, {d['complete']} "
                    f"complete" + (f", {d['stale_failed']} left running by a stopped sweep marked failed"
                                    if d["stale_failed"] else "")
                    + f"; {d['jobs']} at once ({d['backend']})")
            if console.is_terminal:
                console.log(line)
            else:
                _log(line)
            return
        bar.update(task, completed=d["done"], total=d["total"], running=d["running"], failed=d["failed"],
                   eta=_duration(d["eta_s"]))
        row = d.get("trial")
        if row is None:
            return
        p = ", ".join(f"{k}={v}" for k, v in row["params"].items())
        what = (f"success {100 * row['success_rate']:.0f}%, slip {row['slip_rate_measured']:.4f}"
                if row["state"] == "COMPLETE" else f"FAILED ({(row['error'] or '').splitlines()[-1][:200]}; log {row['log']})")
        line = (f"sweep: trial {row['number']} ({p}, seed {row['seed']}): {what}, {row['wall_s']:.0f} s; "
                f"{d['done']}/{d['total']} done, {d['running']} running, ETA {_duration(d['eta_s'])}")
        if console.is_terminal:
            console.log(line)
        else:
            _log(line)

    return on_progress


def _report(res: dict[str, Any], spec, plot: Optional[Path], as_json: bool, t0: float, cli: ModuleType) -> None:
    """Plots, the report (JSON or a table) and, when trials failed, exit 1 naming the first."""
    from lunar_demo.agents.sweep import format_sweep

    _emit, _log = cli._emit, cli._log
    run = res.pop("run")
    plots = []
    if plot is not None:
        from lunar_demo.agents.sweep import plot_sweep

        plots = [str(p) for p in plot_sweep(res, plot)]
    if as_json:  # exactly the report's fields (issue 14); the rest goes to stderr
        if run["to_run"] == 0:
            _log(f"sweep: study {spec.study} has nothing left to run ({len(res['trials'])} complete trials, "
                 f"{time.perf_counter() - t0:.1f} s)")
        if plots:
            _log("plots: " + ", ".join(plots))
        _emit(res, True, "")
    else:
        _emit(res, False, format_sweep({**res, "run": run, "plots": plots}))
    if run["failed"]:
        first = run["errors"][0]
        _log(f"error: {run['failed']} trial(s) failed (trial {first['number']}: "
             f"{first['error'].splitlines()[-1] if first['error'] else '?'}; log {first['log']}); "
             "fix the cause and run the same command again: only the failed and missing trials run")
        raise SystemExit(1)


def _has(nested: dict[str, Any], dotted: str) -> bool:
    node: Any = nested
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def register(app: typer.Typer, cli: Optional[ModuleType] = None) -> None:
    """Add ``sweep`` to the ``lunar-demo`` app; ``cli`` is the module calling (for its helpers)."""
    global _CLI
    _CLI = cli
    app.command("sweep")(sweep)
