"""Progress reporting: plain lines when stderr is no terminal (logs, nohup, CI)."""

import io

from gdna_cli.progress import LineProgress, progress_bar


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_a_long_task_reports_a_line_per_interval_and_its_end():
    out, clock = io.StringIO(), Clock()
    with LineProgress(out, interval=30, clock=clock) as bar:
        task = bar.add_task("train", total=100, completed=20, info="")
        for step in range(21, 101):
            clock.now += 1.0
            bar.update(task, completed=step, info=f"loss {1 / step:.3f}")
    lines = out.getvalue().splitlines()
    # at 30 s and 60 s, then the end (80 s); the rate counts from the resumed step 20: 1 step a second
    assert lines[0] == "train: 50/100 (50.0 %) loss 0.020, 0:30 elapsed, ETA 0:50"
    assert lines[1] == "train: 80/100 (80.0 %) loss 0.013, 1:00 elapsed, ETA 0:20"
    assert lines[2] == "train: 100/100 (100.0 %) loss 0.010, 1:20 elapsed"
    assert len(lines) == 3


def test_a_short_task_prints_nothing_and_advance_counts():
    out, clock = io.StringIO(), Clock()
    with LineProgress(out, interval=30, clock=clock) as bar:
        task = bar.add_task("sample", total=4)
        for _ in range(4):
            clock.now += 5
            bar.advance(task)
        assert bar.tasks[task].completed == 4
        other = bar.add_task("fit scans")  # no total: a count only
        clock.now += 40
        bar.advance(other)
    assert out.getvalue().splitlines() == ["fit scans: 1, 0:40 elapsed", "fit scans: 1, 0:40 elapsed"]


def test_progress_bar_is_lines_without_a_terminal_and_nothing_when_disabled(capsys):
    with progress_bar(True) as bar:
        assert isinstance(bar, LineProgress)  # pytest's captured stderr is no terminal
    with progress_bar(False) as bar:
        assert bar is None
