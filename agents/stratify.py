"""Stratified and paired evaluation: which tasks cross hazards, and is A better than B?

Two questions every results table here has to answer honestly:

1. *On which tasks?* A figure over all tasks mixes easy ones (the straight line to the
   goal is clear: a driver that only steers at the goal succeeds) with the ones that
   test hazard avoidance. :func:`stratum` splits them by the steepest ground in the
   straight, rover-wide start–goal corridor (:func:`corridor_max_slope`): beyond the
   attitude limit θ_max it is "hazard-crossing", else "clear" (SPEC, "Evaluation").
2. *Is the difference real?* Two agents run on the same tasks are paired: only the
   tasks one solved and the other did not (the discordant pairs) carry information,
   and McNemar's exact test (:func:`mcnemar_exact`) asks whether they split more
   unevenly than a fair coin would. :func:`paired` builds the 2×2 table from two
   lists of episode records.
"""

from __future__ import annotations

import math
import weakref
from itertools import combinations
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from lunar_env.terrain import HeightMap

__all__ = [
    "CLEAR",
    "HAZARD",
    "STRATA",
    "corridor_max_slope",
    "format_paired",
    "mcnemar_exact",
    "paired",
    "paired_all",
    "slope_map",
    "stratum",
    "task_stratum",
]

CLEAR = "clear"
HAZARD = "hazard-crossing"
STRATA = (CLEAR, HAZARD)

# hm.slope_deg() once per map (np.gradient over a 200 m map costs ~10 ms), weakly keyed
# by the HeightMap object so a dropped map frees its slope array.
_SLOPE_CACHE: "weakref.WeakKeyDictionary[HeightMap, np.ndarray]" = weakref.WeakKeyDictionary()


def slope_map(hm: HeightMap) -> np.ndarray:
    """``hm.slope_deg()``, computed once per map object (read-only: do not modify it)."""
    s = _SLOPE_CACHE.get(hm)
    if s is None:
        s = hm.slope_deg()
        s.setflags(write=False)
        _SLOPE_CACHE[hm] = s
    return s


def corridor_max_slope(hm: HeightMap, start_xy: Sequence[float], goal_xy: Sequence[float],
                       width_m: float = 0.43) -> float:
    """Max slope [deg] over the straight start–goal corridor ``width_m`` wide.

    Every cell whose centre lies within ``width_m / 2`` of the segment (a capsule: the
    ends are rounded) counts, plus the cell under each point of the segment sampled at
    cell spacing, so a corridor narrower than a cell still reads the cells it crosses.
    Slopes are ``hm.slope_deg()`` (central differences).

    Args:
        hm: the height map.
        start_xy, goal_xy: [m] world (x, y) of the corridor's ends.
        width_m: [m] corridor width; the rover's (0.43 m, ``RoverConfig.width_m``) by default.

    Returns:
        The largest slope [deg] in the corridor.
    """
    if not width_m >= 0:
        raise ValueError(f"width_m must be ≥ 0, got {width_m}")
    slope = slope_map(hm)
    a = np.asarray(start_xy, dtype=np.float64)[:2]
    b = np.asarray(goal_xy, dtype=np.float64)[:2]
    half = 0.5 * float(width_m)
    # The segment sampled at cell spacing: the cells it passes over.
    n = max(2, int(math.ceil(float(np.hypot(*(b - a))) / hm.cell)) + 1)
    t = np.linspace(0.0, 1.0, n)
    pts = a + t[:, None] * (b - a)
    i, j = hm.index_of_xy(pts[:, 0], pts[:, 1])
    best = float(slope[j, i].max())
    if half <= 0:
        return best
    # Cells within half a width of the segment, from the corridor's bounding box.
    lo = np.minimum(a, b) - half
    hi = np.maximum(a, b) + half
    i0, j0 = hm.index_of_xy(lo[0], lo[1])
    i1, j1 = hm.index_of_xy(hi[0], hi[1])
    xs = hm.origin[0] + np.arange(int(i0), int(i1) + 1) * hm.cell
    ys = hm.origin[1] + np.arange(int(j0), int(j1) + 1) * hm.cell
    px = xs[None, :] - a[0]
    py = ys[:, None] - a[1]
    ab = b - a
    L2 = float(ab @ ab)
    u = np.clip((px * ab[0] + py * ab[1]) / L2, 0.0, 1.0) if L2 > 0 else np.zeros_like(px + py)
    d2 = (px - u * ab[0]) ** 2 + (py - u * ab[1]) ** 2
    inside = d2 <= half * half + 1e-12
    if inside.any():
        best = max(best, float(slope[int(j0):int(j1) + 1, int(i0):int(i1) + 1][inside].max()))
    return best


def stratum(hm: HeightMap, start_xy: Sequence[float], goal_xy: Sequence[float], width_m: float = 0.43,
            theta_max_deg: float = 20.0) -> str:
    """"hazard-crossing" if the straight corridor has ground steeper than θ_max, else "clear".

    Args:
        hm, start_xy, goal_xy, width_m: as :func:`corridor_max_slope`.
        theta_max_deg: [deg] the attitude limit (``env.cfg.reward.theta_max``, Eq. 5).
    """
    return HAZARD if corridor_max_slope(hm, start_xy, goal_xy, width_m) > theta_max_deg else CLEAR


def task_stratum(env: Any) -> tuple[str, float]:
    """(stratum, corridor max slope [deg]) of an env's current task (call after ``reset``).

    Uses the env's map, start and goal, the rover's width (``cfg.rover.width_m``) and the
    pitch limit θ_max (``cfg.reward.theta_max``).
    """
    env = getattr(env, "unwrapped", env)
    s = corridor_max_slope(env.hm, env.start[:2], env.goal, env.cfg.rover.width_m)
    return (HAZARD if s > env.cfg.reward.theta_max else CLEAR), s


# ------------------------------------------------------------------ paired test
def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts.

    ``b`` = tasks A solved and B did not, ``c`` = the reverse. Under the null (A and B
    equally good) each discordant task is a fair coin, so with X ~ Bin(b + c, ½)
    p = min(1, 2·P[X ≤ min(b, c)]); p = 1 when there are no discordant tasks.
    (``scipy.stats.binomtest(..., p=0.5)`` gives the same figure: the binomial is
    symmetric at ½.)
    """
    b, c = int(b), int(c)
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be ≥ 0, got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    try:
        from scipy.stats import binomtest

        return float(min(1.0, binomtest(min(b, c), n, 0.5, alternative="two-sided").pvalue))
    except ImportError:  # pragma: no cover - scipy is a dependency
        k = min(b, c)
        tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
        return min(1.0, 2.0 * tail)


def _task_key(rec: Mapping[str, Any]) -> tuple:
    # The stage too: compare pools several stages, which reuse the same seeds.
    return (rec.get("stage"), rec["seed"], rec.get("map_seed"))


def paired(recs_a: Iterable[Mapping[str, Any]], recs_b: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Paired comparison of two agents' episodes on the same tasks.

    Episodes are matched by (stage, seed, map_seed); unmatched ones are left out (and
    counted). Returns the 2×2 table, both success rates on the matched tasks, their
    difference (A − B) and McNemar's exact p.

    Returns:
        ``{"tasks", "both", "only_a", "only_b", "neither", "table": [[both, only_a],
        [only_b, neither]], "success_a", "success_b", "difference", "p_value",
        "unmatched"}``.
    """
    a = {_task_key(r): bool(r["success"]) for r in recs_a}
    b = {_task_key(r): bool(r["success"]) for r in recs_b}
    keys = [k for k in a if k in b]
    both = sum(a[k] and b[k] for k in keys)
    only_a = sum(a[k] and not b[k] for k in keys)
    only_b = sum(b[k] and not a[k] for k in keys)
    neither = len(keys) - both - only_a - only_b
    n = len(keys)
    sa = (both + only_a) / n if n else None
    sb = (both + only_b) / n if n else None
    return {
        "tasks": n,
        "both": both,
        "only_a": only_a,
        "only_b": only_b,
        "neither": neither,
        "table": [[both, only_a], [only_b, neither]],
        "success_a": sa,
        "success_b": sb,
        "difference": (sa - sb) if n else None,
        "p_value": mcnemar_exact(only_a, only_b),
        "unmatched": len(a) + len(b) - 2 * n,
    }


def paired_all(runs: Mapping[str, list[Mapping[str, Any]]]) -> dict[str, dict[str, Any]]:
    """:func:`paired` for every pair of runs, keyed ``"A vs B"`` in the runs' order."""
    return {f"{x} vs {y}": paired(runs[x], runs[y]) for x, y in combinations(list(runs), 2)}


def format_paired(name: str, p: Mapping[str, Any]) -> str:
    """One line: both success rates, the difference, the discordant counts and p."""
    if not p["tasks"]:
        return f"{name}: no common tasks"
    return (f"{name}: {100 * p['success_a']:.1f} % vs {100 * p['success_b']:.1f} % "
            f"({100 * p['difference']:+.1f} points) on {p['tasks']} tasks; discordant "
            f"{p['only_a']} / {p['only_b']}, McNemar exact p = {p['p_value']:.3g}")
