"""Rover: URDF against RoverConfig, golden kinematics, attitude on slopes, slip, isolation.

Physics-mode tolerances, and why:

* Speed from rest: the physics rover ramps its speed command at ``max_accel_mps2``
  (1 m/s², below the traction limit μ·g ≈ 1.3 m/s² on the Moon), so after T seconds
  at v it has covered v·T − v²/(2a), not v·T; the kinematic mode (Eq. 2) is at v at
  once. Golden distances are checked on the ramp from rest (within 5 %) and at
  steady speed (within 10 %, the brief's figure; measured within 1 %).
* Yaw rate: skid-steer turning relies on wheels scrubbing sideways, and one effective
  track (``skid_track_factor``) fits all four Table 1 turning actions to within
  ~12 % (measured: 0.97, 1.08, 0.44, 0.51 rad/s for ω = 1, 1, 0.5, 0.5 at v = 1, 0.5,
  1, 0.5), so 15 % is asserted.
* Physics against kinematic over a 20-step drive: position within
  v²/(2a) = 0.5 m (the start-up lag above, which never closes) plus 10 % of the
  distance travelled (the yaw-rate calibration error acting along the arcs; measured
  worst case 0.61 m on 3.5 m), heading within 15° (measured ≤ 6.5°).
* Pitch and roll on a plane: contact puts the rigid chassis exactly on the plane,
  measured within 0.1°; 1.5° is asserted.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from lunar_env import rover, terrain, world
from lunar_env.config import EnvConfig, RoverConfig
from lunar_env.rover import KinematicRover, PhysicsRover, rover_from_mode
from lunar_env.world import p

CFG = RoverConfig()
DT = EnvConfig().physics_dt
CONTROL_DT = EnvConfig().control_dt


def plane(slope_deg: float, size_m: float = 30.0) -> terrain.HeightMap:
    """A plane rising along +x at ``slope_deg``."""
    k = math.tan(math.radians(slope_deg))
    return terrain.from_function(size_m, 0.25, lambda x, y: k * x)


FLAT = terrain.flat(30.0, 0.25)


@pytest.fixture
def client():
    cid = world.connect(EnvConfig().gravity, DT)
    yield cid
    p.disconnect(physicsClientId=cid)


def drive(r, actions):
    return [r.step(v, w) for v, w in actions]


def wrap_deg(a: float) -> float:
    return (math.degrees(a) + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------- URDF
def _urdf() -> ET.Element:
    return ET.parse(rover.urdf_path()).getroot()


def test_urdf_is_packaged_under_assets():
    path = Path(rover.urdf_path())
    assert path.is_file()
    assert path.parent.name == "rover" and path.parent.parent.name == "assets"


def test_urdf_links_and_joints():
    root = _urdf()
    links = {link.get("name") for link in root.iter("link")}
    assert links == {"base_link", *rover.WHEEL_NAMES}
    joints = {j.get("name"): j for j in root.iter("joint")}
    for w in rover.WHEEL_NAMES:
        j = joints[f"{w}_joint"]
        assert j.get("type") == "continuous"
        assert j.find("parent").get("link") == "base_link"
        assert j.find("child").get("link") == w
        assert [float(v) for v in j.find("axis").get("xyz").split()] == [0.0, 1.0, 0.0]


def test_urdf_matches_rover_config():
    root = _urdf()
    mass = sum(float(link.find("inertial/mass").get("value")) for link in root.iter("link"))
    assert mass == pytest.approx(CFG.mass_kg, abs=1e-9)

    joints = {j.get("name"): [float(v) for v in j.find("origin").get("xyz").split()] for j in root.iter("joint")}
    fl, fr, rl = (joints[f"{w}_joint"] for w in ("front_left_wheel", "front_right_wheel", "rear_left_wheel"))
    assert fl[0] - rl[0] == pytest.approx(CFG.wheelbase_m, abs=1e-9)
    assert fl[1] - fr[1] == pytest.approx(CFG.track_m, abs=1e-9)
    assert all(abs(xyz[2]) < 1e-12 for xyz in joints.values())  # base_link origin on the axle plane

    # Overall box of every collision and visual geometry, in the base_link frame.
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for link in root.iter("link"):
        name = link.get("name")
        offset = np.zeros(3) if name == "base_link" else np.array(joints[f"{name}_joint"])
        for geo in list(link.iter("collision")) + list(link.iter("visual")):
            centre = offset + np.array([float(v) for v in geo.find("origin").get("xyz").split()])
            box, cyl = geo.find("geometry/box"), geo.find("geometry/cylinder")
            if box is not None:
                half = 0.5 * np.array([float(v) for v in box.get("size").split()])
            else:
                radius, length = float(cyl.get("radius")), float(cyl.get("length"))
                assert radius == pytest.approx(CFG.wheel_radius_m, abs=1e-12)
                assert length == pytest.approx(CFG.wheel_width_m, abs=1e-12)
                half = np.array([radius, 0.5 * length, radius])  # axis turned onto y
            lo, hi = np.minimum(lo, centre - half), np.maximum(hi, centre + half)
    size = hi - lo
    assert size[0] == pytest.approx(CFG.length_m, abs=1e-6)
    assert size[1] == pytest.approx(CFG.width_m, abs=1e-6)
    assert size[2] == pytest.approx(CFG.height_m, abs=1e-6)
    assert lo[2] == pytest.approx(-CFG.wheel_radius_m, abs=1e-9)  # wheel bottoms are the lowest point


def test_urdf_loads_with_its_mass_and_inertia(client):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    links = [-1] + r.wheel_joints
    total = sum(p.getDynamicsInfo(r.body, k, physicsClientId=client)[0] for k in links)
    assert total == pytest.approx(CFG.mass_kg)
    inertia = p.getDynamicsInfo(r.body, -1, physicsClientId=client)[2]
    assert inertia == pytest.approx((0.1530, 0.3656, 0.4376))  # the file's, not Bullet's recomputed one
    # Wheel-ground friction is the wheels' times the ground's (Bullet's product rule).
    mu_wheel = p.getDynamicsInfo(r.body, r.wheel_joints[0], physicsClientId=client)[1]
    mu_ground = p.getDynamicsInfo(r.terrain_body, -1, physicsClientId=client)[1]
    assert mu_wheel * mu_ground == pytest.approx(CFG.friction)


# --------------------------------------------------------------- pure helpers
def test_height_at_point_is_the_height_map_surface():
    hm = terrain.from_function(20.0, 0.5, lambda x, y: 0.3 * np.sin(x) * np.cos(1.7 * y) + 0.05 * x)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-12.0, 12.0, size=(2000, 2))  # some outside the map: clamped
    expected = hm.height_at(pts[:, 0], pts[:, 1])
    got = [rover.height_at_point(hm, x, y) for x, y in pts]
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_slip_helpers():
    assert rover.slip_ratio(1.0, 1.0) == 0.0
    assert rover.slip_ratio(1.0, 0.8) == pytest.approx(0.2)
    assert rover.slip_ratio(1.0, 1.2) == 0.0  # skidding clips to 0
    assert rover.slip_ratio(1.0, -0.5) == 1.0
    assert rover.slip_ratio(0.001, 0.0) < 0.05  # near-zero speeds are not "full slip"
    assert rover.slip_angle_deg(1.0, 0.0) == 0.0
    assert rover.slip_angle_deg(1.0, 1.0) == pytest.approx(45.0)
    assert rover.slip_angle_deg(1.0, -1.0) == pytest.approx(45.0)
    assert rover.slip_angle_deg(0.01, 0.01) == 0.0  # standing still


def test_skid_steer_wheel_speeds():
    wl, wr = rover.skid_steer_wheel_speeds(1.0, 0.0, CFG)
    assert wl == wr == pytest.approx(1.0 / CFG.wheel_radius_m)
    wl, wr = rover.skid_steer_wheel_speeds(0.5, 1.0, CFG)
    b = CFG.track_m * CFG.skid_track_factor
    assert (wr - wl) * CFG.wheel_radius_m == pytest.approx(b)
    assert wr > wl  # turning left speeds up the right side


# ------------------------------------------------------------ kinematic mode
def test_kinematic_golden_straight():
    k = KinematicRover(FLAT, CFG, CONTROL_DT)
    k.reset(0.0, 0.0, 0.0)
    s = drive(k, [(1.0, 0.0)] * 10)[-1]
    np.testing.assert_allclose(s.position, [2.0, 0.0, CFG.wheel_radius_m], atol=1e-6)
    assert s.yaw == pytest.approx(0.0, abs=1e-12)
    assert s.pitch_deg == pytest.approx(0.0, abs=1e-9) and s.roll_deg == pytest.approx(0.0, abs=1e-9)
    k.reset(1.0, -2.0, math.pi / 2)
    s = drive(k, [(0.5, 0.0)] * 10)[-1]
    np.testing.assert_allclose(s.position[:2], [1.0, -1.0], atol=1e-6)


def test_kinematic_golden_arc_turns_left():
    k = KinematicRover(FLAT, CFG, CONTROL_DT)
    k.reset(0.0, 0.0, 0.0)
    yaws = [s.yaw for s in drive(k, [(1.0, 1.0)] * 10)]
    assert all(b > a for a, b in zip(yaws, yaws[1:]))
    # Exact solution of Eq. 2 for constant (v, ω) = (1, 1) over 2 s: the unit circle.
    np.testing.assert_allclose(k.state.position[:2], [math.sin(2.0), 1.0 - math.cos(2.0)], atol=1e-9)
    assert k.state.yaw == pytest.approx(2.0, abs=1e-12)


def test_kinematic_state_has_no_slip_and_full_contact():
    k = KinematicRover(plane(10.0), CFG, CONTROL_DT)
    k.reset(0.0, 0.0, 0.3)
    s = k.step(1.0, -0.5)
    assert s.slip_measured == 0.0 and s.slip_angle_measured_deg == 0.0
    assert s.wheel_contacts.all()
    np.testing.assert_allclose(s.velocity_body, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(s.rotation @ s.angular_velocity_body, [0.0, 0.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(s.rotation.T @ s.rotation, np.eye(3), atol=1e-12)
    # Wheel points lie on the plane, one wheel radius below the axles along the normal.
    hm = k.hm
    ground = hm.height_at(s.wheel_points[:, 0], s.wheel_points[:, 1])
    np.testing.assert_allclose(s.wheel_points[:, 2], ground, atol=1e-4)


@pytest.mark.parametrize("slope", [5.0, 10.0])
def test_kinematic_attitude_on_a_slope(slope):
    hm = plane(slope)
    k = KinematicRover(hm, CFG, CONTROL_DT)
    up = k.reset(0.0, 0.0, 0.0)
    assert up.pitch_deg == pytest.approx(slope, abs=1e-3)  # nose-up positive
    assert up.roll_deg == pytest.approx(0.0, abs=1e-3)
    # The chassis origin is one wheel radius above the plane along its normal.
    assert up.position[2] == pytest.approx(CFG.wheel_radius_m / math.cos(math.radians(slope)), abs=1e-5)
    down = k.reset(0.0, 0.0, math.pi)
    assert down.pitch_deg == pytest.approx(-slope, abs=1e-3)
    across = k.reset(0.0, 0.0, math.pi / 2)  # heading +y: the left side (−x) is downhill
    assert across.roll_deg == pytest.approx(-slope, abs=1e-3)
    assert across.pitch_deg == pytest.approx(0.0, abs=1e-3)
    assert k.reset(0.0, 0.0, -math.pi / 2).roll_deg == pytest.approx(slope, abs=1e-3)
    s = drive(k, [(1.0, 0.0)] * 5)[-1]  # driving keeps the attitude
    assert s.roll_deg == pytest.approx(slope, abs=1e-3)


def test_kinematic_set_heightmap():
    k = KinematicRover(FLAT, CFG, CONTROL_DT)
    k.reset(0.0, 0.0, 0.0)
    k.set_heightmap(plane(10.0))
    assert k.reset(0.0, 0.0, 0.0).pitch_deg == pytest.approx(10.0, abs=1e-3)


# -------------------------------------------------------------- physics mode
def test_physics_reset_rests_on_the_ground(client):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    s = r.reset(1.0, 2.0, 0.5)
    np.testing.assert_allclose(s.position, [1.0, 2.0, CFG.wheel_radius_m], atol=3e-3)
    assert wrap_deg(s.yaw - 0.5) == pytest.approx(0.0, abs=0.2)
    assert s.wheel_contacts.all()
    np.testing.assert_allclose(s.wheel_points[:, 2], 0.0, atol=3e-3)
    assert np.linalg.norm(s.velocity_body) < 0.02
    assert s.slip_measured == 0.0


def test_physics_golden_straight(client):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    a = CFG.max_accel_mps2
    for v in (1.0, 0.5):
        s0 = r.reset(0.0, 0.0, 0.0)
        ramp = drive(r, [(v, 0.0)] * 10)
        expected = v * 2.0 - v * v / (2.0 * a)  # ramp at a, then v
        assert ramp[-1].position[0] - s0.position[0] == pytest.approx(expected, rel=0.05)
        steady = drive(r, [(v, 0.0)] * 10)  # now at speed: the golden 2 s → 2 v metres
        assert steady[-1].position[0] - ramp[-1].position[0] == pytest.approx(2.0 * v, rel=0.10)
        assert abs(steady[-1].position[1]) < 0.05
        assert abs(wrap_deg(steady[-1].yaw)) < 2.0
        assert steady[-1].velocity_body[0] == pytest.approx(v, rel=0.05)


@pytest.mark.parametrize("v, omega", [(1.0, 1.0), (0.5, 1.0), (1.0, 0.5), (0.5, 0.5), (1.0, -1.0)])
def test_physics_turn_rate_and_speed(client, v, omega):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    r.reset(0.0, 0.0, 0.0)
    states = drive(r, [(v, omega)] * 15)
    a, b = states[4], states[-1]  # after the 1 s speed ramp
    seconds = 10 * CONTROL_DT
    yaw_rate = math.radians(wrap_deg(b.yaw - a.yaw)) / seconds
    path = sum(np.linalg.norm(s1.position[:2] - s0.position[:2]) for s0, s1 in zip(states[4:], states[5:]))
    assert yaw_rate == pytest.approx(omega, rel=0.15)  # ω > 0 turns left (yaw increases)
    assert path / seconds == pytest.approx(v, rel=0.10)


@pytest.mark.parametrize("slope", [10.0])
def test_physics_attitude_on_a_slope(client, slope):
    r = PhysicsRover(client, plane(slope), CFG, DT, CONTROL_DT)
    up = r.reset(0.0, 0.0, 0.0)
    assert up.pitch_deg == pytest.approx(slope, abs=1.5)  # uphill positive
    # PyBullet's own rpy pitch has the opposite sign for an x-forward body.
    q = p.getBasePositionAndOrientation(r.body, physicsClientId=client)[1]
    assert math.degrees(p.getEulerFromQuaternion(q)[1]) == pytest.approx(-up.pitch_deg, abs=1e-6)
    s = drive(r, [(1.0, 0.0)] * 10)[-1]
    assert s.pitch_deg == pytest.approx(slope, abs=1.5)
    assert abs(s.roll_deg) < 1.5
    across = r.reset(0.0, 0.0, math.pi / 2)
    assert across.roll_deg == pytest.approx(-slope, abs=1.5)  # left (downhill) side down
    s = drive(r, [(1.0, 0.0)] * 10)[-1]
    assert abs(s.roll_deg) == pytest.approx(slope, abs=1.5)
    assert abs(s.pitch_deg) < 1.5
    down = r.reset(0.0, 0.0, math.pi)
    assert down.pitch_deg == pytest.approx(-slope, abs=1.5)


def test_physics_no_jitter_at_steady_speed(client):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    for hm in (FLAT, plane(10.0)):
        r.set_heightmap(hm)
        r.reset(0.0, 0.0, 0.0)
        steady = drive(r, [(1.0, 0.0)] * 15)[7:]
        assert np.std([s.pitch_deg for s in steady]) < 0.2  # measured ≤ 0.05° (0.2-2° at 1/60 s)
        assert np.std([s.roll_deg for s in steady]) < 0.2
        assert np.std([s.position[2] - hm.height_at(s.position[0], s.position[1]) for s in steady]) < 2e-3  # [m]
        assert all(s.wheel_contacts.all() for s in steady)


@pytest.mark.parametrize("slope", [0.0, 5.0])
def test_physics_agrees_with_kinematic(client, slope):
    hm = FLAT if slope == 0.0 else plane(slope)
    actions = [(1.0, 0.0)] * 5 + [(1.0, 0.5)] * 5 + [(0.5, 0.0)] * 5 + [(1.0, -0.5)] * 5
    phys = PhysicsRover(client, hm, CFG, DT, CONTROL_DT)
    kin = KinematicRover(hm, CFG, CONTROL_DT)
    for yaw0 in (0.0, 2.0):
        s_p, s_k = phys.reset(0.0, 0.0, yaw0), kin.reset(0.0, 0.0, yaw0)
        assert s_p.pitch_deg == pytest.approx(s_k.pitch_deg, abs=0.5)
        assert s_p.roll_deg == pytest.approx(s_k.roll_deg, abs=0.5)
        travelled = 0.0
        for v, w in actions:
            before = s_k.position
            s_p, s_k = phys.step(v, w), kin.step(v, w)
            travelled += float(np.linalg.norm(s_k.position[:2] - before[:2]))
        lag = CFG.v_max**2 / (2.0 * CFG.max_accel_mps2)  # the physics speed ramp's start-up lag
        assert np.linalg.norm(s_p.position[:2] - s_k.position[:2]) < lag + 0.10 * travelled
        assert abs(wrap_deg(s_p.yaw - s_k.yaw)) < 15.0
        assert s_p.pitch_deg == pytest.approx(s_k.pitch_deg, abs=1.5)
        assert s_p.roll_deg == pytest.approx(s_k.roll_deg, abs=1.5)


def test_physics_measured_slip_grows_uphill(client):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)

    def steady_slip(hm):
        r.set_heightmap(hm)
        r.reset(0.0, 0.0, 0.0)
        states = drive(r, [(1.0, 0.0)] * 12)[6:]
        return np.mean([s.slip_measured for s in states]), np.mean([s.slip_angle_measured_deg for s in states])

    flat_slip, flat_beta = steady_slip(FLAT)
    steep_slip, _ = steady_slip(plane(20.0))
    assert flat_slip < 0.1 and flat_beta < 1.0  # measured ≈ 0.002 and 0.1°
    assert steep_slip > flat_slip + 0.02  # measured ≈ 0.04 at 20°


def test_physics_turning_slips_sideways(client):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    r.reset(0.0, 0.0, 0.0)
    straight = drive(r, [(1.0, 0.0)] * 8)[-1].slip_angle_measured_deg
    turning = drive(r, [(0.5, 1.0)] * 5)[-1].slip_angle_measured_deg
    assert turning > straight + 1.0


def test_replace_terrain(client):
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    r.reset(0.0, 0.0, 0.0)
    bodies = p.getNumBodies(physicsClientId=client)
    new = r.replace_terrain(plane(10.0))
    assert p.getNumBodies(physicsClientId=client) == bodies  # the old one is gone (Bullet may reuse its id)
    assert new == r.terrain_body
    s = r.reset(0.0, 0.0, 0.0)
    assert s.pitch_deg == pytest.approx(10.0, abs=1.5)
    r.set_heightmap(FLAT)
    assert abs(r.reset(0.0, 0.0, 0.0).pitch_deg) < 0.5


def test_existing_terrain_body_is_used(client):
    body = world.create_terrain_body(client, FLAT)
    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT, terrain_body=body)
    assert r.terrain_body == body
    assert p.getDynamicsInfo(body, -1, physicsClientId=client)[1] == rover.GROUND_FRICTION
    assert r.reset(0.0, 0.0, 0.0).wheel_contacts.all()


def test_two_clients_do_not_interfere():
    actions = [(1.0, 0.5)] * 5 + [(0.5, -1.0)] * 5

    def solo():
        cid = world.connect(1.62, DT)
        r = PhysicsRover(cid, FLAT, CFG, DT, CONTROL_DT)
        r.reset(0.0, 0.0, 0.0)
        out = [r.step(*a).position.copy() for a in actions]
        p.disconnect(physicsClientId=cid)
        return np.array(out)

    alone = solo()
    ca, cb = world.connect(1.62, DT), world.connect(1.62, DT)
    try:
        ra = PhysicsRover(ca, FLAT, CFG, DT, CONTROL_DT)
        rb = PhysicsRover(cb, plane(10.0), CFG, DT, CONTROL_DT, solver_iterations=30)
        ra.reset(0.0, 0.0, 0.0)
        rb.reset(1.0, 1.0, 2.0)
        together = []
        for v, w in actions:
            rb.step(1.0, -1.0)
            together.append(ra.step(v, w).position.copy())
        assert rb.state.pitch_deg != pytest.approx(0.0, abs=1.0)  # b really is on its own slope
    finally:
        p.disconnect(physicsClientId=ca)
        p.disconnect(physicsClientId=cb)
    np.testing.assert_allclose(np.array(together), alone, atol=1e-9)


# ------------------------------------------------------------------- factory
def test_rover_from_mode(client):
    assert isinstance(rover_from_mode("kinematic", None, FLAT, CFG, DT, CONTROL_DT), KinematicRover)
    r = rover_from_mode("physics", client, FLAT, CFG, DT, CONTROL_DT)
    assert isinstance(r, PhysicsRover) and r.substeps == round(CONTROL_DT / DT)
    with pytest.raises(ValueError, match="'physics' or 'kinematic'"):
        rover_from_mode("dynamic", client, FLAT)
    with pytest.raises(ValueError, match="PyBullet client"):
        rover_from_mode("physics", None, FLAT)
    with pytest.raises(ValueError, match="whole number"):
        PhysicsRover(client, FLAT, CFG, physics_dt=0.07, control_dt=0.2)


def test_step_before_reset_says_what_to_do(client):
    for r in (KinematicRover(FLAT), PhysicsRover(client, FLAT)):
        with pytest.raises(RuntimeError, match="reset"):
            r.step(1.0, 0.0)


def test_physics_drives_across_terrain_window_recentres(client):
    # 30 m up a 5° plane crosses several re-centrings of the 24 m terrain window
    # (every 4 m); the ride must stay smooth: pitch steady, wheels on the ground.
    hm = plane(5.0, size_m=40.0)
    r = PhysicsRover(client, hm, CFG, DT, CONTROL_DT)
    r.reset(-15.0, 0.0, 0.0)
    states = drive(r, [(1.0, 0.0)] * 150)
    assert r.patch is not None and r.patch.rebuilds >= 4
    pitches = np.array([s.pitch_deg for s in states[10:]])
    assert np.abs(pitches - 5.0).max() < 1.5
    assert all(s.wheel_contacts.sum() >= 3 for s in states[10:])
    assert states[-1].position[0] > 12.0


def test_physics_terrain_swaps_keep_memory_flat(client):
    def rss_mb() -> float:
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) / 1024 for l in f if l.startswith("VmRSS:"))

    r = PhysicsRover(client, FLAT, CFG, DT, CONTROL_DT)
    r.replace_terrain(plane(3.0))
    before = rss_mb()
    for k in range(10):
        r.replace_terrain(plane(float(k)))
        r.reset(0.0, 0.0, 0.0)
    assert rss_mb() - before < 30


def test_kinematic_ramp_starts_and_stops_like_the_speed_controller():
    import dataclasses

    from lunar_env.config import RoverConfig
    from lunar_env.rover import KinematicRover
    from lunar_env.terrain import flat

    hm = flat(40.0, 0.25)
    eq2 = KinematicRover(hm, RoverConfig(), control_dt=0.2)
    ramp = KinematicRover(hm, dataclasses.replace(RoverConfig(), kinematic_ramp=True), control_dt=0.2)
    for r in (eq2, ramp):
        r.reset(0.0, 0.0, 0.0)
    xs = []
    for _ in range(10):  # 2 s at a 1 m/s command from rest, accel 1 m/s²
        xs.append((eq2.step(1.0, 0.0).position[0], ramp.step(1.0, 0.0).position[0]))
    assert xs[-1][0] == pytest.approx(2.0, abs=1e-6)
    # ramped: 0.5 m over the first second (½·a·t²), then 1 m/s: 1.5 m at 2 s
    assert xs[4][1] == pytest.approx(0.5, abs=1e-6) and xs[-1][1] == pytest.approx(1.5, abs=1e-6)
    assert ramp.state.velocity_body[0] == pytest.approx(1.0)
    # a stop from 1 m/s also takes a second and 0.5 m
    x0 = ramp.state.position[0]
    for _ in range(5):
        ramp.step(0.0, 0.0)
    assert ramp.state.position[0] - x0 == pytest.approx(0.5, abs=1e-6)
    assert ramp.state.velocity_body[0] == pytest.approx(0.0, abs=1e-9)
