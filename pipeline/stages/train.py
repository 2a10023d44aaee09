"""Stage ``train``: one run of (method, seed, buffer size) over the task stream (params ``stream``).

Reads params ``stream``, ``groups``, ``data.samples_dir``, ``model``, ``train`` and ``methods.<method>``; writes the run directory described
in :mod:`pipeline.train.run` (default ``<train.runs_dir>/<method>/bs<buffer>/seed<seed>/``). Re-running
the same command on a killed run resumes from its last checkpoint.
"""
from __future__ import annotations

from pipeline.runenv import pin_stage

pin_stage(__name__)  # before numpy and torch: the pinned environment of pipeline.runenv

import shutil
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from pipeline.errors import clean_errors
from pipeline.metric import declared
from pipeline.train.model import HeatmapPredictor, ModelConfig, count_parameters
from pipeline.params import DataParams, ParamsError, check_runs_dir, field_value, parse, run_dir, stage_params
from pipeline.train.run import (
    CHECKPOINT,
    SNAPSHOT_DIR,
    Run,
    StaleCheckpointError,
    TrainConfig,
    TrainParams,
    check_method,
    load_stream,
)
from pipeline.tasks import Stream


#: The params this stage reads: exactly its ``params:`` in dvc.yaml (``{method}``: the run's method).
PARAMS: tuple[str, ...] = ("stream", "groups", "data.samples_dir", "model", "train", "methods.{method}")


def _snapshot_rows(snapshots: list[int], source: str, n_tasks: int) -> tuple[int, ...]:
    """``train.snapshots``: the rows (1-based task counts) after which the model's weights are kept."""
    if any(k > n_tasks for k in snapshots):
        raise ParamsError(f"{source}: train.snapshots must be a list of task counts in 1..{n_tasks}, got {snapshots!r}")
    return tuple(snapshots)


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    method: str = typer.Option(..., "--method", help="A registered method (`h2c-report methods` lists them)."),
    seed: int = typer.Option(..., "--seed", min=0, help="Seed of model initialisation, task order and replay draws."),
    buffer_size: int = typer.Option(..., "--buffer-size", min=0, help="Total memory of the method (ignored by vanilla/joint)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run directory (default: <train.runs_dir>/<method>/bs<buffer>/seed<seed>)."),
    tasks: Optional[int] = typer.Option(None, "--tasks", help="Run only the first N tasks (default: the whole stream)."),
    restart_stale: bool = typer.Option(
        False, "--restart-stale",
        help="Start over when the run directory's checkpoint is of another configuration (DVC reruns a changed stage so).",
    ),
) -> None:
    """Train ``method`` over the task stream, evaluating after each task; checkpointed and resumable.

    A checkpoint of the same configuration is resumed; one of another configuration is an error, or,
    with ``--restart-stale`` (as ``dvc repro`` runs the stage after a params or code change), removed.
    """
    check_method(method, buffer_size)
    source = str(params)
    p = stage_params(params, [key.format(method=method) for key in PARAMS], "train")
    samples_dir = Path(field_value(DataParams, p, "data.samples_dir", source))
    cfg = TrainConfig.from_params(p, method, source=source)  # checks train.device too
    train = parse(TrainParams, p, "train", source)
    model_cfg = ModelConfig.from_params(p, source)
    task_stream = Stream.from_params(p, source)
    stream = load_stream(samples_dir, task_stream, tasks)
    in_channels = stream[0].train["raster"].shape[1]
    model_cfg.check_raster(*stream[0].train["raster"].shape[2:], source=source)
    out_dir = out if out is not None else run_dir(check_runs_dir(p, source), method, buffer_size, seed)
    n_parameters = count_parameters(HeatmapPredictor(model_cfg, in_channels))
    Console().print(f"HeatmapPredictor: {n_parameters:,} parameters, {in_channels} raster channels", highlight=False)
    used = {
        "data": {"samples_dir": str(samples_dir)},
        "model": {**model_cfg.as_dict(), "parameters": n_parameters},
    }
    snapshots = _snapshot_rows(train.snapshots, source, len(task_stream))

    def run() -> Run:
        return Run(
            method, seed, buffer_size, stream, cfg, out_dir, lambda: HeatmapPredictor(model_cfg, in_channels),
            params=used, snapshots=snapshots, groups=task_stream.groups,
        )

    try:
        summary = run().execute()
    except StaleCheckpointError as exc:
        if not restart_stale:
            raise
        Console().print(f"{exc.args[0].split(':')[0]}: stale checkpoint removed, starting over", highlight=False)
        (out_dir / CHECKPOINT).unlink()
        shutil.rmtree(out_dir / SNAPSHOT_DIR, ignore_errors=True)
        summary = run().execute()
    table = Table(title=f"{method} seed {seed} buffer {buffer_size}: after T{summary['rows_done'][-1] + 1}")
    table.add_column("task")
    for m in declared():
        table.add_column(f"{m.label} ({m.unit})")
    last = summary["rows_done"][-1]
    for i, short in enumerate(summary["tasks"][: last + 1]):
        table.add_row(short, *(f"{m.scale * summary[m.matrix][last][i]:.3f}" for m in declared()))
    Console().print(table)
    Console().print(f"run directory: {out_dir}")


if __name__ == "__main__":
    typer.run(main)
