"""What a training run was asked to do (:class:`TrainSpec`, saved in its run folder) and
how far it has got (:class:`TrainState`, ``progress.json`` and each checkpoint's ``state.json``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from lunar_demo.curricula import TRAIN_STAGES


class TrainError(ValueError):
    """Bad training input (unknown stage, impossible budget, a run folder in the way)."""


@dataclass
class TrainSpec:
    """What ``lunar-demo train`` was asked to do (saved in the run folder)."""

    algo: str = "ppo"
    stages: list[str] = field(default_factory=lambda: list(TRAIN_STAGES))
    timesteps: int = 100_000  # total env steps over all stages
    preset: str = "fast"
    network: Optional[str] = None  # override the preset's network ("paper" | "light")
    n_envs: Optional[int] = None  # override the preset's env count
    seed: int = 0
    out: str = "runs/ppo"
    mode: str = "kinematic"  # dynamics for training
    small: bool = False  # the stages' small variants
    promote_at: float = 0.9  # success rate over the window that promotes
    window: int = 50  # episodes in the promotion window
    new_map_every: int = 10  # fresh procedural map every N resets (generalisation)
    checkpoint_every: int = 20_000  # [steps]
    checkpoint_every_s: float = 300.0  # [s] also checkpoint after this much wall time (SIGKILL loses at most this)
    snapshot_every: int = 0  # [steps] also write the live policy to <out>/live/ (0 = never; the viewer uses it)
    max_buffer_gb: float = 4.0  # refuse DQN replay buffers larger than this
    overrides: dict[str, Any] = field(default_factory=dict)  # env settings for every stage
    hyper: dict[str, Any] = field(default_factory=dict)  # preset field overrides (--hp)
    init: str = ""  # start from this saved agent's weights (fine-tuning, e.g. in physics mode)
    bc_episodes: int = 0  # PPO: clone the expert from this many demonstrations on the first stage before RL (0 = off)
    bc_noise: float = 0.2  # DART noise of the demonstrations (agents/imitation.py)
    bc_epochs: int = 4  # passes over the demonstrations
    bc_expert: str = "astar"  # who demonstrates: astar, local, local-seen or local-seen-fan (agents/imitation.py EXPERTS)
    dagger_iters: int = 0  # DAgger rounds after the first demonstrations (0 = plain cloning)
    bc_soft: float = 0.0  # [rad] soft labels from a local expert's heading scores at this temperature (0 = hard labels)
    command: str = ""
    device: str = "auto"
    torch_threads: int = 1  # intra-op threads of the learner; more only pays on idle cores


@dataclass
class TrainState:
    """Progress through the curriculum (``progress.json``)."""

    stage_index: int = 0
    timesteps: int = 0
    stage_start: int = 0  # timestep at which the current stage began
    episodes: int = 0
    promotions: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    done: bool = False
