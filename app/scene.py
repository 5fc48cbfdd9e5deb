"""The lab's 3D scene in viser: nodes created once, then mutated through their handles.

:class:`SceneView` draws what a :class:`app.session.Frame` holds — plain numpy arrays
from ``LunarRoverEnv.snapshot()`` — and never reads the env itself. The terrain mesh is
the display derivative of the same :class:`lunar_env.terrain.HeightMap` the rover drives
on, decimated by :meth:`HeightMap.display_step` to at most ``max_vertices`` vertices (a
1 km map at 0.5 m cells is drawn from every 5th cell; the rover still feels them all).

Every per-tick update (rover pose, the lidar rays) is a handful of small messages; the
trail is cut into fixed-size chunks so an update resends one chunk, not the whole path.
Callers group an update in ``server.atomic()`` so a browser applies it in one frame.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any, Optional, Sequence, Union

import numpy as np

from lunar_env.geometry import quat_wxyz
from lunar_env.terrain import HeightMap, colormap

#: Slope colouring of the terrain: the colormap spans 0..SLOPE_MAX_DEG (legend in degrees).
SLOPE_MAX_DEG = 30.0
#: Trail colouring: measured slip ratio 0..SLIP_MAX (green → red).
SLIP_MAX = 0.3
TRAIL_CHUNK = 256  # segments per trail node
TRAIL_LIFT_M = 0.06  # draw the trail this far above the ground (not hidden in the surface)
LIDAR_HIT = (255, 70, 40)
LIDAR_MISS = (45, 90, 190)
#: The lidar fan as first drawn: every LIDAR_EVERY-th ray, and a ray with no return only
#: LIDAR_MISS_DRAWN_M long, so 180 rays of 20 m do not hide a 0.5 m rover ("all rays"
#: draws every ray at its length).
LIDAR_EVERY = 4
LIDAR_MISS_DRAWN_M = 3.0
AGENT_COLOURS = {"ppo": (40, 120, 255), "dqn": (150, 90, 255), "astar": (250, 250, 250)}
BEACON_RGB = (255, 0, 255)


def rover_mesh(urdf_path: str):
    """A single trimesh of the rover's URDF visuals (boxes and cylinders), in base_link's frame."""
    import trimesh
    from trimesh import transformations as tf

    root = ET.parse(urdf_path).getroot()
    colours = {}
    for m in root.findall("material"):
        c = m.find("color")
        if c is not None:
            colours[m.get("name")] = [int(round(255 * float(v))) for v in c.get("rgba").split()]

    def origin_matrix(el) -> np.ndarray:
        o = el.find("origin") if el is not None else None
        xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
        rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
        m = tf.euler_matrix(*rpy, axes="sxyz")
        m[:3, 3] = xyz
        return m

    link_pose = {"base_link": np.eye(4)}
    for j in root.findall("joint"):
        link_pose[j.find("child").get("link")] = link_pose.get(j.find("parent").get("link"), np.eye(4)) @ origin_matrix(j)
    parts = []
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            g = vis.find("geometry")
            if g.find("box") is not None:
                mesh = trimesh.creation.box(extents=[float(v) for v in g.find("box").get("size").split()])
            elif g.find("cylinder") is not None:
                c = g.find("cylinder")
                mesh = trimesh.creation.cylinder(radius=float(c.get("radius")), height=float(c.get("length")), sections=24)
            else:
                continue  # meshes: this project's URDF has none
            mesh.apply_transform(link_pose.get(link.get("name"), np.eye(4)) @ origin_matrix(vis))
            mat = vis.find("material")
            rgba = colours.get(mat.get("name") if mat is not None else None, [200, 200, 200, 255])
            mesh.visual.face_colors = np.tile(np.array(rgba, np.uint8), (len(mesh.faces), 1))
            parts.append(mesh)
    return trimesh.util.concatenate(parts)


def lidar_segments(origin, ends, hits: np.ndarray, every_ray: bool = False) -> np.ndarray:
    """(N, 2, 3) ray segments to draw: all of them, or (default) every LIDAR_EVERY-th ray
    with the rays that found nothing cut to LIDAR_MISS_DRAWN_M. A ray left out is drawn
    with zero length, so the node keeps its N segments and their colours."""
    o = np.asarray(origin, np.float32)
    e = np.asarray(ends, np.float32).copy()
    if not every_ray:
        v = e - o
        n = np.linalg.norm(v, axis=1, keepdims=True)
        cut = ~np.asarray(hits, bool)[:, None] & (n > LIDAR_MISS_DRAWN_M)
        e = o + v * np.where(cut, LIDAR_MISS_DRAWN_M / np.maximum(n, 1e-9), 1.0)
        skip = np.ones(len(e), bool)
        skip[::LIDAR_EVERY] = False
        e[skip] = o
    pts = np.empty((len(e), 2, 3), np.float32)
    pts[:, 0] = o
    pts[:, 1] = e
    return pts


def polyline_segments(pts: np.ndarray) -> np.ndarray:
    """(N, 3) points → (N-1, 2, 3) segments."""
    pts = np.asarray(pts, np.float32)
    return np.stack([pts[:-1], pts[1:]], axis=1)


def draw_path(scene, handles: dict, key: str, node: str, points, colour, lift_m: float, thickness: float) -> None:
    """Show ``points`` (N, 3) as the line node ``handles[key]`` (made on first use under
    ``node``), lifted ``lift_m`` above the ground; hide it when there is no path."""
    h = handles.get(key)
    if points is None or len(points) < 2:
        if h is not None:
            h.visible = False
        return
    pts = np.asarray(points, np.float32).copy()
    pts[:, 2] += lift_m
    seg = polyline_segments(pts)
    if h is None:
        handles[key] = scene.add_line_segments(node, seg, colour, thickness=thickness, thickness_units="screen")
    else:
        h.points = seg
        h.visible = True


#: Trail ramp (position, r, g, b): cyan (no slip) → yellow → red; unlike the slope ramp's
#: greens it stands out on the terrain.
SLIP_STOPS = ((0.0, 80, 210, 255), (0.35, 255, 250, 90), (0.7, 255, 140, 30), (1.0, 235, 30, 30))


def ramp(values: np.ndarray, stops=SLIP_STOPS) -> np.ndarray:
    """Values in [0, 1] (clipped) → uint8 RGB through (position, r, g, b) stops."""
    st = np.asarray(stops, np.float64)
    v = np.clip(np.asarray(values, np.float64), 0.0, 1.0)
    return np.stack([np.interp(v, st[:, 0], st[:, k]) for k in (1, 2, 3)], axis=-1).astype(np.uint8)


def slope_stops(n: int = 12, name: str = "slope") -> tuple:
    """A terrain ramp of lunar_env.terrain.colormap as (position, r, g, b) stops, for the legend."""
    v = np.linspace(0.0, 1.0, n)
    return tuple((float(x), *map(int, c[:3])) for x, c in zip(v, colormap(v, name=name)))


def slip_colours(slip: np.ndarray) -> np.ndarray:
    """(N,) measured slip → (N, 2, 3) uint8 segment colours."""
    rgb = ramp(np.asarray(slip, np.float64) / SLIP_MAX)
    return np.repeat(rgb[:, None, :], 2, axis=1)


class SceneView:
    """The terrain, rover, goal, trail, lidar, A* path and comparison paths of one server.

    Args:
        server: the ``viser.ViserServer``.
        max_vertices: display budget of the terrain mesh.
    """

    def __init__(self, server, max_vertices: int = 250_000) -> None:
        from lunar_env.rover import urdf_path

        self.server = server
        self.max_vertices = max_vertices
        sc = server.scene
        self.hm: Optional[HeightMap] = None
        self.colour = "slope"
        self.terrain_step = 1
        self.terrain_vertices = 0
        self._terrain: dict[str, Any] = {}
        # No environment map and no shadows: an HDRI costs a PMREM pass and shadows a second
        # render of a 300k-triangle mesh, which software WebGL (no GPU) cannot afford.
        sc.configure_environment_map(None)
        sc.configure_default_lights(enabled=True, cast_shadow=False)
        self.rover = sc.add_frame("/rover", show_axes=False)
        self.rover_body = sc.add_mesh_trimesh("/rover/body", rover_mesh(urdf_path()))
        # A magenta beacon above the rover: a 0.5 m rover is a speck on a 200 m map, and
        # no terrain, ray or path colour is magenta (the browser tests look for it).
        self.beacon = sc.add_line_segments("/rover/beacon", np.array([[[0, 0, 0.2], [0, 0, 2.5]]], np.float32),
                                           BEACON_RGB, thickness=3.0, thickness_units="screen")
        # Colours as per-point arrays from the start: viser does not switch a node made
        # with one colour over to per-segment colours later.
        self.lidar = sc.add_line_segments("/lidar", np.zeros((180, 2, 3), np.float32),
                                          np.tile(np.array(LIDAR_MISS, np.uint8), (180, 2, 1)),
                                          thickness=1.0, thickness_units="screen")
        self.lidar_all = False  # draw every ray at its length (a Run-tab toggle)
        self._lidar_hits_key: Optional[bytes] = None
        self.goal = sc.add_icosphere("/goal/sphere", radius=1.0, color=(40, 220, 90), opacity=0.45, cast_shadow=False)
        self.goal_pole = sc.add_line_segments("/goal/pole", np.array([[[0, 0, 0], [0, 0, 4.0]]], np.float32),
                                              (40, 220, 90), thickness=4.0, thickness_units="screen")
        self.goal_label = sc.add_label("/goal/label", "goal", position=(0, 0, 4.3))
        self.start = sc.add_icosphere("/start", radius=0.25, color=(255, 255, 255), opacity=0.8, cast_shadow=False)
        self._goal_key: Optional[tuple] = None
        self._trail: list[Any] = []
        self._trail_drawn = 0  # segments drawn this episode
        self._trail_episode = -1
        self.astar = sc.add_line_segments("/astar", np.zeros((1, 2, 3), np.float32), (250, 250, 250),
                                          thickness=3.0, thickness_units="screen", visible=False)
        self._compare: dict[str, Any] = {}

    def show_all_rays(self, on: bool) -> str:
        """Draw all 180 lidar rays at their length, or (off) the lighter default fan."""
        self.lidar_all = bool(on)
        return ("lidar: all 180 rays at their length" if on else
                f"lidar: every {LIDAR_EVERY}th ray, rays with no return cut to {LIDAR_MISS_DRAWN_M:g} m")

    # ------------------------------------------------------------------ terrain
    def set_terrain(self, hm: HeightMap) -> None:
        """Draw a new height map (replacing the old one); slope colouring unless toggled."""
        for h in self._terrain.values():
            h.remove()
        self._terrain = {}
        self.hm = hm
        self.terrain_step = hm.display_step(self.max_vertices)
        self._add_terrain_mesh(self.colour)
        self._trail_episode = -1  # old trail belongs to the old map

    def _add_terrain_mesh(self, colour: str) -> None:
        mesh = self.hm.to_mesh(self.terrain_step, colour=colour, slope_max_deg=SLOPE_MAX_DEG)
        self.terrain_vertices = len(mesh.vertices)
        self._terrain[colour] = self.server.scene.add_mesh_trimesh(f"/terrain/{colour}", mesh, cast_shadow=False)

    def set_colouring(self, colour: str) -> None:
        """Slope or elevation colouring: each mesh is sent once, then shown or hidden."""
        if colour not in ("slope", "elevation") or self.hm is None:
            return
        self.colour = colour
        if colour not in self._terrain:
            self._add_terrain_mesh(colour)
        for c, h in self._terrain.items():
            h.visible = c == colour

    def terrain_info(self) -> dict[str, Any]:
        """Display decimation: stride, vertices drawn, cells the rover drives on."""
        hm = self.hm
        return {"step": self.terrain_step, "vertices": self.terrain_vertices, "cells": hm.nx * hm.ny if hm else 0}

    # ------------------------------------------------------------------ per tick
    def update(self, snap: dict[str, Any], *, d_goal: float, episode: int, trail: bool) -> None:
        """Pose the rover, rays and goal from a snapshot; ``trail`` also extends the trail."""
        self.rover.position = snap["position"]
        self.rover.wxyz = quat_wxyz(snap["rotation"])
        hits = np.asarray(snap["lidar_hits"], bool)
        self.lidar.points = lidar_segments(snap["lidar_origin"], snap["lidar_endpoints"], hits, self.lidar_all)
        key = hits.tobytes()
        if key != self._lidar_hits_key:  # colours only change when the hit pattern does
            self._lidar_hits_key = key
            c = np.where(hits[:, None], np.array(LIDAR_HIT, np.uint8), np.array(LIDAR_MISS, np.uint8))
            self.lidar.colors = np.repeat(c[:, None, :], 2, axis=1)
        g = snap["goal"]
        gk = (round(float(g[0]), 3), round(float(g[1]), 3), round(float(d_goal), 3))
        if gk != self._goal_key:
            self._goal_key = gk
            self.goal.position = g
            self.goal.scale = max(float(d_goal), 0.2)
            self.goal_pole.position = g
            self.goal_label.position = (float(g[0]), float(g[1]), float(g[2]) + 4.3)
            s = snap["start"]
            z = float(self.hm.height_at(s[0], s[1])) if self.hm is not None else 0.0
            self.start.position = (float(s[0]), float(s[1]), z + 0.1)
        if trail:
            self.update_trail(snap["path"], snap["slip_path"], episode)

    def update_trail(self, path: np.ndarray, slip: np.ndarray, episode: int) -> None:
        """Extend the trail coloured by measured slip; resends only the chunks that changed."""
        n = len(path) - 1  # segments
        if episode != self._trail_episode or n < self._trail_drawn:
            for h in self._trail:
                h.visible = False
            self._trail_drawn = 0
            self._trail_episode = episode
        if n <= self._trail_drawn or n < 1:
            return
        pts = np.asarray(path, np.float32).copy()
        pts[:, 2] += TRAIL_LIFT_M
        first = self._trail_drawn // TRAIL_CHUNK
        last = (n - 1) // TRAIL_CHUNK
        for k in range(first, last + 1):
            a, b = k * TRAIL_CHUNK, min((k + 1) * TRAIL_CHUNK, n)
            seg = polyline_segments(pts[a : b + 1])
            col = slip_colours(np.asarray(slip[a:b]) if len(slip) >= b else np.zeros(b - a))
            if k < len(self._trail):
                h = self._trail[k]
                h.points = seg
                h.colors = col
                h.visible = True
            else:
                self._trail.append(self.server.scene.add_line_segments(
                    f"/trail/{k}", seg, col, thickness=4.0, thickness_units="screen"))
        self._trail_drawn = n

    # ------------------------------------------------------------------ paths
    def set_astar(self, pts: Optional[np.ndarray]) -> None:
        if pts is None or len(pts) < 2:
            self.astar.visible = False
            return
        self.astar.points = polyline_segments(pts)
        self.astar.visible = True

    def set_compare(self, result: Optional[dict[str, Any]]) -> None:
        """The three agents' paths of a comparison (hidden when ``result`` is None)."""
        paths = (result or {}).get("paths", {})
        for key, colour in AGENT_COLOURS.items():
            draw_path(self.server.scene, self._compare, key, f"/compare/{key}", paths.get(key), colour,
                      2 * TRAIL_LIFT_M, 3.5)


#: Depth picture ramp over 0..DEPTH_MAX_M (near = warm and bright, far / no return = dark blue).
DEPTH_STOPS = ((0.0, 255, 240, 120), (0.25, 250, 150, 40), (0.5, 200, 60, 70), (0.8, 70, 40, 120), (1.0, 15, 20, 50))
DEPTH_MAX_M = 10.0  # the depth camera's range (0.1-10 m)
#: The depth scale's tick labels (the ramp is linear in metres; nothing is nearer than 0.1 m).
DEPTH_TICKS = ("0.1 m", "2.5", "5", "7.5", "10 m / no return")


def depth_image(depth_m: np.ndarray, range_max: float = DEPTH_MAX_M, scale: int = 2) -> np.ndarray:
    """An RGB picture of a depth frame: near = warm and bright, far / no return = dark blue."""
    d = np.clip(np.asarray(depth_m, np.float64) / range_max, 0.0, 1.0)
    stops = np.array(DEPTH_STOPS, np.float64)
    rgb = np.stack([np.interp(d, stops[:, 0], stops[:, k]) for k in (1, 2, 3)], axis=-1).astype(np.uint8)
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    return rgb


def legend_html(title: str, stops, lo: float, hi: float, unit: str, ticks: Union[int, Sequence[str]] = 4,
                note: str = "") -> str:
    """A small colour bar with tick labels, for the GUI panel (``ticks``: a count of equal
    steps from ``lo`` to ``hi`` in ``unit``, or the labels themselves, spread evenly)."""
    grad = ", ".join(f"rgb({r},{g},{b}) {100 * v:.0f}%" for v, r, g, b in stops)
    if isinstance(ticks, int):
        texts = [f"{lo + (hi - lo) * k / ticks:g}{unit}{'+' if k == ticks else ''}" for k in range(ticks + 1)]
    else:
        texts = list(ticks)
    labels = "".join(f"<span>{t}</span>" for t in texts)
    return (
        f"<div style='font-size:0.8em;margin:2px 0 6px 0'><div><b>{title}</b>{note}</div>"
        f"<div style='height:10px;border-radius:2px;background:linear-gradient(to right, {grad})'></div>"
        f"<div style='display:flex;justify-content:space-between'>{labels}</div></div>"
    )
