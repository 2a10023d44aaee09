"""The simulator on every INTERACTION map that ships in data/maps (the 12 scenarios of the dataset's train/val
splits and the 6 of its generalisation test set): valid tracks by the quality measures of pipeline.sim.quality,
so that any of them can join the task stream (README, "Another task stream")."""
from __future__ import annotations

from dataclasses import replace

import lanelet2
import polars as pl
import pytest

from pipeline.data.maps import load_scenario_map
from pipeline.params import load_params
from pipeline.sim.quality import (
    braking_shares, flow_by_quarter, lanelet_coverage, lateral_spread, overlap_share, stopped_share_by_quarter,
    yaw_rate_stats,
)
from pipeline.sim.config import SimConfig
from pipeline.sim.simulate import simulate_scenario
from pipeline.tasks import INTERACTION_SCENARIOS, PAPER_STREAM

MAPS = "data/maps"
N_TRAIN = 240
#: Demand (arrivals/s per entry lanelet) where the simulator's default, 0.06, exceeds what the junction serves.
#: EP1 is an all-way stop with 11 entry lanelets: at 0.06 (0.66 cars/s) a third more arrivals than at 0.045 give
#: a seventh more flow (:func:`flow_by_quarter`, seeds 0-3) and standing cars grow by 0.10-0.34 over a run (a
#: queue, not a gridlock: :func:`test_an_overloaded_junction_keeps_flowing`). 0.045 is the stream's demand at MA,
#: its all-way stop (params.yaml).
BELOW_CAPACITY = {"DR_USA_Intersection_EP1": 0.045}


def _train_tracks(lmap: lanelet2.core.LaneletMap, scenario: str, arrival_rate: float) -> pl.DataFrame:
    """N_TRAIN training samples at ``arrival_rate`` (arrivals/s per entry lanelet), seed 0, the simulator's other
    defaults and params.yaml's warm-up (no validation split: not checked here)."""
    cfg = replace(SimConfig(), warmup_s=load_params("params.yaml")["simulate"]["warmup_s"], arrival_rate=arrival_rate)
    return simulate_scenario(lmap, scenario, N_TRAIN, 0, seed=0, cfg=cfg)["train"]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", INTERACTION_SCENARIOS)
def test_every_shipped_map_simulates_valid_tracks(scenario: str, default_train_tracks) -> None:
    """No overlapping footprints (at most 0.1 % of frames), no yaw spikes, no gridlock, and most route lanelets
    driven. The paper's scenarios on the default profile's training tracks (params.yaml's demand; conftest.py,
    shared with test_simulate's stricter checks of the same data), the others on 240 training samples at the
    simulator's default demand, or below it where that exceeds the junction's capacity (:data:`BELOW_CAPACITY`)."""
    lmap = load_scenario_map(MAPS, scenario)
    if scenario in PAPER_STREAM.scenarios:
        df = default_train_tracks(scenario)
    else:
        df = _train_tracks(lmap, scenario, BELOW_CAPACITY.get(scenario, SimConfig().arrival_rate))
    assert df.height and df["case_id"].n_unique() >= 10
    assert overlap_share(df) <= 0.001, overlap_share(df)
    assert yaw_rate_stats(df)["yaw_change_p99"] < 8.0
    quarters = stopped_share_by_quarter(df)
    assert max(quarters) <= 0.75 and quarters[3] <= quarters[0] + 0.25, quarters
    assert lanelet_coverage(df, lmap, scenario)["share"] >= 0.7


@pytest.mark.slow
@pytest.mark.parametrize("scenario", PAPER_STREAM.scenarios)
def test_the_paper_scenarios_brake_hard_rarely(scenario: str, default_train_tracks) -> None:
    """In the default profile's training tracks (seed 0) at most 0.5 % of the steps brake at 4 m/s^2 or more and
    at most 0.1 % at 5.5 m/s^2 or more (issue 18's targets; in naturalistic data, decelerations beyond 4 m/s^2
    are rare events). LN braked at 5.5 m/s^2 or more in 0.13 % before a follower far from a merge stopped braking
    fully for a virtual leader that drives away."""
    shares = braking_shares(default_train_tracks(scenario), (4.0, 5.5))
    assert shares[4.0] <= 0.005 and shares[5.5] <= 0.001, shares


@pytest.mark.slow
def test_the_cars_spread_over_the_width_of_FTs_ring(default_train_tracks) -> None:
    """FT's ring is one lanelet about two lanes wide (10-18 m, in ten parts): on every part the default profile's
    training tracks (seed 0) spread over at least half of the room a car's centre has (issue 18's target,
    :func:`lateral_spread`). Before drivers' lines could widen at 0.25 m per m of travel (0.16) the narrowest part
    got 0.41."""
    sc = "DR_USA_Roundabout_FT"
    ring = {lid: d["share"] for lid, d in lateral_spread(default_train_tracks(sc), load_scenario_map(MAPS, sc), sc).items()
            if d["width"] > 10.0}
    assert len(ring) == 10 and min(ring.values()) >= 0.5, ring


@pytest.mark.slow
@pytest.mark.parametrize("scenario", sorted(BELOW_CAPACITY))
def test_an_overloaded_junction_keeps_flowing(scenario: str) -> None:
    """At the simulator's default demand, above the junction's capacity, queues grow but the junction keeps serving
    them: the traffic's flow never falls below half its first quarter's (a gridlock takes it towards 0), and no
    footprints overlap."""
    df = _train_tracks(load_scenario_map(MAPS, scenario), scenario, SimConfig().arrival_rate)
    flow = flow_by_quarter(df)
    assert min(flow) >= 0.5 * flow[0], flow
    assert overlap_share(df) <= 0.001, overlap_share(df)
