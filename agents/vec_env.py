"""The training envs: worker processes that ignore the signals the trainer handles, the
monitored (and optionally reward-normalised) vec env, and closing it after Ctrl-C."""

from __future__ import annotations

import signal
import threading
from typing import Any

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


def _labelled(env, hazard_labels: bool, hazard_shaping: float = 0.0, gamma: float = 0.99, hazard_guide: bool = False,
              guide_straight: bool = False):
    """The env, with the training-only hazard signals when asked: the auxiliary head's labels
    and the shaping reward from the true map, and the turn and straight-on guidance from what
    the env's sensors returned (agents/aux_hazard.py)."""
    if not hazard_labels and not hazard_shaping and not hazard_guide and not guide_straight:
        return env
    from .aux_hazard import HazardLabels

    return HazardLabels(env, labels=hazard_labels, shaping=hazard_shaping, gamma=gamma, guide=hazard_guide,
                        straight=guide_straight)


def _env_factory(stage: str, mode: str, small: bool, overrides: dict[str, Any], seed: int, hazard_labels: bool = False,
                 hazard_shaping: float = 0.0, gamma: float = 0.99, hazard_guide: bool = False,
                 guide_straight: bool = False):
    def make():
        # A SIGTERM to the whole process group (systemd, a closing terminal) must leave
        # the workers running until the trainer has saved; it then kills them itself.
        try:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        except ValueError:
            pass
        env = _labelled(worker_env(stage, mode, small, overrides), hazard_labels, hazard_shaping, gamma, hazard_guide,
                        guide_straight)
        env.reset(seed=seed)
        return env

    return make


def make_vec_env(spec: TrainSpec, stage: str, n_envs: int, normalize_reward: bool = False, gamma: float = 0.99,
                 hazard_labels: bool = False, hazard_shaping: float = 0.0, hazard_guide: bool = False,
                 guide_straight: bool = False):
    """The training envs: ``n_envs`` workers (subprocesses when > 1), monitored, and with
    ``normalize_reward`` wrapped in VecNormalize on rewards only (the learner sees
    scaled rewards; the callback logs the original ones). ``hazard_labels`` adds the
    auxiliary head's ``obs["hazard"]``, ``hazard_shaping`` > 0 the shaping reward of that
    weight (the learner sees it; the callback logs the env's reward without it),
    ``hazard_guide`` the ``guide_turn`` term's ``obs["guide"]``, ``guide_straight`` the
    ``guide_straight`` term's ``obs["guide_straight"]`` (agents/aux_hazard.py)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor, VecNormalize

    ov = {"new_map_every": spec.new_map_every, **spec.overrides}
    fns = [_env_factory(stage, spec.mode, spec.small, ov, spec.seed + 1000 * i, hazard_labels, hazard_shaping, gamma,
                        hazard_guide, guide_straight) for i in range(n_envs)]
    if n_envs > 1:
        vec = SubprocVecEnv(fns, start_method="forkserver")
    else:
        # in-process env keeps Ctrl-C for the trainer: don't ignore SIGINT here
        from lunar_demo.curricula import make_env

        vec = DummyVecEnv([lambda: _labelled(make_env(stage, mode=spec.mode, small=spec.small, overrides=ov),
                                             hazard_labels, hazard_shaping, gamma, hazard_guide, guide_straight)])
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
