"""Seeded procedural lunar terrain: relief, craters, fBm roughness and rocks.

:func:`generate` builds a whole map from a :class:`~lunar_env.config.TerrainConfig`
recipe; :func:`add_detail` puts the rover-scale part of the same recipe (small
craters, roughness, rocks) on top of a real DEM resampled to rover scale.

Layers, in the order they are laid down, and the law behind each default:

1. Large-scale relief: Gaussian-spectrum noise (hills and swales), optional.
2. Craters from a cumulative size-frequency distribution (SFD)
   N(>D) = density_scale·k·D^-b per m² (Trask 1966 equilibrium: k = 10^-1.1 ≈ 0.079,
   b = 2), each a fresh-crater radial profile (flat floor, bowl, raised rim, outer
   flank; after Fassett & Thomson 2014) with depth/diameter ≈ 0.11 (Stopar et al.
   2017) and rim height ≈ 0.036·D (Pike 1977), made shallower by a random
   degradation that grows with age. Stamped oldest first.
3. fBm roughness by spectral synthesis, power spectrum ∝ k^-(2H+2) (Hurst H; lunar
   metre-scale H ≈ 0.7-0.9, Rosenburg et al. 2011).
4. Rocks from the rock SFD N(>D) = density_scale·k·D^-b (k = 0.0003, b = 2.482, the
   power law in :class:`~lunar_env.config.RockConfig`), baked in as half-ellipsoids.

A recipe may also hold a hazard course (:class:`~lunar_env.config.CourseConfig`,
:func:`hazard_course`): fresh craters stamped with the crater layer and rocks with
the rock layer, placed on and near a straight start-goal line through the map
centre, for a task that must swerve round them (the ``hazards`` stage).

Randomness: one :class:`numpy.random.SeedSequence` per map, spawned into one
independent stream per layer, so the same seed always gives the same map, and
switching one layer off (say ``rocks.density_scale = 0``) leaves the other layers'
draws as they were — a what-if changes only what it names.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import scipy.fft

from .config import CourseConfig, CraterConfig, RockConfig, TerrainConfig
from .craters import Craters, crater_profile, draw_craters, stamp_crater, stamp_craters
from .sfd import Extent, box_distance, check_sfd, expected_count, sample_power_law, scatter
from .terrain import HeightMap, Provenance, TerrainError, check_memory

__all__ = [
    "Course",
    "Craters",
    "Rocks",
    "add_detail",
    "crater_profile",
    "draw_craters",
    "draw_rocks",
    "expected_count",
    "fbm",
    "generate",
    "hazard_course",
    "relief",
    "sample_power_law",
    "stamp_crater",
    "stamp_craters",
    "stamp_rocks",
]

_box_distance = box_distance  # its old name, still used by tests/test_procedural.py

# A crater needs several pixels across before a DEM resolves its bowl; craters up to
# this many native DEM pixels are the ones add_detail supplies (larger ones are in
# the data already).
DETAIL_MAX_NATIVE_CELLS = 4.0  # [px]
# Layer streams of the seed's SeedSequence, fixed so each layer's draws never depend
# on the others' settings.
_STREAM_RELIEF, _STREAM_FBM, _STREAM_CRATERS, _STREAM_ROCKS = range(4)
# The hazard course's stream: a fifth child of the SeedSequence (of seed // 2, so that a
# seed pair shares one layout), split into heading, crater and rock sub-streams.
_STREAM_COURSE = 4
_COURSE_HEADING, _COURSE_CRATERS, _COURSE_ROCKS = range(3)
# Rejection sampling of a course hazard's position gives up after this many tries (the
# hazard is then left out: a crowded course keeps fewer, still isolated, hazards).
_COURSE_TRIES = 50
# [m] least clearance between a course rock and a course crater's rim or another rock.
_COURSE_ROCK_CLEARANCE = 0.5


# -------------------------------------------------------------------------- rocks
@dataclass(frozen=True)
class Rocks:
    """A rock population, one entry per rock."""

    x: np.ndarray  # [m] world x of the centre
    y: np.ndarray  # [m] world y of the centre
    diameter: np.ndarray  # [m]
    height: np.ndarray  # [m] height above the surface it sits on

    def __len__(self) -> int:
        return int(self.diameter.size)


def draw_rocks(cfg: RockConfig, rng: np.random.Generator, extent: Extent) -> Rocks:
    """Draw the rocks whose footprint reaches into ``extent`` = (xmin, xmax, ymin, ymax) [m].

    Same scheme as :func:`draw_craters`: a Poisson number over the extent grown by the
    largest rock's radius, uniform centres, then a cut to those that touch the window.
    """
    check_sfd("rocks", cfg.d_min, cfg.d_max, cfg.exponent, cfg.density_scale)
    xmin, xmax, ymin, ymax = extent
    # Rock SFD power law of RockConfig by default: k = 0.0003 per m², b = 2.482 (D in m).
    n, d, x, y = scatter(rng, cfg, extent, cfg.d_max / 2.0, "rocks", "raise terrain.rocks.d_min or lower density_scale")
    keep = box_distance(x, y, extent) < d / 2.0
    d, x, y = d[keep], x[keep], y[keep]
    return Rocks(x, y, d, cfg.height_ratio * d)


def stamp_rocks(heights: np.ndarray, cell: float, origin: tuple[float, float], rocks: Rocks) -> int:
    """Bake rocks into ``heights`` in place; returns how many touched the grid.

    Each rock is a half-ellipsoid of its diameter and height, sitting on the surface
    at its centre: h_new = max(h_old, base + bump), so on a slope it stands out
    downhill and is partly buried uphill. Rocks rest on the terrain as it was before
    any rock (not on each other), which makes the result independent of order and
    lets all rocks of one window size be stamped in one vectorised step.

    Centres are snapped to the nearest grid node so that the sampled peak is the
    rock's true height even for rocks of a cell or two (a shift of at most
    cell/√2, below the rover's scale at rover-scale cells).
    """
    ny, nx = heights.shape
    n = len(rocks)
    if n == 0:
        return 0
    ic = np.rint((rocks.x - origin[0]) / cell).astype(np.int64)
    jc = np.rint((rocks.y - origin[1]) / cell).astype(np.int64)
    base = heights[np.clip(jc, 0, ny - 1), np.clip(ic, 0, nx - 1)].astype(np.float64)
    radius = rocks.diameter / 2.0
    half = np.floor(radius / cell).astype(np.int64)  # window half-width in cells
    touched = np.zeros(n, dtype=bool)
    for w in np.unique(half):
        sel = np.flatnonzero(half == w)
        off = np.arange(-w, w + 1)
        dj, di = np.meshgrid(off, off, indexing="ij")
        dj, di = dj.ravel(), di.ravel()
        rho2 = ((di * cell) ** 2 + (dj * cell) ** 2)[None, :] / radius[sel, None] ** 2
        ii = ic[sel, None] + di[None, :]
        jj = jc[sel, None] + dj[None, :]
        ok = (rho2 < 1.0) & (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < ny)
        top = base[sel, None] + rocks.height[sel, None] * np.sqrt(np.maximum(1.0 - rho2, 0.0))
        np.maximum.at(heights, (jj[ok], ii[ok]), top[ok].astype(heights.dtype))
        touched[sel] = ok.any(axis=1)
    return int(touched.sum())


# -------------------------------------------------------------------- the course
@dataclass(frozen=True)
class Course:
    """A hazard course: a straight start-goal line and the craters and rocks on and near it."""

    start: tuple[float, float]  # [m] map-frame start end of the line
    goal: tuple[float, float]  # [m] map-frame goal end of the line
    heading: float  # [rad] direction from start to goal
    mirrored: bool  # the layout of seed - 1 with left and right swapped (odd seeds)
    craters: Craters  # map frame, fresh (degradation 0)
    rocks: Rocks  # map frame

    def lateral(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Signed distance [m] of points from the line, left of the start→goal direction positive."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        return -(np.asarray(x) - self.start[0]) * s + (np.asarray(y) - self.start[1]) * c

    def along(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Distance [m] of points along the line from its midpoint (start −L/2, goal +L/2)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        mx, my = 0.5 * (self.start[0] + self.goal[0]), 0.5 * (self.start[1] + self.goal[1])
        return (np.asarray(x) - mx) * c + (np.asarray(y) - my) * s


def _offset(rng: np.random.Generator, on_line: float, sd: float) -> float:
    """A lateral offset centred on the line: exactly 0 with probability ``on_line``, else N(0, sd)."""
    exact = rng.random() < on_line
    v = rng.normal(0.0, sd)  # drawn either way: one draw pattern whatever the outcome
    return 0.0 if exact else float(v)


def hazard_course(cfg: TerrainConfig, seed: int | None) -> Course | None:
    """The hazard course of recipe ``cfg`` on map seed ``seed`` (None when it has none).

    In the course frame (u along the line from −L/2 at the start to +L/2 at the
    goal, v to its left), every hazard keeps ``end_clearance_m`` from both ends, so
    start and goal sit on open ground. Craters (diameter uniform in [crater_d_min,
    crater_d_max], fresh: the :class:`~lunar_env.config.CraterConfig` depth/diameter
    and rim ratio with no degradation) are placed one by one, their centres at a
    uniform u and an offset v = 0 (share ``on_line_fraction``) or N(0, crater_offset_sd·R),
    at least ``crater_gap_m`` rim to rim from each other, so each stands alone and
    leaves a way between. Rocks follow, the same way, outside the craters. A hazard
    that finds no room in a few tries is left out.

    Mirroring: the layout is drawn from seed // 2, and an odd seed negates every v,
    so seeds 2k and 2k + 1 hold the same hazards on opposite sides of the line and
    no policy can do well by favouring one side. The course (heading included) is
    then turned by a heading drawn per seed pair (``rotate``) about the map centre.

    Args:
        cfg: the terrain recipe; its ``course`` says what to place.
        seed: the map seed, or None (a map of unknown seed: the unturned line, no hazards).

    Returns:
        The course in the map frame, or None if ``cfg.course.length_m`` is 0.
    """
    c: CourseConfig = cfg.course
    if c.length_m <= 0:
        return None
    if seed is None:
        return _course(c, 0.0, False, np.zeros((0, 6)), np.zeros((0, 3)), cfg)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise TerrainError(f"terrain seed must be a non-negative integer, got {seed!r}")
    root = np.random.SeedSequence(int(seed) // 2, spawn_key=(_STREAM_COURSE,))
    rng_heading, rng_craters, rng_rocks = (np.random.default_rng(s) for s in root.spawn(3))
    heading = float(rng_heading.uniform(-math.pi, math.pi)) if c.rotate else 0.0
    half = 0.5 * c.length_m
    lo, hi = -half + c.end_clearance_m, half - c.end_clearance_m

    cc = cfg.craters
    placed: list[tuple[float, float, float, float, float]] = []  # u, v, D, depth, rim
    for _ in range(c.craters):
        d = float(rng_craters.uniform(c.crater_d_min, c.crater_d_max))
        # Fresh rover-scale craters: d/D ≈ 0.10-0.13 (Stopar et al. 2017), rim 0.036·D (Pike 1977).
        depth = max(cc.depth_ratio + float(rng_craters.uniform(-cc.depth_ratio_jitter, cc.depth_ratio_jitter)), 0.0) * d
        rim = cc.rim_ratio * d
        r = 0.5 * d
        for _ in range(_COURSE_TRIES if hi - r > lo + r else 0):  # none fits a course this short
            u = float(rng_craters.uniform(lo + r, hi - r))
            v = _offset(rng_craters, c.on_line_fraction, c.crater_offset_sd * r)
            if all(math.hypot(u - q[0], v - q[1]) >= r + 0.5 * q[2] + c.crater_gap_m for q in placed):
                placed.append((u, v, d, depth, rim))
                break
    stones: list[tuple[float, float, float]] = []  # u, v, D
    for _ in range(c.rocks):
        d = float(rng_rocks.uniform(c.rock_d_min, c.rock_d_max))
        r = 0.5 * d
        for _ in range(_COURSE_TRIES if hi - r > lo + r else 0):
            u = float(rng_rocks.uniform(lo + r, hi - r))
            v = _offset(rng_rocks, c.on_line_fraction, c.rock_offset_sd_m)
            others = [(q[0], q[1], q[2]) for q in placed] + stones
            if all(math.hypot(u - q[0], v - q[1]) >= r + 0.5 * q[2] + _COURSE_ROCK_CLEARANCE for q in others):
                stones.append((u, v, d))
                break
    mirrored = int(seed) % 2 == 1
    crater_rows = np.array([(u, v, d, dep, rim, 0.0) for u, v, d, dep, rim in placed]).reshape(-1, 6)
    rock_rows = np.array(stones).reshape(-1, 3)
    if mirrored:
        crater_rows[:, 1] *= -1.0
        rock_rows[:, 1] *= -1.0
    return _course(c, heading, mirrored, crater_rows, rock_rows, cfg)


def _course(c: CourseConfig, heading: float, mirrored: bool, crater_rows: np.ndarray,
            rock_rows: np.ndarray, cfg: TerrainConfig) -> Course:
    """Turn course-frame (u, v) hazards into a map-frame :class:`Course`."""
    cs, sn = math.cos(heading), math.sin(heading)

    def to_map(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return cs * u - sn * v, sn * u + cs * v

    half = 0.5 * c.length_m
    cx, cy = to_map(crater_rows[:, 0], crater_rows[:, 1])
    n = len(crater_rows)
    craters = Craters(cx, cy, crater_rows[:, 2].copy(), crater_rows[:, 3].copy(), crater_rows[:, 4].copy(),
                      np.zeros(n), np.zeros(n))
    rx, ry = to_map(rock_rows[:, 0], rock_rows[:, 1])
    rocks = Rocks(rx, ry, rock_rows[:, 2].copy(), cfg.rocks.height_ratio * rock_rows[:, 2])
    return Course(start=(-half * cs, -half * sn), goal=(half * cs, half * sn), heading=heading,
                  mirrored=mirrored, craters=craters, rocks=rocks)


# ------------------------------------------------------------------ noise layers
def _spectral_field(rng: np.random.Generator, n: int, cell: float, amplitude_of_k) -> np.ndarray:
    """A real (n, n) Gaussian random field with radial amplitude spectrum ``amplitude_of_k``.

    Complex white noise is shaped in the frequency domain and inverse-transformed
    once (no forward FFT needed). The field is periodic over the n·cell domain, has
    zero mean, and is normalised to unit standard deviation over the domain.
    """
    ky = scipy.fft.fftfreq(n, d=cell).astype(np.float32)
    kx = scipy.fft.rfftfreq(n, d=cell).astype(np.float32)
    k = np.sqrt(ky[:, None] ** 2 + kx[None, :] ** 2)
    amp = amplitude_of_k(k).astype(np.float32)
    amp[0, 0] = 0.0  # zero mean
    spec = np.empty(k.shape, dtype=np.complex64)
    spec.real = rng.standard_normal(k.shape, dtype=np.float32)
    spec.imag = rng.standard_normal(k.shape, dtype=np.float32)
    spec *= amp
    field = scipy.fft.irfft2(spec, s=(n, n), workers=1)
    std = float(field.std())
    if std > 0:
        field /= np.float32(std)
    return field.astype(np.float32, copy=False)


def fbm(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cell: float,
    amplitude_m: float,
    hurst: float,
    max_wavelength_m: float,
    memory_budget_mb: float = 512.0,
) -> np.ndarray:
    """Fractional Brownian surface [m] by spectral synthesis, shape ``shape``.

    Power spectrum P(k) ∝ k^-(2H+2) (amplitude ∝ k^-(H+1)), the 2-D fBm law, with
    wavelengths above ``max_wavelength_m`` rolled off by a Gaussian high-pass
    1 − exp(−(k/k_min)²), k_min = 1/max_wavelength_m (k^(1−H) → 0 at k → 0, so no
    long-wavelength tilt). Its standard deviation is ``amplitude_m`` over the
    synthesis domain: the map itself, or a square of side max_wavelength_m (capped at
    four map sides) when that is longer, so a small map sees the wavelengths the
    recipe asks for rather than a periodic copy of itself.
    """
    ny, nx = shape
    if amplitude_m <= 0:
        return np.zeros(shape, np.float32)
    if not (0.0 < hurst <= 1.5):
        raise TerrainError(f"terrain.hurst must be in (0, 1.5] (lunar surface ≈ 0.7-0.9), got {hurst}")
    if not max_wavelength_m > 2 * cell:
        raise TerrainError(
            f"terrain.fbm_max_wavelength_m ({max_wavelength_m:g} m) must exceed two cells ({2 * cell:g} m)"
        )
    side = max(nx, ny)
    domain = max(side, min(int(math.ceil(max_wavelength_m / cell)) + 1, 4 * side))
    n = scipy.fft.next_fast_len(domain, real=True)
    need_mb = 4 * n * n * 4 / 2**20  # noise, spectrum and output: about 4 float32 n×n grids
    if need_mb > memory_budget_mb:
        raise TerrainError(
            f"fBm synthesis over a {n}×{n} domain needs about {need_mb:.0f} MB, over the memory "
            f"budget of {memory_budget_mb:g} MB; lower terrain.fbm_max_wavelength_m "
            f"({max_wavelength_m:g} m), use a coarser cell size, or raise terrain.memory_budget_mb"
        )
    k_min = 1.0 / max_wavelength_m
    expo = -(hurst + 1.0)

    def amplitude(k: np.ndarray) -> np.ndarray:
        kk = np.maximum(k, np.float32(1e-12))
        return kk**np.float32(expo) * (np.float32(1.0) - np.exp(-((kk / np.float32(k_min)) ** 2)))

    field = _spectral_field(rng, n, cell, amplitude)
    out = field[:ny, :nx]
    if domain == side:  # the map is the domain: make the map's own std exact
        out = out - out.mean()
        out = out / max(float(out.std()), 1e-30)
    return np.ascontiguousarray(out * np.float32(amplitude_m), dtype=np.float32)


def relief(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cell: float,
    amplitude_m: float,
    wavelength_m: float,
) -> np.ndarray:
    """Large smooth relief [m]: Gaussian-spectrum noise of typical wavelength ``wavelength_m``.

    Power P(k) ∝ exp(−(kλ)²/2), whose radial energy k·P(k) peaks at k = 1/λ. Being
    smooth, it is synthesised on a coarse grid (λ/8 cells) over the map plus λ on
    every side (so the FFT's periodicity does not tie opposite edges together), and
    interpolated bicubically onto the map. ``amplitude_m`` is its standard deviation
    over that domain.
    """
    ny, nx = shape
    if amplitude_m <= 0:
        return np.zeros(shape, np.float32)
    if not wavelength_m > 0:
        raise TerrainError(f"terrain.relief_wavelength_m must be positive, got {wavelength_m}")
    from scipy.interpolate import RectBivariateSpline

    span = max(nx, ny) * cell + 2.0 * wavelength_m
    # λ/8 resolves the spectrum; at most a quarter map side so a small map still gets
    # a few control points, and no more than 512 coarse cells (a λ far longer than the
    # map is a gentle tilt over it, and needs no finer grid).
    coarse = max(min(wavelength_m / 8.0, max(nx, ny) * cell / 4.0), cell, span / 512.0)
    n = scipy.fft.next_fast_len(int(math.ceil(span / coarse)) + 4, real=True)
    lam = np.float32(wavelength_m)
    field = _spectral_field(rng, n, coarse, lambda k: np.exp(-((k * lam) ** 2) / np.float32(4.0)))
    # Map node (i, j) sits at domain coordinate wavelength_m + i*cell.
    t = np.arange(n) * coarse
    spline = RectBivariateSpline(t, t, field.astype(np.float64), kx=3, ky=3)
    ys = wavelength_m + np.arange(ny) * cell
    xs = wavelength_m + np.arange(nx) * cell
    return (spline(ys, xs) * amplitude_m).astype(np.float32)


# ------------------------------------------------------------------- the recipes
def _streams(seed: int) -> list[np.random.Generator]:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise TerrainError(f"terrain seed must be a non-negative integer, got {seed!r}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(4)]


def _crater_note(cfg: CraterConfig, d_max: float, n: int) -> str:
    return (
        f"craters: N(>D) = {cfg.density_scale:g}×{cfg.density_k:g}·D^-{cfg.exponent:g} /m², "
        f"D {cfg.d_min:g}-{d_max:g} m, d/D {cfg.depth_ratio:g}±{cfg.depth_ratio_jitter:g}, "
        f"rim {cfg.rim_ratio:g}·D, floor {cfg.floor_ratio:g}·D, flank (r/R)^-{cfg.flank_exponent:g} "
        f"to {cfg.flank_extent:g}R, degradation ≤ {cfg.degradation_max:g}: {n} craters"
    )


def _rock_note(cfg: RockConfig, n: int) -> str:
    return (
        f"rocks: N(>D) = {cfg.density_scale:g}×{cfg.density_k:g}·D^-{cfg.exponent:g} /m², "
        f"D {cfg.d_min:g}-{cfg.d_max:g} m, height {cfg.height_ratio:g}·D: {n} rocks"
    )


def _course_note(c: CourseConfig, course: Course, counts: dict[str, int]) -> str:
    return (
        f"hazard course: {c.length_m:g} m line at heading {math.degrees(course.heading):.0f}°"
        f"{' (mirrored)' if course.mirrored else ''}, {counts['course_craters']} fresh craters "
        f"D {c.crater_d_min:g}-{c.crater_d_max:g} m, {counts['course_rocks']} rocks "
        f"D {c.rock_d_min:g}-{c.rock_d_max:g} m"
    )


def _fbm_note(cfg: TerrainConfig, max_wavelength: float) -> str:
    return f"fBm: σ {cfg.fbm_amplitude_m:g} m, H {cfg.hurst:g}, λ ≤ {max_wavelength:g} m"


def generate(cfg: TerrainConfig, seed: int) -> HeightMap:
    """A square procedural lunar map of side ``cfg.size_m`` at ``cfg.cell_m``, centred on (0, 0).

    Layers: relief, craters (oldest first), fBm roughness, rocks. The fBm goes on
    after the craters because it stands for the craters below d_min and the regolith
    texture, which are on average younger than the resolved craters; laid down first,
    every crater's cavity would erase it and leave glass-smooth floors.

    Args:
        cfg: the recipe.
        seed: non-negative integer; the same seed gives the same map, bit for bit.

    Returns:
        The height map, with provenance kind "procedural", the seed, crater and rock
        counts, and one note per layer.

    Raises:
        TerrainError: if the grid exceeds ``cfg.memory_budget_mb`` or a setting is invalid.
    """
    if not (cfg.size_m > 0 and cfg.cell_m > 0):
        raise TerrainError(f"terrain size_m and cell_m must be positive, got {cfg.size_m} and {cfg.cell_m}")
    n = int(round(cfg.size_m / cfg.cell_m)) + 1
    check_memory(n, n, cfg.memory_budget_mb, f"a procedural {cfg.size_m:g} m map at {cfg.cell_m:g} m cells")
    if n < 2:
        raise TerrainError(f"a {cfg.size_m:g} m map at {cfg.cell_m:g} m cells has fewer than 2×2 cells")
    rngs = _streams(seed)
    half = (n - 1) * cfg.cell_m / 2.0
    origin = (-half, -half)
    extent = (-half, half, -half, half)
    notes: list[str] = [f"procedural {cfg.size_m:g} m map at {cfg.cell_m:g} m cells, seed {seed}"]

    h = relief(rngs[_STREAM_RELIEF], (n, n), cfg.cell_m, cfg.relief_amplitude_m, cfg.relief_wavelength_m)
    if cfg.relief_amplitude_m > 0:
        notes.append(f"relief: σ {cfg.relief_amplitude_m:g} m, λ ≈ {cfg.relief_wavelength_m:g} m")

    c = cfg.craters
    n_craters = 0
    if c.density_scale > 0:
        craters = draw_craters(c, rngs[_STREAM_CRATERS], extent)
        n_craters = stamp_craters(h, cfg.cell_m, origin, craters, c)
        notes.append(_crater_note(c, c.d_max, n_craters))

    # The course's craters are the youngest (fresh): stamped over the crater field,
    # under the fBm like every resolved crater.
    course = hazard_course(cfg, seed)
    counts: dict[str, int] = {}
    if course is not None:
        counts["course_craters"] = stamp_craters(h, cfg.cell_m, origin, course.craters, c)

    if cfg.fbm_amplitude_m > 0:
        h += fbm(rngs[_STREAM_FBM], (n, n), cfg.cell_m, cfg.fbm_amplitude_m, cfg.hurst,
                 cfg.fbm_max_wavelength_m, cfg.memory_budget_mb)
        notes.append(_fbm_note(cfg, cfg.fbm_max_wavelength_m))

    r = cfg.rocks
    n_rocks = 0
    if r.density_scale > 0:
        rocks = draw_rocks(r, rngs[_STREAM_ROCKS], extent)
        n_rocks = stamp_rocks(h, cfg.cell_m, origin, rocks)
        notes.append(_rock_note(r, n_rocks))
    if course is not None:
        counts["course_rocks"] = stamp_rocks(h, cfg.cell_m, origin, course.rocks)
        notes.append(_course_note(cfg.course, course, counts))

    prov = Provenance(
        source="procedural",
        kind="procedural",
        resolution_m=cfg.cell_m,
        seed=int(seed),
        notes=tuple(notes),
        counts={"craters": n_craters + counts.get("course_craters", 0),
                "rocks": n_rocks + counts.get("course_rocks", 0), **counts},
    )
    return HeightMap(h, cfg.cell_m, origin, prov)


def add_detail(hm: HeightMap, cfg: TerrainConfig, seed: int) -> HeightMap:
    """Add rover-scale procedural detail to a real DEM resampled to rover scale.

    Only what the DEM cannot resolve is added, so nothing is counted twice:
    craters up to ``DETAIL_MAX_NATIVE_CELLS`` native pixels across
    (d_max = min(cfg.craters.d_max, that)), fBm with wavelengths up to the same
    scale, and rocks. The large-scale relief of the recipe is not added: the DEM is
    the relief.

    Args:
        hm: the resampled DEM; ``hm.provenance.resolution_m`` is its native m/px
            (when 0, the current cell size is taken as native).
        cfg: the recipe (crater, fBm and rock settings are used).
        seed: non-negative integer.

    Returns:
        A new map (the input is not modified) with provenance kind "real+procedural"
        (a map that was procedural to begin with stays "procedural"), the seed, the
        crater and rock counts with the added ones included, and a note saying what
        was added.
    """
    rngs = _streams(seed)
    native = hm.provenance.resolution_m or hm.cell
    scale = DETAIL_MAX_NATIVE_CELLS * native
    h = hm.heights.copy()
    origin = hm.origin
    extent = hm.extent
    added: list[str] = []

    c = cfg.craters
    d_max = min(c.d_max, scale)
    n_craters = 0
    if c.density_scale > 0 and d_max > c.d_min:
        small = dataclasses.replace(c, d_max=d_max)
        craters = draw_craters(small, rngs[_STREAM_CRATERS], extent)
        n_craters = stamp_craters(h, hm.cell, origin, craters, small)
        added.append(_crater_note(c, d_max, n_craters))

    fbm_wavelength = min(cfg.fbm_max_wavelength_m, scale)
    if cfg.fbm_amplitude_m > 0 and fbm_wavelength > 2 * hm.cell:
        h += fbm(rngs[_STREAM_FBM], h.shape, hm.cell, cfg.fbm_amplitude_m, cfg.hurst,
                 fbm_wavelength, cfg.memory_budget_mb)
        added.append(_fbm_note(cfg, fbm_wavelength))

    r = cfg.rocks
    n_rocks = 0
    if r.density_scale > 0:
        rocks = draw_rocks(r, rngs[_STREAM_ROCKS], extent)
        n_rocks = stamp_rocks(h, hm.cell, origin, rocks)
        added.append(_rock_note(r, n_rocks))

    what = "; ".join(added) if added else "nothing (all detail layers off)"
    note = f"procedural detail below the DEM's {native:g} m/px added (seed {seed}): {what}"
    counts = dict(hm.provenance.counts)
    counts["craters"] = counts.get("craters", 0) + n_craters
    counts["rocks"] = counts.get("rocks", 0) + n_rocks
    # A procedural map stays "procedural": only real data becomes "real+procedural".
    kind = "procedural" if hm.provenance.kind == "procedural" else "real+procedural"
    prov = hm.provenance.with_note(note, kind=kind, seed=int(seed), counts=counts)
    return HeightMap(h, hm.cell, origin, prov)
