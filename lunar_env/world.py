"""The PyBullet world of one env: its own DIRECT client, lunar gravity, the terrain.

The terrain body is a ``GEOM_HEIGHTFIELD`` built from the same :class:`HeightMap` the
sensors, planner and viewer read, placed so world (x, y, z) matches
``HeightMap.height_at`` exactly.
"""

from __future__ import annotations

import contextlib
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
