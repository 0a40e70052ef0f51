"""Stopping a training loop cleanly on Ctrl-C or SIGTERM.

The first signal only raises a flag: the step in flight finishes, the loop writes its checkpoint at that step
boundary and raises :class:`gdna_cli.errors.TrainingStopped`, so ``--resume`` continues bit-exactly (a signal
in the middle of an optimiser step would leave half-updated weights). A second Ctrl-C interrupts at once.
In a distributed run every rank stops at the same step: the flags are combined by an all-reduce each step.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from pathlib import Path

import torch

from gdna_cli.errors import TrainingStopped
from gdna_cli.train.ddp import Distributed


class StopFlag:
    """Whether a stop was requested (see :func:`stop_on_signals`), and whether the loop stopped for it."""

    def __init__(self) -> None:
        self.requested = False
        self.stopped = False

    def agreed(self, dist: Distributed) -> bool:
        """The flag, the same on every rank of ``dist`` (any rank's request stops them all)."""
        if dist.world <= 1:
            return self.requested
        # nccl reduces only CUDA tensors, gloo CPU ones
        nccl = torch.distributed.get_backend() == "nccl"
        device = torch.device("cuda", torch.cuda.current_device()) if nccl else torch.device("cpu")
        flag = torch.tensor([1.0 if self.requested else 0.0], device=device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        return bool(flag.item() > 0)

    def another_step(self, step: int, total: int, dist: Distributed) -> bool:
        """Whether the loop runs step ``step + 1``: steps are left and no rank was asked to stop (then ``stopped``)."""
        self.stopped = step < total and self.agreed(dist)
        return step < total and not self.stopped

    def raise_if_stopped(self, step: int, total: int, checkpoint: Path) -> None:
        """:class:`TrainingStopped` when the loop stopped on a signal (after its checkpoint was written)."""
        if self.stopped:
            raise TrainingStopped(step, total, checkpoint)


@contextlib.contextmanager
def stop_on_signals():
    """Yield a :class:`StopFlag` raised by the first SIGINT or SIGTERM while the block runs; the handlers before it
    come back afterwards. Outside the main thread (where Python cannot install handlers) the flag never rises."""
    flag = StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def request(signum, frame):
        if flag.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        flag.requested = True

    previous = {sig: signal.signal(sig, request) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
