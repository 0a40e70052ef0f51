"""One progress helper for every long command: a rich bar on stderr, so stdout keeps only what was written."""

from __future__ import annotations

import contextlib


def progress_bar(enabled: bool = True):
    """A rich progress bar on stderr (description, bar, n/m, elapsed, ETA); off when disabled or not a terminal."""
    if not enabled:
        return contextlib.nullcontext(None)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = Console(stderr=True)  # stdout keeps only what was written
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("ETA"), TimeRemainingColumn(), console=console, transient=True,
                    disable=not console.is_terminal)


def advance(bar, task) -> None:
    """Advance ``task`` by one step when a bar is shown (``bar`` is None when disabled)."""
    if bar is not None:
        bar.advance(task)
