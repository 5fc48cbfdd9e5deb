"""``LunarRoverEnv``: the paper's MDP as a Gymnasium env (registered as ``LunarRover-v0``)."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Mapping, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import reward as rw
from .config import ConfigError, EnvConfig, merge_overrides, validate
from .geometry import wrap_angle
from .rover import RoverState, rover_from_mode
from .stage_map import build_heightmap, check_fits
from .sensors import DepthCamera, Lidar
from .terrain import HeightMap, TerrainError

#: Table 1: action k → (v [m/s], ω [rad/s]).
ACTIONS: tuple[tuple[float, float], ...] = tuple(
    (1.0 if k < 5 else 0.5, (1.0, 0.5, 0.0, -0.5, -1.0)[k % 5]) for k in range(10)
)

#: A procedural map with no gentle ground for a start near its centre is replaced by
#: the next map seed, up to this many times (``env.map_seed`` is the one used).
MAP_REDRAWS = 10

def attitude_state(pitch_deg: float, roll_deg: float, theta_max: float, phi_max: float) -> np.ndarray:
    """The ``state_attitude`` components: pitch / θ_max and roll / φ_max, clipped to [-2, 2]."""
    return np.clip(np.array([pitch_deg / theta_max, roll_deg / phi_max], np.float32), -2.0, 2.0)


#: Metres of margin: the rover is "out of map" when its centre is this close to the edge.
EDGE_MARGIN_M = 0.5


class LunarRoverEnv(gym.Env):
    """A Jackal-like lunar rover that must reach a goal safely (Yu et al., Sensors 2021).

    ## Description
    The rover starts within ``start_radius_m`` of the map centre, the goal lies
    ``goal_distance_m`` away. It sees the terrain through a 2D lidar and a depth
    camera, traced against the same height map the physics uses, and is rewarded for
    progress and penalised for slip, steep attitude and collisions (paper §4).

    ## Action Space
    ``Discrete(10)``, Table 1: action k drives at v = 1.0 m/s (k < 5) or 0.5 m/s, and
    ω = [1, 0.5, 0, -0.5, -1][k % 5] rad/s, held for ``control_dt`` = 0.2 s (5 Hz).

    ## Observation Space
    ``Dict``:
    - ``depth``: uint8 (4, 80, 80), the last 4 depth frames, 0 = 0.1 m … 255 = 10 m,
      missing returns = 255;
    - ``lidar``: float32 (3, 180), the last 3 scans / range_max, missing returns = 1;
    - ``state``: float32 (4,): heading error to the goal / π, distance to the goal /
      start distance (clipped to [0, 2]), last v / v_max, last ω / ω_max; with
      ``state_attitude`` (beyond the paper) (6,): also pitch / θ_max and roll / φ_max,
      clipped to [-2, 2].
    Index 0 of each stack is the newest frame.

    ## Rewards
    Eq. 3: r = r_dis + α_s · r_safe, with r_dis (Eq. 4) = +10 at the goal, −10 on
    collision (nearest lidar return < d_min), else the distance gained; r_safe (Eq. 5)
    = −10 past θ_max/φ_max, else −slip·β, with Eq. 6 slip = A·e^{Bθ} (clipped to
    [0, 1]) and β = C·e^{D|φ|}, or the measured slip if ``reward.slip_source`` is
    "measured". Leaving the map costs −10 (not in the paper). Every term is in
    ``info["reward_terms"]``, unweighted.

    ## Starting State
    Start uniform in the disc of radius ``start_radius_m`` about the origin, goal at
    ``goal_distance_m`` in a uniform direction, heading towards the goal ±
    ``start_yaw_jitter_deg`` (uniform); both on ground gentler
    than ``max_spawn_slope_deg`` and ``map_margin_m`` inside the map, and connected by
    ground gentler than ``connected_task_slope_deg`` (no start inside a crater, no goal
    walled off; draws are repeated until one fits). With ``task: line`` (the
    ``hazards`` stage) the start is instead within ``start_radius_m`` of one end of the
    terrain's hazard course (:func:`lunar_env.procedural.hazard_course`; which end is
    drawn per reset) and the goal at the other end, with the same heading jitter and
    checks. ``reset(options=
    {"start": (x, y, yaw), "goal": (x, y)})`` fixes them; ``{"map_seed": s}`` draws a
    new map. A procedural map with no gentle ground near its centre (the centre in a
    crater) or no connected task is replaced by the next seed; ``env.map_seed`` says
    which was used, and the task is drawn as if the replacement had been asked for.

    ## Episode End
    Terminated on "goal", "collision", "attitude" or "out_of_map"; truncated on
    "time_limit" after ``max_steps`` (T). ``info["termination"]`` says which.

    ## Arguments
    ``config`` (a resolved :class:`EnvConfig`; default: the defaults, scene1-like),
    ``mode`` ("kinematic" | "physics", overriding the config's), ``overrides`` (nested
    settings on top), ``heightmap`` (use this map), ``map_seed`` (fix the procedural map),
    ``render_mode`` ("rgb_array"). Curriculum stages are resolved above this package:
    ``gym.make("LunarRover-v0", stage="scene2")`` or ``lunar_demo.curricula.make_env``.
    ``reset(options={"config": cfg})`` switches the configuration at that reset.

    ## Version History
    - v0: first release; later, ``task: line`` for the ``hazards`` stage (spaces, reward,
      step and every other stage's maps and tasks unchanged).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        config: Optional[EnvConfig] = None,
        mode: Optional[str] = None,
        overrides: Optional[Mapping[str, Any]] = None,
        heightmap: Optional[HeightMap] = None,
        map_seed: Optional[int] = None,
        render_mode: Optional[str] = None,
    ) -> None:
        if config is None:
            config = EnvConfig()
        elif not isinstance(config, EnvConfig):
            raise ConfigError(f"LunarRoverEnv takes an EnvConfig, not {config!r}; for a curriculum stage use "
                              "gym.make('LunarRover-v0', stage=...) or lunar_demo.curricula.make_env(stage)")
        if overrides:
            config = validate(merge_overrides(config, overrides))
        if mode is not None:
            config = validate(dataclasses.replace(config, mode=mode))
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.cfg: EnvConfig = config
        self.render_mode = render_mode
        self._pending: Optional[EnvConfig] = None
        self._fixed_map = heightmap
        self._map_seed = map_seed
        self.hm: Optional[HeightMap] = None
        self._client: Optional[int] = None
        self._rover = None
        self._lidar: Optional[Lidar] = None
        self._depth: Optional[DepthCamera] = None
        self._spawn_slope: Optional[np.ndarray] = None
        self._regions: Optional[np.ndarray] = None  # connected gentle-ground labels (tasks)
        self.task_connected = True  # this episode's start and goal are connected (see reset)
        #: Seed of the current procedural map (None for a given map or before the first reset).
        self.map_seed: Optional[int] = None
        self._resets_on_map = 0

        lc, dc = config.lidar, config.depth
        s_lo, s_hi = [-1.0, 0.0, 0.0, -1.0], [1.0, 2.0, 1.0, 1.0]
        if config.state_attitude:
            s_lo, s_hi = s_lo + [-2.0, -2.0], s_hi + [2.0, 2.0]
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = spaces.Dict(
            {
                "depth": spaces.Box(0, 255, (dc.stack, dc.height, dc.width), np.uint8),
                "lidar": spaces.Box(0.0, 1.0, (lc.stack, lc.beams), np.float32),
                "state": spaces.Box(np.array(s_lo, np.float32), np.array(s_hi, np.float32), dtype=np.float32),
            }
        )
        self._lidar_stack = np.ones((lc.stack, lc.beams), np.float32)
        self._depth_stack = np.full((dc.stack, dc.height, dc.width), 255, np.uint8)
        self._ranges = np.full(lc.beams, lc.range_max_m, np.float32)
        self._depth_m = np.full((dc.height, dc.width), dc.range_max_m, np.float32)
        self._state_vec = np.zeros(len(s_lo), np.float32)
        #: Per-part seconds accumulated by step() when set to a dict (``lunar-demo bench``).
        self.timings: Optional[dict[str, float]] = None
        self._reset_episode_fields()

    def enable_timings(self) -> dict[str, float]:
        """Start accumulating per-part step times (physics, lidar, depth, reward, total)."""
        self.timings = dict.fromkeys(("physics", "lidar", "depth", "reward", "total", "steps"), 0.0)
        return self.timings

    # ------------------------------------------------------------------ config
    def configure(self, config: Optional[EnvConfig] = None, *, new_map: bool = False, **overrides: Any) -> str:
        """Change settings from the next reset on (the lab's settings, curriculum promotion
        through ``VecEnv.env_method("configure", cfg, new_map=True)``).

        Args:
            config: a whole new stage configuration, or None to keep the current one.
            new_map: forget a fixed map and map seed (a new stage draws its own maps).
            overrides: nested overrides applied on top, e.g. ``reward={"alpha_s": 0}``.

        Returns:
            A line saying when the change applies.
        """
        cfg = config if config is not None else (self._pending or self.cfg)
        if overrides:
            cfg = merge_overrides(cfg, overrides)
        cfg = validate(cfg)
        old = self.cfg
        for name in ("lidar", "depth"):
            if (getattr(cfg, name).stack, getattr(cfg, name).beams if name == "lidar" else getattr(cfg, name).width) != (
                getattr(old, name).stack,
                getattr(old, name).beams if name == "lidar" else getattr(old, name).width,
            ):
                raise ConfigError(f"{name} shape cannot change on a live env: spaces are identical across stages")
        if cfg.state_attitude != old.state_attitude:
            raise ConfigError("state_attitude changes the observation space and cannot change on a live env; "
                              "make a new env with it set")
        self._pending = cfg
        if new_map:
            self._fixed_map = None
            self._map_seed = None
        return "applies at the next reset"

    def set_heightmap(self, hm: HeightMap) -> str:
        """Drive on this map from the next reset on (a loaded DEM, say)."""
        check_fits(hm, self._pending or self.cfg)
        self._fixed_map = hm
        self._pending = self._pending or self.cfg
        return "applies at the next reset"

    # ------------------------------------------------------------------- reset
    def _reset_episode_fields(self) -> None:
        self.step_count = 0
        self.start = np.zeros(3)
        self.goal = np.zeros(2)
        self.path: list[np.ndarray] = []
        self.slip_path: list[float] = []
        self.last_terms: dict[str, float] = {}
        self.last_info: dict[str, Any] = {}
        self._last_action = (0.0, 0.0)
        self._d_prev = 0.0
        self._d_start = 1.0
        self.state_rover: Optional[RoverState] = None

    def _ensure_map(self, options: Mapping[str, Any]) -> None:
        """Apply pending settings and pick this episode's map (building it if needed)."""
        if self._pending is not None:
            new = self._pending
            self._pending = None
            if new.mode != self.cfg.mode:
                self._teardown_physics()
                self._rover = None
            if new.terrain != self.cfg.terrain:
                self.hm = None
            self.cfg = new
        if self._fixed_map is not None:
            if self.hm is not self._fixed_map:
                check_fits(self._fixed_map, self.cfg)
                self._install_map(self._fixed_map)
            elif self._rover is None:
                self._install_map(self.hm)
            return
        self._resets_on_map += 1
        if options.get("map_seed") is not None:
            ms = int(options["map_seed"])
        elif self.hm is None:
            ms = self._map_seed if self._map_seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        elif self.cfg.new_map_every and self._resets_on_map > self.cfg.new_map_every:
            ms = int(self.np_random.integers(0, 2**31 - 1))
        else:
            ms = self.map_seed  # keep the current map
        if self.hm is None or ms != self.map_seed:
            hm = build_heightmap(self.cfg.terrain, ms)
            check_fits(hm, self.cfg)
            self.map_seed = ms
            self._resets_on_map = 1
            self._install_map(hm)
        elif self._rover is None:
            self._install_map(self.hm)

    def _install_map(self, hm: HeightMap) -> None:
        self.hm = hm
        self._spawn_slope = None
        self._regions = None
        self._lidar = Lidar(self.cfg.lidar, hm)
        self._depth = DepthCamera(self.cfg.depth, hm)
        if self.cfg.mode == "physics":
            if self._client is None:
                from . import world

                self._client = world.connect(self.cfg.gravity, self.cfg.physics_dt)
            if self._rover is None:
                self._rover = rover_from_mode(
                    "physics", self._client, hm, self.cfg.rover, self.cfg.physics_dt, self.cfg.control_dt
                )
            else:
                self._rover.replace_terrain(hm)
        else:
            if self._rover is None:
                self._rover = rover_from_mode("kinematic", None, hm, self.cfg.rover, control_dt=self.cfg.control_dt)
            else:
                self._rover.set_heightmap(hm)

    def _spawn_ok(self, x: float, y: float) -> bool:
        hm = self.hm
        assert hm is not None
        if not hm.contains(x, y, self.cfg.map_margin_m):
            return False
        if self._spawn_slope is None:
            self._build_task_maps()
        i, j = hm.index_of_xy(x, y)
        return bool(self._spawn_slope[j, i] <= self.cfg.max_spawn_slope_deg)

    def _build_task_maps(self) -> None:
        """Per map, from one slope array: spawn slope (max over a rover length) and regions."""
        from scipy.ndimage import label, maximum_filter

        hm = self.hm
        assert hm is not None
        slope = hm.slope_deg()
        w = max(1, int(math.ceil(self.cfg.rover.length_m / hm.cell)))
        self._spawn_slope = maximum_filter(slope, size=2 * w + 1, mode="nearest")
        limit = self.cfg.connected_task_slope_deg
        if limit:
            self._regions = label(slope <= limit, structure=np.ones((3, 3), bool))[0]

    def _connected(self, sx: float, sy: float, gx: float, gy: float) -> bool:
        """Start and goal lie in one region of connected gentle ground (see EnvConfig)."""
        limit = self.cfg.connected_task_slope_deg
        if not limit:
            return True
        hm = self.hm
        assert hm is not None
        if self._regions is None:  # the check was switched on after this map's first task
            self._build_task_maps()
        i0, j0 = hm.index_of_xy(sx, sy)
        i1, j1 = hm.index_of_xy(gx, gy)
        r = self._regions[j0, i0]
        return bool(r != 0 and r == self._regions[j1, i1])

    def _sample_task(self) -> tuple[np.ndarray, np.ndarray]:
        if self.cfg.task == "line":
            return self._sample_line_task()
        rng = self.np_random
        cfg = self.cfg
        jitter = math.radians(cfg.start_yaw_jitter_deg)
        fallback = None  # the first start/goal on gentle ground, should none be connected
        for _ in range(2000):
            r = cfg.start_radius_m * math.sqrt(rng.uniform())
            a = rng.uniform(-math.pi, math.pi)
            sx, sy = r * math.cos(a), r * math.sin(a)
            if not self._spawn_ok(sx, sy):
                continue
            for _ in range(20):
                b = rng.uniform(-math.pi, math.pi)
                gx = sx + cfg.goal_distance_m * math.cos(b)
                gy = sy + cfg.goal_distance_m * math.sin(b)
                if self._spawn_ok(gx, gy):
                    if self._connected(sx, sy, gx, gy):
                        self.task_connected = True
                        yaw = wrap_angle(b + rng.uniform(-jitter, jitter))
                        return np.array([sx, sy, yaw]), np.array([gx, gy])
                    if fallback is None:
                        fallback = (sx, sy, b, gx, gy)
        if fallback is not None:
            # No task on this map is connected (a start ringed by crater walls, say): use
            # the first that is on gentle ground and say so, rather than fail the episode.
            sx, sy, b, gx, gy = fallback
            self.task_connected = False
            yaw = wrap_angle(b + rng.uniform(-jitter, jitter))
            return np.array([sx, sy, yaw]), np.array([gx, gy])
        raise TerrainError(
            f"could not place a start within {cfg.start_radius_m:g} m of the centre and a goal "
            f"{cfg.goal_distance_m:g} m away on ground gentler than {cfg.max_spawn_slope_deg:g}° "
            f"in 2000 tries on this map ({self.hm.provenance.describe() if self.hm else '?'}); "
            "raise max_spawn_slope_deg or use a gentler map"
        )

    def _sample_line_task(self) -> tuple[np.ndarray, np.ndarray]:
        """Task "line": start near one end of the map's hazard course, goal at the other end."""
        from .procedural import hazard_course

        rng = self.np_random
        cfg = self.cfg
        hm = self.hm
        assert hm is not None
        course = hazard_course(cfg.terrain, hm.provenance.seed)
        if course is None:  # validate() refuses this; only a config made without it gets here
            raise ConfigError("task 'line' needs terrain.course.length_m > 0 (equal to goal_distance_m)")
        a, b = np.array(course.start), np.array(course.goal)
        # Either way along the line: driven backwards, the course's left is the rover's right.
        if rng.uniform() < 0.5:
            a, b = b, a
        gx, gy = float(b[0]), float(b[1])
        jitter = math.radians(cfg.start_yaw_jitter_deg)
        fallback = None
        if self._spawn_ok(gx, gy):
            for _ in range(200):
                r = cfg.start_radius_m * math.sqrt(rng.uniform())
                t = rng.uniform(-math.pi, math.pi)
                sx, sy = float(a[0]) + r * math.cos(t), float(a[1]) + r * math.sin(t)
                if not self._spawn_ok(sx, sy):
                    continue
                bearing = math.atan2(gy - sy, gx - sx)
                yaw = wrap_angle(bearing + rng.uniform(-jitter, jitter))
                if self._connected(sx, sy, gx, gy):
                    self.task_connected = True
                    return np.array([sx, sy, yaw]), np.array([gx, gy])
                if fallback is None:
                    fallback = (np.array([sx, sy, yaw]), np.array([gx, gy]))
        if fallback is not None:
            self.task_connected = False
            return fallback
        raise TerrainError(
            f"could not place a start within {cfg.start_radius_m:g} m of the course's end and its goal "
            f"on ground gentler than {cfg.max_spawn_slope_deg:g}° on this map "
            f"({hm.provenance.describe()}); raise max_spawn_slope_deg or terrain.course.end_clearance_m"
        )

    def reset(self, *, seed: Optional[int] = None, options: Optional[Mapping[str, Any]] = None):
        super().reset(seed=seed)
        options = dict(options or {})
        if options.get("config") is not None:
            self.configure(config=options["config"])
        self._ensure_map(options)
        self._reset_episode_fields()
        start = goal = None
        both_given = "start" in options and "goal" in options
        # A map that is replaced leaves no trace in the random state: every attempt draws
        # from where the reset left it, so reset(seed=s) on the replacement map draws the
        # same task and leaves the same state as the reset that replaced it.
        state0 = self.np_random.bit_generator.state
        for attempt in range(MAP_REDRAWS + 1):
            if attempt:
                self.np_random.bit_generator.state = state0
            redraw = (self._fixed_map is None and attempt < MAP_REDRAWS and not both_given
                      and self.hm is not None and self.hm.provenance.kind == "procedural")
            try:
                start, goal = self._sample_task()
                if self.task_connected or not redraw:
                    break
            except TerrainError:
                if both_given:
                    break  # nothing to place
                if not redraw:
                    raise
            # A procedural map whose centre is all steep (in a crater), or walled off from
            # every goal: take the next seed.
            self._ensure_map({"map_seed": self.map_seed + 1})
        if "start" in options:
            start = np.asarray(options["start"], np.float64).reshape(3)
        if "goal" in options:
            goal = np.asarray(options["goal"], np.float64).reshape(2)
        self.start, self.goal = start, goal
        st = self._rover.reset(float(start[0]), float(start[1]), float(start[2]))
        self.state_rover = st
        self._d_prev = self._d_start = max(float(np.hypot(*(goal - st.position[:2]))), 1e-6)
        self.path = [st.position.copy()]
        self._observe(st, fill=True)
        info = self._info(st, {}, None, self._d_prev)
        info["task_connected"] = bool(self.task_connected or "start" in options or "goal" in options)
        self.last_info = info
        return self._obs(), info

    # -------------------------------------------------------------------- step
    def step(self, action):
        if self.state_rover is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {len(ACTIONS) - 1}], got {action!r}")
        prof = self.timings
        t0 = time.perf_counter() if prof is not None else 0.0
        v, omega = ACTIONS[int(action)]  # act (Table 1)
        st = self._rover.step(v, omega)  # simulate
        self.state_rover = st
        self._last_action = (v, omega)
        self.step_count += 1
        if prof is not None:
            t1 = time.perf_counter()
            prof["physics"] += t1 - t0
        self._observe(st)  # observe
        if prof is not None:
            t2 = time.perf_counter()
        d_now = float(np.hypot(*(self.goal - st.position[:2])))
        nearest = float(self._ranges.min())
        out = not self.hm.contains(st.position[0], st.position[1], EDGE_MARGIN_M)
        slip_m, beta_m = self._model_slip(st)
        r = self.cfg.reward
        if r.slip_source == "measured":
            slip, beta = st.slip_measured, st.slip_angle_measured_deg
        else:
            slip, beta = slip_m, beta_m
        terms = rw.reward_terms(  # reward
            self._d_prev, d_now, nearest, st.pitch_deg, st.roll_deg, slip, beta, out, r
        )
        cause = rw.termination(  # done
            d_now, nearest, st.pitch_deg, st.roll_deg, out, self.step_count, self.cfg.max_steps, r
        )
        if prof is not None:
            prof["reward"] += time.perf_counter() - t2
        self._d_prev = d_now
        self.last_terms = terms
        self.path.append(st.position.copy())
        self.slip_path.append(st.slip_measured)
        info = self._info(st, terms, cause, d_now)  # info
        self.last_info = info
        terminated = cause is not None and cause != "time_limit"
        truncated = cause == "time_limit"
        obs = self._obs()
        if prof is not None:
            prof["total"] += time.perf_counter() - t0
            prof["steps"] += 1
        return obs, float(terms["total"]), terminated, truncated, info

    # ------------------------------------------------------------- internals
    def _model_slip(self, st: RoverState) -> tuple[float, float]:
        r = self.cfg.reward
        return rw.slip_model(st.pitch_deg, r.slip_a, r.slip_b), rw.slip_angle_model(st.roll_deg, r.slip_c, r.slip_d)

    def _observe(self, st: RoverState, fill: bool = False) -> None:
        lc = self.cfg.lidar
        prof = self.timings
        t0 = time.perf_counter() if prof is not None else 0.0
        self._ranges = self._lidar.scan(st.position, st.rotation)
        if prof is not None:
            t1 = time.perf_counter()
            prof["lidar"] += t1 - t0
        if self.cfg.depth.enabled:
            self._depth_m = self._depth.frame(st.position, st.rotation)
        if prof is not None:
            prof["depth"] += time.perf_counter() - t1
        scan = np.minimum(self._ranges / lc.range_max_m, 1.0).astype(np.float32)
        img = self._depth.encode(self._depth_m)
        if fill:
            self._lidar_stack[:] = scan
            self._depth_stack[:] = img
        else:
            self._lidar_stack[1:] = self._lidar_stack[:-1].copy()
            self._lidar_stack[0] = scan
            self._depth_stack[1:] = self._depth_stack[:-1].copy()
            self._depth_stack[0] = img
        dx, dy = self.goal - st.position[:2]
        heading_err = wrap_angle(math.atan2(dy, dx) - st.yaw)
        d = math.hypot(dx, dy)
        rc = self.cfg.rover
        self._state_vec[:4] = (
            heading_err / math.pi,
            min(max(d / self._d_start, 0.0), 2.0),
            self._last_action[0] / rc.v_max,
            self._last_action[1] / rc.omega_max,
        )
        if self.cfg.state_attitude:
            r = self.cfg.reward
            self._state_vec[4:6] = attitude_state(st.pitch_deg, st.roll_deg, r.theta_max, r.phi_max)

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "depth": self._depth_stack.copy(),
            "lidar": self._lidar_stack.copy(),
            "state": np.clip(self._state_vec, self.observation_space["state"].low, self.observation_space["state"].high),
        }

    def _info(self, st: RoverState, terms: dict[str, float], cause: Optional[str], d_now: float) -> dict[str, Any]:
        slip_m, beta_m = self._model_slip(st)
        return {
            "v_cmd": self._last_action[0],
            "omega_cmd": self._last_action[1],
            "pitch_deg": float(st.pitch_deg),
            "roll_deg": float(st.roll_deg),
            "slip_model": float(slip_m),
            "slip_angle_model_deg": float(beta_m),
            "slip_measured": float(st.slip_measured),
            "slip_angle_measured_deg": float(st.slip_angle_measured_deg),
            "position": st.position.astype(np.float64).copy(),
            "distance_to_goal": float(d_now),
            "nearest_obstacle": float(self._ranges.min()),
            "reward_terms": dict(terms),
            "termination": cause,
            "is_success": cause == "goal",
            "step": self.step_count,
        }

    # ------------------------------------------------------------- snapshots
    def snapshot(self) -> dict[str, Any]:
        """Plain numpy data for the viewer: pose, sensors, reward terms, metrics."""
        st = self.state_rover
        if st is None:
            raise RuntimeError("call reset() before snapshot()")
        return {
            "stage": self.cfg.name,
            "mode": self.cfg.mode,
            "step": self.step_count,
            "position": st.position.copy(),
            "rotation": st.rotation.copy(),
            "yaw": float(st.yaw),
            "pitch_deg": float(st.pitch_deg),
            "roll_deg": float(st.roll_deg),
            "wheel_contacts": st.wheel_contacts.copy(),
            "wheel_points": st.wheel_points.copy(),
            "lidar_origin": self._lidar.origin(st.position, st.rotation),
            "lidar_endpoints": self._lidar.endpoints(st.position, st.rotation, self._ranges),
            "lidar_hits": self._ranges < self.cfg.lidar.range_max_m,
            "lidar_ranges": self._ranges.copy(),
            "depth_m": self._depth_m.copy(),
            "depth_uint8": self._depth_stack[0].copy(),
            "goal": np.array([self.goal[0], self.goal[1], float(self.hm.height_at(*self.goal))]),
            "start": self.start.copy(),
            "path": np.array(self.path),
            "slip_path": np.array(self.slip_path, np.float32),
            "reward_terms": dict(self.last_terms),
            "info": {k: v for k, v in self.last_info.items() if k != "reward_terms"},
        }

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .preview import topdown_image

        return topdown_image(self.hm, np.array(self.path)[:, :2], self.goal, self.state_rover)

    # --------------------------------------------------------------- cleanup
    def _teardown_physics(self) -> None:
        if self._client is not None:
            from . import world

            try:
                world.p.disconnect(physicsClientId=self._client)
            except Exception:  # noqa: BLE001 - already gone
                pass
            self._client = None

    def close(self) -> None:
        self._teardown_physics()
        self._rover = None
        super().close()
