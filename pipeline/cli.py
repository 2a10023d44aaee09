"""``h2c-stage``: the pipeline's stages as one command (each is also ``python -m pipeline.stages.<name>``)."""
from __future__ import annotations

import typer

from pipeline.stages import aggregate, preprocess, reference, simulate, train

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Stages of the H2C reproduction pipeline.")
app.command("simulate", help="Write INTERACTION-format tracks on the real maps.")(simulate.main)
app.command("preprocess", help="Turn tracks and maps into Parquet samples.")(preprocess.main)
app.command("train", help="Run one (method, seed, buffer size) over the task stream.")(train.main)
app.command("reference", help="Evaluate the non-learning reference predictors on every task's test set.")(reference.main)
app.command("aggregate", help="Aggregate the runs into reports/ (tables, plots, figures).")(aggregate.main)
