"""The Compare card: PPO, DQN and A* on this episode's task, and the paper's figures only
beside what they measure.

The paper's Table 3 gives PPO's figures per *training* scene (scene1-3 at full size),
Table 5 the three agents' means on the *test* scenes (test1-5: 10 start/goal pairs
each, more than 500 m apart). A 20 m task on a small stage, the hazards stage or a
loaded DEM has no figure in the paper, and the card says so instead of printing a
500 m mean beside a 20 m run.
"""

from __future__ import annotations

import math
from typing import Any, Optional

_NAMES = (("ppo", "PPO"), ("dqn", "DQN"), ("astar", "A*"))


def paper_figures(stage: str) -> dict[str, Any]:
    """The paper's figures for a stage's config name ("scene1", "test3", "scene1-small", …).

    Returns ``{"table", "what", "agents": {key: {figure: value}}}``, or ``{}`` when the
    paper has no figure for this stage.
    """
    from lunar_demo.agents.evaluate import PAPER_TABLE3, PAPER_TABLE5
    from lunar_demo.curricula import TEST_STAGES

    if stage in PAPER_TABLE3:
        return {"table": "Table 3", "what": f"PPO on {stage}, the paper's training scene (its mean over training "
                                            "tasks; DQN and A* have no figure there)",
                "agents": {"ppo": dict(PAPER_TABLE3[stage])}}
    if stage in TEST_STAGES:
        return {"table": "Table 5", "what": "means over the test scenes' 10 start/goal pairs, > 500 m apart",
                "agents": {k: dict(v) for k, v in PAPER_TABLE5.items()}}
    return {}


def _fmt(v: Optional[float], fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v, fmt)


def _md(text: Any) -> str:
    return str(text).replace("*", "\\*").replace("_", "\\_")


#: (row label, the paper's key, how to read our record)
_ROWS = (
    ("result", "success_rate", lambda r: r.get("termination", "—")),
    ("path length [m]", "path_length_m", lambda r: _fmt(r.get("path_length_all_m"), ".1f")),
    ("slip rate (measured)", "slip_rate", lambda r: _fmt(r.get("slip_rate_measured"), ".4f")),
    ("slip angle [deg] (measured)", "slip_angle_deg", lambda r: _fmt(r.get("slip_angle_measured_deg"), ".3f")),
    ("slip rate (model)", None, lambda r: _fmt(r.get("slip_rate_model"), ".4f")),
    ("max pitch [deg]", "max_pitch_deg", lambda r: _fmt(r.get("max_pitch_deg"), ".2f")),
    ("max roll [deg]", "max_roll_deg", lambda r: _fmt(r.get("max_roll_deg"), ".2f")),
)


def compare_markdown(result: Optional[dict[str, Any]], state: str, episode: Optional[int] = None) -> Optional[str]:
    """The card's text (None: keep what it shows).

    ``state`` "stale": the result is of an earlier episode's task than ``episode``, the one
    in view (its start, goal and, after a reset, settings differ); the card says so above
    the table, so a class does not read it as the task on screen."""
    if state == "running":
        return "**Compare:** running PPO, DQN and A* from this episode's start and goal…"
    if not result:
        return None
    if state == "stale":
        was = result.get("episode")
        of = f"episode {was}'s task" if was is not None else "an earlier task"
        now = f" (episode {episode})" if episode is not None else ""
        return (f"**⚠ Not the task in view:** this comparison is of {of}; the rover has moved on to another start "
                f"and goal{now}, with the settings of its reset. Press *Compare PPO, DQN and A\\** to compare "
                "the task in view.  \n" + compare_markdown(result, "idle"))
    paper = result.get("paper") or {}
    figs = paper.get("agents", {})
    head = "| this task | " + " | ".join(n for _, n in _NAMES) + " |\n|---|" + "---|" * len(_NAMES)
    body = []
    for label, pkey, get in _ROWS:
        cells = []
        for key, _ in _NAMES:
            r = result["agents"].get(key)
            v = get(r) if r is not None else "—"
            if pkey and pkey in figs.get(key, {}):
                pv = figs[key][pkey]
                v += f" [{100 * pv:.1f} % success]" if pkey == "success_rate" else f" [{pv:g}]"
            cells.append(v)
        body.append(f"| {label} | " + " | ".join(cells) + " |")
    if paper:
        note = f"[the paper's {paper['table']} in brackets: {paper['what']}]"
    else:
        note = (f"The paper has no figure for this stage ({_md(result['stage'])}): its Table 3 covers PPO on the "
                "full-size training scenes scene1-3, its Table 5 the full-size test scenes test1-5.")
    agents = "; ".join(f"{n}: {_md(result['agents'][k]['label'])}" for k, n in _NAMES if k in result["agents"])
    missing = "  \n".join(f"{k.upper()}: {m}" for k, m in result.get("missing", {}).items())
    return (f"**Compare** on {_md(result['stage'])} ({result['mode']} mode), one episode from the same start and "
            f"goal. Paths: PPO blue, DQN violet, A* white.  \n" + head + "\n" + "\n".join(body) +
            "\n\n" + note + "  \n" + agents + ("  \n" + missing if missing else ""))
