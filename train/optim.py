"""AdamW with per-module learning-rate groups, warm-up + cosine-to-floor schedule, gradient clipping."""

from __future__ import annotations

import math

import torch
from torch import nn

from train.recipes import OptimConfig

MODULE_PREFIXES = (("vlm", "vlm."), ("world_model", "world_model."), ("action_head", "action_head."))


def _clean(name: str) -> str:
    """Parameter name without wrapper prefixes (DDP `module.`, checkpoint/compile wrappers)."""
    for junk in ("_checkpoint_wrapped_module.", "_orig_mod."):
        name = name.replace(junk, "")
    return name.removeprefix("module.")


def param_groups(model: nn.Module, cfg: OptimConfig) -> list[dict]:
    """Groups per module (vlm / world_model / action_head / other) x (decay / no decay); empty groups dropped."""
    lrs = {
        "vlm": cfg.lr_vlm,
        "world_model": cfg.lr_world_model,
        "action_head": cfg.lr_action_head,
        "other": cfg.lr_other,
    }
    buckets: dict[tuple[str, bool], list[nn.Parameter]] = {}
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        name = _clean(name)
        module = next((m for m, prefix in MODULE_PREFIXES if name.startswith(prefix)), "other")
        decay = param.dim() >= 2 and not name.endswith(".bias")
        buckets.setdefault((module, decay), []).append(param)
    groups = []
    for (module, decay), params in sorted(buckets.items()):
        groups.append(
            {
                "params": params,
                "lr": lrs[module],
                "weight_decay": cfg.weight_decay if decay else 0.0,
                "name": f"{module}{'' if decay else '.no_decay'}",
            }
        )
    if not groups:
        raise ValueError("the model has no trainable parameters")
    return groups


def build_optimizer(model: nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    # fused: one elementwise kernel for plain tensors and FSDP2 DTensor shards alike (losses match across
    # modes), and the one AdamW implementation that takes `found_inf`, so `optimizer_step` can skip a step
    # on the device without the host reading a flag
    return torch.optim.AdamW(param_groups(model, cfg), betas=cfg.betas, eps=cfg.eps, fused=True)


def optimizer_step(optimizer: torch.optim.Optimizer, skip: torch.Tensor) -> None:
    """`optimizer.step()` unless `skip` (float32 0-d tensor, 1.0 = skip) is set, decided on the device: the fused
    AdamW kernel then leaves parameters, moments and step counts exactly as they were (GradScaler's
    `found_inf` protocol). No host sync; a non-fused optimizer refuses `found_inf` loudly."""
    optimizer.found_inf = skip  # type: ignore[attr-defined]  # read by Adam(W).step
    try:
        optimizer.step()
    finally:
        del optimizer.found_inf  # type: ignore[attr-defined]


def lr_factor(step: int, warmup: int, total: int, floor: float) -> float:
    """Multiplier of the peak LR at `step`: linear warm-up to 1, then cosine from 1 down to `floor`."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(total - warmup, 1)
    progress = min(max(step - warmup, 0) / span, 1.0)
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: OptimConfig, total_steps: int):
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, cfg.warmup_steps, total_steps, cfg.min_lr_ratio)
    )


def clip_grad_norm(model: nn.Module, max_norm: float) -> torch.Tensor:
    """Global gradient norm over all ranks (DTensor-aware for FSDP2); clips when max_norm > 0."""
    params = [p for p in model.parameters() if p.grad is not None]
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm if max_norm > 0 else float("inf"), foreach=False)
    if hasattr(norm, "full_tensor"):  # FSDP2: a DTensor of the sharded norm
        norm = norm.full_tensor()
    return norm
