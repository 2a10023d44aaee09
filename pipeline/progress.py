"""The progress bar of the pipeline's long stages: description, bar, done/total, elapsed time."""
from __future__ import annotations

from typing import Any

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)


def progress_bar(**kwargs: Any) -> Progress:
    """A :class:`rich.progress.Progress` with the pipeline's columns; ``kwargs`` go to it (console, transient, disable)."""
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), **kwargs)
