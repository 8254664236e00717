"""Transformer building blocks shared by the DINOv3 backbone and the aggregator.

Module and parameter names follow the official checkpoint (`attn.qkv.bias_mask`, `ls1.gamma`, `mlp.fc1`,
`attn.q_norm`, ...), so state dicts load strictly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.vggt_omega.rope import RopeSinCos, apply_rope


class LinearKMaskedBias(nn.Linear):
    """qkv projection whose bias is multiplied by the persistent `bias_mask` (1 on q, 0 on k, 1 on v)."""

    bias_mask: Tensor  # [3D] buffer

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__(in_features, out_features, bias=True)
        if out_features % 3 != 0:
            raise ValueError(f"LinearKMaskedBias needs out_features divisible by 3, got {out_features}")
        self.register_buffer("bias_mask", torch.empty(out_features), persistent=True)
        self.reset_bias_mask()

    def reset_bias_mask(self) -> None:
        """The DINOv3 pattern; checkpoints carry their own mask."""
        third = self.out_features // 3
        with torch.no_grad():
            self.bias_mask.fill_(1.0)
            self.bias_mask[third : 2 * third].fill_(0.0)

    def forward(self, x: Tensor) -> Tensor:
        masked_bias = self.bias * self.bias_mask.to(self.bias.dtype)  # [3D]
        return F.linear(x, self.weight, masked_bias)  # [..., 3D]


class LayerScale(nn.Module):
    """Per-channel residual scale `x * gamma`."""

    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.init_value = init_value
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma  # [..., D]


class Mlp(nn.Module):
    """fc1 -> exact (erf) GELU -> fc2."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))  # [..., D]


class SelfAttention(nn.Module):
    """Multi-head self-attention with masked k-bias, optional per-head Q/K LayerNorm and optional RoPE."""

    def __init__(self, dim: int, num_heads: int, qk_norm_eps: float | None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = LinearKMaskedBias(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm_eps is not None else None
        self.k_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm_eps is not None else None
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, rope: RopeSinCos | None = None) -> Tensor:
        batch, num_tokens, dim = x.shape
        qkv = self.qkv(x).reshape(batch, num_tokens, 3, self.num_heads, self.head_dim)  # [B, N, 3, h, d]
        q, k, v = (t.transpose(1, 2) for t in qkv.unbind(2))  # each [B, h, N, d]
        if self.q_norm is not None and self.k_norm is not None:
            q, k = self.q_norm(q), self.k_norm(k)  # [B, h, N, d]
        if rope is not None:
            q, k = apply_rope(q, k, rope)  # [B, h, N, d]
        out = F.scaled_dot_product_attention(q, k, v)  # [B, h, N, d]
        out = out.transpose(1, 2).reshape(batch, num_tokens, dim)  # [B, N, D]
        return self.proj(out)  # [B, N, D]


class SelfAttentionBlock(nn.Module):
    """Pre-norm block: x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x)))."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        layer_norm_eps: float,
        layerscale_init: float,
        qk_norm_eps: float | None,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.attn = SelfAttention(dim, num_heads, qk_norm_eps)
        self.ls1 = LayerScale(dim, layerscale_init)
        self.norm2 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, layerscale_init)

    def forward(self, x: Tensor, rope: RopeSinCos | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))  # [B, N, D]
        return x + self.ls2(self.mlp(self.norm2(x)))  # [B, N, D]
