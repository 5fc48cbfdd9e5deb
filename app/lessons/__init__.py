"""Numbered lessons for the classroom lab, read from Markdown files in this folder.

A lesson is one ``NN-slug.md`` file: a YAML front matter block that sets up the scene,
then a Markdown body that explains it. A lecturer adds a lesson by dropping a file here
(or into a folder passed to :func:`load_lessons`); no Python changes.

Front matter fields (all required unless marked):
    number     lesson number, 1, 2, ... (unique; the files are shown in this order)
    title      one line
    stage      a curriculum stage name (``scene1``, ``hazards``, ...)
    agent      a built-in agent (``straight``, ``astar``, ...) or a shipped agent's name
    settings   ``paper`` (the stage's paper values) or a mapping of setting name to value,
               applied on top of the paper values (optional; default ``paper``)
    camera     ``chase`` (behind the rover) or ``top`` (top-down map view)
    figures    shipped agents whose training curves the lesson shows under its text
               (optional; e.g. ``[ppo_scene1, ppo_scene2, ppo_scene3]``)
    ab         an agent (as for ``agent``) that the lesson starts as rover B of the A/B
               view, beside ``agent`` on the same tasks (optional; a lesson without it
               stops a running A/B)
    try        the "try this" step, one or two sentences
    expect     what the class should observe when they do
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional

import yaml

CAMERAS = ("chase", "top")
_REQUIRED = ("number", "title", "stage", "agent", "camera", "try", "expect")
_OPTIONAL = ("settings", "figures", "ab")


class LessonError(ValueError):
    """A lesson file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Lesson:
    number: int
    title: str
    stage: str
    agent: str
    camera: str
    try_this: str
    expect: str
    body: str
    #: Setting name → value on top of the paper values (empty: the paper's values).
    settings: Mapping[str, Any] = field(default_factory=dict)
    #: Shipped agents whose training curves (``training_curve.png``) the lesson shows.
    figures: tuple[str, ...] = ()
    #: The agent the lesson starts as A/B's rover B ("": no A/B).
    ab: str = ""
    source: str = ""

    @property
    def heading(self) -> str:
        return f"Lesson {self.number}: {self.title}"


def lessons_dir() -> Path:
    return Path(__file__).resolve().parent


def _split_front_matter(text: str, where: str) -> tuple[dict[str, Any], str]:
    lines = text.splitlines()
    if not lines or lines[0].strip() != "---":
        raise LessonError(f"{where}: a lesson starts with a '---' line and a YAML front matter block")
    try:
        end = next(i for i in range(1, len(lines)) if lines[i].strip() == "---")
    except StopIteration:
        raise LessonError(f"{where}: the front matter has no closing '---' line") from None
    try:
        meta = yaml.safe_load("\n".join(lines[1:end])) or {}
    except yaml.YAMLError as e:
        raise LessonError(f"{where}: the front matter is not valid YAML ({e})") from None
    if not isinstance(meta, dict):
        raise LessonError(f"{where}: the front matter must be a mapping of field: value")
    return meta, "\n".join(lines[end + 1:]).strip()


def parse_lesson(
    text: str,
    where: str = "<lesson>",
    *,
    stages: Optional[Iterable[str]] = None,
    agents: Optional[Iterable[str]] = None,
    settings: Optional[Iterable[str]] = None,
) -> Lesson:
    """One lesson from its file text; ``stages``/``agents``/``settings`` are the known names
    (``None`` skips that check)."""
    meta, body = _split_front_matter(text, where)
    missing = [k for k in _REQUIRED if meta.get(k) in (None, "")]
    if missing:
        raise LessonError(f"{where}: missing {', '.join(missing)} (needed: {', '.join(_REQUIRED)})")
    unknown = sorted(set(meta) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise LessonError(f"{where}: unknown field(s) {', '.join(unknown)}; "
                          f"known: {', '.join(_REQUIRED + _OPTIONAL)}")
    if not body:
        raise LessonError(f"{where}: the lesson has no text after its front matter")
    number = meta["number"]
    if not isinstance(number, int) or isinstance(number, bool) or number < 1:
        raise LessonError(f"{where}: number must be a whole number from 1, not {number!r}")
    checks = (("stage", stages), ("agent", agents), ("ab", agents))
    for key, known in checks:
        if key in meta and known is not None and str(meta[key]) not in set(known):
            raise LessonError(f"{where}: unknown {key} {meta[key]!r}; known: {', '.join(sorted(known))}")
    if meta["camera"] not in CAMERAS:
        raise LessonError(f"{where}: camera must be one of {', '.join(CAMERAS)}, not {meta['camera']!r}")
    raw = meta.get("settings", "paper")
    if raw in (None, "paper"):
        values: dict[str, Any] = {}
    elif isinstance(raw, dict):
        values = dict(raw)
        if settings is not None:
            bad = sorted(set(values) - set(settings))
            if bad:
                raise LessonError(f"{where}: unknown setting(s) {', '.join(bad)}; "
                                  f"known: {', '.join(sorted(settings))}")
    else:
        raise LessonError(f"{where}: settings must be 'paper' or a mapping of setting: value")
    figures = meta.get("figures") or []
    if not isinstance(figures, list) or not all(isinstance(f, str) and f for f in figures):
        raise LessonError(f"{where}: figures must be a list of shipped agents' names, not {figures!r}")
    return Lesson(
        number=number, title=str(meta["title"]), stage=str(meta["stage"]), agent=str(meta["agent"]),
        camera=str(meta["camera"]), try_this=str(meta["try"]), expect=str(meta["expect"]),
        body=body, settings=values, figures=tuple(figures), ab=str(meta.get("ab") or ""), source=where,
    )


def load_lessons(folder: Optional[Path] = None, **known: Optional[Iterable[str]]) -> list[Lesson]:
    """Every ``*.md`` lesson in ``folder`` (default: the shipped lessons), by number.

    Numbers must be unique and run 1, 2, ... without gaps, so "Lesson 3" is the third.
    """
    folder = Path(folder) if folder is not None else lessons_dir()
    files = sorted(folder.glob("*.md"))
    if not files:
        raise LessonError(f"{folder}: no lesson files (*.md) found")
    lessons = [parse_lesson(f.read_text(encoding="utf-8"), f.name, **known) for f in files]
    lessons.sort(key=lambda l: l.number)
    numbers = [l.number for l in lessons]
    if numbers != list(range(1, len(lessons) + 1)):
        raise LessonError(f"{folder}: lesson numbers must run 1..{len(lessons)} once each, found {numbers}")
    return lessons
