"""Behaviour cloning of the A* planner into a PPO policy (beyond the paper).

PPO from scratch, or from the scene1 policy, learns scene2's craters slowly: over
280k physics steps its training success stayed at 30-45 % with no trend, every failure
a pitch or roll past 20° at a crater wall. The A* follower, which sees the whole map,
reaches 98.5 % of the same goals. So before the RL stage the policy can first learn to
imitate A* from its own sensors (depth, lidar and the goal state; never the map), and
PPO then fine-tunes it with the paper's reward.

Demonstrations follow DART (Laskey et al. 2017): the expert labels every step, but
with probability ``noise`` a random action is driven instead, so the data holds the
recoveries a cloned policy needs once it drifts off the expert's path. Episodes on
which A* finds no path are dropped (the expert would only drive straight at the goal).

The expert is A* (``--bc-expert astar``), the privileged local planner
(``--bc-expert local``, agents/baselines.py), which steers by the true slope a few
metres ahead: its turns are ones the rover's sensors can explain, where A*'s follow a
global plan they cannot see; or that planner limited to the cells its own depth frames
and lidar returned in the last ``depth.stack`` steps (``--bc-expert local-seen``): it
knows no more than the policy's observation holds, so every label is one the policy
could in principle reproduce. With the hazard fan in the policy's state (``--hp seen_fan=K``,
agents/seen_fan.py) the demonstrations carry it too, and ``--bc-expert local-seen-fan`` is
the planner that fan is read from (slopes fitted to the returns of the last K steps): each
label is then a function of the fan and the heading error, both inputs of the policy.
With ``--bc-soft T`` a local expert's label is soft: every candidate heading
clear of hazards lends the action that steers toward it the weight exp(−Δscore / T),
Δscore its goal-ward score's gap to the best (agents/baselines.py
``action_distribution``), and the policy learns that distribution; candidates 5°
apart score nearly alike yet may map to different actions, so hard labels between
them are near-arbitrary.
With ``--dagger-iters N`` (DAgger, Ross et al. 2011)
each further round drives the policy cloned so far (the expert with probability
β = 0.5^round), the expert labels every state the policy reached, and the policy is
retrained on everything collected: the states a clone drifts into are the ones it
must learn to recover from.

Besides the action (cross-entropy), the critic learns the discounted return of each
demonstration step, so PPO's first updates do not start from an untrained value.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional

import numpy as np

from .vec_env import worker_env

if TYPE_CHECKING:
    from .train_spec import TrainSpec

#: Map seeds of demonstrations: away from training's (< 2**31) and evaluation's (2**40 +).
DEMO_MAP_SEED_BASE = 2**36


@dataclass(frozen=True)
class CloneConfig:
    """What ``train --bc-episodes`` does before RL (recorded in the run)."""

    episodes: int = 0  # A* demonstration episodes (0 = no cloning)
    noise: float = 0.2  # [-] DART: chance a random action is driven instead of the expert's
    expert: str = "astar"  # who labels: "astar" (whole map), "local" (true slope a few metres ahead), "local-seen" (what its sensors returned), "local-seen-fan" (the slopes fitted to the fan's returns)
    dagger_iters: int = 0  # further rounds that drive the clone and aggregate the expert's labels (DAgger)
    episodes_per_map: int = 5  # demonstrations per procedural map
    epochs: int = 4  # passes over the demonstrations
    batch_size: int = 256
    lr: float = 3e-4
    value_coef: float = 0.5  # weight of the critic's return regression
    gamma: float = 0.99  # discount of the returns the critic regresses on
    fan: int = 0  # [steps] the hazard fan's memory in the policy's state (``--hp seen_fan``; 0: none)
    soft: float = 0.0  # [rad] temperature of soft labels from a local planner's heading scores (0: its action alone)


class CloneError(ValueError):
    """Bad cloning input (no demonstrations, noise out of range)."""


def clone_config(spec: Any, gamma: float = 0.99, fan: Optional[int] = None) -> CloneConfig:
    """The cloning a :class:`~.train_spec.TrainSpec` asks for (``--bc-*``, ``--dagger-iters``;
    the hazard fan's memory from ``--hp seen_fan`` unless ``fan`` is given)."""
    if fan is None:
        fan = int(spec.hyper.get("seen_fan", 0) or 0)
    return CloneConfig(episodes=spec.bc_episodes, noise=spec.bc_noise, epochs=spec.bc_epochs, gamma=gamma,
                       expert=spec.bc_expert, dagger_iters=spec.dagger_iters, fan=int(fan), soft=spec.bc_soft)


def check_clone(cfg: CloneConfig) -> None:
    """Refuse cloning settings that cannot work, saying what to change (``train`` calls this
    before it writes anything)."""
    if cfg.episodes < 1:
        raise CloneError(f"--bc-episodes must be at least 1 to clone an expert, got {cfg.episodes}")
    if not 0.0 <= cfg.noise < 1.0:
        raise CloneError(f"--bc-noise must be in [0, 1), got {cfg.noise}")
    if cfg.expert not in EXPERTS:
        raise CloneError(f"unknown --bc-expert {cfg.expert!r}; valid experts are: {', '.join(EXPERTS)}")
    if cfg.dagger_iters < 0:
        raise CloneError(f"--dagger-iters must be ≥ 0, got {cfg.dagger_iters}")
    if cfg.expert == "local-seen-fan" and cfg.fan < 1:
        raise CloneError("--bc-expert local-seen-fan decides on the hazard fan's measured slopes, so the policy must "
                         "see that fan: add --hp seen_fan=K (16 as the fan agents)")
    if not cfg.soft >= 0:
        raise CloneError(f"--bc-soft must be ≥ 0 rad, got {cfg.soft}")
    if cfg.soft > 0 and cfg.expert == "astar":
        raise CloneError("--bc-soft spreads a local planner's label over its near-best headings; A* has no heading "
                         "scores: use --bc-expert local, local-seen or local-seen-fan, or drop --bc-soft")
    if cfg.epochs < 1 or cfg.batch_size < 1 or not cfg.lr > 0:
        raise CloneError(f"cloning needs epochs ≥ 1, batch_size ≥ 1 and lr > 0, got {asdict(cfg)}")


def _astar_expert():
    from .follower import AStarAgent

    return AStarAgent()


def _local_expert():
    from .baselines import LocalPlannerAgent

    return LocalPlannerAgent()


def _seen_expert():
    from .baselines import SeenLocalPlannerAgent

    return SeenLocalPlannerAgent()


def _seen_fan_expert(fan: int):
    from .seen_fan import FanPerception

    # the planner the policy's hazard fan is read from (agents/seen_fan.py): its decision is
    # a function of the fan and the heading, both in the policy's state
    return FanPerception(fan).planner


#: Expert name → factory of an :class:`agents.agent.Agent` (given the fan's memory, 0 without
#: one); one that may fail to plan says why in ``plan_error`` (the local planners never fail).
EXPERTS: dict[str, Callable[[int], Any]] = {
    "astar": lambda fan: _astar_expert(), "local": lambda fan: _local_expert(),
    "local-seen": lambda fan: _seen_expert(), "local-seen-fan": _seen_fan_expert,
}


def collect_demonstrations(env, cfg: CloneConfig, seed: int, first: int = 0, count: Optional[int] = None,
                           learner: Any = None, beta: float = 1.0) -> dict[str, Any]:
    """Drive episodes ``first .. first+count-1`` in ``env``, the expert labelling every step.

    Episode k starts from ``env.reset(seed=seed + k)`` on procedural map
    ``DEMO_MAP_SEED_BASE + seed + k // episodes_per_map`` and draws its noise from its
    own generator, so a split into shards (one per worker) gives the same data.
    Each step drives the expert's action with probability ``beta`` and otherwise
    ``learner``'s (an agent with ``reset(env, seed)`` and ``act(obs, env)``: DAgger),
    then a random action instead with probability ``cfg.noise`` (DART).

    Returns a dict with ``obs`` (dict of stacked arrays), ``actions`` (the expert's
    labels), ``returns`` (discounted return from each step), and the counts
    ``episodes`` (kept), ``successes`` and ``dropped`` (A* found no path); with
    ``cfg.soft`` also ``probs`` (N, n_actions): the soft labels
    (:func:`agents.baselines.action_distribution`).
    """
    from .baselines import action_distribution

    check_clone(cfg)
    count = cfg.episodes - first if count is None else count
    expert = EXPERTS[cfg.expert](cfg.fan)
    n_actions = int(env.action_space.n)
    keys = list(env.observation_space.spaces)
    buf: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    actions: list[np.ndarray] = []
    returns: list[np.ndarray] = []
    probs: list[np.ndarray] = []
    successes = dropped = kept = 0
    procedural = getattr(env, "_fixed_map", None) is None
    for k in range(first, first + count):
        rng = np.random.default_rng([seed, k])
        opts = {"map_seed": DEMO_MAP_SEED_BASE + seed + k // max(1, cfg.episodes_per_map)} if procedural else {}
        obs, info = env.reset(seed=seed + k, options=opts)
        expert.reset(env, seed + k)
        if learner is not None:
            learner.reset(env, seed + k)
        if getattr(expert, "plan_error", None) is not None:
            dropped += 1
            continue
        ep_obs: dict[str, list[np.ndarray]] = {key: [] for key in keys}
        ep_act: list[int] = []
        ep_rew: list[float] = []
        ep_p: list[np.ndarray] = []
        while True:
            if cfg.soft:
                d = expert.decide(env)
                label = int(d.action)
                ep_p.append(action_distribution(d, expert.cfg, cfg.soft).astype(np.float32))
            else:
                label = int(expert.act(obs, env))
            for key in keys:
                ep_obs[key].append(obs[key])
            ep_act.append(label)
            drive = label
            if learner is not None and rng.random() >= beta:
                drive = int(learner.act(obs, env))
            if rng.random() < cfg.noise:
                drive = int(rng.integers(n_actions))
            obs, reward, term, trunc, info = env.step(drive)
            ep_rew.append(float(reward))
            if term or trunc:
                break
        g, ret = 0.0, np.empty(len(ep_rew), np.float32)
        for t in range(len(ep_rew) - 1, -1, -1):
            g = ep_rew[t] + cfg.gamma * g
            ret[t] = g
        for key in keys:
            buf[key].append(np.stack(ep_obs[key]))
        actions.append(np.asarray(ep_act, np.int64))
        returns.append(ret)
        if cfg.soft:
            probs.append(np.stack(ep_p))
        kept += 1
        successes += bool(info.get("is_success"))
    space = env.observation_space.spaces
    soft = {"probs": np.concatenate(probs) if probs else np.zeros((0, n_actions), np.float32)} if cfg.soft else {}
    return {
        **soft,
        "obs": {key: (np.concatenate(v) if v else np.zeros((0, *space[key].shape), space[key].dtype))
                for key, v in buf.items()},
        "actions": np.concatenate(actions) if actions else np.zeros(0, np.int64),
        "returns": np.concatenate(returns) if returns else np.zeros(0, np.float32),
        "episodes": kept,
        "successes": successes,
        "dropped": dropped,
    }


def merge_demonstrations(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Concatenate shards from :func:`collect_demonstrations`, in order."""
    if not parts:
        raise CloneError("no demonstration shards to merge")
    merged = {
        "obs": {k: np.concatenate([p["obs"][k] for p in parts]) for k in parts[0]["obs"]},
        "actions": np.concatenate([p["actions"] for p in parts]),
        "returns": np.concatenate([p["returns"] for p in parts]),
    }
    if all("probs" in p for p in parts):
        merged["probs"] = np.concatenate([p["probs"] for p in parts])
    for key in ("episodes", "successes", "dropped"):
        merged[key] = int(sum(p[key] for p in parts))
    if not len(merged["actions"]):
        raise CloneError(f"A* found no path in any of the {merged['dropped']} demonstration episodes; nothing to clone")
    return merged


def dagger_beta(round_: int) -> float:
    """Share of steps the expert drives in DAgger round ``round_`` (0 = plain demonstrations)."""
    return 0.5 ** int(round_)


def clone_policy(policy, demos: dict[str, Any], cfg: CloneConfig, seed: int,
                 progress: Optional[Callable[[int, dict[str, float]], None]] = None) -> dict[str, Any]:
    """Train an SB3 actor-critic ``policy`` on the demonstrations; returns per-epoch stats.

    The loss is cross-entropy on the expert's action (on its soft labels where the
    demonstrations hold ``probs``) plus ``value_coef`` times the squared error of the
    critic against the discounted return. Accuracy is the share of steps where the
    policy's most likely action is the expert's.
    """
    import torch as th

    check_clone(cfg)
    obs, actions, returns = demos["obs"], demos["actions"], demos["returns"]
    probs = demos.get("probs")
    n = len(actions)
    gen = np.random.default_rng(seed)
    opt = th.optim.Adam(policy.parameters(), lr=cfg.lr)
    device = policy.device
    policy.set_training_mode(True)
    history = []
    t0 = time.perf_counter()
    for epoch in range(cfg.epochs):
        order = gen.permutation(n)
        tot = {"loss": 0.0, "ce": 0.0, "value": 0.0, "accuracy": 0.0}
        for b in range(0, n, cfg.batch_size):
            idx = order[b:b + cfg.batch_size]
            ob = {k: th.as_tensor(v[idx], device=device) for k, v in obs.items()}
            act = th.as_tensor(actions[idx], device=device)
            ret = th.as_tensor(returns[idx], device=device)
            features = policy.extract_features(ob)
            if policy.share_features_extractor:
                latent_pi, latent_vf = policy.mlp_extractor(features)
            else:
                latent_pi = policy.mlp_extractor.forward_actor(features[0])
                latent_vf = policy.mlp_extractor.forward_critic(features[1])
            logits = policy.action_net(latent_pi)
            values = policy.value_net(latent_vf)
            target = act if probs is None else th.as_tensor(probs[idx], device=device)
            ce = th.nn.functional.cross_entropy(logits, target)
            v_loss = th.nn.functional.mse_loss(values.flatten(), ret)
            loss = ce + cfg.value_coef * v_loss
            opt.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            opt.step()
            best = logits.detach().argmax(dim=1)
            m = len(idx)
            tot["loss"] += float(loss.detach()) * m
            tot["ce"] += float(ce.detach()) * m
            tot["value"] += float(v_loss.detach()) * m
            tot["accuracy"] += float((best == act).float().mean()) * m
        stats = {k: v / n for k, v in tot.items()}
        stats["epoch"] = epoch + 1
        history.append(stats)
        if progress:
            progress(epoch + 1, stats)
    policy.set_training_mode(False)
    return {"samples": n, "epochs": history, "wall_s": time.perf_counter() - t0,
            "chance_ce": math.log(int(policy.action_space.n))}


# ------------------------------------------------------- cloning before RL (train --bc-episodes)
def _collect_shard(stage: str, mode: str, small: bool, overrides: dict[str, Any], cfg, seed: int,
                   first: int, count: int, learner_dir: str = "", beta: float = 1.0) -> dict[str, Any]:
    """One worker's share of the demonstrations (module level, so it pickles).

    ``learner_dir``: a saved policy that drives (sampled) when the expert does not (DAgger).
    """
    env = worker_env(stage, mode, small, overrides)
    if cfg.fan:  # the policy's state ends with the hazard fan, built as in training (agents/vec_env.py)
        from .seen_fan import SeenFanState

        env = SeenFanState(env, cfg.fan)
    try:
        learner = None
        if learner_dir:
            from .store import load_policy

            learner = load_policy(Path(learner_dir), env.observation_space, env.action_space, greedy=False)
        return collect_demonstrations(env, cfg, seed, first=first, count=count, learner=learner, beta=beta)
    finally:
        env.close()


def clone_expert(model, spec: "TrainSpec", pcfg, workers: int = 1, out: Optional[Path] = None,
                 report: Optional[Callable[[str], None]] = None) -> dict[str, Any]:
    """Behaviour-clone the expert into ``model``'s policy on the first stage (``--bc-episodes``).

    Demonstrations are collected in ``spec.mode`` on procedural maps no training or
    evaluation episode uses, split over ``workers`` processes (the data does not depend
    on the split). With ``--dagger-iters N``, N more rounds of ``bc_episodes`` episodes
    each are driven by the clone so far (saved to ``out/dagger/`` for the workers),
    labelled by the expert, and added to the data before retraining. Returns what was
    done, for train.json and agent.json.
    """
    from .store import save_policy

    cfg = clone_config(spec, gamma=pcfg.gamma, fan=int(getattr(pcfg, "seen_fan", 0) or 0))
    stage = spec.stages[0]
    t0 = time.perf_counter()
    workers = max(1, min(int(workers), cfg.episodes))
    data: list[dict[str, Any]] = []
    rounds: list[dict[str, Any]] = []
    res: dict[str, Any] = {}
    t_collect = 0.0
    for r in range(cfg.dagger_iters + 1):
        beta = dagger_beta(r)
        learner_dir = ""
        if r > 0:
            assert out is not None, "DAgger rounds need a run folder for the clone"
            learner_dir = str(out / "dagger")
            save_policy(model, Path(learner_dir), spec.algo, pcfg, {"stage": stage, "dagger_round": r})
        base = r * cfg.episodes  # every round has episodes (and maps) of its own
        bounds = np.linspace(0, cfg.episodes, workers + 1).astype(int)
        jobs = [(stage, spec.mode, spec.small, dict(spec.overrides), cfg, spec.seed, base + int(a), int(b - a),
                 learner_dir, beta) for a, b in zip(bounds[:-1], bounds[1:])]
        tag = f"cloning {cfg.expert}" + (f" (DAgger round {r}/{cfg.dagger_iters}, expert drives {100 * beta:.0f}%)"
                                          if cfg.dagger_iters else "")
        if report:
            report(f"{tag}: collecting {cfg.episodes} episodes on {stage} ({spec.mode}, {workers} worker(s))")
        tc = time.perf_counter()
        if workers == 1:
            parts = [_collect_shard(*jobs[0])]
        else:
            import multiprocessing as mp

            # Pool's exit terminates the workers: after Ctrl-C they stop at once instead of
            # finishing their shards (they ignore SIGINT themselves).
            with mp.get_context("forkserver").Pool(workers) as pool:
                parts = pool.starmap(_collect_shard, jobs)
        part = merge_demonstrations(parts)
        del parts
        t_collect += time.perf_counter() - tc
        data.append(part)
        demos = merge_demonstrations(data) if len(data) > 1 else part
        if report:
            report(f"{tag}: {len(part['actions'])} steps from {part['episodes']} episodes "
                   f"({part['successes']} reached the goal, {part['dropped']} had no path); "
                   f"training {cfg.epochs} epoch(s) on {len(demos['actions'])} steps")
        res = clone_policy(model.policy, demos, cfg, spec.seed + r,
                           progress=(lambda e, st: report(f"{tag}: epoch {e}/{cfg.epochs}, accuracy "
                                                          f"{100 * st['accuracy']:.1f}%, cross-entropy {st['ce']:.3f}"))
                           if report else None)
        rounds.append({"round": r, "beta": beta, "episodes": part["episodes"], "successes": part["successes"],
                       "steps": int(len(part["actions"])), "final": res["epochs"][-1]})
        del demos
    return {
        "config": asdict(cfg), "stage": stage, "mode": spec.mode,
        "episodes": sum(d["episodes"] for d in data), "successes": sum(d["successes"] for d in data),
        "dropped": sum(d["dropped"] for d in data), "samples": res["samples"], "epochs": res["epochs"],
        "rounds": rounds, "collect_s": t_collect, "wall_s": time.perf_counter() - t0,
    }
