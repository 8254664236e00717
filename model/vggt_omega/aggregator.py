"""VGGT-Omega aggregator: DINOv3 patch tokens + camera/register tokens, alternating frame and inter-frame
attention, per-layer outputs `cat(frame_out, inter_frame_out)` of shape [B, S, 17+P, 2D].

Frame blocks attend within each frame (2-D RoPE on the patch tokens); inter-frame blocks attend over all
S*(17+P) tokens of a sample ("global", no RoPE) or, at the register-attention indices, over the S*17
camera+register tokens only while the patch tokens pass unchanged. Frame 0 has its own camera/register
tokens (index 0 of dim 1 of `camera_token` / `register_token`), frames 1..S-1 share index 1.

The forward does not enter any autocast context: callers choose precision (`torch.autocast(...)`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from model.vggt_omega.backbone import DinoV3Backbone
from model.vggt_omega.config import AggregatorConfig
from model.vggt_omega.layers import SelfAttentionBlock
from model.vggt_omega.rope import RopePositionEmbedding


class Aggregator(nn.Module):
    """State-dict compatible with the `aggregator.` part of the official VGGT-Omega checkpoint."""

    _image_mean: Tensor  # [1, 1, 3, 1, 1] non-persistent buffers (reset_constants)
    _image_std: Tensor

    def __init__(self, config: AggregatorConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else AggregatorConfig()
        self.config = config
        dim = config.embed_dim
        self.patch_embed = DinoV3Backbone(config.backbone)
        self.rope_embed = RopePositionEmbedding(
            dim // config.num_heads, config.rope_base, config.rope_normalize_coords
        )

        def make_block() -> SelfAttentionBlock:
            return SelfAttentionBlock(
                dim,
                config.num_heads,
                config.mlp_ratio,
                layer_norm_eps=config.layer_norm_eps,
                layerscale_init=config.layerscale_init,
                qk_norm_eps=config.qk_norm_eps,
            )

        self.frame_blocks = nn.ModuleList(make_block() for _ in range(config.depth))
        self.inter_frame_blocks = nn.ModuleList(make_block() for _ in range(config.depth))
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, config.num_register_tokens, dim))
        self.patch_token_start = config.patch_token_start
        self.inter_frame_attention_types = config.inter_frame_attention_types
        self.reset_constants()

    def reset_constants(self) -> None:
        """(Re)create the non-persistent image mean/std buffers, e.g. after a meta-device `assign` load."""
        device = self.camera_token.device if self.camera_token.device.type != "meta" else None
        for name, values in (("_image_mean", self.config.image_mean), ("_image_std", self.config.image_std)):
            self.register_buffer(
                name,
                torch.tensor(values, dtype=torch.float32, device=device).view(1, 1, 3, 1, 1),
                persistent=False,
            )

    def forward(self, images: Tensor, layers: Sequence[int] | None = None) -> list[Tensor | None]:
        """images [B, S, 3, H, W] in [0, 1] (H, W multiples of the patch size).

        Returns a list of `depth` entries; entry i is [B, S, 17+P, 2D] for every i in `layers` (default: the
        configured cached layers) and None otherwise. Blocks after the last requested layer are skipped.
        """
        chosen = self._check_layers(layers)
        batch, num_frames, channels, height, width = images.shape
        if channels != 3:
            raise ValueError(f"expected images [B, S, 3, H, W], got shape {tuple(images.shape)}")
        if not images.is_floating_point():
            raise ValueError(f"expected float images in [0, 1], got dtype {images.dtype}")
        patch = self.config.patch_size
        grid_h, grid_w = height // patch, width // patch

        patch_tokens = self.patch_embed(self.normalize(images))  # [B*S, P, D]
        special = self.special_tokens(batch, num_frames).to(patch_tokens.dtype)  # [B*S, 17, D]
        tokens = torch.cat([special, patch_tokens], dim=1)  # [B*S, N, D], N = 17 + P
        _, num_tokens, dim = tokens.shape

        with torch.no_grad():
            rope = self.rope_embed(grid_h, grid_w)  # ([P, d], [P, d]) float32, no grad needed

        outputs: list[Tensor | None] = [None] * self.config.depth
        last = max(chosen) if chosen else -1
        for index in range(last + 1):
            tokens = tokens.view(batch * num_frames, num_tokens, dim)  # [B*S, N, D]
            tokens = self.frame_blocks[index](tokens, rope)  # [B*S, N, D]
            frame_out = tokens.view(batch, num_frames, num_tokens, dim)  # [B, S, N, D]
            tokens = self._inter_frame(index, frame_out)  # [B, S, N, D]
            if index in chosen:
                outputs[index] = torch.cat([frame_out, tokens], dim=-1)  # [B, S, N, 2D]
        return outputs

    def normalize(self, images: Tensor) -> Tensor:
        """[B, S, 3, H, W] in [0, 1] -> ImageNet-normalised [B*S, 3, H, W]."""
        batch, num_frames, channels, height, width = images.shape
        mean = self._image_mean.to(images.device, images.dtype)  # [1, 1, 3, 1, 1]
        std = self._image_std.to(images.device, images.dtype)  # [1, 1, 3, 1, 1]
        return ((images - mean) / std).reshape(batch * num_frames, channels, height, width)  # [B*S, 3, H, W]

    def special_tokens(self, batch: int, num_frames: int) -> Tensor:
        """Camera + register tokens per frame, frame 0 from index 0, others from index 1 -> [B*S, 17, D]."""
        special = torch.cat([self.camera_token, self.register_token], dim=2)  # [1, 2, 17, D]
        first = special[:, :1].expand(batch, 1, -1, -1)  # [B, 1, 17, D]
        others = special[:, 1:].expand(batch, num_frames - 1, -1, -1)  # [B, S-1, 17, D]
        return torch.cat([first, others], dim=1).flatten(0, 1)  # [B*S, 17, D]

    def _inter_frame(self, index: int, tokens: Tensor) -> Tensor:
        batch, num_frames, num_tokens, dim = tokens.shape
        block = self.inter_frame_blocks[index]
        if self.inter_frame_attention_types[index] == "global":
            flat = tokens.reshape(batch, num_frames * num_tokens, dim)  # [B, S*N, D]
            return block(flat, None).view(batch, num_frames, num_tokens, dim)  # [B, S, N, D]
        start = self.patch_token_start
        special = tokens[:, :, :start].reshape(batch, num_frames * start, dim)  # [B, S*17, D]
        special = block(special, None).view(batch, num_frames, start, dim)  # [B, S, 17, D]
        return torch.cat([special, tokens[:, :, start:]], dim=2)  # [B, S, N, D]

    def _check_layers(self, layers: Sequence[int] | None) -> set[int]:
        chosen = set(self.config.cached_layer_indices if layers is None else layers)
        bad = sorted(i for i in chosen if not 0 <= i < self.config.depth)
        if bad:
            raise ValueError(f"requested layers {bad} are outside [0, {self.config.depth})")
        return chosen
