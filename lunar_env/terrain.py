"""The height map: the one terrain that physics, sensors, planner and viewer read.

Grid convention: ``heights[j, i]`` is the height [m] at world
``x = origin[0] + i * cell``, ``y = origin[1] + j * cell`` (row ``j`` runs along +y,
column ``i`` along +x). Heights are float32 metres; world z is the height itself.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class TerrainError(ValueError):
    """A height map or DEM cannot be used; the message names the problem and the fix."""


@dataclass(frozen=True)
class Provenance:
    """Where a height map came from, shown in the viewer and CLI."""

    source: str  # file path / URL of a real DEM, or "procedural"
    kind: str = "procedural"  # "procedural", "real", or "real+procedural" (DEM with detail added)
    resolution_m: float = 0.0  # [m/px] native resolution of the source
    vertical_scale: float = 1.0  # [-] heights multiplied by this
    horizontal_scale: float = 1.0  # [-] cell size multiplied by this
    nodata_fraction: float = 0.0  # [-] fraction of cells that were no-data and got filled
    seed: int | None = None  # procedural seed, if any
    notes: tuple[str, ...] = ()  # processing steps, in order (crop, resample, detail ...)
    counts: dict[str, int] = field(default_factory=dict)  # e.g. {"craters": 812, "rocks": 640}

    def with_note(self, note: str, **changes: Any) -> "Provenance":
        return dataclasses.replace(self, notes=self.notes + (note,), **changes)

    def describe(self) -> str:
        """One line for humans: never presents procedural terrain as real data."""
        label = {
            "procedural": "procedural terrain (not real data)",
            "real": "real DEM",
            "real+procedural": "real DEM with procedural detail added",
        }.get(self.kind, self.kind)
        parts = [f"{label}: {self.source}"]
        if self.resolution_m:
            parts.append(f"{self.resolution_m:g} m/px native")
        if self.vertical_scale != 1.0 or self.horizontal_scale != 1.0:
            parts.append(f"scaled h×{self.horizontal_scale:g} v×{self.vertical_scale:g}")
        if self.nodata_fraction:
            parts.append(f"{100 * self.nodata_fraction:.2f}% no-data filled")
        if self.seed is not None:
            parts.append(f"seed {self.seed}")
        return ", ".join(parts)


@dataclass(frozen=True, eq=False)
class HeightMap:
    """A regular grid of heights with its cell size, origin and provenance."""

    heights: np.ndarray  # (ny, nx) float32 [m]
    cell: float  # [m] grid spacing
    origin: tuple[float, float] = (0.0, 0.0)  # [m] world (x, y) of heights[0, 0]
    provenance: Provenance = field(default_factory=lambda: Provenance("procedural"))

    def __post_init__(self) -> None:
        h = np.asarray(self.heights)
        if h.ndim != 2:
            raise TerrainError(
                f"height map must be a 2-D array, got {h.ndim}-D with shape {h.shape}; "
                "pass one band of the DEM"
            )
        if h.shape[0] < 2 or h.shape[1] < 2:
            raise TerrainError(f"height map needs at least 2×2 cells, got {h.shape}")
        if not np.issubdtype(h.dtype, np.number):
            raise TerrainError(f"heights must be numeric, got dtype {h.dtype}")
        h = h.astype(np.float32, copy=False)
        bad = ~np.isfinite(h)
        if bad.any():
            raise TerrainError(
                f"height map has {int(bad.sum())} NaN/inf cells of {h.size}; "
                "fill no-data first (the DEM readers do this with fill='nearest')"
            )
        if not (math.isfinite(self.cell) and self.cell > 0):
            raise TerrainError(f"cell size must be a positive number of metres, got {self.cell}")
        object.__setattr__(self, "heights", np.ascontiguousarray(h))
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape  # type: ignore[return-value]

    @property
    def nx(self) -> int:
        return self.heights.shape[1]

    @property
    def ny(self) -> int:
        return self.heights.shape[0]

    @property
    def size_m(self) -> tuple[float, float]:
        """[m] (width along x, height along y) spanned by the cell centres."""
        return ((self.nx - 1) * self.cell, (self.ny - 1) * self.cell)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """[m] (xmin, xmax, ymin, ymax)."""
        x0, y0 = self.origin
        w, h = self.size_m
        return (x0, x0 + w, y0, y0 + h)

    def contains(self, x: Any, y: Any, margin: float = 0.0) -> np.ndarray | bool:
        xmin, xmax, ymin, ymax = self.extent
        x = np.asarray(x)
        y = np.asarray(y)
        inside = (x >= xmin + margin) & (x <= xmax - margin) & (y >= ymin + margin) & (y <= ymax - margin)
        return bool(inside) if inside.ndim == 0 else inside

    def xy_of_index(self, i: Any, j: Any) -> tuple[np.ndarray, np.ndarray]:
        return self.origin[0] + np.asarray(i) * self.cell, self.origin[1] + np.asarray(j) * self.cell

    def index_of_xy(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Nearest cell indices (i, j), clipped to the grid."""
        i = np.rint((np.asarray(x) - self.origin[0]) / self.cell).astype(np.int64)
        j = np.rint((np.asarray(y) - self.origin[1]) / self.cell).astype(np.int64)
        return np.clip(i, 0, self.nx - 1), np.clip(j, 0, self.ny - 1)

    # ----------------------------------------------------------------- sampling
    def _cell_coords(self, x: Any, y: Any):
        fx = (np.asarray(x, dtype=np.float64) - self.origin[0]) / self.cell
        fy = (np.asarray(y, dtype=np.float64) - self.origin[1]) / self.cell
        fx = np.clip(fx, 0.0, self.nx - 1.0)
        fy = np.clip(fy, 0.0, self.ny - 1.0)
        i0 = np.minimum(np.floor(fx).astype(np.int64), self.nx - 2)
        j0 = np.minimum(np.floor(fy).astype(np.int64), self.ny - 2)
        return i0, j0, fx - i0, fy - j0

    def _corners(self, x: Any, y: Any):
        """Corner heights of the cells under (x, y), the position inside them, and which triangle."""
        i0, j0, tx, ty = self._cell_coords(x, y)
        h = self.heights
        h00 = h[j0, i0].astype(np.float64)
        corners = (h00, h[j0, i0 + 1], h[j0 + 1, i0], h[j0 + 1, i0 + 1])
        return corners, tx, ty, tx + ty <= 1.0

    def height_at(self, x: Any, y: Any) -> np.ndarray | float:
        """Height [m] at world (x, y); points outside are clamped to the edge.

        Each cell is two triangles split along the diagonal from (i+1, j) to (i, j+1),
        the triangulation Bullet's heightfield uses, so the sensors, the kinematic mode
        and PyBullet's contact all see the very same surface.
        """
        (h00, h10, h01, h11), tx, ty, lower = self._corners(x, y)
        z = np.where(
            lower,
            h00 + (h10 - h00) * tx + (h01 - h00) * ty,
            h11 + (h01 - h11) * (1.0 - tx) + (h10 - h11) * (1.0 - ty),
        )
        return float(z) if np.ndim(z) == 0 else z

    def gradient_at(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) of the triangulated surface at world (x, y)."""
        (h00, h10, h01, h11), _, _, lower = self._corners(x, y)
        gx = np.where(lower, h10 - h00, h11 - h01) / self.cell
        gy = np.where(lower, h01 - h00, h11 - h10) / self.cell
        return gx, gy

    def normal_at(self, x: Any, y: Any) -> np.ndarray:
        """Unit surface normal(s) at world (x, y); shape (..., 3), z up."""
        gx, gy = self.gradient_at(x, y)
        n = np.stack([-np.asarray(gx), -np.asarray(gy), np.ones_like(np.asarray(gx, dtype=np.float64))], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    # --------------------------------------------------------------------- maps
    def slope_deg(self) -> np.ndarray:
        """Slope [deg] of every cell, from central differences."""
        gy, gx = np.gradient(self.heights.astype(np.float64), self.cell)
        return np.degrees(np.arctan(np.hypot(gx, gy))).astype(np.float32)

    def roughness(self, window_m: float = 1.0) -> np.ndarray:
        """Roughness [m]: standard deviation of heights about their local mean in a window."""
        from scipy.ndimage import uniform_filter

        w = max(3, int(round(window_m / self.cell)) | 1)
        h = self.heights.astype(np.float64)
        mean = uniform_filter(h, w, mode="nearest")
        sq = uniform_filter(h * h, w, mode="nearest")
        return np.sqrt(np.maximum(sq - mean * mean, 0.0)).astype(np.float32)

    # ----------------------------------------------------------- transformations
    def crop(self, xmin: float, xmax: float, ymin: float, ymax: float) -> "HeightMap":
        """Sub-map covering world [xmin, xmax] × [ymin, ymax] (snapped to cells)."""
        i0 = int(math.floor((xmin - self.origin[0]) / self.cell + 1e-9))
        i1 = int(math.ceil((xmax - self.origin[0]) / self.cell - 1e-9))
        j0 = int(math.floor((ymin - self.origin[1]) / self.cell + 1e-9))
        j1 = int(math.ceil((ymax - self.origin[1]) / self.cell - 1e-9))
        i0, j0 = max(i0, 0), max(j0, 0)
        i1, j1 = min(i1, self.nx - 1), min(j1, self.ny - 1)
        if i1 - i0 < 1 or j1 - j0 < 1:
            raise TerrainError(
                f"crop [{xmin}, {xmax}] × [{ymin}, {ymax}] m is outside the map's extent "
                f"{tuple(round(v, 2) for v in self.extent)} m"
            )
        sub = self.heights[j0 : j1 + 1, i0 : i1 + 1].copy()
        x0, y0 = self.xy_of_index(i0, j0)
        return HeightMap(
            sub,
            self.cell,
            (float(x0), float(y0)),
            self.provenance.with_note(f"crop x[{xmin:g},{xmax:g}] y[{ymin:g},{ymax:g}] m"),
        )

    def resample(self, cell: float, memory_budget_mb: float | None = None) -> "HeightMap":
        """Bilinear resampling to a new cell size [m] over the same extent."""
        if not (cell > 0):
            raise TerrainError(f"resample cell must be positive, got {cell}")
        w, h = self.size_m
        nx = int(math.floor(w / cell + 1e-9)) + 1
        ny = int(math.floor(h / cell + 1e-9)) + 1
        if memory_budget_mb is not None:
            check_memory(nx, ny, memory_budget_mb, f"resampling to {cell:g} m cells")
        if nx < 2 or ny < 2:
            raise TerrainError(f"resampling a {w:g}×{h:g} m map to {cell:g} m cells leaves fewer than 2×2 cells")
        xs = self.origin[0] + np.arange(nx) * cell
        ys = self.origin[1] + np.arange(ny) * cell
        out = np.empty((ny, nx), dtype=np.float32)
        for j0 in range(0, ny, 256):  # in bands, to bound temporary memory
            yy, xx = np.meshgrid(ys[j0 : j0 + 256], xs, indexing="ij")
            out[j0 : j0 + 256] = self.height_at(xx, yy)
        return HeightMap(out, cell, self.origin, self.provenance.with_note(f"resample {self.cell:g}→{cell:g} m"))

    def scale(self, horizontal: float = 1.0, vertical: float = 1.0) -> "HeightMap":
        """Scale the map: cell size × ``horizontal``, heights × ``vertical`` (paper §3.1 "scaled down")."""
        if not (horizontal > 0 and math.isfinite(horizontal)):
            raise TerrainError(f"horizontal scale must be positive, got {horizontal}")
        if not math.isfinite(vertical):
            raise TerrainError(f"vertical scale must be finite, got {vertical}")
        prov = self.provenance.with_note(
            f"scale h×{horizontal:g} v×{vertical:g}",
            horizontal_scale=self.provenance.horizontal_scale * horizontal,
            vertical_scale=self.provenance.vertical_scale * vertical,
        )
        return HeightMap(
            self.heights * np.float32(vertical),
            self.cell * horizontal,
            (self.origin[0] * horizontal, self.origin[1] * horizontal),
            prov,
        )

    def centered(self) -> "HeightMap":
        """Same map with its origin moved so the map centre is world (0, 0)."""
        w, h = self.size_m
        return dataclasses.replace(self, origin=(-w / 2.0, -h / 2.0))

    def with_heights(self, heights: np.ndarray, note: str | None = None) -> "HeightMap":
        prov = self.provenance.with_note(note) if note else self.provenance
        return HeightMap(heights, self.cell, self.origin, prov)

    # --------------------------------------------------------------- statistics
    def stats(self) -> dict[str, Any]:
        """Summary figures printed by ``lunar-demo terrain``."""
        s = self.slope_deg()
        h = self.heights
        w, hh = self.size_m
        return {
            "shape": [int(self.ny), int(self.nx)],
            "cell_m": float(self.cell),
            "size_m": [float(w), float(hh)],
            "height_min_m": float(h.min()),
            "height_max_m": float(h.max()),
            "height_mean_m": float(h.mean()),
            "slope_mean_deg": float(s.mean()),
            "slope_p50_deg": float(np.percentile(s, 50)),
            "slope_p90_deg": float(np.percentile(s, 90)),
            "slope_p95_deg": float(np.percentile(s, 95)),
            "slope_p99_deg": float(np.percentile(s, 99)),
            "slope_max_deg": float(s.max()),
            "craters": int(self.provenance.counts.get("craters", 0)),
            "rocks": int(self.provenance.counts.get("rocks", 0)),
            "nodata_fraction": float(self.provenance.nodata_fraction),
            "memory_mb": float(h.nbytes / 2**20),
            "provenance": self.provenance.describe(),
        }

    # --------------------------------------------------------------------- mesh
    def display_step(self, max_vertices: int = 250_000) -> int:
        """Stride that keeps a display mesh under ``max_vertices`` vertices."""
        return max(1, int(math.ceil(math.sqrt(self.nx * self.ny / max_vertices))))

    def to_mesh(self, step: int = 1, colour: str | None = "slope", slope_max_deg: float = 30.0):
        """A trimesh surface of the map, decimated by taking every ``step``-th cell.

        Args:
            step: stride for display decimation (1 = full resolution). The last row and
                column are always kept so the mesh covers the whole map.
            colour: "slope" (per-vertex slope colouring, 0..``slope_max_deg``),
                "elevation", or None.
        """
        import trimesh

        js = _strided(self.ny, step)
        is_ = _strided(self.nx, step)
        sub = self.heights[np.ix_(js, is_)]
        xs = self.origin[0] + is_ * self.cell
        ys = self.origin[1] + js * self.cell
        xx, yy = np.meshgrid(xs, ys)
        verts = np.column_stack([xx.ravel(), yy.ravel(), sub.ravel()]).astype(np.float32)
        faces = grid_faces(len(js), len(is_))
        colors = None
        if colour == "slope":
            colors = colormap(self.slope_deg()[np.ix_(js, is_)].ravel() / slope_max_deg)
        elif colour == "elevation":
            lo, hi = float(sub.min()), float(sub.max())
            colors = colormap((sub.ravel() - lo) / max(hi - lo, 1e-9), name="elevation")
        elif colour is not None:
            raise TerrainError(f"unknown mesh colouring {colour!r}; use 'slope', 'elevation' or None")
        return trimesh.Trimesh(vertices=verts, faces=faces, vertex_colors=colors, process=False)


def _strided(n: int, step: int) -> np.ndarray:
    idx = np.arange(0, n, max(1, int(step)))
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def grid_faces(rows: int, cols: int) -> np.ndarray:
    """Two counter-clockwise (upward-facing) triangles per grid cell, row-major vertices.

    Split along the (i+1, j)-(i, j+1) diagonal, as :meth:`HeightMap.height_at` and Bullet.
    """
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    v00 = (r * cols + c).ravel()
    v10 = v00 + 1  # +x
    v01 = v00 + cols  # +y
    v11 = v01 + 1
    return np.concatenate([np.column_stack([v00, v10, v01]), np.column_stack([v10, v11, v01])]).astype(np.int64)


# Colour ramps as (position, r, g, b) stops.
_RAMPS = {
    # slope: green (gentle) → yellow → red (steep), for "can the rover drive here?"
    "slope": [(0.0, 40, 120, 60), (0.33, 170, 200, 80), (0.66, 240, 180, 50), (1.0, 200, 40, 40)],
    # elevation: dark grey → light grey, regolith-like
    "elevation": [(0.0, 60, 60, 70), (0.5, 140, 135, 130), (1.0, 230, 225, 215)],
}


def colormap(values: np.ndarray, name: str = "slope") -> np.ndarray:
    """Map values in [0, 1] (clipped) to uint8 RGBA colours with a named ramp."""
    stops = np.array(_RAMPS[name], dtype=np.float64)
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    rgb = np.stack([np.interp(v, stops[:, 0], stops[:, k]) for k in (1, 2, 3)], axis=-1)
    rgba = np.concatenate([rgb, np.full(v.shape + (1,), 255.0)], axis=-1)
    return rgba.astype(np.uint8)


def check_memory(nx: int, ny: int, budget_mb: float, what: str) -> None:
    """Refuse a grid whose float32 heights would exceed ``budget_mb``."""
    need = nx * ny * 4 / 2**20
    if need > budget_mb:
        raise TerrainError(
            f"{what} needs a {ny}×{nx} grid ({need:.0f} MB of float32 heights), over the "
            f"memory budget of {budget_mb:g} MB; use a coarser cell size, crop the map, or "
            "raise terrain.memory_budget_mb"
        )


def flat(size_m: float, cell: float, height: float = 0.0) -> HeightMap:
    """A flat, centred square map (tests and golden kinematics)."""
    n = int(round(size_m / cell)) + 1
    return HeightMap(np.full((n, n), height, np.float32), cell, provenance=Provenance("flat", kind="procedural")).centered()


def from_function(size_m: float, cell: float, fn) -> HeightMap:
    """A centred square map with heights ``fn(x, y)`` (tests: planes, paraboloids)."""
    n = int(round(size_m / cell)) + 1
    xs = -size_m / 2 + np.arange(n) * cell
    xx, yy = np.meshgrid(xs, xs)
    return HeightMap(np.asarray(fn(xx, yy), np.float32), cell, (-size_m / 2, -size_m / 2), Provenance("analytic"))
