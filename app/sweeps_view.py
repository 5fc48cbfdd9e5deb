"""The Sweeps tab's shared card and plot, and the per-browser pickers that follow the studies.

Reads only what :class:`app.sweep_lab.SweepLab` has already polled and rendered (the
studies, the trials of the one in view, its trade-off image); nothing here opens a
database or draws a figure, so the publisher stays quick.
"""

from __future__ import annotations

import time
from typing import Any, Optional

NO_STUDY = "(no study yet)"
NO_TRIAL = "(no finished trial)"


def _md(text: Any) -> str:
    return str(text).replace("*", "\\*").replace("_", "\\_")


def _pct(v: Optional[float]) -> str:
    return "—" if v is None else f"{100 * v:.0f} %"


def _num(v: Optional[float], fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def status_markdown(lab) -> str:
    """The studies in the runs folder, the trials of the one in view, the page's sweep and its ETA."""
    from .sweep_lab import _fmt_s

    lines = ["**Sweeps** (`lunar-demo sweep`, Optuna studies in this lab's runs folder). Each trial trains an "
             "agent and evaluates it on held-out tasks; pick a finished trial below to drive the rover with it or "
             "to run it as B in the A/B view (Compare tab)."]
    p = lab.process
    if p.running:
        done = sum(1 for r in lab.rows if r["state"] == "COMPLETE") if lab.selected == p.study else 0
        eta, how = p.eta(done)
        state = "stopping" if p.stopping else "running"
        lines.append(f"**{state}**: {_md(p.study)}: {done}/{p.total} trials done, about **{_fmt_s(eta)}** left "
                     f"({how})  \n<small>`{_md(p.command)}`</small>")
    if not lab.studies:
        lines.append("No study in this lab's runs folder yet: start a small α_s sweep below, or run "
                     "`lunar-demo sweep --runs-dir <this lab's runs folder> …`.")
        return "\n\n".join(lines)
    rows = ["| study | swept | done / running / failed | started |", "|---|---|---|---|"]
    for s in lab.studies:
        name = f"**{_md(s['study'])}**" if s["study"] == lab.selected else _md(s["study"])
        started = (s["start"] or "—")[:19].replace("T", " ")
        rows.append(f"| {name} | {_md(', '.join(s['params']))} | {s['complete']} / {s['running']} / {s['fail']} "
                    f"| {started} |")
    lines.append("\n".join(rows))
    if lab.rows:
        t = [f"Trials of **{_md(lab.selected)}**:", "| # | values | seed | state | success | slip (measured) | "
             "path [m] |", "|---|---|---|---|---|---|---|"]
        for r in lab.rows:
            vals = ", ".join(f"{k.split('.')[-1]} = {v:g}" if isinstance(v, float) else f"{k.split('.')[-1]} = {v}"
                             for k, v in r["params"].items())
            t.append(f"| {r['number']} | {_md(vals)} | {r['seed']} | {r['state'].lower()} | {_pct(r['success_rate'])} "
                     f"| {_num(r['slip_rate_measured'], '.4f')} | {_num(r['path_length_m'], '.1f')} |")
        lines.append("\n".join(t))
    return "\n\n".join(lines)


class SweepsPanel:
    """The shared card and the trade-off image in the Sweeps tab (the image made on the first plot)."""

    def __init__(self, server, container) -> None:
        self.server = server
        self.container = container
        with container:
            self.card = server.gui.add_markdown("**Sweeps**: looking for studies…", order=80)
        self.image = None
        self._version = -1
        self._text = ""
        self._last_text_at = 0.0

    def update(self, lab) -> None:
        """Copy the lab's latest text and plot into the page (text at most once a second while a sweep runs)."""
        now = time.monotonic()
        if lab.version == self._version and not (lab.process.running and now - self._last_text_at > 1.0):
            return
        fresh_plot = lab.version != self._version
        self._version = lab.version
        self._last_text_at = now
        text = status_markdown(lab)
        if text != self._text:
            self._text = text
            self.card.content = text
        if fresh_plot and lab.image is not None:
            if self.image is None:
                with self.container:
                    self.image = self.server.gui.add_image(lab.image, label="success vs slip, a point per trial "
                                                           "(colour: swept value; red: Pareto front)", format="png",
                                                           order=81)
            else:
                self.image.image = lab.image


def sync_pickers(controls, lab, ab_options: list[str]) -> None:
    """A browser's Study and Trial pickers follow the studies; B's agent picker follows the catalog."""
    studies = tuple(lab.study_options()) or (NO_STUDY,)
    h = getattr(controls, "sweep_study", None)
    if h is not None:
        if tuple(h.options) != studies:
            h.options = studies
        if lab.selected in studies and h.value != lab.selected:
            h.value = lab.selected
    h = getattr(controls, "sweep_trial", None)
    if h is not None:
        trials = tuple(lab.trial_options()) or (NO_TRIAL,)
        if tuple(h.options) != trials:
            h.options = trials
    h = getattr(controls, "ab_agent", None)
    if h is not None and tuple(h.options) != tuple(ab_options):
        h.options = tuple(ab_options)


# ---------------------------------------------------------------------- the Sweeps tab's controls (app/controls.py)
def study_choices(session) -> tuple[str, ...]:
    return tuple(session.sweeps.study_options()) or (NO_STUDY,)


def trial_choices(session) -> tuple[str, ...]:
    return tuple(session.sweeps.trial_options()) or (NO_TRIAL,)


def on_study(c, value: str) -> str:
    return "" if value == NO_STUDY else c.session.sweeps.select(value)


def on_trial_buttons(c, value: str) -> str:
    return c.session.sweeps.use_trial(c.sweep_trial.value, as_b=value == "run as B")


def on_sweep_buttons(c, value: str) -> str:
    if value == "stop sweep":
        return c.session.sweeps.stop()
    return c.session.sweeps.start(c.sweep_values.value, c.sweep_steps.value, c.sweep_episodes.value)
