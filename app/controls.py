"""Each browser's controls, declared once and installed in loops (nerfstudio's ViewerElements).

A :class:`Control` says what a control is (kind, label, range, hint), what it calls
(``on``, given the :class:`ClientControls` and the control's value) and what it shows
after a change from any browser (``shown``). The env settings come from the one table,
:func:`lunar_env.settings.browser_controls` (label, range, step, help): a value is shown
as it is, never clamped, because the session checks every change against the same ranges.
:data:`TABS` lists each tab's controls in page order; a setting's short name stands for
its control from the table.

Every control is made per browser, disabled for a visitor, and every callback checks
server-side which browser sent it (:mod:`app.access`): a crafted message from a visitor
is refused like a click.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Optional, Union

from lunar_env.settings import browser_controls

from . import ab_view, lesson_view, sweeps_view
from .catalog import TELEOP_ACTIONS
from .trainer import MIN_TIMESTEPS

if TYPE_CHECKING:
    from .viewer import LabViewer

log = logging.getLogger("lunar_demo.serve")

Value = Callable[["ClientControls"], Any]


@dataclass(frozen=True)
class Control:
    """One declared control of the lab page."""

    attr: str  # the ClientControls attribute holding its handle
    kind: str  # dropdown, slider, number, checkbox, button, buttons or text
    label: str
    hint: str = ""
    options: Union[tuple, Value] = ()  # dropdown and button-group choices
    lo: Optional[float] = None
    hi: Optional[float] = None
    step: Optional[float] = None
    initial: Value = lambda c: None
    on: Optional[Callable[["ClientControls", Any], str]] = None  # what a change or click does
    shown: Optional[Value] = None  # what the control shows after a change anywhere
    operator_only: bool = True  # drawn disabled for a visitor
    color: Optional[str] = None


#: The table's controls by short name (alpha_s, mode, timesteps, …).
SPECS: dict[str, dict[str, Any]] = {c["key"]: c for c in browser_controls()}
#: Per-browser starting values of the Train tab's table controls (the lab's, not a stage's).
#: On a 2-core laptop one env in the trainer's own process trains about as fast as two
#: worker processes (the gradient updates dominate) and needs ~0.7 GB less.
TRAIN_START = {"timesteps": 20_000, "n_envs": 1 if (os.cpu_count() or 1) <= 2 else 2}


def setting_control(key: str) -> Control:
    """The control of a table setting: env settings change the session's pending config,
    training inputs (``train.*``) are read when Train is pressed."""
    s = SPECS[key]
    lo = MIN_TIMESTEPS if key == "timesteps" else s["lo"]  # a page always trains RL (app/trainer.py)
    common = dict(attr=key, kind=s["kind"], label=s["label"], hint=s["help"], options=tuple(s["choices"]),
                  lo=lo, hi=s["hi"], step=s["step"])
    if s["name"].startswith("train."):
        return Control(**common, initial=lambda c: TRAIN_START[key])
    return Control(**common, initial=lambda c: c.session.settings()[key],
                   on=lambda c, v: c.session.configure(key, v), shown=lambda c: c.session.settings()[key])


def _agent_initial(c: "ClientControls") -> str:
    opts = c.session.agent_options()
    return c.session.agent_label if c.session.agent_label in opts else opts[0]


def _play(c: "ClientControls", v: str) -> str:
    return c.session.step_once() if v == "step" else c.session.set_paused(v == "pause")


def _train(c: "ClientControls", _v: Any) -> str:
    return c.session.train(c.algo.value, c.preset.value, int(c.timesteps.value), c.train_stages.value,
                           n_envs=int(c.n_envs.value))


C = Control
TABS: dict[str, tuple[Union[str, Control], ...]] = {
    "Lessons": (  # app/lesson_view.py; every browser reads the lesson the operator picks
        C("lesson", "dropdown", "Lesson", "Sets up the lesson's stage, agent, settings and camera",
          options=lambda c: c.session.lesson_desk.options(), initial=lambda c: c.session.lesson_desk.shown(),
          on=lambda c, v: lesson_view.pick(c.session, v), shown=lambda c: c.session.lesson_desk.shown()),
        C("lesson_prev", "button", "Previous lesson", on=lambda c, v: lesson_view.step(c.session, -1)),
        C("lesson_next", "button", "Next lesson", on=lambda c, v: lesson_view.step(c.session, +1), color="green"),
    ),
    "Run": (
        C("stage", "dropdown", "Stage", "Curriculum stage (a new map and a new episode)",
          options=lambda c: tuple(c.session.stages), initial=lambda c: c.session.stage,
          on=lambda c, v: c.session.set_stage(v), shown=lambda c: c.session.stage),
        C("agent", "dropdown", "Agent", "Shipped agents, agents trained or saved here, A*, random, teleop",
          options=lambda c: tuple(c.session.agent_options()), initial=_agent_initial,
          on=lambda c, v: c.session.set_agent(v)),  # options and value: ClientControls.sync
        "mode",
        C("play", "buttons", "Playback", options=("play", "pause", "step"), on=_play),
        C("seed", "number", "Seed", "Reset starts an episode with this seed", lo=0, hi=2**31 - 1, step=1,
          initial=lambda c: c.session.next_seed),
        C("reset", "button", "Reset (applies pending settings)", on=lambda c, v: c.session.reset(int(c.seed.value))),
        C("speed", "slider", "Speed [steps/s]", "Control steps per second: 5 = real time, 20 = 4×", lo=1, hi=60,
          step=1, initial=lambda c: int(c.session.speed), on=lambda c, v: c.session.set_speed(v),
          shown=lambda c: int(round(min(max(c.session.speed, 1), 60)))),
        C("follow", "checkbox", "Follow camera", "Chase the rover (this browser only)", initial=lambda c: True,
          operator_only=False),
        C("top", "checkbox", "Top-down view", "The whole map from above (this browser only; Follow waits)",
          initial=lambda c: False, operator_only=False),
        C("colour", "dropdown", "Terrain colour", options=("slope", "elevation"),
          initial=lambda c: c.viewer.scene.colour, on=lambda c, v: c.viewer.set_colouring(v),
          shown=lambda c: c.viewer.scene.colour),
        C("show_astar", "checkbox", "Show A* path", "Plan and draw A*'s path for every episode",
          initial=lambda c: c.session.show_astar, on=lambda c, v: c.session.set_show_astar(v),
          shown=lambda c: c.session.show_astar),
        C("lidar_all", "checkbox", "All 180 lidar rays", "Every ray at its full length (default: every 4th ray, "
          "rays with no return cut to 3 m, so the fan does not hide the rover)", initial=lambda c: c.viewer.scene.lidar_all,
          on=lambda c, v: c.viewer.scene.show_all_rays(v), shown=lambda c: c.viewer.scene.lidar_all),
        C("teleop", "buttons", "Teleop (agent: keyboard / teleop)", options=tuple(TELEOP_ACTIONS),
          on=lambda c, v: c.session.teleop(v)),
    ),
    "Reward": (
        "alpha_s", "slip_a", "slip_b", "slip_c", "slip_d", "theta_max", "phi_max", "d_goal", "d_min", "slip_source",
        C("apply", "button", "Reset now to apply", on=lambda c, v: c.session.reset()),
        C("paper", "button", "Restore the paper's values", "Every setting above back to the paper's value "
          "(Table 2, Eq. 6; the project's default where the paper gives none)",
          on=lambda c, v: c.session.restore_paper()),
        C("rescore_pin", "checkbox", "Pin the re-scored task", "Keep this task in the what-if table below "
          "(new episodes are not taken); moving α_s or A–D re-scores it", initial=lambda c: c.session.rescore.pinned,
          on=lambda c, v: c.session.set_rescore_pin(v), shown=lambda c: c.session.rescore.pinned),
        C("rescore_paths", "checkbox", "Draw the re-scored paths", "The what-if table's paths in the 3D view",
          initial=lambda c: c.session.rescore_paths_shown, on=lambda c, v: c.session.set_rescore_paths(v),
          shown=lambda c: c.session.rescore_paths_shown),
    ),
    "Train": (
        C("algo", "dropdown", "Algorithm", options=("ppo", "dqn")),
        C("preset", "dropdown", "Preset", "fast: CPU minutes; paper: Tables 2 and 4", options=("fast", "paper")),
        "timesteps",
        C("train_stages", "dropdown", "Train on", "current: this stage; curriculum: scene1 → hazards → scene2 → scene3",
          options=("current", "curriculum")),
        "n_envs",
        C("drive_live", "checkbox", "Rover drives the latest policy while training",
          initial=lambda c: c.session.drive_live, on=lambda c, v: setattr(c.session, "drive_live", bool(v)) or "",
          shown=lambda c: c.session.drive_live),
        C("train", "button", "Train", on=_train, color="green"),
        C("stop", "button", "Stop", on=lambda c, v: c.session.stop_training(), color="red"),
        C("drive", "buttons", "Switch the rover to", "Training never changes the driving agent by itself: pick the "
          "newest trained agent, go back to the one before, or drive the agent shipped for this stage",
          options=("trained agent", "previous agent", "stage's shipped agent"), on=lambda c, v: c.session.drive_choice(v)),
        C("ft_minutes", "number", "Fine-tune minutes", "How long to train the driving agent on (the budget is "
          "minutes × the measured training rate; the card above states the ETA)", lo=0.01, hi=120, step=0.01,
          initial=lambda c: 2.0),
        C("fine_tune", "button", "Fine-tune the current agent", "Train the driving agent on for these minutes on "
          "this stage under the pending reward settings, as a new agent; then a before/after card on fixed seeds",
          on=lambda c, v: c.session.fine_tune(float(c.ft_minutes.value), n_envs=int(c.n_envs.value)), color="grape"),
        C("save_name", "text", "Save as", "A name (letters, digits, - and _); saved under the runs folder",
          initial=lambda c: ""),
        C("save", "button", "Save trained agent", on=lambda c, v: c.session.save_agent(c.save_name.value)),
    ),
    "Metrics": (
        C("clear_plots", "button", "Clear plots", "Start the charts again from the next episode (every browser)",
          on=lambda c, v: c.session.clear_plots()),
    ),
    "Compare": (
        C("compare", "button", "Compare PPO, DQN and A*", on=lambda c, v: c.session.compare()),
        C("clear", "button", "Hide comparison paths", on=lambda c, v: c.viewer.hide_compare()),
        # Side by side (app/ab.py): a second rover B on the same tasks
        C("ab_agent", "dropdown", "B's agent", "The second rover (cyan); A is the lab's rover. The same agent with "
          "another α_s is a what-if too", options=lambda c: ab_view.b_options(c.session),
          initial=lambda c: ab_view.b_initial(c.session)),
        C("ab_alpha", "number", "B's α_s", "B's Eq. 3 safety weight (A keeps the lab's)", lo=SPECS["alpha_s"]["lo"],
          hi=SPECS["alpha_s"]["hi"], step=0.05, initial=lambda c: c.session.settings()["alpha_s"]),
        C("ab_go", "buttons", "Side by side (A/B)", options=("start A/B", "stop A/B"), on=ab_view.on_ab_buttons),
    ),
    "Sweeps": (  # app/sweep_lab.py, app/sweeps_view.py
        C("sweep_study", "dropdown", "Sweep study", "The study in view (every browser sees it)",
          options=lambda c: sweeps_view.study_choices(c.session),
          initial=lambda c: sweeps_view.study_choices(c.session)[0], on=sweeps_view.on_study),
        C("sweep_trial", "dropdown", "Sweep trial", "A finished trial of the study in view",
          options=lambda c: sweeps_view.trial_choices(c.session),
          initial=lambda c: sweeps_view.trial_choices(c.session)[0]),
        C("sweep_use", "buttons", "Trial's agent", options=("drive the rover", "run as B"),
          on=sweeps_view.on_trial_buttons),
        C("sweep_values", "text", "Sweep α_s values", "A grid on this stage: each value trains one agent",
          initial=lambda c: "0, 0.5, 1"),
        C("sweep_steps", "number", "Steps per trial", "Training budget of each trial (kinematic)", lo=512,
          hi=200_000, step=256, initial=lambda c: 2048),
        C("sweep_episodes", "number", "Eval episodes per trial", "Held-out tasks each trial is scored on", lo=2,
          hi=50, step=1, initial=lambda c: 5),
        C("sweep_go", "buttons", "Sweep", "A separate process; finished trials stay when stopped",
          options=("start sweep", "stop sweep"), on=sweeps_view.on_sweep_buttons),
    ),
}
del C
#: Keyboard shortcuts for teleop (operators only).
HOTKEYS = {"W": "forward", "A": "left", "Q": "gentle left", "E": "gentle right", "D": "right", "S": "slow"}


def add_control(gui, ctl: Control, c: "ClientControls", order: float, disabled: bool):
    """Add one declared control to a browser's gui; returns its handle."""
    kw: dict[str, Any] = dict(disabled=disabled, order=order, hint=ctl.hint or None)
    value = ctl.initial(c)
    options = ctl.options(c) if callable(ctl.options) else ctl.options
    if ctl.kind == "dropdown":
        return gui.add_dropdown(ctl.label, options, initial_value=value, **kw)
    if ctl.kind == "slider":
        if disabled:  # viser 1.1 draws a slider's number box without its disabled state: a locked box instead
            return gui.add_number(ctl.label, value, step=ctl.step, **kw)
        return gui.add_slider(ctl.label, ctl.lo, ctl.hi, ctl.step, value, **kw)
    if ctl.kind == "number":
        return gui.add_number(ctl.label, value, min=ctl.lo, max=ctl.hi, step=ctl.step, **kw)
    if ctl.kind == "checkbox":
        return gui.add_checkbox(ctl.label, value, **kw)
    if ctl.kind == "button":
        return gui.add_button(ctl.label, color=ctl.color, **kw)
    if ctl.kind == "buttons":
        return gui.add_button_group(ctl.label, options, **kw)
    if ctl.kind == "text":
        return gui.add_text(ctl.label, value, **kw)
    raise ValueError(f"unknown control kind {ctl.kind!r}")


class ClientControls:
    """One browser's controls, wired to the session (disabled for a visitor)."""

    def __init__(self, viewer: "LabViewer", client, operator: bool, remote: str = "?") -> None:
        self.viewer = viewer
        self.session = viewer.session
        self.client = client
        self.operator = operator
        self.remote = remote  # the browser's address: wrong tokens back off per address
        self.gui = _Recorder(client.gui)
        self._refused_at = self._notified_at = -1e9
        self.shown: list[tuple[Control, Any]] = []  # (control, handle) that follow the session
        off = not operator
        self.access_md = self.gui.add_markdown(self._access_text(), order=1)
        # Only a classroom lab has a token to type (a local lab prints none).
        self.token_box = self.gui.add_text("Operator token", "", visible=off and viewer.access.required, order=2,
                                           hint="Paste the token printed by `lunar-demo serve` to unlock the controls")
        self.token_box.on_update(self._on_token)
        for tab, controls in TABS.items():
            with viewer.panels.tabs[tab]:
                for order, ctl in enumerate(controls, start=1):
                    ctl = setting_control(ctl) if isinstance(ctl, str) else ctl
                    handle = add_control(self.gui, ctl, self, order, disabled=off and ctl.operator_only)
                    setattr(self, ctl.attr, handle)
                    if ctl.on is not None or (off and ctl.operator_only):  # a visitor's forced change snaps back
                        self._wire(handle, ctl)
                    if ctl.shown is not None:
                        self.shown.append((ctl, handle))
        if operator:
            self._add_hotkeys()
        self.synced = (-1, -1, "")

    # ---------------------------------------------------------------- access
    def _access_text(self) -> str:
        """What this browser may do, and how a watcher becomes the operator (nothing echoed from the request)."""
        a = self.viewer.access
        if not a.required:
            if self.operator:
                return ("<small>**Operator** (local lab): this page was opened from this machine's lab address, so "
                        "it may change settings, train and save.</small>")
            why = a.why_watching(self.client.client_id) or "this page did not come from this lab's local address"
            return (f"<small>**Watching** (read-only): {why}, so this browser may only watch; its controls are "
                    f"locked. To change settings, open http://127.0.0.1:{a.port}/ in a browser on the machine that "
                    "runs the lab.</small>")
        if self.operator:
            return "<small>**Operator**: you may change settings, train and save.</small>"
        why = a.why_watching(self.client.client_id)
        stale = f" This browser's operator cookie was not accepted ({why.removeprefix('its ')}): open the " \
            "operator URL again." if "cookie" in why else ""
        return ("<small>**Watching** (read-only): controls are locked. The lecturer's browser holds the operator "
                f"token; with it, paste it into 'Operator token' below.{stale}</small>")

    def _watch_only_text(self) -> str:
        if self.viewer.access.required:
            return "This browser cannot change the lab: it has no operator token."
        return (f"This page did not come from this lab's local address; open http://127.0.0.1:"
                f"{self.viewer.access.port}/ on the lab's machine to change settings.")

    def _refuse(self, event, ctl: Optional[Control] = None, handle=None) -> None:
        """A watch-only browser sent a change: log and notify (rate-limited), show the lab's value again."""
        now = time.monotonic()
        if now - self._refused_at > 10.0:  # one line per browser per 10 s, not a flood
            self._refused_at = now
            log.warning("refused a change from watch-only browser %s", event.client_id)
        self.sync(force=True)
        back = ""
        if ctl is not None and handle is not None and ctl.kind not in ("button", "buttons"):
            if ctl.shown is None and ctl.attr != "agent":  # per-browser inputs (seed, training inputs): their start
                handle.value = ctl.initial(self)
            back = f" '{ctl.label}' is back at the lab's value, {_show(handle.value)}."
        # A notification is a new message each time: one per browser per 2 s, so a
        # client that floods changes and never reads cannot pile them up.
        if event.client is not None and now - self._notified_at > 2.0:
            self._notified_at = now
            self.notify(self._watch_only_text() + back, "Watch only", color="red", seconds=6)

    def _wire(self, handle, ctl: Control) -> None:
        """Attach the control's action behind the server-side operator check."""
        click = ctl.kind in ("button", "buttons")

        def cb(event) -> None:
            if event.client_id is None:
                return  # our own value sync, not a browser
            if not self.viewer.access.is_operator(event.client_id):
                self._refuse(event, ctl, handle)
                return
            if ctl.on is None:
                return
            try:
                msg = ctl.on(self, None if ctl.kind == "button" else handle.value)
            except Exception as exc:  # noqa: BLE001 - a bad input is a message, not a dead callback
                log.exception("control failed")
                msg = f"error: {exc}"
            if msg and event.client is not None:
                self.notify(msg)

        (handle.on_click if click else handle.on_update)(cb)

    def _add_hotkeys(self) -> None:
        for key, cmd in HOTKEYS.items():
            h = self.gui.add_command(f"Teleop: {cmd}", description="drive 1 s (agent: keyboard / teleop)", hotkey=key)

            def trigger(event, cmd=cmd) -> None:
                if self.viewer.access.is_operator(getattr(event, "client_id", self.client.client_id)):
                    self.session.teleop(cmd)

            h.on_trigger(trigger)

    def _on_token(self, event) -> None:
        if event.client_id is None or event.client_id != self.client.client_id:
            return
        access = self.viewer.access
        if not access.required or not self.token_box.value:
            return
        ok, msg = access.try_token(self.remote, self.token_box.value)
        if ok:
            access.grant(self.client.client_id)
            self.viewer.rebuild_controls(self.client)
            self.notify("This browser is now an operator.", "Unlocked", seconds=4)
        else:
            if "wait" in msg.lower():
                log.warning("wrong operator tokens from %s: backing off", self.remote)
            self.notify(msg, "Wrong token", color="red", seconds=4)

    def notify(self, msg: str, title: str = "lunar-demo", color: Optional[str] = None, seconds: float = 3) -> None:
        """Show one short notice, replacing this browser's last one: toasts never pile up
        over each other, a visitor's "Watch only" ones included (every message also stays
        in the Messages panel)."""
        last, self._notice = getattr(self, "_notice", None), None
        if last is not None:
            with contextlib.suppress(Exception):  # closed by its timer or by hand already
                last.remove()
        self._notice = self.client.add_notification(title, msg, auto_close_seconds=seconds, color=color)

    # ---------------------------------------------------------------- state
    def remove(self) -> None:
        """Take this browser's controls off its page (before making an operator's set)."""
        self.gui.remove_all()

    def sync(self, force: bool = False) -> None:
        """Show the session's settings, stage and agent (after a change from any browser)."""
        s = self.session
        # The shown values themselves are in the key: a shared toggle (the re-scoring pin, A*
        # path, speed) has no version of its own, and other browsers must see it at once.
        values = [ctl.shown(self) for ctl, _ in self.shown]
        key = (s.versions.settings, s.versions.agents, s.stage + s.agent_label, tuple(values))
        if key == self.synced and not force:
            return
        self.synced = key
        for (_, handle), value in zip(self.shown, values):
            handle.value = value
        opts = tuple(s.agent_options())
        if tuple(self.agent.options) != opts:
            self.agent.options = opts
        if s.agent_label in opts:
            self.agent.value = s.agent_label


def _show(value: Any) -> str:
    """A control's value for a notice: 0.25, 20,000, 'scene1'."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:g}"
    return f"'{value}'" if value != "" else "empty"


class _Recorder:
    """A browser's ``client.gui`` that remembers every element it adds, so they can all be removed."""

    def __init__(self, gui) -> None:
        self._gui = gui
        self.handles: list[Any] = []

    def __getattr__(self, name: str):
        attr = getattr(self._gui, name)
        if not name.startswith("add_"):
            return attr

        def add(*args, **kwargs):
            h = attr(*args, **kwargs)
            self.handles.append(h)
            return h

        return add

    def remove_all(self) -> None:
        for h in reversed(self.handles):
            try:
                h.remove()
            except Exception:  # noqa: BLE001 - already gone with its browser
                pass
        self.handles.clear()
