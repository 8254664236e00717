"""DINOv3 ViT patch embedder (`aggregator.patch_embed` in the checkpoint).

Tokens per image: [cls, storage x n, patches (row-major)]; no absolute position embedding, axial RoPE on the
patch tokens of every block, final LayerNorm; the aggregator consumes the normalised patch tokens.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.vggt_omega.config import BackboneConfig
from model.vggt_omega.layers import SelfAttentionBlock
from model.vggt_omega.rope import RopePositionEmbedding


class PatchEmbed(nn.Module):
    """Conv2d(3, D, kernel=stride=patch) -> [B, H/p * W/p, D] row-major (key prefix `patch_embed.proj`)."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: Tensor) -> Tensor:
        x = self.proj(images)  # [B, D, h, w]
        return x.flatten(2).transpose(1, 2)  # [B, h*w, D]


class DinoV3Backbone(nn.Module):
    """DINOv3 ViT (ViT-L/16 in the release: 24 blocks, 16 heads, 4 storage tokens, masked k-bias)."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        self.config = config
        dim = config.embed_dim
        self.patch_embed = PatchEmbed(config.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        if config.n_storage_tokens > 0:
            self.storage_tokens = nn.Parameter(torch.zeros(1, config.n_storage_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.rope_embed = RopePositionEmbedding(
            dim // config.num_heads, config.rope_base, config.rope_normalize_coords
        )
        self.blocks = nn.ModuleList(
            SelfAttentionBlock(
                dim,
                config.num_heads,
                config.ffn_ratio,
                layer_norm_eps=config.layer_norm_eps,
                layerscale_init=config.layerscale_init,
                qk_norm_eps=None,
            )
            for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=config.layer_norm_eps)

    def forward_features(self, images: Tensor) -> dict[str, Tensor]:
        """images: normalised [N, 3, H, W] -> {'x_prenorm': [N, 1+n+P, D], 'x_norm_patchtokens': [N, P, D]}."""
        num_images, _, height, width = images.shape
        patch = self.config.patch_size
        if height % patch or width % patch:
            raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {patch}")
        grid_h, grid_w = height // patch, width // patch
        patches = self.patch_embed(images)  # [N, P, D]
        cls = self.cls_token + 0 * self.mask_token  # [1, 1, D] (official: keeps mask_token in the graph)
        prefix = [cls.expand(num_images, -1, -1)]  # [N, 1, D]
        if self.config.n_storage_tokens > 0:
            prefix.append(self.storage_tokens.expand(num_images, -1, -1))  # [N, n, D]
        x = torch.cat([*prefix, patches], dim=1)  # [N, 1+n+P, D]
        rope = self.rope_embed(grid_h, grid_w)  # ([P, d], [P, d])
        for block in self.blocks:
            x = block(x, rope)  # [N, 1+n+P, D]
        x_norm = self.norm(x)  # [N, 1+n+P, D]
        return {"x_prenorm": x, "x_norm_patchtokens": x_norm[:, self.config.num_prefix_tokens :]}

    def forward(self, images: Tensor) -> Tensor:
        """images: normalised [N, 3, H, W] -> normalised patch tokens [N, P, D]."""
        return self.forward_features(images)["x_norm_patchtokens"]
