"""The simulator on every INTERACTION map that ships in data/maps (the 12 scenarios of the dataset's train/val
splits and the 6 of its generalisation test set): valid tracks by the quality measures of pipeline.sim.quality,
so that any of them can join the task stream (README, "Another task stream")."""
from __future__ import annotations

from dataclasses import replace

import pytest

from pipeline.data.maps import load_scenario_map
from pipeline.params import load_params
from pipeline.sim.quality import lanelet_coverage, overlap_share, stopped_share_by_quarter, yaw_rate_stats
from pipeline.sim.config import SimConfig
from pipeline.sim.simulate import simulate_scenario
from pipeline.tasks import INTERACTION_SCENARIOS, PAPER_STREAM

MAPS = "data/maps"
N_TRAIN = 240


@pytest.mark.slow
@pytest.mark.parametrize("scenario", INTERACTION_SCENARIOS)
def test_every_shipped_map_simulates_valid_tracks(scenario: str, default_train_tracks) -> None:
    """No overlapping footprints (at most 0.1 % of frames), no yaw spikes, no gridlock, and most route lanelets
    driven. The paper's scenarios on the default profile's training tracks (params.yaml's demand; conftest.py,
    shared with test_simulate's stricter checks of the same data), the others on 240 training samples at the
    simulator's default demand."""
    section = load_params("params.yaml")["simulate"]
    lmap = load_scenario_map(MAPS, scenario)
    if scenario in PAPER_STREAM.scenarios:
        df = default_train_tracks(scenario)
    else:
        cfg = replace(SimConfig(), warmup_s=section["warmup_s"])
        df = simulate_scenario(lmap, scenario, N_TRAIN, 0, seed=0, cfg=cfg)["train"]  # no val split: not checked here
    assert df.height and df["case_id"].n_unique() >= 10
    assert overlap_share(df) <= 0.001, overlap_share(df)
    assert yaw_rate_stats(df)["yaw_change_p99"] < 8.0
    quarters = stopped_share_by_quarter(df)
    assert max(quarters) <= 0.75 and quarters[3] <= quarters[0] + 0.25, quarters
    assert lanelet_coverage(df, lmap, scenario)["share"] >= 0.7
