"""Batched encoding of many timesteps (B = timesteps, S = views) for the token cache."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import torch
from torch import Tensor

from model.vggt_omega.aggregator import Aggregator


def encode_timesteps(
    model: Aggregator,
    images: Tensor,
    layer: int | Sequence[int],
    target_view: int,
    autocast_dtype: torch.dtype | None = None,
) -> tuple[Tensor, Tensor]:
    """Jointly aggregate the S views of each of B timesteps and keep one view at one layer (or several).

    images: [B, S, 3, H, W] in [0, 1]. `autocast_dtype` (e.g. torch.bfloat16) runs the aggregator under
    `torch.autocast` on the images' device type; None runs in the model's own dtype.
    Returns (patch_tokens [B, P, 2D], register_tokens [B, 17, 2D]) of view `target_view`, where the 17
    tokens are camera (index 0) + 16 registers, as contiguous tensors in the compute dtype. With a sequence of
    n layers (one forward pass) the layers are stacked layer-major on the token axis: [B, n P, 2D] and
    [B, n 17, 2D].
    """
    if images.ndim != 5:
        raise ValueError(f"expected images [B, S, 3, H, W], got shape {tuple(images.shape)}")
    num_views = images.shape[1]
    if not 0 <= target_view < num_views:
        raise ValueError(f"target_view={target_view} is outside the {num_views} views")
    layers = [layer] if isinstance(layer, int) else list(layer)
    bad = [i for i in layers if not 0 <= i < model.config.depth]
    if bad or not layers or len(set(layers)) != len(layers):
        raise ValueError(f"layers {layers} must be distinct and inside [0, {model.config.depth})")
    precision = (
        torch.autocast(device_type=images.device.type, dtype=autocast_dtype)
        if autocast_dtype is not None
        else contextlib.nullcontext()
    )
    with torch.inference_mode(), precision:
        out = model(images, layers=layers)
    start = model.patch_token_start
    patches, registers = [], []
    for i in layers:
        tokens = out[i]  # [B, S, 17+P, 2D]
        if tokens is None:
            raise RuntimeError(f"aggregator returned no output for requested layer {i}")
        view = tokens[:, target_view]  # [B, 17+P, 2D]
        patches.append(view[:, start:])
        registers.append(view[:, :start])
    # [B, n P, 2D], [B, n 17, 2D]
    return torch.cat(patches, 1).contiguous(), torch.cat(registers, 1).contiguous()
