"""One progress helper for every long command: a rich bar on stderr, so stdout keeps only what was written.

When stderr is not a terminal (a log file, ``nohup``, CI), a bar cannot be drawn; a task that runs for long then
reports as plain lines instead, at most one every :data:`LINE_INTERVAL_S` seconds, and once when it ends. A task
that ends sooner prints nothing.
"""

from __future__ import annotations

import contextlib
import itertools
import sys
import time

LINE_INTERVAL_S = 30.0  # ours: a line every half minute keeps a log of a 3-hour run under 400 lines per task


def progress_bar(enabled: bool = True, *, transient: bool = True, info: bool = False):
    """A rich progress bar on stderr (description, bar, n/m, elapsed, ETA); plain lines when stderr is no terminal.

    transient: the bar disappears when done (False: its last state stays on screen).
    info: a text column after n/m showing each task's ``info`` field (``add_task(..., info="")``,
    then ``update(task, info=...)``).
    Returns a ``rich.progress.Progress`` or a :class:`LineProgress` (both context managers), or a null context
    giving None when disabled; step it with :func:`advance`.
    """
    if not enabled:
        return contextlib.nullcontext(None)
    from rich.console import Console

    console = Console(stderr=True)  # stdout keeps only what was written
    if not console.is_terminal:
        return LineProgress(sys.stderr)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    extra = (TextColumn("{task.fields[info]}"),) if info else ()
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), *extra,
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console,
                    transient=transient)


def advance(bar, task) -> None:
    """Advance ``task`` by one step when a bar is shown (``bar`` is None when disabled)."""
    if bar is not None:
        bar.advance(task)


class _Task:
    def __init__(self, description: str, total: float | None, completed: float, info: str, now: float):
        self.description, self.total, self.completed, self.info = description, total, completed, info
        self.started, self.start_completed, self.last_line, self.lines = now, completed, now, 0


class LineProgress:
    """The part of ``rich.progress.Progress``'s interface the commands use, reporting as lines on ``stream``:
    "train: 120/6000 (2.0 %) loss 0.41, 3:12 elapsed, ETA 2:37:10"."""

    def __init__(self, stream, interval: float = LINE_INTERVAL_S, clock=time.monotonic):
        self.stream, self.interval, self.clock = stream, interval, clock
        self.tasks: dict[int, _Task] = {}
        self._ids = itertools.count()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        pass

    def stop(self) -> None:
        for task_id in list(self.tasks):
            self.remove_task(task_id)

    def add_task(self, description: str, total: float | None = None, completed: float = 0, info: str = "",
                 **fields) -> int:
        task_id = next(self._ids)
        self.tasks[task_id] = _Task(description, total, completed, info, self.clock())
        return task_id

    def update(self, task_id: int, *, completed: float | None = None, advance: float | None = None,
               total: float | None = None, info: str | None = None, **fields) -> None:
        task = self.tasks[task_id]
        if total is not None:
            task.total = total
        if completed is not None:
            task.completed = completed
        if advance is not None:
            task.completed += advance
        if info is not None:
            task.info = info
        now = self.clock()
        if now - task.last_line >= self.interval:
            self._line(task, now)

    def advance(self, task_id: int, advance: float = 1) -> None:
        self.update(task_id, advance=advance)

    def remove_task(self, task_id: int) -> None:
        task = self.tasks.pop(task_id)
        if task.lines:  # a task that reported while it ran reports its end too
            self._line(task, self.clock())

    def _line(self, task: _Task, now: float) -> None:
        elapsed = now - task.started
        parts = [f"{task.description}: {task.completed:g}"]
        if task.total:
            parts[0] += f"/{task.total:g} ({100 * task.completed / task.total:.1f} %)"
        if task.info:
            parts.append(task.info)
        parts[-1] += ","
        parts.append(f"{_clock(elapsed)} elapsed")
        done = task.completed - task.start_completed
        if task.total and 0 < done and task.completed < task.total:
            parts[-1] += f", ETA {_clock(elapsed / done * (task.total - task.completed))}"
        self.stream.write(" ".join(parts) + "\n")
        self.stream.flush()
        task.last_line, task.lines = now, task.lines + 1


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"
