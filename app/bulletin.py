"""What the lab tells its viewers besides frames: change counters and the message log.

Every part of the lab (playback, settings, agent catalog, jobs) reports here; the
viewer's publisher watches the counters and redraws only what changed.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import time

log = logging.getLogger("lunar_demo.serve")


@dataclasses.dataclass
class Versions:
    """Counters the viewer watches to redraw only what changed."""

    map: int = 0
    episode: int = 0  # finished episodes (plots)
    settings: int = 0  # pending settings (controls, slip-model plot)
    agents: int = 0  # agent list
    compare: int = 0
    training: int = 0
    messages: int = 0
    paths: int = 0  # A* path


class Bulletin:
    """The counters and the last 50 one-line messages (time, text, level)."""

    def __init__(self) -> None:
        self.versions = Versions()
        self.messages: collections.deque[tuple[float, str, str]] = collections.deque(maxlen=50)

    def say(self, text: str, level: str = "info") -> str:
        """Record a one-line message for the browser (and the log); returns it."""
        self.messages.append((time.time(), text, level))
        self.versions.messages += 1
        {"warn": log.warning, "error": log.error}.get(level, log.info)(text)
        return text
