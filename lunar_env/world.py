"""The PyBullet world of one env: its own DIRECT client, lunar gravity, the terrain.

The terrain body is a ``GEOM_HEIGHTFIELD`` built from the same :class:`HeightMap` the
sensors, planner and viewer read, placed so world (x, y, z) matches
``HeightMap.height_at`` exactly.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys

import numpy as np

from .terrain import HeightMap


@contextlib.contextmanager
def quiet_stdout():
    """Silence C-level stdout (PyBullet's build-time banner, URDF warnings).

    PyBullet writes to file descriptor 1 directly, so ``--json`` output stays clean
    only if fd 1 is redirected while it is imported and while models load.
    """
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


with quiet_stdout():
    import pybullet as p  # noqa: E402


def connect(gravity: float = 1.62, physics_dt: float = 1.0 / 240.0) -> int:
    """A new DIRECT client with lunar gravity; returns its id (pass it everywhere)."""
    with quiet_stdout():
        cid = p.connect(p.DIRECT)
    p.setGravity(0, 0, -gravity, physicsClientId=cid)
    p.setTimeStep(physics_dt, physicsClientId=cid)
    return cid


def create_terrain_body(client: int, hm: HeightMap, friction: float = 0.8) -> int:
    """Add ``hm`` as a static heightfield body aligned with the map's world frame."""
    ny, nx = hm.shape
    h = hm.heights
    lo, hi = float(h.min()), float(h.max())
    if hi - lo < 1e-6:  # PyBullet needs some height range to build the AABB
        hi = lo + 1e-6
    # heightfieldData[i + j * numRows] with rows along x: row-major heights[j, i].
    shape = p.createCollisionShape(
        p.GEOM_HEIGHTFIELD,
        meshScale=[hm.cell, hm.cell, 1.0],
        heightfieldData=h.ravel().astype(np.float64).tolist() if h.size < 4096 else h.ravel(),
        numHeightfieldRows=nx,
        numHeightfieldColumns=ny,
        physicsClientId=client,
    )
    # Bullet centres the field on its AABB: x/y on the grid centre, z on (min+max)/2.
    w, hh = hm.size_m
    pos = [hm.origin[0] + w / 2.0, hm.origin[1] + hh / 2.0, (lo + hi) / 2.0]
    body = p.createMultiBody(0, shape, basePosition=pos, physicsClientId=client)
    p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=client)
    return body


class TerrainPatch:
    """A square window of the height map as a PyBullet heightfield that follows the rover.

    Why a window: PyBullet's heightfield costs about 1 kB of memory per cell (its
    renderer keeps a mesh even in DIRECT mode), takes ~2 s to build for a 200 m map at
    0.25 m cells, and leaks that memory when the body is removed. Contact only matters
    under the rover, so the physics sees a window of ``2·half_size_m`` around it,
    re-centred (snapped to the map's grid, so the surface is the very same triangles)
    when the rover strays ``recenter_m`` from its centre. The data are replaced in
    place (``replaceHeightfieldIndex``: ~0.5 ms, no new memory).

    Bullet fixes a heightfield's AABB from the first data it gets, and contacts outside
    that AABB are lost; so the shape is created with heights pinned to ±``pin_m`` and
    every window is stored relative to its mean height, with the body placed at that
    mean. Relative heights beyond ±``pin_m`` are clipped.
    """

    def __init__(
        self,
        client: int,
        hm: HeightMap,
        half_size_m: float = 12.0,
        recenter_m: float = 4.0,
        friction: float = 0.8,
        pin_m: float = 50.0,
    ) -> None:
        self.client = client
        self.half_size_m = float(half_size_m)
        self.recenter_m = float(recenter_m)
        self.friction = float(friction)
        self.pin_m = float(pin_m)
        self.body: int | None = None
        self._shape: int | None = None
        self._dims: tuple[int, int, float] | None = None
        self.center = np.zeros(2)
        self.window: tuple[int, int] = (0, 0)  # (i0, j0) of the window's first cell
        self.rebuilds = 0
        self.clipped_cells = 0
        self.set_heightmap(hm)

    def _size(self, hm: HeightMap) -> tuple[int, int]:
        n = 2 * int(math.ceil(self.half_size_m / hm.cell)) + 1
        return min(n, hm.nx), min(n, hm.ny)

    def set_heightmap(self, hm: HeightMap) -> None:
        """Use a new map (a new shape is made only if the window's grid changes)."""
        self.hm = hm
        nx, ny = self._size(hm)
        dims = (nx, ny, float(hm.cell))
        if dims != self._dims:
            if self.body is not None:
                p.removeBody(self.body, physicsClientId=self.client)
            pinned = np.zeros(nx * ny, np.float32)
            pinned[0], pinned[-1] = -self.pin_m, self.pin_m
            self._shape = p.createCollisionShape(
                p.GEOM_HEIGHTFIELD,
                meshScale=[hm.cell, hm.cell, 1.0],
                heightfieldData=pinned,
                numHeightfieldRows=nx,
                numHeightfieldColumns=ny,
                physicsClientId=self.client,
            )
            self.body = p.createMultiBody(0, self._shape, basePosition=[0, 0, 0], physicsClientId=self.client)
            p.changeDynamics(self.body, -1, lateralFriction=self.friction, physicsClientId=self.client)
            self._dims = dims
        self._place(0.0, 0.0)

    def same_grid(self, hm: HeightMap) -> bool:
        """Whether ``hm`` fits this window's shape (same cell size and window dims)."""
        return self._dims == (*self._size(hm), float(hm.cell))

    def center_on(self, x: float, y: float) -> None:
        """Centre the window on (x, y) now (after a reset)."""
        self._place(x, y)

    def ensure(self, x: float, y: float) -> bool:
        """Re-centre the window on (x, y) if the rover strayed; returns True if it moved."""
        if abs(x - self.center[0]) <= self.recenter_m and abs(y - self.center[1]) <= self.recenter_m:
            return False
        old = self.window
        self._place(x, y)
        return self.window != old

    def _place(self, x: float, y: float) -> None:
        hm = self.hm
        nx, ny, _ = self._dims  # type: ignore[misc]
        ic, jc = hm.index_of_xy(x, y)
        i0 = int(min(max(int(ic) - nx // 2, 0), hm.nx - nx))
        j0 = int(min(max(int(jc) - ny // 2, 0), hm.ny - ny))
        sub = hm.heights[j0 : j0 + ny, i0 : i0 + nx]
        base = float(sub.mean())
        rel = sub - np.float32(base)
        over = np.abs(rel) > self.pin_m
        if over.any():
            self.clipped_cells += int(over.sum())
            rel = np.clip(rel, -self.pin_m, self.pin_m)
        p.createCollisionShape(
            p.GEOM_HEIGHTFIELD,
            meshScale=[hm.cell, hm.cell, 1.0],
            heightfieldData=np.ascontiguousarray(rel, np.float32).ravel(),
            numHeightfieldRows=nx,
            numHeightfieldColumns=ny,
            replaceHeightfieldIndex=self._shape,
            physicsClientId=self.client,
        )
        cx = hm.origin[0] + (i0 + (nx - 1) / 2.0) * hm.cell
        cy = hm.origin[1] + (j0 + (ny - 1) / 2.0) * hm.cell
        p.resetBasePositionAndOrientation(self.body, [cx, cy, base], [0, 0, 0, 1], physicsClientId=self.client)
        self.window = (i0, j0)
        self.center = np.array([x, y], dtype=np.float64)
        self.rebuilds += 1

    def remove(self) -> None:
        if self.body is not None:
            p.removeBody(self.body, physicsClientId=self.client)
            self.body = None
            self._dims = None
