"""``h2c-stage``: the pipeline's stages as one command (each is also ``python -m pipeline.stages.<name>``).

A stage's module is imported when its command runs (or ``--help`` lists them), not at start-up: the stages
import torch, matplotlib and lanelet2, seconds that ``h2c-stage sweep`` would otherwise pay, and so would each
of its local Dask workers, which import the driver's ``__main__`` when they start.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import click
import typer
from rich.console import Console
from typer.core import TyperGroup

from pipeline.errors import clean_errors
from pipeline.profiles import apply_profile
from pipeline.runenv import pin_process

#: Commands defined by a module's ``main``: name -> (module, help).
LAZY_COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("pipeline.stages.simulate", "Write INTERACTION-format tracks on the real maps."),
    "preprocess": ("pipeline.stages.preprocess", "Turn tracks and maps into Parquet samples."),
    "train": ("pipeline.stages.train", "Run one (method, seed, buffer size) over the task stream."),
    "reference": ("pipeline.stages.reference", "Evaluate the non-learning reference predictors on every task's test set."),
    "aggregate": ("pipeline.stages.aggregate", "Aggregate the runs into reports/ (tables, plots, figures)."),
    "sweep": ("pipeline.sweep.cli", "Every stale training stage at once on Dask workers (local, or --address of a "
                                    "cluster), each recorded in dvc.lock."),
}


class _LazyGroup(TyperGroup):
    """The group's own commands, and :data:`LAZY_COMMANDS`, built from their module on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [*LAZY_COMMANDS, *super().list_commands(ctx)]

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in LAZY_COMMANDS:
            return super().get_command(ctx, cmd_name)
        module, help_text = LAZY_COMMANDS[cmd_name]
        single = typer.Typer(add_completion=False)
        single.command(cmd_name, help=help_text)(importlib.import_module(module).main)
        command = typer.main.get_command(single)
        command.name = cmd_name
        return command


app = typer.Typer(cls=_LazyGroup, add_completion=False, no_args_is_help=True,
                  help="Stages of the H2C reproduction pipeline.")


@app.callback()
def _pinned() -> None:
    """Every command runs in the stages' pinned environment (pipeline.runenv), as under dvc repro."""
    pin_process()


@app.command("profile", help="Switch params.yaml to a named profile of profiles/ (default, paper).")
@clean_errors
def profile(name: str = typer.Argument(..., help="Profile name: default or paper."),
            params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file.")) -> None:
    changed = apply_profile(name, params)
    Console().print(f"{params}: profile {name}: " + (", ".join(changed) if changed else "no change"), highlight=False)


@app.command("verify", help="Reproduce upstream stages and one short run in a temporary clone of HEAD and "
                            "compare their outputs' md5 with the committed dvc.lock.")
@clean_errors
def verify(targets: list[str] = typer.Argument(None, help="dvc repro targets (default: train-nomem@vanilla-0 "
                                                          "and every stage upstream of it)."),
           keep: bool = typer.Option(False, "--keep", help="Keep the temporary clone.")) -> None:
    from rich.table import Table

    from pipeline.verify import DEFAULT_TARGETS, VerifyError, verify as run_verify

    console = Console()
    try:
        commit, checks = run_verify(Path("."), tuple(targets or DEFAULT_TARGETS), keep=keep,
                                    echo=lambda s: console.print(s, highlight=False))
    except VerifyError as exc:  # as the sweep's SweepError: one message, no traceback
        console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    table = Table(title=f"outputs reproduced from {commit[:12]} against its dvc.lock")
    for column in ("stage", "output", "committed md5", "reproduced md5", ""):
        table.add_column(column)
    for c in checks:
        table.add_row(c.stage, c.path, (c.committed or "–")[:12], (c.reproduced or "–")[:12],
                      "[green]match[/]" if c.matches else "[red]DIFFERS[/]")
    console.print(table)
    bad = [c for c in checks if not c.matches]
    console.print(f"{len(checks) - len(bad)} of {len(checks)} outputs match", highlight=False)
    if bad or not checks:
        raise typer.Exit(1)
