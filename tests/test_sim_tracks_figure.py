"""The per-scenario track figure (pipeline.report.tracks) and its stage."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from pipeline.data.maps import load_scenario_map
from pipeline.report.tracks import tracks_figure
from pipeline.sim.config import SimConfig
from pipeline.sim.simulate import simulate_scenario

MAPS = "data/maps"


def test_tracks_figure_writes_png_with_quality(tmp_path: Path) -> None:
    sc = "DR_DEU_Roundabout_OF"
    lmap = load_scenario_map(MAPS, sc)
    df = simulate_scenario(lmap, sc, 24, 1, seed=0, cfg=replace(SimConfig(), warmup_s=20.0))["train"]
    out = tmp_path / "tracks" / f"{sc}.png"
    stats = tracks_figure(df, lmap, sc, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert stats["overlap_share"] == 0.0 and 0.0 < stats["lanelet_coverage"] <= 1.0
    with pytest.raises(ValueError, match="no tracks"):
        tracks_figure(df.clear(), lmap, sc, tmp_path / "empty.png")
