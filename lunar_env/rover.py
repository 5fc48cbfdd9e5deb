"""The rover: one interface, two dynamics modes (SPEC "The rover", "Fast mode").

* :class:`PhysicsRover` drives the Jackal-like URDF (``assets/rover/jackal_like.urdf``)
  on the PyBullet heightfield with skid-steer wheel velocity motors; z, pitch, roll
  and slip come from the contact dynamics.
* :class:`KinematicRover` integrates the paper's Eq. 2 and reads z, pitch and roll
  off the height map under the four wheels: no contact, no slip, ~20 µs a step.

Both take ``reset(x, y, yaw)`` and ``step(v, omega)`` and return a :class:`RoverState`
of plain numpy arrays and floats, so sensors, reward and viewer never see PyBullet.
:func:`rover_from_mode` picks one from ``EnvConfig.mode``.

Conventions (both modes):
    * body frame: x forward, y left, z up; the chassis origin is the URDF's base_link
      origin, on the axle plane midway between the wheels;
    * ``pitch_deg`` is nose-up positive (uphill positive, as Eq. 6 needs); it is the
      opposite sign of PyBullet's rpy pitch for an x-forward body;
    * ``roll_deg`` is left-side-up positive (a right-handed rotation about body x,
      the same sign as PyBullet's rpy roll);
    * wheels are always ordered front_left, front_right, rear_left, rear_right.

Swapping terrain (the env may draw a new map on reset): call ``set_heightmap(hm)`` on
either rover, then ``reset(x, y, yaw)``. The physics rover drives on a window of the
map that follows it (:class:`lunar_env.world.TerrainPatch`): a whole-map PyBullet
heightfield costs ~1 kB per cell and its memory cannot be freed; the window's data
are replaced in place when it re-centres or the map changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from typing import Protocol

import numpy as np

from . import world
from .config import EnvConfig, RoverConfig
from .geometry import quat_xyzw, wrap_angle
from .terrain import HeightMap
from .world import p, quiet_stdout

WHEEL_NAMES: tuple[str, ...] = ("front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel")
# (forward, left) signs of each wheel's axle in the body frame, in WHEEL_NAMES order.
_WHEEL_SIGNS: tuple[tuple[float, float], ...] = ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))

URDF_RESOURCE = ("rover", "jackal_like.urdf")  # under the ``assets`` package

# Bullet combines the friction of two touching bodies as their product
# (btManifoldResult::calculateCombinedFriction), so the wheels carry
# RoverConfig.friction and the ground 1.0: the wheel-ground coefficient is then
# exactly RoverConfig.friction.
GROUND_FRICTION = 1.0  # [-] lateral friction given to the terrain body

# Fewer than Bullet's default 50: faster, and no less accurate for skid-steer driving
# (measurements in docs/decisions.md).
SOLVER_ITERATIONS = 10  # [-] numSolverIterations set on the rover's client

SETTLE_TIME_S = 0.1  # [s] physics time simulated with braked wheels after a reset
DROP_CLEARANCE_M = 0.002  # [m] the rover is placed this far above the ground, then settles
SLIP_EPS = 0.05  # [m/s] ε in the slip-ratio denominator (SPEC "Measured slip"), see slip_ratio
SLIP_ANGLE_MIN_SPEED = 0.05  # [m/s] below this horizontal body speed, β is defined as 0


def urdf_path() -> str:
    """Filesystem path of the packaged rover URDF (works from an installed copy too)."""
    ref = resources.files("lunar_demo.assets").joinpath(*URDF_RESOURCE)
    if not ref.is_file():
        raise FileNotFoundError(
            f"rover URDF {'/'.join(URDF_RESOURCE)} is missing from the 'assets' package at {ref}; "
            "reinstall lunar-demo (package data assets/**) or restore assets/rover/jackal_like.urdf"
        )
    return str(ref)


# ------------------------------------------------------------------------ state
@dataclass
class RoverState:
    """Where the rover is and how it moves, after a reset or a control step.

    Plain numpy arrays and floats only, so the sensors, the reward and the viewer can
    read it without PyBullet.
    """

    position: np.ndarray  # (3,) [m] world position of the chassis origin (axle plane)
    rotation: np.ndarray  # (3, 3) R, body → world (columns: body x fwd, y left, z up)
    yaw: float  # [rad] heading of body x in the world xy plane, atan2(R10, R00)
    pitch_deg: float  # [deg] nose-up positive (uphill positive, Eq. 6)
    roll_deg: float  # [deg] left side up positive
    velocity_body: np.ndarray  # (3,) [m/s] chassis-origin linear velocity in the body frame
    angular_velocity_body: np.ndarray  # (3,) [rad/s] in the body frame (z = yaw rate on flat ground)
    wheel_speeds: np.ndarray  # (4,) [rad/s] wheel angular velocities, + rolls forward
    slip_measured: float  # [-] longitudinal slip ratio s in [0, 1], mean over the step's substeps
    slip_angle_measured_deg: float  # [deg] β = |atan2(v_y, v_x)|, mean over the step's substeps
    wheel_contacts: np.ndarray  # (4,) bool, wheel touches the ground
    wheel_points: np.ndarray  # (4, 3) [m] world contact points (or wheel bottoms when airborne)

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit body x axis in the world frame."""
        return self.rotation[:, 0]


def attitude_from_rotation(rot: np.ndarray) -> tuple[float, float, float]:
    """(yaw [rad], pitch [deg] nose-up positive, roll [deg] left-up positive) of R.

    Z-Y-X (yaw-pitch-roll) angles as PyBullet's, with the pitch sign flipped so that
    a nose-up (uphill) attitude is positive.
    """
    r20 = min(1.0, max(-1.0, float(rot[2, 0])))
    yaw = math.atan2(float(rot[1, 0]), float(rot[0, 0]))
    pitch = math.degrees(math.asin(r20))  # body x rises ⇒ R20 > 0 ⇒ nose up
    roll = math.degrees(math.atan2(float(rot[2, 1]), float(rot[2, 2])))
    return yaw, pitch, roll


def skid_steer_wheel_speeds(v: float, omega: float, cfg: RoverConfig) -> tuple[float, float]:
    """(ω_left, ω_right) [rad/s] for a body speed v [m/s] and yaw rate ω [rad/s].

    ω_L = (v − ω·b/2)/r, ω_R = (v + ω·b/2)/r with the *effective* track
    b = track_m · skid_track_factor: a skid-steer vehicle must scrub its wheels
    sideways to turn, so it needs a larger speed difference than a differential
    drive of the same track (Mandow et al. 2007, "Experimental kinematics for
    wheeled skid-steer mobile robots").
    """
    half_b = 0.5 * cfg.track_m * cfg.skid_track_factor
    r = cfg.wheel_radius_m
    return (v - omega * half_b) / r, (v + omega * half_b) / r


def slip_ratio(wheel_rim_speed: float, v_x: float, eps: float = SLIP_EPS) -> float:
    """Longitudinal slip s = (r·ω − v_x) / max(r·ω, v_x, ε), clipped to [0, 1] (SPEC).

    ε = :data:`SLIP_EPS` = 0.05 m/s, a tenth of the slowest Table 1 speed: it leaves
    slip at driving speeds untouched but keeps the ratio of two near-zero speeds
    (a start from rest, a turn in place) from reading as full slip. Skidding
    (v_x > r·ω, braking or sliding downhill) clips to 0.
    """
    s = (wheel_rim_speed - v_x) / max(wheel_rim_speed, v_x, eps)
    return 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)


def slip_angle_deg(v_x: float, v_y: float, v_min: float = SLIP_ANGLE_MIN_SPEED) -> float:
    """Slip angle β = |atan2(v_y, v_x)| [deg]; 0 when the body speed is below ``v_min``."""
    if v_x * v_x + v_y * v_y < v_min * v_min:
        return 0.0
    return abs(math.degrees(math.atan2(v_y, v_x)))


def _wheel_offsets(cfg: RoverConfig) -> np.ndarray:
    """(4, 3) [m] axle centres in the body frame."""
    hx, hy = 0.5 * cfg.wheelbase_m, 0.5 * cfg.track_m
    return np.array([[sx * hx, sy * hy, 0.0] for sx, sy in _WHEEL_SIGNS])


def height_at_point(hm: HeightMap, x: float, y: float) -> float:
    """``hm.height_at(x, y)`` for one point, in plain floats.

    The same clamped, two-triangles-per-cell surface as :meth:`HeightMap.height_at`
    (tests/test_rover.py checks they agree); numpy's per-call overhead made four
    vectorised samples cost ~20 µs, most of the kinematic mode's budget.
    """
    fx = (x - hm.origin[0]) / hm.cell
    fy = (y - hm.origin[1]) / hm.cell
    nx1, ny1 = hm.nx - 1, hm.ny - 1
    fx = 0.0 if fx < 0.0 else (float(nx1) if fx > nx1 else fx)
    fy = 0.0 if fy < 0.0 else (float(ny1) if fy > ny1 else fy)
    i0 = min(int(fx), nx1 - 1)
    j0 = min(int(fy), ny1 - 1)
    tx, ty = fx - i0, fy - j0
    row0, row1 = hm.heights[j0], hm.heights[j0 + 1]
    h10, h01 = float(row0[i0 + 1]), float(row1[i0])
    if tx + ty <= 1.0:
        h00 = float(row0[i0])
        return h00 + (h10 - h00) * tx + (h01 - h00) * ty
    h11 = float(row1[i0 + 1])
    return h11 + (h01 - h11) * (1.0 - tx) + (h10 - h11) * (1.0 - ty)


def terrain_pose(
    hm: HeightMap, x: float, y: float, yaw: float, cfg: RoverConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chassis pose resting on the height map at (x, y) with heading ``yaw``.

    The four wheel-ground heights are read off the map's surface under the axles and
    a plane is fitted to them by least squares. On the symmetric wheel rectangle the
    fit has a closed form: the slope along the body's heading is the front-minus-rear
    mean difference over the wheelbase, the cross slope the left-minus-right one over
    the track. The chassis origin sits one wheel radius above that plane along its
    normal, straight above (x, y), so the plan position stays Eq. 2's (x, y).

    Returns:
        (position (3,), R (3, 3) body → world, wheel contact points (4, 3)).
    """
    c, s = math.cos(yaw), math.sin(yaw)
    hx, hy = 0.5 * cfg.wheelbase_m, 0.5 * cfg.track_m
    # Axle xy of FL, FR, RL, RR: (x, y) + Rz(yaw) · (±hx, ±hy).
    h_fl = height_at_point(hm, x + c * hx - s * hy, y + s * hx + c * hy)
    h_fr = height_at_point(hm, x + c * hx + s * hy, y + s * hx - c * hy)
    h_rl = height_at_point(hm, x - c * hx - s * hy, y - s * hx + c * hy)
    h_rr = height_at_point(hm, x - c * hx + s * hy, y - s * hx - c * hy)
    z_mean = 0.25 * (h_fl + h_fr + h_rl + h_rr)
    s_fwd = ((h_fl + h_fr) - (h_rl + h_rr)) / (4.0 * hx)  # dz per metre along the heading
    s_left = ((h_fl + h_rl) - (h_fr + h_rr)) / (4.0 * hy)  # dz per metre to the left
    # Plane gradient in world axes, then its upward unit normal.
    gx = s_fwd * c - s_left * s
    gy = s_fwd * s + s_left * c
    inv = 1.0 / math.sqrt(gx * gx + gy * gy + 1.0)
    n = (-gx * inv, -gy * inv, inv)
    # Body x: the heading direction projected into the plane; body y = z × x.
    fx, fy, fz = c, s, s_fwd  # (c, s) · gradient = s_fwd, so this lies in the plane
    fn = 1.0 / math.sqrt(fx * fx + fy * fy + fz * fz)
    fx, fy, fz = fx * fn, fy * fn, fz * fn
    ly = (n[1] * fz - n[2] * fy, n[2] * fx - n[0] * fz, n[0] * fy - n[1] * fx)
    rot = np.array([[fx, ly[0], n[0]], [fy, ly[1], n[1]], [fz, ly[2], n[2]]])
    r = cfg.wheel_radius_m
    # The plane passes through z_mean at the wheel centroid, which is (x, y) itself;
    # a point r above it along n lies r / n_z above it vertically.
    pos = np.array([x, y, z_mean + r / n[2]])
    axles = pos + _wheel_offsets(cfg) @ rot.T
    points = axles - r * np.asarray(n)
    return pos, rot, points


# ------------------------------------------------------------------- interface
class Rover(Protocol):
    """What the env needs from a rover, whichever the dynamics mode."""

    cfg: RoverConfig
    control_dt: float

    def reset(self, x: float, y: float, yaw: float) -> RoverState: ...

    def step(self, v: float, omega: float) -> RoverState: ...

    def set_heightmap(self, hm: HeightMap) -> None: ...

    @property
    def state(self) -> RoverState: ...


# ------------------------------------------------------------------- kinematic
class KinematicRover:
    """Eq. 2 on the height map: the fast mode.

    The plan pose follows ẋ = v cos ψ, ẏ = v sin ψ, ψ̇ = ω (Eq. 2) with (v, ω) held
    for ``control_dt``; the exact solution for constant inputs (a circular arc) is
    used, which is what many small sub-steps converge to, at the cost of one. z,
    pitch and roll come from a plane fitted under the four wheels
    (:func:`terrain_pose`); the speed v is horizontal, as in Eq. 2.

    There is no wheel-ground slip in this mode: ``slip_measured`` and
    ``slip_angle_measured_deg`` are 0 (the physics mode measures them; the reward's
    Eq. 6 slip model works in both modes). All four wheels are reported in contact,
    at the fitted plane under their axles, and turning at the skid-steer speeds of
    :func:`skid_steer_wheel_speeds`.

    With ``rover_cfg.kinematic_ramp`` the forward speed ramps towards each command at
    ``max_accel_mps2`` within the step, as the physics mode's controller does, and the
    arc is driven at the step's mean speed.

    Args:
        hm: height map to drive on.
        rover_cfg: rover geometry.
        control_dt: [s] how long each (v, ω) is held.
    """

    def __init__(
        self, hm: HeightMap, rover_cfg: RoverConfig | None = None, control_dt: float = EnvConfig.control_dt
    ) -> None:
        if not control_dt > 0:
            raise ValueError(f"control_dt must be positive seconds, got {control_dt}")
        self.hm = hm
        self.cfg = rover_cfg if rover_cfg is not None else RoverConfig()
        self.control_dt = float(control_dt)
        self._x = self._y = self._yaw = 0.0
        self._v = 0.0  # [m/s] forward speed now (kinematic_ramp)
        self._state: RoverState | None = None
        self._contacts = np.ones(4, dtype=bool)

    def set_heightmap(self, hm: HeightMap) -> None:
        """Drive on ``hm`` from now on (call ``reset`` next)."""
        self.hm = hm

    @property
    def state(self) -> RoverState:
        if self._state is None:
            raise RuntimeError("call reset(x, y, yaw) before reading the rover state")
        return self._state

    def reset(self, x: float, y: float, yaw: float) -> RoverState:
        """Place the rover at (x, y) heading ``yaw`` [rad], at rest on the terrain."""
        self._x, self._y, self._yaw = float(x), float(y), wrap_angle(float(yaw))
        self._v = 0.0
        self._state = self._make_state(0.0, 0.0)
        return self._state

    def step(self, v: float, omega: float) -> RoverState:
        """Hold (v [m/s], ω [rad/s]) for ``control_dt`` and return the new state."""
        if self._state is None:
            raise RuntimeError("call reset(x, y, yaw) before step(v, omega)")
        v, omega, dt = float(v), float(omega), self.control_dt
        if self.cfg.kinematic_ramp:
            v0, a = self._v, float(self.cfg.max_accel_mps2)
            t_r = min(dt, abs(v - v0) / a) if a > 0 else 0.0
            dv = math.copysign(a * t_r, v - v0)
            dist = (v0 + 0.5 * dv) * t_r + (v0 + dv) * (dt - t_r)  # ramp, then hold
            self._v = v if t_r < dt else v0 + dv  # reached the command, or still ramping
            v = dist / dt  # the arc at the step's mean speed
        yaw0 = self._yaw
        dpsi = omega * dt
        if abs(dpsi) > 1e-9:
            # Exact arc of radius v/ω.
            k = v / omega
            self._x += k * (math.sin(yaw0 + dpsi) - math.sin(yaw0))
            self._y -= k * (math.cos(yaw0 + dpsi) - math.cos(yaw0))
        else:
            # Straight line; the midpoint heading keeps it second-order for tiny ω.
            mid = yaw0 + 0.5 * dpsi
            self._x += v * dt * math.cos(mid)
            self._y += v * dt * math.sin(mid)
        self._yaw = wrap_angle(yaw0 + dpsi)
        self._state = self._make_state(self._v if self.cfg.kinematic_ramp else v, omega)
        return self._state

    def _make_state(self, v: float, omega: float) -> RoverState:
        pos, rot, points = terrain_pose(self.hm, self._x, self._y, self._yaw, self.cfg)
        _, pitch, roll = attitude_from_rotation(rot)
        wl, wr = skid_steer_wheel_speeds(v, omega, self.cfg)
        # The world yaw rate ω seen in the body frame: R^T (0, 0, ω) = ω · (row 2 of R).
        return RoverState(
            position=pos,
            rotation=rot,
            yaw=self._yaw,
            pitch_deg=pitch,
            roll_deg=roll,
            velocity_body=np.array([v, 0.0, 0.0]),
            angular_velocity_body=omega * rot[2],
            wheel_speeds=np.array([wl, wr, wl, wr]),
            slip_measured=0.0,
            slip_angle_measured_deg=0.0,
            wheel_contacts=self._contacts.copy(),
            wheel_points=points,
        )


# --------------------------------------------------------------------- physics
class PhysicsRover:
    """The Jackal-like URDF on the PyBullet heightfield, skid-steered by wheel motors.

    Each ``step(v, ω)`` runs ``control_dt / physics_dt`` physics substeps with the
    left and right wheel velocity motors (VELOCITY_CONTROL, torque-limited at
    ``wheel_max_force_n``) at :func:`skid_steer_wheel_speeds`; the forward-speed part
    ramps at ``max_accel_mps2``, the turn part follows ω at once. After every substep
    the body-frame velocity of the chassis origin and the mean wheel speed give a
    slip ratio and a slip angle (SPEC "Measured slip"); the state reports their mean
    over the substeps, i.e. the time average over the 0.2 s the action was held.

    The URDF fixes the geometry and mass (``RoverConfig``'s length, width, height,
    mass, wheel radius, wheelbase and track describe it and are not applied);
    ``friction``, ``wheel_max_force_n``, ``skid_track_factor`` and ``max_accel_mps2``
    are applied at run time, so they are what-if settings.

    The rover treats its client as its own world (one env, one client): it creates
    the terrain body from ``hm`` unless an existing one is passed as
    ``terrain_body``, and :meth:`replace_terrain` rebuilds the whole client. The
    ground gets friction :data:`GROUND_FRICTION` and the wheels
    ``rover_cfg.friction``, so the wheel-ground coefficient is ``rover_cfg.friction``
    (Bullet multiplies the two). The rover also sets the client's time step to
    ``physics_dt``, its solver iterations to ``solver_iterations`` and its friction
    model to Bullet's pyramid approximation (see ``_build``).

    Timing (one core, physics_dt = 1/120, 10 iterations): ~1.8 ms per control step,
    slip measurement and the returned state included; 1/240 costs ~3.4 ms, and
    1/60 (~0.9 ms) jitters (pitch σ 0.2-2°, wheels losing contact on flat ground)
    and turns ~35 % slower at v = 1 m/s.

    Args:
        client: PyBullet client id from :func:`lunar_env.world.connect`.
        hm: height map of the terrain.
        rover_cfg: rover geometry, mass, friction, motor limits.
        physics_dt: [s] PyBullet step; ``control_dt`` must be a whole number of them.
        control_dt: [s] how long each (v, ω) is held.
        terrain_body: an existing heightfield body built from ``hm``; None creates one.
        solver_iterations: Bullet's numSolverIterations for this client.
    """

    def __init__(
        self,
        client: int,
        hm: HeightMap,
        rover_cfg: RoverConfig | None = None,
        physics_dt: float = EnvConfig.physics_dt,
        control_dt: float = EnvConfig.control_dt,
        terrain_body: int | None = None,
        solver_iterations: int = SOLVER_ITERATIONS,
    ) -> None:
        n = control_dt / physics_dt
        if not (physics_dt > 0 and control_dt > 0) or abs(n - round(n)) > 1e-6 * n or round(n) < 1:
            raise ValueError(
                f"control_dt ({control_dt} s) must be a whole number of physics_dt ({physics_dt} s) steps; "
                "use e.g. physics_dt = 1/60, 1/120 or 1/240 with control_dt = 0.2"
            )
        self.client = int(client)
        self.hm = hm
        self.cfg = rover_cfg if rover_cfg is not None else RoverConfig()
        self.physics_dt = float(physics_dt)
        self.control_dt = float(control_dt)
        self.substeps = int(round(n))
        self.solver_iterations = int(solver_iterations)
        self._state: RoverState | None = None
        self._v_cmd = 0.0  # [m/s] ramped forward-speed command now applied to the motors
        self._omega_cmd = 0.0  # [rad/s] turn command now applied
        self._build(terrain_body)

    def _build(self, terrain_body: int | None) -> None:
        """Configure the client, load the rover and create (or adopt) the terrain body."""
        cid = self.client
        p.setTimeStep(self.physics_dt, physicsClientId=cid)
        # Pyramid (box) friction instead of Bullet's implicit cone: with the cone the
        # skid-steer yaw rate is strongly non-linear in the commanded ω (ω = 0.5 rad/s
        # turned at 0.1 rad/s, ω = 1 at 0.45); with the pyramid it is close to linear,
        # so one effective track fits every Table 1 action, and it is cheaper.
        p.setPhysicsEngineParameter(
            numSolverIterations=self.solver_iterations, enableConeFriction=0, physicsClientId=cid
        )
        flags = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER  # the file's inertias; round wheels
        with quiet_stdout():
            self.body = p.loadURDF(urdf_path(), [0.0, 0.0, 1.0], flags=flags, physicsClientId=cid)
        names = {
            p.getJointInfo(self.body, j, physicsClientId=cid)[12].decode(): j
            for j in range(p.getNumJoints(self.body, physicsClientId=cid))
        }
        missing = [w for w in WHEEL_NAMES if w not in names]
        if missing:
            raise ValueError(f"rover URDF {urdf_path()} lacks wheel links {missing}; expected {list(WHEEL_NAMES)}")
        self.wheel_joints: list[int] = [names[w] for w in WHEEL_NAMES]
        self._link_to_wheel = {j: k for k, j in enumerate(self.wheel_joints)}
        # PyBullet's base pose is that of the base's centre of mass, not the link origin.
        self._com_offset = np.array(p.getDynamicsInfo(self.body, -1, physicsClientId=cid)[3])
        # No artificial air drag on the Moon: PyBullet's default 0.04 damping would slow the rover.
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
        for j in self.wheel_joints:
            p.changeDynamics(self.body, j, lateralFriction=self.cfg.friction, physicsClientId=cid)
        # Axle centres in the base_link frame, from the URDF itself (joint frames are
        # given relative to the base's centre of mass).
        self._wheel_offsets = np.array(
            [p.getJointInfo(self.body, j, physicsClientId=cid)[14] for j in self.wheel_joints]
        ) + self._com_offset
        if terrain_body is None:
            # A window of the map that follows the rover (see world.TerrainPatch): a
            # whole-map heightfield costs ~1 kB per cell in PyBullet.
            self.patch: world.TerrainPatch | None = world.TerrainPatch(cid, self.hm, friction=GROUND_FRICTION)
            self.terrain_body = self.patch.body
        else:
            self.patch = None
            self.terrain_body = int(terrain_body)
            p.changeDynamics(self.terrain_body, -1, lateralFriction=GROUND_FRICTION, physicsClientId=cid)
        self._state = None
        self._v_cmd = self._omega_cmd = 0.0

    # ----------------------------------------------------------------- terrain
    def replace_terrain(self, hm: HeightMap) -> int:
        """Drive on ``hm`` from now on; returns the terrain body. Call ``reset`` next.

        With the rover's own terrain window (the default), the window's data are
        replaced in place: no new PyBullet memory, a millisecond. When the window's
        grid changes (another cell size) or an external terrain body was adopted, the
        client is rebuilt with ``p.resetSimulation``: Bullet refuses to free a
        heightfield's collision shape ("it is used") even after its body is removed,
        which leaked ~370 MB per swap of an 801 × 801 whole-map field.
        """
        self.hm = hm
        if self.patch is not None and self.patch.same_grid(hm):
            self.patch.set_heightmap(hm)
            self.terrain_body = self.patch.body
            self._state = None
            return self.terrain_body
        cid = self.client
        gravity = p.getPhysicsEngineParameters(physicsClientId=cid)["gravityAccelerationZ"]
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, gravity, physicsClientId=cid)
        self._build(None)
        return self.terrain_body

    def set_heightmap(self, hm: HeightMap) -> None:
        """Common-interface name for :meth:`replace_terrain`."""
        self.replace_terrain(hm)

    # ------------------------------------------------------------------- state
    @property
    def state(self) -> RoverState:
        if self._state is None:
            raise RuntimeError("call reset(x, y, yaw) before reading the rover state")
        return self._state

    def reset(self, x: float, y: float, yaw: float) -> RoverState:
        """Place the rover at (x, y) heading ``yaw`` [rad] on the terrain and let it settle.

        The pose comes from the height map under the wheels (:func:`terrain_pose`),
        lifted by :data:`DROP_CLEARANCE_M`; the wheels are then braked (velocity
        target 0) for :data:`SETTLE_TIME_S` of physics so the contacts load up.
        """
        cid, body = self.client, self.body
        if self.patch is not None:
            self.patch.center_on(float(x), float(y))
        pos, rot, _ = terrain_pose(self.hm, float(x), float(y), float(yaw), self.cfg)
        com = pos + rot @ self._com_offset + DROP_CLEARANCE_M * rot[:, 2]
        p.resetBasePositionAndOrientation(body, com.tolist(), quat_xyzw(rot), physicsClientId=cid)
        p.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)
        for j in self.wheel_joints:
            p.resetJointState(body, j, 0.0, 0.0, physicsClientId=cid)
        self._v_cmd = self._omega_cmd = 0.0
        self._drive(0.0, 0.0)
        for _ in range(max(1, int(round(SETTLE_TIME_S / self.physics_dt)))):
            p.stepSimulation(physicsClientId=cid)
        self._state = self._read_state(0.0, 0.0)
        return self._state

    def step(self, v: float, omega: float) -> RoverState:
        """Hold (v [m/s], ω [rad/s]) for ``control_dt`` and return the new state.

        The forward speed command ramps towards ``v`` at ``max_accel_mps2`` (so a
        start does not spin the wheels or lift the nose); the turn command ω is
        applied at once.
        """
        if self._state is None:
            raise RuntimeError("call reset(x, y, yaw) before step(v, omega)")
        cid, body, joints = self.client, self.body, self.wheel_joints
        if self.patch is not None:  # keep the terrain window under the rover
            self.patch.ensure(float(self._state.position[0]), float(self._state.position[1]))
        v, omega = float(v), float(omega)
        dv_max = self.cfg.max_accel_mps2 * self.physics_dt
        r = self.cfg.wheel_radius_m
        ox, oy, oz = (float(c) for c in self._com_offset)
        slip_sum = beta_sum = 0.0
        get_pose, get_vel, get_joints = p.getBasePositionAndOrientation, p.getBaseVelocity, p.getJointStates
        for _ in range(self.substeps):
            if self._v_cmd != v or self._omega_cmd != omega:  # motors are re-targeted only when needed
                dv = v - self._v_cmd
                self._v_cmd = v if abs(dv) <= dv_max else self._v_cmd + math.copysign(dv_max, dv)
                self._omega_cmd = omega
                self._drive(self._v_cmd, omega)
            p.stepSimulation(physicsClientId=cid)
            # Plain-float arithmetic: numpy's per-call overhead would dominate here.
            _, q = get_pose(body, physicsClientId=cid)
            lin, ang = get_vel(body, physicsClientId=cid)
            m = p.getMatrixFromQuaternion(q)
            # Velocity of the chassis origin: v_com + ω × (origin − com), origin − com = −R·c.
            cx = -(m[0] * ox + m[1] * oy + m[2] * oz)
            cy = -(m[3] * ox + m[4] * oy + m[5] * oz)
            cz = -(m[6] * ox + m[7] * oy + m[8] * oz)
            vx = lin[0] + ang[1] * cz - ang[2] * cy
            vy = lin[1] + ang[2] * cx - ang[0] * cz
            vz = lin[2] + ang[0] * cy - ang[1] * cx
            v_fwd = m[0] * vx + m[3] * vy + m[6] * vz  # R^T v: body x
            v_lat = m[1] * vx + m[4] * vy + m[7] * vz  # body y
            js = get_joints(body, joints, physicsClientId=cid)
            rim = 0.25 * r * (js[0][1] + js[1][1] + js[2][1] + js[3][1])
            slip_sum += slip_ratio(rim, v_fwd)
            beta_sum += slip_angle_deg(v_fwd, v_lat)
        n = self.substeps
        self._state = self._read_state(slip_sum / n, beta_sum / n)
        return self._state

    # ---------------------------------------------------------------- internals
    def _drive(self, v: float, omega: float) -> None:
        wl, wr = skid_steer_wheel_speeds(v, omega, self.cfg)
        f = self.cfg.wheel_max_force_n
        p.setJointMotorControlArray(
            self.body,
            self.wheel_joints,
            p.VELOCITY_CONTROL,
            targetVelocities=[wl, wr, wl, wr],
            forces=[f, f, f, f],
            physicsClientId=self.client,
        )

    def _read_state(self, slip: float, beta: float) -> RoverState:
        cid, body = self.client, self.body
        com, q = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
        rot = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
        arm = rot @ self._com_offset  # com − origin, world frame
        pos = np.asarray(com) - arm
        w = np.asarray(ang)
        v_origin = np.asarray(lin) - np.cross(w, arm)
        yaw, pitch, roll = attitude_from_rotation(rot)
        js = p.getJointStates(body, self.wheel_joints, physicsClientId=cid)
        wheel_speeds = np.array([s[1] for s in js])

        # Wheel bottoms (for airborne wheels): the point of each wheel's rim lowest in the
        # world, i.e. −z projected onto the wheel plane (normal to the axle), times r.
        axle = rot[:, 1]
        down = np.array([0.0, 0.0, -1.0]) + axle[2] * axle
        norm = float(np.linalg.norm(down))
        down = down / norm if norm > 1e-9 else -rot[:, 2]
        centres = pos + self._wheel_offsets @ rot.T
        points = centres + self.cfg.wheel_radius_m * down
        contacts = np.zeros(4, dtype=bool)
        sums = np.zeros((4, 3))
        counts = np.zeros(4)
        for c in p.getContactPoints(bodyA=body, bodyB=self.terrain_body, physicsClientId=cid):
            k = self._link_to_wheel.get(c[3])
            if k is not None:
                contacts[k] = True
                sums[k] += c[6]  # positionOnB: the point on the ground
                counts[k] += 1
        points[contacts] = sums[contacts] / counts[contacts, None]
        return RoverState(
            position=pos,
            rotation=rot,
            yaw=yaw,
            pitch_deg=pitch,
            roll_deg=roll,
            velocity_body=rot.T @ v_origin,
            angular_velocity_body=rot.T @ w,
            wheel_speeds=wheel_speeds,
            slip_measured=float(slip),
            slip_angle_measured_deg=float(beta),
            wheel_contacts=contacts,
            wheel_points=points,
        )


# --------------------------------------------------------------------- factory
def rover_from_mode(
    mode: str,
    client: int | None,
    hm: HeightMap,
    rover_cfg: RoverConfig | None = None,
    physics_dt: float = EnvConfig.physics_dt,
    control_dt: float = EnvConfig.control_dt,
) -> PhysicsRover | KinematicRover:
    """The rover for ``EnvConfig.mode``: "physics" (PyBullet) or "kinematic" (Eq. 2).

    ``client`` is needed only in physics mode (the kinematic rover ignores it).
    """
    if mode == "physics":
        if client is None:
            raise ValueError("physics mode needs a PyBullet client: pass world.connect(gravity, physics_dt)")
        return PhysicsRover(client, hm, rover_cfg, physics_dt, control_dt)
    if mode == "kinematic":
        return KinematicRover(hm, rover_cfg, control_dt)
    raise ValueError(f"unknown rover mode {mode!r}; use 'physics' or 'kinematic'")
