"""Stage ``simulate``: write the default INTERACTION-format tracks with :mod:`pipeline.sim.simulate`.

Reads params ``data.maps_dir`` and the ``simulate`` section (``out_dir``, ``seed``, ``profile``,
``profiles.<profile>.train_samples|val_cases`` keyed by task short name, and the simulator knobs
of :class:`pipeline.sim.simulate.SimConfig`). Writes ``<out_dir>/train/<SCENARIO>_train.csv`` and
``<out_dir>/val/<SCENARIO>_val.csv`` atomically, for one scenario or (default) all eight. Refuses an
``out_dir`` holding files it did not write (:mod:`pipeline.sim.output`), unknown ``simulate`` keys
(with a did-you-mean) and out-of-range values.
"""
from __future__ import annotations

from pipeline.runenv import pin_stage

pin_stage(__name__)  # before numpy and torch: the pinned environment of pipeline.runenv

import time
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from dataclasses import fields

from pipeline.errors import clean_errors, clip
from pipeline.data.interaction import write_tracks
from pipeline.data.maps import load_scenario_map
from pipeline.params import ParamsError, check_data_section, check_keys, get, load_params, number
from pipeline.progress import progress_bar
from pipeline.sim.output import claim_out_dir
from pipeline.sim.config import SimConfig
from pipeline.sim.simulate import simulate_scenario
from pipeline.tasks import Stream, stream_short

#: The stage's own keys of the ``simulate`` section (the rest are :class:`SimConfig` fields).
STAGE_KEYS: tuple[str, ...] = ("out_dir", "seed", "profile", "profiles")
MAX_COUNT = 10_000_000


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Full scenario name (default: every one of params.yaml stream)."),
) -> None:
    """Simulate train and val tracks of ``scenario`` (or all scenarios) and write the CSVs."""
    p = load_params(params)
    source = str(params)
    check_data_section(p, source)
    maps_dir = Path(get(p, "data.maps_dir", source))
    section = get(p, "simulate", source)
    check_keys(section, (*STAGE_KEYS, *(f.name for f in fields(SimConfig))), "simulate", source)
    out_dir = get(p, "simulate.out_dir", source)
    if not isinstance(out_dir, str) or not out_dir.strip():
        raise ParamsError(f"{source}: simulate.out_dir is {clip(out_dir)}; expected a path (a non-empty string)")
    out_dir = Path(out_dir)
    seed = number(get(p, "simulate.seed", source), "simulate.seed", integer=True, low=0, high=2**63 - 1, source=source)
    profile = get(p, "simulate.profile", source)
    profiles = get(p, "simulate.profiles", source)
    if not isinstance(profiles, dict) or not isinstance(profile, str) or profile not in profiles:
        known = ", ".join(map(str, profiles)) if isinstance(profiles, dict) else "none"
        raise ParamsError(f"{source}: simulate.profile is {clip(profile)}; expected one of simulate.profiles: {known}")
    counts = profiles[profile]
    check_keys(counts, ("train_samples", "val_cases"), f"simulate.profiles.{profile}", source)
    for key in ("train_samples", "val_cases"):
        if not isinstance(counts.get(key), dict):
            raise ParamsError(f"{source}: simulate.profiles.{profile}.{key} is {clip(counts.get(key))}; expected a "
                              "count per task short name")
    console = Console()
    # one scenario reads its own stream entry only (what its DVC stage declares); all: the whole stream
    if scenario:
        shorts = {scenario: stream_short(p, scenario, source)}
    else:
        shorts = {t.scenario: t.short for t in Stream.from_params(p, source).tasks}
    scenarios = list(shorts)
    configs = {sc: SimConfig.from_params(section, source, shorts[sc]) for sc in scenarios}
    # refuse a foreign out_dir before simulating; the marker lists the files before they are written
    claim_out_dir(out_dir, [f"{split}/{sc}_{split}.csv" for sc in scenarios for split in ("train", "val")])
    for sc in scenarios:
        short = shorts[sc]
        cfg = configs[sc]
        try:
            n_train = counts["train_samples"][short]
            n_val = counts["val_cases"][short]
        except (KeyError, TypeError):
            raise ParamsError(
                f"{params}: simulate.profiles.{profile} needs train_samples.{short} and val_cases.{short}"
            ) from None
        n_train = number(n_train, f"simulate.profiles.{profile}.train_samples.{short}", integer=True, low=1,
                         high=MAX_COUNT, source=source)
        n_val = number(n_val, f"simulate.profiles.{profile}.val_cases.{short}", integer=True, low=1,
                       high=MAX_COUNT, source=source)
        lmap = load_scenario_map(maps_dir, sc)
        start = time.perf_counter()
        with progress_bar(console=console, transient=True) as progress:
            bars = {
                "train": progress.add_task(f"{sc} train: samples", total=n_train),
                "val": progress.add_task(f"{sc} val: cases", total=n_val),
            }
            tables = simulate_scenario(
                lmap, sc, n_train, n_val, seed, cfg, progress=lambda split, k: progress.advance(bars[split], k)
            )
        for split, df in tables.items():
            write_tracks(df, out_dir / split / f"{sc}_{split}.csv", float_precision=3)
        console.print(
            f"{sc}: train {tables['train']['case_id'].n_unique()} cases, val {tables['val']['case_id'].n_unique()} "
            f"cases, {time.perf_counter() - start:.1f} s",
            highlight=False,
        )


if __name__ == "__main__":
    typer.run(main)
