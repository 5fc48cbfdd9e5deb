"""The lab's settings model: the one pending :class:`~lunar_env.config.EnvConfig`.

The browser changes settings here; the playback hands :attr:`LabSettings.pending` to the
env at every reset (``app/playback.py``), so a change applies from the next episode on
and the running one keeps its settings. Names, types, ranges and the paper's values all
come from the one table, :mod:`lunar_env.settings`; nothing here clamps.
"""

from __future__ import annotations

import threading
from typing import Any, Optional

from lunar_env import settings as table
from lunar_env.config import ConfigError, EnvConfig, merge_overrides, validate

#: The env settings the browser may change, in the page's order (``train.*`` are Train-tab
#: inputs, not env settings).
ENV_SETTINGS: tuple[table.Setting, ...] = tuple(s for s in table.BROWSER if s.path[0] != "train")
BY_KEY: dict[str, table.Setting] = {s.key: s for s in ENV_SETTINGS}
#: A view of the table: short name → (config path, type, least, greatest value).
SETTINGS: dict[str, tuple[tuple[str, ...], type, Optional[float], Optional[float]]] = {
    s.key: (s.path, s.type, s.lo, s.hi) for s in ENV_SETTINGS
}
CHOICES = {s.key: s.choices for s in ENV_SETTINGS if s.choices}


def value_of(cfg: Any, path: tuple[str, ...]) -> Any:
    for p in path:
        cfg = getattr(cfg, p)
    return cfg


def _nest(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    d: Any = value
    for p in reversed(path):
        d = {p: d}
    return d


class LabSettings:
    """Owns the pending config (thread-safe: browsers change it, the playback reads it)."""

    def __init__(self, cfg: EnvConfig) -> None:
        self._cfg = cfg
        self._lock = threading.Lock()

    @property
    def pending(self) -> EnvConfig:
        """What applies at the next reset."""
        return self._cfg

    def replace(self, cfg: EnvConfig) -> None:
        """A whole new config (a stage switch)."""
        with self._lock:
            self._cfg = cfg

    def values(self, cfg: Optional[EnvConfig] = None) -> dict[str, Any]:
        """Short name → value in ``cfg`` (default: the pending config)."""
        cfg = self._cfg if cfg is None else cfg
        return {k: value_of(cfg, s.path) for k, s in BY_KEY.items()}

    def change(self, updates: dict[str, Any]) -> dict[str, Any]:
        """Apply ``{short name: value}`` to the pending config; returns the values that changed.

        Raises:
            ConfigError: an unknown name or a value outside its range (the message says which).
        """
        checked: dict[str, Any] = {}
        for name, value in updates.items():
            s = BY_KEY.get(name)
            if s is None:
                raise ConfigError(f"unknown setting '{name}'; the lab's settings are {', '.join(BY_KEY)}")
            checked[name] = s.check(float(value) if s.type is float and _is_number(value) else value, where=name)
        with self._lock:
            changed = {k: v for k, v in checked.items() if value_of(self._cfg, BY_KEY[k].path) != v}
            if changed:
                cfg = self._cfg
                for k, v in changed.items():
                    cfg = merge_overrides(cfg, _nest(BY_KEY[k].path, v))
                self._cfg = validate(cfg)
        return changed

    def paper_values(self) -> dict[str, Any]:
        """The paper's values of the lab's settings (short name → value), from the table."""
        paper = table.paper_values([s.name for s in ENV_SETTINGS])
        return {BY_KEY_NAME[n].key: v for n, v in paper.items()}

    def reward_overrides(self, base: EnvConfig) -> dict[str, Any]:
        """The pending reward settings that differ from ``base`` (passed on to training)."""
        out: dict[str, Any] = {}
        for s in ENV_SETTINGS:
            if s.path[0] == "reward" and value_of(self._cfg, s.path) != value_of(base, s.path):
                out.setdefault("reward", {})[s.path[1]] = value_of(self._cfg, s.path)
        return out


BY_KEY_NAME = {s.name: s for s in ENV_SETTINGS}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)
