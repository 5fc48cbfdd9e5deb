"""The slip-aware reward of the paper (Eqs. 3-6) and the episode-end checks.

Pure functions of plain values. Terms are returned unweighted and named; the env
weights them (Eq. 3: r = r_dis + α_s · r_safe) and reports every term in
``info["reward_terms"]``.
"""

from __future__ import annotations

import math
from typing import Optional

from .config import RewardConfig

#: Episode-end causes, in the order they are checked (first match wins).
TERMINATIONS = ("goal", "collision", "attitude", "out_of_map", "time_limit")


def slip_model(pitch_deg: float, a: float, b: float) -> float:
    """Eq. 6: slip = A·exp(B·θ), θ the signed pitch [deg] (uphill positive), clipped to [0, 1]."""
    return min(max(a * math.exp(b * pitch_deg), 0.0), 1.0)


def slip_angle_model(roll_deg: float, c: float, d: float) -> float:
    """Eq. 6: β = C·exp(D·|φ|) [deg], φ the roll [deg]."""
    return c * math.exp(d * abs(roll_deg))


def progress(d_prev: float, d_now: float) -> float:
    """Eq. 4, otherwise-branch: distance to the goal gained this step [m]."""
    return d_prev - d_now


def attitude_exceeded(pitch_deg: float, roll_deg: float, cfg: RewardConfig) -> bool:
    """Eq. 5 condition: |pitch| > θ_max or |roll| > φ_max."""
    return abs(pitch_deg) > cfg.theta_max or abs(roll_deg) > cfg.phi_max


def reward_terms(
    d_prev: float,
    d_now: float,
    nearest_obstacle: float,
    pitch_deg: float,
    roll_deg: float,
    slip: float,
    slip_angle_deg: float,
    out_of_map: bool,
    cfg: RewardConfig,
) -> dict[str, float]:
    """All terms of Eqs. 3-5, unweighted, plus their sums ``r_dis``, ``r_safe`` and ``total``.

    Args:
        d_prev, d_now: distance to the goal [m] before and after the step.
        nearest_obstacle: minimum lidar return [m] (d_o in Eq. 4).
        pitch_deg, roll_deg: attitude after the step [deg].
        slip, slip_angle_deg: slip rate [0-1] and slip angle [deg] used by Eq. 5 —
            the Eq. 6 model or the measured values, as ``cfg.slip_source`` chooses.
        out_of_map: the rover left the map (not in the paper; penalised like a collision).
        cfg: thresholds and weights.
    """
    goal = cfg.goal_reward if d_now < cfg.d_goal else 0.0
    collision = 0.0
    prog = 0.0
    edge = 0.0
    if not goal:  # Eq. 4's cases are exclusive, the goal first
        if nearest_obstacle < cfg.d_min:
            collision = -cfg.collision_penalty
        elif out_of_map:
            edge = -cfg.collision_penalty
        else:
            prog = progress(d_prev, d_now)
    if attitude_exceeded(pitch_deg, roll_deg, cfg):  # Eq. 5's cases are exclusive too
        attitude, slip_term = -cfg.attitude_penalty, 0.0
    else:
        attitude, slip_term = 0.0, -(slip * slip_angle_deg)
    r_dis = goal + collision + edge + prog
    r_safe = attitude + slip_term
    return {
        "progress": prog,
        "goal": goal,
        "collision": collision,
        "out_of_map": edge,
        "attitude": attitude,
        "slip": slip_term,
        "r_dis": r_dis,
        "r_safe": r_safe,
        "total": r_dis + cfg.alpha_s * r_safe,  # Eq. 3
    }


def termination(
    d_now: float,
    nearest_obstacle: float,
    pitch_deg: float,
    roll_deg: float,
    out_of_map: bool,
    step: int,
    max_steps: int,
    cfg: RewardConfig,
) -> Optional[str]:
    """The episode-end cause after this step, or None (see :data:`TERMINATIONS`)."""
    if d_now < cfg.d_goal:
        return "goal"
    if nearest_obstacle < cfg.d_min:
        return "collision"
    if attitude_exceeded(pitch_deg, roll_deg, cfg):
        return "attitude"
    if out_of_map:
        return "out_of_map"
    if step >= max_steps:
        return "time_limit"
    return None
