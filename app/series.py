"""Per-episode plot series for the Metrics tab: a new, labelled series for every what-if.

The playback records each episode with its agent, stage, dynamics and reward settings
(``app/playback.py``). Consecutive episodes with the same four make one *segment*; a
change of agent, stage, mode or any reward setting starts the next. Each segment is its
own uPlot series (its own colour and legend entry, ``"ppo_scene2 · scene2 · α_s=1"``), so
a plot shows a what-if as two lines side by side instead of one line running across the
change. Outside its segment a series holds NaN, which uPlot does not draw.

Pure functions of plain records: the panels (``app/panels.py``) turn them into charts.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from lunar_env.config import RewardConfig

#: Reward settings named in a series label, by their symbol in the paper (Eqs. 3-6).
SYMBOLS = {"alpha_s": "α_s", "slip_a": "A", "slip_b": "B", "slip_c": "C", "slip_d": "D", "theta_max": "θ_max",
           "phi_max": "φ_max", "d_goal": "d_goal", "d_min": "d_min", "slip_source": "slip"}
_DEFAULTS = dataclasses.asdict(RewardConfig())
#: Segment colours, oldest to newest (distinct on the dark panel).
PALETTE = ("#6cf", "#ffb000", "#3c9", "#ff5a5a", "#c8f", "#ddd")
#: At most this many segments are drawn (the newest ones); older episodes drop out.
MAX_SEGMENTS = len(PALETTE)


@dataclasses.dataclass(frozen=True)
class Segment:
    """Consecutive episodes of one agent, stage, mode and reward settings."""

    label: str
    first: int  # index into the records the segment was cut from
    last: int  # inclusive


def _short_agent(label: str) -> str:
    for prefix in ("shipped: ", "trained: ", "saved: ", "cli: "):
        if label.startswith(prefix):
            return label[len(prefix):]
    return label


def _num(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def series_key(rec: dict[str, Any]) -> tuple:
    """What must stay the same for two episodes to share a series."""
    reward = rec.get("reward") or {}
    return (rec.get("agent"), rec.get("stage"), rec.get("mode"), tuple(sorted(reward.items())))


def series_label(rec: dict[str, Any]) -> str:
    """``agent · stage · α_s=…`` plus every other reward setting that differs from its default."""
    reward = rec.get("reward") or {}
    parts = [_short_agent(str(rec.get("agent", "?"))), str(rec.get("stage", "?"))]
    if rec.get("mode") not in (None, "physics"):
        parts.append(str(rec["mode"]))
    if "alpha_s" in reward:
        parts.append(f"α_s={_num(reward['alpha_s'])}")
    changed = [f"{sym}={_num(reward[k])}" for k, sym in SYMBOLS.items()
               if k != "alpha_s" and k in reward and reward[k] != _DEFAULTS.get(k)]
    return " · ".join(parts + changed)


def segments(records: Sequence[dict[str, Any]], limit: int = MAX_SEGMENTS) -> list[Segment]:
    """The records cut into runs of equal :func:`series_key`, the newest ``limit`` of them.

    A label that comes back after another (A, then B, then A again) is numbered, so
    each legend entry names one line.
    """
    out: list[tuple[tuple, int, int]] = []
    for i, rec in enumerate(records):
        key = series_key(rec)
        if out and out[-1][0] == key:
            out[-1] = (key, out[-1][1], i)
        else:
            out.append((key, i, i))
    seen: dict[str, int] = {}
    segs = []
    for _key, a, b in out:
        label = series_label(records[a])
        seen[label] = seen.get(label, 0) + 1
        segs.append(Segment(label if seen[label] == 1 else f"{label} ({seen[label]})", a, b))
    return segs[-limit:]


def split(values: np.ndarray, segs: Iterable[Segment]) -> list[np.ndarray]:
    """One array per segment: its own values, NaN elsewhere (a gap uPlot leaves undrawn)."""
    out = []
    for s in segs:
        y = np.full(len(values), np.nan)
        y[s.first : s.last + 1] = values[s.first : s.last + 1]
        out.append(y)
    return out


def rolling_success(success: np.ndarray, segs: Iterable[Segment], window: int = 20) -> np.ndarray:
    """Success rate over the last ``window`` episodes, restarted at each segment (a new
    setting's rate is not mixed with the old one's)."""
    out = np.full(len(success), np.nan)
    for s in segs:
        for i in range(s.first, s.last + 1):
            out[i] = success[max(s.first, i - window + 1): i + 1].mean()
    return out


def since(history: Sequence[dict[str, Any]], episode: Optional[int], last: int) -> list[dict[str, Any]]:
    """The newest ``last`` records after episode ``episode`` (None: all), the plots' window."""
    h = [r for r in history if episode is None or r.get("episode", 0) > episode]
    return h[-last:]


def finite_or_nan(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) else math.nan
