"""``lunar-demo bench``: control steps per second, cost of each part, memory, reset time.

Each (mode, stage) runs in a fresh process, so its memory figure is that env's alone
and one case's warm caches do not flatter the next.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _pin_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        except OSError:
            pass
    try:
        import torch

        torch.set_num_threads(1)
    except Exception:  # noqa: BLE001 - torch is optional here
        pass


def bench_case(mode: str, stage: str, steps: int, seed: int = 0, small: bool = False, depth: bool = True) -> dict[str, Any]:
    """Time ``steps`` random-action control steps of one env (auto-reset, same map)."""
    _pin_one_core()
    rss0 = _rss_mb()
    from lunar_demo.curricula import make_env

    rss_import = _rss_mb()
    env = make_env(stage, mode=mode, small=small, overrides=None if depth else {"depth": {"enabled": False}})
    t0 = time.perf_counter()
    env.reset(seed=seed)
    first_reset = time.perf_counter() - t0
    # A reset that builds a new procedural map (the "new map" reset target).
    t0 = time.perf_counter()
    env.reset(seed=seed + 1, options={"map_seed": seed + 1})
    new_map_reset = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.reset(seed=seed + 2)
    same_map_reset = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    for _ in range(20):  # warm-up (JIT, caches)
        *_, term, trunc, _ = env.step(int(rng.integers(10)))
        if term or trunc:
            env.reset()
    prof = env.enable_timings()
    resets = 0
    t_reset = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        *_, term, trunc, _ = env.step(int(rng.integers(10)))
        if term or trunc:
            r0 = time.perf_counter()
            env.reset()
            t_reset += time.perf_counter() - r0
            resets += 1
    wall = time.perf_counter() - t0 - t_reset
    n = max(prof["steps"], 1)
    ms = {k: 1000.0 * prof[k] / n for k in ("physics", "lidar", "depth", "reward")}
    ms["other"] = max(1000.0 * wall / n - sum(ms.values()), 0.0)
    rss = _rss_mb()
    env.close()
    return {
        "mode": mode,
        "stage": env.cfg.name,
        "depth_camera": depth,
        "steps": int(n),
        "steps_per_s": n / wall,
        "ms_per_step": ms,
        "rss_mb": rss,
        "env_mb": rss - rss_import,
        "import_mb": rss_import - rss0,
        "map_cells": int(env.hm.nx * env.hm.ny),
        "first_reset_s": first_reset,
        "new_map_reset_s": new_map_reset,
        "same_map_reset_s": same_map_reset,
        "episodes_reset": resets,
    }


def _case_in_child(args: tuple) -> dict[str, Any]:
    return bench_case(*args)


def _make_env(stage: str, mode: str, seed: int):
    def thunk():
        from lunar_demo.curricula import make_env

        env = make_env(stage, mode=mode)
        env.reset(seed=seed)
        return env

    return thunk


def bench_subproc(mode: str, stage: str, steps: int, n_envs: int = 2) -> dict[str, Any]:
    """Aggregate steps/s through SB3's ``SubprocVecEnv`` with ``n_envs`` worker processes."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = SubprocVecEnv([_make_env(stage, mode, 100 + i) for i in range(n_envs)], start_method="forkserver")
    try:
        vec.seed(0)
        vec.reset()
        rng = np.random.default_rng(0)
        for _ in range(20):
            vec.step(rng.integers(10, size=n_envs))
        t0 = time.perf_counter()
        rounds = max(1, steps // n_envs)
        for _ in range(rounds):
            vec.step(rng.integers(10, size=n_envs))
        wall = time.perf_counter() - t0
    finally:
        vec.close()
    return {"mode": mode, "stage": stage, "n_envs": n_envs, "steps_per_s": rounds * n_envs / wall}


def run_bench(
    stages: list[str],
    modes: list[str],
    steps: int = 1000,
    subproc: bool = True,
    small: bool = False,
    log=None,
    depth: bool = True,
) -> dict[str, Any]:
    """The whole benchmark: each case in a fresh process, then the SubprocVecEnv rates."""
    results = []
    ctx = mp.get_context("forkserver")
    for mode in modes:
        for stage in stages:
            if log:
                log(f"bench: {mode} {stage} ({steps} steps)…")
            with ctx.Pool(1) as pool:
                results.append(pool.apply(_case_in_child, ((mode, stage, steps, 0, small, depth),)))
    vec = []
    if subproc:
        ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        for mode in modes:
            stage = "scene2" if "scene2" in stages else stages[0]
            if log:
                log(f"bench: SubprocVecEnv {mode} {stage} on {ncpu} workers…")
            vec.append(bench_subproc(mode, stage, steps, n_envs=max(2, ncpu)))
    return {"results": results, "subproc": vec, "cpu_count": os.cpu_count()}


def format_table(report: dict[str, Any]) -> str:
    lines = [
        f"{'mode':<10} {'stage':<14} {'steps/s':>8} {'physics':>8} {'lidar':>7} {'depth':>7} {'reward':>7} "
        f"{'other':>7} {'rss MB':>7} {'env MB':>7} {'reset s':>8} {'new map s':>9}",
        "-" * 112,
    ]
    for r in report["results"]:
        m = r["ms_per_step"]
        lines.append(
            f"{r['mode']:<10} {r['stage']:<14} {r['steps_per_s']:>8.0f} {m['physics']:>8.3f} {m['lidar']:>7.3f} "
            f"{m['depth']:>7.3f} {m['reward']:>7.3f} {m['other']:>7.3f} {r['rss_mb']:>7.0f} {r['env_mb']:>7.0f} "
            f"{r['same_map_reset_s']:>8.3f} {r['new_map_reset_s']:>9.2f}"
        )
    cam = "on" if all(r.get("depth_camera", True) for r in report["results"]) else "off"
    lines.append(f"(ms per control step; one process pinned to one core; depth camera {cam})")
    for v in report.get("subproc", []):
        lines.append(f"SubprocVecEnv {v['mode']} {v['stage']}: {v['steps_per_s']:.0f} steps/s with {v['n_envs']} workers")
    return "\n".join(lines)
