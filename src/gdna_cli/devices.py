"""Which torch device a command runs on."""

from __future__ import annotations

import torch


def choose_device(name: str | None = None) -> torch.device:
    """The device named (``--device``: "cpu", "cuda", "cuda:1", ...), else CUDA when present, else the CPU."""
    return torch.device(name or ("cuda" if torch.cuda.is_available() else "cpu"))
