"""Stage ``reference``: the non-learning predictors of :mod:`pipeline.train.reference` on every task's test set.

Reads params ``stream`` and ``data.samples_dir`` (:data:`PARAMS`). Input ``<samples_dir>/val/<SCENARIO>.parquet`` of the eight
tasks; output ``<out>`` (default ``runs/reference/metrics.json``, DVC metrics):
``{"tasks": [...], "train_samples": {task short: n}, "predictors": {name: {task short: {fde, mr,
mr_2m, n}}}}`` (FDE in m, miss rates as fractions, like the runs' R matrices; the training-sample
counts, from the train files' Parquet metadata, give Table IV its buffer-to-data ratios).
"""
from __future__ import annotations

from pipeline.runenv import pin_stage

pin_stage(__name__)  # before numpy and torch: the pinned environment of pipeline.runenv

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import typer
from rich.console import Console
from rich.table import Table

from pipeline.data.loader import load_samples
from pipeline.errors import InputError, clean_errors
from pipeline.io import write_json
from pipeline.params import DataParams, field_value, stage_params
from pipeline.tasks import Stream
from pipeline.train.reference import REFERENCES, evaluate_reference

DEFAULT_OUT = Path("runs/reference/metrics.json")
#: The params this stage reads: exactly its ``params:`` in dvc.yaml.
PARAMS: tuple[str, ...] = ("stream", "data.samples_dir")


@clean_errors
def main(
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file."),
    out: Path = typer.Option(DEFAULT_OUT, "--out", help="Output JSON file."),
) -> None:
    """Evaluate the constant-velocity and CTRA predictors on the test set (val split) of every task."""
    source = str(params)
    p = stage_params(params, PARAMS, "reference")
    samples_dir = Path(field_value(DataParams, p, "data.samples_dir", source))
    tasks = Stream.from_params(p, source, groups=False).tasks
    results: dict[str, dict[str, dict[str, float]]] = {name: {} for name in REFERENCES}
    for task in tasks:
        test = load_samples(samples_dir / "val" / f"{task.scenario}.parquet").tensors
        for name in REFERENCES:
            results[name][task.short] = evaluate_reference(name, test)
    train_samples = {}
    for task in tasks:
        path = samples_dir / "train" / f"{task.scenario}.parquet"
        try:
            train_samples[task.short] = pq.ParquetFile(path).metadata.num_rows
        except (OSError, pa.ArrowInvalid) as exc:
            raise InputError(f"{path}: cannot read the training samples' row count ({str(exc)[:80]})") from None
    write_json(out, {"tasks": [t.short for t in tasks], "train_samples": train_samples, "predictors": results})
    table = Table(title="reference predictors: FDE (m) / MR (%) per task")
    table.add_column("predictor")
    for task in tasks:
        table.add_column(task.short, justify="right")
    for name, per_task in results.items():
        table.add_row(name, *(f"{r['fde']:.2f} / {100 * r['mr']:.0f}" for r in per_task.values()))
    Console().print(table)


if __name__ == "__main__":
    typer.run(main)
