"""Agents on disk: slim policies (weights + metadata, no optimizer state) and checkpoints.

A saved agent is a folder with ``agent.json`` (algorithm, network, preset, the
observation and action spaces it was trained for, how it was made) and
``policy.pt`` (the policy's ``state_dict``). Every write is atomic: a temporary file
in the same folder, then ``os.replace``.

Listing and reading agents is torch-free (the lab lists them before its first view;
torch costs seconds to import); torch and SB3 are imported by the functions that save
or load weights.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .aux_hazard import agent_space


class AgentError(ValueError):
    """An agent file is missing, corrupt, or made for another observation space."""


#: The import roots before ``lunar_demo`` (checkpoints made then pickle ``agents.algos.X``).
_OLD_ROOTS = ("agents", "app", "curricula")


@contextlib.contextmanager
def old_module_paths():
    """Let a pickle made before the ``lunar_demo`` import root load.

    SB3's ``model.zip`` pickles the policy class and the feature extractor by module path
    (``agents.algos``, ``agents.networks``). For the duration, each old name points at the
    module that replaced it (only names nothing else holds); afterwards they are gone, so
    ``import agents`` does not quietly start working.
    """
    import importlib
    import sys

    for name in ("lunar_demo.agents.algos", "lunar_demo.agents.networks"):
        importlib.import_module(name)
    added = []
    for name, mod in list(sys.modules.items()):
        old = name[len("lunar_demo."):] if name.startswith("lunar_demo.") else ""
        if old.split(".")[0] in _OLD_ROOTS and old not in sys.modules:
            sys.modules[old] = mod
            added.append(old)
    try:
        yield
    finally:
        for old in added:
            sys.modules.pop(old, None)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_model(model, path: Path) -> None:
    """SB3 ``model.save`` (optimizer state included, for resuming) written atomically."""
    buf = io.BytesIO()
    model.save(buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def git_revision() -> str:
    """The checkout's git revision (with ``-dirty``), or "unknown" outside a checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5
        )
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5,
        )
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def describe_space(space: gym.Space) -> Any:
    """A JSON-able description of a space, compared on load."""
    if isinstance(space, gym.spaces.Dict):
        return {k: describe_space(v) for k, v in space.spaces.items()}
    if isinstance(space, gym.spaces.Discrete):
        return {"discrete": int(space.n)}
    if isinstance(space, gym.spaces.Box):
        return {"shape": list(space.shape), "dtype": str(space.dtype)}
    return repr(space)


class _SpacesEnv(gym.Env):
    """Just the spaces: enough for SB3 to build a model whose weights we then load."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed=None, options=None):  # pragma: no cover - never stepped
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):  # pragma: no cover - never stepped
        return self.observation_space.sample(), 0.0, True, False, {}


def save_policy(model, folder: Path, algo: str, preset_cfg, meta: dict[str, Any]) -> Path:
    """Write ``policy.pt`` + ``agent.json`` into ``folder`` (weights only: a few MB)."""
    import torch as th

    folder = Path(folder)
    buf = io.BytesIO()
    # DQN's target network is a lagging copy of its Q-network, needed only to train.
    state = {k: v.detach().cpu() for k, v in model.policy.state_dict().items() if not k.startswith("q_net_target.")}
    th.save(state, buf)
    atomic_write_bytes(folder / "policy.pt", buf.getvalue())
    info = {
        "format": "lunar-demo-agent/1",
        "algo": algo,
        "network": preset_cfg.network,
        "preset": dataclasses.asdict(preset_cfg),
        # without the training-only labels (agents/aux_hazard.py): the agent acts on its sensors
        "observation_space": describe_space(agent_space(model.observation_space)),
        "action_space": describe_space(model.action_space),
        **meta,
    }
    atomic_write_text(folder / "agent.json", json.dumps(info, indent=2, default=_json_default) + "\n")
    return folder


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.generic,)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


class PolicyAgent:
    """A trained PPO/DQN policy acting in an env (an :class:`agents.agent.Agent`).

    PPO samples its softmax action distribution (the paper's Figure 5 output), DQN takes
    the arg-max Q (its ε-greedy exploration off); ``greedy=True`` makes PPO take the
    most likely action instead. Measured on scene1 (physics, 20 episodes): a PPO policy
    that succeeds 20/20 sampling reached the goal 3/20 greedy, because with only ±0.5 and
    ±1 rad/s to choose from, fine steering is a mixture of actions. Sampling is seeded
    per episode (``reset(env, seed)``), so evaluations are reproducible.
    """

    def __init__(self, model, info: dict[str, Any], name: str, greedy: bool | None = None) -> None:
        self.model = model
        self.info = info
        self.name = name
        self.algo = info.get("algo", "?")
        self.greedy = (self.algo == "dqn") if greedy is None else bool(greedy)

    def reset(self, env, seed: int | None = None) -> None:
        """Called at each episode start; seeds the action sampling."""
        if seed is not None:
            import torch as th  # already loaded with the model

            th.manual_seed(int(seed))

    def act(self, obs, env=None) -> int:
        action, _ = self.model.predict(obs, deterministic=self.greedy)
        return int(action)


#: a run's newest policy as a saved agent, written at each checkpoint (and by the lab's trainer)
LIVE = "live"


def read_agent_info(folder: Path) -> dict[str, Any]:
    folder = Path(folder)
    meta = folder / "agent.json"
    if not meta.is_file():
        live = folder / LIVE / "agent.json"
        if live.is_file():
            try:
                steps = f", at {int(json.loads(live.read_text(encoding='utf-8'))['timesteps']):,} steps"
            except (OSError, ValueError, KeyError, TypeError):
                steps = ""
            raise AgentError(f"{folder} is a training run with no final policy yet (it is still training, or was "
                             f"stopped before it saved one); its newest checkpoint's policy{steps} is "
                             f"{folder / LIVE}: pass that folder instead")
        raise AgentError(f"{folder} is not a saved agent: it has no agent.json (train one with `lunar-demo train`)")
    try:
        return json.loads(meta.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise AgentError(f"{meta} is unreadable or corrupt ({exc}); retrain or restore the agent") from None


def load_policy(folder: Path, observation_space: gym.Space, action_space: gym.Space, name: str | None = None,
                greedy: bool | None = None) -> PolicyAgent:
    """Load a saved agent for an env with these spaces.

    Raises:
        AgentError: missing/corrupt files, or spaces that differ from the agent's (both named).
    """
    import torch as th

    from .algos import PRESETS, make_model

    folder = Path(folder)
    info = read_agent_info(folder)
    want_obs, want_act = describe_space(agent_space(observation_space)), describe_space(action_space)
    if info.get("observation_space") != want_obs or info.get("action_space") != want_act:
        raise AgentError(
            f"agent {folder} was trained for observation space {json.dumps(info.get('observation_space'))} "
            f"and action space {json.dumps(info.get('action_space'))}, but this env has observation space "
            f"{json.dumps(want_obs)} and action space {json.dumps(want_act)}; use an agent trained for this "
            "env's sensors, or retrain"
        )
    algo = info.get("algo")
    if algo not in PRESETS:
        raise AgentError(f"agent {folder}: unknown algorithm {algo!r} in agent.json")
    cls = type(next(iter(PRESETS[algo].values())))
    fields = {f.name for f in dataclasses.fields(cls)}
    cfg = cls(**{k: v for k, v in info.get("preset", {}).items() if k in fields})
    if algo == "dqn":
        cfg = dataclasses.replace(cfg, buffer_size=1, learning_starts=0)  # no replay memory to act
    model = make_model(algo, cfg, _SpacesEnv(observation_space, action_space), seed=0, device="cpu")
    try:
        state = th.load(folder / "policy.pt", map_location="cpu", weights_only=True)
        if algo == "dqn" and not any(k.startswith("q_net_target.") for k in state):
            state.update({"q_net_target." + k[len("q_net."):]: v for k, v in state.items() if k.startswith("q_net.")})
        model.policy.load_state_dict(state)
    except FileNotFoundError:
        raise AgentError(f"agent {folder} has no policy.pt; retrain or restore it") from None
    except (RuntimeError, OSError, EOFError, Exception) as exc:  # noqa: BLE001 - torch raises many kinds
        raise AgentError(f"agent {folder}: policy.pt does not load ({str(exc).splitlines()[0]})") from None
    model.policy.set_training_mode(False)
    return PolicyAgent(model, info, name or folder.name, greedy=greedy)


def list_agents(*roots: Path) -> dict[str, Path]:
    """Saved agents under these folders (name → folder), for the viewer and CLI (no torch import)."""
    found: dict[str, Path] = {}
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            continue
        for meta in sorted(root.glob("*/agent.json")):
            found.setdefault(meta.parent.name, meta.parent)
    return found


def shipped_agents_dir() -> Path:
    from importlib import resources

    return Path(str(resources.files("lunar_demo.assets").joinpath("agents")))

