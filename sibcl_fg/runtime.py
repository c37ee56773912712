"""Where a command runs: the device and, under ``torchrun``, the process group.

:func:`setup_distributed` joins the torchrun process group when ``WORLD_SIZE > 1`` (``env://``;
nccl on CUDA, gloo on CPU) and returns a :class:`DistContext` (rank, world size, device);
without torchrun it is a single-process context. :func:`resolve_device` turns a config's
``device`` string (``auto``, ``cpu``, ``cuda``, ``cuda:N``, ``mps``) into a ``torch.device``;
:func:`check_device` refuses any other string where a config is loaded.
``evaluate``, ``train`` and ``smooth`` share them. :func:`available_cores` counts the cores
this process may run on and :func:`torch_threads` sets torch's threads for a block.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch

from sibcl_fg.errors import ConfigError

DEVICES = ("auto", "cpu", "cuda", "cuda:N", "mps")
"""The accepted ``device`` strings (N: a CUDA device index)."""
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?|mps")


@dataclass
class DistContext:
    """Rank, world size and device of this process (``world_size == 1`` without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False  # this context initialised the process group (and destroys it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.distributed:
            torch.distributed.barrier()

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` (in rank order) on every rank; ``[obj]`` when not distributed."""
        if not self.distributed:
            return [obj]
        out: list[Any] = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
            self.owns_group = False


def check_device(device: str, key: str = "device") -> None:
    """Raise ``ConfigError`` naming ``key`` unless ``device`` is one of :data:`DEVICES` (torch
    would only say so with a RuntimeError listing its two dozen backends)."""
    if not isinstance(device, str) or not _DEVICE.fullmatch(device):
        raise ConfigError(f"{key}: expected one of {', '.join(DEVICES)}, got {device!r}")


def resolve_device(device: str = "auto", local_rank: int = 0) -> torch.device:
    """``"auto"``: ``cuda:<local_rank>`` when CUDA is available, else CPU; else ``device``
    (checked by :func:`check_device`)."""
    check_device(device)
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
        return torch.device("cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
    return dev


def setup_distributed(device: str = "auto") -> DistContext:
    """Join the torchrun process group when ``WORLD_SIZE > 1`` (``env://``; nccl on CUDA, gloo
    on CPU); otherwise a single-process context. Call ``.close()`` at the end."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    dev = resolve_device(device, local)
    if world <= 1:
        return DistContext(0, 1, 0, dev, False)
    import torch.distributed as dist

    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    owns = False
    if not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend, init_method="env://")
        owns = True
    return DistContext(dist.get_rank(), dist.get_world_size(), local, dev, owns)


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1  # pragma: no cover (not Linux)


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` inside the block, the caller's restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


__all__ = [
    "DEVICES",
    "DistContext",
    "available_cores",
    "check_device",
    "resolve_device",
    "setup_distributed",
    "torch_threads",
]
