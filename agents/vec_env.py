"""The training envs: worker processes that ignore the signals the trainer handles, the
monitored (and optionally reward-normalised) vec env, and closing it after Ctrl-C."""

from __future__ import annotations

import signal
import threading
from typing import Any, Optional

from .train_spec import TrainSpec


def worker_env(stage: str, mode: str, small: bool, overrides: dict[str, Any]):
    """An env for a worker process (vec-env worker or demonstration collector)."""
    # Workers ignore Ctrl-C: the trainer stops and closes them itself.
    if threading.current_thread() is threading.main_thread():
        try:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        except ValueError:
            pass
    import torch

    torch.set_num_threads(1)  # workers only step the env; the learner owns the cores
    from lunar_demo.curricula import make_env

    return make_env(stage, mode=mode, small=small, overrides=overrides or None)


def _labelled(env, signals: Optional[dict[str, Any]] = None, fan: int = 0):
    """The env, with the hazard fan in its state when asked (``fan``: its memory in steps,
    agents/seen_fan.py), and with the training-only hazard signals when asked (``signals``: the keyword
    arguments of :class:`agents.aux_hazard.HazardLabels`, from :func:`agents.aux_hazard.training_signals`):
    the auxiliary head's labels and the shaping reward from the true map, and the guidance from
    what the env's sensors returned."""
    if fan:
        from .seen_fan import SeenFanState

        env = SeenFanState(env, fan)
    if not signals:
        return env
    from .aux_hazard import HazardLabels

    return HazardLabels(env, **signals)


def _env_factory(stage: str, mode: str, small: bool, overrides: dict[str, Any], seed: int,
                 signals: Optional[dict[str, Any]] = None, fan: int = 0):
    def make():
        # A SIGTERM to the whole process group (systemd, a closing terminal) must leave
        # the workers running until the trainer has saved; it then kills them itself.
        try:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        except ValueError:
            pass
        env = _labelled(worker_env(stage, mode, small, overrides), signals, fan)
        env.reset(seed=seed)
        return env

    return make


def make_vec_env(spec: TrainSpec, stage: str, n_envs: int, normalize_reward: bool = False, gamma: float = 0.99,
                 signals: Optional[dict[str, Any]] = None, fan: int = 0):
    """The training envs: ``n_envs`` workers (subprocesses when > 1), monitored, and with
    ``normalize_reward`` wrapped in VecNormalize on rewards only (the learner sees
    scaled rewards; the callback logs the original ones). ``signals`` (None: none) wraps each
    env in :class:`agents.aux_hazard.HazardLabels` with those keyword arguments: the auxiliary
    head's labels, the shaping reward (the learner sees it; the callback logs the env's reward
    without it) and the guidance terms' labels (:func:`agents.aux_hazard.training_signals`); ``fan`` > 0
    appends the hazard fan with that memory to each env's state (agents/seen_fan.py)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor, VecNormalize

    ov = {"new_map_every": spec.new_map_every, **spec.overrides}
    fns = [_env_factory(stage, spec.mode, spec.small, ov, spec.seed + 1000 * i, signals, fan) for i in range(n_envs)]
    if n_envs > 1:
        vec = SubprocVecEnv(fns, start_method="forkserver")
    else:
        # in-process env keeps Ctrl-C for the trainer: don't ignore SIGINT here
        from lunar_demo.curricula import make_env

        vec = DummyVecEnv([lambda: _labelled(make_env(stage, mode=spec.mode, small=spec.small, overrides=ov), signals,
                                             fan)])
    vec = VecMonitor(vec)
    vec.seed(spec.seed)
    if normalize_reward:
        vec = VecNormalize(vec, norm_obs=False, norm_reward=True, gamma=gamma)
    return vec


def vec_normalize(vec):
    """The VecNormalize wrapper of a training vec env, or None."""
    from stable_baselines3.common.vec_env import VecNormalize

    return vec if isinstance(vec, VecNormalize) else None


def close_vec_env(vec, force: bool = False) -> None:
    """Close a (monitored) vec env; ``force`` terminates workers instead of asking them.

    After Ctrl-C the main process may have been interrupted half-way through reading a
    worker's reply, so the pipes can no longer be trusted: asking the workers to close
    would block forever. Terminating them is safe: they hold no state worth saving.
    """
    inner = getattr(vec, "venv", vec)
    procs = getattr(inner, "processes", None)
    if force and procs:
        for proc in procs:
            proc.kill()  # the workers ignore SIGTERM (see _env_factory)
        for proc in procs:
            proc.join(timeout=5)
        inner.closed = True
        return
    try:
        vec.close()
    except (EOFError, BrokenPipeError, ConnectionResetError, OSError):
        for proc in procs or []:
            proc.kill()
