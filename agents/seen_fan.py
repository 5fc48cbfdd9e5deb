"""The hazard fan: a policy input built from what the rover's own sensors returned (beyond the paper).

The paper's policy reads 4 raw depth frames and must learn on its own where the ground
they show lies and how steep it is. The ``local-seen`` planner shows how much is in them:
knowing the slope of each cell its camera and lidar returned in the last 16 steps, it
reaches 87.5 % of the held-out scene3 tasks where every learned agent stays at 72–77 %
(README, "Against the targets"). The fan hands a policy that perception explicitly:

* each step the cells the depth frame and lidar scan landed on are marked with the
  returns' heights and remembered for ``memory`` steps (``SeenLocalPlannerAgent`` with
  ``measured=True``: slopes come from those heights, never from the map);
* for each of the planner's candidate headings (±60°, every 5°: 25) the fan holds the
  steepest measured ground within the rover's half-width of the 3 m path that turns onto
  it, divided by the planner's 15° limit and clipped to [0, 2] (off the map: 2).

The 25 values are appended to the state vector (after pitch and roll, where
``state_attitude`` adds them), so a parent on the 4-d state seeds a fan policy through
``train --init``'s state widening, acting exactly as it did until the new weights grow.
The policy still reads the depth frames and lidar; it only no longer has to learn the
registration of frames taken from other poses. ``--hp seen_fan=K`` turns it on with a
memory of K steps (0: off, every agent before it).
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np

#: [-] the fan's values are clipped to [0, FAN_MAX] (FAN_MAX: twice the planner's limit, or off the map)
FAN_MAX = 2.0


def fan_state_space(space: gym.spaces.Box, n: int) -> gym.spaces.Box:
    """``space`` (the state's Box) with ``n`` fan components appended."""
    return gym.spaces.Box(np.concatenate([space.low, np.zeros(n)]).astype(np.float32),
                          np.concatenate([space.high, np.full(n, FAN_MAX)]).astype(np.float32), dtype=np.float32)


class FanPerception:
    """The fan of one rover: call :meth:`reset` at each episode's start and :meth:`fan` once per step.

    Args:
        memory: steps of sensor returns remembered (≥ 1; the current step included).
    """

    def __init__(self, memory: int) -> None:
        from .baselines import LocalPlannerConfig, SeenLocalPlannerAgent

        if int(memory) < 1:
            raise ValueError(f"the hazard fan needs a memory of at least 1 step, got {memory}")
        self.memory = int(memory)
        self.cfg = LocalPlannerConfig()
        #: the measured planner the fan is read from (also the cloning expert ``local-seen-fan``)
        self.planner = SeenLocalPlannerAgent(self.cfg, memory_steps=self.memory, measured=True)

    @property
    def size(self) -> int:
        from .aux_hazard import n_labels

        return n_labels(self.cfg)

    def reset(self, env: Any) -> None:
        self.planner.reset(env)

    def fan(self, env: Any, camera: Any = None, depth_m: Optional[np.ndarray] = None) -> np.ndarray:
        """(25,) float32, left to right as the planner's offsets run (−60° … +60°).

        ``camera``, ``depth_m``: an agent's own depth camera and its frame, in place of the env's.
        """
        d = self.planner.decide(env, camera, depth_m)
        return np.clip(np.nan_to_num(d.max_slope_deg / self.cfg.max_slope_deg, posinf=FAN_MAX), 0.0,
                       FAN_MAX).astype(np.float32)


class SeenFanState(gym.Wrapper):
    """A training env whose state vector ends with the hazard fan (``--hp seen_fan=K``)."""

    def __init__(self, env: gym.Env, memory: int) -> None:
        super().__init__(env)
        self.perception = FanPerception(memory)
        spaces = dict(env.observation_space.spaces)
        spaces["state"] = fan_state_space(spaces["state"], self.perception.size)
        self.observation_space = gym.spaces.Dict(spaces)

    def _observe(self, obs: dict) -> dict:
        return {**obs, "state": np.concatenate([obs["state"], self.perception.fan(self.env)])}

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self.perception.reset(self.env)
        return self._observe(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observe(obs), reward, terminated, truncated, info
