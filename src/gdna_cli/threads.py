"""Work split over Python threads, each running torch operators on one intra-op thread.

On a loaded machine (the 2-core development box shared by several processes) torch's OpenMP
teams are slow: every operator ends at a barrier, and a team member that the scheduler has taken
off its core keeps the others spinning. Measured there (load 8 on 2 cores): 400 small GEMMs took
0.95 s on one thread, 16.6 s on an OpenMP team of two (libgomp's default wait policy) and 0.3 to
1.1 s on two Python threads that each ran single-threaded operators (torch releases the GIL).
So the kernels that run many small operators (reposing) split their work into contiguous ranges
and give each range to a Python thread instead.

Threads change torch's process-wide intra-op setting while they run; :func:`run_ranges`
restores it before it returns.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor


def worker_count(requested: int | None = None) -> int:
    """The number of workers: ``requested``, or torch's intra-op thread count (the caller's setting)."""
    import torch

    return max(1, int(requested) if requested else torch.get_num_threads())


def split_ranges(total: int, parts: int, multiple: int = 1) -> list[tuple[int, int]]:
    """[0, total) as at most ``parts`` contiguous (start, stop) ranges of near-equal length, every start a multiple
    of ``multiple`` (so that tiles of that many items never straddle two ranges). Empty for total 0."""
    units = -(-total // multiple)
    parts = max(1, min(parts, units))
    bounds = [min(total, (units * i // parts) * multiple) for i in range(parts + 1)]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def run_ranges(fn: Callable[[int, int], None], total: int, workers: int, multiple: int = 1) -> None:
    """Call fn(start, stop) over :func:`split_ranges` of [0, total), one Python thread per range, every torch operator
    on one intra-op thread (one range too: it runs in the calling thread), in the caller's grad and inference modes.
    Exceptions propagate."""
    import torch

    ranges = split_ranges(total, workers, multiple)
    previous = torch.get_num_threads()
    # Autograd's grad and inference modes are per thread, and a new thread starts with gradients on: the workers
    # take the caller's (without this, fn under the caller's no_grad would record graphs in every worker).
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()

    def task(span: tuple[int, int]) -> None:
        torch.set_num_threads(1)  # this thread's OpenMP and MKL settings (and torch's process-wide count)
        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            fn(*span)

    try:
        if len(ranges) == 1:  # one range: the calling thread, on one intra-op thread all the same
            task(ranges[0])
        elif ranges:
            with ThreadPoolExecutor(len(ranges)) as pool:
                for _ in pool.map(task, ranges):
                    pass
    finally:
        torch.set_num_threads(previous)


def run_chunks(fn: Callable[[int, int], None], total: int, chunk: int, workers: int) -> None:
    """Call fn(start, stop) on every chunk [k chunk, (k + 1) chunk) of [0, total), the chunks spread over
    :func:`run_ranges`' threads. The chunks do not depend on the worker count, so neither do the results."""

    def span(start: int, stop: int) -> None:
        for s in range(start, stop, chunk):
            fn(s, min(s + chunk, stop))

    run_ranges(span, total, workers, multiple=chunk)


def paired_chunk(total: int, chunk: int, smallest: int) -> int:
    """A chunk size for :func:`run_chunks` that splits ``total`` items into an even number of near-equal chunks of at
    most ``chunk`` items (two threads then get equal work: 4097 items as 2 x 2049, not 4096 + 1), into two from
    2 x ``smallest`` items up, and into one below. It depends on ``total`` alone, so results stay independent of
    the worker count."""
    if total < 2 * smallest:
        return max(total, 1)
    pieces = -(-total // chunk)
    pieces += pieces % 2
    return -(-total // pieces)
