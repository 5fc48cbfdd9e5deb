"""The paper's network (§4.3, Figure 5) as SB3 features extractors, and a light variant.

``PaperExtractor``: a 3-layer 2D CNN + 2 FC layers on the depth stack, a 2-layer 1D
CNN + 1 FC layer on the lidar stack, concatenated with the 4-d state. The policy's
two hidden FC layers (``net_arch``) follow it, then a softmax over the 10 actions
(PPO) or 10 Q-values (DQN).

``LightExtractor`` ("light"): lidar + state only, for quick classroom what-ifs. It
reads the same observation space (the depth stack is ignored), so one env serves both.

``heading_gain`` multiplies the state's heading error (heading error / π) before it is
merged. At gain 1 (the paper's network as written, and every agent trained before the
gain existed) a 10° error is 0.055 at the input, and the policy needs weights of order
20 to steer on it: behaviour cloning of A* on scene1 stayed at the majority action for
hundreds of updates, while at gain 10 it matched 96 % of the expert's actions in the
same updates (tests/test_imitation.py). The presets keep 1, so every agent trained
before stays valid; ``train --hp heading_gain=10`` sets it for a new run.
"""

from __future__ import annotations

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


def _flat_size(module: nn.Module, shape: tuple[int, ...]) -> int:
    with th.no_grad():
        return int(module(th.zeros((1, *shape))).shape[1])


def _state_gain(size: int, heading_gain: float) -> th.Tensor:
    """Per-component input gain of the state: ``heading_gain`` on the heading error, 1 elsewhere."""
    if not heading_gain > 0:
        from lunar_env.config import ConfigError

        raise ConfigError(f"heading_gain must be positive, got {heading_gain}")
    g = th.ones(size)
    g[0] = float(heading_gain)
    return g


class DepthCNN(nn.Module):
    """3 conv layers + ReLU (Nature-DQN-like strides for an 80×80 input), then 2 FC layers."""

    def __init__(self, in_channels: int, hw: tuple[int, int], fc: tuple[int, int] = (256, 128)) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        n = _flat_size(self.conv, (in_channels, *hw))
        self.fc = nn.Sequential(nn.Linear(n, fc[0]), nn.ReLU(), nn.Linear(fc[0], fc[1]), nn.ReLU())
        self.out_dim = fc[1]

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.fc(self.conv(x))


class LidarCNN(nn.Module):
    """2 1-D conv layers + ReLU over the beams (scans as channels), then 1 FC layer."""

    def __init__(self, in_channels: int, beams: int, fc: int = 128) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv1d(in_channels, 16, kernel_size=5, stride=2),
            nn.ReLU(),
            nn.Conv1d(16, 32, kernel_size=3, stride=2),
            nn.ReLU(),
            nn.Flatten(),
        )
        n = _flat_size(self.conv, (in_channels, beams))
        self.fc = nn.Sequential(nn.Linear(n, fc), nn.ReLU())
        self.out_dim = fc

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.fc(self.conv(x))


class PaperExtractor(BaseFeaturesExtractor):
    """Figure 5: depth CNN ⊕ lidar CNN ⊕ state.

    SB3 has already scaled the uint8 depth stack to [0, 1] (``normalize_images``).
    """

    def __init__(self, observation_space: gym.spaces.Dict, depth_fc: tuple[int, int] = (256, 128), lidar_fc: int = 128,
                 heading_gain: float = 1.0) -> None:
        d = observation_space["depth"].shape
        l = observation_space["lidar"].shape
        s = observation_space["state"].shape[0]
        depth = DepthCNN(d[0], (d[1], d[2]), depth_fc)
        lidar = LidarCNN(l[0], l[1], lidar_fc)
        super().__init__(observation_space, features_dim=depth.out_dim + lidar.out_dim + s)
        self.depth = depth
        self.lidar = lidar
        self.register_buffer("state_gain", _state_gain(s, heading_gain), persistent=False)

    def forward(self, obs: dict[str, th.Tensor]) -> th.Tensor:
        return th.cat([self.depth(obs["depth"]), self.lidar(obs["lidar"]), obs["state"] * self.state_gain], dim=1)


class LightExtractor(BaseFeaturesExtractor):
    """The light variant: lidar CNN ⊕ state (no depth branch)."""

    def __init__(self, observation_space: gym.spaces.Dict, lidar_fc: int = 128, heading_gain: float = 1.0) -> None:
        l = observation_space["lidar"].shape
        s = observation_space["state"].shape[0]
        lidar = LidarCNN(l[0], l[1], lidar_fc)
        super().__init__(observation_space, features_dim=lidar.out_dim + s)
        self.lidar = lidar
        self.register_buffer("state_gain", _state_gain(s, heading_gain), persistent=False)

    def forward(self, obs: dict[str, th.Tensor]) -> th.Tensor:
        return th.cat([self.lidar(obs["lidar"]), obs["state"] * self.state_gain], dim=1)


#: Network name → (extractor class, hidden FC layers after it). Figure 5: 2 hidden layers.
NETWORKS: dict[str, tuple[type[BaseFeaturesExtractor], list[int]]] = {
    "paper": (PaperExtractor, [256, 256]),
    "light": (LightExtractor, [128, 128]),
}


def network(name: str) -> tuple[type[BaseFeaturesExtractor], list[int]]:
    """The extractor class and hidden layers of a named network."""
    if name not in NETWORKS:
        from lunar_env.config import ConfigError

        raise ConfigError(f"unknown network '{name}'; valid networks are: {', '.join(NETWORKS)}")
    return NETWORKS[name]
