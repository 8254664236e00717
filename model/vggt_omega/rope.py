"""DINOv3 axial 2-D rotary position embedding (no learnable weights, float32).

For a grid of H x W patches and head dim d: d/4 periods `base ** (2 i / (d/2))`; patch centre coordinates
`(arange(0.5, H), arange(0.5, W))` divided by max(H, W) ("max"), min(H, W) ("min") or by H and W separately
("separate"), mapped to [-1, 1]; angles `2 pi c / period` for the h coordinate then the w coordinate,
tiled twice to width d. Applied as `x cos + rotate_half(x) sin` to the last H*W tokens only.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

RopeSinCos = tuple[Tensor, Tensor]  # (sin, cos), each [H*W, head_dim] float32


class RopePositionEmbedding(nn.Module):
    """Produces (sin, cos) for an H x W patch grid; `periods` is a persistent buffer as in the checkpoint."""

    periods: Tensor  # [head_dim / 4] buffer

    def __init__(self, head_dim: int, base: float, normalize_coords: str) -> None:
        super().__init__()
        if head_dim % 4 != 0:
            raise ValueError(f"RoPE head_dim must be divisible by 4, got {head_dim}")
        self.head_dim = head_dim
        self.base = base
        self.normalize_coords = normalize_coords
        self.register_buffer("periods", torch.empty(head_dim // 4, dtype=torch.float32), persistent=True)
        self.reset_periods()

    def reset_periods(self) -> None:
        """Recompute the periods (checkpoints carry the same values)."""
        quarter = self.head_dim // 4
        exponents = (
            2 * torch.arange(quarter, dtype=torch.float32, device=self.periods.device) / (self.head_dim // 2)
        )
        with torch.no_grad():
            self.periods.copy_(self.base**exponents)  # [d/4]

    def forward(self, height: int, width: int) -> RopeSinCos:
        device = self.periods.device
        if self.normalize_coords == "max":
            denom_h = denom_w = max(height, width)
        elif self.normalize_coords == "min":
            denom_h = denom_w = min(height, width)
        else:  # "separate"
            denom_h, denom_w = height, width
        coords_h = torch.arange(0.5, height, dtype=torch.float32, device=device) / denom_h  # [H]
        coords_w = torch.arange(0.5, width, dtype=torch.float32, device=device) / denom_w  # [W]
        grid = torch.stack(torch.meshgrid(coords_h, coords_w, indexing="ij"), dim=-1)  # [H, W, 2]
        coords = 2.0 * grid.flatten(0, 1) - 1.0  # [HW, 2] in [-1, 1]
        angles = 2 * math.pi * coords[:, :, None] / self.periods.float()[None, None, :]  # [HW, 2, d/4]
        angles = angles.flatten(1, 2).tile(2)  # [HW, d]
        return torch.sin(angles), torch.cos(angles)


def rotate_half(x: Tensor) -> Tensor:
    """[x1, x2] -> [-x2, x1] over the two halves of the last dim."""
    first, second = x.chunk(2, dim=-1)  # each [..., d/2]
    return torch.cat([-second, first], dim=-1)  # [..., d]


def apply_rope(q: Tensor, k: Tensor, rope: RopeSinCos) -> tuple[Tensor, Tensor]:
    """Rotate the last H*W tokens of q and k ([B, heads, N, d]) in float32; prefix tokens stay unrotated."""
    sin, cos = rope  # [HW, d]
    num_tokens = q.shape[-2]
    prefix = num_tokens - sin.shape[-2]
    if prefix < 0:
        raise ValueError(
            f"RoPE grid has {sin.shape[-2]} positions but the sequence has only {num_tokens} tokens"
        )
    rotated = []
    for x in (q, k):
        x32 = x.to(sin.dtype)  # [B, h, N, d] float32
        body = x32[:, :, prefix:] * cos + rotate_half(x32[:, :, prefix:]) * sin  # [B, h, HW, d]
        rotated.append(torch.cat([x32[:, :, :prefix], body], dim=-2).to(x.dtype))  # [B, h, N, d]
    return rotated[0], rotated[1]
