"""Logging and progress, always on stderr (stdout carries data only); message helpers (plural, name lists)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

console = Console(stderr=True, highlight=False, soft_wrap=True)
_verbosity = 1  # 0 quiet, 1 normal, 2 verbose


def set_verbosity(level: int) -> None:
    global _verbosity
    _verbosity = level


def verbosity() -> int:
    """The current level (a Ray task gets the driver's, see ``distributed``)."""
    return _verbosity


def info(msg: str) -> None:
    if _verbosity >= 1:
        console.print(msg)


def debug(msg: str) -> None:
    if _verbosity >= 2:
        console.print(f"[dim]{msg}[/dim]")


def warn(msg: str) -> None:
    console.print(f"[yellow]warning:[/yellow] {msg}")


@contextlib.contextmanager
def progress() -> Iterator[Progress]:
    """A rich progress display on stderr (disabled when quiet)."""
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=_verbosity < 1 or not console.is_terminal,
        transient=False,
    ) as p:
        yield p


def plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def name_list(names: Sequence[str], limit: int = 8) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")
