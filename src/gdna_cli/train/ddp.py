"""Distributed data parallel: the process group under ``torchrun``, rank 0 first, the DDP wrapper.

A plain run is a world of one and needs none of it. Under ``torchrun`` (WORLD_SIZE > 1) the same
command joins a process group (gloo on CPU, nccl on GPU); only rank 0 prepares caches, logs and
writes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os

import torch


@dataclasses.dataclass
class Distributed:
    """This process's rank in a world of ``world`` processes (0 of 1 without torchrun)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: torch.device) -> Distributed:
    """Join the process group when started by torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Distributed(dist.get_rank(), dist.get_world_size())


@contextlib.contextmanager
def main_first(dist: Distributed):
    """Run the block on rank 0 first, then on the other ranks (which wait for it at a barrier)."""
    if dist.world > 1 and not dist.main:
        torch.distributed.barrier()  # rank 0 prepares first
    yield
    if dist.world > 1 and dist.main:
        torch.distributed.barrier()


def wrap_module(module: torch.nn.Module, dist: Distributed) -> torch.nn.Module:
    """The module itself in a world of one, else DistributedDataParallel over it.

    Parameters a step leaves unused (stage one's z_detail) are allowed.
    """
    if dist.world <= 1:
        return module
    return torch.nn.parallel.DistributedDataParallel(module, find_unused_parameters=True)
