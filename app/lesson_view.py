"""The Lessons tab: numbered lessons that set up the lab's scene and explain it.

The lessons are data (:mod:`app.lessons`, one Markdown file each). Three parts live here:

- :class:`LessonDesk`, the session's one copy of which lesson is on (its number and a
  version that changes with every switch); :func:`apply_lesson` sets a lesson's scene up
  through the session's own methods, so it only queues commands and changes the pending
  settings: the stage (``LabSession.set_stage`` with the settings folded into the new
  stage's config), the agent (``set_agent``), the settings (the stage's paper values
  plus the lesson's, then a reset on the same stage so they apply);
- :class:`LessonPanel`, the lesson text in the Lessons tab, shared by every browser
  (``server.gui``), so visitors read the lecturer's lesson;
- :class:`LessonView`, the viewer's part: the panel's updates, the "building …'s map"
  note, and the camera of a lesson for every browser: ``chase`` follows the rover,
  ``top`` shows the whole map from above (also the Run tab's "Top-down view").
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from lunar_env.config import ConfigError

from .catalog import BUILTIN_NAMES
from .lab_settings import SETTINGS, LabSettings
from .lessons import Lesson, LessonError, load_lessons

if TYPE_CHECKING:
    from .session import LabSession

log = logging.getLogger("lunar_demo.serve")

#: The lesson picker's entry before any lesson is chosen.
NO_LESSON = "choose a lesson…"
#: Settings a lesson does not reset unless it names them (the lab's dynamics stay as set).
_KEEP = ("mode",)


def lab_agent_label(name: str, options: list[str]) -> Optional[str]:
    """The lab's agent label for a lesson's agent name (None when this lab has no such agent)."""
    label = BUILTIN_NAMES.get(name, f"shipped: {name}")
    return label if label in options else None


class LessonDesk:
    """Which lesson is on (0: none yet); the lessons themselves, read once at start.

    A broken lesson file does not stop the lab: :attr:`error` says what is wrong and the
    tab shows it instead of the lessons.
    """

    def __init__(self, stages: list[str], folder: Any = None) -> None:
        self.error = ""
        try:
            self.lessons: list[Lesson] = load_lessons(folder, stages=stages, settings=SETTINGS)
        except LessonError as exc:
            log.error("lessons not loaded: %s", exc)
            self.lessons, self.error = [], str(exc)
        self.current = 0
        self.version = 0

    @property
    def lesson(self) -> Optional[Lesson]:
        return self.lessons[self.current - 1] if self.current else None

    def options(self) -> tuple[str, ...]:
        """The lesson picker's entries."""
        return (NO_LESSON,) + tuple(l.heading for l in self.lessons)

    def shown(self) -> str:
        return self.lesson.heading if self.lesson else NO_LESSON

    def number_of(self, heading: str) -> Optional[int]:
        """The number of the lesson with this picker entry (None: "choose a lesson…")."""
        for l in self.lessons:
            if l.heading == heading:
                return l.number
        return None


def lesson_settings(session: "LabSession", lesson: Lesson) -> dict[str, Any]:
    """The lab settings a lesson runs with: its stage's paper values, then its own."""
    stage_values = session.settings_model.values(session._stage_config(lesson.stage))
    values = {k: v for k, v in stage_values.items() if k not in _KEEP}
    values.update(lesson.settings)
    return values


def apply_lesson(session: "LabSession", number: Any) -> str:
    """Set up lesson ``number``'s scene (queued: nothing here waits); returns the message."""
    desk = session.lesson_desk
    try:
        n = int(number)
    except (TypeError, ValueError):
        return session.say(f"no lesson {number!r}; pick one from the list", "warn")
    if not 1 <= n <= len(desk.lessons):
        return session.say(f"no lesson {n}: the lessons are 1–{len(desk.lessons)}", "warn")
    lesson = desk.lessons[n - 1]
    label = lab_agent_label(lesson.agent, session.agent_options())
    if label is None:
        return session.say(f"lesson {n} ({lesson.source}) drives '{lesson.agent}', which this lab does not have; "
                           "use astar, random, teleop or a shipped agent's name", "warn")
    b_label = lab_agent_label(lesson.ab, session.agent_options()) if lesson.ab else None
    if lesson.ab and b_label is None:
        return session.say(f"lesson {n} ({lesson.source}) puts '{lesson.ab}' beside it as B, which this lab does "
                           "not have; use astar, random or a shipped agent's name", "warn")
    values = lesson_settings(session, lesson)
    try:
        LabSettings(session._stage_config(lesson.stage)).change(values)  # check before anything is queued
    except ConfigError as exc:
        return session.say(f"lesson {n} ({lesson.source}): {exc}", "warn")
    if lesson.stage != session.stage:
        session.set_stage(lesson.stage, settings=values)  # the new stage's first episode has them
    else:
        session.settings_model.change(values)
        session.reset()  # settings apply at a reset
    session.versions.settings += 1
    if label != session.agent_label:
        session.set_agent(label)
    desk.current, desk.version = n, desk.version + 1
    ab = ""
    if b_label is not None:
        session.start_ab(b_label)  # B follows A's tasks, so it can start before A's agent is on
        ab = f", B = {b_label} in the A/B view (Compare tab)"
    elif session.ab is not None and session.ab.running:
        session.stop_ab()
        ab = "; A/B stopped (this lesson has one rover)"
    return session.say(f"{lesson.heading} — {session.stage_label(lesson.stage)}, {label}, {lesson.camera} camera{ab}")


def pick(session: "LabSession", heading: str) -> str:
    """The lesson picker chose ``heading`` ("choose a lesson…" does nothing)."""
    n = session.lesson_desk.number_of(heading)
    return "" if n is None else apply_lesson(session, n)


def step(session: "LabSession", delta: int) -> str:
    """Next (+1) or Previous (-1) lesson; from no lesson, Next starts lesson 1."""
    desk = session.lesson_desk
    n = desk.current + delta if desk.current else 1
    if not 1 <= n <= len(desk.lessons):
        return f"this is the {'last' if delta > 0 else 'first'} lesson"
    return apply_lesson(session, n)


# =========================================================================== the panel
def _settings_line(values: dict[str, Any]) -> str:
    v = values
    return (f"α_s = {v['alpha_s']:g} · A–D = {v['slip_a']:g} / {v['slip_b']:g} / {v['slip_c']:g} / {v['slip_d']:g} · "
            f"θ_max / φ_max = {v['theta_max']:g}° / {v['phi_max']:g}° · slip source {v['slip_source']}")


def lesson_markdown(desk: LessonDesk, session: "LabSession", building: str = "") -> str:
    """The Lessons tab's text: the lesson, its scene as the lab has it now, try this, expect."""
    if desk.error:
        return f"**The lessons could not be read:** {desk.error}"
    lesson = desk.lesson
    if lesson is None:
        rows = "\n".join(f"{l.number}. {l.title}" for l in desk.lessons)
        return ("**Lessons.** Each lesson sets up the scene (stage, agent, settings, camera), explains one idea "
                "of the paper and gives a step to try. The lecturer picks them; every browser follows.\n\n" + rows)
    label = lab_agent_label(lesson.agent, session.agent_options()) or lesson.agent
    ready = session.stage == lesson.stage and session.agent_label == label and not building
    state = "ready" if ready else f"setting up… {building or 'loading the agent'}"
    extra = (" · this lesson sets " + ", ".join(f"{k} = {v}" for k, v in lesson.settings.items())
             if lesson.settings else " · the stage's paper values")
    return (
        f"### {lesson.heading}\n"
        f"<small>Lesson {lesson.number} of {len(desk.lessons)} · **{session.stage_label(lesson.stage)}** · "
        f"agent **{label.replace('*', chr(92) + '*')}** · {lesson.camera} camera · *{state}*  \n"
        f"settings: {_settings_line(session.settings())}{extra}</small>\n\n"
        f"{lesson.body}\n\n"
        f"**Try this:** {lesson.try_this}\n\n"
        f"**What you should see:** {lesson.expect}"
    )


def training_curve(agent: str, width: int = 440) -> tuple[Optional[np.ndarray], str]:
    """A shipped agent's training curve as an RGB array (``width`` px wide) and its caption;
    (None, why) when the agent or its curve is missing."""
    from importlib import resources

    from PIL import Image

    path = Path(str(resources.files("lunar_demo.assets").joinpath("agents", agent, "training_curve.png")))
    if not path.is_file():
        return None, f"{agent}: no training curve shipped ({path.name} missing)"
    with Image.open(path) as im:
        im = im.convert("RGB")
        im = im.resize((width, max(1, round(im.height * width / im.width))), Image.LANCZOS)
        return np.asarray(im), f"{agent}: training curve of the shipped run (assets/agents/{agent}/{path.name})"


class LessonPanel:
    """The lesson text in the Lessons tab (one markdown element for every browser), and the
    training curves of the shipped agents a lesson names under ``figures``."""

    def __init__(self, server, tab) -> None:
        self.server, self.tab = server, tab
        with tab:
            self.md = server.gui.add_markdown("Loading the lessons…", order=50)
        self._shown = ""
        self._figures: tuple[str, ...] = ()
        self._figure_handles: list[Any] = []

    def update(self, desk: LessonDesk, session: "LabSession", building: str = "") -> None:
        text = lesson_markdown(desk, session, building)
        if text != self._shown:
            self._shown = text
            self.md.content = text
        figures = desk.lesson.figures if desk.lesson is not None else ()
        if figures != self._figures:
            self._show_figures(figures)

    def _show_figures(self, figures: tuple[str, ...]) -> None:
        for h in self._figure_handles:
            h.remove()
        self._figure_handles, self._figures = [], figures
        with self.tab:
            for i, agent in enumerate(figures):
                img, caption = training_curve(agent)
                if img is None:
                    self._figure_handles.append(self.server.gui.add_markdown(f"<small>{caption}</small>", order=60 + i))
                else:
                    self._figure_handles.append(self.server.gui.add_image(img, label=caption, format="png",
                                                                          order=60 + i))


# =========================================================================== cameras
#: The share of a wide browser window the control panel covers on the right: the top-down
#: view centres the map in the rest.
PANEL_SHARE = 0.25


def top_down_pose(hm, fov: float = 75.0 * math.pi / 180.0,
                  aspect: float = 1.6) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(position, look_at) that shows the whole map from above, north up, tilted 6° so the
    orbit controls keep +z as up, and moved so the map sits left of the control panel."""
    w, h = hm.size_m
    cx, cy = hm.origin[0] + w / 2, hm.origin[1] + h / 2
    z = 0.6 * max(w, h) / math.tan(fov / 2)  # the map's height fills 5/6 of the view's
    shift = z * math.tan(fov / 2) * aspect * PANEL_SHARE  # half the panel's width, in metres on the ground
    ground = float(hm.heights.mean())
    return (cx + shift, cy - 0.1 * z, ground + z), (cx + shift, cy, ground)


class LessonView:
    """The viewer's side of the lessons: the tab's text, the map-build note, the cameras.

    A lesson's camera is applied once its scene is in view (the stage's map drawn): chase
    turns each browser's "Follow camera" on, top turns its "Top-down view" on. A browser
    with "Top-down view" on is shown the whole map, once per map (it may orbit from there).
    Called from the viewer's publisher thread only.
    """

    def __init__(self) -> None:
        self._seen = 0  # the lesson version whose camera was applied
        self._top_for: dict[int, int] = {}  # client id → map version its top view was placed for
        self._building: tuple[str, float] = ("", 0.0)  # (stage label, since when)

    def building(self, viewer) -> str:
        """"building scene3's map… 6 s" while a stage switch builds its map and until it is drawn, else ""."""
        s = viewer.session
        label = s.playback.building or (s.stage_label() if viewer.map_version != s.versions.map else "")
        if not label:
            self._building = ("", 0.0)
            return ""
        if self._building[0] != label:
            self._building = (label, time.monotonic())
        return f"building {label}'s map… {time.monotonic() - self._building[1]:.0f} s"

    def publish(self, viewer, building: str) -> None:
        """The Lessons tab's text, and a new lesson's camera once its map is in view."""
        viewer.panels.lesson.update(viewer.session.lesson_desk, viewer.session, building)
        self.lesson_camera(viewer, building)

    def lesson_camera(self, viewer, building: str) -> None:
        """Apply the current lesson's camera to every browser once its map is in view."""
        s = viewer.session
        desk = s.lesson_desk
        lesson = desk.lesson
        if lesson is None or desk.version == self._seen:
            return
        if building or s.stage != lesson.stage or viewer.map_version != s.versions.map:
            return  # wait for the lesson's map
        self._seen = desk.version
        top = lesson.camera == "top"
        viewer.chase.reset()  # the chase view starts at the rover's heading
        with viewer._clients_lock:
            clients = list(viewer.clients.values())
        for c in clients:
            try:
                c.top.value = top
                c.follow.value = not top
                self._top_for.pop(c.client.client_id, None)  # place the top view anew
            except Exception:  # noqa: BLE001 - a browser that just left
                pass

    def top_down(self, viewer, c) -> bool:
        """Hold ``c``'s top-down view if it asked for one; True while it is on (no chase)."""
        cid = c.client.client_id
        top = getattr(c, "top", None)
        if top is None or not top.value:
            self._top_for.pop(cid, None)
            return False
        if self._top_for.get(cid) != viewer.map_version:
            self._top_for[cid] = viewer.map_version
            try:
                fov = float(c.client.camera.fov)
            except Exception:  # noqa: BLE001 - the browser has not reported its camera yet
                fov = 75.0 * math.pi / 180.0
            pos, look = top_down_pose(viewer.scene.hm, fov)
            with c.client.atomic():
                c.client.camera.position = pos
                c.client.camera.look_at = look
        return True
