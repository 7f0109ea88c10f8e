"""Training under torchrun: the process group, and rank 0's decisions on every rank."""

from __future__ import annotations

import os

import torch

from hybridmech.core.lifetime import exit_with_parent


def start() -> tuple[int, int]:
    """(rank, world size) under torchrun; starts the process group (gloo on CPU, NCCL on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not torch.distributed.is_initialized():
        exit_with_parent()  # a SIGKILLed torchrun does not take its ranks along: they would train on and write checkpoints
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return torch.distributed.get_rank(), world


def agree(flag: bool, world: int, device: torch.device | str = "cpu") -> bool:
    """Rank 0's decision on every rank (time budgets differ by a few ms between processes). The
    tensor lives on the training device: NCCL broadcasts CUDA tensors only."""
    if world <= 1:
        return bool(flag)
    value = torch.tensor([1.0 if flag else 0.0], device=device)
    torch.distributed.broadcast(value, 0)
    return bool(value.item())
