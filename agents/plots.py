"""Figures like the paper's: Figure 7 (reward curves of a run), Figure 9 (paths and slip)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any, Optional

import numpy as np

COLOURS = {"ppo": "#d62728", "dqn": "#1f77b4", "astar": "#2ca02c", "random": "#7f7f7f"}
#: For other agent names (astar+ppo, a second PPO...): none of the colours above.
OTHER_COLOURS = ("#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colour(name: str, k: int) -> str:
    return COLOURS.get(name.split("_")[0].lower(), OTHER_COLOURS[k % len(OTHER_COLOURS)])


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    return path


def plot_training_curve(run: Path, out: Path, every: int = 50) -> Path:
    """Figure 7a: mean episode return per ``every`` episodes, coloured by stage."""
    plt = _plt()
    rows = list(csv.DictReader(open(Path(run) / "episodes.csv")))
    if not rows:
        raise ValueError(f"{run}/episodes.csv has no episodes yet")
    fig, ax = plt.subplots(figsize=(8, 4))
    stages = list(dict.fromkeys(r["stage"] for r in rows))
    for k, stage in enumerate(stages):
        idx = [i for i, r in enumerate(rows) if r["stage"] == stage]
        ret = np.array([float(rows[i]["return"]) for i in idx])
        n = max(1, len(ret) // every)
        xs = [idx[min(len(idx) - 1, (j + 1) * every - 1)] + 1 for j in range(n)]
        ys = [ret[j * every:(j + 1) * every].mean() for j in range(n)]
        ax.plot(xs, ys, "-o", ms=3, label=stage, color=f"C{k}")
    ax.set_xlabel("training episode")
    ax.set_ylabel(f"mean return per {every} episodes")
    ax.set_title(f"Training reward through the curriculum ({Path(run).name})")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = _save(fig, Path(out))
    plt.close(fig)
    return path


def plot_paths(stage: str, episodes_by_agent: dict[str, list[dict[str, Any]]], out_dir: Path, episode: int = 0,
               small: bool = False) -> list[Path]:
    """Figure 9: the paths of every agent for one start/goal on the map, and slip along them."""
    from lunar_demo.curricula import load_stage
    from lunar_env.preview import hillshade
    from lunar_env.stage_map import build_heightmap

    plt = _plt()
    first = next(iter(episodes_by_agent.values()))[episode]
    cfg = load_stage(stage, small=small)
    hm = build_heightmap(cfg.terrain, int(first["map_seed"])) if first.get("map_seed") is not None else None
    fig, ax = plt.subplots(figsize=(7, 6.5))
    if hm is not None:
        allx = np.concatenate([np.asarray(e[episode]["path"][:, 0], float) for e in episodes_by_agent.values()]
                              + [[first["goal"][0], first["start"][0]]])
        ally = np.concatenate([np.asarray(e[episode]["path"][:, 1], float) for e in episodes_by_agent.values()]
                              + [[first["goal"][1], first["start"][1]]])
        pad = 15.0
        # A square view round the paths (a long thin strip leaves the map unreadable).
        side = max(allx.max() - allx.min(), ally.max() - ally.min()) + 2 * pad
        cx, cy = 0.5 * (allx.min() + allx.max()), 0.5 * (ally.min() + ally.max())
        x0, x1 = max(cx - side / 2, hm.extent[0]), min(cx + side / 2, hm.extent[1])
        y0, y1 = max(cy - side / 2, hm.extent[2]), min(cy + side / 2, hm.extent[3])
        sub = hm.crop(x0, x1, y0, y1)
        step = max(1, int(np.ceil(max(sub.shape) / 800)))
        slope = sub.slope_deg()[::step, ::step]
        shade = hillshade(sub)[::step, ::step]
        ax.imshow(shade, cmap="gray", origin="lower", extent=sub.extent, alpha=0.9)
        im = ax.imshow(np.clip(slope, 0, 30), cmap="YlOrRd", origin="lower", extent=sub.extent, alpha=0.35)
        fig.colorbar(im, ax=ax, label="slope [deg]", shrink=0.8)
    for k, (name, eps) in enumerate(episodes_by_agent.items()):
        e = eps[episode]
        ok = "reached" if e["success"] else e["termination"]
        ax.plot(e["path"][:, 0], e["path"][:, 1], color=_colour(name, k), lw=2, label=f"{name} ({ok}, {e['path_length_m']:.0f} m)")
    ax.plot(*first["start"][:2], "ko", ms=8, label="start")
    ax.plot(*first["goal"][:2], "k*", ms=14, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"Paths on {stage} (episode seed {first['seed']})")
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    paths = [_save(fig, Path(out_dir) / f"fig9a_paths_{stage}.png")]
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for k, (name, eps) in enumerate(episodes_by_agent.items()):
        tr = eps[episode]["slip_trace"]
        if len(tr) == 0:
            continue
        t = np.arange(1, len(tr) + 1) * 0.2
        axes[0].plot(t, tr[:, 0], color=_colour(name, k), label=name)
        axes[1].plot(t, tr[:, 1], color=_colour(name, k), label=name)
    axes[0].set_ylabel("slip rate (measured)")
    axes[1].set_ylabel("slip angle [deg]")
    axes[1].set_xlabel("time [s]")
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"Slip along each path on {stage}")
    fig.tight_layout()
    paths.append(_save(fig, Path(out_dir) / f"fig9b_slip_{stage}.png"))
    plt.close(fig)
    return paths


def plot_compare(res: dict[str, Any], detail: Optional[dict[str, dict[str, list]]], out_dir: Path,
                 run: Optional[Path] = None) -> list[Path]:
    """All figures for a comparison: Figure 9 per stage, Figure 7 for ``run`` if given."""
    out: list[Path] = []
    for stage, by_agent in (detail or {}).items():
        out += plot_paths(stage, by_agent, out_dir, small=bool(res.get("small")))
    if run is not None:
        out.append(plot_training_curve(run, Path(out_dir) / "fig7_training_reward.png"))
    return out
