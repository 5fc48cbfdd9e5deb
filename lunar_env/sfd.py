"""Size-frequency distributions (SFD) of craters and rocks: the cumulative power law
N(>D) = k·D^-b per m², expected counts, sampling, and the Poisson draw of how many
objects a map window holds (see :mod:`lunar_env.procedural` for the laws behind the defaults)."""

from __future__ import annotations

import numpy as np

from .terrain import TerrainError

Extent = tuple[float, float, float, float]  # [m] (xmin, xmax, ymin, ymax) of a map window

# Above this many expected craters or rocks, the per-crater loop would take minutes
# (and the rock stamps gigabytes): refuse with the fix rather than appear to hang.
_MAX_OBJECTS = 2_000_000


def expected_count(k: float, b: float, d_min: float, d_max: float, area: float) -> float:
    """Expected number of objects with d_min ≤ D ≤ d_max under N(>D) = k·D^-b.

    Args:
        k: SFD coefficient [objects per m² with D > 1 m] (density_scale already applied).
        b: SFD slope [-], > 0.
        d_min: smallest diameter [m], > 0.
        d_max: largest diameter [m], ≥ d_min.
        area: area counted over [m²].

    Returns:
        area·k·(d_min^-b − d_max^-b).
    """
    if d_max <= d_min or k <= 0 or area <= 0:
        return 0.0
    return float(area * k * (d_min ** (-b) - d_max ** (-b)))


def sample_power_law(rng: np.random.Generator, n: int, d_min: float, d_max: float, b: float) -> np.ndarray:
    """Draw ``n`` diameters [m] from the cumulative power law N(>D) ∝ D^-b on [d_min, d_max].

    Inverse-CDF sampling of the truncated law: with CDF
    F(D) = (d_min^-b − D^-b) / (d_min^-b − d_max^-b), a uniform u gives
    D = (d_min^-b − u·(d_min^-b − d_max^-b))^(-1/b).

    Args:
        rng: the random generator to draw from.
        n: how many diameters.
        d_min: lower truncation [m], > 0.
        d_max: upper truncation [m], > d_min.
        b: cumulative slope [-], > 0.

    Returns:
        float64 array of shape (n,), every value in [d_min, d_max].
    """
    if not (d_min > 0 and d_max > d_min):
        raise TerrainError(f"power-law diameters need 0 < d_min < d_max, got d_min={d_min}, d_max={d_max}")
    if not b > 0:
        raise TerrainError(f"power-law slope b must be positive, got {b}")
    lo, hi = d_min ** (-b), d_max ** (-b)
    u = rng.random(int(n))
    d = (lo - u * (lo - hi)) ** (-1.0 / b)
    return np.clip(d, d_min, d_max)  # rounding can step a hair outside


def check_sfd(what: str, d_min: float, d_max: float, b: float, scale: float) -> None:
    if scale < 0:
        raise TerrainError(f"terrain.{what}.density_scale must be ≥ 0 (0 disables {what}), got {scale}")
    if scale == 0:
        return
    if not (d_min > 0 and d_max > d_min):
        raise TerrainError(
            f"terrain.{what} needs 0 < d_min < d_max, got d_min={d_min}, d_max={d_max}; "
            f"set density_scale: 0 to switch {what} off"
        )
    if not b > 0:
        raise TerrainError(f"terrain.{what}.exponent must be positive, got {b}")


def poisson_count(rng: np.random.Generator, mean: float, what: str, fix: str) -> int:
    if mean > _MAX_OBJECTS:
        raise TerrainError(
            f"the recipe would draw about {mean:.3g} {what} (limit {_MAX_OBJECTS:.0e}); {fix}"
        )
    return int(rng.poisson(mean)) if mean > 0 else 0


def scatter(rng: np.random.Generator, cfg, extent: Extent, margin: float, what: str, fix: str):
    """Diameters and centres of a size-frequency distribution over ``extent`` grown by
    ``margin`` (so bodies just outside still reach in): the count is Poisson with the
    expected number of ``cfg`` (density_k · density_scale, exponent, d_min, d_max) over
    that area. Always the same draws in the same order, so a seed is one sequence."""
    xmin, xmax, ymin, ymax = extent
    wx, wy = xmax - xmin + 2 * margin, ymax - ymin + 2 * margin
    k = cfg.density_scale * cfg.density_k
    mean = expected_count(k, cfg.exponent, cfg.d_min, cfg.d_max, wx * wy) if cfg.density_scale > 0 else 0.0
    n = poisson_count(rng, mean, what, fix)
    d = sample_power_law(rng, n, cfg.d_min, cfg.d_max, cfg.exponent) if n else np.zeros(0)
    x = xmin - margin + rng.random(n) * wx
    y = ymin - margin + rng.random(n) * wy
    return n, d, x, y


def box_distance(x: np.ndarray, y: np.ndarray, extent: Extent) -> np.ndarray:
    """Distance [m] from points to the rectangle ``extent`` (0 inside)."""
    xmin, xmax, ymin, ymax = extent
    dx = np.maximum(np.maximum(xmin - x, x - xmax), 0.0)
    dy = np.maximum(np.maximum(ymin - y, y - ymax), 0.0)
    return np.hypot(dx, dy)
