"""Lidar and depth camera: hand-computed golden values, edge cases, and the fast
height-map tracer against PyBullet's ``rayTestBatch`` on rough terrain."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lunar_env import world
from lunar_env.config import DepthConfig, LidarConfig
from lunar_env.sensors import DepthCamera, Lidar, terrain_grid
from lunar_env.terrain import HeightMap, Provenance, flat


# ----------------------------------------------------------------------- helpers
def rotation(yaw: float = 0.0, pitch_down: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Body → world rotation Rz(yaw)·Ry(pitch)·Rx(roll) [rad]; positive pitch dips the nose."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch_down), math.sin(pitch_down)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def rough_map(size_m: float = 100.0, cell: float = 0.25, seed: int = 0) -> HeightMap:
    """Seeded test terrain: sines, bowl craters with raised rims, and Gaussian bumps."""
    rng = np.random.default_rng(seed)
    n = int(round(size_m / cell)) + 1
    xs = np.arange(n) * cell - size_m / 2
    x, y = np.meshgrid(xs, xs)
    z = np.zeros_like(x)
    for _ in range(6):
        k = rng.uniform(0.05, 1.5, 2)
        z += rng.uniform(0.02, 0.3) / (1 + np.hypot(*k)) * np.sin(k[0] * x + k[1] * y + rng.uniform(0, 2 * np.pi))
    for _ in range(int(size_m**2 / 500)):  # craters, 1-8 m radius
        cx, cy = rng.uniform(-size_m / 2, size_m / 2, 2)
        radius = rng.uniform(1.0, 8.0)
        r = np.hypot(x - cx, y - cy) / radius
        rim = 0.04 * radius * np.exp(-(((r - 1) / 0.3) ** 2))
        bowl = np.where(r < 1, -0.2 * radius * (1 - r**2) + 0.04 * radius, rim)
        z += np.where(r < 2.5, bowl, 0.0)
    for _ in range(int(size_m**2 / 200)):  # rock-like bumps, 0.15-0.8 m wide
        cx, cy = rng.uniform(-size_m / 2, size_m / 2, 2)
        s = rng.uniform(0.15, 0.8)
        z += rng.uniform(0.1, 0.6) * s / 0.8 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    return HeightMap(z.astype(np.float32), cell, (-size_m / 2, -size_m / 2), Provenance("test: rough_map", seed=seed))


def random_poses(hm: HeightMap, n: int, seed: int, margin: float = 5.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Random yaw, pitch/roll within ±10°, chassis 0.1 m above the terrain."""
    rng = np.random.default_rng(seed)
    xmin, xmax, ymin, ymax = hm.extent
    poses = []
    for _ in range(n):
        x = rng.uniform(xmin + margin, xmax - margin)
        y = rng.uniform(ymin + margin, ymax - margin)
        pitch, roll = np.radians(rng.uniform(-10.0, 10.0, 2))
        pos = np.array([x, y, float(hm.height_at(x, y)) + 0.1])
        poses.append((pos, rotation(rng.uniform(-math.pi, math.pi), pitch, roll)))
    return poses


@pytest.fixture
def bullet():
    """A DIRECT client; the test adds its terrain with world.create_terrain_body."""
    cid = world.connect()
    yield cid
    world.p.disconnect(physicsClientId=cid)


def compare(fast: np.ndarray, ref: np.ndarray, r_max: float) -> dict[str, float]:
    err = np.abs(fast.astype(np.float64) - ref.astype(np.float64))
    return {
        "median": float(np.median(err)),
        "within": float(np.mean(err <= np.maximum(0.05, 0.01 * ref))),
        "hit_agree": float(np.mean((fast < r_max) == (ref < r_max))),
        "hits": float(np.mean(ref < r_max)),
    }


def check_against_reference(hm: HeightMap, client: int, n_poses: int, seed: int) -> None:
    world.create_terrain_body(client, hm)
    lidar, cam = Lidar(LidarConfig(), hm), DepthCamera(DepthConfig(), hm)
    poses = random_poses(hm, n_poses, seed)
    for name, fast, ref, r_max in (
        ("lidar", lidar.scan, lambda p, R: lidar.scan_reference(client, p, R), lidar.cfg.range_max_m),
        ("depth", cam.frame, lambda p, R: cam.frame_reference(client, p, R), cam.cfg.range_max_m),
    ):
        a = np.concatenate([fast(p, R).ravel() for p, R in poses])
        b = np.concatenate([ref(p, R).ravel() for p, R in poses])
        stats = compare(a, b, r_max)
        # The terrain must be rough enough that both hits and misses are exercised.
        assert 0.05 < stats["hits"] < 0.999, (name, stats)
        assert stats["median"] <= 0.02, (name, stats)
        assert stats["within"] >= 0.99, (name, stats)
        assert stats["hit_agree"] >= 0.99, (name, stats)


# ------------------------------------------------------------------------- lidar
def test_beam_order_and_geometry():
    lidar = Lidar(LidarConfig(), flat(20.0, 0.25))
    assert lidar.angles.shape == (180,)
    assert math.isclose(math.degrees(lidar.angles[0]), -90.0)  # beam 0: right
    assert math.isclose(math.degrees(lidar.angles[-1]), 90.0)  # beam 179: left
    np.testing.assert_allclose(lidar.angles, -lidar.angles[::-1], atol=1e-12)  # mirror-symmetric
    np.testing.assert_allclose(lidar.directions_body[0], [0.0, -1.0, 0.0], atol=1e-12)
    # 180/179° steps: beams 89 and 90 straddle straight ahead.
    assert math.isclose(math.degrees(lidar.angles[90]), 90.0 / 179.0, rel_tol=1e-9)


def test_lidar_level_on_flat_map_misses_everywhere():
    hm = flat(60.0, 0.25, height=2.0)
    lidar = Lidar(LidarConfig(), hm)
    ranges = lidar.scan(np.array([0.0, 0.0, 2.1]), np.eye(3))
    assert ranges.dtype == np.float32 and ranges.shape == (180,)
    assert np.all(ranges == np.float32(20.0))


def test_lidar_pitched_down_hits_at_hand_computed_range():
    hm = flat(60.0, 0.25, height=1.0)
    cfg = LidarConfig()
    lidar = Lidar(cfg, hm)
    theta = math.radians(10.0)
    pos = np.array([0.3, -0.2, 1.1])
    R = rotation(pitch_down=theta)
    ranges = lidar.scan(pos, R)
    # Scan centre height above the ground, from the mount rotated by the pitch.
    h = pos[2] + cfg.mount_height_m * math.cos(theta) - cfg.mount_forward_m * math.sin(theta) - 1.0
    assert math.isclose(lidar.origin(pos, R)[2] - 1.0, h, abs_tol=1e-12)
    # Beam k falls at sin(θ)·cos(φ_k) per metre, so it meets the ground at h / (sin θ cos φ_k).
    expect = h / (math.sin(theta) * np.cos(lidar.angles))
    expect = np.where((np.cos(lidar.angles) > 1e-9) & (expect <= cfg.range_max_m), expect, cfg.range_max_m)
    np.testing.assert_allclose(ranges, expect, atol=1e-5)
    assert math.isclose(ranges[90], h / (math.sin(theta) * math.cos(lidar.angles[90])), abs_tol=1e-5)
    assert ranges[90] < cfg.range_max_m and ranges[0] == cfg.range_max_m
    # The viewer's endpoints of the hits lie on the ground.
    pts = lidar.endpoints(pos, R, ranges)
    hit = ranges < cfg.range_max_m
    np.testing.assert_allclose(pts[hit, 2], 1.0, atol=1e-5)


def test_lidar_sees_a_step_at_its_distance(bullet):
    # Heights 0 up to column i0, 1 m from column i0 + 1 on: Bullet's triangles make
    # the step a ramp across one cell, from x = x_step to x_step + cell.
    cell, i0 = 0.25, 200
    h = np.zeros((121, 241), np.float32)
    h[:, i0 + 1 :] = 1.0
    hm = HeightMap(h, cell, (-50.0, -15.0))
    x_step = -50.0 + i0 * cell  # = 0.0
    lidar = Lidar(LidarConfig(), hm)
    R = rotation(yaw=-lidar.angles[90])  # turn so that beam 90 points exactly along +x
    pos = np.array([-7.3, 0.1, 0.2])
    o = lidar.origin(pos, R)
    ranges = lidar.scan(pos, R)
    z = o[2]  # 0.5 m: the beam meets the ramp half-way up
    expect = x_step + cell * z / 1.0 - o[0]
    assert abs(ranges[90] - expect) < 1e-4
    world.create_terrain_body(bullet, hm)
    assert abs(lidar.scan_reference(bullet, pos, R)[90] - expect) < 1e-4


def test_lidar_rays_leaving_the_map_miss(bullet):
    hm = flat(20.0, 0.25)  # x, y in [-10, 10]
    world.create_terrain_body(bullet, hm)
    lidar = Lidar(LidarConfig(), hm)
    theta = math.radians(2.0)
    R = rotation(pitch_down=theta)
    pos = np.array([8.0, 0.0, 0.1])
    o = lidar.origin(pos, R)
    ranges = lidar.scan(pos, R)
    # Straight ahead the ground point lies ~11.6 m ahead, past the edge at x = 10.
    assert o[0] + o[2] / math.tan(theta) > 10.0
    assert ranges[90] == lidar.cfg.range_max_m
    np.testing.assert_array_equal(ranges, lidar.scan_reference(bullet, pos, R))


def test_rays_from_outside_the_map_are_traced_from_where_they_enter(bullet):
    hm = flat(20.0, 0.25, height=0.5)
    world.create_terrain_body(bullet, hm)
    lidar = Lidar(LidarConfig(), hm)
    theta = math.radians(5.0)
    R = rotation(pitch_down=theta)
    pos = np.array([-12.0, 0.0, 0.9])  # two metres off the map's left edge, facing in
    o = lidar.origin(pos, R)
    ranges = lidar.scan(pos, R)
    expect = (o[2] - 0.5) / (math.sin(theta) * math.cos(lidar.angles[90]))
    assert o[0] + expect * math.cos(theta) > -10.0  # the ground point is on the map
    assert abs(ranges[90] - expect) < 1e-5
    np.testing.assert_allclose(lidar.scan_reference(bullet, pos, R), ranges, atol=1e-4)
    # From below the map's level, a level ray enters the map under its surface and
    # returns where it enters.
    pos, R = np.array([-12.0, 0.0, 0.1]), np.eye(3)
    o, d = lidar.origin(pos, R), lidar.directions(R)[90]
    ranges = lidar.scan(pos, R)
    assert abs(ranges[90] - (-10.0 - o[0]) / d[0]) < 1e-6
    np.testing.assert_allclose(lidar.scan_reference(bullet, pos, R), ranges, atol=1e-4)


# ------------------------------------------------------------------ depth camera
def test_depth_centre_pixel_on_flat_ground():
    hm = flat(40.0, 0.25)
    cfg = DepthConfig(width=81, height=81)  # odd size: the centre pixel is on the axis
    cam = DepthCamera(cfg, hm)
    pos = np.array([0.0, 0.0, 0.1])
    depth = cam.frame(pos, np.eye(3))
    h = 0.1 + cfg.mount_height_m
    assert abs(depth[40, 40] - h / math.sin(math.radians(cfg.tilt_deg))) < 1e-5


def test_depth_image_on_flat_ground_matches_hand_computation():
    hm = flat(40.0, 0.25)
    cfg = DepthConfig()
    cam = DepthCamera(cfg, hm)
    depth = cam.frame(np.array([1.0, -2.0, 0.1]), np.eye(3))
    assert depth.dtype == np.float32 and depth.shape == (80, 80)
    h = 0.1 + cfg.mount_height_m
    # Pixel ray r(t) = o + t·(axis + x·right + y·up); z-depth is t, the ground is at -h.
    tau = math.radians(cfg.tilt_deg)
    yr = math.tan(math.radians(cfg.vfov_deg) / 2) * (1 - (2 * np.arange(80) + 1) / 80)
    dz = -math.sin(tau) + yr * math.cos(tau)  # the same for every pixel of a row
    with np.errstate(divide="ignore"):
        row_depth = np.where(dz < 0, h / -dz, np.inf)
    expect = np.clip(np.where(row_depth <= cfg.range_max_m, row_depth, cfg.range_max_m), cfg.range_min_m, None)
    np.testing.assert_allclose(depth, np.broadcast_to(expect[:, None], depth.shape), rtol=1e-6)
    # Row 0 is the top: the top rows look above the horizon and miss.
    above = np.flatnonzero(dz >= 0)
    assert above.tolist() == [0, 1, 2]
    assert np.all(depth[above] == cfg.range_max_m)
    assert np.all(np.diff(depth[3:, 40]) <= 0)  # nearer towards the bottom


def test_depth_hits_too_close_read_range_min():
    hm = flat(20.0, 0.25)
    cfg = DepthConfig(mount_height_m=0.0)
    cam = DepthCamera(cfg, hm)
    depth = cam.frame(np.array([0.0, 0.0, 0.02]), np.eye(3))  # 2 cm above the ground
    assert np.all(depth[-10:] == np.float32(cfg.range_min_m))


def test_encoding_is_linear_from_range_min_to_range_max():
    cam = DepthCamera(DepthConfig(), flat(10.0, 0.25))
    assert cam.encode(np.array([0.1]))[0] == 0
    assert cam.encode(np.array([10.0]))[0] == 255
    d = np.linspace(0.0, 12.0, 5000, dtype=np.float32)
    code = cam.encode(d)
    assert code.dtype == np.uint8 and np.all(np.diff(code.astype(int)) >= 0)
    assert code[0] == 0 and code[-1] == 255  # clipped outside the range
    assert cam.encode(np.array([5.05]))[0] in (127, 128)  # mid-range
    out = np.empty((2, 2), np.uint8)
    assert cam.encode(np.full((2, 2), 10.0), out=out) is out and np.all(out == 255)


# ------------------------------------------------------------------- edge cases
def test_sensor_below_the_terrain_reads_range_min_in_both_paths(bullet):
    hm = rough_map(30.0, 0.25, seed=5)
    world.create_terrain_body(bullet, hm)
    lidar, cam = Lidar(LidarConfig(), hm), DepthCamera(DepthConfig(), hm)
    R = rotation(yaw=0.4, pitch_down=math.radians(-15.0), roll=math.radians(8.0))
    for sensor, trace, ref, r_min in (
        (lidar, lidar.scan, lidar.scan_reference, lidar.cfg.range_min_m),
        (cam, cam.frame, cam.frame_reference, cam.cfg.range_min_m),
    ):
        # Sink the chassis so that the sensor sits 5 cm under the surface.
        pos = np.array([1.0, 2.0, 0.0])
        o = sensor.origin(pos, R)
        pos[2] += float(hm.height_at(o[0], o[1])) - o[2] - 0.05
        assert np.all(trace(pos, R) == np.float32(r_min))
        assert np.all(ref(bullet, pos, R) == np.float32(r_min))


def test_reference_finds_hits_of_rising_rays(bullet):
    # Bullet's heightfield ray accelerator skips chunks that a rising ray leaves above
    # their top; the reference path casts such rays backwards. A hill ahead of a rover
    # pitched nose-up makes every hit a rising-ray hit.
    hm = HeightMap(np.zeros((81, 161), np.float32), 0.25, (-20.0, -10.0))
    xs = hm.xy_of_index(np.arange(161), 0)[0]
    hm = hm.with_heights(np.broadcast_to(np.clip((xs - 2.0) * 0.5, 0.0, 3.0), (81, 161)).astype(np.float32))
    world.create_terrain_body(bullet, hm)
    lidar = Lidar(LidarConfig(), hm)
    pos, R = np.array([-5.0, 0.0, 0.1]), rotation(pitch_down=math.radians(-5.0))
    assert np.all(lidar.directions(R)[:, 2] >= -1e-12)
    fast = lidar.scan(pos, R)
    assert np.mean(fast < lidar.cfg.range_max_m) > 0.5
    np.testing.assert_allclose(lidar.scan_reference(bullet, pos, R), fast, atol=1e-4)


def test_non_finite_pose_raises():
    lidar = Lidar(LidarConfig(), flat(10.0, 0.25))
    with pytest.raises(ValueError, match="not finite"):
        lidar.scan(np.array([0.0, np.nan, 0.1]), np.eye(3))


def test_sensors_share_one_grid_and_fill_out_arrays():
    hm = flat(10.0, 0.25)
    lidar, cam = Lidar(LidarConfig(), hm), DepthCamera(DepthConfig(), hm)
    assert lidar._grid is cam._grid is terrain_grid(hm)
    out = np.zeros((80, 80), np.float32)
    assert cam.frame(np.array([0.0, 0.0, 0.1]), np.eye(3), out=out) is out and out.max() > 0
    assert cam.points(np.zeros(3), np.eye(3), out).shape == (80, 80, 3)


def test_config_errors_name_the_setting():
    hm = flat(10.0, 0.25)
    with pytest.raises(ValueError, match="range_min_m < range_max_m"):
        Lidar(dataclasses.replace(LidarConfig(), range_min_m=30.0), hm)
    with pytest.raises(ValueError, match="fov"):
        DepthCamera(dataclasses.replace(DepthConfig(), hfov_deg=0.0), hm)


# --------------------------------------------------------------- fast vs Bullet
@pytest.mark.slow
def test_fast_matches_bullet_on_rough_terrain(bullet):
    check_against_reference(rough_map(100.0, 0.25, seed=1), bullet, n_poses=200, seed=2)


@pytest.mark.slow
def test_fast_matches_bullet_on_scene2(bullet):
    # The acceptance check: 200 random poses on the real scene2 recipe.
    from lunar_demo.curricula import load_stage
    from lunar_env.stage_map import build_heightmap

    hm = build_heightmap(load_stage("scene2").terrain, 7)
    check_against_reference(hm, bullet, n_poses=200, seed=3)


def test_out_arrays_are_checked():
    cam = DepthCamera(DepthConfig(), flat(10.0, 0.25))
    with pytest.raises(ValueError, match="C-contiguous float32"):
        cam.frame(np.zeros(3), np.eye(3), out=np.zeros((80, 80), np.float64))
    with pytest.raises(ValueError, match="not contiguous"):
        cam.frame(np.zeros(3), np.eye(3), out=np.zeros((80, 160), np.float32)[:, ::2])
