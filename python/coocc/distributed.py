"""Devices and process groups: the same command runs alone or under ``torchrun`` (NCCL on
GPU, gloo on CPU). Rank 0 logs and writes checkpoints.

A leaf module (numpy and torch only), so that evaluation and training both use it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

DEVICES = ("auto", "cpu", "cuda")


class DeviceError(ValueError):
    """A ``device`` argument that cannot be honoured (unknown, or CUDA absent)."""


def resolve_device(device: str) -> torch.device:
    """``auto`` → CUDA when available, else the CPU; ``cpu``; ``cuda`` (an error without
    CUDA, never a silent fall-back to the CPU)."""
    if device not in DEVICES:
        raise DeviceError(f"argument 'device': choose one of {DEVICES}, got {device!r}")
    if device == "cpu":
        return torch.device("cpu")
    if torch.cuda.is_available():
        return torch.device("cuda")
    if device == "cuda":
        raise DeviceError("argument 'device': cuda requested but CUDA is not available")
    return torch.device("cpu")


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup(device: str = "auto") -> DistInfo:
    """Reads torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK) and joins the group;
    without it, a single process. ``device``: auto | cpu | cuda (:func:`resolve_device`);
    on CUDA each process takes the GPU of its local rank."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device)
    use_cuda = dev.type == "cuda"
    if use_cuda:
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return DistInfo(rank, world, local, dev)


def teardown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def all_sum(array: np.ndarray, info: DistInfo) -> np.ndarray:
    """Element-wise sum across ranks (confusion matrices, loss sums); identity alone."""
    if not info.distributed:
        return array
    t = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64)).to(info.device)
    dist.all_reduce(t)
    return t.cpu().numpy().astype(array.dtype)


def any_rank(flag: bool, info: DistInfo) -> bool:
    """True on every rank when any rank says True (a stop request reaches all ranks)."""
    if not info.distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=info.device)
    dist.all_reduce(t)
    return bool(t.item() > 0)
