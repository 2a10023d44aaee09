"""``h2c-stage``: the pipeline's stages as one command (each is also ``python -m pipeline.stages.<name>``)."""
from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from pipeline.errors import clean_errors
from pipeline.profiles import apply_profile
from pipeline.stages import aggregate, preprocess, reference, simulate, train
from pipeline.sweep import cli as sweep_cli

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Stages of the H2C reproduction pipeline.")
app.command("simulate", help="Write INTERACTION-format tracks on the real maps.")(simulate.main)
app.command("preprocess", help="Turn tracks and maps into Parquet samples.")(preprocess.main)
app.command("train", help="Run one (method, seed, buffer size) over the task stream.")(train.main)
app.command("reference", help="Evaluate the non-learning reference predictors on every task's test set.")(reference.main)
app.command("aggregate", help="Aggregate the runs into reports/ (tables, plots, figures).")(aggregate.main)
app.command("sweep", help="Every stale training stage at once on Dask workers (local, or --address of a cluster), "
                          "each recorded in dvc.lock.")(sweep_cli.main)


@app.command("profile", help="Switch params.yaml to a named profile of profiles/ (default, paper).")
@clean_errors
def profile(name: str = typer.Argument(..., help="Profile name: default or paper."),
            params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file.")) -> None:
    changed = apply_profile(name, params)
    Console().print(f"{params}: profile {name}: " + (", ".join(changed) if changed else "no change"), highlight=False)
