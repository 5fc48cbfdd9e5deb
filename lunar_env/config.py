"""Configuration: frozen dataclasses, one field per setting, units in brackets.

Every constant of the MDP, the terrain recipe, the rover and the sensors is a field
here. Curriculum stage files (``curricula/*.yaml``) hold overrides only; the loader in
:mod:`curricula` merges them into these defaults with :func:`merge_overrides`, which
rejects unknown keys with the list of valid ones.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Mapping


class ConfigError(ValueError):
    """A configuration value or key is wrong; the message says how to fix it."""


@dataclass(frozen=True)
class CraterConfig:
    """Craters drawn from a cumulative size-frequency distribution N(>D) = k·D^-b."""

    # Trask (1966) empirical equilibrium for small lunar craters: N(>D) = 10^-1.1 D^-2
    # per m² (D in m), i.e. k ≈ 0.079; see Melosh, "Impact Cratering" (1989) §10.
    density_k: float = 0.079  # [m^(b-2)] SFD coefficient k, craters per m² with D > 1 m
    exponent: float = 2.0  # [-] SFD slope b
    density_scale: float = 1.0  # [-] multiplier on k (0 disables craters)
    d_min: float = 2.0  # [m] smallest crater diameter drawn
    d_max: float = 40.0  # [m] largest crater diameter drawn
    # Stopar et al. (2017, Icarus 298): fresh rover-scale craters have d/D ≈ 0.10-0.13.
    depth_ratio: float = 0.11  # [-] floor depth below the pre-impact surface / D
    depth_ratio_jitter: float = 0.015  # [-] uniform ± jitter on depth_ratio per crater
    # Pike (1977): fresh simple craters have rim height ≈ 0.036 D.
    rim_ratio: float = 0.036  # [-] rim height above the pre-impact surface / D
    floor_ratio: float = 0.2  # [-] flat floor diameter / D
    # Fassett & Thomson (2014) profile: ejecta flank decays ~ (r/R)^-3 outside the rim.
    flank_exponent: float = 3.0  # [-] power-law decay of the outer flank
    flank_extent: float = 2.0  # [R] flank is drawn out to this many crater radii
    degradation_max: float = 0.7  # [-] craters get a random degradation in [0, this] (older = shallower)


@dataclass(frozen=True)
class RockConfig:
    """Rocks baked into the height map from a cumulative rock SFD N(>D) = k·D^-b."""

    # Power law fit to the Surveyor/Apollo rock counts, as used for rover-scale
    # hazard maps (Li et al. 2017, planetary rover SFD models): N(>D) = 0.0003 D^-2.482
    # per m² with D in m.
    density_k: float = 0.0003  # [m^(b-2)] rocks per m² with D > 1 m
    exponent: float = 2.482  # [-] SFD slope
    density_scale: float = 1.0  # [-] multiplier on k (0 disables rocks)
    d_min: float = 0.25  # [m] smallest rock drawn (below a cell it is roughness anyway)
    d_max: float = 2.0  # [m] largest rock drawn
    height_ratio: float = 0.5  # [-] rock height / diameter (half-buried boulder)


@dataclass(frozen=True)
class CourseConfig:
    """A hazard course: fresh craters and rocks placed on and near a straight start-goal line.

    The line runs through the map centre, from (-length_m/2, 0) to (+length_m/2, 0)
    turned by a random heading. Lateral offsets are drawn centred on the line, and
    odd map seeds hold the mirror image (left and right swapped) of the layout of the
    even seed before them, so hazards lie on either side in equal measure.
    """

    length_m: float = 0.0  # [m] start-goal line length (0 = no course); equals goal_distance_m for task "line"
    rotate: bool = True  # turn the course by a random heading per map (False: start at -x, goal at +x)
    end_clearance_m: float = 3.0  # [m] no hazard reaches within this of either end of the line
    on_line_fraction: float = 0.3  # [-] share of hazards centred exactly on the line
    craters: int = 0  # [-] craters placed along the line (fresh: no degradation)
    crater_d_min: float = 2.0  # [m] smallest course crater diameter (uniform in [min, max])
    crater_d_max: float = 6.0  # [m] largest course crater diameter
    crater_offset_sd: float = 0.6  # [R] lateral offset of a crater centre, normal with this sd in crater radii
    crater_gap_m: float = 2.0  # [m] least rim-to-rim gap between course craters (isolated, a way between)
    rocks: int = 0  # [-] rocks placed along the line (outside the course craters)
    rock_d_min: float = 0.5  # [m] smallest course rock diameter (uniform in [min, max])
    rock_d_max: float = 1.2  # [m] largest course rock diameter
    rock_offset_sd_m: float = 0.6  # [m] lateral offset of a rock centre, normal with this sd


@dataclass(frozen=True)
class TerrainConfig:
    """How a stage's height map is made: procedurally, or from a real DEM."""

    source: str = "procedural"  # "procedural" or "dem"
    size_m: float = 50.0  # [m] side of the square map
    cell_m: float = 0.25  # [m] grid spacing
    # fBm roughness (Hurst exponent H: the lunar surface at metre scales has H ≈ 0.7-0.9,
    # Rosenburg et al. 2011, JGR 116, E02001).
    fbm_amplitude_m: float = 0.02  # [m] standard deviation of the fBm roughness
    hurst: float = 0.8  # [-] Hurst exponent of the fBm
    fbm_max_wavelength_m: float = 50.0  # [m] longest wavelength in the fBm
    # Large smooth relief (hills, valleys) on top of the fBm, e.g. for real-like scenes.
    relief_amplitude_m: float = 0.0  # [m] standard deviation of the large-scale relief
    relief_wavelength_m: float = 200.0  # [m] typical wavelength of that relief
    craters: CraterConfig = field(default_factory=CraterConfig)
    rocks: RockConfig = field(default_factory=RockConfig)
    course: CourseConfig = field(default_factory=CourseConfig)  # hazards on a start-goal line (procedural maps)
    # Real DEM: read from this file; when it is empty or absent, a procedural map with
    # the same recipe is made instead and labelled as procedural.
    dem_path: str = ""  # GeoTIFF / PDS3 .IMG / ISIS3 .cub / .npy path, or a file name in the DEM cache
    dem_vertical_scale: float = 1.0  # [-] heights are multiplied by this ("scaled down")
    dem_horizontal_scale: float = 1.0  # [-] the DEM's cell size is multiplied by this
    dem_fallback: bool = True  # DEM file missing: use the procedural recipe, labelled procedural
    dem_add_detail: bool = True  # add procedural small craters/roughness/rocks on a resampled DEM
    memory_budget_mb: float = 512.0  # [MB] refuse maps whose float32 grid would exceed this


@dataclass(frozen=True)
class RewardConfig:
    """Reward (Eqs. 3-6) and termination thresholds."""

    alpha_s: float = 1.0  # [-] Eq. 3 safety factor α_s
    d_goal: float = 1.0  # [m] Eq. 4 goal radius (the paper does not give it)
    d_min: float = 0.5  # [m] Eq. 4 collision distance to the nearest lidar return
    goal_reward: float = 10.0  # [-] Eq. 4 reward at the goal
    collision_penalty: float = 10.0  # [-] Eq. 4 penalty on collision
    attitude_penalty: float = 10.0  # [-] Eq. 5 penalty past θ_max or φ_max
    theta_max: float = 20.0  # [deg] Eq. 5 pitch limit
    phi_max: float = 20.0  # [deg] Eq. 5 roll limit
    # Eq. 6, A-D for a wheeled rover (paper ref. [7]).
    slip_a: float = 0.07  # [-] A in slip = A·exp(B·θ)
    slip_b: float = 0.10  # [1/deg] B
    slip_c: float = 1.32  # [deg] C in β = C·exp(D·|φ|)
    slip_d: float = 0.16  # [1/deg] D
    slip_source: str = "model"  # "model" (Eq. 6) or "measured" (from the physics)


@dataclass(frozen=True)
class RoverConfig:
    """The Jackal-like skid-steer rover."""

    length_m: float = 0.51  # [m] chassis length
    width_m: float = 0.43  # [m] overall width (wheels included)
    height_m: float = 0.25  # [m] overall height
    mass_kg: float = 17.0  # [kg] total mass
    wheel_radius_m: float = 0.098  # [m]
    wheel_width_m: float = 0.05  # [m]
    wheelbase_m: float = 0.262  # [m] front-rear axle distance
    track_m: float = 0.37  # [m] left-right wheel centre distance
    friction: float = 0.8  # [-] wheel-ground lateral/rolling friction coefficient
    wheel_max_force_n: float = 2.0  # [N·m] velocity-motor torque limit per wheel
    # Skid-steer wheels scrub sideways to turn, so the wheel speed difference for a yaw
    # rate ω is ω·b with an effective track b = track_m · this (Mandow et al. 2007);
    # calibrated in physics mode on flat ground (tests/test_rover.py).
    skid_track_factor: float = 1.65  # [-] effective / geometric track
    # Ramp on the forward-speed command; below the traction limit μ·g = 1.3 m/s²
    # (μ = 0.8, lunar g) so a start does not spin the wheels or lift the nose.
    max_accel_mps2: float = 1.0  # [m/s²] forward acceleration limit of the speed controller
    # Kinematic mode only: ramp the forward speed at max_accel_mps2 as the physics
    # mode's speed controller does (so a policy trained kinematically meets the same
    # sluggish starts and stops in physics). False is Eq. 2 as written: v at once.
    kinematic_ramp: bool = False  # [-] kinematic forward speed ramps at max_accel_mps2
    v_max: float = 1.0  # [m/s] Table 1 top linear speed
    omega_max: float = 1.0  # [rad/s] Table 1 top angular speed


@dataclass(frozen=True)
class LidarConfig:
    """2D lidar (SICK LMS100-like, paper §3.2)."""

    beams: int = 180  # [-] beams per scan
    fov_deg: float = 180.0  # [deg] scan spans [-fov/2, +fov/2]
    range_min_m: float = 0.1  # [m]
    range_max_m: float = 20.0  # [m]
    stack: int = 3  # [-] scans stacked in the observation
    mount_height_m: float = 0.3  # [m] scan plane height above the chassis origin
    mount_forward_m: float = 0.12  # [m] sensor offset ahead of the chassis origin


@dataclass(frozen=True)
class DepthConfig:
    """Kinect-v1-like depth camera (paper §3.2)."""

    enabled: bool = True  # False: the depth stack stays at max range (light agents skip the camera's cost)
    width: int = 80  # [px]
    height: int = 80  # [px]
    hfov_deg: float = 57.0  # [deg] horizontal field of view
    vfov_deg: float = 43.0  # [deg] vertical field of view
    range_min_m: float = 0.1  # [m]
    range_max_m: float = 10.0  # [m]
    stack: int = 4  # [-] frames stacked in the observation
    tilt_deg: float = 20.0  # [deg] downward tilt of the optical axis
    mount_height_m: float = 0.25  # [m] above the chassis origin
    mount_forward_m: float = 0.25  # [m] ahead of the chassis origin (front of the rover)


@dataclass(frozen=True)
class EnvConfig:
    """One curriculum stage: terrain, task, reward, rover, sensors and simulation."""

    name: str = "default"  # stage key
    description: str = ""  # one line shown in the viewer and CLI
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    rover: RoverConfig = field(default_factory=RoverConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    # "random": start near the map origin, goal in a random direction (paper §5.1);
    # "line": start near one end of the terrain's hazard course, goal at the other end
    # (which end is drawn per reset).
    task: str = "random"
    goal_distance_m: float = 20.0  # [m] start-goal distance (paper §5.1)
    start_radius_m: float = 5.0  # [m] start within this radius of the map origin (task "line": of the course's start end)
    # The paper does not give the start heading. Scene 1 allows T = 100 steps (20 s at
    # 1 m/s) for a 20 m goal, so a rover facing away could never arrive: start facing
    # the goal, give or take this much (180 = any heading).
    start_yaw_jitter_deg: float = 30.0  # [deg] start heading = bearing to the goal ± this
    map_margin_m: float = 2.0  # [m] start and goal keep this far from the map edge
    max_steps: int = 100  # [-] T, control steps before truncation (Table 2)
    control_dt: float = 0.2  # [s] each action is held this long (5 Hz, paper §3.2)
    physics_dt: float = 1.0 / 120.0  # [s] PyBullet step in physics mode
    gravity: float = 1.62  # [m/s²] lunar surface gravity
    mode: str = "kinematic"  # "kinematic" (Eq. 2) or "physics" (PyBullet contact)
    max_spawn_slope_deg: float = 12.0  # [deg] start and goal must sit on gentler ground
    # The paper's tasks are reachable (its PPO reached 95 % of them). A start in a crater
    # or a goal behind its walls is not: start and goal must lie in one 8-connected region
    # of cells no steeper than this, below the 20° attitude limit with room for the
    # rover's swing (the env falls back to an unconnected task, flagged in the reset
    # info, on a map that has none). 0 = no check.
    connected_task_slope_deg: float = 15.0  # [deg]
    new_map_every: int = 0  # [resets] draw a fresh procedural map every N resets (0 = keep the first)
    # Beyond the paper (whose state s_t3 is 4-d): also give the policy its pitch / θ_max
    # and roll / φ_max, so it can feel a slope steepen before the attitude limit ends the
    # episode (issue 10's ablation). Changes the observation space: False is paper-exact.
    state_attitude: bool = False  # [-] state gains pitch and roll (6-d instead of 4-d)


def _field_names(cls: type) -> list[str]:
    return [f.name for f in fields(cls)]


def merge_overrides(base: Any, overrides: Mapping[str, Any], where: str = "") -> Any:
    """Return a copy of dataclass ``base`` with ``overrides`` applied, recursively.

    Raises:
        ConfigError: on an unknown key (naming the valid ones) or a value of the wrong type.
    """
    if not isinstance(overrides, Mapping):
        raise ConfigError(
            f"{where or 'config'}: expected a mapping of settings, got {type(overrides).__name__}"
        )
    changes: dict[str, Any] = {}
    valid = _field_names(type(base))
    for key, value in overrides.items():
        path = f"{where}.{key}" if where else str(key)
        if key not in valid:
            raise ConfigError(
                f"unknown setting '{path}'; valid keys here are: {', '.join(valid)}"
            )
        current = getattr(base, key)
        if is_dataclass(current):
            changes[key] = merge_overrides(current, value, path)
        else:
            changes[key] = _coerce(current, value, path)
    return dataclasses.replace(base, **changes)


def _coerce(current: Any, value: Any, path: str) -> Any:
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"setting '{path}' must be true or false, got {value!r}")
        return value
    if isinstance(current, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"setting '{path}' must be an integer, got {value!r}")
        return value
    if isinstance(current, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"setting '{path}' must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"setting '{path}' must be finite, got {value!r}")
        return float(value)
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ConfigError(f"setting '{path}' must be a string, got {value!r}")
        return value
    return value


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config (for YAML/JSON next to checkpoints)."""
    return dataclasses.asdict(cfg)


def validate(cfg: EnvConfig) -> EnvConfig:
    """Check cross-field constraints of a resolved stage; returns ``cfg``.

    Raises:
        ConfigError: naming the setting and the fix; every setting of the table in
            :mod:`lunar_env.settings` must lie in its range.
    """
    from .settings import check_config

    check_config(cfg)
    t = cfg.terrain
    if t.source not in ("procedural", "dem"):
        raise ConfigError(f"terrain.source must be 'procedural' or 'dem', got {t.source!r}")
    if cfg.mode not in ("kinematic", "physics"):
        raise ConfigError(f"mode must be 'kinematic' or 'physics', got {cfg.mode!r}")
    if cfg.reward.slip_source not in ("model", "measured"):
        raise ConfigError(
            f"reward.slip_source must be 'model' or 'measured', got {cfg.reward.slip_source!r}"
        )
    for name in ("size_m", "cell_m"):
        if getattr(t, name) <= 0:
            raise ConfigError(f"terrain.{name} must be positive, got {getattr(t, name)}")
    if cfg.max_steps < 1:
        raise ConfigError(f"max_steps must be at least 1, got {cfg.max_steps}")
    if cfg.goal_distance_m <= 0:
        raise ConfigError(f"goal_distance_m must be positive, got {cfg.goal_distance_m}")
    if cfg.task not in ("random", "line"):
        raise ConfigError(f"task must be 'random' or 'line', got {cfg.task!r}")
    _validate_course(cfg)
    return cfg


def _validate_course(cfg: EnvConfig) -> None:
    c = cfg.terrain.course
    if c.length_m < 0 or c.craters < 0 or c.rocks < 0:
        raise ConfigError(
            f"terrain.course length_m, craters and rocks must be ≥ 0, got {c.length_m}, {c.craters}, {c.rocks}"
        )
    if c.craters and not 0 < c.crater_d_min <= c.crater_d_max:
        raise ConfigError(
            f"terrain.course needs 0 < crater_d_min ≤ crater_d_max, got {c.crater_d_min} and {c.crater_d_max}"
        )
    if c.rocks and not 0 < c.rock_d_min <= c.rock_d_max:
        raise ConfigError(f"terrain.course needs 0 < rock_d_min ≤ rock_d_max, got {c.rock_d_min} and {c.rock_d_max}")
    if not 0.0 <= c.on_line_fraction <= 1.0:
        raise ConfigError(f"terrain.course.on_line_fraction must be in [0, 1], got {c.on_line_fraction}")
    if cfg.task != "line":
        return
    if abs(c.length_m - cfg.goal_distance_m) > 1e-6:
        raise ConfigError(
            f"task 'line' drives the terrain's course, so terrain.course.length_m ({c.length_m:g} m) "
            f"must equal goal_distance_m ({cfg.goal_distance_m:g} m); set both"
        )
    # Any heading: the line's ends, the start disc and the margin must lie in the map's inscribed circle.
    need = c.length_m / 2 + cfg.start_radius_m + cfg.map_margin_m
    if need > cfg.terrain.size_m / 2:
        raise ConfigError(
            f"the {c.length_m:g} m course does not fit a {cfg.terrain.size_m:g} m map at any heading "
            f"(needs terrain.size_m ≥ {2 * need:g} m with start_radius_m {cfg.start_radius_m:g} and "
            f"map_margin_m {cfg.map_margin_m:g}); raise terrain.size_m or shorten the course"
        )
