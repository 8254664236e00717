"""VGGT-Omega camera head (9-d pose encoding), DPT-style dense head (depth + confidence) and the full model
`VGGTOmegaWithHeads` (aggregator + both heads).

Camera head: LayerNorm over the 17 camera+register tokens of the last aggregator layer; a trunk of
self-attention blocks over all S*17 tokens of a sample (no RoPE, no Q/K norm); LayerNorm of each frame's
camera token; Linear-GELU-Linear to [T (3), quaternion xyzw (4), fov_h, fov_w], fov = relu(raw) + 0.01.

Dense head (per frame): one shared LayerNorm over the patch tokens of 4 aggregator layers; per layer a 1x1
projection, the sin/cos uv position embedding (x + 0.1 E) and a resize by 4, 2, 1, 1/2; DPT fusion
(refinenet4 -> refinenet1, bilinear align_corners=True upsampling before each out_conv) to H/4 x W/4; the
position embedding again; 1x1 convs to (p/4)^2 channels and a pixel shuffle to H x W; depth = exp,
confidence = 1 + exp.

Module names follow the official checkpoint (`camera_head.*`, `dense_head.*`). The heads compute in float32
whatever the input dtype; `VGGTOmegaWithHeads` disables autocast around them, as the official model does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.vggt_omega.aggregator import Aggregator
from model.vggt_omega.config import AggregatorConfig, _check_positive, _expect, _section
from model.vggt_omega.geometry import POSE_ENCODING_DIM
from model.vggt_omega.layers import SelfAttentionBlock

FOV_FLOOR = 0.01  # fov = relu(raw) + FOV_FLOOR (radians)
POS_EMBED_OMEGA_0 = 100.0  # frequency base of the dense head's sin/cos uv embedding


@dataclass(frozen=True)
class CameraHeadConfig:
    """`camera_head.*`: token norm, self-attention trunk, camera-token norm, 2-layer MLP branch."""

    dim_in: int = 2048  # token width (2 * the aggregator's embed_dim)
    trunk_depth: int = 4  # self-attention blocks in the trunk (hard-coded 4 in the official code)
    num_heads: int = 16  # heads of every trunk block (hard-coded 16 in the official code)
    mlp_ratio: float = 4.0  # trunk MLP hidden width = int(dim_in * mlp_ratio)
    layer_norm_eps: float = 1e-5  # eps of every LayerNorm of the head
    layerscale_init: float = 1e-5  # LayerScale gamma init (overwritten by checkpoints)

    def __post_init__(self) -> None:
        _check_positive("camera_head", dim_in=self.dim_in, trunk_depth=self.trunk_depth)
        if self.num_heads <= 0 or self.dim_in % self.num_heads or self.dim_in % 2:
            raise ValueError(
                f"camera_head: dim_in={self.dim_in} must be even and divisible by num_heads={self.num_heads}"
            )

    @classmethod
    def full(cls) -> CameraHeadConfig:
        """The released VGGT-Omega-1B-512 camera head."""
        return cls()

    @classmethod
    def from_fixture_config(cls, config: dict[str, Any]) -> CameraHeadConfig:
        """From a heads fixture's `config.json` section `camera_head`; unsupported values raise ValueError."""
        head = _section(config, "camera_head")
        trunk = head.get("trunk", {})
        _expect(head, "camera_head", iterations=1)
        _expect(trunk, "camera_head.trunk", qkv_bias=True, proj_bias=True, ffn_bias=True, qk_norm=False)
        if trunk.get("rope") is not None or not trunk.get("mask_k_bias", {}).get("enabled", True):
            raise ValueError("camera_head.trunk: only rope=null and an enabled mask_k_bias are implemented")
        return cls(
            dim_in=int(head["dim_in"]),
            trunk_depth=int(trunk["depth"]),
            num_heads=int(trunk["num_heads"]),
            mlp_ratio=float(trunk.get("ffn_ratio", 4.0)),
        )


@dataclass(frozen=True)
class DenseHeadConfig:
    """`dense_head.*`: DPT-style depth + confidence head over 4 aggregator layers."""

    dim_in: int = 2048  # token width (2 * the aggregator's embed_dim)
    patch_size: int = 16  # the aggregator's patch size; the output is decoded from 1/4 scale
    features: int = 256  # channels of the fusion (scratch) path
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)  # channels after each 1x1 projection
    intermediate_layer_idx: tuple[int, int, int, int] = (4, 11, 17, 23)  # aggregator layers read, in order
    layer_norm_eps: float = 1e-5  # eps of the shared token LayerNorm
    pos_embed_ratio: float = 0.1  # x + ratio * uv sin/cos embedding
    frames_chunk_size: int | None = 8  # frames decoded at once (bounds memory; None = all)

    def __post_init__(self) -> None:
        _check_positive("dense_head", dim_in=self.dim_in, patch_size=self.patch_size, features=self.features)
        if self.patch_size % 4:
            raise ValueError(f"dense_head.patch_size={self.patch_size} must be divisible by 4")
        if len(self.out_channels) != 4 or len(self.intermediate_layer_idx) != 4:
            raise ValueError(
                f"dense_head needs 4 out_channels and 4 intermediate_layer_idx, got {self.out_channels} and "
                f"{self.intermediate_layer_idx}"
            )
        bad = [c for c in (*self.out_channels, self.features) if c <= 0 or c % 4]
        if bad:
            raise ValueError(f"dense_head channels must be positive multiples of 4 (uv embedding): {bad}")
        if self.frames_chunk_size is not None and self.frames_chunk_size <= 0:
            raise ValueError(
                f"dense_head.frames_chunk_size must be positive or None, got {self.frames_chunk_size}"
            )

    @property
    def shuffle_factor(self) -> int:
        """Pixel-shuffle factor from the 1/4-scale fused map to full resolution."""
        return self.patch_size // 4

    @classmethod
    def full(cls) -> DenseHeadConfig:
        """The released VGGT-Omega-1B-512 dense head."""
        return cls()

    @classmethod
    def from_fixture_config(cls, config: dict[str, Any]) -> DenseHeadConfig:
        """From a heads fixture's `config.json` section `dense_head`; unsupported values raise ValueError."""
        head = _section(config, "dense_head")
        interpolate = head.get("feature_fusion_block", {}).get("interpolate", {})
        _expect(
            interpolate, "dense_head.feature_fusion_block.interpolate", mode="bilinear", align_corners=True
        )
        patch_size = int(head["patch_size"])
        shuffle = head.get("prediction", {}).get("pixel_shuffle", {})
        _expect(shuffle, "dense_head.prediction.pixel_shuffle", factor=patch_size // 4)
        out_channels = tuple(int(c) for c in head["out_channels"])
        layer_idx = tuple(int(i) for i in head["intermediate_layer_idx"])
        if len(out_channels) != 4 or len(layer_idx) != 4:
            raise ValueError(
                f"dense_head: expected 4 out_channels / layers, got {out_channels} / {layer_idx}"
            )
        return cls(
            dim_in=int(head["dim_in"]),
            patch_size=patch_size,
            features=int(head["features"]),
            out_channels=(out_channels[0], out_channels[1], out_channels[2], out_channels[3]),
            intermediate_layer_idx=(layer_idx[0], layer_idx[1], layer_idx[2], layer_idx[3]),
            pos_embed_ratio=float(head.get("pos_embed", {}).get("ratio", 0.1)),
        )


@dataclass(frozen=True)
class VGGTOmegaConfig:
    """Aggregator + camera head + dense head (the official `VGGTOmega` without the text alignment head)."""

    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)  # the shared trunk
    camera_head: CameraHeadConfig = field(default_factory=CameraHeadConfig)  # pose encoding
    dense_head: DenseHeadConfig = field(default_factory=DenseHeadConfig)  # depth + confidence

    def __post_init__(self) -> None:
        width = 2 * self.aggregator.embed_dim
        if self.camera_head.dim_in != width or self.dense_head.dim_in != width:
            raise ValueError(
                f"camera_head.dim_in={self.camera_head.dim_in} and dense_head.dim_in="
                f"{self.dense_head.dim_in} must equal 2 * aggregator.embed_dim = {width}"
            )
        if self.dense_head.patch_size != self.aggregator.patch_size:
            raise ValueError(
                f"dense_head.patch_size={self.dense_head.patch_size} != aggregator.patch_size="
                f"{self.aggregator.patch_size}"
            )
        bad = [i for i in self.dense_head.intermediate_layer_idx if not 0 <= i < self.aggregator.depth]
        if bad:
            raise ValueError(f"dense_head.intermediate_layer_idx {bad} outside [0, {self.aggregator.depth})")

    @property
    def head_layers(self) -> tuple[int, ...]:
        """Aggregator layers the heads read: the dense head's 4 and the last (camera head)."""
        return tuple(sorted({*self.dense_head.intermediate_layer_idx, self.aggregator.depth - 1}))

    @classmethod
    def full(cls) -> VGGTOmegaConfig:
        """The released VGGT-Omega-1B-512 (camera trunk of 4 blocks, dense head on layers 4, 11, 17, 23)."""
        return cls()

    @classmethod
    def from_fixture_config(cls, config: dict[str, Any]) -> VGGTOmegaConfig:
        """From a heads fixture's `config.json`, whose `backbone` / `image_normalization` sit inside the
        `aggregator` section (the aggregator-only fixtures keep them at the top level)."""
        aggregator = _section(config, "aggregator")
        flat = dict(config)
        for name in ("backbone", "image_normalization"):
            if name not in flat and isinstance(aggregator.get(name), dict):
                flat[name] = aggregator[name]
        return cls(
            aggregator=AggregatorConfig.from_fixture_config(flat),
            camera_head=CameraHeadConfig.from_fixture_config(config),
            dense_head=DenseHeadConfig.from_fixture_config(config),
        )


def activate_pose_encoding(raw: Tensor) -> Tensor:
    """[..., 9] raw camera branch output -> pose encoding: T and q unchanged, fov = relu(raw) + 0.01."""
    fov = F.relu(raw[..., 7:]) + FOV_FLOOR  # [..., 2]
    return torch.cat([raw[..., :7], fov], dim=-1)  # [..., 9]


class CameraHead(nn.Module):
    """Pose encoding [B, S, 9] from the camera + register tokens of the last aggregator layer."""

    def __init__(self, config: CameraHeadConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else CameraHeadConfig()
        self.config = config
        dim, eps = config.dim_in, config.layer_norm_eps
        self.token_norm = nn.LayerNorm(dim, eps=eps)
        self.trunk = nn.ModuleList(
            SelfAttentionBlock(
                dim,
                config.num_heads,
                config.mlp_ratio,
                layer_norm_eps=eps,
                layerscale_init=config.layerscale_init,
                qk_norm_eps=None,
            )
            for _ in range(config.trunk_depth)
        )
        self.trunk_norm = nn.LayerNorm(dim, eps=eps)
        self.camera_branch = nn.Sequential(
            nn.Linear(dim, dim // 2), nn.GELU(), nn.Linear(dim // 2, POSE_ENCODING_DIM)
        )

    def forward(self, layers: Sequence[Tensor | None], patch_token_start: int) -> Tensor:
        """layers: aggregator outputs ([B, S, N, C] entries; the last one is read) -> pose_enc [B, S, 9]."""
        tokens = layers[-1]
        if tokens is None:
            raise ValueError("the last aggregator layer is None: the camera head needs it")
        batch, num_frames, num_tokens, dim = tokens.shape
        if not 0 < patch_token_start <= num_tokens:
            raise ValueError(f"patch_token_start={patch_token_start} outside (0, {num_tokens}]")
        special = self.token_norm(tokens[:, :, :patch_token_start].float())  # [B, S, 17, C]
        x = special.reshape(batch, num_frames * patch_token_start, dim)  # [B, S*17, C], frame-major
        for block in self.trunk:
            x = block(x, None)  # [B, S*17, C]
        camera = x.view(batch, num_frames, patch_token_start, dim)[:, :, 0]  # [B, S, C]
        raw = self.camera_branch(self.trunk_norm(camera))  # [B, S, 9]
        return activate_pose_encoding(raw)  # [B, S, 9]


def uv_position_embedding(
    channels: int, height: int, width: int, aspect_ratio: float, device: torch.device
) -> Tensor:
    """Sin/cos embedding [channels, height, width] (float32) of a uv grid centred on 0 whose spans are
    (a, 1) / sqrt(a^2 + 1) for the image aspect ratio a = W/H; channel blocks [sin u | cos u | sin v | cos v]
    with frequencies 100 ** (-j / (C/4)). Computed in float64 (float32 on MPS), as the official code."""
    diag = (aspect_ratio**2 + 1.0) ** 0.5
    span_u, span_v = aspect_ratio / diag, 1.0 / diag
    f32 = torch.float32
    u = torch.linspace(
        -span_u * (width - 1) / width, span_u * (width - 1) / width, width, dtype=f32, device=device
    )
    v = torch.linspace(
        -span_v * (height - 1) / height, span_v * (height - 1) / height, height, dtype=f32, device=device
    )
    quarter = channels // 4
    wide = torch.float32 if device.type == "mps" else torch.float64
    omega = 1.0 / POS_EMBED_OMEGA_0 ** (torch.arange(quarter, dtype=wide, device=device) / quarter)  # [C/4]
    angle_u = u.to(wide)[:, None] * omega  # [w, C/4]
    angle_v = v.to(wide)[:, None] * omega  # [h, C/4]
    emb_u = torch.cat([angle_u.sin(), angle_u.cos()], dim=-1).float()  # [w, C/2]
    emb_v = torch.cat([angle_v.sin(), angle_v.cos()], dim=-1).float()  # [h, C/2]
    grid = torch.cat(
        [emb_u[None, :, :].expand(height, -1, -1), emb_v[:, None, :].expand(-1, width, -1)], dim=-1
    )  # [h, w, C]
    return grid.permute(2, 0, 1)  # [C, h, w]


class ResidualConvUnit(nn.Module):
    """x + conv2(relu(conv1(relu(x)))), 3x3 convs with bias."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))  # [N, F, h, w]


class FeatureFusionBlock(nn.Module):
    """(x + rcu1(residual)) -> rcu2 -> bilinear (align_corners) resize to `size` -> 1x1 out_conv."""

    def __init__(self, features: int, has_residual: bool) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)
        self.resConfUnit1 = ResidualConvUnit(features) if has_residual else None
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, residual: Tensor | None, size: tuple[int, int]) -> Tensor:
        if self.resConfUnit1 is not None:
            if residual is None:
                raise ValueError("this fusion block needs a residual input")
            x = x + self.resConfUnit1(residual)  # [N, F, h, w]
        x = self.resConfUnit2(x)  # [N, F, h, w]
        if tuple(x.shape[-2:]) != tuple(size):
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)  # [N, F, *size]
        return self.out_conv(x)  # [N, F, *size]


class DenseScratch(nn.Module):
    """DPT fusion (`dense_head.scratch`): 3x3 convs to `features`, refinenet4 (coarsest) -> refinenet1."""

    def __init__(self, in_channels: Sequence[int], features: int) -> None:
        super().__init__()
        c1, c2, c3, c4 = in_channels
        self.layer1_rn = nn.Conv2d(c1, features, kernel_size=3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(c2, features, kernel_size=3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(c3, features, kernel_size=3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(c4, features, kernel_size=3, padding=1, bias=False)
        self.refinenet1 = FeatureFusionBlock(features, has_residual=True)
        self.refinenet2 = FeatureFusionBlock(features, has_residual=True)
        self.refinenet3 = FeatureFusionBlock(features, has_residual=True)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)

    def forward(self, features: Sequence[Tensor]) -> Tensor:
        """4 maps at scales 4, 2, 1, 1/2 of the patch grid -> fused [N, F, 4h, 4w]."""
        layer1, layer2, layer3, layer4 = features
        rn1, rn2 = self.layer1_rn(layer1), self.layer2_rn(layer2)  # [N, F, 4h, 4w], [N, F, 2h, 2w]
        rn3, rn4 = self.layer3_rn(layer3), self.layer4_rn(layer4)  # [N, F, h, w], [N, F, h/2, w/2]
        out = self.refinenet4(rn4, None, size=(rn3.shape[-2], rn3.shape[-1]))  # [N, F, h, w]
        out = self.refinenet3(out, rn3, size=(rn2.shape[-2], rn2.shape[-1]))  # [N, F, 2h, 2w]
        out = self.refinenet2(out, rn2, size=(rn1.shape[-2], rn1.shape[-1]))  # [N, F, 4h, 4w]
        return self.refinenet1(out, rn1, size=(rn1.shape[-2], rn1.shape[-1]))  # [N, F, 4h, 4w]


class DenseHead(nn.Module):
    """Depth [B, S, H, W, 1] and confidence [B, S, H, W] from the patch tokens of 4 aggregator layers."""

    def __init__(self, config: DenseHeadConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else DenseHeadConfig()
        self.config = config
        c1, c2, _, c4 = config.out_channels
        self.norm = nn.LayerNorm(config.dim_in, eps=config.layer_norm_eps)
        self.projects = nn.ModuleList(nn.Conv2d(config.dim_in, c, kernel_size=1) for c in config.out_channels)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(c1, c1, kernel_size=4, stride=4),  # x4
                nn.ConvTranspose2d(c2, c2, kernel_size=2, stride=2),  # x2
                nn.Identity(),  # x1 (no keys)
                nn.Conv2d(c4, c4, kernel_size=3, stride=2, padding=1),  # x1/2
            ]
        )
        self.scratch = DenseScratch(config.out_channels, config.features)
        out = config.shuffle_factor**2
        self.proj = nn.Conv2d(config.features, out, kernel_size=1)
        self.proj_conf = nn.Conv2d(config.features, out, kernel_size=1)

    def forward(
        self, layers: Sequence[Tensor | None], image_size: tuple[int, int], patch_token_start: int
    ) -> tuple[Tensor, Tensor]:
        """layers: aggregator outputs ([B, S, N, C] at the configured indices), image (H, W) -> (depth
        [B, S, H, W, 1], depth_conf [B, S, H, W]), float32; frames are decoded independently."""
        tokens = []
        for index in self.config.intermediate_layer_idx:
            if not -len(layers) <= index < len(layers) or (layer := layers[index]) is None:
                raise ValueError(f"aggregator layer {index} is missing: the dense head needs it")
            tokens.append(layer[:, :, patch_token_start:])  # [B, S, P, C]
        num_frames = tokens[0].shape[1]
        chunk = self.config.frames_chunk_size or num_frames
        parts = [
            self._decode([t[:, start : start + chunk] for t in tokens], image_size)
            for start in range(0, num_frames, chunk)
        ]
        depth = torch.cat([d for d, _ in parts], dim=1)  # [B, S, H, W, 1]
        return depth, torch.cat([c for _, c in parts], dim=1)  # [B, S, H, W]

    def _decode(self, tokens: list[Tensor], image_size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        batch, num_frames, num_patches, dim = tokens[0].shape
        height, width = image_size
        grid_h, grid_w = height // self.config.patch_size, width // self.config.patch_size
        if grid_h * grid_w != num_patches:
            raise ValueError(
                f"image {height}x{width} has {grid_h}x{grid_w} patches but the layers hold {num_patches}"
            )
        aspect_ratio = width / height
        features = []
        for project, resize, x in zip(self.projects, self.resize_layers, tokens, strict=True):
            x = self.norm(x.float().reshape(batch * num_frames, num_patches, dim))  # [N, P, C]
            x = x.permute(0, 2, 1).reshape(batch * num_frames, dim, grid_h, grid_w)  # [N, C, h, w]
            x = self._add_pos_embed(project(x), aspect_ratio)  # [N, c_k, h, w]
            features.append(resize(x))  # [N, c_k, h*s_k, w*s_k]
        fused = self._add_pos_embed(self.scratch(features), aspect_ratio)  # [N, F, 4h, 4w]
        factor = self.config.shuffle_factor
        depth_logits = F.pixel_shuffle(self.proj(fused), factor)  # [N, 1, H, W]
        conf_logits = F.pixel_shuffle(self.proj_conf(fused), factor)  # [N, 1, H, W]
        out_h, out_w = depth_logits.shape[-2:]
        depth = torch.exp(depth_logits).view(batch, num_frames, out_h, out_w, 1)  # [B, S, H, W, 1]
        conf = (1.0 + torch.exp(conf_logits)).view(batch, num_frames, out_h, out_w)  # [B, S, H, W]
        return depth, conf

    def _add_pos_embed(self, x: Tensor, aspect_ratio: float) -> Tensor:
        _, channels, height, width = x.shape
        embed = uv_position_embedding(channels, height, width, aspect_ratio, x.device)  # [C, h, w]
        return x + (embed * self.config.pos_embed_ratio).to(x.dtype)  # [N, C, h, w]


class VGGTOmegaWithHeads(nn.Module):
    """Aggregator + camera head + dense head; state-dict compatible with the official `VGGTOmega` checkpoint
    (`aggregator.*`, `camera_head.*`, `dense_head.*`)."""

    def __init__(self, config: VGGTOmegaConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else VGGTOmegaConfig()
        self.config = config
        self.aggregator = Aggregator(config.aggregator)
        self.camera_head = CameraHead(config.camera_head)
        self.dense_head = DenseHead(config.dense_head)

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """images [B, S, 3, H, W] in [0, 1] -> {'pose_enc' [B, S, 9], 'depth' [B, S, H, W, 1], 'depth_conf'
        [B, S, H, W], 'camera_and_register_tokens' [B, S, 17, 2D]}.

        The aggregator runs under the caller's autocast (if any); the heads always run in float32."""
        _, _, _, height, width = images.shape
        layers = self.aggregator(images, layers=self.config.head_layers)  # [B, S, N, 2D] at head_layers
        start = self.aggregator.patch_token_start
        final = layers[-1]
        if final is None:  # head_layers always holds the last layer
            raise RuntimeError("the aggregator did not return its last layer")
        with torch.autocast(device_type=images.device.type, enabled=False):
            pose_enc = self.camera_head(layers, start)  # [B, S, 9]
            depth, depth_conf = self.dense_head(layers, (height, width), start)
        return {
            "pose_enc": pose_enc,
            "depth": depth,
            "depth_conf": depth_conf,
            "camera_and_register_tokens": final[:, :, :start].contiguous(),  # [B, S, 17, 2D]
        }
