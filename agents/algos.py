"""PPO and DQN with the paper's hyperparameters (Tables 2 and 4) and a fast CPU preset.

PPO in the paper has separate actor and critic learning rates (2e-5 and 1e-3). SB3
keeps one optimizer over the whole policy and resets every parameter group's rate to
the schedule on each update, so :class:`DualLrPPO` keeps two parameter groups and
scales the schedule per group (``lr_scale``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from stable_baselines3 import DQN, PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import update_learning_rate

from lunar_env.config import ConfigError

from .aux_hazard import HazardAuxMixin
from .networks import network


@dataclass(frozen=True)
class PPOPreset:
    """PPO settings (Table 2 for ``paper``)."""

    network: str = "paper"  # features extractor: "paper" (Figure 5) or "light"
    n_envs: int = 2  # parallel envs (SubprocVecEnv when > 1)
    n_steps: int = 512  # rollout length per env; the paper's memory pool is 1000 samples
    batch_size: int = 64  # Table 2 B_s
    n_epochs: int = 10  # Table 2 K_θ = K_ζ = 10
    gamma: float = 0.99  # Table 2 γ
    gae_lambda: float = 0.95  # Table 2 λ
    clip_range: float = 0.1  # Table 2 ε
    actor_lr: float = 2e-5  # Table 2 lr_θ
    critic_lr: float = 1e-3  # Table 2 lr_ζ
    ent_coef: float = 0.0  # [-] entropy bonus (the paper has none)
    vf_coef: float = 0.5  # [-] value loss weight
    max_grad_norm: float = 0.5  # [-] gradient clipping
    separate_networks: bool = True  # actor and critic have their own extractors (Algorithm 1)
    heading_gain: float = 1.0  # [-] input gain on the state's heading error (agents/networks.py)
    # Beyond the paper (issue 10's ablations; the `paper` preset keeps both off):
    # VecNormalize on rewards only: returns are scaled to unit variance for the critic,
    # so its loss (and, with a shared extractor, its gradient through the CNN) does not
    # swamp the policy's. Observations are not normalised, so a shipped policy needs no
    # statistics to act.
    normalize_reward: bool = False  # [-] scale rewards by a running std of the discounted return
    ent_anneal: bool = False  # [-] entropy bonus falls linearly from ent_coef to 0 over the run
    # An auxiliary head on the actor's latent layer learns, from the true map, which
    # headings are blocked 3 m ahead (agents/aux_hazard.py); 0 turns it off.
    aux_hazard: float = 0.0  # [-] weight of the head's cross-entropy in the auxiliary phase
    # Potential-based reward shaping from the true map: facing steep ground within 3 m
    # costs, turning away pays (agents/aux_hazard.py, HazardLabels); 0 turns it off.
    hazard_shaping: float = 0.0  # [-] weight of the potential Φ = −w·(hazard straight ahead, 0–1)
    # On steps where the local-seen planner (what the last 4 frames returned) reads the way
    # ahead as blocked and an open heading exists, the auxiliary phase raises the policy's
    # probability of turning to the planner's side (agents/aux_hazard.py); 0 turns it off.
    guide_turn: float = 0.0  # [-] weight of −log P(turn to the planner's side) on those steps
    # On steps where that planner reads the way ahead as clear and would itself drive straight on,
    # the phase raises the policy's probability of a straight action (agents/aux_hazard.py); 0: off.
    guide_straight: float = 0.0  # [-] weight of −log P(straight on) on those steps
    # On steps where that planner reads the way ahead as clear and turns all the same (towards the
    # goal), the phase raises the policy's probability of turning to its side (agents/aux_hazard.py); 0: off.
    guide_goal: float = 0.0  # [-] weight of −log P(turn to the planner's side) on those steps
    # The auxiliary phase pulls the policy on each rollout step's mirror image (depth and lidar
    # flipped, heading error and turn negated) toward the mirrored policy (agents/aux_hazard.py);
    # 0 turns it off.
    mirror_symmetry: float = 0.0  # [-] weight of the mirror term's cross-entropy
    # The state vector ends with the hazard fan: the steepest measured ground the rover's own
    # sensors returned in the last K steps along each of 25 headings (agents/seen_fan.py); 0: off.
    seen_fan: int = 0  # [steps] memory of the fan's returns


@dataclass(frozen=True)
class DQNPreset:
    """DQN settings (Table 4 for ``paper``)."""

    network: str = "paper"
    heading_gain: float = 1.0  # [-] input gain on the state's heading error (agents/networks.py)
    n_envs: int = 1
    learning_rate: float = 5e-4  # Table 4 l_q
    buffer_size: int = 10_000  # Table 4 M_s (uint8 depth: ≈ 52 kB per transition, 0.5 GB)
    batch_size: int = 64  # Table 4 B_s
    gamma: float = 0.99  # Table 4 γ
    learning_starts: int = 1000  # [steps] random actions before learning
    train_freq: int = 4  # [steps] between gradient steps
    target_update_interval: int = 1000  # [steps]
    exploration_fraction: float = 0.2  # [-] of the run over which ε decays
    exploration_final_eps: float = 0.05  # [-]


PRESETS: dict[str, dict[str, Any]] = {
    "ppo": {
        "paper": PPOPreset(),
        # Fast: learns scene1 in minutes on 2 CPU cores. Shared learning rate 3e-4 (SB3's
        # default), wider clip, fewer epochs on bigger batches, a little entropy.
        "fast": PPOPreset(
            n_steps=256, batch_size=128, n_epochs=4, clip_range=0.2, actor_lr=3e-4, critic_lr=3e-4,
            ent_coef=0.01, separate_networks=False,
        ),
    },
    "dqn": {
        "paper": DQNPreset(),
        "fast": DQNPreset(learning_starts=500, target_update_interval=500, exploration_fraction=0.3),
    },
}

def transition_bytes(observation_space) -> int:
    """Bytes per replay transition of the Dict observation (obs + next_obs, SB3 stores both)."""
    n = sum(2 * sp.dtype.itemsize * math.prod(sp.shape) for sp in observation_space.spaces.values())
    return int(n) + 64  # action, reward, done, timeout


def preset(algo: str, name: str, **overrides: Any):
    """A named preset, with field overrides (e.g. ``network="light"``)."""
    if algo not in PRESETS:
        raise ConfigError(f"unknown algorithm '{algo}'; valid algorithms are: {', '.join(PRESETS)}")
    if name not in PRESETS[algo]:
        raise ConfigError(f"unknown preset '{name}' for {algo}; valid presets are: {', '.join(PRESETS[algo])}")
    p = PRESETS[algo][name]
    valid = {f.name for f in dataclasses.fields(p)}
    bad = set(overrides) - valid
    if bad:
        raise ConfigError(f"unknown {algo} setting(s) {sorted(bad)}; valid: {', '.join(sorted(valid))}")
    out = dataclasses.replace(p, **{k: v for k, v in overrides.items() if v is not None})
    if getattr(out, "seen_fan", 0) and getattr(out, "mirror_symmetry", 0.0) > 0:
        raise ConfigError("seen_fan and mirror_symmetry cannot be combined: the mirror term does not flip the "
                          "hazard fan; drop one of --hp seen_fan, --hp mirror_symmetry")
    return out


class DualLrActorCriticPolicy(ActorCriticPolicy):
    """Actor-critic policy whose optimizer has an actor group and a critic group."""

    def __init__(self, *args: Any, actor_lr_scale: float = 1.0, **kwargs: Any) -> None:
        self.actor_lr_scale = float(actor_lr_scale)
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        critic = list(self.value_net.parameters()) + list(self.mlp_extractor.value_net.parameters())
        if not self.share_features_extractor:
            critic += list(self.vf_features_extractor.parameters())
        critic_ids = {id(p) for p in critic}
        actor = [p for p in self.parameters() if id(p) not in critic_ids]
        base = lr_schedule(1)
        self.optimizer = self.optimizer_class(
            [
                {"params": actor, "lr": base * self.actor_lr_scale, "lr_scale": self.actor_lr_scale},
                {"params": critic, "lr": base, "lr_scale": 1.0},
            ],
            lr=base,
            **self.optimizer_kwargs,
        )


class DualLrPPO(HazardAuxMixin, PPO):
    """PPO whose learning-rate schedule is scaled per parameter group (actor vs critic),
    with the optional auxiliary hazard phase (``aux_hazard`` > 0, :class:`HazardAuxMixin`)."""

    def __init__(self, *args: Any, aux_hazard: float = 0.0, guide_turn: float = 0.0, mirror_symmetry: float = 0.0,
                 guide_straight: float = 0.0, guide_goal: float = 0.0, **kwargs: Any) -> None:
        self.aux_hazard = float(aux_hazard)  # read by _setup_model, which PPO's __init__ calls
        self.guide_turn = float(guide_turn)
        self.guide_straight = float(guide_straight)
        self.guide_goal = float(guide_goal)
        self.mirror_symmetry = float(mirror_symmetry)
        super().__init__(*args, **kwargs)

    def _update_learning_rate(self, optimizers) -> None:
        lr = self.lr_schedule(self._current_progress_remaining)
        self.logger.record("train/learning_rate", lr)
        for opt in optimizers if isinstance(optimizers, list) else [optimizers]:
            if any("lr_scale" in g for g in opt.param_groups):
                for g in opt.param_groups:
                    g["lr"] = lr * g.get("lr_scale", 1.0)
            else:
                update_learning_rate(opt, lr)


def make_model(algo: str, cfg, env, seed: int, tensorboard_log: str | None = None, device: str = "auto"):
    """Build the SB3 model for ``algo`` with preset ``cfg`` on ``env``."""
    extractor, hidden = network(cfg.network)
    fx_kwargs = dict(heading_gain=float(cfg.heading_gain))
    common = dict(seed=seed, tensorboard_log=tensorboard_log, device=device, verbose=0)
    if algo == "ppo":
        policy_kwargs = dict(
            features_extractor_class=extractor,
            features_extractor_kwargs=fx_kwargs,
            net_arch=dict(pi=list(hidden), vf=list(hidden)),
            share_features_extractor=not cfg.separate_networks,
            actor_lr_scale=cfg.actor_lr / cfg.critic_lr,
        )
        return DualLrPPO(
            DualLrActorCriticPolicy, env, learning_rate=cfg.critic_lr, n_steps=cfg.n_steps,
            batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_range, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
            max_grad_norm=cfg.max_grad_norm, policy_kwargs=policy_kwargs, aux_hazard=cfg.aux_hazard,
            guide_turn=cfg.guide_turn, mirror_symmetry=cfg.mirror_symmetry, guide_straight=cfg.guide_straight,
            guide_goal=cfg.guide_goal, **common,
        )
    if algo == "dqn":
        policy_kwargs = dict(features_extractor_class=extractor, features_extractor_kwargs=fx_kwargs,
                             net_arch=list(hidden))
        return DQN(
            "MultiInputPolicy", env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
            batch_size=cfg.batch_size, gamma=cfg.gamma, learning_starts=cfg.learning_starts,
            train_freq=cfg.train_freq, target_update_interval=cfg.target_update_interval,
            exploration_fraction=cfg.exploration_fraction, exploration_final_eps=cfg.exploration_final_eps,
            policy_kwargs=policy_kwargs, **common,
        )
    raise ValueError(f"unknown algorithm '{algo}'; valid algorithms are: ppo, dqn")


ALGO_CLASSES = {"ppo": DualLrPPO, "dqn": DQN}
