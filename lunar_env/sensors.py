"""The rover's 2D lidar and depth camera, ray-traced against the height map.

Both sensors trace rays against the triangulated surface of the :class:`HeightMap`
itself: every cell is two triangles split along the (i+1, j)-(i, j+1) diagonal, the
surface Bullet's ``GEOM_HEIGHTFIELD`` collides with and :meth:`HeightMap.height_at`
samples, so a fast scan equals a ``pybullet.rayTestBatch`` scan to float precision.
The fast path is a numba kernel: a 2D DDA over the grid with an exact ray-triangle
solve per cell, and a max-height pyramid ("maximum mipmap", Tevs et al. 2008) to
skip blocks of cells the ray passes above. A PyBullet reference path
(:meth:`Lidar.scan_reference`, :meth:`DepthCamera.frame_reference`) gives the same
numbers through ``rayTestBatch``, for tests and cross-checks. The two agree to
micrometres except for rays that graze an edge within about 0.1 mm, which Bullet's
point-in-triangle tolerance may count as a hit (a few in a million rays), and the
reference works around a bug in Bullet's heightfield ray accelerator (see
:func:`_bullet_first_crossing`); plain ``rayTestBatch`` misses many hits of rays
that point upwards.

Conventions shared by both sensors and both paths:

* Pose: chassis position ``pos`` (3,) in world metres and rotation ``R`` (3, 3),
  body → world, body x forward, y left, z up. The sensor sits at
  ``pos + R @ (mount_forward_m, 0, mount_height_m)``.
* The ray parameter is range [m] for the lidar and z-depth [m] (distance along the
  optical axis) for the camera; the range limits apply to that parameter.
* A ray is seen from the sensor origin on. Its return is the first crossing of the
  terrain surface; a return closer than ``range_min`` reads ``range_min`` (the
  terrain is opaque, so the beam *is* blocked there), a ray with no crossing within
  ``range_max`` or one that leaves the map reads ``range_max`` (a miss).
* A ray that starts below the surface - the sensor origin under the terrain (the
  rover tilted over a pit edge), or a ray entering the map from outside beneath the
  surface - returns at the point it starts over the map, hence ``range_min`` for an
  origin under ground. The reference path decides this with a vertical probe ray
  through Bullet at the same point, so both paths agree.
* Nothing outside the map is terrain: a ray from outside the map is traced from the
  point where it enters the map's x-y extent.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import DepthConfig, LidarConfig
from .terrain import HeightMap

__all__ = ["DepthCamera", "Lidar", "TerrainGrid", "terrain_grid"]

# Shifts (log2 of the block side in cells) of the max-height pyramid levels above the
# cells themselves: 4-, 16- and 64-cell blocks (1 m, 4 m, 16 m at 0.25 m cells); the
# measurements behind the choice are in docs/decisions.md.
_LEVEL_SHIFTS = (2, 4, 6)

# [m] slack on the global height culls, so rounding never cuts a ray short of a hit.
_Z_CULL_SLACK = 1e-3


# ----------------------------------------------------------------------------- kernel
# The helpers take scalars only and are inlined: an array argument costs numba an
# atomic reference-count round trip per call, which in the per-ray loop cost more
# than the tracing itself, so the grid walk, which reads the arrays, lives in
# _trace_batch.


@njit(cache=True, fastmath=False, inline="always")
def _ray_span(nx, ny, hmin, hmax, gx0, gy0, oz, vx, vy, dz, t_max):  # pragma: no cover - numba
    """[t0, t1] of a ray that can meet the terrain; t0 > t1 when it cannot.

    The ray is in grid units: x/y in cells from ``heights[0, 0]`` (``gx0 + t·vx``,
    ``gy0 + t·vy``), z in metres (``oz + t·dz``); t is the caller's parameter (metres
    for the lidar, z-depth for the camera), searched over [0, t_max].
    """
    xmax = nx - 1.0
    ymax = ny - 1.0
    # Clip to the map's x-y extent (slab test): outside it there is no terrain.
    t0 = 0.0
    t1 = t_max
    if vx != 0.0:
        inv = 1.0 / vx
        ta = -gx0 * inv
        tb = (xmax - gx0) * inv
        t0 = max(t0, min(ta, tb))
        t1 = min(t1, max(ta, tb))
    elif gx0 < 0.0 or gx0 > xmax:
        return 1.0, -1.0
    if vy != 0.0:
        inv = 1.0 / vy
        ta = -gy0 * inv
        tb = (ymax - gy0) * inv
        t0 = max(t0, min(ta, tb))
        t1 = min(t1, max(ta, tb))
    elif gy0 < 0.0 or gy0 > ymax:
        return 1.0, -1.0
    if not (t0 <= t1):  # also catches NaN
        return 1.0, -1.0
    # Global height culls: a ray above the highest point going up never hits, and a
    # ray going down has hit by the time it is below the lowest point (one that
    # starts below it is under the surface, and the first cell returns t0).
    if dz >= 0.0:
        if oz + t0 * dz > hmax:
            return 1.0, -1.0
        if dz > 0.0:
            t1 = min(t1, (hmax + _Z_CULL_SLACK - oz) / dz)
    else:
        t1 = min(t1, max(t0, (hmin - _Z_CULL_SLACK - oz) / dz))
    return t0, t1


@njit(cache=True, fastmath=False, inline="always")
def _hit_cell(h00, h10, h01, h11, cx0, cy0, vx, vy, oz, dz, t, tb):  # pragma: no cover - numba
    """First crossing in [t, tb] of a ray with one cell's two triangles, or -1.

    ``h00 h10 h01 h11`` are the corner heights at cell coordinates (0, 0), (1, 0),
    (0, 1), (1, 1); the ray is at cell coordinates ``(cx0 + t·vx, cy0 + t·vy)``, height
    ``oz + t·dz``. Scalars only: array arguments would cost a reference-count
    round trip per call inside the hot loop.
    """
    if min(oz + t * dz, oz + tb * dz) > max(max(h00, h10), max(h01, h11)):
        return -1.0  # above the cell's highest corner all the way
    # Along the ray the height above the (continuous, piecewise-planar) surface is
    # linear on each side of the diagonal u + v = 1, so split the segment there and
    # solve each part exactly.
    sa = (cx0 + t * vx) + (cy0 + t * vy) - 1.0
    sb = (cx0 + tb * vx) + (cy0 + tb * vy) - 1.0
    if (sa < 0.0 and sb > 0.0) or (sa > 0.0 and sb < 0.0):
        tm = t + (tb - t) * (sa / (sa - sb))
        n_seg = 2
        lower_first = sa < 0.0
    else:
        tm = tb
        n_seg = 1
        lower_first = sa + sb <= 0.0
    for k in range(n_seg):
        if k == 0:
            s0 = t
            s1 = tm
            lower = lower_first
        else:
            s0 = tm
            s1 = tb
            lower = not lower_first
        u0 = cx0 + s0 * vx
        w0 = cy0 + s0 * vy
        u1 = cx0 + s1 * vx
        w1 = cy0 + s1 * vy
        if lower:
            p0 = h00 + (h10 - h00) * u0 + (h01 - h00) * w0
            p1 = h00 + (h10 - h00) * u1 + (h01 - h00) * w1
        else:
            p0 = h11 + (h01 - h11) * (1.0 - u0) + (h10 - h11) * (1.0 - w0)
            p1 = h11 + (h01 - h11) * (1.0 - u1) + (h10 - h11) * (1.0 - w1)
        f0 = oz + s0 * dz - p0
        f1 = oz + s1 * dz - p1
        if f0 <= 0.0:
            return s0
        if f1 <= 0.0:
            return s0 + (s1 - s0) * (f0 / (f0 - f1))
    return -1.0


@njit(cache=True, fastmath=False)
def _trace_batch(heights, level_max, level_meta, grid, dirs_body, pose, t_min, t_max, out):  # pragma: no cover - numba
    """Trace every body-frame direction from the sensor; write returns into ``out``.

    ``grid`` = (x0, y0, cell, hmin, hmax); ``level_meta[k]`` = (shift, nbx, nby,
    offset) of pyramid level k + 1 in the flat ``level_max`` (level 0 being the cells
    themselves). ``pose`` (5, 3): rows 0-2 the rotation R (body → world), row 3 the
    chassis position, row 4 the sensor mount in the body frame. A ray's return is its
    parameter t at the first terrain crossing, clipped to ``t_min``; a miss writes
    ``t_max``. Returns False when the pose is not finite (``out`` is left as it was).
    """
    for a in range(5):
        for b in range(3):
            if not math.isfinite(pose[a, b]):
                return False
    ny, nx = heights.shape
    inf = np.inf
    inv_cell = 1.0 / grid[2]
    hmin = grid[3]
    hmax = grid[4]
    top = level_meta.shape[0]
    mx = pose[4, 0]
    my = pose[4, 1]
    mz = pose[4, 2]
    ox = pose[3, 0] + pose[0, 0] * mx + pose[0, 1] * my + pose[0, 2] * mz
    oy = pose[3, 1] + pose[1, 0] * mx + pose[1, 1] * my + pose[1, 2] * mz
    oz = pose[3, 2] + pose[2, 0] * mx + pose[2, 1] * my + pose[2, 2] * mz
    # Grid coordinates of the origin: x/y in cells from heights[0, 0].
    gx0 = (ox - grid[0]) * inv_cell
    gy0 = (oy - grid[1]) * inv_cell
    for k in range(dirs_body.shape[0]):
        bx = dirs_body[k, 0]
        by = dirs_body[k, 1]
        bz = dirs_body[k, 2]
        vx = (pose[0, 0] * bx + pose[0, 1] * by + pose[0, 2] * bz) * inv_cell
        vy = (pose[1, 0] * bx + pose[1, 1] * by + pose[1, 2] * bz) * inv_cell
        dz = pose[2, 0] * bx + pose[2, 1] * by + pose[2, 2] * bz
        hit = -1.0
        t0, t1 = _ray_span(nx, ny, hmin, hmax, gx0, gy0, oz, vx, vy, dz, t_max)
        if t0 <= t1:
            # Reciprocals once per ray: every DDA step below only multiplies.
            inv_vx = 1.0 / vx if vx != 0.0 else inf
            inv_vy = 1.0 / vy if vy != 0.0 else inf
            sx = 1 if vx > 0.0 else (-1 if vx < 0.0 else 0)
            sy = 1 if vy > 0.0 else (-1 if vy < 0.0 else 0)
            # Starting cell, clamped into the grid (entry points lie on its border).
            ci = min(max(int(math.floor(gx0 + t0 * vx)), 0), nx - 2)
            cj = min(max(int(math.floor(gy0 + t0 * vy)), 0), ny - 2)
            level = top
            t = t0
            while True:
                # The pyramid block at this level holding cell (ci, cj), and where
                # the ray leaves it.
                s = level_meta[level - 1, 0]
                bi = ci >> s
                bj = cj >> s
                ia = bi << s
                ib = (bi + 1) << s
                ja = bj << s
                jb = (bj + 1) << s
                tx = ((ib if sx > 0 else ia) - gx0) * inv_vx if sx != 0 else inf
                ty = ((jb if sy > 0 else ja) - gy0) * inv_vy if sy != 0 else inf
                te = max(min(tx, ty), t)  # max: rounding at a face never steps back
                tb = min(te, t1)
                zlo = min(oz + t * dz, oz + tb * dz)  # a straight ray is lowest at an end
                if not (zlo > level_max[level_meta[level - 1, 3] + bj * level_meta[level - 1, 1] + bi]):
                    if level > 1:
                        level -= 1  # the ray may dip below something here: look closer
                        continue
                    # Finest block: walk its cells with a plain DDA (at a cell face
                    # exactly one index changes, so no index is re-derived).
                    done = False
                    while True:
                        cx = ((ci + 1 if sx > 0 else ci) - gx0) * inv_vx if sx != 0 else inf
                        cy = ((cj + 1 if sy > 0 else cj) - gy0) * inv_vy if sy != 0 else inf
                        ce = max(min(cx, cy), t)
                        th = _hit_cell(
                            np.float64(heights[cj, ci]),
                            np.float64(heights[cj, ci + 1]),
                            np.float64(heights[cj + 1, ci]),
                            np.float64(heights[cj + 1, ci + 1]),
                            gx0 - ci,
                            gy0 - cj,
                            vx,
                            vy,
                            oz,
                            dz,
                            t,
                            min(ce, t1),
                        )
                        if th >= 0.0:
                            hit = th
                            done = True
                            break
                        if ce >= t1:
                            done = True
                            break
                        if cx <= cy:
                            ci += sx
                        else:
                            cj += sy
                        t = ce
                        if ci < 0 or ci > nx - 2 or cj < 0 or cj > ny - 2:
                            done = True  # left the map
                            break
                        if ci < ia or ci >= ib or cj < ja or cj >= jb:
                            break
                    if done:
                        break
                    # In the first cell past the block: climb if its parent is new too.
                    if top > 1:
                        ps = level_meta[1, 0]
                        if (ci >> ps) != (bi >> (ps - s)) or (cj >> ps) != (bj >> (ps - s)):
                            level = 2
                    continue

                # The ray passes above the whole block: step across its exit face.
                if te >= t1:
                    break
                if tx <= ty:
                    ci = ib if sx > 0 else ia - 1
                    # Stay within the face just crossed, and monotone along the ray.
                    nj = min(max(int(math.floor(gy0 + te * vy)), ja), jb - 1)
                    cj = max(nj, cj) if sy > 0 else (min(nj, cj) if sy < 0 else cj)
                else:
                    cj = jb if sy > 0 else ja - 1
                    ni = min(max(int(math.floor(gx0 + te * vx)), ia), ib - 1)
                    ci = max(ni, ci) if sx > 0 else (min(ni, ci) if sx < 0 else ci)
                if ci < 0 or ci > nx - 2 or cj < 0 or cj > ny - 2:
                    break  # left the map
                t = te
                # Climb when the step crossed into a new parent block: that block has
                # not been tested yet and may be skipped whole.
                if level < top:
                    ps = level_meta[level, 0]
                    if (ci >> ps) != (bi >> (ps - s)) or (cj >> ps) != (bj >> (ps - s)):
                        level += 1
        if hit < 0.0:
            out[k] = t_max
        elif hit < t_min:
            out[k] = t_min
        else:
            out[k] = hit
    return True


# ------------------------------------------------------------------------ the grid
@dataclass(frozen=True, eq=False)
class TerrainGrid:
    """A height map packed for the ray kernel, with its max-height pyramid.

    Built once per :class:`HeightMap` (see :func:`terrain_grid`) and shared by every
    sensor on it. The map's heights must not be changed in place afterwards.
    """

    heights: np.ndarray  # (ny, nx) float32 [m], the map's own array
    level_max: np.ndarray  # flat float32 [m]: max vertex height of each pyramid block
    level_meta: np.ndarray  # (levels, 4) int64: shift, blocks along x, along y, offset
    grid: np.ndarray  # (5,) float64: x0, y0, cell, hmin, hmax

    @classmethod
    def build(cls, hm: HeightMap, shifts: tuple[int, ...] = _LEVEL_SHIFTS) -> "TerrainGrid":
        """Pack ``hm`` with a pyramid of ``2**shift``-cell blocks per level, finest first."""
        if not shifts or any(s < 1 for s in shifts) or any(b <= a for a, b in zip(shifts, shifts[1:])):
            raise ValueError(f"pyramid shifts must be positive and strictly increasing, got {shifts}")
        h = hm.heights
        # Max over each cell's four vertices; a block's max is the max of its cells',
        # so it bounds every triangle in the block, edges included.
        cmax = np.maximum(np.maximum(h[:-1, :-1], h[:-1, 1:]), np.maximum(h[1:, :-1], h[1:, 1:]))
        chunks: list[np.ndarray] = []
        meta: list[tuple[int, int, int, int]] = []
        offset = 0
        for s in shifts:
            b = 1 << s
            ncy, ncx = cmax.shape
            nby, nbx = -(-ncy // b), -(-ncx // b)
            padded = np.full((nby * b, nbx * b), -np.inf, np.float32)
            padded[:ncy, :ncx] = cmax
            level = padded.reshape(nby, b, nbx, b).max(axis=(1, 3))
            chunks.append(level.ravel())
            meta.append((s, nbx, nby, offset))
            offset += level.size
        level_max = np.ascontiguousarray(np.concatenate(chunks).astype(np.float32))
        level_meta = np.asarray(meta, dtype=np.int64).reshape(len(shifts), 4)
        grid = np.array([hm.origin[0], hm.origin[1], hm.cell, float(h.min()), float(h.max())], np.float64)
        return cls(h, level_max, level_meta, grid)

    def trace(self, dirs_body: np.ndarray, pose: np.ndarray, t_min: float, t_max: float, out: np.ndarray) -> None:
        """Run the kernel; raises on a non-finite pose."""
        ok = _trace_batch(self.heights, self.level_max, self.level_meta, self.grid, dirs_body, pose, t_min, t_max, out)
        if not ok:
            raise ValueError(f"sensor pose is not finite: pos={pose[3]}, R={pose[:3].tolist()}; check the rover state")


_GRIDS: "weakref.WeakKeyDictionary[HeightMap, TerrainGrid]" = weakref.WeakKeyDictionary()


def terrain_grid(hm: HeightMap) -> TerrainGrid:
    """The (cached) :class:`TerrainGrid` of ``hm``, built on first use."""
    g = _GRIDS.get(hm)
    if g is None:
        g = TerrainGrid.build(hm)
        _GRIDS[hm] = g
    return g


# -------------------------------------------------------------------------- helpers
def _pose_buffer(pos: np.ndarray, R: np.ndarray, mount: np.ndarray, buf: np.ndarray) -> np.ndarray:
    # One (5, 3) float64 array carries the pose into the kernel: fewer arguments
    # make numba's dispatch cheaper, and the buffer is reused between calls.
    buf[:3] = R
    buf[3] = pos
    buf[4] = mount
    return buf


def _check_out(out: np.ndarray, shape: tuple[int, ...]) -> None:
    # The kernel writes through a flat view: a wrong dtype would make numba compile
    # another specialisation, and a non-contiguous array would be written via a copy.
    if out.dtype != np.float32 or out.shape != shape or not out.flags.c_contiguous:
        raise ValueError(
            f"out must be a C-contiguous float32 array of shape {shape}, got "
            f"{out.dtype} {out.shape}{'' if out.flags.c_contiguous else ' (not contiguous)'}"
        )


def _sensor_origin(pos: np.ndarray, R: np.ndarray, mount: np.ndarray) -> np.ndarray:
    return np.asarray(pos, np.float64) + np.asarray(R, np.float64) @ mount


def _map_entry(hm: HeightMap, origin: np.ndarray, dirs: np.ndarray, t_max: float) -> np.ndarray:
    """[t] where each ray first lies over the map's x-y extent; inf if never within t_max."""
    xmin, xmax, ymin, ymax = hm.extent
    t0 = np.zeros(len(dirs))
    t1 = np.full(len(dirs), float(t_max))
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, (lo, hi) in enumerate(((xmin, xmax), (ymin, ymax))):
            d = dirs[:, axis]
            o = origin[axis]
            ta = (lo - o) / d
            tb = (hi - o) / d
            moving = d != 0.0
            t0 = np.where(moving, np.maximum(t0, np.minimum(ta, tb)), t0)
            t1 = np.where(moving, np.minimum(t1, np.maximum(ta, tb)), t1)
            if not (lo <= o <= hi):
                t0 = np.where(moving, t0, np.inf)
    return np.where(t0 <= t1, t0, np.inf)


def _bullet_rays(client: int, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Hit fraction of each segment ``starts → ends`` through ``rayTestBatch``; NaN for none."""
    from .world import p  # imported there with its stdout banner silenced

    batch = int(getattr(p, "MAX_RAY_INTERSECTION_BATCH_SIZE", 16384))  # 16384 in PyBullet 3.2
    frac = np.full(len(starts), np.nan)
    for k in range(0, len(starts), batch):
        hits = p.rayTestBatch(starts[k : k + batch].tolist(), ends[k : k + batch].tolist(), physicsClientId=client)
        for m, hit in enumerate(hits):
            if hit[0] >= 0:
                frac[k + m] = hit[2]
    return frac


def _bullet_first_crossing(client: int, origin: np.ndarray, dirs: np.ndarray, t_max: float) -> np.ndarray:
    """[t] of the first terrain crossing of each ray ``origin + t·dirs`` in Bullet; NaN for none.

    Bullet's heightfield raycast accelerator (``ProcessVBoundsAction`` in
    btHeightfieldTerrainShape.cpp, PyBullet 3.2.x) tests ``enterPos[1]`` - the
    grid y coordinate - where it means the entry *height*, so it drops any 16-cell
    chunk that a rising ray leaves above the chunk's top, the chunk the ray hits
    included. Falling and level rays are unaffected, so a rising ray is cast
    backwards, from its far end to the sensor, which finds its last crossing; casting
    again from just before each crossing found walks back to the first one.

    The same line's second test drops chunks that a ray leaves below the chunk's
    lowest height while the grid y of its entry is below that height too; that needs
    heights above the row index (tall positive DEM values), so compare on maps with
    heights near zero (``with_heights(h - h.mean())``).
    """
    n = len(dirs)
    starts = np.broadcast_to(origin, (n, 3))
    t = _bullet_rays(client, starts, origin + dirs * t_max) * t_max
    rising = np.flatnonzero(dirs[:, 2] > 0.0)
    t[rising] = np.nan
    reach = np.full(len(rising), float(t_max))  # search [0, reach] backwards
    for _ in range(64):  # a crossing per round; rays cross a few times at most
        if len(rising) == 0:
            break
        far = origin + dirs[rising] * reach[:, None]
        frac = _bullet_rays(client, far, np.broadcast_to(origin, far.shape))
        found = ~np.isnan(frac)
        th = reach[found] * (1.0 - frac[found])
        t[rising[found]] = th
        # Step just short of the crossing so the next cast looks only before it.
        rising, reach = rising[found], th * (1.0 - 1e-9) - 1e-9
        keep = reach > 0.0
        rising, reach = rising[keep], reach[keep]
    return t


def _trace_reference(
    client: int, hm: HeightMap, origin: np.ndarray, dirs: np.ndarray, t_min: float, t_max: float
) -> np.ndarray:
    """[t] returns of rays ``origin + t·dirs`` through Bullet, with the fast path's rules."""
    th = _bullet_first_crossing(client, origin, dirs, t_max)
    t = np.where(np.isnan(th), t_max, np.maximum(th, t_min))

    # A ray that begins under the surface (origin below ground, or entering the map
    # beneath it) returns where it begins. Bullet would instead report where it comes
    # out, or nothing, so probe the surface height there with a vertical ray.
    t_start = _map_entry(hm, origin, dirs, t_max)
    idx = np.flatnonzero(np.isfinite(t_start) & (t_start > 0.0))  # rays entering from outside
    pts = np.vstack([origin[None, :], origin + dirs[idx] * t_start[idx, None]])
    lo, hi = float(hm.heights.min()), float(hm.heights.max())
    # Entry points lie on the map's border, where a vertical probe can slip past the
    # heightfield's edge: probe a hair (1e-6 cells) inside.
    xmin, xmax, ymin, ymax = hm.extent
    eps = 1e-6 * hm.cell
    xy = np.column_stack([np.clip(pts[:, 0], xmin + eps, xmax - eps), np.clip(pts[:, 1], ymin + eps, ymax - eps)])
    top = np.column_stack([xy, np.full(len(pts), hi + 1.0)])
    bottom = np.column_stack([xy, np.full(len(pts), lo - 1.0)])
    frac = _bullet_rays(client, top, bottom)
    surface = np.where(np.isnan(frac), -np.inf, top[:, 2] + frac * (bottom[:, 2] - top[:, 2]))
    below = pts[:, 2] <= surface  # [0]: the sensor origin
    below[0] &= bool(hm.contains(origin[0], origin[1]))  # no terrain under an origin off the map
    if below[0]:
        t[t_start == 0.0] = max(0.0, t_min)
    sub = idx[below[1:]]
    t[sub] = np.maximum(t_start[sub], t_min)
    return t


# --------------------------------------------------------------------------- lidar
class _RaySensor:
    """What the lidar and the depth camera share: a mount on the chassis, body-frame ray
    directions (``directions_body``, set by the subclass) and range limits, traced
    against the height map's max-height pyramid by one kernel."""

    what = "sensor"
    directions_body: np.ndarray

    def __init__(self, cfg, hm: HeightMap) -> None:
        if not (0.0 <= cfg.range_min_m < cfg.range_max_m):
            raise ValueError(
                f"{self.what} range must satisfy 0 <= range_min_m < range_max_m, got "
                f"[{cfg.range_min_m}, {cfg.range_max_m}] m"
            )
        self.cfg = cfg
        self.hm = hm
        self._grid = terrain_grid(hm)
        self.mount: np.ndarray = np.array([cfg.mount_forward_m, 0.0, cfg.mount_height_m])
        self._pose = np.empty((5, 3))
        self._r_min, self._r_max = float(cfg.range_min_m), float(cfg.range_max_m)  # one kernel specialisation

    def origin(self, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """World position (3,) of the sensor's centre."""
        return _sensor_origin(pos, R, self.mount)

    def directions(self, R: np.ndarray) -> np.ndarray:
        """World ray directions (rays, 3)."""
        return self.directions_body @ np.asarray(R, np.float64).T

    def _trace(self, pos: np.ndarray, R: np.ndarray, out_flat: np.ndarray) -> None:
        pose = _pose_buffer(pos, R, self.mount, self._pose)
        self._grid.trace(self.directions_body, pose, self._r_min, self._r_max, out_flat)

    def _reference(self, client: int, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        o = self.origin(pos, R)
        t = _trace_reference(client, self.hm, o, self.directions(R), self.cfg.range_min_m, self.cfg.range_max_m)
        return t.astype(np.float32)


class Lidar(_RaySensor):
    """A 2D scanning lidar in the rover's body plane (SICK LMS100-like, paper §3.2).

    Beam ``k`` points at azimuth ``angles[k] = -fov/2 + k·fov/(beams-1)`` in the body
    x-y plane, counter-clockwise seen from above: beam 0 to the right (-90°), the
    last beam to the left (+90°). With 180 beams over 180° the step is 180/179° and
    beams 89 and 90 straddle straight ahead at ∓0.503°; the scan is mirror-symmetric
    (beam k and beam beams-1-k). The scan plane tilts with the rover.

    Args:
        cfg: beams, field of view, range limits and mount.
        hm: the terrain; its max-height pyramid is built on first use and shared.

    Attributes:
        angles: (beams,) beam azimuths [rad] in the body x-y plane.
        directions_body: (beams, 3) unit beam directions in the body frame.
        mount: (3,) scan centre in the body frame [m].
    """

    what = "lidar"

    def __init__(self, cfg: LidarConfig, hm: HeightMap) -> None:
        if cfg.beams < 1:
            raise ValueError(f"lidar.beams must be at least 1, got {cfg.beams}")
        super().__init__(cfg, hm)
        half = math.radians(cfg.fov_deg) / 2.0
        self.angles: np.ndarray = np.linspace(-half, half, cfg.beams) if cfg.beams > 1 else np.zeros(1)
        # Unit directions in the body frame, computed once.
        self.directions_body: np.ndarray = np.ascontiguousarray(
            np.column_stack([np.cos(self.angles), np.sin(self.angles), np.zeros(cfg.beams)])
        )

    def scan(self, pos: np.ndarray, R: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Ranges [m] of one scan, traced against the height map.

        Args:
            pos: chassis position (3,) [m], world.
            R: chassis rotation (3, 3), body → world.
            out: optional float32 (beams,) array to write into.

        Returns:
            float32 (beams,) ranges in [range_min, range_max]; misses read range_max.
        """
        if out is None:
            out = np.empty(self.cfg.beams, np.float32)
        else:
            _check_out(out, (self.cfg.beams,))
        self._trace(pos, R, out)
        return out

    def endpoints(self, pos: np.ndarray, R: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """World points (beams, 3) at each beam's range (misses at range_max), for the viewer."""
        o = self.origin(pos, R)
        return o + self.directions(R) * np.asarray(ranges, np.float64)[:, None]

    def scan_reference(self, client: int, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The same scan through ``pybullet.rayTestBatch`` (slow; tests and checks).

        ``client`` must hold the terrain body of :func:`world.create_terrain_body` for
        this map; rays return at the first body they hit, so other bodies in the
        client (the rover itself) would occlude.
        """
        return self._reference(client, pos, R)


# --------------------------------------------------------------------- depth camera
class DepthCamera(_RaySensor):
    """A pinhole depth camera (Kinect-v1-like, paper §3.2) on the rover's front.

    The optical axis is body x tilted down by ``tilt_deg`` about body y; image x runs
    to the rover's right, image row 0 is the top. Pixel (r, c) looks along
    ``axis + xc·right + yr·up`` with ``xc = tan(hfov/2)·((2c + 1)/width - 1)`` and
    ``yr = tan(vfov/2)·(1 - (2r + 1)/height)`` (pixel centres). Depth is z-depth,
    measured along the optical axis as a Kinect reports it, and the range limits apply
    to it: a return deeper than ``range_max`` is a miss (reads ``range_max``), one
    nearer than ``range_min`` reads ``range_min``.

    Args:
        cfg: resolution, field of view, tilt, range limits and mount.
        hm: the terrain; its max-height pyramid is built on first use and shared.

    Attributes:
        directions_body: (height·width, 3) pixel directions in the body frame, row-major
            from the top-left pixel, scaled to unit component along the optical axis.
        axis_body: (3,) unit optical axis in the body frame.
        mount: (3,) optical centre in the body frame [m].
    """

    what = "depth"

    def __init__(self, cfg: DepthConfig, hm: HeightMap) -> None:
        if cfg.width < 1 or cfg.height < 1:
            raise ValueError(f"depth image must be at least 1×1 px, got {cfg.width}×{cfg.height}")
        if not (0.0 < cfg.hfov_deg < 180.0 and 0.0 < cfg.vfov_deg < 180.0):
            raise ValueError(f"depth fov must be in (0, 180) deg, got {cfg.hfov_deg}×{cfg.vfov_deg}")
        super().__init__(cfg, hm)
        tau = math.radians(cfg.tilt_deg)
        axis = np.array([math.cos(tau), 0.0, -math.sin(tau)])
        up = np.array([math.sin(tau), 0.0, math.cos(tau)])
        right = np.array([0.0, -1.0, 0.0])
        xc = math.tan(math.radians(cfg.hfov_deg) / 2.0) * ((2.0 * np.arange(cfg.width) + 1.0) / cfg.width - 1.0)
        yr = math.tan(math.radians(cfg.vfov_deg) / 2.0) * (1.0 - (2.0 * np.arange(cfg.height) + 1.0) / cfg.height)
        d = axis[None, None, :] + xc[None, :, None] * right + yr[:, None, None] * up
        # Body-frame directions with unit component along the axis, so the ray
        # parameter *is* the z-depth: one kernel serves lidar and camera.
        self.directions_body: np.ndarray = np.ascontiguousarray(d.reshape(-1, 3))
        self.axis_body: np.ndarray = axis
        self._scale = 255.0 / (cfg.range_max_m - cfg.range_min_m)

    def frame(self, pos: np.ndarray, R: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """One depth image [m], traced against the height map.

        Args:
            pos: chassis position (3,) [m], world.
            R: chassis rotation (3, 3), body → world.
            out: optional float32 (height, width) C-contiguous array to write into.

        Returns:
            float32 (height, width) z-depth in [range_min, range_max]; misses read range_max.
        """
        if out is None:
            out = np.empty((self.cfg.height, self.cfg.width), np.float32)
        else:
            _check_out(out, (self.cfg.height, self.cfg.width))
        self._trace(pos, R, out.reshape(-1))
        return out

    def frame_reference(self, client: int, pos: np.ndarray, R: np.ndarray) -> np.ndarray:
        """The same frame through ``pybullet.rayTestBatch`` (slow; tests and checks).

        ``client`` must hold the terrain body of :func:`world.create_terrain_body`.
        """
        return self._reference(client, pos, R).reshape(self.cfg.height, self.cfg.width)

    def points(self, pos: np.ndarray, R: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points (height, width, 3) of a depth image (misses at range_max), for the viewer."""
        d = self.directions(R).reshape(self.cfg.height, self.cfg.width, 3)
        return self.origin(pos, R) + d * np.asarray(depth, np.float64)[..., None]

    def encode(self, depth: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Depth [m] → uint8, linear: 0 = range_min (0.1 m) … 255 = range_max (10 m).

        Values outside the range are clipped; the mapping is monotone.
        """
        code = (np.asarray(depth, np.float32) - np.float32(self.cfg.range_min_m)) * np.float32(self._scale)
        np.clip(code, 0.0, 255.0, out=code)
        np.rint(code, out=code)
        if out is None:
            return code.astype(np.uint8)
        out[...] = code
        return out
