"""Curriculum stages (paper §4.5, Table 2) as data files, and the loader that reads them.

Each ``<stage>.yaml`` beside this file holds overrides of :class:`lunar_env.config.EnvConfig`
only. An optional ``small:`` section holds further overrides for the stage's small
variant (a few tens of metres), used by tests and quick classroom demos.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import yaml

from lunar_env.config import ConfigError, EnvConfig, merge_overrides, validate

#: Training stages in curriculum order, then the generalisation test scenes (Figure 10).
#: ``hazards`` (not in the paper) teaches swerving round isolated craters and rocks
#: before scene2's cluttered ground.
#: The training curriculum, in order (paper §4.5 plus the hazard course between scene1 and scene2).
TRAIN_STAGES = ("scene1", "hazards", "scene2", "scene3")
TEST_STAGES = ("test1", "test2", "test3", "test4", "test5")
STAGES = TRAIN_STAGES + TEST_STAGES


def _stage_text(name: str) -> str:
    return resources.files(__package__).joinpath(f"{name}.yaml").read_text(encoding="utf-8")


def stage_names() -> list[str]:
    """Every stage shipped with the package, curriculum order first."""
    found = {
        p.name[: -len(".yaml")]
        for p in resources.files(__package__).iterdir()
        if p.name.endswith(".yaml")
    }
    return [s for s in STAGES if s in found] + sorted(found - set(STAGES))


def _parse(text: str, where: str) -> dict[str, Any]:
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{where} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must hold a mapping of settings, got {type(data).__name__}")
    return data


def resolve(
    data: Mapping[str, Any],
    name: str,
    *,
    small: bool = False,
    overrides: Mapping[str, Any] | None = None,
) -> EnvConfig:
    """Merge a stage's override mapping (plus ``small`` and user overrides) into the defaults."""
    data = dict(data)
    small_part = data.pop("small", None) or {}
    cfg = merge_overrides(EnvConfig(name=name), data)
    if small:
        cfg = merge_overrides(cfg, small_part, "small")
        cfg = merge_overrides(cfg, {"name": f"{name}-small"})
    if overrides:
        cfg = merge_overrides(cfg, overrides)
    return validate(cfg)


def load_stage(
    name: str,
    *,
    small: bool = False,
    overrides: Mapping[str, Any] | None = None,
) -> EnvConfig:
    """The resolved configuration of a shipped stage.

    Args:
        name: a stage key (``scene1``, ``hazards``, ``scene2``, ``scene3``, ``test1`` …
            ``test5``), or a path to a YAML file of overrides.
        small: return the stage's small variant.
        overrides: further nested overrides, e.g. ``{"reward": {"alpha_s": 0.0}}``.

    Raises:
        ConfigError: unknown stage (listing the valid ones) or unknown setting.
    """
    if name.endswith((".yaml", ".yml")):
        path = Path(name)
        if not path.is_file():
            raise ConfigError(f"stage file {path} does not exist")
        return resolve(_parse(path.read_text(encoding="utf-8"), str(path)), path.stem, small=small, overrides=overrides)
    valid = stage_names()
    if name not in valid:
        raise ConfigError(f"unknown stage '{name}'; valid stages are: {', '.join(valid)}")
    return resolve(_parse(_stage_text(name), f"curricula/{name}.yaml"), name, small=small, overrides=overrides)


def make_env(
    stage: str = "scene1",
    mode: str | None = None,
    small: bool = False,
    overrides: Mapping[str, Any] | None = None,
    **kwargs: Any,
):
    """A :class:`lunar_env.env.LunarRoverEnv` on a curriculum stage (the Gymnasium entry point
    of ``LunarRover-v0``): ``make_env("scene2", mode="kinematic", small=True)``.

    Args:
        stage, small, overrides: as for :func:`load_stage`.
        mode: "physics" or "kinematic" (default: the stage's).
        kwargs: ``heightmap``, ``map_seed``, ``render_mode`` for the env.
    """
    from lunar_env.env import LunarRoverEnv

    return LunarRoverEnv(load_stage(stage, small=small, overrides=overrides), mode=mode, **kwargs)
