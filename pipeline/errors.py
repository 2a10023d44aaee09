"""Turning the project's input errors into one clear line on stderr instead of a traceback."""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

F = TypeVar("F", bound=Callable[..., Any])

stderr = Console(stderr=True)

#: Longest value quoted in an error message (characters; longer ones are cut, see :func:`clip`).
MAX_QUOTED = 40
#: Longest error message printed by :func:`clean_errors` (a last resort; messages quote clipped values).
MAX_MESSAGE = 2000


class InputError(ValueError):
    """Bad input the user can fix: the message names the file, row or key and what was expected."""


def clip(value: Any, limit: int = MAX_QUOTED) -> str:
    """``repr(value)`` cut to about ``limit`` characters (``'abc...' (1234 chars)``) for quoting in errors."""
    text = repr(value)
    if len(text) <= limit:
        return text
    size = f" ({len(value)} chars)" if isinstance(value, (str, bytes)) else ""
    return f"{text[:limit]}...{size}"


def cut(text: str, limit: int = MAX_QUOTED) -> str:
    """``text`` (unquoted) cut to ``limit`` characters, with a note of its length when cut."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} chars)"


def _message(exc: BaseException) -> str:
    if isinstance(exc, KeyError) and exc.args:
        return str(exc.args[0])
    if isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename is not None else ""
        return f"{where}{exc.strerror}"
    return str(exc)


def clean_errors(func: F) -> F:
    """Decorator for stage mains: a ValueError/OSError/KeyError becomes 'error: ...' and exit code 1."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except (ValueError, OSError, KeyError) as exc:
            msg = _message(exc)
            if len(msg) > MAX_MESSAGE:
                msg = msg[:MAX_MESSAGE] + f"... ({len(msg)} chars, cut)"
            stderr.print(f"[bold red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]
