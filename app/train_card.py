"""The Train tab's card: which agent drives, what a run would train with, the ETA, and the
fine-tune's before/after comparison. Shared and read-only (``server.gui``), so visitors
see what the operator's training does; updated by the viewer's publisher at its gui rate.

Nothing training does changes the lesson silently: the card says which agent drives and
whether it was made for the stage in view, which run is ready but not driving, which
reward settings differ from the stage's (paper) values, and how long a budget takes.
"""

from __future__ import annotations

from typing import Any, Optional

from lunar_demo.curricula import TRAIN_STAGES
from lunar_env import settings as table

from .finetune import EVAL_SEEDS, duration, eta

#: The reward settings' labels and units, from the one settings table.
_REWARD = {s.key: s for s in table.BROWSER if s.path[0] == "reward"}
#: Budgets the card converts into time (the Train tab's default first).
_BUDGETS = (20_000, 100_000)


def _shown(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _md(text: str) -> str:
    """Agent labels as markdown shows them ("A* (planner)" has no emphasis)."""
    return str(text).replace("*", "\\*")


def settings_text(session) -> str:
    """The stage(s) a run trains on and the reward settings that differ from the stage's values."""
    from .session import DEM_STAGE

    stage = "scene3" if session.stage == DEM_STAGE else session.stage
    label = session.stage_label(stage)
    changed = (session.user_overrides() or {}).get("reward", {})
    base = session._stage_config(stage).reward
    if changed:
        parts = ", ".join(f"{_REWARD[k].label.split(' (')[0] if k in _REWARD else k} = {_shown(v)} "
                          f"(the stage's {_shown(getattr(base, k))})" for k, v in changed.items())
        reward = f"changed from {label}'s values: **{parts}**; the rest are {label}'s (the paper's Table 2 / Eq. 6)"
    else:
        reward = f"all {label}'s own values (the paper's Table 2 / Eq. 6; α_s = {base.alpha_s:g})"
    return (f"**Train and Fine-tune use** — stages: 'current' = **{label}**, 'curriculum' = "
            f"{' → '.join(TRAIN_STAGES)}; kinematic mode; reward settings: {reward}.")


def rate_text(trainer) -> str:
    """How long budgets take at the rate an ETA uses."""
    if trainer is None:
        from .trainer import BENCH_STEPS_PER_S, STARTUP_S

        rate, source = BENCH_STEPS_PER_S, "serve-bench's figure beside a serving lab; no run measured here yet"
        startup = STARTUP_S
    else:
        (rate, source), startup = trainer.measured_rate(), trainer.startup_s
    times = ", ".join(f"{n:,} steps ≈ {duration(n / rate + startup)}" for n in _BUDGETS)
    return (f"**ETA** at {rate:.0f} steps/s ({source}), plus {duration(startup)} to start a run: {times}; "
            f"1 min of fine-tuning ≈ {round(60 * rate):,} steps.")


def running_text(st) -> str:
    """The running run's ETA from its own measured rate ('' when idle)."""
    if not st.active:
        return ""
    left = max(st.total - st.timesteps, 0)
    what = f"fine-tuning {st.parent}" if st.parent else f"{st.algo.upper()} ({st.preset})"
    when = f"ETA {eta(left, st.fps, 'its own rate')}" if st.fps > 0 else "ETA: once it reports its rate"
    return f"**{st.run}** ({what}): {st.timesteps:,} / {st.total:,} steps, {when}"


def agent_text(session) -> str:
    """Which agent drives, whether it suits the stage, and which trained agent waits to be picked."""
    s = session
    made = s.catalog.trained_for(s.agent_label)
    lines = [f"**The rover drives {_md(s.agent_label)}**" + (f" (trained on {', '.join(made)})" if made else "")
             + " — it keeps this agent until the operator switches ('Switch the rover to' below, or Run → Agent)."]
    note = s.agent_stage_note()
    if note:
        lines.append(f"⚠ {_md(note)}")
    ready = s.jobs.latest_trained(refresh=False)
    prev = _md(s.catalog.previous or "")
    if ready is not None and ready != s.agent_label:
        lines.append(f"{_md(ready)} is ready and not driving: 'Switch the rover to' → trained agent"
                     + (f"; → previous agent goes back to {prev}" if prev else ""))
    elif prev and s.catalog.previous != s.agent_label:
        lines.append(f"'Switch the rover to' → previous agent goes back to {prev}")
    return "  \n".join(lines)


def _cell(v: Optional[float], fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def finetune_text(ft) -> str:
    """The fine-tune's state, and its before/after table once both agents have driven the seeds."""
    if ft is None:
        return ("**Fine-tune** the driving agent for N minutes under these settings: it trains on as a new agent "
                f"(`<agent>-ft-alpha<α_s>-<n>`), then both drive seeds {', '.join(map(str, EVAL_SEEDS))} here.")
    head = f"**Fine-tune {ft.run}** from {_md(ft.parent)} on {ft.stage}, {ft.steps:,} steps (ETA {ft.eta_text})"
    if ft.state == "training":
        return f"{head}: training…"
    if ft.state == "evaluating":
        return f"{head}: parent and fine-tuned agent drive seeds {', '.join(map(str, EVAL_SEEDS))}…"
    if ft.state == "error":
        return f"{head}: **failed**: `{ft.error}`"
    r, mode = ft.result, ft.cfg.mode
    measured = mode == "physics"
    rows = ["| | success | return | slip | slip angle [°] | max pitch / roll [°] |", "|---|---|---|---|---|---|"]
    for key, name in (("parent", f"before: {ft.parent}"), ("child", f"after: trained: {ft.run}")):
        a = r[key]
        slip = a["slip_rate_measured"] if measured else a["slip_rate_model"]
        beta = a["slip_angle_measured_deg"] if measured else a["slip_angle_model_deg"]
        rows.append(f"| {_md(name)} | {round(a['success_rate'] * a['episodes'])}/"
                    f"{a['episodes']} | {_cell(a['return_mean'], '.2f')} | {_cell(slip, '.4f')} | "
                    f"{_cell(beta, '.2f')} | {_cell(a['max_pitch_deg'], '.1f')} / {_cell(a['max_roll_deg'], '.1f')} |")
    src = "measured" if measured else "Eq. 6 model (kinematic mode measures none)"
    return (f"{head}: **before / after** on the same seeds {', '.join(map(str, EVAL_SEEDS))} ({ft.cfg.name}, "
            f"{mode} mode, α_s = {ft.cfg.reward.alpha_s:g}; slip {src})\n\n" + "\n".join(rows))


class TrainCard:
    """The card in the Train tab (above the progress bar), one markdown for every browser."""

    def __init__(self, server, tab, session) -> None:
        self.session = session
        with tab:
            self.md = server.gui.add_markdown(self.text(), order=58)
        self._stage = session.stage
        self._last = ""
        self._key: tuple = ()

    def text(self) -> str:
        s = self.session
        parts = [agent_text(s), settings_text(s), rate_text(s.trainer)]
        if s.trainer is not None:
            running = running_text(s.trainer.status)
            if running:
                parts.append(running)
        parts.append(finetune_text(s.jobs.finetune))
        return "\n\n".join(parts)

    def update(self, frame) -> None:
        s = self.session
        if s.stage != self._stage:  # a stage switch: say it if the driving agent was made for another
            self._stage = s.stage
            note = s.agent_stage_note()
            if note:
                s.say(note, "warn")
        st = s.trainer.status if s.trainer is not None else None
        v = s.versions
        key = (v.settings, v.agents, v.training, s.stage, s.agent_label, s.catalog.previous,
               None if st is None else (st.state, st.timesteps, st.fps))
        if key == self._key:
            return
        self._key = key
        text = self.text()
        if text != self._last:
            self._last = text
            self.md.content = text
