"""One progress helper for every long command: a rich bar on stderr, so stdout keeps only what was written."""

from __future__ import annotations

import contextlib


def progress_bar(enabled: bool = True, *, transient: bool = True, info: bool = False):
    """A rich progress bar on stderr (description, bar, n/m, elapsed, ETA); off when disabled or not a terminal.

    transient: the bar disappears when done (False: its last state stays on screen).
    info: a text column after n/m showing each task's ``info`` field (``add_task(..., info="")``,
    then ``update(task, info=...)``).
    Returns a ``rich.progress.Progress`` (a context manager), or a null context giving None when
    disabled; step it with :func:`advance`.
    """
    if not enabled:
        return contextlib.nullcontext(None)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = Console(stderr=True)  # stdout keeps only what was written
    extra = (TextColumn("{task.fields[info]}"),) if info else ()
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), *extra,
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console,
                    transient=transient, disable=not console.is_terminal)


def advance(bar, task) -> None:
    """Advance ``task`` by one step when a bar is shown (``bar`` is None when disabled)."""
    if bar is not None:
        bar.advance(task)
