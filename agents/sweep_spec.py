"""A what-if sweep's settings (:class:`SweepSpec`), the names it sweeps, and the plain
job each trial runs (``train`` then ``eval``, see :mod:`lunar_demo.agents.sweep`)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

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


def fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def sweep_command(spec: SweepSpec) -> str:
    """The ``lunar-demo sweep`` command that makes (or resumes) this study."""
    parts = [f"lunar-demo sweep --stages {','.join(spec.stages)} --timesteps {spec.timesteps}"]
    parts += [f"--grid {k}={','.join(fmt_value(x) for x in v)}" for k, v in spec.grid.items()]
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
    sets = spec.set_items + [f"{k}={fmt_value(v)}" for k, v in params.items() if spec.kinds[k] == "env"]
    hps = spec.hp_items + [f"{k}={fmt_value(v)}" for k, v in params.items() if spec.kinds[k] == "hp"]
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
