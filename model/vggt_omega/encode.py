"""Batched encoding of many timesteps (B = timesteps, S = views) for the token cache."""

from __future__ import annotations

import contextlib

import torch
from torch import Tensor

from model.vggt_omega.aggregator import Aggregator


def encode_timesteps(
    model: Aggregator,
    images: Tensor,
    layer: int,
    target_view: int,
    autocast_dtype: torch.dtype | None = None,
) -> tuple[Tensor, Tensor]:
    """Jointly aggregate the S views of each of B timesteps and keep one view at one layer.

    images: [B, S, 3, H, W] in [0, 1]. `autocast_dtype` (e.g. torch.bfloat16) runs the aggregator under
    `torch.autocast` on the images' device type; None runs in the model's own dtype.
    Returns (patch_tokens [B, P, 2D], register_tokens [B, 17, 2D]) of view `target_view`, where the 17
    tokens are camera (index 0) + 16 registers, as contiguous tensors in the compute dtype.
    """
    if images.ndim != 5:
        raise ValueError(f"expected images [B, S, 3, H, W], got shape {tuple(images.shape)}")
    num_views = images.shape[1]
    if not 0 <= target_view < num_views:
        raise ValueError(f"target_view={target_view} is outside the {num_views} views")
    if not 0 <= layer < model.config.depth:
        raise ValueError(f"layer={layer} is outside [0, {model.config.depth})")
    precision = (
        torch.autocast(device_type=images.device.type, dtype=autocast_dtype)
        if autocast_dtype is not None
        else contextlib.nullcontext()
    )
    with torch.inference_mode(), precision:
        tokens = model(images, layers=[layer])[layer]  # [B, S, 17+P, 2D]
    if tokens is None:
        raise RuntimeError(f"aggregator returned no output for requested layer {layer}")
    view = tokens[:, target_view]  # [B, 17+P, 2D]
    start = model.patch_token_start
    return view[:, start:].contiguous(), view[:, :start].contiguous()  # [B, P, 2D], [B, 17, 2D]
