"""Per-episode safety metrics (Tables 3 and 5) from the env's ``info``, and their means.

Used by the evaluator, the trainer's episode log and the viewer's plots, so every
figure is computed one way.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, Iterable

import numpy as np

#: Keys of one episode's record.
EPISODE_KEYS = (
    "success", "termination", "return", "steps", "episode_time_s", "path_length_m",
    "slip_rate_measured", "slip_angle_measured_deg", "slip_rate_model", "slip_angle_model_deg",
    "max_pitch_deg", "max_roll_deg",
)


class EpisodeStats:
    """Accumulates one episode from the infos of its steps."""

    def __init__(self, control_dt: float = 0.2) -> None:
        self.control_dt = control_dt
        self.start(None)

    def start(self, info: dict[str, Any] | None) -> None:
        self.ret = 0.0
        self.steps = 0
        self.path = 0.0
        self.slip_m = self.beta_m = self.slip_mod = self.beta_mod = 0.0
        self.max_pitch = self.max_roll = 0.0
        self.last_xy = None if info is None else np.asarray(info["position"][:2], np.float64)

    def add(self, info: dict[str, Any], reward: float) -> None:
        self.ret += float(reward)
        self.steps += 1
        xy = np.asarray(info["position"][:2], np.float64)
        if self.last_xy is not None:
            self.path += float(math.hypot(*(xy - self.last_xy)))
        self.last_xy = xy
        self.slip_m += info["slip_measured"]
        self.beta_m += info["slip_angle_measured_deg"]
        self.slip_mod += info["slip_model"]
        self.beta_mod += info["slip_angle_model_deg"]
        self.max_pitch = max(self.max_pitch, abs(info["pitch_deg"]))
        self.max_roll = max(self.max_roll, abs(info["roll_deg"]))

    def finish(self, info: dict[str, Any]) -> dict[str, Any]:
        n = max(self.steps, 1)
        return {
            "success": bool(info.get("is_success", False)),
            "termination": info.get("termination") or "time_limit",
            "return": self.ret,
            "steps": self.steps,
            "episode_time_s": self.steps * self.control_dt,
            "path_length_m": self.path,
            "slip_rate_measured": self.slip_m / n,
            "slip_angle_measured_deg": self.beta_m / n,
            "slip_rate_model": self.slip_mod / n,
            "slip_angle_model_deg": self.beta_mod / n,
            "max_pitch_deg": self.max_pitch,
            "max_roll_deg": self.max_roll,
        }


def aggregate(episodes: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Means over episodes as ``lunar-demo eval --json`` reports them.

    ``path_length_m`` is the mean over successful episodes (the length of a path that
    reached the goal, as in Table 3), ``path_length_all_m`` over all; slip figures
    are means over every step of every episode's mean; ``max_*`` are means of
    per-episode maxima; ``failures`` counts the end causes other than "goal".
    """
    eps = list(episodes)
    if not eps:
        raise ValueError("no episodes to aggregate")
    ok = [e for e in eps if e["success"]]

    def mean(key: str, rows: list[dict[str, Any]] = eps) -> float | None:
        return float(np.mean([r[key] for r in rows])) if rows else None

    causes = Counter(e["termination"] for e in eps if not e["success"])
    return {
        "episodes": len(eps),
        "success_rate": len(ok) / len(eps),
        "path_length_m": mean("path_length_m", ok),
        "path_length_all_m": mean("path_length_m"),
        "slip_rate_measured": mean("slip_rate_measured"),
        "slip_angle_measured_deg": mean("slip_angle_measured_deg"),
        "slip_rate_model": mean("slip_rate_model"),
        "slip_angle_model_deg": mean("slip_angle_model_deg"),
        "max_pitch_deg": mean("max_pitch_deg"),
        "max_roll_deg": mean("max_roll_deg"),
        "episode_time_s": mean("episode_time_s"),
        "return_mean": mean("return"),
        "failures": dict(sorted(causes.items())),
    }
