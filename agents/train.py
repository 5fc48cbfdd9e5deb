"""Curriculum training (paper §4.5, Figure 6): PPO or DQN through stages, promoting on success.

Reads top to bottom: build the vectorised env on the first stage → build (or resume)
the model → ``model.learn`` with a callback that logs episodes, promotes to the next
stage when the success rate over a window reaches a threshold (or the stage's share
of the budget is spent), and checkpoints atomically. Stage changes go through
``VecEnv.env_method("configure", cfg, new_map=True)`` and apply at each env's next reset.

A run folder holds:
- ``agent.json`` + ``policy.pt``: the final policy, weights only (what ships);
- ``after_<stage>/``: the policy as it left each stage, and ``live/``: the policy at the
  newest periodic checkpoint (to evaluate a run still going, or killed); both are saved
  agents with the run's ``config.yaml`` beside them, so they are fed their own sensors;
- ``checkpoint/`` (``model.zip``, ``reward_stats.pkl``, ``state.json``): the full state
  for ``--resume``, and ``checkpoint.prev/``, the one before it. A checkpoint is written
  whole into a temporary folder and then renamed into place, so a kill -9 at any moment
  leaves at least one intact; ``--resume`` takes the newest intact one and says so when
  that is not the newest. ``progress.json`` mirrors the newest checkpoint's state;
- ``config.yaml``: the resolved settings of every stage, the preset, the command and
  the git revision; ``episodes.csv``: one row per training episode (Figure 7);
- ``tb/``: TensorBoard logs.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

import yaml

from .algos import ALGO_CLASSES, make_model, preset, transition_bytes
from .aux_hazard import training_signals
from .checkpoint import CHECKPOINT, PREVIOUS, find_checkpoint, load_reward_stats, trim_episodes, write_checkpoint, write_state
from .curriculum import CurriculumCallback
from .imitation import clone_expert
from .store import atomic_write_text, git_revision, old_module_paths, save_policy
from .train_spec import TrainError, TrainSpec, TrainState
from .vec_env import close_vec_env, make_vec_env

__all__ = ["CHECKPOINT", "PREVIOUS", "CurriculumCallback", "Terminated", "TrainError", "TrainSpec", "TrainState",
           "check_run", "clone_expert", "close_vec_env", "find_checkpoint", "make_vec_env", "planned_timesteps",
           "rollout_steps", "train", "training_throughput", "write_checkpoint", "write_state"]


def _check_memory(spec: TrainSpec, pcfg, resume: bool) -> None:
    """Refuse a DQN replay buffer, or A* demonstrations, that would not fit ``max_buffer_gb``.

    Both hold whole observations in memory (about 26 kB each with the uint8 depth
    stack); the demonstrations' bound assumes every episode runs to the stage's T.
    """
    clone = spec.bc_episodes > 0 and not resume
    if spec.algo != "dqn" and not clone:
        return
    from lunar_demo.curricula import make_env

    env = make_env(spec.stages[0], mode=spec.mode, small=spec.small, overrides=spec.overrides or None)
    per, t = transition_bytes(env.observation_space), env.cfg.max_steps
    env.close()
    if spec.algo == "dqn":
        need = pcfg.buffer_size * per / 2**30
        if need > spec.max_buffer_gb:
            raise TrainError(
                f"DQN replay buffer of {pcfg.buffer_size} transitions needs {need:.1f} GB "
                f"(> --max-buffer-gb {spec.max_buffer_gb}); lower buffer_size or raise the limit"
            )
    if clone:
        need = spec.bc_episodes * (1 + spec.dagger_iters) * t * (per / 2) / 2**30
        if need > spec.max_buffer_gb:
            raise TrainError(
                f"{spec.bc_episodes * (1 + spec.dagger_iters)} demonstrations of up to {t} steps on {spec.stages[0]} may need "
                f"{need:.1f} GB (> --max-buffer-gb {spec.max_buffer_gb}); use fewer --bc-episodes or raise the limit"
            )


def _check_init(spec: TrainSpec, pcfg) -> None:
    """Refuse an ``--init`` agent of another algorithm, network or heading gain (before the run folder is made)."""
    from .store import AgentError, read_agent_info

    info = read_agent_info(Path(spec.init))
    # A shared extractor may seed separate ones (both start as copies of it: SB3 names
    # the actor's and critic's extractors alike either way); separate ones cannot be merged.
    parent_sep = info.get("preset", {}).get("separate_networks")
    child_sep = getattr(pcfg, "separate_networks", None)
    if (info.get("algo"), info.get("network")) != (spec.algo, pcfg.network) or (
        parent_sep != child_sep and not (parent_sep is False and child_sep is True)
    ):
        raise AgentError(
            f"--init {spec.init} is a {info.get('algo')} agent with the {info.get('network')} network "
            f"(preset {info.get('preset_name')}); this run trains {spec.algo} with the {pcfg.network} network "
            f"and preset {spec.preset}: use the same algorithm, network and preset"
        )
    # A gain left at the preset's value must match the parent's; one given with --hp is a deliberate
    # rescale of the heading input (the weights carry over, the heading error reaches them G/g times larger).
    gain = float(info.get("preset", {}).get("heading_gain", 1.0))
    if gain != float(pcfg.heading_gain) and "heading_gain" not in spec.hyper:
        raise AgentError(
            f"--init {spec.init} was trained with heading_gain {gain:g}; this run's preset has "
            f"{float(pcfg.heading_gain):g}: add --hp heading_gain={gain:g} to fine-tune it (or another value "
            f"with --hp to rescale its heading input)"
        )


def _init_from(model, spec: TrainSpec, vec) -> None:
    """Load a saved agent's weights into ``model`` (checked by :func:`_check_init`).

    A parent whose observation is narrower seeds a wider child, which starts acting
    exactly as its parent did:

    - a parent trained on the paper's 4-d state seeds a policy whose state has more
      components (``state_attitude``): the first layer after the extractor gets zero
      weights on them (the state is the last block of the extractor's output);
    - a parent trained on fewer stacked depth frames seeds one with more (``depth.stack``):
      the first convolution gets zero weights on the older frames (index 0 is the newest).
    """
    import gymnasium as gym

    from .store import AgentError, load_policy, read_agent_info

    space = vec.observation_space
    parent = read_agent_info(Path(spec.init)).get("observation_space", {})
    n_old = int((parent.get("state", {}).get("shape") or space["state"].shape)[0])
    n_new = int(space["state"].shape[0])
    k_old = int((parent.get("depth", {}).get("shape") or space["depth"].shape)[0])
    k_new = int(space["depth"].shape[0])
    if (n_old, k_old) == (n_new, k_new) or n_old > n_new or k_old > k_new:
        # the same spaces, or a parent wider than the child: load_policy loads it or names both spaces
        src = load_policy(Path(spec.init), space, vec.action_space)
        model.policy.load_state_dict(src.model.policy.state_dict())
    else:
        st, dp = space["state"], space["depth"]
        old_space = gym.spaces.Dict({
            **space.spaces,
            "state": gym.spaces.Box(st.low[:n_old], st.high[:n_old], dtype=st.dtype),
            "depth": gym.spaces.Box(0, 255, (k_old, *dp.shape[1:]), dp.dtype),
        })
        src = load_policy(Path(spec.init), old_space, vec.action_space).model.policy.state_dict()
        dst = model.policy.state_dict()
        for k, v in src.items():
            want = tuple(dst[k].shape)
            if want == tuple(v.shape):
                continue
            # a linear layer reading the state (its new components are the extractor's last outputs)
            # or a convolution reading the depth stack (the older frames come after the parent's)
            extra = {2: n_new - n_old, 4: k_new - k_old}.get(v.ndim)
            if extra is None or want != (v.shape[0], v.shape[1] + extra, *v.shape[2:]):
                raise AgentError(f"--init {spec.init}: cannot widen {k} from {tuple(v.shape)} to {want}")
            src[k] = dst[k].new_zeros(want)
            src[k][:, :v.shape[1]] = v
        model.policy.load_state_dict(src)
    if spec.algo == "dqn":
        model.q_net_target.load_state_dict(model.q_net.state_dict())


def rollout_steps(algo: str, pcfg) -> int:
    """Env steps SB3 takes between two checks of the budget: PPO collects whole rollouts
    (n_steps per env), DQN ``train_freq`` steps per env."""
    per_env = int(pcfg.n_steps) if algo == "ppo" else int(pcfg.train_freq)
    return max(1, per_env * int(pcfg.n_envs))


def planned_timesteps(spec: TrainSpec, pcfg, done: int = 0) -> int:
    """The step count a run that has ``done`` steps will end at: the budget rounded up to
    whole rollouts (SB3 never stops inside one)."""
    unit = rollout_steps(spec.algo, pcfg)
    left = max(0, int(spec.timesteps) - int(done))
    return int(done) + -(-left // unit) * unit


def _check_out(out: Path, resume: bool) -> None:
    """An unusable run folder fails now, before any long work, with what to do."""
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out} is a file, not a folder; choose a folder for the run (it is created if missing)")
    probe_in = out
    while not probe_in.exists():  # the nearest existing ancestor must be a writable folder
        if probe_in.parent == probe_in:
            break
        probe_in = probe_in.parent
    if not probe_in.is_dir():
        raise TrainError(f"--out {out}: {probe_in} is not a folder, so the run folder cannot be made there; "
                         "choose another --out")
    import tempfile

    try:
        tempfile.TemporaryDirectory(prefix=".lunar-probe-", dir=probe_in).cleanup()
    except OSError as exc:
        raise TrainError(f"--out {out}: cannot write in {probe_in} ({type(exc).__name__}: "
                         f"{exc.strerror or exc}); choose a folder you can write to") from None


def _check_spec(spec: TrainSpec) -> None:
    """Every training option and preset override within the settings table's range."""
    from lunar_env.settings import check, check_hyper

    for name in ("timesteps", "seed", "checkpoint_every", "checkpoint_every_s", "promote_at", "window",
                 "max_buffer_gb", "torch_threads"):
        check(f"train.{name}", getattr(spec, name), where=f"--{name.replace('_', '-')}")
    check("new_map_every", spec.new_map_every, where="--new-map-every")
    if spec.n_envs is not None:
        check("train.n_envs", spec.n_envs, where="--n-envs")
    check_hyper(spec.algo, spec.hyper)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so training saves as it does on Ctrl-C."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated("SIGTERM")


def _resolved_config(spec: TrainSpec, preset_cfg) -> dict[str, Any]:
    from lunar_demo.curricula import load_stage
    from lunar_env.config import to_dict

    ov = {"new_map_every": spec.new_map_every, **spec.overrides}
    return {
        "spec": dataclasses.asdict(spec),
        "preset": dataclasses.asdict(preset_cfg),
        "stages": {s: to_dict(load_stage(s, small=spec.small, overrides=ov)) for s in spec.stages},
        "git_revision": git_revision(),
        "command": spec.command,
        "python": sys.version.split()[0],
    }


def check_run(spec: TrainSpec, resume: bool = False) -> tuple[TrainSpec, TrainState, Path, list[str]]:
    """The quick checks of a run, before anything slow: the run folder, every option's
    range, the stages, and (``resume``) the newest intact checkpoint.

    Returns:
        (the spec to run, i.e. the saved one when resuming; the state to start from; the
        checkpoint folder to resume from; problems found with newer checkpoints).

    Raises:
        TrainError, ConfigError: what is wrong and what to do, in one paragraph.
    """
    from lunar_demo.curricula import load_stage

    out = Path(spec.out)
    ckpt, skipped = out / CHECKPOINT, []
    if resume:
        saved = out / "config.yaml"
        if not saved.is_file() or not any((out / f).exists() for f in ("progress.json", CHECKPOINT, PREVIOUS)):
            raise TrainError(f"{out} holds no resumable run (no progress.json/config.yaml); start one without --resume")
        old = yaml.safe_load(saved.read_text())["spec"]
        spec = TrainSpec(**{**old, "out": str(out), "command": spec.command or old.get("command", "")})
        ckpt, state, skipped = find_checkpoint(out)
        if state.done or state.timesteps >= spec.timesteps:
            raise TrainError(f"the run in {out} already finished {state.timesteps} of {spec.timesteps} steps")
    else:
        _check_out(out, resume)
        if out.exists() and any(out.iterdir()):
            raise TrainError(f"run folder {out} is not empty; choose another --out, or pass --resume {out} to continue it")
        state = TrainState()
    _check_spec(spec)
    for s in spec.stages:
        load_stage(s, small=spec.small)  # unknown stages fail here, with the list of valid ones
    if spec.timesteps < (0 if spec.bc_episodes > 0 else 1):
        raise TrainError("--timesteps must be at least 1 (0 only with --bc-episodes: clone A* and stop)")
    if spec.bc_episodes > 0 and spec.algo != "ppo":
        raise TrainError(f"--bc-episodes clones an expert into a PPO policy; {spec.algo} is not supported")
    if spec.bc_episodes > 0:
        from .imitation import CloneError, check_clone, clone_config

        try:
            check_clone(clone_config(spec))
        except CloneError as exc:
            raise TrainError(str(exc)) from None
    return spec, state, ckpt, skipped


def train(spec: TrainSpec, resume: bool = False, progress: Optional[Callable[[dict[str, Any]], None]] = None,
          stop: Optional[threading.Event] = None) -> dict[str, Any]:
    """Train through ``spec.stages``; returns the summary written to ``train.json``.

    Raises:
        TrainError: bad stage names, a non-empty run folder without ``resume``, or a
            replay buffer over ``max_buffer_gb``.
        KeyboardInterrupt: after saving a checkpoint (resume with ``resume=True``).
    """
    spec, state, ckpt, skipped = check_run(spec, resume)
    out = Path(spec.out)
    pcfg = _prepare_run(spec, resume)
    old_term = _take_signals()
    if resume:
        _clean_for_resume(spec, state, out, ckpt, skipped, progress)
    stage = spec.stages[state.stage_index]
    try:
        vec = make_vec_env(spec, stage, pcfg.n_envs, normalize_reward=bool(getattr(pcfg, "normalize_reward", False)),
                           gamma=float(getattr(pcfg, "gamma", 0.99)), signals=training_signals(pcfg),
                           fan=int(getattr(pcfg, "seen_fan", 0)))
    except BaseException:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        raise
    interrupted: Optional[bool] = None  # None until learning ends: an error before then kills the workers
    try:
        model = _load_or_make_model(spec, pcfg, vec, out, ckpt, resume)
        bc = _clone_before_rl(model, spec, pcfg, state, out, resume, progress)
        meta = {"command": spec.command, "git_revision": git_revision(), "stages": spec.stages,
                "mode": spec.mode, "seed": spec.seed, "preset_name": spec.preset}
        if bc is not None:
            meta["behaviour_cloning"] = {k: bc[k] for k in ("config", "stage", "mode", "episodes", "successes",
                                                            "samples", "wall_s")} | {"final": bc["epochs"][-1], "rounds": bc.get("rounds", [])}
        cb = CurriculumCallback(spec, state, out, meta, progress, stop, pcfg)
        _announce_budget(cb, spec, pcfg, state, stage, progress)
        t0 = time.perf_counter()
        steps0 = int(model.num_timesteps)
        interrupted, signal_name = False, ""
        try:
            model.learn(total_timesteps=spec.timesteps - state.timesteps, callback=cb,
                        reset_num_timesteps=not resume, tb_log_name="run", progress_bar=False)
        except KeyboardInterrupt as exc:
            interrupted, signal_name = True, ("SIGTERM" if isinstance(exc, Terminated) else "SIGINT")
        if old_term is not None:  # a second SIGTERM must not cut the final save short
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        state.timesteps = int(model.num_timesteps)
        elapsed = time.perf_counter() - t0
        cb.t_start = time.perf_counter()  # wall time is now in `elapsed`
        state.wall_s += elapsed
        stopped = stop is not None and stop.is_set()
        state.done = not interrupted and not stopped and state.timesteps >= spec.timesteps
        summary = _save_final(model, vec, cb, spec, pcfg, state, out, meta)
        summary.update({"fps": (state.timesteps - steps0) / max(elapsed, 1e-9), "done": state.done,
                        "interrupted": interrupted, "stopped": stopped, "success_rate_window": cb.success_rate()})
        if interrupted:
            summary["signal"] = signal_name
        if resume:
            summary["resumed_from"] = {"checkpoint": ckpt.name, "timesteps": steps0, "skipped": skipped}
        if bc is not None:
            summary["behaviour_cloning"] = meta["behaviour_cloning"]
        atomic_write_text(out / "train.json", json.dumps(summary, indent=2) + "\n")
        if interrupted:
            raise KeyboardInterrupt(summary)
        return summary
    finally:
        close_vec_env(vec, force=True if interrupted is None else interrupted)
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def _prepare_run(spec: TrainSpec, resume: bool):
    """Torch's threads, the preset with its overrides, the checks that need it, and the
    run folder with its ``config.yaml``; returns the preset."""
    import torch

    # OpenMP threads that spin-wait on a busy 2-core machine (env workers, the viewer)
    # slowed the learner ~10x here; one thread is the safe default.
    torch.set_num_threads(max(1, int(spec.torch_threads)))
    overrides = {k: v for k, v in (("network", spec.network), ("n_envs", spec.n_envs)) if v is not None}
    pcfg = preset(spec.algo, spec.preset, **{**spec.hyper, **overrides})
    if spec.init and not resume:
        _check_init(spec, pcfg)
    _check_memory(spec, pcfg, resume)
    out = Path(spec.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tb").mkdir(exist_ok=True)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(_resolved_config(spec, pcfg), sort_keys=False))
    return pcfg


def _take_signals() -> Any:
    """In the main thread: Ctrl-C reaches the trainer, and SIGTERM saves as Ctrl-C does.
    Returns the SIGTERM handler to restore (None: not ours to change)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    # Ctrl-C must reach the trainer (cloning included). A process started in the
    # background of a non-interactive shell (`cmd &` in a script, as CI runs)
    # inherits SIGINT ignored, and Python then keeps SIG_IGN instead of installing its
    # handler: `bash -c 'python -c "import signal; print(signal.getsignal(2))" &'` prints 1.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    return signal.signal(signal.SIGTERM, _on_sigterm) or signal.SIG_DFL


def _clean_for_resume(spec: TrainSpec, state: TrainState, out: Path, ckpt: Path, skipped: list[str],
                      progress: Optional[Callable[[dict[str, Any]], None]]) -> None:
    """Drop what came after the checkpoint a run resumes from, and say which one it is when not the newest."""
    trim_episodes(out, state.timesteps)
    for stale in out.glob(".checkpoint-*.tmp"):  # a checkpoint a kill -9 cut short
        shutil.rmtree(stale, ignore_errors=True)
    if skipped and progress:
        progress({"timesteps": state.timesteps, "total": spec.timesteps, "stage": spec.stages[state.stage_index],
                  "episodes": state.episodes, "success_rate": 0.0, "fps": 0.0,
                  "event": f"resuming from the previous checkpoint ({ckpt.name}/, {state.timesteps:,} steps): "
                           + "; ".join(skipped)})


def _load_or_make_model(spec: TrainSpec, pcfg, vec, out: Path, ckpt: Path, resume: bool):
    """The checkpointed model (``resume``), or a new one, seeded from ``--init`` when given."""
    if not resume:
        model = make_model(spec.algo, pcfg, vec, spec.seed, tensorboard_log=str(out / "tb"), device=spec.device)
        if spec.init:
            _init_from(model, spec, vec)
        return model
    try:
        with old_module_paths():  # checkpoints from before the lunar_demo import root
            model = ALGO_CLASSES[spec.algo].load(ckpt / "model.zip", env=vec, device=spec.device,
                                                 tensorboard_log=str(out / "tb"))
    except Exception as exc:  # noqa: BLE001 - SB3/torch raise many kinds on a bad file
        raise TrainError(f"{ckpt / 'model.zip'} passed its checksums but does not load "
                         f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); "
                         "start the run again in a new folder") from None
    load_reward_stats(vec, ckpt / "reward_stats.pkl")
    return model


def _clone_before_rl(model, spec: TrainSpec, pcfg, state: TrainState, out: Path, resume: bool,
                     progress: Optional[Callable[[dict[str, Any]], None]]) -> Optional[dict[str, Any]]:
    """``--bc-episodes``: clone the expert now (a new run), or read what a resumed run cloned."""
    if not resume and spec.bc_episodes > 0:
        def say(msg: str) -> None:
            if progress:
                progress({"timesteps": 0, "total": spec.timesteps, "stage": spec.stages[0],
                          "episodes": 0, "success_rate": 0.0, "fps": 0.0, "event": msg})

        bc = clone_expert(model, spec, pcfg, workers=pcfg.n_envs, out=out, report=say)
        state.wall_s += bc["wall_s"]
        atomic_write_text(out / "bc.json", json.dumps(bc, indent=2) + "\n")
        return bc
    if (out / "bc.json").is_file():
        return json.loads((out / "bc.json").read_text())
    return None


def _announce_budget(cb: CurriculumCallback, spec: TrainSpec, pcfg, state: TrainState, stage: str,
                     progress: Optional[Callable[[dict[str, Any]], None]]) -> None:
    """SB3 checks the budget only between rollouts: say now where the run will end."""
    cb.total = planned_timesteps(spec, pcfg, state.timesteps)
    if cb.total != spec.timesteps and state.timesteps < spec.timesteps:
        unit = rollout_steps(spec.algo, pcfg)
        how = (f"n_steps {pcfg.n_steps}" if spec.algo == "ppo" else f"train_freq {pcfg.train_freq}")
        msg = (f"budget: {spec.algo.upper()} learns from whole rollouts of {unit:,} steps ({how} × "
               f"{pcfg.n_envs} env(s)), so the run ends at {cb.total:,} steps, not {spec.timesteps:,}")
        if progress:
            progress({"timesteps": state.timesteps, "total": cb.total, "stage": stage, "episodes": state.episodes,
                      "success_rate": 0.0, "fps": 0.0, "event": msg})


def _save_final(model, vec, cb: CurriculumCallback, spec: TrainSpec, pcfg, state: TrainState, out: Path,
                meta: dict[str, Any]) -> dict[str, Any]:
    """The last checkpoint, the policy as it left its stage, and the shipped policy; returns
    the start of the summary (the caller adds the rates and how the run ended)."""
    write_checkpoint(model, vec, out, state)
    last = spec.stages[state.stage_index]
    cb.save_policy_snapshot(out / f"after_{last}", last)
    meta_final = {**meta, "stage": last, "timesteps": state.timesteps, "wall_s": state.wall_s,
                  "promotions": state.promotions}
    save_policy(model, out, spec.algo, pcfg, meta_final)
    cb._csv_file.close()
    return {
        "out": str(out), "algo": spec.algo, "preset": spec.preset, "network": pcfg.network,
        "timesteps": state.timesteps, "total": cb.total, "requested": spec.timesteps, "episodes": state.episodes,
        "stage": last, "promotions": state.promotions, "wall_s": state.wall_s,
    }


def training_throughput(stage: str = "scene2", mode: str = "physics", timesteps: int = 8192, preset_name: str = "fast",
                        hyper: Optional[dict[str, Any]] = None, init: str = "", seed: int = 0,
                        small: bool = False) -> dict[str, Any]:
    """``lunar-demo bench --train``: env steps per second of a whole training recipe
    (rollouts and PPO updates), measured by a real run of ``timesteps`` steps in a
    temporary folder. The rate is over the learning loop only (start-up excluded).
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="lunar-bench-") as tmp:
        spec = TrainSpec(stages=[stage], timesteps=int(timesteps), preset=preset_name, seed=seed, mode=mode, small=small,
                         out=str(Path(tmp) / "run"), hyper=dict(hyper or {}), init=init,
                         checkpoint_every=10**9, checkpoint_every_s=86_400.0, command="lunar-demo bench --train")
        s = train(spec)
    pcfg = preset(spec.algo, preset_name, **spec.hyper)
    return {"stage": stage, "mode": mode, "preset": preset_name, "hyper": dict(hyper or {}), "init": init,
            "timesteps": s["timesteps"], "n_envs": pcfg.n_envs, "steps_per_s": s["fps"], "wall_s": s["wall_s"]}
