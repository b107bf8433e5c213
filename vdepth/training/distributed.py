"""The device a run trains on and the process group ``torchrun`` describes (DistributedDataParallel).

Outside torchrun (``WORLD_SIZE`` unset or 1) there is one process of rank 0 and nothing to join.
"""
from __future__ import annotations

import os

import torch
import torch.distributed as dist

from ..config import ConfigError

__all__ = ["rank", "world_size", "barrier", "select_device", "init_distributed"]


def rank() -> int:
    """This process's rank (0 outside a process group)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def world_size() -> int:
    """The number of processes (1 outside a process group)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def barrier() -> None:
    """Wait for every process (nothing to wait for in a single process)."""
    if world_size() > 1:
        dist.barrier()


def select_device(name: str) -> torch.device:
    """``runtime.device``: "auto" (CUDA when available, one GPU per local rank, else CPU), "cpu" or "cuda"."""
    if name not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"runtime.device: expected 'auto', 'cpu' or 'cuda', got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("runtime.device: 'cuda' requested but torch.cuda.is_available() is False")
    use_cuda = name == "cuda" or (name == "auto" and torch.cuda.is_available())
    if use_cuda:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)) % torch.cuda.device_count())
    return torch.device("cpu")


def init_distributed(device: torch.device) -> bool:
    """Join the process group torchrun describes (env WORLD_SIZE > 1); True if this call created it."""
    if dist.is_initialized() or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return True
