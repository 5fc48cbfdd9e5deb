"""An auxiliary hazard head for PPO (issue 10's ablation; beyond the paper, training only).

The diagnosis behind it: a linear probe on a trained policy's frozen features predicts
"steep ground 2–4 m ahead" with AUC 0.90, yet the policy still drives into crater walls.
This option makes the hazard explicit in the actor's own latent layer, the one its
action logits are read from.

* :class:`HazardLabels` wraps a training env and adds ``obs["hazard"]``: for each of the
  ``local`` planner's candidate headings (±60° every 5°: 25), 1 when the rover-wide
  corridor ``lookahead_m`` (3 m) along it crosses ground steeper than 15° on the true
  map (or leaves the map), else 0. The labels come from the privileged map, so they
  exist only in training; no extractor reads them, and a saved agent's observation
  space leaves them out (:func:`agent_space`), so it acts on the paper's sensors alone.
* :class:`HazardAuxMixin` gives PPO an auxiliary phase after each update, as Phasic
  Policy Gradient does (Cobbe et al. 2021): a linear head on the actor's latent layer
  learns the labels (binary cross-entropy, weight ``aux_hazard``), while a KL term to the
  policy as it was before the phase (weight :data:`CLONE_WEIGHT`) keeps the actions
  where PPO left them, and, when actor and critic share the extractor, a squared-error
  term keeps the critic's values. (A first version, one pass at the actor's rate and the
  critic not held, never learnt the labels and cut training success from 67 % to 16 % in
  30k steps; README, ablations.) The head and its optimizer are checkpointed for
  ``--resume`` and never shipped (``policy.pt`` holds the policy only).

``--hp aux_hazard=1`` turns it on; 0 (every preset's value) is PPO unchanged.
``--hp guide_turn=W`` (session 14) adds a targeted imitation term to the same phase. A shadow
trace of a trained agent (docs/results/failure_diag.py) found that in 13 of its 14 warned
failures, the ``local-seen`` planner, knowing only what the last 4 depth frames and lidar
scans returned, had read the way straight ahead as blocked for 7–33 steps while an open
heading existed, and the policy kept driving. :class:`HazardLabels` with ``guide=True`` adds
``obs["guide"]``: on such steps the side (+1 left, −1 right) that planner would turn to, else
0. The phase then raises the policy's probability of turning to that side on those steps
only (−log of the summed probability of the actions turning that way, weight ``guide_turn``),
and holds it (KL) on every other step. The labels come from the policy's own frames, so they
are ones its observation can explain (DAgger on every step of the privileged ``local``
planner, whose choices among headings 5° apart the sensors cannot explain, cut greedy success
to 28 %; README, ablations).
``--hp guide_straight=W`` (session 18) is the guide's other half. The turn guidance labels only
turns, and the probability of driving straight on fell with it everywhere: run 19 drove straight
on 23 % of its steps before the guided fine-tune that made ``ppo_scene2`` and on 0 % after it
(docs/results/gait_probe.py), so the shipped agent weaves between two turns on clear ground.
:class:`HazardLabels` with ``straight=True`` adds ``obs["guide_straight"]``: 1 on steps where
the same ``local-seen`` planner reads the way ahead as clear and its own action is straight on
(:func:`straight_label`), else 0; the phase raises the summed probability of the straight
actions on those steps (weight ``guide_straight``), and holds the policy (KL) on the rest.
``--hp guide_goal=W`` (session 19) labels the steps the two leave out: where the planner reads
the way ahead as clear and turns towards the goal (:func:`goal_label`). A curriculum trained
from random weights with the turn and straight-on guides at ``heading_gain=10`` reached 77.5 %
sampled on the hazard course but 35 % greedy, 21 of 40 at the time limit: on flat ground its
most likely action was straight on at every heading error from −30° to +30°
(docs/results/heading_probe.py). The straight-on labels come only where the rover is aligned,
and nothing but the progress reward taught it to turn back to the goal; with this term the
phase raises the probability of turning to the planner's side there too, so on every clear step
the policy is pulled to the planner's side (left, straight on, right), and on blocked ones by
the turn guidance.
``--hp hazard_shaping=W`` uses the same map signal differently: as potential-based reward
shaping in :class:`HazardLabels` (no labels, no head; session 8's run 13).
``--hp mirror_symmetry=W`` (session 17) needs no labels at all: the rover, its sensors and the
task have no left or right, so a policy should act on the mirror image of what it sees as it
acts on the original, mirrored (Yu, Turk & Liu 2018, for locomotion). The shipped camera agents
do not: they drive by dithering between soft left and hard right (or the reverse), never
straight, and follow a planner's "turn right" on half the steps it gives one
(docs/results/gait_probe.py, failure_diag.py). The phase feeds each rollout step's observation
mirrored (:func:`mirror_obs`: depth columns and lidar beams reversed, heading error, last turn
and roll negated) and pulls the two distributions, the mirrored one re-indexed by
:func:`mirror_actions`, toward their mean (cross-entropy to the detached mean, weight
``mirror_symmetry``), on every step.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import gymnasium as gym
import numpy as np

#: The observation key of the labels; training envs only.
HAZARD_KEY = "hazard"
#: The observation key of the turn guidance (``guide_turn``); training envs only.
GUIDE_KEY = "guide"
#: The observation key of the straight-on guidance (``guide_straight``); training envs only.
STRAIGHT_KEY = "guide_straight"
#: The observation key of the turn-to-the-goal guidance on clear ground (``guide_goal``); training envs only.
GOAL_KEY = "guide_goal"
#: Keys no extractor reads and no saved agent's observation space holds.
TRAINING_KEYS = (HAZARD_KEY, GUIDE_KEY, STRAIGHT_KEY, GOAL_KEY)
#: [-] weight of the KL(before ‖ after) term that keeps the policy's actions in the aux phase (PPG's β_clone).
CLONE_WEIGHT = 1.0
#: [-] the head's learning rate over the actor's: at the actor's rate and one pass per rollout,
#: a first version's head stayed at the labels' base rate (cross-entropy 0.24 against 0.23) for 17k steps.
HEAD_LR_SCALE = 10.0


def agent_space(space: gym.Space) -> gym.Space:
    """The observation space an agent acts on: ``space`` without the training-only labels."""
    if isinstance(space, gym.spaces.Dict) and any(k in space.spaces for k in TRAINING_KEYS):
        return gym.spaces.Dict({k: v for k, v in space.spaces.items() if k not in TRAINING_KEYS})
    return space


def n_labels(cfg: Any = None) -> int:
    """How many candidate headings (labels) the local planner's fan has (default planner: 25)."""
    from .baselines import LocalPlannerConfig

    cfg = cfg or LocalPlannerConfig()
    return 2 * int(math.floor(cfg.fan_deg / cfg.step_deg + 1e-9)) + 1


class HazardLabels(gym.Wrapper):
    """Training-only hazard signals from the true map around the rover.

    * ``labels`` (the auxiliary head's): adds ``obs["hazard"]`` (float32, one 0/1 per
      candidate heading, left to right as the planner's offsets run: −60° … +60°).
    * ``shaping`` > 0: adds potential-based shaping (Ng, Harada & Russell 1999) to the
      reward, F = γ·Φ(s′) − Φ(s) with Φ(s) = −shaping · :func:`hazard_ahead` (how steep
      the corridor straight ahead is, 0 below 10°, 1 at 20° or off the map) and Φ = 0 at
      an episode's end. Over an episode F's discounted sum is −Φ(s₀), a constant of the
      task, so it leaves the optimal policy unchanged; what it changes is when the signal arrives:
      turning towards a crater wall 3 m off costs at once, turning away from it pays at
      once, instead of one attitude penalty 2 steps (0.4 m) after the wall is reached.
      ``info["shaping"]`` holds F, so the episode log can record the env's own reward.
    * ``guide`` (the ``guide_turn`` term's): adds ``obs["guide"]`` (float32, shape (1,)):
      :func:`guide_label` of the ``local-seen`` planner's decision, which knows only the
      cells the env's last ``depth.stack`` depth frames and lidar scans returned.
    * ``straight`` (the ``guide_straight`` term's): adds ``obs["guide_straight"]`` (float32,
      shape (1,)): :func:`straight_label` of the same planner's decision.
    * ``goal`` (the ``guide_goal`` term's): adds ``obs["guide_goal"]`` (float32, shape (1,)):
      :func:`goal_label` of the same planner's decision.
    """

    def __init__(self, env: gym.Env, cfg: Any = None, *, labels: bool = True, shaping: float = 0.0,
                 gamma: float = 0.99, guide: bool = False, straight: bool = False, goal: bool = False) -> None:
        from .baselines import LocalPlannerConfig, SeenLocalPlannerAgent

        super().__init__(env)
        self.cfg = cfg or LocalPlannerConfig()
        self.with_labels = bool(labels)
        self.shaping = float(shaping)
        self.gamma = float(gamma)
        self._ahead = 0.0
        self.guide, self.straight, self.goal = bool(guide), bool(straight), bool(goal)
        self._seen = SeenLocalPlannerAgent(self.cfg) if guide or straight or goal else None
        spaces = dict(env.observation_space.spaces)
        if self.with_labels:
            spaces[HAZARD_KEY] = gym.spaces.Box(0.0, 1.0, (n_labels(self.cfg),), dtype=np.float32)
        if guide:
            spaces[GUIDE_KEY] = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        if straight:
            spaces[STRAIGHT_KEY] = gym.spaces.Box(0.0, 1.0, (1,), dtype=np.float32)
        if goal:
            spaces[GOAL_KEY] = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        if self.with_labels or guide or straight or goal:
            self.observation_space = gym.spaces.Dict(spaces)

    def _decision(self):
        from .baselines import local_decision

        return local_decision(self.env, self.cfg)

    def labels(self, decision=None) -> np.ndarray:
        d = decision if decision is not None else self._decision()
        return (~(d.max_slope_deg <= self.cfg.max_slope_deg)).astype(np.float32)  # inf (off the map) is a hazard

    def _observe(self, obs: dict, decision) -> dict:
        out = {**obs, HAZARD_KEY: self.labels(decision)} if self.with_labels else obs
        if self._seen is not None:
            seen = self._seen.decide(self.env)
            if self.guide:
                out = {**out, GUIDE_KEY: np.array([guide_label(seen, self.cfg.max_slope_deg)], np.float32)}
            if self.straight:
                out = {**out, STRAIGHT_KEY: np.array([straight_label(seen, self.cfg.max_slope_deg)], np.float32)}
            if self.goal:
                out = {**out, GOAL_KEY: np.array([goal_label(seen, self.cfg.max_slope_deg)], np.float32)}
        return out

    def _true_map_decision(self):
        """The ``local`` planner's decision on the true map, when the labels or the shaping need it
        (the guide alone does not: it asks the seen planner, and env.step stays cheaper)."""
        return self._decision() if self.with_labels or self.shaping > 0 else None

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        if self._seen is not None:
            self._seen.reset(self.env)
        d = self._true_map_decision()
        self._ahead = hazard_ahead(d) if d is not None else 0.0
        return self._observe(obs, d), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        d = self._true_map_decision()
        if self.shaping > 0:
            ahead = 0.0 if terminated else hazard_ahead(d)
            f = self.shaping * (self._ahead - self.gamma * ahead)  # γΦ(s′) − Φ(s), Φ = −shaping·ahead
            self._ahead = ahead
            reward = float(reward) + f
            info = {**info, "shaping": f}
        return self._observe(obs, d), reward, terminated, truncated, info


#: [deg] the corridor straight ahead counts as clear up to the first, fully hazardous from the
#: second (the attitude limit θ_max): the planner's 15° threshold sits in between.
SHAPING_RAMP_DEG = (10.0, 20.0)


def slope_ahead(decision) -> float:
    """[deg] the steepest ground on ``decision``'s corridor straight ahead (inf off the map)."""
    return float(decision.max_slope_deg[int(np.argmin(np.abs(decision.offsets_rad)))])


def hazard_ahead(decision) -> float:
    """How hazardous the corridor straight ahead is, in [0, 1]: its steepest ground (within
    the planner's 3 m) ramped over :data:`SHAPING_RAMP_DEG`; 1 when it leaves the map."""
    worst = slope_ahead(decision)
    lo, hi = SHAPING_RAMP_DEG
    return 1.0 if not math.isfinite(worst) else float(min(max((worst - lo) / (hi - lo), 0.0), 1.0))


def guide_label(decision, max_slope_deg: float = 15.0) -> float:
    """The side to turn to (+1 left, −1 right) when ``decision``'s corridor straight ahead is
    blocked (steeper than the planner's ``max_slope_deg``) and some candidate heading is open; else 0."""
    if not decision.feasible or slope_ahead(decision) <= max_slope_deg:
        return 0.0
    return float(np.sign(decision.heading_err_rad))  # not 0: the open heading chosen is not straight ahead


def straight_label(decision, max_slope_deg: float = 15.0) -> float:
    """1 when ``decision``'s corridor straight ahead is clear (not steeper than ``max_slope_deg``)
    and its own action drives straight on (ω = 0), else 0."""
    from lunar_env.env import ACTIONS

    clear = decision.feasible and slope_ahead(decision) <= max_slope_deg
    return float(clear and ACTIONS[int(decision.action)][1] == 0.0)


def goal_label(decision, max_slope_deg: float = 15.0) -> float:
    """The side ``decision``'s own action turns to (+1 left, −1 right) when its corridor straight
    ahead is clear (not steeper than ``max_slope_deg``) and it turns all the same (towards the goal);
    else 0. Where :func:`guide_label` and :func:`straight_label` are 0 on a feasible decision, this is not."""
    from lunar_env.env import ACTIONS

    clear = decision.feasible and slope_ahead(decision) <= max_slope_deg
    return float(np.sign(ACTIONS[int(decision.action)][1])) if clear else 0.0


def training_signals(pcfg) -> Optional[dict[str, Any]]:
    """The keyword arguments of :class:`HazardLabels` a preset's weights ask for (None: no wrapper):
    the one place the preset's training-only terms are mapped to the env's signals."""
    w = {k: float(getattr(pcfg, k, 0.0)) for k in ("aux_hazard", "hazard_shaping", "guide_turn", "guide_straight",
                                                  "guide_goal")}
    if not any(v > 0 for v in w.values()):
        return None
    return dict(labels=w["aux_hazard"] > 0, shaping=w["hazard_shaping"], gamma=float(getattr(pcfg, "gamma", 0.99)),
                guide=w["guide_turn"] > 0, straight=w["guide_straight"] > 0, goal=w["guide_goal"] > 0)


def turn_sides():
    """(n_actions,) the sign of each Table-1 action's turn rate (+1 left, 0 straight, −1 right)."""
    from lunar_env.env import ACTIONS

    return np.sign([w for _, w in ACTIONS]).astype(np.float32)


def mirror_actions() -> list[int]:
    """Table-1 action k → the index of its mirror image (the same speed, ω negated)."""
    from lunar_env.env import ACTIONS

    index = {a: k for k, a in enumerate(ACTIONS)}
    return [index[(v, -w)] for v, w in ACTIONS]  # -0.0 == 0.0: straight maps to itself


def mirror_obs(obs: dict) -> dict:
    """The observation of the mirror-image world (left and right swapped), for a batch.

    ``obs`` maps keys to tensors or arrays with a leading batch axis. Depth frames are
    (batch, stack, height, width): the columns reverse. Lidar scans reverse their beams
    (beam k ↔ beams−1−k, the fan is symmetric: lunar_env/sensors.py). The state's heading
    error (0) and last turn rate (3) change sign, and with ``state_attitude`` the roll (5);
    distance and speed do not. Other keys pass through unchanged.
    """
    out = dict(obs)
    flip = (lambda x: x.flip(-1)) if hasattr(obs["state"], "flip") else (lambda x: x[..., ::-1].copy())
    if "depth" in obs:
        out["depth"] = flip(obs["depth"])
    if "lidar" in obs:
        out["lidar"] = flip(obs["lidar"])
    state = obs["state"].clone() if hasattr(obs["state"], "clone") else np.array(obs["state"], copy=True)
    for i in (0, 3, 5):
        if i < state.shape[-1]:
            state[..., i] = -state[..., i]
    out["state"] = state
    return out


def auc(scores, labels) -> float:
    """Area under the ROC curve of ``scores`` for 0/1 ``labels`` (rank statistic; nan with one class)."""
    import torch as th

    pos = labels > 0.5
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if not n_pos or not n_neg:
        return float("nan")
    ranks = th.empty_like(scores, dtype=th.float64)
    ranks[scores.argsort()] = th.arange(1, len(scores) + 1, dtype=th.float64, device=scores.device)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


#: The guidance terms that pull the policy to a side on the steps they label: (observation key,
#: weight attribute, (nll, labelled share, agreement before, agreement after) column names).
SIDE_TERMS = ((GUIDE_KEY, "guide_turn", ("guide_nll", "guided", "agree_before", "agree_after")),
              (STRAIGHT_KEY, "guide_straight", ("straight_nll", "straight_guided", "straight_before", "straight_after")),
              (GOAL_KEY, "guide_goal", ("goal_nll", "goal_guided", "goal_before", "goal_after")))


def _side_targets(key, labels):
    """(mask, side) of a guidance term's labels: the steps it labels and the side each is pulled to
    (+1 left, −1 right, 0 straight on). The straight-on labels are 1 / 0; the others a side or 0."""
    labels = labels.reshape(-1)
    if key == STRAIGHT_KEY:
        return labels > 0.5, labels * 0
    return labels != 0, labels


def _agreement(sides, logp, mask, target) -> float:
    """Share of the ``mask``ed steps whose most likely action under ``logp`` turns to ``target``
    (+1 left, −1 right, 0 straight on; a value or one per masked step); NaN when none is masked."""
    return float((sides[logp[mask].argmax(-1)] == target).float().mean()) if mask.any() else float("nan")


class HazardAuxMixin:
    """The auxiliary phase for an SB3 PPO subclass (``class X(HazardAuxMixin, PPO)``).

    ``aux_hazard`` > 0 with ``obs["hazard"]`` in the observation space builds the head;
    ``guide_turn`` > 0 with ``obs["guide"]`` adds the turn-guidance term, ``guide_straight`` > 0 with
    ``obs["guide_straight"]`` the straight-on one, ``guide_goal`` > 0 with ``obs["guide_goal"]`` the
    turn-to-the-goal one on clear ground; ``mirror_symmetry`` > 0
    the mirror term (any observation); with none the class is PPO unchanged (and loads every
    checkpoint saved before).
    """

    aux_hazard: float = 0.0
    guide_turn: float = 0.0
    guide_straight: float = 0.0
    guide_goal: float = 0.0
    mirror_symmetry: float = 0.0
    aux_head = None
    aux_optimizer = None

    def _aux_terms(self) -> tuple[bool, bool, bool, bool]:
        """(head, guide, straight, goal): which terms the phase has, given the weights and the observation space."""
        space = self.observation_space
        keys = space.spaces if isinstance(space, gym.spaces.Dict) else {}
        return (self.aux_hazard > 0 and HAZARD_KEY in keys, self.guide_turn > 0 and GUIDE_KEY in keys,
                self.guide_straight > 0 and STRAIGHT_KEY in keys, self.guide_goal > 0 and GOAL_KEY in keys)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.aux_head = self.aux_optimizer = None
        head, guide, straight, goal = self._aux_terms()
        if not (head or guide or straight or goal or self.mirror_symmetry > 0):
            return
        import torch as th

        p = self.policy
        if head:
            self.aux_head = th.nn.Linear(p.mlp_extractor.latent_dim_pi, self.observation_space[HAZARD_KEY].shape[0]
                                         ).to(self.device)
        held = (p.mlp_extractor.value_net, p.value_net) if p.share_features_extractor else ()
        params = {id(x): x for m in (p.pi_features_extractor, p.mlp_extractor.policy_net, p.action_net, *held)
                  for x in m.parameters()}
        lr = self.lr_schedule(1.0) * float(getattr(p, "actor_lr_scale", 1.0))
        groups = [{"params": list(params.values()), "lr": lr}]
        if head:
            groups.append({"params": list(self.aux_head.parameters()), "lr": lr * HEAD_LR_SCALE})
        self.aux_optimizer = th.optim.Adam(groups)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        names, other = super()._get_torch_save_params()
        names = [*names, *(k for k in ("aux_head", "aux_optimizer") if getattr(self, k) is not None)]
        return names, other

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "aux_head", "aux_optimizer"]

    def train(self) -> None:
        super().train()
        if self.aux_optimizer is not None:
            self.aux_phase()

    def _heads(self, obs):
        """(action logits, aux logits, values or None) for a batch; values only when the
        actor and critic share the extractor, the case where the phase can move the critic."""
        from stable_baselines3.common.preprocessing import preprocess_obs

        p = self.policy
        features = p.pi_features_extractor(preprocess_obs(obs, p.observation_space, normalize_images=p.normalize_images))
        values = None
        if p.share_features_extractor:
            values = p.value_net(p.mlp_extractor.forward_critic(features))
        latent = p.mlp_extractor.forward_actor(features)
        return p.action_net(latent), (self.aux_head(latent) if self.aux_head is not None else None), values

    def _snapshot(self, buf, n: int, mirrored: bool = False):
        """The policy's log-probabilities, values and aux logits over the whole buffer, without gradients
        (``mirrored``: on each step's mirror image, :func:`mirror_obs`)."""
        import torch as th
        import torch.nn.functional as F

        logp, vals, auxs = [], [], []
        self.policy.set_training_mode(False)
        with th.no_grad():
            for idx in np.array_split(np.arange(n), max(1, n // 512)):
                obs = buf._get_samples(idx).observations
                logits, aux, v = self._heads(mirror_obs(obs) if mirrored else obs)
                logp.append(F.log_softmax(logits, -1))
                auxs.append(aux if aux is not None else th.zeros(len(idx), 0, device=logits.device))
                vals.append(v.flatten() if v is not None else th.zeros(len(idx), device=logits.device))
        self.policy.set_training_mode(True)
        return th.cat(logp), th.cat(vals), th.cat(auxs)

    def _mirror_agreement(self, buf, n: int, logp, perm) -> float:
        """Share of the buffer's steps whose most likely action under ``logp`` (a :meth:`_snapshot`),
        mirrored, is the most likely action on the mirrored observation (1 for a symmetric policy)."""
        mirrored = self._snapshot(buf, n, mirrored=True)[0]
        return float((perm[logp.argmax(-1)] == mirrored.argmax(-1)).float().mean())

    def aux_phase(self) -> dict[str, float]:
        """``n_epochs`` passes over the rollout in minibatches: the head learns the labels and
        the guided steps' policy turns to the guide's side, while the policy is held to its
        pre-phase actions (KL; with the guide, on the unguided steps) and, with a shared
        extractor, the critic to its pre-phase values (squared error over their variance).
        Returns and logs the phase's means, the head's AUC over the buffer after the phase,
        the share of guided steps whose most likely action turns to the guide's side before
        and after it, and the drift the phase left: KL and relative value change over the buffer."""
        import torch as th
        import torch.nn.functional as F

        _, guide, straight, goal = self._aux_terms()
        head = self.aux_head is not None
        mirror = self.mirror_symmetry > 0
        buf = self.rollout_buffer
        n = buf.buffer_size * buf.n_envs
        if not buf.generator_ready:
            next(buf.get(n))  # flattens the buffer's arrays in place
        old, old_v, _ = self._snapshot(buf, n)
        v_scale = float(old_v.var()) + 1e-8
        sides = th.as_tensor(turn_sides(), device=old.device)
        perm = th.as_tensor(mirror_actions(), device=old.device)
        terms = [(key, getattr(self, weight), names)
                 for (key, weight, names), on in zip(SIDE_TERMS, (guide, straight, goal)) if on]
        sums = dict.fromkeys((["bce", "positive"] if head else []) + [x for *_, names in terms for x in names[:2]]
                             + (["mirror_js"] if mirror else []), 0.0)
        agree_before = self._mirror_agreement(buf, n, old, perm) if mirror else None
        batches = 0
        order = [idx for _ in range(self.n_epochs)  # as many passes as PPO's own update makes
                 for idx in np.array_split(np.random.permutation(n), max(1, n // self.batch_size))]
        for idx in order:
            obs = buf._get_samples(idx).observations
            logits, aux, values = self._heads(obs)
            logp = F.log_softmax(logits, -1)
            at = th.as_tensor(idx, device=old.device)
            kl_each = (old[at].exp() * (old[at] - logp)).sum(-1)
            held = th.ones_like(kl_each, dtype=th.bool)  # the steps no guidance term labels
            loss = 0.0
            if head:
                target = obs[HAZARD_KEY]
                bce = F.binary_cross_entropy_with_logits(aux, target)
                loss = loss + self.aux_hazard * bce
                sums["bce"] += bce.item()
                sums["positive"] += float(target.mean())
            for key, weight, (nll_name, share_name, _, _) in terms:
                m, side = _side_targets(key, obs[key])
                held &= ~m
                if m.any():
                    toward = sides[None, :] == side[m][:, None]
                    nll = -th.logsumexp(logp[m].masked_fill(~toward, -math.inf), -1).mean()
                    loss = loss + weight * nll
                    sums[nll_name] += nll.item()
                sums[share_name] += float(m.float().mean())
            if mirror:
                mlogits = self._heads(mirror_obs(obs))[0]
                mlogp = F.log_softmax(mlogits, -1)[:, perm]  # [:, a]: log π(mirror of a | mirrored obs)
                mean = 0.5 * (logp.exp() + mlogp.exp()).detach()
                ce = -(mean * logp).sum(-1).mean() - (mean * mlogp).sum(-1).mean()
                loss = loss + self.mirror_symmetry * ce
                ent = -(mean * mean.clamp_min(1e-12).log()).sum(-1).mean()
                sums["mirror_js"] += 0.5 * (ce.item() - 2 * ent.item())  # Jensen-Shannon divergence [nats]
            kl_each = kl_each[held]
            if len(kl_each):
                loss = loss + CLONE_WEIGHT * kl_each.mean()
            if values is not None:
                loss = loss + CLONE_WEIGHT * F.mse_loss(values.flatten(), old_v[at]) / v_scale
            self.aux_optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_([x for g in self.aux_optimizer.param_groups for x in g["params"]],
                                        self.max_grad_norm)
            self.aux_optimizer.step()
            batches += 1
        out = {k: v / max(batches, 1) for k, v in sums.items()}
        new, new_v, aux_all = self._snapshot(buf, n)
        if mirror:
            out["mirror_agree_before"] = agree_before
            out["mirror_agree_after"] = self._mirror_agreement(buf, n, new, perm)
        if head:
            labels = th.as_tensor(buf.observations[HAZARD_KEY].reshape(n, -1), device=aux_all.device)
            out["auc"] = auc(aux_all.flatten(), labels.flatten())
        for key, _, (*_, before, after) in terms:
            m, side = _side_targets(key, th.as_tensor(buf.observations[key].reshape(n), device=old.device))
            for name, lp in ((before, old), (after, new)):
                out[name] = _agreement(sides, lp, m, side[m])
        out["kl"] = float((old.exp() * (old - new)).sum(-1).mean())
        out["value_drift"] = float(((new_v - old_v) ** 2).mean()) / v_scale
        for k, v in out.items():
            self.logger.record(f"aux_hazard/{k}", v)
        self._log_phase(out)
        return out

    def _log_phase(self, out: dict[str, float]) -> None:
        """One row per phase in the run folder's ``aux_hazard.csv`` (TensorBoard is optional)."""
        if not self.tensorboard_log:
            return
        from pathlib import Path

        path = Path(self.tensorboard_log).parent / "aux_hazard.csv"
        head = not path.exists()
        with path.open("a") as f:
            if head:
                f.write("timesteps," + ",".join(out) + "\n")
            f.write(f"{self.num_timesteps}," + ",".join(f"{v:.6g}" for v in out.values()) + "\n")
