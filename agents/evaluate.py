"""Evaluation on fixed seeds (Table 3) and comparison of agents on the test scenes (Table 5).

Every agent sees the same maps, starts and goals: episode ``k`` of an evaluation with
seed ``s`` resets with ``seed = s + k`` and map seed ``EVAL_MAP_SEED_BASE + s + k //
episodes_per_map``. Training draws map seeds below 2³¹, so evaluation maps are held
out.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from .metrics import EpisodeStats, aggregate
from .store import PolicyAgent

EVAL_MAP_SEED_BASE = 2**40  # above every training map seed (those are < 2**31)

#: The paper's figures, for printing beside ours.
PAPER_TABLE3 = {  # Table 3: PPO per training scene
    "scene1": {"success_rate": 0.995, "path_length_m": 21.35, "slip_rate": 0.0122, "slip_angle_deg": 1.1178},
    "scene2": {"success_rate": 0.951, "path_length_m": 53.48, "slip_rate": 0.0165, "slip_angle_deg": 1.5815},
    "scene3": {"success_rate": 0.886, "path_length_m": 217.32, "slip_rate": 0.0266, "slip_angle_deg": 1.9710},
}
PAPER_TABLE5 = {  # Table 5: test scenes, 10 start/goal pairs each, > 500 m apart
    "ppo": {"path_length_m": 845.78, "slip_rate": 0.0276, "slip_angle_deg": 2.0648, "max_pitch_deg": 13.3583, "max_roll_deg": 8.4252},
    "dqn": {"path_length_m": 851.66, "slip_rate": 0.0528, "slip_angle_deg": 2.9362, "max_pitch_deg": 17.8628, "max_roll_deg": 8.5486},
    "astar": {"path_length_m": 691.54, "slip_rate": 0.0844, "slip_angle_deg": 3.6952, "max_pitch_deg": 18.575, "max_roll_deg": 13.5572},
}


class RandomAgent:
    """Uniformly random actions (a floor for every metric)."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, env, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs, env=None) -> int:
        return int(self.rng.integers(10))


class AStarFollower:
    """Adapter: the A* planner + path follower with the agent interface."""

    name = "astar"

    def __init__(self, **kwargs: Any) -> None:
        from .astar import AStarAgent

        self.inner = AStarAgent(**kwargs)

    def reset(self, env, seed: int | None = None) -> None:
        self.inner.reset(env)

    def act(self, obs, env) -> int:
        return int(self.inner.predict(obs, env))

    @property
    def path_xy(self):
        return getattr(self.inner, "path_xy", None)


def resolve_agent_path(spec: str) -> Path:
    """A saved agent's folder from a path or a shipped agent's name."""
    from .store import AgentError, list_agents, shipped_agents_dir

    p = Path(spec).expanduser()
    if p.is_dir():
        return p
    shipped = list_agents(shipped_agents_dir())
    if spec in shipped:
        return shipped[spec]
    names = ", ".join(sorted(shipped)) or "none shipped yet"
    raise AgentError(f"agent '{spec}' is neither a folder with agent.json nor a shipped agent ({names}); "
                     "also valid: astar, random, astar+NAME (A* waypoints for a trained agent)")


def make_agent(spec: str, env, seed: int = 0, greedy: bool | None = None):
    """An agent from a spec: ``astar``, ``random``, a saved-agent folder or a shipped name,
    or ``astar+AGENT``: A* waypoints with that agent as the local planner."""
    if spec == "astar":
        return AStarFollower()
    if spec == "random":
        return RandomAgent(seed)
    from .store import load_policy

    if spec.startswith("astar+"):
        from .hierarchical import WaypointPolicyAgent

        folder = resolve_agent_path(spec[len("astar+"):])
        inner = load_policy(folder, env.observation_space, env.action_space, name=folder.name, greedy=greedy)
        return WaypointPolicyAgent(inner, name=f"astar+{folder.name}")

    folder = resolve_agent_path(spec)
    return load_policy(folder, env.observation_space, env.action_space, name=folder.name, greedy=greedy)


def run_episode(env, agent, seed: int, map_seed: Optional[int], options: Optional[dict] = None,
                record_path: bool = False) -> dict[str, Any]:
    """One episode; returns its metrics record (plus the path if asked)."""
    opts = dict(options or {})
    if map_seed is not None:
        opts["map_seed"] = map_seed
    obs, info = env.reset(seed=seed, options=opts)
    agent.reset(env, seed)
    stats = EpisodeStats(env.cfg.control_dt)
    stats.start(info)
    slip_trace = []
    while True:
        obs, reward, term, trunc, info = env.step(agent.act(obs, env))
        stats.add(info, reward)
        if record_path:
            slip_trace.append((info["slip_measured"], info["slip_angle_measured_deg"], info["slip_model"],
                               info["slip_angle_model_deg"]))
        if term or trunc:
            break
    rec = stats.finish(info)
    rec["seed"] = seed
    rec["map_seed"] = env.map_seed
    if record_path:
        rec["path"] = np.array(env.path)
        rec["slip_trace"] = np.array(slip_trace)
        rec["start"] = env.start.copy()
        rec["goal"] = env.goal.copy()
        planned = getattr(agent, "path_xy", None)
        if planned is not None:
            rec["planned_path"] = np.asarray(planned)
    return rec


def evaluate(
    agent_spec: str,
    stage: str,
    episodes: int = 200,
    seed: int = 0,
    mode: str = "physics",
    small: bool = False,
    episodes_per_map: int = 10,
    progress: Optional[Callable[[int, int, dict], None]] = None,
    env=None,
    record_paths: bool = False,
    torch_threads: int = 1,
    greedy: bool | None = None,
) -> dict[str, Any]:
    """Table 3's figures (and more) for one agent on one stage, as ``eval --json`` prints them."""
    import torch

    from lunar_env.env import LunarRoverEnv

    # One observation at a time: more intra-op threads only fight the physics and any
    # training beside us (measured: 9 s an episode with 2 threads next to a trainer, 1 s with 1).
    torch.set_num_threads(torch_threads)
    own = env is None
    if own:
        env = LunarRoverEnv(stage, mode=mode, small=small)
    agent = make_agent(agent_spec, env, seed, greedy=greedy)
    t0 = time.perf_counter()
    recs = []
    procedural = env._fixed_map is None
    try:
        for k in range(episodes):
            ms = EVAL_MAP_SEED_BASE + seed + k // max(1, episodes_per_map) if procedural else None
            rec = run_episode(env, agent, seed + k, ms, record_path=record_paths)
            recs.append(rec)
            if progress:
                progress(k + 1, episodes, rec)
    finally:
        if own:
            env.close()
    out = {
        "agent": getattr(agent, "name", agent_spec),
        "agent_spec": agent_spec,
        "stage": env.cfg.name,
        "mode": env.cfg.mode,
        "seed": seed,
        "actions": ("greedy" if agent.greedy else "sampled") if isinstance(agent, PolicyAgent) else "planner",
        **aggregate(recs),
        "terrain": env.hm.provenance.describe() if env.hm is not None else "",
        "wall_s": time.perf_counter() - t0,
    }
    base = stage.split("-")[0]
    if base in PAPER_TABLE3 and not small:
        out["paper"] = PAPER_TABLE3[base]
    if record_paths:
        out["episodes_detail"] = recs
    return out


def compare(
    agents: dict[str, str],
    stages: list[str],
    episodes: int = 10,
    seed: int = 0,
    mode: str = "physics",
    small: bool = False,
    progress: Optional[Callable[[str], None]] = None,
    record_paths: bool = False,
) -> dict[str, Any]:
    """Table 5: every agent on every stage with the same seeds; means over all episodes."""
    from .metrics import aggregate as agg

    per_agent: dict[str, list] = {name: [] for name in agents}
    per_stage: dict[str, dict[str, Any]] = {}
    detail: dict[str, dict[str, Any]] = {}
    for stage in stages:
        per_stage[stage] = {}
        for name, spec in agents.items():
            if progress:
                progress(f"compare: {name} on {stage}…")
            res = evaluate(spec, stage, episodes=episodes, seed=seed, mode=mode, small=small,
                           episodes_per_map=episodes, record_paths=True)
            eps = res.pop("episodes_detail")
            per_agent[name].extend(eps)
            per_stage[stage][name] = {k: v for k, v in res.items() if k != "paper"}
            if record_paths:
                detail.setdefault(stage, {})[name] = eps
    out = {
        "stages": stages,
        "mode": mode,
        "small": small,
        "seed": seed,
        "episodes_per_stage": episodes,
        "agents": {name: {"agent": name, "stages": stages, **agg(eps)} for name, eps in per_agent.items()},
        "per_stage": per_stage,
        "paper": PAPER_TABLE5,
    }
    if record_paths:
        out["_detail"] = detail
    return out


def format_eval(res: dict[str, Any]) -> str:
    """Table 3 style, ours beside the paper's where it has the stage."""
    paper = res.get("paper", {})

    def pv(key: str, fmt: str) -> str:
        return format(paper[key], fmt) if key in paper else "—"

    pl = res["path_length_m"]
    rows = [
        ("success rate", f"{100 * res['success_rate']:.1f} %", pv("success_rate", ".1%")),
        ("mean path length (successes) [m]", f"{pl:.2f}" if pl is not None else "—", pv("path_length_m", ".2f")),
        ("mean slip rate, measured", f"{res['slip_rate_measured']:.4f}", pv("slip_rate", ".4f")),
        ("mean slip angle, measured [deg]", f"{res['slip_angle_measured_deg']:.4f}", pv("slip_angle_deg", ".4f")),
        ("mean slip rate, model (Eq. 6)", f"{res['slip_rate_model']:.4f}", "—"),
        ("mean slip angle, model (Eq. 6) [deg]", f"{res['slip_angle_model_deg']:.4f}", "—"),
        ("mean max pitch [deg]", f"{res['max_pitch_deg']:.2f}", "—"),
        ("mean max roll [deg]", f"{res['max_roll_deg']:.2f}", "—"),
        ("mean episode time [s]", f"{res['episode_time_s']:.1f}", "—"),
    ]
    head = (f"{res['agent']} on {res['stage']} ({res['mode']} mode, actions {res.get('actions', '?')}), "
            f"{res['episodes']} episodes, seed {res['seed']}")
    lines = [head, f"{'':38} {'ours':>12} {'paper':>10}"]
    lines += [f"{a:38} {b:>12} {c:>10}" for a, b, c in rows]
    fails = ", ".join(f"{k} {v}" for k, v in res["failures"].items()) or "none"
    lines.append(f"failures: {fails}")
    lines.append(f"terrain: {res.get('terrain', '')}")
    return "\n".join(lines)


def format_compare(res: dict[str, Any]) -> str:
    """Table 5 side by side: each agent's figure with the paper's in brackets."""
    names = list(res["agents"])
    rows = [
        ("success rate", "success_rate", None, ".2f"),
        ("average path length [m]", "path_length_m", "path_length_m", ".2f"),
        ("average slip rate (measured)", "slip_rate_measured", "slip_rate", ".4f"),
        ("average slip angle [deg] (measured)", "slip_angle_measured_deg", "slip_angle_deg", ".4f"),
        ("average slip rate (model)", "slip_rate_model", None, ".4f"),
        ("average slip angle [deg] (model)", "slip_angle_model_deg", None, ".4f"),
        ("maximum pitch angle [deg]", "max_pitch_deg", "max_pitch_deg", ".2f"),
        ("maximum roll angle [deg]", "max_roll_deg", "max_roll_deg", ".2f"),
    ]
    width = 24
    lines = [f"Table 5 — {', '.join(res['stages'])} ({res['mode']} mode, {res['episodes_per_stage']} episodes each); paper in brackets",
             f"{'':38}" + "".join(f"{n:>{width}}" for n in names)]
    for label, key, pkey, fmt in rows:
        cells = []
        for n in names:
            v = res["agents"][n].get(key)
            s = format(v, fmt) if v is not None else "—"
            paper = res["paper"].get(n.split("_")[0].lower(), {})
            if pkey and pkey in paper:
                s += f" [{format(paper[pkey], fmt)}]"
            cells.append(f"{s:>{width}}")
        lines.append(f"{label:38}" + "".join(cells))
    return "\n".join(lines)
