"""Stage maps: procedural fallback labelled as such, real DEM from the cache, size checks."""

from __future__ import annotations

import shutil

import pytest

from lunar_demo.curricula import load_stage
from lunar_demo.curricula import make_env as stage_env
from lunar_env.config import TerrainConfig
from lunar_env.env import LunarRoverEnv
from lunar_env.stage_map import build_heightmap, check_fits, dem_to_stage
from lunar_env.terrain import TerrainError, flat

from .conftest import SHARED_DEM

SHOEMAKER = SHARED_DEM / "Shoemaker_final_adj_5mpp_surf_1k.tif"


def test_scene3_without_dem_is_procedural_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setenv("LUNAR_DEMO_DATA", str(tmp_path))
    cfg = load_stage("scene3", overrides={"terrain": {"size_m": 100.0}})
    hm = build_heightmap(cfg.terrain, 0)
    assert hm.provenance.kind == "procedural"
    assert "not real data" in hm.provenance.describe()
    assert any("not available" in n for n in hm.provenance.notes)


def test_missing_dem_without_fallback_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("LUNAR_DEMO_DATA", str(tmp_path))
    cfg = load_stage("scene3", overrides={"terrain": {"dem_fallback": False}})
    with pytest.raises(TerrainError, match="terrain fetch"):
        build_heightmap(cfg.terrain, 0)


@pytest.mark.skipif(not SHOEMAKER.is_file(), reason="../shared/dem/ with the Shoemaker LOLA tile is not here")
def test_scene3_uses_a_cached_real_dem(tmp_path, monkeypatch):
    (tmp_path / "dem").mkdir()
    shutil.copy(SHOEMAKER, tmp_path / "dem" / "Shoemaker_final_adj_5mpp_surf.tif")
    monkeypatch.setenv("LUNAR_DEMO_DATA", str(tmp_path))
    cfg = load_stage("scene3")
    hm = build_heightmap(cfg.terrain, 1)
    assert hm.provenance.kind == "real+procedural" and hm.provenance.resolution_m == 5.0
    assert hm.cell == 0.5 and 1000.0 <= hm.size_m[0] <= 1010.0
    assert "real DEM" in hm.provenance.describe()
    env = stage_env("scene3", mode="kinematic")
    env.reset(seed=0)
    assert env.hm.provenance.kind == "real+procedural"
    env.step(2)


@pytest.mark.skipif(not SHOEMAKER.is_file(), reason="../shared/dem/ with the Shoemaker LOLA tile is not here")
def test_dem_scaled_down_and_too_small():
    from lunar_env.dem import read_dem

    dem = read_dem(SHOEMAKER)
    cfg = TerrainConfig(source="dem", size_m=100.0, cell_m=0.5, dem_horizontal_scale=0.1, dem_vertical_scale=0.1,
                        dem_add_detail=False)
    hm = dem_to_stage(dem, cfg, 0)
    assert hm.provenance.horizontal_scale == pytest.approx(0.1) and hm.size_m[0] >= 100.0
    span = float(hm.heights.max() - hm.heights.min())
    assert 0.5 < span < 12.6  # the tile spans 126 m; scaled ×0.1, a 100 m crop spans less
    with pytest.raises(TerrainError, match="smaller than the stage"):
        dem_to_stage(dem, TerrainConfig(source="dem", size_m=5000.0), 0)


def test_map_too_small_for_stage():
    with pytest.raises(TerrainError, match="too small for stage 'scene2'"):
        check_fits(flat(30.0, 0.5), load_stage("scene2"))
    check_fits(flat(60.0, 0.5), load_stage("scene1"))
    with pytest.raises(TerrainError, match="too small"):
        LunarRoverEnv(config=load_stage("scene2"), heightmap=flat(30.0, 0.5)).reset(seed=0)
