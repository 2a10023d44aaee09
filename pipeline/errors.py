"""Turning the project's input errors into one clear line on stderr instead of a traceback."""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console

F = TypeVar("F", bound=Callable[..., Any])

stderr = Console(stderr=True)


class InputError(ValueError):
    """Bad input the user can fix: the message names the file, row or key and what was expected."""


def clean_errors(func: F) -> F:
    """Decorator for stage mains: a ValueError/FileNotFoundError becomes 'error: ...' and exit code 1."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except (ValueError, FileNotFoundError, KeyError) as exc:
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
            stderr.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]
