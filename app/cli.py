"""The ``lunar-demo`` command line. Thin: each command calls one library function.

Exit status: 0 on success, 2 on bad input (one paragraph on stderr, no traceback),
1 on an internal error. ``--json`` prints one JSON object on stdout; progress and logs
go to stderr.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn, Optional

import typer

from lunar_demo.curricula import TRAIN_STAGES

app = typer.Typer(
    name="lunar-demo",
    help="Learning-based lunar rover path planning lab (Yu et al., Sensors 2021): "
    "terrain, env, agents, and the browser viewer.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
terrain_app = typer.Typer(
    help="Make or read a lunar height map: preview PNG and statistics. "
    "Sub-command `fetch` downloads public DEM tiles.",
    invoke_without_command=True,
    no_args_is_help=False,
)
app.add_typer(terrain_app, name="terrain")


class UserError(Exception):
    """Bad input from the user: reported in one paragraph, exit status 2."""


def _user_errors() -> tuple[type[BaseException], ...]:
    from lunar_env.config import ConfigError
    from lunar_env.terrain import TerrainError

    errors: list[type[BaseException]] = [UserError, ConfigError, TerrainError, FileNotFoundError]
    try:
        from lunar_demo.agents.imitation import CloneError
        from lunar_demo.agents.store import AgentError
        from lunar_demo.agents.train import TrainError

        errors += [AgentError, TrainError, CloneError]
    except ImportError:  # the agents' stack (torch) is not installed
        pass
    try:
        from lunar_demo.agents.astar import PlanningError

        errors.append(PlanningError)
    except ImportError:
        pass
    return tuple(errors)


def _emit(obj: Any, as_json: bool, human: str) -> None:
    if as_json:
        sys.stdout.write(json.dumps(obj, indent=2, default=_json_default) + "\n")
    else:
        sys.stdout.write(human.rstrip() + "\n")
    sys.stdout.flush()


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def parse_settings(items: list[str]) -> dict[str, Any]:
    """``["reward.alpha_s=0", "depth.enabled=false"]`` → nested overrides (YAML values)."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UserError(f"--set {item!r} must look like section.key=value, e.g. reward.alpha_s=0.5")
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        parsed = yaml.safe_load(value)
        if isinstance(parsed, str):  # YAML 1.1 reads "1e9" as a string; a number setting means a number
            from lunar_env.settings import BY_NAME

            kind = getattr(BY_NAME.get(key.strip()), "type", None)
            try:
                parsed = float(parsed) if kind is float else int(parsed) if kind is int else parsed
            except ValueError:
                pass
        node[parts[-1]] = parsed
    if out:  # unknown keys and values outside the settings table's ranges fail now
        from lunar_env.config import EnvConfig, merge_overrides
        from lunar_env.settings import check_overrides

        merge_overrides(EnvConfig(), out)
        check_overrides(out)
    return out


def parse_hyper(algo: str, preset_name: str, items: list[str]) -> dict[str, Any]:
    """``["ent_coef=0.05"]`` → preset field overrides; unknown fields fail with the valid ones."""
    import yaml

    from lunar_demo.agents.algos import preset

    out: dict[str, Any] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UserError(f"--hp {item!r} must look like name=value, e.g. ent_coef=0.05")
        out[key.strip()] = value.strip()
    if not out:
        return out
    base = preset(algo, preset_name, **{k: None for k in out})  # ConfigError names the valid fields
    for key, text in out.items():
        default = getattr(base, key)
        try:  # the preset field's own type: YAML would read "1e-4" as a string
            if isinstance(default, bool):
                value = yaml.safe_load(text)
                if not isinstance(value, bool):
                    raise ValueError
            elif isinstance(default, (int, float)):
                value = type(default)(float(text)) if isinstance(default, float) else int(text)
            else:
                value = text
        except ValueError:
            raise UserError(f"--hp {key}={text}: expected {type(default).__name__} (the preset has {default!r})") from None
        out[key] = value
    from lunar_env.settings import check_hyper

    check_hyper(algo, out)  # the settings table's ranges
    return out


def _check_mode(mode: str) -> None:
    if mode not in ("kinematic", "physics"):
        raise UserError(f"unknown mode '{mode}'; use kinematic or physics")


def check_output_file(path: Path, what: str = "--out") -> None:
    """An output file that cannot be written fails now, before any long work, with what to do.

    The nearest existing folder above it must be a folder we can create files in, and
    the path itself, if it exists, a regular file.
    """
    import os
    import tempfile

    path = Path(path)
    if path.exists() and not path.is_file():
        kind = "a folder" if path.is_dir() else "not a regular file"
        raise UserError(f"{what} {path} is {kind}; give the path of a file to write, e.g. {what} preview.png")
    parent = path.parent
    while not parent.exists() and parent.parent != parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"{what} {path}: {parent} is not a folder, so nothing can be written below it; choose another path")
    try:
        fd, probe = tempfile.mkstemp(prefix=".lunar-probe-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UserError(f"{what} {path}: cannot write in {parent} ({type(exc).__name__}: {exc.strerror or exc}); "
                        "choose a folder you can write to") from None


def _log(msg: str) -> None:
    sys.stderr.write(msg.rstrip() + "\n")
    sys.stderr.flush()


# ---------------------------------------------------------------------- terrain
def _format_stats(s: dict[str, Any]) -> str:
    lines = [
        f"provenance      {s['provenance']}",
        f"size            {s['size_m'][0]:g} × {s['size_m'][1]:g} m  ({s['shape'][1]} × {s['shape'][0]} cells of {s['cell_m']:g} m)",
        f"height          min {s['height_min_m']:.2f}  max {s['height_max_m']:.2f}  mean {s['height_mean_m']:.2f} m",
        f"slope           mean {s['slope_mean_deg']:.2f}  p50 {s['slope_p50_deg']:.2f}  p90 {s['slope_p90_deg']:.2f}  "
        f"p95 {s['slope_p95_deg']:.2f}  p99 {s['slope_p99_deg']:.2f}  max {s['slope_max_deg']:.2f} deg",
        f"craters, rocks  {s['craters']}, {s['rocks']}",
        f"no-data         {100 * s['nodata_fraction']:.3f} % filled",
        f"memory          {s['memory_mb']:.1f} MB",
    ]
    if "generation_s" in s:
        lines.append(f"generated in    {s['generation_s']:.2f} s")
    if "preview" in s:
        lines.append(f"preview         {s['preview']}")
    return "\n".join(lines)


@terrain_app.callback()
def terrain(
    ctx: typer.Context,
    stage: str = typer.Option("scene2", help="Curriculum stage whose terrain recipe to use (scene1, hazards, scene2, scene3, test1-5)."),
    seed: int = typer.Option(0, help="Procedural seed."),
    dem: Optional[Path] = typer.Option(None, help="Read this real DEM (GeoTIFF, PDS3 .IMG/.LBL, ISIS3 .cub, .npy+sidecar) instead."),
    small: bool = typer.Option(False, help="Use the stage's small variant."),
    out: Optional[Path] = typer.Option(None, help="Write a preview PNG here."),
    colour: str = typer.Option("slope", help="Preview colouring: slope or elevation."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Make a stage's height map (or read --dem FILE), print its statistics, write a preview."""
    if ctx.invoked_subcommand is not None:
        return
    from lunar_demo.curricula import load_stage
    from lunar_env.preview import render_preview
    from lunar_env.stage_map import build_heightmap

    if out is not None:
        check_output_file(out)
    t0 = time.perf_counter()
    if dem is not None:
        from lunar_env.dem import read_dem

        hm = read_dem(dem)
    else:
        cfg = load_stage(stage, small=small)
        hm = build_heightmap(cfg.terrain, seed)
    stats = hm.stats()
    stats["generation_s"] = time.perf_counter() - t0
    stats["source"] = str(dem) if dem is not None else stage
    if out is not None:
        try:
            stats["preview"] = str(render_preview(hm, out, colour=colour))
        except OSError as exc:  # e.g. the disk filled up (/dev/full) after the check
            raise UserError(f"--out {out}: writing the preview failed ({type(exc).__name__}: "
                            f"{exc.strerror or exc}); choose another path") from None
    _emit(stats, as_json, _format_stats(stats))


@terrain_app.command("fetch")
def terrain_fetch(
    url: str = typer.Argument(..., help="URL of a public DEM tile, or a known name (see --list)."),
    force: bool = typer.Option(False, help="Download again even if cached."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Download a public DEM tile into the user data folder (cached), and print its path."""
    from lunar_env.dem import KNOWN_DEMS, fetch

    target = KNOWN_DEMS.get(url, url)
    path = fetch(target, force=force)
    _emit({"url": target, "path": str(path)}, as_json, str(path))


# ------------------------------------------------------------------------ bench
@app.command()
def bench(
    stages: str = typer.Option("scene1,scene2,scene3", help="Comma-separated stages."),
    modes: str = typer.Option("physics,kinematic", help="Comma-separated dynamics modes."),
    steps: int = typer.Option(1000, min=10, help="Timed control steps per case."),
    subproc: bool = typer.Option(True, help="Also measure SubprocVecEnv on all cores."),
    small: bool = typer.Option(False, help="Use the stages' small variants."),
    depth: bool = typer.Option(True, help="--no-depth: time with the depth camera off (light agents)."),
    train_: bool = typer.Option(False, "--train", help="Instead: training steps/s of a PPO recipe (rollouts and updates), by a real run of --steps steps on each stage and mode."),
    preset: str = typer.Option("fast", help="With --train: the preset."),
    hp: list[str] = typer.Option([], "--hp", help="With --train: preset overrides, as for train (repeatable)."),
    init: Optional[Path] = typer.Option(None, help="With --train: start from this agent (as for train)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Control steps per second per mode and stage, cost of each part, memory, reset times;
    with --train, a training recipe's steps per second."""
    from lunar_demo.curricula import stage_names
    from .bench import format_table, run_bench

    st = [s.strip() for s in stages.split(",") if s.strip()]
    md = [m.strip() for m in modes.split(",") if m.strip()]
    bad = [s for s in st if s not in stage_names()]
    if bad:
        raise UserError(f"unknown stage(s) {', '.join(bad)}; valid stages are: {', '.join(stage_names())}")
    bad = [m for m in md if m not in ("physics", "kinematic")]
    if bad:
        raise UserError(f"unknown mode(s) {', '.join(bad)}; use physics and/or kinematic")
    if train_:
        from lunar_demo.agents.train import training_throughput

        hyper = parse_hyper("ppo", preset, hp)
        if init is not None:
            from lunar_demo.agents.evaluate import resolve_agent_path

            init = resolve_agent_path(str(init))
        rows = []
        for mode in md:
            for stage in st:
                _log(f"bench: training {preset} {' '.join(hp)} on {stage} ({mode}, {steps} steps)…")
                rows.append(training_throughput(stage, mode, steps, preset, hyper, str(init or ""), small=small))
        human = "\n".join(f"train {r['preset']} {' '.join(f'{k}={v}' for k, v in r['hyper'].items())} "
                          f"{r['mode']} {r['stage']}: {r['steps_per_s']:.0f} steps/s with {r['n_envs']} envs "
                          f"({r['timesteps']} steps, updates included)" for r in rows)
        _emit({"train": rows}, as_json, human)
        return
    report = run_bench(st, md, steps=steps, subproc=subproc, small=small, log=_log, depth=depth)
    _emit(report, as_json, format_table(report))


# ------------------------------------------------------------------------ train
def _split(csv_text: str) -> list[str]:
    return [s.strip() for s in csv_text.split(",") if s.strip()]


def _interrupted(exc: KeyboardInterrupt, spec) -> NoReturn:
    """Ctrl-C or SIGTERM during training: say what was saved and how to go on; exit 130 / 143."""
    from lunar_demo.agents.train import Terminated

    s = exc.args[0] if exc.args and isinstance(exc.args[0], dict) else {"out": spec.out}
    term = isinstance(exc, Terminated) or s.get("signal") == "SIGTERM"
    how = "terminated (SIGTERM)" if term else "interrupted"
    if "timesteps" not in s:  # before learning began (e.g. while cloning A*): no checkpoint yet
        _log(f"{how} before training began: {s['out']} holds no checkpoint to resume; "
             "remove it and start the run again")
    else:
        _log(f"{how}: saved {s['timesteps']} steps to {s['out']}; "
             f"continue with `lunar-demo train --resume {s['out']}`")
    raise SystemExit(143 if term else 130)


def _train_with_bar(spec, resume: bool) -> dict[str, Any]:
    """Run the training with a progress bar on a terminal, one line per 30 s in a log."""
    from lunar_demo.agents.train import train as run_train

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
    from rich.console import Console

    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]{task.fields[stage]}"), BarColumn(), TextColumn("{task.completed:>9,.0f}/{task.total:,.0f}"),
        TextColumn("success {task.fields[succ]:>5}  {task.fields[fps]:>5} steps/s  ep {task.fields[eps]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False,
    ) as bar:
        task = bar.add_task("train", total=spec.timesteps, stage="…", succ="—", fps="—", eps=0)
        last_line = [0.0]

        def on_progress(d: dict[str, Any]) -> None:
            if not console.is_terminal and time.monotonic() - last_line[0] > 30:  # logs, nohup
                last_line[0] = time.monotonic()
                _log(f"train: {d['timesteps']}/{d['total']} steps, {d['stage']}, success "
                     f"{100 * d['success_rate']:.0f}% over the window, {d['fps']:.0f} steps/s, {d['episodes']} episodes")
            bar.update(task, completed=d["timesteps"], total=d["total"], stage=d["stage"],
                       succ=f"{100 * d['success_rate']:.0f}%", fps=f"{d['fps']:.0f}", eps=d["episodes"])
            if "event" in d:
                if console.is_terminal:
                    console.log(d["event"])
                else:  # logs: one unwrapped line per event
                    _log(f"train: {d['event']}")

        try:
            return run_train(spec, resume=resume, progress=on_progress)
        except KeyboardInterrupt as exc:
            _interrupted(exc, spec)


@app.command()
def train(
    algo: str = typer.Option("ppo", help="ppo or dqn."),
    stages: str = typer.Option(",".join(TRAIN_STAGES), help="Curriculum stages, in order."),
    timesteps: int = typer.Option(100_000, min=0, help="Total env steps over all stages (0 with --bc-episodes: clone only)."),
    preset: str = typer.Option("fast", help="Hyperparameters: paper (Tables 2/4) or fast (CPU minutes)."),
    network: Optional[str] = typer.Option(None, help="Override the preset's network: paper or light."),
    n_envs: Optional[int] = typer.Option(None, min=1, help="Parallel envs (default: the preset's)."),
    seed: int = typer.Option(0, help="Seed for the model and the envs."),
    out: Optional[Path] = typer.Option(None, help="Run folder (default runs/<algo>-<preset>-s<seed>)."),
    resume: Optional[Path] = typer.Option(None, help="Continue the stopped run in this folder to its total."),
    mode: str = typer.Option("kinematic", help="Dynamics while training: kinematic (fast) or physics."),
    small: bool = typer.Option(False, help="Use the stages' small variants (tests, demos)."),
    promote_at: float = typer.Option(0.9, min=0.0, max=1.0, help="Success rate over the window that promotes."),
    window: int = typer.Option(50, min=1, help="Episodes in the promotion window."),
    new_map_every: int = typer.Option(10, min=0, help="Fresh procedural map every N resets (0 = one map per env)."),
    checkpoint_every: int = typer.Option(20_000, min=1, help="Checkpoint interval \\[steps]."),
    checkpoint_every_s: float = typer.Option(300.0, help="Also checkpoint after this much wall time \\[s] (a kill -9 loses at most this)."),
    init: Optional[Path] = typer.Option(None, help="Start from this saved agent's weights (fine-tune)."),
    bc_episodes: int = typer.Option(0, min=0, help="PPO: first clone the --bc-expert from this many demonstrations (per DAgger round) on the first stage (0 = off; beyond the paper)."),
    bc_noise: float = typer.Option(0.2, min=0.0, max=0.99, help="Chance a demonstration step drives a random action (DART), so the data shows recoveries."),
    bc_epochs: int = typer.Option(4, min=1, help="Passes over the demonstrations."),
    bc_expert: str = typer.Option("astar", help="Who demonstrates: astar (whole map), local (true slope a few metres ahead), local-seen (that planner knowing only what the rover's depth frames and lidar returned in the last depth.stack steps) or local-seen-fan (that planner on the slopes fitted to the returns of the hazard fan's memory; needs --hp seen_fan=K)."),
    dagger_iters: int = typer.Option(0, min=0, help="DAgger rounds after the first demonstrations: the clone drives, the expert labels."),
    bc_soft: float = typer.Option(0.0, min=0.0, help="Soft labels \\[rad]: a local expert's label spread over its near-best headings, weight exp(-score gap / this) (0 = its action alone; 0.1 spreads over neighbours 5 deg apart)."),
    max_buffer_gb: float = typer.Option(4.0, min=0.01, help="Refuse a DQN replay buffer or demonstrations larger than this \\[GB]."),
    torch_threads: int = typer.Option(1, min=1, help="Learner's torch threads (1 is fastest on a busy 2-core machine)."),
    set_: list[str] = typer.Option([], "--set", help="Env setting for every stage, e.g. --set depth.enabled=false (repeatable)."),
    hp: list[str] = typer.Option([], "--hp", help="Preset hyperparameter override, e.g. --hp ent_coef=0.05 (repeatable)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Train PPO or DQN through curriculum stages; checkpoints, TensorBoard, Ctrl-C and SIGTERM save."""
    from lunar_demo.agents.train import TrainSpec

    if resume is not None:
        spec = TrainSpec(out=str(resume), command=f"lunar-demo train --resume {resume}")
    else:
        if algo not in ("ppo", "dqn"):
            raise UserError(f"unknown algorithm '{algo}'; use ppo or dqn")
        _check_mode(mode)
        out = out or Path("runs") / f"{algo}-{preset}-s{seed}"
        # The full command, every setting spelled out, so a run folder says how to redo it.
        command = (
            f"lunar-demo train --algo {algo} --stages {stages} --timesteps {timesteps} --preset {preset}"
            + (f" --network {network}" if network else "") + (f" --n-envs {n_envs}" if n_envs else "")
            + f" --seed {seed} --out {out} --mode {mode}" + (" --small" if small else "")
            + f" --promote-at {promote_at} --window {window} --new-map-every {new_map_every}"
            + f" --checkpoint-every {checkpoint_every}"
            + (f" --checkpoint-every-s {checkpoint_every_s:g}" if checkpoint_every_s != 300.0 else "")
            + "".join(f" --set {s}" for s in set_)
            + "".join(f" --hp {h}" for h in hp)
            + (f" --init {init}" if init else "")
            + (f" --bc-episodes {bc_episodes} --bc-noise {bc_noise} --bc-epochs {bc_epochs} --bc-expert {bc_expert}"
               + (f" --dagger-iters {dagger_iters}" if dagger_iters else "")
               + (f" --bc-soft {bc_soft:g}" if bc_soft else "") if bc_episodes else "")
            + (f" --max-buffer-gb {max_buffer_gb}" if max_buffer_gb != 4.0 else "")
        )
        spec = TrainSpec(
            algo=algo, stages=_split(stages), timesteps=timesteps, preset=preset, network=network, n_envs=n_envs,
            seed=seed, out=str(out), mode=mode, small=small, promote_at=promote_at, window=window,
            new_map_every=new_map_every, checkpoint_every=checkpoint_every, checkpoint_every_s=checkpoint_every_s,
            command=command,
            overrides=parse_settings(set_), init=str(init) if init else "", torch_threads=torch_threads,
            hyper=parse_hyper(algo, preset, hp), bc_episodes=bc_episodes, bc_noise=bc_noise, bc_epochs=bc_epochs,
            bc_expert=bc_expert, dagger_iters=dagger_iters, bc_soft=bc_soft,
            max_buffer_gb=max_buffer_gb,
        )
    from lunar_demo.agents.train import check_run

    check_run(spec, resume=resume is not None)  # a bad folder, range or checkpoint fails before the bar shows
    summary = _train_with_bar(spec, resume is not None)
    bc = summary.get("behaviour_cloning")
    cloned = (f"cloned {bc.get('config', {}).get('expert', 'astar')} from {bc['episodes']} demonstrations ({bc['samples']} steps, final accuracy "
              f"{100 * bc['final']['accuracy']:.1f}%) in {bc['wall_s']:.0f} s; " if bc else "")
    human = cloned + (
        f"trained {summary['algo']} ({summary['preset']}, {summary['network']} network) for "
        f"{summary['timesteps']} steps in {summary['wall_s']:.0f} s ({summary['fps']:.0f} steps/s); "
        f"ended on {summary['stage']}; agent in {summary['out']}"
        if summary["timesteps"] or not bc else f"no RL steps; agent in {summary['out']}")
    _emit(summary, as_json, human)


# ------------------------------------------------------------------------- eval
_AGENT_HELP = ("a saved agent folder, a shipped agent's name, astar (the paper's A*), astar-safe "
               "(15° limit + slope cost), local (privileged local planner), local-seen (the same, knowing only what its "
               "camera and lidar returned in the last 4 steps; local-seen:K the last K, local-seen:0 the episode; local-seen:Km "
               "with slopes measured from the returns), straight (steers at the goal), "
               "random, or astar+NAME (A* waypoints for agent NAME; astar-safe+NAME: waypoints from astar-safe)")


def _check_actions(actions: Optional[str], greedy: Optional[bool]) -> Optional[str]:
    """--actions greedy|sampled|both, reconciled with --greedy/--sample (kept for old commands)."""
    from lunar_demo.agents.evaluate import ACTION_CHOICES

    if actions is None:
        return None if greedy is None else ("greedy" if greedy else "sampled")
    if actions not in ACTION_CHOICES:
        raise UserError(f"unknown --actions '{actions}'; use {', '.join(ACTION_CHOICES)}")
    if greedy is not None and actions != ("greedy" if greedy else "sampled"):
        raise UserError(f"--{'greedy' if greedy else 'sample'} contradicts --actions {actions}; give one of them")
    return actions


def _stage_overrides(items: list[str]) -> dict[str, Any]:
    """``--set`` for eval and compare, checked against the settings before any env is built."""
    from lunar_env.config import ConfigError, EnvConfig, merge_overrides, validate

    try:
        overrides = parse_settings(items)
        validate(merge_overrides(EnvConfig(), overrides))
    except ConfigError as exc:
        raise UserError(f"--set: {exc}") from None
    return overrides


def _check_agent_spec(spec: str, what: str = "--agent") -> None:
    """A bad agent name fails before any env is built, with the valid ones listed."""
    from lunar_demo.agents.evaluate import BUILTIN_AGENTS, resolve_agent_path, seen_memory, waypoint_prefix
    from lunar_demo.agents.store import AgentError

    while spec.startswith("flatdepth+"):
        spec = spec[len("flatdepth+"):]
    if spec in BUILTIN_AGENTS:
        return
    try:
        if seen_memory(spec) is not False:
            return
    except ValueError as exc:
        raise UserError(f"{what}: {exc}") from None
    try:
        resolve_agent_path(spec[len(waypoint_prefix(spec)):])
    except AgentError as exc:
        raise UserError(f"{what}: {exc}") from None


#: Options eval and compare share (one definition, one help text).
_SEED_OPT = typer.Option(0, help="First episode seed; the same seeds give every agent the same tasks.")
_SMALL_OPT = typer.Option(False, help="Use the stages' small variants.")
_MODE_OPT = typer.Option("physics", help="Dynamics: physics (measured slip) or kinematic.")
_PER_MAP_OPT = typer.Option(4, min=1, help="Tasks per procedural map (SPEC: at most 4, so results spread over many maps).")
_STRATIFY_OPT = typer.Option(False, "--stratify", help="Also report success on 'clear' and 'hazard-crossing' tasks "
                             "(straight rover-wide corridor steeper than θ_max or not).")
_GREEDY_OPT = typer.Option(None, "--greedy/--sample", help="Same as --actions greedy / --actions sampled.")
_WORKERS_OPT = typer.Option(1, min=1, help="Processes that share the tasks (the figures do not depend on it); up to your cores.")
_JSON_OPT = typer.Option(False, "--json", help="Print one JSON object on stdout.")
_EVAL_SET_OPT = typer.Option([], "--set", help="Env setting for the stage(s), e.g. --set depth.mount_height_m=1.0 "
                             "(repeatable): planners drive with these sensors; a trained agent keeps the camera it was trained with.")


@app.command("eval")
def eval_cmd(
    agent: str = typer.Option(..., help=f"The agent: {_AGENT_HELP}."),
    stage: str = typer.Option("scene1", help="Stage to evaluate on."),
    episodes: int = typer.Option(200, min=1, help="Episodes (fixed seeds: seed, seed+1, …)."),
    seed: int = _SEED_OPT,
    mode: str = _MODE_OPT,
    small: bool = _SMALL_OPT,
    episodes_per_map: int = _PER_MAP_OPT,
    stratify: bool = _STRATIFY_OPT,
    actions: Optional[str] = typer.Option(None, help="Stochastic policies (PPO): greedy, sampled, or both (one report, same tasks, with a paired test). Default: PPO samples, DQN is greedy."),
    greedy: Optional[bool] = _GREEDY_OPT,
    against: Optional[str] = typer.Option(None, help="A second agent run on the same tasks, for a paired comparison (McNemar's exact p)."),
    workers: int = _WORKERS_OPT,
    set_: list[str] = _EVAL_SET_OPT,
    as_json: bool = _JSON_OPT,
) -> None:
    """Table 3's figures for one agent: success, path length, slip (measured and model), attitude."""
    from lunar_demo.agents.evaluate import evaluate, format_eval

    _check_mode(mode)
    if ".." in stage or "," in stage:
        raise UserError(f"eval runs one stage, not '{stage}'; for several use compare, which takes a list or a "
                        f"range: lunar-demo compare --agents NAME={agent} --stage {stage}")
    acts = _check_actions(actions, greedy)
    _check_agent_spec(agent)
    if against:
        _check_agent_spec(against, "--against")

    def prog(k: int, n: int, rec: dict) -> None:
        if k == n or k % max(1, n // 20) == 0:
            _log(f"eval: {k}/{n} episodes")

    res = evaluate(agent, stage, episodes=episodes, seed=seed, mode=mode, small=small, progress=prog,
                   episodes_per_map=episodes_per_map, stratify=stratify, actions=acts, against=against,
                   workers=workers, overrides=_stage_overrides(set_))
    _emit(res, as_json, format_eval(res))


# ---------------------------------------------------------------------- compare
def _parse_agents(text: str) -> dict[str, str]:
    agents: dict[str, str] = {}
    for item in _split(text):
        name, _, spec = item.partition("=")
        spec = spec or name
        agents[name.strip()] = spec.strip()
    if not agents:
        raise UserError("--agents needs at least one agent, e.g. ppo=PATH,dqn=PATH,astar,local")
    return agents


def _parse_stages(text: str) -> list[str]:
    if ".." in text:
        a, _, b = text.partition("..")
        pa, pb = a.rstrip("0123456789"), b.rstrip("0123456789")
        if pa != pb or not a[len(pa):].isdigit() or not b[len(pb):].isdigit():
            raise UserError(f"stage range '{text}' must look like test1..test5")
        return [f"{pa}{i}" for i in range(int(a[len(pa):]), int(b[len(pb):]) + 1)]
    return _split(text)


@app.command()
def compare(
    agents: str = typer.Option(..., help="Comma-separated name=SPEC pairs or specs, e.g. ppo=PATH,dqn=PATH,astar,local; "
                               f"a spec is {_AGENT_HELP}."),
    stage: str = typer.Option("test1..test5", help="Stages: a list or a range like test1..test5."),
    episodes: int = typer.Option(10, min=1, help="Start/goal pairs per stage (the paper uses 10)."),
    seed: int = _SEED_OPT,
    mode: str = _MODE_OPT,
    small: bool = _SMALL_OPT,
    episodes_per_map: int = _PER_MAP_OPT,
    stratify: bool = _STRATIFY_OPT,
    actions: Optional[str] = typer.Option(None, help="Stochastic policies (PPO): greedy, sampled, or both (each appears twice, 'NAME (greedy)' and 'NAME (sampled)')."),
    greedy: Optional[bool] = _GREEDY_OPT,
    plot: Optional[Path] = typer.Option(None, help="Write Figure 7/9-style PNGs into this folder."),
    run: Optional[Path] = typer.Option(None, help="A training run folder whose episodes.csv to plot (Figure 7)."),
    workers: int = _WORKERS_OPT,
    set_: list[str] = _EVAL_SET_OPT,
    as_json: bool = _JSON_OPT,
) -> None:
    """Table 5: agents side by side on the test scenes, the paper's numbers beside ours."""
    from lunar_demo.agents.evaluate import compare as run_compare, format_compare

    _check_mode(mode)
    from lunar_demo.curricula import stage_names

    sts = _parse_stages(stage)
    bad = [s for s in sts if s not in stage_names()]
    if bad:
        raise UserError(f"unknown stage(s) {', '.join(bad)}; valid stages are: {', '.join(stage_names())}")
    acts = _check_actions(actions, greedy)
    specs = _parse_agents(agents)
    for name, spec in specs.items():
        _check_agent_spec(spec, f"--agents {name}")
    res = run_compare(specs, sts, episodes=episodes, seed=seed, mode=mode, small=small, progress=_log,
                      record_paths=plot is not None, episodes_per_map=episodes_per_map, stratify=stratify,
                      actions=acts, workers=workers, overrides=_stage_overrides(set_))
    detail = res.pop("_detail", None)
    if plot is not None:
        from lunar_demo.agents.plots import plot_compare

        res["plots"] = [str(p) for p in plot_compare(res, detail, plot, run)]
    _emit(res, as_json, format_compare(res) + ("\nplots: " + ", ".join(res["plots"]) if plot else ""))


# ------------------------------------------------------------------------ serve
@app.command()
def serve(
    stage: Optional[str] = typer.Option(None, help="Starting stage (scene1, hazards, scene2, scene3, test1-5); default scene2, or the DEM with --dem."),
    agent: str = typer.Option("auto", help="auto (a shipped agent, else A*), astar, random, teleop, a shipped agent's name, or a folder."),
    dem: Optional[Path] = typer.Option(None, help="A real DEM file (GeoTIFF, PDS3, ISIS3, .npy+sidecar) offered as the 'loaded DEM' stage."),
    port: int = typer.Option(8080, min=0, max=65535, help="TCP port (the next free one if taken)."),
    host: Optional[str] = typer.Option(None, help="Bind address. Default 127.0.0.1 (local, no token); any --host (e.g. 0.0.0.0 for a classroom) lets visitors watch and only the operator token change things."),
    runs_dir: Optional[Path] = typer.Option(None, help="Where training runs and saved agents go (default runs/serve-<time>)."),
    mode: str = typer.Option("physics", help="Playback dynamics: physics (measured slip) or kinematic."),
    small: bool = typer.Option(False, help="Use the stages' small variants (quick demos, tests)."),
    seed: int = typer.Option(0, help="First episode seed."),
) -> None:
    """The browser lab: terrain, rover, lidar, depth, live training and safety metrics. Prints the URL."""
    from lunar_demo.app.serve import serve as run_serve

    if mode not in ("kinematic", "physics"):
        raise UserError(f"unknown mode '{mode}'; use kinematic or physics")
    if dem is not None and not dem.is_file():
        raise UserError(f"--dem {dem}: no such file")
    run_serve(stage=stage, agent=agent, dem=dem, port=port, host=host, runs_dir=runs_dir, mode=mode, small=small,
              seed=seed)


@app.command("serve-bench")
def serve_bench(
    stage: str = typer.Option("scene2", help="Stage to serve."),
    dem: Optional[Path] = typer.Option(None, help="Serve this DEM instead (the 1 km first-view target)."),
    train: bool = typer.Option(True, help="Start a training run from the browser and measure while it runs."),
    seconds: float = typer.Option(20.0, min=3.0, help="Measuring window \\[s] (after training reports progress)."),
    port: int = typer.Option(8093, min=1, max=65535, help="Port for the server under test."),
    agent: str = typer.Option("auto", help="Agent the server drives with (as for serve)."),
    client: str = typer.Option("chromium", help="chromium (headless, draws the page) or websocket (protocol only, draws nothing)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Measure the lab: first view, scene updates/s and websocket bytes/s per client while training, memory."""
    from lunar_demo.app.serve_bench import format_report, run as run_bench

    if client not in ("chromium", "websocket"):
        raise UserError(f"unknown client '{client}'; use chromium or websocket")
    res = run_bench(stage=stage, dem=dem, train=train, seconds=seconds, port=port, agent=agent, client=client, log=_log)
    _emit(res, as_json, format_report(res))


@app.command()
def soak(
    minutes: float = typer.Option(60.0, min=0.05, help="How long to run \\[min] (fractions allowed, e.g. 0.3)."),
    stage: str = typer.Option("scene1", help="Stage to serve."),
    agent: str = typer.Option("auto", help="Agent that drives episode after episode (as for serve)."),
    mode: str = typer.Option("physics", help="Playback dynamics: physics or kinematic."),
    small: bool = typer.Option(False, help="Use the stage's small variant."),
    port: int = typer.Option(8095, min=1, max=65535, help="Port for the server under test."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Leave the lab serving with a websocket client: RSS over time, episodes, errors; exit 1 on growth > 10 % or any error."""
    from lunar_demo.app.soak import format_report, run as run_soak

    _check_mode(mode)
    res = run_soak(minutes=minutes, stage=stage, agent=agent, mode=mode, small=small, port=port, log=_log)
    _emit(res, as_json, format_report(res))
    if not res["ok"]:
        raise SystemExit(1)  # a failed soak (growth or errors): not bad input, not a crash


# ------------------------------------------------------------------------ sweep
from lunar_demo.app.sweep_cmd import register as _register_sweep  # noqa: E402 - the command's body lives there (issue 14)

_register_sweep(app, sys.modules[__name__])  # this module's UserError, also under `python -m lunar_demo.app.cli`


def main() -> None:
    """Entry point: maps user errors to exit 2 and internal errors to exit 1."""
    try:
        app(standalone_mode=False)
    except typer.Exit as exc:
        raise SystemExit(exc.exit_code)
    except typer.Abort:
        _log("aborted")
        raise SystemExit(130)
    except KeyboardInterrupt:
        _log("interrupted")
        raise SystemExit(130)
    except Exception as exc:  # noqa: BLE001 - the one place errors become exit codes
        # Typer's own usage errors (bad option, missing argument) know how to show themselves.
        if isinstance(exc, typer.TyperException) and hasattr(exc, "show"):
            exc.show()
            raise SystemExit(getattr(exc, "exit_code", 2))
        if isinstance(exc, _user_errors()):
            _log(f"error: {exc}")
            raise SystemExit(2)
        import traceback

        traceback.print_exc(file=sys.stderr)
        _log(f"internal error: {type(exc).__name__}: {exc}. Please report it with the command you ran.")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
