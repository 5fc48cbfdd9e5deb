"""The chase camera: every following browser's view behind the rover, computed once however
many browsers follow.

viser's camera setters recompute the camera's orientation on the server each time one is set
(``CameraHandle._update_wxyz``: about 0.8 ms of Python, twice per position-and-look-at). At
10 Hz and 21 browsers that was 70 % of the publisher thread (py-spy, session 26) and left the
operator 2-4 rover updates/s of its 17. All followers share one pose (one smoothed heading), so
the orientation is computed once, through viser's own setters on the first camera, and copied
to the others with the two messages the setters send. Where viser's internals are not what
this expects, or a browser's up direction differs from the first's, the public setters are
used (``tests/test_viewer.py`` checks both give the same camera state and messages).
"""
from __future__ import annotations

import math
import time
from typing import Any, Iterable, Optional

import numpy as np

from lunar_env.geometry import wrap_angle

BACK_M, UP_M, AHEAD_M = 6.0, 3.0, 2.0  # behind and above the rover, looking ahead of it
SMOOTHING = 0.25  # share of the heading change taken per camera tick (the view does not swing)


def chase_pose(position, yaw: float, back: float = BACK_M, up: float = UP_M) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and look-at point behind the rover at ``position`` facing ``yaw``."""
    p = np.asarray(position, np.float64)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return p - back * fwd + np.array([0.0, 0.0, up]), p + AHEAD_M * fwd


class ChaseCamera:
    """The one smoothed heading the following browsers share (:func:`point_cameras` moves them)."""

    def __init__(self) -> None:
        self.yaw: Optional[float] = None

    def pose(self, snap: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        y = float(snap["yaw"])
        self.yaw = y if self.yaw is None else self.yaw + SMOOTHING * wrap_angle(y - self.yaw)
        return chase_pose(snap["position"], self.yaw)

    def reset(self) -> None:
        """The next pose starts at the rover's heading (a new lesson, nobody following)."""
        self.yaw = None


def _set_public(camera, pos: np.ndarray, look: np.ndarray) -> None:
    with camera.client.atomic():
        camera.position = pos
        camera.look_at = look


def _copy(camera, ref, pos: np.ndarray, look: np.ndarray, msgs, sent: tuple[tuple, tuple]) -> bool:
    """Give ``camera`` the reference camera's orientation for this pose; False where viser's
    internals are not as expected or its up direction differs (use the setters then).
    ``sent``: the position and look-at as the messages carry them."""
    st = getattr(camera, "_state", None)
    conn = getattr(getattr(camera, "client", None), "_websock_connection", None)
    if st is None or conn is None or not np.array_equal(getattr(st, "up_direction", None), ref.up_direction):
        return False
    if np.allclose(st.position, pos) and np.allclose(st.look_at, look):
        return True  # viser's setters send nothing for an unmoved camera either
    st.position, st.look_at, st.wxyz = np.array(pos, np.float64), np.array(look, np.float64), ref.wxyz.copy()
    st.update_timestamp = time.time()
    with camera.client.atomic():
        conn.queue_message(msgs.SetCameraPositionMessage(sent[0]))
        conn.queue_message(msgs.SetCameraLookAtMessage(sent[1]))
    return True


def point_cameras(cameras: Iterable[Any], pos: np.ndarray, look: np.ndarray) -> int:
    """Put each viser camera at ``pos`` looking at ``look``; returns how many took the first
    one's orientation or were there already (the rest went through viser's setters). A camera
    that fails (its browser left, or has not reported its camera yet) is skipped, and the
    others still move."""
    try:
        from viser import _messages as msgs
    except ImportError:
        msgs = None
    ref, copied = None, 0
    sent = (tuple(float(v) for v in pos), tuple(float(v) for v in look))  # the messages' vectors, made once
    for cam in cameras:
        try:
            if ref is not None and msgs is not None and _copy(cam, ref, pos, look, msgs, sent):
                copied += 1
                continue
            _set_public(cam, pos, look)
            if ref is None:
                ref = getattr(cam, "_state", None)
                if ref is None or not hasattr(ref, "wxyz") or not hasattr(ref, "up_direction"):
                    ref, msgs = None, None  # viser keeps its camera state elsewhere: setters for all
        except Exception:  # noqa: BLE001 - a browser that left or has not reported its camera yet
            continue
    return copied
