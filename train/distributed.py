"""Process group from the environment (torchrun) and the parallel wrapping of a single-device model.

`parallelize` applies, in this fixed order (as torchtitan does): activation checkpointing -> torch.compile
per block (every block, or the world model's / the action head's) -> FSDP2 `fully_shard` per block then the
root (or DDP). Blocks are the children of every `nn.ModuleList` named `*blocks` or `*layers` (Qwen3-VL decoder
+ ViT, world model, action head; model.compile.block_lists).
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from common.contract import DTYPES
from model.compile import block_lists, compile_blocks
from train.recipes import ParallelConfig

TORCH_DTYPES = {name: getattr(torch, name) for name in DTYPES}  # the names are torch attribute names


@dataclass
class DistInfo:
    """Where this process sits in the job."""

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


def init_distributed(device: str = "auto", timeout_s: int = 1800) -> DistInfo:
    """Read RANK / WORLD_SIZE / LOCAL_RANK (torchrun); nccl on GPU, gloo on CPU. One process = no group."""
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if use_cuda and not torch.cuda.is_available():
        raise RuntimeError("device=cuda but torch.cuda.is_available() is False")
    dev = torch.device(f"cuda:{local_rank}") if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if use_cuda else "gloo"
        dist.init_process_group(
            backend, timeout=datetime.timedelta(seconds=timeout_s), device_id=dev if use_cuda else None
        )
    return DistInfo(rank, world, local_rank, dev)


def apply_activation_checkpointing(model: nn.Module) -> int:
    """Wrap every block in a non-reentrant checkpoint wrapper (state-dict names are unchanged)."""
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import checkpoint_wrapper

    count = 0
    for _, blocks in block_lists(model):
        for i, block in enumerate(blocks):
            blocks[i] = checkpoint_wrapper(block)
            count += 1
    return count


def apply_compile(model: nn.Module, cfg: ParallelConfig) -> int:
    """torch.compile in place every block (`parallel.compile`), or the world model's and/or the action head's
    (`parallel.compile_world_model` / `compile_action_head`); returns the number of compiled blocks."""
    if cfg.compile:
        return compile_blocks(model, cfg.compile_backend)
    under = tuple(
        name
        for name, on in (("world_model", cfg.compile_world_model), ("action_head", cfg.compile_action_head))
        if on
    )
    return compile_blocks(model, cfg.compile_backend, under) if under else 0


def apply_fsdp(model: nn.Module, cfg: ParallelConfig, device: torch.device) -> nn.Module:
    """FSDP2: fully_shard each block, then the root (which holds the remaining parameters)."""
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    mesh = dist.device_mesh.init_device_mesh(device.type, (dist.get_world_size(),))
    mp = MixedPrecisionPolicy(
        param_dtype=TORCH_DTYPES[cfg.param_dtype], reduce_dtype=TORCH_DTYPES[cfg.reduce_dtype]
    )
    for _, blocks in block_lists(model):
        for block in blocks:
            fully_shard(block, mesh=mesh, mp_policy=mp)
    fully_shard(model, mesh=mesh, mp_policy=mp)
    return model


def parallelize(model: nn.Module, cfg: ParallelConfig, info: DistInfo) -> nn.Module:
    """Wrap the model for training; returns the module to call (DDP wrapper, or the FSDP2-sharded model)."""
    model.to(info.device)
    if cfg.activation_checkpointing:
        apply_activation_checkpointing(model)
    apply_compile(model, cfg)
    if not info.distributed:
        return model
    if cfg.mode == "fsdp":
        return apply_fsdp(model, cfg, info.device)
    from torch.nn.parallel import DistributedDataParallel

    ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=cfg.find_unused_parameters)


def unwrap(model: nn.Module) -> nn.Module:
    """The underlying module (DDP keeps it in `.module`; FSDP2 modifies the module in place)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def all_reduce(values: list[float], op: str, device: torch.device) -> list[float]:
    """Reduce a few floats over ranks ("sum" or "max") in one collective; identity in one process."""
    if not (dist.is_available() and dist.is_initialized()):
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=device)  # [N]
    dist.all_reduce(t, op=dist.ReduceOp.SUM if op == "sum" else dist.ReduceOp.MAX)
    return t.tolist()


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
