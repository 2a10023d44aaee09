"""Stage ``aggregate``: every run that params.yaml ``sweep`` lists -> ``reports/`` (see :mod:`pipeline.report.aggregate`).

Reads data/paper_results.json (Table I's paper columns, the headline) and the params of :data:`PARAMS` (the
stream and groups, the sweep, the report's settings, the data's paths and, for reports/README.md, how the data
were made and the protocol; ``model`` to rebuild the predictor for the case study). A missing or
incomplete run is an error naming it and the ``dvc repro`` target that makes it.
"""
from __future__ import annotations

from pipeline.runenv import pin_stage

pin_stage(__name__)  # before numpy and torch: the pinned environment of pipeline.runenv

from pathlib import Path

import typer
from rich.console import Console

from pipeline.errors import clean_errors
from pipeline.data.samples import PreprocessConfig
from pipeline.params import check_data_section, field_value, stage_params
from pipeline.report.aggregate import REPORTS, aggregate
from pipeline.report.results import PAPER_FILE, Sweep, load_paper, load_results
from pipeline.sim.config import SimulateParams

#: The params this stage reads: exactly its ``params:`` in dvc.yaml.
PARAMS: tuple[str, ...] = ("stream", "groups", "sweep", "report", "data", "simulate.out_dir", "simulate.profile",
                           "simulate.seed", "preprocess.raster_resolution", "train", "model")


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    out: Path = typer.Option(REPORTS, "--out", help="Reports directory."),
) -> None:
    """Aggregate the runs over seeds into tables, figures, plots and reports/README.md."""
    source = str(params)
    p = stage_params(params, PARAMS, "aggregate")
    check_data_section(p, source)
    for key in ("simulate.out_dir", "simulate.profile", "simulate.seed"):
        field_value(SimulateParams, p, key, source)  # named in reports/README.md
    field_value(PreprocessConfig, p, "preprocess.raster_resolution", source)
    sweep = Sweep.from_params(p, source)
    console = Console()
    with console.status(f"reading {len(sweep.runs())} runs"):
        results = load_results(sweep)
    train_samples = sum(results.train_samples.values())
    paper = load_paper(PAPER_FILE)
    with console.status("writing tables, plots and figures"):
        aggregate(p, results, train_samples, out, paper, source=source)
    console.print(f"{len(sweep.runs())} runs over {len(sweep.seeds)} seeds -> {out}/ (README.md, metrics.json, plots/, figures/)")


if __name__ == "__main__":
    typer.run(main)
