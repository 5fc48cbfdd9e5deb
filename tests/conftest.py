"""Shared test helpers: small synthetic maps and env factories."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from lunar_demo.curricula import load_stage
from lunar_env.env import LunarRoverEnv
from lunar_env.terrain import HeightMap, Provenance, flat, from_function

SHARED_DEM = Path(__file__).resolve().parents[1].parent / "shared" / "dem"


def plane_map(size: float = 60.0, cell: float = 0.25, slope_deg: float = 0.0, axis: str = "x") -> HeightMap:
    g = math.tan(math.radians(slope_deg))
    if axis == "x":
        return from_function(size, cell, lambda x, y: g * x)
    return from_function(size, cell, lambda x, y: g * y)


def make_env(hm: HeightMap | None = None, stage: str = "scene1", mode: str = "kinematic", **overrides) -> LunarRoverEnv:
    """An env on ``hm`` with the stage's settings plus overrides (start/goal margins relaxed)."""
    cfg = load_stage(stage, overrides=overrides or None)
    cfg = dataclasses.replace(cfg, mode=mode)
    return LunarRoverEnv(config=cfg, heightmap=hm if hm is not None else flat(60.0, 0.25))


def goal_seeker(obs) -> int:
    """A scripted driver: turn toward the goal, full speed when roughly aligned."""
    err = float(obs["state"][0]) * math.pi
    if err > 0.3:
        return 0
    if err > 0.08:
        return 1
    if err < -0.3:
        return 4
    if err < -0.08:
        return 3
    return 2


@pytest.fixture
def flat_map() -> HeightMap:
    return flat(60.0, 0.25)


def wall_map(distance: float, height: float = 2.0, size: float = 60.0) -> HeightMap:
    """Flat map with a wall across x = ``distance`` (for collision tests)."""
    return from_function(size, 0.25, lambda x, y: np.where(x >= distance, height, 0.0))


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium per browser-test module (Debian's chromium via Playwright)."""
    from playwright.sync_api import sync_playwright

    from lunar_demo.app.browser import launch

    with sync_playwright() as pw:
        b = launch(pw)
        yield b
        b.close()
