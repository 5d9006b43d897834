"""DistributedDataParallel under ``torchrun`` without changing the training code.

    torchrun --nproc_per_node=2 -m t3dp train behavior --dataset D --out O

``torchrun`` sets WORLD_SIZE/RANK/LOCAL_RANK; :func:`setup` then initialises the process group (gloo on CPU,
nccl on CUDA), every rank draws different batches (its seed is offset by the rank), gradients are averaged by
DDP, and only rank 0 writes checkpoints and logs. Without torchrun it is a no-op (world size 1).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """DDP-wrap ``model`` when distributed (returns it unchanged otherwise)."""
        if not self.enabled:
            return model
        from torch.nn.parallel import DistributedDataParallel

        device_ids = [self.local_rank] if next(model.parameters()).is_cuda else None
        return DistributedDataParallel(model, device_ids=device_ids)

    def mean(self, value: float) -> float:
        """Average a scalar over ranks."""
        if not self.enabled:
            return value
        t = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(t)
        return float(t.item()) / self.world_size

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def setup(device: str = "cpu") -> DistContext:
    """Initialise the process group when launched by torchrun; idempotent."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") and torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
    return DistContext(world_size=world, rank=rank, local_rank=local)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def teardown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
