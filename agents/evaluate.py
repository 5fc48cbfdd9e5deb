"""Evaluation on fixed seeds (Table 3) and comparison of agents on the test scenes (Table 5).

Every agent sees the same maps, starts and goals: episode ``k`` of an evaluation with
seed ``s`` resets with ``seed = s + k`` and map seed ``EVAL_MAP_SEED_BASE + s + k //
episodes_per_map`` (4 by default: at most 4 tasks per map, so a figure is not a
handful of maps' luck). Training draws map seeds below 2³¹, so evaluation maps are held
out. The agents of one evaluation or comparison take turns on each task.

Each episode record carries its task's stratum (:mod:`agents.stratify`: does the
straight, rover-wide start–goal corridor cross ground steeper than θ_max?), so results
can be split into "clear" and "hazard-crossing" tasks, and two agents (or one PPO
policy greedy and sampled) on the same tasks get a paired comparison with McNemar's
exact p.
"""

from __future__ import annotations

import dataclasses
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
    """Uniformly random actions (a floor for every metric); an :class:`agents.agent.Agent`."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, env, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs, env=None) -> int:
        return int(self.rng.integers(10))


#: Agents built in, by spec, with what they are (error messages and ``--help`` list them).
BUILTIN_AGENTS = {
    "astar": "the paper's A*: shortest path avoiding only ground beyond the attitude limit",
    "astar-safe": "A* with a 15° slope limit and a slope cost",
    "local": "privileged local planner: the true slope a few metres ahead",
    "local-seen": "the local planner knowing only the ground its depth camera and lidar returned in the last 4 steps "
                  "(local-seen:K: the last K steps; local-seen:0: the whole episode; local-seen:Km: slopes measured "
                  "from the returns' heights instead of the true map)",
    "straight": "steers at the goal, blind to the terrain (the floor)",
    "random": "uniformly random actions",
}

#: What ``actions`` may be for :func:`evaluate` and :func:`compare`.
ACTION_CHOICES = ("greedy", "sampled", "both")


def valid_agents_text() -> str:
    """The agent specs a user may give, for error messages."""
    from .store import list_agents, shipped_agents_dir

    shipped = ", ".join(sorted(list_agents(shipped_agents_dir()))) or "none shipped yet"
    return (f"built in: {', '.join(BUILTIN_AGENTS)}; shipped: {shipped}; a folder with agent.json; "
            "or astar+NAME (A* waypoints for a trained agent NAME; astar-safe+NAME plans them with "
            "astar-safe's slope cost), flatdepth+AGENT (AGENT sees only "
            "flat-ground depth frames: the causal check that it steers by its camera)")


#: Waypoint specs: ``astar+NAME`` plans with a 15° limit and no slope cost (as before),
#: ``astar-safe+NAME`` with ``astar-safe``'s (a 15° limit and a slope cost).
WAYPOINT_PREFIXES = ("astar-safe+", "astar+")


def waypoint_prefix(spec: str) -> str:
    """The waypoint prefix ``spec`` starts with ("astar+", "astar-safe+"), or ""."""
    return next((p for p in WAYPOINT_PREFIXES if spec.startswith(p)), "")


def seen_memory(spec: str) -> int | None | bool:
    """``local-seen`` → None (the depth stack's steps), ``local-seen:K`` (or ``local-seen:Km``, slopes
    measured from the returns) → K; False for any other spec.

    Raises:
        ValueError: ``local-seen:`` followed by anything but a whole number ≥ 0 (and an optional ``m``).
    """
    if spec == "local-seen":
        return None
    if not spec.startswith("local-seen:"):
        return False
    k = spec[len("local-seen:"):].removesuffix("m")
    if not k.isdigit():
        raise ValueError(f"agent '{spec}': local-seen:K needs K, the steps of sensor returns it remembers, "
                         "a whole number ≥ 0 (0: the whole episode), e.g. local-seen:8, and an optional m for "
                         "slopes measured from the returns' heights, e.g. local-seen:16m")
    return int(k)


def resolve_agent_path(spec: str) -> Path:
    """A saved agent's folder from a path or a shipped agent's name."""
    from .store import AgentError, list_agents, shipped_agents_dir

    p = Path(spec).expanduser()
    if p.is_dir():
        return p
    shipped = list_agents(shipped_agents_dir())
    if spec in shipped:
        return shipped[spec]
    raise AgentError(f"agent '{spec}' is neither a built-in agent, a folder with agent.json nor a shipped "
                     f"agent; valid agents are {valid_agents_text()}")


def make_agent(spec: str, env, seed: int = 0, greedy: bool | None = None):
    """An agent from a spec (see :func:`_make_agent`), tagged with how it was made
    (``agent.recipe``), so evaluation workers can make their own copy."""
    agent = _make_agent(spec, env, seed, greedy)
    agent.recipe = (spec, seed, greedy)
    return agent


def _make_agent(spec: str, env, seed: int = 0, greedy: bool | None = None):
    """An agent from a spec: a built-in (``astar``, ``astar-safe``, ``local``, ``local-seen``, ``straight``,
    ``random``), a saved-agent folder or a shipped name, or ``astar+AGENT`` (``astar-safe+AGENT``): A* waypoints
    with that agent as the local planner, or ``flatdepth+AGENT``: AGENT fed flat-ground depth
    frames (agents/probes.py)."""
    if spec.startswith("flatdepth+"):
        from .probes import FlatDepthAgent

        return FlatDepthAgent(make_agent(spec[len("flatdepth+"):], env, seed, greedy=greedy))
    if spec in ("astar", "astar-safe"):
        from .follower import AStarAgent
        from .traversability import PAPER_ASTAR, SAFE_ASTAR

        return AStarAgent(cfg=SAFE_ASTAR if spec == "astar-safe" else PAPER_ASTAR, name=spec)
    if spec == "random":
        return RandomAgent(seed)
    if spec == "straight":
        from .baselines import StraightAgent

        return StraightAgent()
    if spec == "local":
        from .baselines import LocalPlannerAgent

        return LocalPlannerAgent()
    memory = seen_memory(spec)
    if memory is not False:
        from .baselines import SeenLocalPlannerAgent

        return SeenLocalPlannerAgent(memory_steps=memory, measured=spec.endswith("m"))
    prefix = waypoint_prefix(spec)
    if prefix:
        from .hierarchical import WaypointPolicyAgent
        from .traversability import SAFE_ASTAR, TraversabilityConfig

        folder = resolve_agent_path(spec[len(prefix):])
        cfg = SAFE_ASTAR if prefix == "astar-safe+" else TraversabilityConfig()
        return WaypointPolicyAgent(load_for_env(folder, env, greedy), name=f"{prefix}{folder.name}", cfg=cfg)

    return load_for_env(resolve_agent_path(spec), env, greedy)


class TrainedViewAgent:
    """A saved policy driving an env whose observation differs from the one it was trained on.

    Every agent of a comparison shares one env (the paper's, or the stage's), so what a
    policy trained with other sensor settings sees is rebuilt here, exactly as its own
    env would have built it:

    - ``attitude``: it was trained with ``state_attitude`` (6-d state), so pitch / θ_max
      and roll / φ_max from the rover's state are appended to the 4-d state;
    - ``depth``: it was trained with another depth camera (tilt, mount, field of view):
      its own camera renders each frame from the rover's pose on the same height map,
      into its own frame stack; or with the env's camera and another number of
      stacked frames (``depth.stack``): the env's newest frame goes into its own stack;
    - ``fan``: it was trained with the hazard fan (``--hp seen_fan=K``, agents/seen_fan.py): the
      fan is built from what its own camera (or the env's, when it has none of its own) and the
      env's lidar returned, and appended to the state.

    ``flat_frame`` (set by the ``flatdepth+`` probe, agents/probes.py): every frame of its
    stack is this uint8 frame, its own camera's view of flat ground. ``fan_blind`` (set by the
    same probe): the hazard fan is built from the lidar's returns alone.
    """

    def __init__(self, policy: PolicyAgent, attitude: bool = False, depth=None, env_depth=None, fan: int = 0) -> None:
        self.policy = policy
        self.name = policy.name
        self.greedy = policy.greedy
        self.attitude = attitude
        from .seen_fan import FanPerception

        self.fan = FanPerception(fan) if fan else None
        self.fan_blind = False
        self.depth_cfg = depth
        #: it sees through the env's camera (only its stack differs): no second render
        self._env_camera = depth is not None and env_depth is not None and \
            dataclasses.replace(depth, stack=env_depth.stack) == env_depth
        self._camera = None
        self._stack: Optional[np.ndarray] = None
        self.flat_frame: Optional[np.ndarray] = None
        #: [m] the last frame of its own camera (None: it sees the env's); the lab shows it.
        self.depth_m: Optional[np.ndarray] = None

    @property
    def own_camera(self) -> bool:
        """It renders its frames through a camera of its own (another mount, tilt or field of view)."""
        return self.depth_cfg is not None and not self._env_camera

    def reset(self, env, seed: int | None = None) -> None:
        self.policy.reset(env, seed)
        if self.fan is not None:
            self.fan.reset(env)

    def _frames(self, env, obs) -> np.ndarray:
        from lunar_env.sensors import DepthCamera

        if self.flat_frame is not None:
            img = self.flat_frame
        elif self._env_camera:
            img = obs["depth"][0]
        else:
            if self._camera is None or self._camera.hm is not env.hm:
                self._camera = DepthCamera(self.depth_cfg, env.hm)
            st = env.state_rover
            self.depth_m = self._camera.frame(st.position, st.rotation)
            img = self._camera.encode(self.depth_m)
        if self._stack is None or env.step_count == 0:  # the env fills its stack at reset
            self._stack = np.repeat(img[None], self.depth_cfg.stack, axis=0)
        else:
            self._stack[1:] = self._stack[:-1].copy()
            self._stack[0] = img
        return self._stack.copy()

    def act(self, obs, env) -> int:
        from lunar_env.env import attitude_state

        obs = dict(obs)
        if self.attitude:
            st, r = env.state_rover, env.cfg.reward
            extra = attitude_state(st.pitch_deg, st.roll_deg, r.theta_max, r.phi_max)
            obs["state"] = np.concatenate([obs["state"], extra])
        if self.depth_cfg is not None:
            obs["depth"] = self._frames(env, obs)
        if self.fan is not None:
            if self.fan_blind:
                camera, depth_m = False, None
            else:
                camera, depth_m = (self._camera, self.depth_m) if self.own_camera else (None, None)
            extra = self.fan.fan(env, camera, depth_m)
            obs["state"] = np.concatenate([obs["state"], extra])
        return self.policy.act(obs, env)


def _trained_depth(folder: Path, env):
    """The depth camera a saved agent was trained with, when it differs from ``env``'s (else None)."""
    import yaml

    from lunar_env.config import merge_overrides

    path = folder / "config.yaml"
    if not path.exists():
        return None
    spec = (yaml.safe_load(path.read_text(encoding="utf-8")) or {}).get("spec", {}) or {}
    depth = (spec.get("overrides") or {}).get("depth")
    if not depth:
        return None
    mine = merge_overrides(env.cfg.depth, depth, "depth")
    return None if mine == env.cfg.depth else mine


def load_for_env(folder: Path, env, greedy: bool | None = None):
    """A saved policy for ``env``, adapted (:class:`TrainedViewAgent`) when it was trained with
    pitch and roll in its state, with another depth camera or with the hazard fan (eval, compare and the lab)."""
    from .aux_hazard import n_labels
    from .store import load_policy, read_agent_info

    space = env.observation_space
    info = read_agent_info(folder)
    fan = int(info.get("preset", {}).get("seen_fan", 0) or 0)
    want = info.get("observation_space", {}).get("state", {}).get("shape")
    n_fan = n_labels() if fan else 0  # the fan has one value per candidate heading of the default planner
    attitude = want is not None and want[0] - n_fan == 6 and space["state"].shape == (4,)
    depth = _trained_depth(folder, env)
    if not attitude and depth is None and not fan:
        return load_policy(folder, space, env.action_space, name=folder.name, greedy=greedy)
    import gymnasium as gym

    from .seen_fan import fan_state_space

    spaces = dict(space.spaces)
    if attitude:
        st = space["state"]
        spaces["state"] = gym.spaces.Box(np.concatenate([st.low, [-2.0, -2.0]]).astype(np.float32),
                                         np.concatenate([st.high, [2.0, 2.0]]).astype(np.float32), dtype=np.float32)
    if fan:
        spaces["state"] = fan_state_space(spaces["state"], n_fan)
    if depth is not None:  # its own frames, at its own size and stack
        spaces["depth"] = gym.spaces.Box(0, 255, (depth.stack, depth.height, depth.width), np.uint8)
    pol = load_policy(folder, gym.spaces.Dict(spaces), env.action_space, name=folder.name, greedy=greedy)
    return TrainedViewAgent(pol, attitude=attitude, depth=depth, env_depth=env.cfg.depth, fan=fan)


def inside(agent, match: Callable[[Any], bool]) -> Any:
    """The first of ``agent`` and the agents it wraps (through ``.policy``: ``astar+``, ``flatdepth+``,
    its own camera) that ``match`` accepts, or None."""
    for _ in range(8):  # a wrapper chain is a few deep; a cycle must not hang
        if agent is None or match(agent):
            return agent
        agent = getattr(agent, "policy", None)
    return None


def _policy_inside(agent) -> Optional[PolicyAgent]:
    """The saved policy an agent drives with, through any wrappers (``astar-safe+ppo_scene2`` is
    waypoints around a :class:`TrainedViewAgent` around the policy), or None."""
    return inside(agent, lambda a: isinstance(a, PolicyAgent))


def stochastic_policy(agent) -> Optional[PolicyAgent]:
    """The policy whose action distribution an agent samples (PPO, also inside ``astar+NAME``), or None.

    DQN's arg-max Q and the planners have no action distribution to sample.
    """
    inner = _policy_inside(agent)
    return inner if inner is not None and inner.algo != "dqn" else None


def _actions_label(agent) -> str:
    pol = _policy_inside(agent)
    if pol is not None:
        return "greedy" if pol.greedy else "sampled"
    return "planner"


def run_episode(env, agent, seed: int, map_seed: Optional[int], options: Optional[dict] = None,
                record_path: bool = False) -> dict[str, Any]:
    """One episode; returns its metrics record (plus the path if asked).

    The record also holds the task: ``stage``, ``seed``, ``map_seed`` (the keys
    :func:`agents.stratify.paired` matches on), its ``stratum`` and the
    ``corridor_max_slope_deg`` of the straight start–goal corridor.
    """
    from .stratify import task_stratum

    opts = dict(options or {})
    if map_seed is not None:
        opts["map_seed"] = map_seed
    obs, info = env.reset(seed=seed, options=opts)
    stratum, corridor = task_stratum(env)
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
    rec["stage"] = env.cfg.name
    rec["seed"] = seed
    rec["map_seed"] = env.map_seed
    rec["stratum"] = stratum
    rec["corridor_max_slope_deg"] = corridor
    if record_path:
        rec["path"] = np.array(env.path)
        rec["slip_trace"] = np.array(slip_trace)
        rec["start"] = env.start.copy()
        rec["goal"] = env.goal.copy()
        planned = getattr(agent, "path_xy", None)
        if planned is not None:
            rec["planned_path"] = np.asarray(planned)
    return rec


def run_tasks(env, agents: dict[str, Any], episodes: int, seed: int = 0, episodes_per_map: int = 4,
              progress: Optional[Callable[[int, int, dict], None]] = None,
              record_paths: bool = False, workers: int = 1) -> dict[str, list[dict[str, Any]]]:
    """Every agent on the same ``episodes`` tasks; returns each agent's episode records.

    Task ``k`` resets with ``seed + k`` on procedural map ``EVAL_MAP_SEED_BASE + seed +
    k // episodes_per_map``; the agents take turns on each task, so each map is built once.

    Args:
        env: the env (its stage, mode and map recipe).
        agents: label → agent.
        progress: called ``(k + 1, episodes, first agent's record)`` after each task.
        workers: processes to share the tasks (each builds its own env and agents from
            ``env.cfg`` and the agents' recipes). Every task is seeded on its own and every
            agent reseeds at each episode, so the records do not depend on the split.
    """
    if episodes_per_map < 1:
        raise ValueError(f"episodes_per_map must be at least 1, got {episodes_per_map}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    recs: dict[str, list[dict[str, Any]]] = {label: [] for label in agents}
    if workers > 1 and episodes > 1:
        return _run_tasks_in_workers(env, agents, episodes, seed, episodes_per_map, progress, record_paths,
                                     min(workers, episodes), recs)
    procedural = env._fixed_map is None
    for k in range(episodes):
        ms = EVAL_MAP_SEED_BASE + seed + k // episodes_per_map if procedural else None
        first = None
        for label, agent in agents.items():
            rec = run_episode(env, agent, seed + k, ms, record_path=record_paths)
            recs[label].append(rec)
            first = first or rec
        if progress:
            progress(k + 1, episodes, first)
    return recs


_WORKER: dict[str, Any] = {}


def _worker_init(cfg, fixed_map, recipes: dict[Any, tuple], seed: int, episodes_per_map: int,
                 record_paths: bool) -> None:
    import signal

    import torch

    from lunar_env.env import LunarRoverEnv

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops the pool
    torch.set_num_threads(1)
    env = LunarRoverEnv(config=cfg, heightmap=fixed_map)
    agents = {label: make_agent(spec, env, s, greedy=g) for label, (spec, s, g) in recipes.items()}
    _WORKER.update(env=env, agents=agents, seed=seed, epm=episodes_per_map, record=record_paths)


def _worker_task(k: int) -> dict[Any, dict[str, Any]]:
    w = _WORKER
    env = w["env"]
    ms = EVAL_MAP_SEED_BASE + w["seed"] + k // w["epm"] if env._fixed_map is None else None
    return {label: run_episode(env, agent, w["seed"] + k, ms, record_path=w["record"])
            for label, agent in w["agents"].items()}


def _run_tasks_in_workers(env, agents, episodes, seed, episodes_per_map, progress, record_paths, workers, recs):
    import multiprocessing as mp

    missing = [label for label, a in agents.items() if getattr(a, "recipe", None) is None]
    if missing:
        raise ValueError(f"agents {missing} were not made by make_agent; they cannot be copied into workers")
    recipes = {label: a.recipe for label, a in agents.items()}
    ctx = mp.get_context("forkserver")
    with ctx.Pool(workers, initializer=_worker_init,
                  initargs=(env.cfg, env._fixed_map, recipes, seed, episodes_per_map, record_paths)) as pool:
        for k, got in enumerate(pool.imap(_worker_task, range(episodes), chunksize=1)):
            first = None
            for label in agents:
                recs[label].append(got[label])
                first = first or got[label]
            if progress:
                progress(k + 1, episodes, first)
    return recs


def summarize(recs: list[dict[str, Any]], stratify: bool = False) -> dict[str, Any]:
    """:func:`agents.metrics.aggregate`, plus ``strata`` (the same figures per stratum) if asked."""
    from .stratify import STRATA

    out = aggregate(recs)
    if stratify:
        out["strata"] = {}
        for name in STRATA:
            sub = [r for r in recs if r.get("stratum") == name]
            out["strata"][name] = aggregate(sub) if sub else {"episodes": 0, "success_rate": None}
    return out


def _variants(spec: str, env, seed: int, actions: Optional[str], greedy: Optional[bool]) -> dict[str, Any]:
    """The runs one agent spec makes: ``{"": agent}``, or ``{"greedy": a, "sampled": b}`` for "both"."""
    if actions not in (None, *ACTION_CHOICES):
        raise ValueError(f"actions must be one of {', '.join(ACTION_CHOICES)}, got {actions!r}")
    if actions is not None and greedy is not None and actions != ("greedy" if greedy else "sampled"):
        raise ValueError(f"actions={actions!r} contradicts greedy={greedy}; give one of them")
    if actions in ("greedy", "sampled"):
        greedy = actions == "greedy"
    if actions != "both":
        return {"": make_agent(spec, env, seed, greedy=greedy)}
    g = make_agent(spec, env, seed, greedy=True)
    if stochastic_policy(g) is None:  # a planner or DQN: greedy and sampled are one run
        return {"": g}
    return {"greedy": g, "sampled": make_agent(spec, env, seed, greedy=False)}


def _block(agent, spec: str, runs: dict[str, list], stratify: bool) -> dict[str, Any]:
    """One agent's report: its figures, and with two runs the greedy and sampled ones too.

    With both runs the top-level figures are the sampled run's (what ``eval`` without
    ``--actions`` reports for PPO), so adding ``--actions both`` changes no figure.
    """
    name = getattr(agent, "name", spec)
    if "" in runs:
        return {"agent": name, "agent_spec": spec, "actions": _actions_label(agent), **summarize(runs[""], stratify)}
    out = {"agent": name, "agent_spec": spec, "actions": "sampled", "actions_run": ["greedy", "sampled"],
           **summarize(runs["sampled"], stratify)}
    out["greedy"] = summarize(runs["greedy"], stratify)
    out["sampled"] = summarize(runs["sampled"], stratify)
    return out


def _label(name: str, variant: str) -> str:
    return f"{name} ({variant})" if variant else name


def evaluate(
    agent_spec: str,
    stage: str,
    episodes: int = 200,
    seed: int = 0,
    mode: str = "physics",
    small: bool = False,
    episodes_per_map: int = 4,
    progress: Optional[Callable[[int, int, dict], None]] = None,
    env=None,
    record_paths: bool = False,
    torch_threads: int = 1,
    greedy: bool | None = None,
    stratify: bool = False,
    actions: Optional[str] = None,
    against: Optional[str] = None,
    workers: int = 1,
    overrides: Optional[dict[str, Any]] = None,
) -> dict[str, Any]:
    """Table 3's figures (and more) for one agent on one stage, as ``eval --json`` prints them.

    Args:
        agent_spec: see :func:`make_agent`.
        episodes_per_map: tasks per procedural map (SPEC: at most 4, so a figure is not a
            handful of maps' luck).
        greedy: PPO takes the most likely action (True) or samples (False); None = the
            agent's default (PPO samples, DQN is greedy). Same as ``actions`` greedy/sampled.
        stratify: add ``strata``: the figures per stratum ("clear", "hazard-crossing").
        actions: "greedy", "sampled", or "both": a stochastic policy runs greedy and
            sampled on the same tasks, reported as ``greedy`` and ``sampled`` blocks
            (the top level is the sampled run's) and ``paired["greedy vs sampled"]``.
            Planners (and DQN) run once whatever this says.
        against: a second agent spec run on the same tasks (with the same ``actions``):
            its report in ``against``, and ``paired["A vs B"]`` (McNemar's exact p) for
            every pair of runs.
        workers: processes that share the tasks (:func:`run_tasks`); the figures do not
            depend on it.
        overrides: env settings for the stage (``{"depth": {"tilt_deg": 35}}``): the
            planners drive with these sensors; a trained agent still sees through the
            camera it was trained with (:class:`TrainedViewAgent`).
    """
    import torch

    from lunar_demo.curricula import make_env

    # One observation at a time: more intra-op threads only fight the physics and any
    # training beside us (docs/decisions.md).
    torch.set_num_threads(torch_threads)
    own = env is None
    if own:
        env = make_env(stage, mode=mode, small=small, overrides=overrides or None)
    try:
        main = _variants(agent_spec, env, seed, actions, greedy)
        other = _variants(against, env, seed, actions, greedy) if against else {}
        main_agent = next(iter(main.values()))
        name = getattr(main_agent, "name", agent_spec)
        labelled = {("main", v): a for v, a in main.items()}
        labelled.update({("against", v): a for v, a in other.items()})
        t0 = time.perf_counter()
        got = run_tasks(env, labelled, episodes, seed, episodes_per_map, progress, record_paths, workers=workers)
        wall = time.perf_counter() - t0
    finally:
        if own:
            env.close()
    runs_main = {v: got[("main", v)] for v in main}
    out = {**_block(main_agent, agent_spec, runs_main, stratify), "stage": env.cfg.name, "mode": env.cfg.mode,
           "seed": seed, "episodes_per_map": episodes_per_map,
           "terrain": env.hm.provenance.describe() if env.hm is not None else "", "wall_s": wall,
           "overrides": overrides or {}}
    base = stage.split("-")[0]
    if base in PAPER_TABLE3 and not small:
        out["paper"] = PAPER_TABLE3[base]
    runs_other = {v: got[("against", v)] for v in other}
    if against:
        out["against"] = _block(next(iter(other.values())), against, runs_other, stratify)
    paired_out = _paired_runs(name, runs_main, getattr(next(iter(other.values()), None), "name", against),
                              runs_other)
    if paired_out:
        out["paired"] = paired_out
    if record_paths:
        out["episodes_detail"] = runs_main.get("", runs_main.get("sampled"))
    return out


def _paired_runs(name: str, runs_main: dict[str, list], oname: Optional[str],
                 runs_other: dict[str, list]) -> dict[str, Any]:
    """McNemar's exact test for greedy against sampled, and for each run against the
    ``against`` agent's run with the same actions (greedy with greedy, sampled with sampled)."""
    from .stratify import paired as pair_test

    out: dict[str, Any] = {}
    if len(runs_main) == 2:
        out["greedy vs sampled"] = pair_test(runs_main["greedy"], runs_main["sampled"])
    for va, ra in runs_main.items():
        for vb, rb in runs_other.items():
            if va and vb and va != vb:
                continue  # greedy against greedy, sampled against sampled
            out[f"{_label(name, va)} vs {_label(oname, vb)}"] = pair_test(ra, rb)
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
    episodes_per_map: int = 4,
    stratify: bool = False,
    actions: Optional[str] = None,
    greedy: bool | None = None,
    workers: int = 1,
    overrides: Optional[dict[str, Any]] = None,
) -> dict[str, Any]:
    """Table 5: every agent on every stage with the same tasks; means over all episodes.

    Agents take turns on each task (:func:`run_tasks`). With ``actions="both"`` a
    stochastic policy NAME appears twice, as "NAME (greedy)" and "NAME (sampled)".
    With two or more entries, ``paired`` holds McNemar's exact test for every pair on
    the pooled episodes of all stages. ``overrides`` are env settings for every stage,
    as for :func:`evaluate`.
    """
    import torch

    from lunar_demo.curricula import make_env

    from .stratify import paired_all

    torch.set_num_threads(1)
    pooled: dict[str, list] = {}
    per_stage: dict[str, dict[str, Any]] = {}
    detail: dict[str, dict[str, Any]] = {}
    for stage in stages:
        env = make_env(stage, mode=mode, small=small, overrides=overrides or None)
        try:
            runs: dict[str, Any] = {}
            for name, spec in agents.items():
                for v, agent in _variants(spec, env, seed, actions, greedy).items():
                    runs[_label(name, v)] = agent
            if progress:
                progress(f"compare: {', '.join(runs)} on {stage}…")
            got = run_tasks(env, runs, episodes, seed, episodes_per_map, record_paths=True, workers=workers)
        finally:
            env.close()
        per_stage[stage] = {}
        for label, eps in got.items():
            pooled.setdefault(label, []).extend(eps)
            per_stage[stage][label] = {"agent": label, "agent_spec": agents.get(label.split(" (")[0], label),
                                       "stage": env.cfg.name, "mode": env.cfg.mode, "seed": seed,
                                       "actions": _actions_label(runs[label]), **summarize(eps, stratify),
                                       "terrain": env.hm.provenance.describe() if env.hm is not None else ""}
            if record_paths:
                detail.setdefault(stage, {})[label] = eps
    out = {
        "stages": stages,
        "mode": mode,
        "small": small,
        "seed": seed,
        "episodes_per_stage": episodes,
        "episodes_per_map": episodes_per_map,
        "overrides": overrides or {},
        "agents": {label: {"agent": label, "stages": stages, **summarize(eps, stratify)}
                   for label, eps in pooled.items()},
        "per_stage": per_stage,
        "paper": PAPER_TABLE5,
    }
    if len(pooled) >= 2:
        out["paired"] = paired_all(pooled)
    if record_paths:
        out["_detail"] = detail
    return out


def _format_strata(res: dict[str, Any], indent: str = "") -> list[str]:
    lines = []
    for name, s in res.get("strata", {}).items():
        rate = "—" if s["success_rate"] is None else f"{100 * s['success_rate']:.1f} %"
        lines.append(f"{indent}{name:16} {rate:>8} of {s['episodes']} tasks")
    return lines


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
    if "strata" in res:
        lines.append("success by stratum (straight rover-wide corridor crosses ground steeper than θ_max or not):")
        lines += _format_strata(res, "  ")
    for v in ("greedy", "sampled"):
        if v in res:
            lines.append(f"{v}: success {100 * res[v]['success_rate']:.1f} % of {res[v]['episodes']}")
            lines += _format_strata(res[v], "  ")
    if "against" in res:
        o = res["against"]
        lines.append(f"against {o['agent']} (actions {o.get('actions', '?')}): success {100 * o['success_rate']:.1f} % "
                     f"of {o['episodes']}")
        lines += _format_strata(o, "  ")
        for v in ("greedy", "sampled"):
            if v in o:
                lines.append(f"  {v}: success {100 * o[v]['success_rate']:.1f} %")
    lines += _format_paired(res)
    lines.append(f"terrain: {res.get('terrain', '')}")
    return "\n".join(lines)


def _format_paired(res: dict[str, Any]) -> list[str]:
    from .stratify import format_paired

    if not res.get("paired"):
        return []
    return ["paired on the same tasks (McNemar's exact test):"] + [
        "  " + format_paired(k, p) for k, p in res["paired"].items()]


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
            paper = res["paper"].get(n.split(" ")[0].split("_")[0].lower(), {})
            if pkey and pkey in paper:
                s += f" [{format(paper[pkey], fmt)}]"
            cells.append(f"{s:>{width}}")
        lines.append(f"{label:38}" + "".join(cells))
    if any("strata" in a for a in res["agents"].values()):
        from .stratify import STRATA

        for st in STRATA:
            cells = []
            for n in names:
                s = res["agents"][n].get("strata", {}).get(st, {})
                rate = s.get("success_rate")
                txt = f"— of {s['episodes']}" if rate is None else f"{rate:.2f} of {s['episodes']}"
                cells.append(f"{txt:>{width}}")
            lines.append(f"{'success rate, ' + st:38}" + "".join(cells))
    lines += _format_paired(res)
    return "\n".join(lines)
