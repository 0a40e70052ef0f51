"""Which torch device a command runs on."""

from __future__ import annotations

import torch

from gdna_cli.errors import GdnaError


def choose_device(name: str | None = None) -> torch.device:
    """The device named (``--device``: "cpu", "cuda", "cuda:1", ...), else CUDA when present, else the CPU.

    A name torch does not know, or a GPU this machine does not have, is a one-line :class:`GdnaError`.
    """
    if not name:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise GdnaError(f"--device {name}: not a device (cpu, cuda or cuda:N)") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise GdnaError(f"--device {name}: CUDA is not available on this machine (use --device cpu)")
        if device.index is not None and device.index >= count:
            raise GdnaError(f"--device {name}: this machine has {count} CUDA device(s)")
    elif device.type != "cpu":
        raise GdnaError(f"--device {name}: gdna-cli runs on cpu or cuda")
    return device
