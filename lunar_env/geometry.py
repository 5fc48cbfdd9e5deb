"""Small geometry helpers shared by the env, the rover models, the planners and the viewer."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: float) -> float:
    """Angle in radians wrapped to [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def quat_xyzw(rot: np.ndarray) -> list[float]:
    """Unit quaternion (x, y, z, w), PyBullet's order, of a 3×3 rotation matrix (Shepperd's method).

    Written out rather than taken from scipy: scipy's ``Rotation.as_quat`` returns the same
    rotation with a different sign or last bit, and PyBullet turns that into different
    episodes from the same seed (docs/decisions.md).
    """
    m = np.asarray(rot, np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return [float(x), float(y), float(z), float(w)]


def quat_wxyz(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), viser's order, of a 3×3 rotation matrix."""
    x, y, z, w = quat_xyzw(rot)
    return np.array([w, x, y, z])
