"""The one table of user-facing settings: name, type, range, step, unit, paper value, help.

Every range a user meets comes from here: the env config's validation
(:func:`lunar_env.config.validate`), the CLI's ``--set``, ``--hp`` and training options
(``app/cli.py``, ``agents/train.py``), the lab's settings (``app/session.py``) and the
browser's controls (each :class:`Setting` with ``browser=True`` carries its label,
range and step). A value outside its range is refused with a message that names the
range and the unit, never clamped.

Names are dotted:
- env settings are paths into :class:`lunar_env.config.EnvConfig` (``reward.alpha_s``,
  ``mode``, ``depth.enabled``); ``--set`` takes them as written;
- ``train.*`` are training options (``--timesteps`` is ``train.timesteps``);
- ``ppo.*`` and ``dqn.*`` are preset fields (``--hp``).

This module imports nothing heavy (no torch, no PyBullet): the CLI and the viewer read it
at start-up.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Optional

from .config import ConfigError


class SettingError(ConfigError):
    """A value outside its setting's range or of the wrong type (the message says which)."""


@dataclass(frozen=True)
class Setting:
    """One user-facing setting."""

    name: str  # dotted name: an EnvConfig path, train.<option>, ppo.<field> or dqn.<field>
    type: type  # float, int, bool or str
    lo: Optional[float] = None  # least allowed value (numbers; None: no bound)
    hi: Optional[float] = None  # greatest allowed value
    step: Optional[float] = None  # the browser control's step (numbers)
    unit: str = "-"  # "-" for dimensionless
    paper: Any = None  # the paper's value; None where the paper gives none (the default stands in)
    help: str = ""  # one line
    label: str = ""  # the browser control's label (defaults to the name)
    choices: tuple[str, ...] = ()  # allowed strings (str settings)
    browser: bool = False  # a control on the lab page

    @property
    def key(self) -> str:
        """The last part of the name (the lab's short name: ``alpha_s``)."""
        return self.name.rsplit(".", 1)[-1]

    @property
    def path(self) -> tuple[str, ...]:
        """The name's parts (an env setting's path into EnvConfig)."""
        return tuple(self.name.split("."))

    def describe_range(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.type is bool:
            return "true or false"
        unit = "" if self.unit == "-" else f" {self.unit}"
        lo = "-∞" if self.lo is None else _fmt(self.lo)
        hi = "∞" if self.hi is None else _fmt(self.hi)
        return f"between {lo} and {hi}{unit}"

    def check(self, value: Any, where: str = "") -> Any:
        """``value`` as this setting's type if it is allowed; raises SettingError otherwise."""
        name = where or self.name
        fail = f"{name} must be {self.describe_range()}"
        hint = f" ({self.help})" if self.help else ""
        if self.type is bool:
            if not isinstance(value, bool):
                raise SettingError(f"{fail}, got {value!r}{hint}")
            return value
        if self.type is str:
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                raise SettingError(f"{fail}, got {value!r}{hint}")
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SettingError(f"{name} must be a number {self.describe_range()}, got {value!r}{hint}")
        if self.type is int and (isinstance(value, float) and not value.is_integer()):
            raise SettingError(f"{name} must be an integer {self.describe_range()}, got {value!r}{hint}")
        if isinstance(value, float) and not math.isfinite(value):
            raise SettingError(f"{fail}, got {value!r}{hint}")
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            raise SettingError(f"{fail}, got {_fmt(value)}{hint}")
        return int(value) if self.type is int else float(value)


def _fmt(v: float) -> str:
    """50,000,000 and 0.001, not 5e+07 and 1e-03; huge or tiny values in short form."""
    if float(v).is_integer() and abs(v) < 1e15:
        return f"{int(v):,}"
    return f"{v:.3g}" if abs(v) >= 1e15 else f"{v:g}"


S = Setting
_R = "reward."
#: The table. Ranges are what the physics and the code can honour, wide enough for
#: what-ifs; every curriculum stage's values lie inside them (tests/test_faults_train.py).
SETTINGS: tuple[Setting, ...] = (
    # ---- reward (Eqs. 3-6): the lab's Reward tab
    S(_R + "alpha_s", float, 0.0, 5.0, 0.05, "-", 1.0, "Eq. 3 safety weight α_s (Table 2: 0.5 on scene1, 1 after)",
      "α_s (Eq. 3 safety weight)", browser=True),
    S(_R + "slip_a", float, 0.0, 1.0, 0.005, "-", 0.07, "Eq. 6 A in slip = A·e^{Bθ} (wheeled rover, paper ref. [7])",
      "A (slip = A·e^{Bθ})", browser=True),
    S(_R + "slip_b", float, -0.5, 0.5, 0.005, "1/deg", 0.10, "Eq. 6 B, growth of slip with signed pitch",
      "B [1/deg]", browser=True),
    S(_R + "slip_c", float, 0.0, 10.0, 0.02, "deg", 1.32, "Eq. 6 C in β = C·e^{D|φ|}",
      "C (β = C·e^{D|φ|}) [deg]", browser=True),
    S(_R + "slip_d", float, -0.5, 0.5, 0.005, "1/deg", 0.16, "Eq. 6 D, growth of slip angle with roll",
      "D [1/deg]", browser=True),
    S(_R + "theta_max", float, 1.0, 90.0, 0.5, "deg", None, "Eq. 5 pitch limit θ_max (the paper gives none: 20)",
      "θ_max [deg] (pitch limit)", browser=True),
    S(_R + "phi_max", float, 1.0, 90.0, 0.5, "deg", None, "Eq. 5 roll limit φ_max (the paper gives none: 20)",
      "φ_max [deg] (roll limit)", browser=True),
    S(_R + "d_goal", float, 0.1, 20.0, 0.1, "m", None, "Eq. 4 goal radius (the paper gives none: 1 m)",
      "d_goal [m] (goal radius)", browser=True),
    S(_R + "d_min", float, 0.0, 5.0, 0.05, "m", None, "Eq. 4 collision distance to the nearest lidar return",
      "d_min [m] (collision distance)", browser=True),
    S(_R + "slip_source", str, paper="model", help="slip in the reward: model (Eq. 6) or measured (physics)",
      label="Slip in the reward", choices=("model", "measured"), browser=True),
    S(_R + "goal_reward", float, 0.0, 1000.0, 1.0, "-", 10.0, "Eq. 4 reward at the goal"),
    S(_R + "collision_penalty", float, 0.0, 1000.0, 1.0, "-", 10.0, "Eq. 4 penalty on collision"),
    S(_R + "attitude_penalty", float, 0.0, 1000.0, 1.0, "-", 10.0, "Eq. 5 penalty past θ_max or φ_max"),
    # ---- simulation and sensors
    S("mode", str, paper="physics", help="dynamics: physics (PyBullet contact, measured slip) or kinematic (Eq. 2)",
      label="Dynamics", choices=("physics", "kinematic"), browser=True),
    S("state_attitude", bool, paper=False, help="state gains pitch and roll (6-d instead of the paper's 4-d)"),
    S("depth.enabled", bool, paper=True, help="False: the depth stack stays at max range"),
    S("depth.stack", int, 1, 16, 1, "frames", 4, "depth frames stacked in the observation, newest first (§3.2: 4); "
      "more frames remember the ground longer"),
    # The camera's mount: the paper gives a Kinect on the rover's front, no height or tilt.
    S("depth.mount_height_m", float, 0.0, 3.0, 0.05, "m", None, "depth camera height above the chassis origin"),
    S("depth.tilt_deg", float, -30.0, 80.0, 1.0, "deg", None, "depth camera's downward tilt of the optical axis"),
    S("depth.hfov_deg", float, 10.0, 170.0, 1.0, "deg", 57.0, "depth camera's horizontal field of view (Kinect v1: 57°)"),
    S("rover.kinematic_ramp", bool, paper=False, help="kinematic forward speed ramps at max_accel_mps2 (False: Eq. 2)"),
    S("max_steps", int, 1, 1_000_000, 1, "steps", None, "T, control steps before truncation (Table 2, per stage)"),
    S("goal_distance_m", float, 0.5, 100_000.0, 0.5, "m", None, "start-goal distance (per stage, §5.1)"),
    S("new_map_every", int, 0, 10**9, 1, "resets", None, "fresh procedural map every N resets (0 = keep one)"),
    S("terrain.cell_m", float, 1e-3, 1e5, None, "m", None, "height map grid spacing (a real DEM's m/px)"),
    # ---- training options (CLI flags, the lab's Train tab)
    S("train.timesteps", int, 0, 50_000_000, 64, "steps",
      None, "total env steps over all stages, 0 only with --bc-episodes; 50 million is days of CPU",
      "Timesteps", browser=True),
    S("train.n_envs", int, 1, 64, 1, "envs", None, "parallel envs (worker processes when > 1)",
      "Parallel envs", browser=True),
    S("train.seed", int, 0, 2**31 - 1, 1, "-", None, "seed for the model and the envs"),
    S("train.checkpoint_every", int, 1, 10**12, None, "steps", None, "checkpoint at least every this many steps"),
    S("train.checkpoint_every_s", float, 1.0, 86_400.0, None, "s", None,
      "checkpoint at least every this many seconds of wall time"),
    S("train.promote_at", float, 0.0, 1.0, 0.01, "-", None, "success rate over the window that promotes"),
    S("train.window", int, 1, 100_000, 1, "episodes", None, "episodes in the promotion window"),
    S("train.max_buffer_gb", float, 0.01, 4096.0, None, "GB", None, "largest replay buffer or demonstration set"),
    S("train.torch_threads", int, 1, 256, 1, "threads", None, "the learner's torch threads"),
    # ---- PPO preset fields (--hp), paper values from Table 2
    S("ppo.network", str, paper="paper", help="features extractor: paper (Figure 5) or light", choices=("paper", "light")),
    S("ppo.n_envs", int, 1, 64, 1, "envs", None, "parallel envs"),
    S("ppo.n_steps", int, 1, 1_000_000, None, "steps", None, "rollout length per env (the paper's pool: 1000)"),
    S("ppo.batch_size", int, 1, 1_000_000, None, "samples", 64, "Table 2 minibatch B_s"),
    S("ppo.n_epochs", int, 1, 1000, None, "-", 10, "Table 2 epochs K_θ = K_ζ"),
    S("ppo.gamma", float, 0.0, 1.0, None, "-", 0.99, "Table 2 discount γ"),
    S("ppo.gae_lambda", float, 0.0, 1.0, None, "-", 0.95, "Table 2 GAE λ"),
    S("ppo.clip_range", float, 1e-4, 1.0, None, "-", 0.1, "Table 2 clip ε"),
    S("ppo.actor_lr", float, 0.0, 1.0, None, "-", 2e-5, "Table 2 actor learning rate lr_θ"),
    S("ppo.critic_lr", float, 0.0, 1.0, None, "-", 1e-3, "Table 2 critic learning rate lr_ζ"),
    S("ppo.ent_coef", float, 0.0, 1.0, None, "-", 0.0, "entropy bonus (the paper has none)"),
    S("ppo.vf_coef", float, 0.0, 100.0, None, "-", None, "value loss weight"),
    S("ppo.max_grad_norm", float, 1e-6, 1e6, None, "-", None, "gradient clipping"),
    S("ppo.separate_networks", bool, paper=True, help="actor and critic have their own extractors (Algorithm 1)"),
    S("ppo.heading_gain", float, 0.0, 100.0, None, "-", 1.0, "input gain on the state's heading error"),
    S("ppo.normalize_reward", bool, paper=False, help="scale rewards by a running std of the return"),
    S("ppo.ent_anneal", bool, paper=False, help="entropy bonus falls linearly to 0 over the run"),
    S("ppo.aux_hazard", float, 0.0, 100.0, None, "-", 0.0,
      "weight of an auxiliary head that learns blocked headings from the true map (training only; 0: off)"),
    S("ppo.hazard_shaping", float, 0.0, 100.0, None, "-", 0.0,
      "weight of a shaping reward for facing steep ground 3 m ahead, from the true map (training only; 0: off)"),
    S("ppo.guide_turn", float, 0.0, 100.0, None, "-", 0.0,
      "weight of a term turning the policy, where what its frames show blocks the way ahead, to the side "
      "the local-seen planner would take (training only; 0: off)"),
    S("ppo.guide_straight", float, 0.0, 100.0, None, "-", 0.0,
      "weight of a term raising the policy's probability of driving straight on where what its frames show "
      "leaves the way ahead clear and the local-seen planner would drive straight on (training only; 0: off)"),
    S("ppo.guide_goal", float, 0.0, 100.0, None, "-", 0.0,
      "weight of a term turning the policy, where what its frames show leaves the way ahead clear and the "
      "local-seen planner turns towards the goal, to that planner's side (training only; 0: off)"),
    S("ppo.mirror_symmetry", float, 0.0, 100.0, None, "-", 0.0,
      "weight of a term pulling the policy on each step's mirror image (depth and lidar flipped, heading error "
      "and turn negated) toward the mirrored policy (training only; 0: off)"),
    S("ppo.seen_fan", int, 0, 64, 1, "steps", 0,
      "the policy's state gains a hazard fan: the steepest ground its own camera and lidar returned in the last "
      "K steps along each of 25 headings 3 m ahead, slopes measured from the returns (beyond the paper; 0: off)"),
    # ---- DQN preset fields (--hp), paper values from Table 4
    S("dqn.network", str, paper="paper", help="features extractor: paper (Figure 5) or light", choices=("paper", "light")),
    S("dqn.heading_gain", float, 0.0, 100.0, None, "-", 1.0, "input gain on the state's heading error"),
    S("dqn.n_envs", int, 1, 64, 1, "envs", None, "parallel envs"),
    S("dqn.learning_rate", float, 0.0, 1.0, None, "-", 5e-4, "Table 4 learning rate l_q"),
    S("dqn.buffer_size", int, 1, 100_000_000, None, "transitions", 10_000, "Table 4 replay memory M_s"),
    S("dqn.batch_size", int, 1, 1_000_000, None, "samples", 64, "Table 4 minibatch B_s"),
    S("dqn.gamma", float, 0.0, 1.0, None, "-", 0.99, "Table 4 discount γ"),
    S("dqn.learning_starts", int, 0, 10**12, None, "steps", None, "random actions before learning"),
    S("dqn.train_freq", int, 1, 1_000_000, None, "steps", None, "env steps between gradient steps"),
    S("dqn.target_update_interval", int, 1, 10**12, None, "steps", None, "steps between target network copies"),
    S("dqn.exploration_fraction", float, 0.0, 1.0, None, "-", None, "share of the run over which ε decays"),
    S("dqn.exploration_final_eps", float, 0.0, 1.0, None, "-", None, "final ε"),
)
del S, _R

BY_NAME: dict[str, Setting] = {s.name: s for s in SETTINGS}
#: The lab page's controls, in order (see :func:`browser_controls`).
BROWSER: tuple[Setting, ...] = tuple(s for s in SETTINGS if s.browser)


def get(name: str) -> Setting:
    """The setting called ``name``; KeyError names the valid ones of its group."""
    try:
        return BY_NAME[name]
    except KeyError:
        group = name.rsplit(".", 1)[0] + "." if "." in name else ""
        valid = [s.name for s in SETTINGS if s.name.startswith(group)] if group else [s.name for s in SETTINGS]
        raise KeyError(f"no setting {name!r}; settings here: {', '.join(valid)}") from None


def check(name: str, value: Any, where: str = "") -> Any:
    """``BY_NAME[name].check(value)``; names not in the table pass unchanged."""
    s = BY_NAME.get(name)
    return value if s is None else s.check(value, where)


def check_overrides(overrides: Mapping[str, Any], prefix: str = "") -> None:
    """Check every leaf of nested env overrides (``{"reward": {"alpha_s": -5}}``) against the table."""
    for key, value in overrides.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            check_overrides(value, name + ".")
        else:
            check(name, value)


def check_config(cfg: Any) -> None:
    """Check every env setting of the table in a resolved EnvConfig (used by ``validate``)."""
    for s in SETTINGS:
        if s.path[0] in ("train", "ppo", "dqn"):
            continue
        node = cfg
        for part in s.path:
            node = getattr(node, part)
        s.check(node)


def check_hyper(algo: str, hyper: Mapping[str, Any]) -> None:
    """Check preset overrides (``--hp``) of ``algo`` against the table."""
    for key, value in hyper.items():
        check(f"{algo}.{key}", value, where=f"--hp {key}")


def default(setting: Setting) -> Any:
    """The project's default of an env setting (``EnvConfig()``'s value)."""
    from .config import EnvConfig

    node: Any = EnvConfig()
    for part in setting.path:
        node = getattr(node, part)
    return node


def paper_values(names: Iterable[str] = ()) -> dict[str, Any]:
    """"Restore the paper's values": name → the paper's value, or the project's default
    where the paper gives none (env settings only)."""
    out: dict[str, Any] = {}
    for s in SETTINGS:
        if s.path[0] in ("train", "ppo", "dqn") or (names and s.name not in names):
            continue
        if s.paper is not None:
            out[s.name] = s.paper
        elif s.path[0] == "reward":  # per-stage settings (T, goal distance) have no one paper value
            out[s.name] = default(s)
    return out


def browser_controls() -> list[dict[str, Any]]:
    """The lab page's controls as plain dicts, in order: ``key``, ``name``, ``label``,
    ``kind`` ("slider" | "dropdown" | "number"), ``lo``, ``hi``, ``step``, ``choices``,
    ``unit``, ``help``, ``paper``."""
    out = []
    for s in BROWSER:
        kind = "dropdown" if s.choices else ("number" if s.type is int else "slider")
        out.append({**{k: v for k, v in dataclasses.asdict(s).items() if k not in ("type", "browser")},
                    "key": s.key, "kind": kind, "label": s.label or s.name})
    return out
