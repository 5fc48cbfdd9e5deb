"""Causal probes of what a trained policy uses: feed it a sensor with its content removed.

``flatdepth+AGENT`` drives ``AGENT`` with every depth frame replaced by the frame the
camera sees on flat ground from the same mount. If success on hazard-crossing tasks
falls to about the `straight` driver's, the policy steers round hazards by what its
camera shows; if it does not fall, the camera is not what it uses (issue 10's check).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def flat_ground_depth(env, depth: Any = None) -> np.ndarray:
    """The uint8 depth frame ``env``'s camera (or the camera ``depth``, a DepthConfig)
    sees standing level on flat ground.

    Traced by a kinematic twin of ``env`` (same sensors and rover) on a flat map, so
    mount, tilt, field of view and encoding are exactly the camera's.
    """
    import dataclasses

    from lunar_env.env import LunarRoverEnv
    from lunar_env.terrain import flat

    cfg = dataclasses.replace(env.cfg, mode="kinematic", connected_task_slope_deg=0.0,
                              depth=env.cfg.depth if depth is None else depth)
    size = max(2.0 * (cfg.goal_distance_m + cfg.start_radius_m + cfg.map_margin_m) + 4.0, 30.0)
    twin = LunarRoverEnv(config=cfg, heightmap=flat(size, 0.25))
    try:
        obs, _ = twin.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (5.0, 0.0)})
        return obs["depth"][0].copy()
    finally:
        twin.close()


class FlatDepthAgent:
    """Wraps an agent so that it sees only flat-ground depth frames (the lidar and state are kept).

    An agent trained with its own camera (another mount or tilt) gets its own camera's
    flat-ground frame: it renders its frames itself, so replacing the env's would change nothing.
    An agent with the hazard fan (agents/seen_fan.py) builds its fan from the lidar alone.
    """

    def __init__(self, inner: Any, name: str | None = None) -> None:
        self.inner = inner
        self.name = name or f"flatdepth+{getattr(inner, 'name', 'agent')}"
        # the policy whose greedy/sampled choice the evaluator sets (agents/evaluate.py)
        self.policy = getattr(inner, "policy", inner)
        self._frame: np.ndarray | None = None
        self._key: Any = None

    def reset(self, env, seed: int | None = None) -> None:
        key = (env.cfg.depth, env.cfg.rover)
        if self._frame is None or key != self._key:
            self._frame, self._key = flat_ground_depth(env), key
            from .evaluate import inside

            own = inside(self.inner, lambda a: getattr(a, "own_camera", False))
            if own is not None:
                own.flat_frame = flat_ground_depth(env, own.depth_cfg)
            fan = inside(self.inner, lambda a: getattr(a, "fan", None) is not None)
            if fan is not None:
                fan.fan_blind = True
        self.inner.reset(env, seed)

    def act(self, obs: dict, env=None) -> int:
        assert self._frame is not None, "call reset() first"
        obs = {**obs, "depth": np.broadcast_to(self._frame, obs["depth"].shape).copy()}
        return int(self.inner.act(obs, env))

    @property
    def path_xy(self):
        return getattr(self.inner, "path_xy", None)
