"""Typed configuration of the VGGT-Omega aggregator and its DINOv3 patch-embed backbone.

`AggregatorConfig()` (= `AggregatorConfig.full()`) is the released VGGT-Omega-1B-512 aggregator;
`AggregatorConfig.from_fixture_config(d)` rebuilds the reduced models of the parity fixtures from their
`config.json`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from common.contract import VGGT_PATCH_SIZE, VGGT_REGISTER_TOKENS

RopeNormalization = str  # one of "min", "max", "separate" (DINOv3 `normalize_coords`)
_ROPE_NORMALIZATIONS = ("min", "max", "separate")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def rgb_triple(values, key: str) -> tuple[float, float, float]:
    """Three per-channel floats from a fixture config (a clear error otherwise)."""
    out = tuple(float(v) for v in values)
    if len(out) != 3:
        raise ValueError(f"config {key}: expected 3 per-channel values, got {values!r}")
    return out[0], out[1], out[2]


@dataclass(frozen=True)
class BackboneConfig:
    """DINOv3 ViT used as the aggregator's patch embedder (`aggregator.patch_embed`)."""

    patch_size: int = VGGT_PATCH_SIZE  # pixels per patch side (Conv2d kernel and stride)
    embed_dim: int = 1024  # token width; must equal the aggregator's embed_dim
    depth: int = 24  # number of transformer blocks (ViT-L: 24)
    num_heads: int = 16  # attention heads (head_dim = embed_dim / num_heads)
    ffn_ratio: float = 4.0  # MLP hidden width = int(embed_dim * ffn_ratio)
    n_storage_tokens: int = 4  # DINOv3 "storage" (register) tokens after the cls token
    rope_base: float = 100.0  # RoPE period base
    rope_normalize_coords: RopeNormalization = "max"  # patch coordinate normalisation of the RoPE
    layer_norm_eps: float = 1e-5  # eps of every LayerNorm ("layernormbf16")
    layerscale_init: float = 1e-5  # LayerScale gamma init (overwritten by checkpoints)

    def __post_init__(self) -> None:
        _check_heads("backbone", self.embed_dim, self.num_heads)
        _check_positive("backbone", patch_size=self.patch_size, depth=self.depth)
        if self.n_storage_tokens < 0:
            raise ValueError(f"backbone.n_storage_tokens must be >= 0, got {self.n_storage_tokens}")
        if self.rope_normalize_coords not in _ROPE_NORMALIZATIONS:
            raise ValueError(
                f"backbone.rope_normalize_coords must be one of {_ROPE_NORMALIZATIONS}, "
                f"got {self.rope_normalize_coords!r}"
            )

    @property
    def num_prefix_tokens(self) -> int:
        """cls + storage tokens, which RoPE leaves unrotated."""
        return 1 + self.n_storage_tokens


@dataclass(frozen=True)
class AggregatorConfig:
    """VGGT-Omega alternating frame / inter-frame attention aggregator."""

    patch_size: int = VGGT_PATCH_SIZE  # pixels per patch side
    embed_dim: int = 1024  # token width D; per-layer outputs have width 2 * D
    depth: int = 24  # number of (frame block, inter-frame block) pairs
    num_heads: int = 16  # attention heads of every aggregator block
    mlp_ratio: float = 4.0  # MLP hidden width = int(embed_dim * mlp_ratio)
    num_register_tokens: int = (
        VGGT_REGISTER_TOKENS  # register tokens per frame (after the single camera token)
    )
    register_attention_block_indices: tuple[int, ...] = (
        2,
        6,
        9,
        14,
        20,
    )  # inter-frame blocks on S*17 tokens only
    cached_layer_indices: tuple[int, ...] = (4, 11, 17, 23)  # layers returned by default
    rope_base: float = 100.0  # RoPE period base of the frame blocks
    rope_normalize_coords: RopeNormalization = "max"  # patch coordinate normalisation of the RoPE
    layer_norm_eps: float = 1e-5  # eps of the block LayerNorms
    qk_norm_eps: float = 1e-5  # eps of the per-head Q/K LayerNorms
    layerscale_init: float = 1e-5  # LayerScale gamma init (overwritten by checkpoints)
    image_mean: tuple[float, float, float] = IMAGENET_MEAN  # per-channel mean subtracted inside forward
    image_std: tuple[float, float, float] = IMAGENET_STD  # per-channel std divided inside forward
    backbone: BackboneConfig = field(default_factory=BackboneConfig)  # DINOv3 patch embedder

    def __post_init__(self) -> None:
        _check_heads("aggregator", self.embed_dim, self.num_heads)
        _check_positive("aggregator", patch_size=self.patch_size, depth=self.depth)
        if self.num_register_tokens < 0:
            raise ValueError(f"num_register_tokens must be >= 0, got {self.num_register_tokens}")
        for name in ("register_attention_block_indices", "cached_layer_indices"):
            bad = [i for i in getattr(self, name) if not 0 <= i < self.depth]
            if bad:
                raise ValueError(f"{name} has indices outside [0, {self.depth}): {bad}")
        if self.backbone.embed_dim != self.embed_dim or self.backbone.patch_size != self.patch_size:
            raise ValueError(
                f"backbone (embed_dim={self.backbone.embed_dim}, patch_size={self.backbone.patch_size}) must "
                f"match the aggregator (embed_dim={self.embed_dim}, patch_size={self.patch_size})"
            )
        if self.rope_normalize_coords not in _ROPE_NORMALIZATIONS:
            raise ValueError(
                f"rope_normalize_coords must be one of {_ROPE_NORMALIZATIONS}, got {self.rope_normalize_coords!r}"
            )

    @property
    def patch_token_start(self) -> int:
        """Index of the first patch token in a frame: 1 camera token + the register tokens."""
        return 1 + self.num_register_tokens

    @property
    def inter_frame_attention_types(self) -> tuple[str, ...]:
        """'register' or 'global' for every inter-frame block."""
        register = set(self.register_attention_block_indices)
        return tuple("register" if i in register else "global" for i in range(self.depth))

    @classmethod
    def full(cls) -> AggregatorConfig:
        """The released VGGT-Omega-1B-512 aggregator (DINOv3 ViT-L/16 backbone)."""
        return cls()

    @classmethod
    def from_fixture_config(cls, config: dict[str, Any]) -> AggregatorConfig:
        """Build from a parity fixture's `config.json` (sections `aggregator`, `backbone`,
        `image_normalization`); raises ValueError naming any key whose value this implementation does not
        reproduce."""
        agg = _section(config, "aggregator")
        bb = _section(config, "backbone")
        _expect(agg, "aggregator", qkv_bias=True, proj_bias=True, ffn_bias=True)
        _expect(bb, "backbone", ffn_layer="mlp", qk_norm=False, mask_k_bias=True, qkv_bias=True)
        _expect(bb, "backbone", untie_cls_and_patch_norms=False, untie_global_and_local_cls_norm=False)
        _expect(bb, "backbone", cls_token=1, drop_path_rate=0.0)
        for section, name in ((agg, "aggregator"), (bb, "backbone")):
            rope = section.get("rope", {})
            if rope.get("dtype", "float32") != "float32":
                raise ValueError(f"{name}.rope.dtype={rope.get('dtype')!r}: only float32 RoPE is implemented")
            for key in ("min_period", "max_period"):
                if rope.get(key) is not None:
                    raise ValueError(
                        f"{name}.rope.{key}={rope[key]!r}: only base-parametrised RoPE is implemented"
                    )
        if not agg.get("qk_norm", {}).get("enabled", True) or not agg.get("mask_k_bias", {}).get(
            "enabled", True
        ):
            raise ValueError(
                "aggregator.qk_norm / aggregator.mask_k_bias must be enabled (official Aggregator)"
            )
        num_register_tokens = int(agg["num_register_tokens"])
        if agg.get("patch_token_start", 1 + num_register_tokens) != 1 + num_register_tokens:
            raise ValueError(
                f"aggregator.patch_token_start={agg['patch_token_start']} != 1 + num_register_tokens "
                f"({1 + num_register_tokens})"
            )
        norm = config.get("image_normalization", {})
        backbone = BackboneConfig(
            patch_size=int(agg["patch_size"]),
            embed_dim=int(bb["embed_dim"]),
            depth=int(bb["depth"]),
            num_heads=int(bb["num_heads"]),
            ffn_ratio=float(bb.get("ffn_ratio", 4.0)),
            n_storage_tokens=int(bb.get("n_storage_tokens", 4)),
            rope_base=float(bb.get("rope", {}).get("base", 100.0)),
            rope_normalize_coords=str(bb.get("rope", {}).get("normalize_coords", "max")),
            layer_norm_eps=float(bb.get("layer_norm_eps", 1e-5)),
        )
        return cls(
            patch_size=int(agg["patch_size"]),
            embed_dim=int(agg["embed_dim"]),
            depth=int(agg["depth"]),
            num_heads=int(agg["num_heads"]),
            mlp_ratio=float(agg.get("mlp_ratio", 4.0)),
            num_register_tokens=num_register_tokens,
            register_attention_block_indices=tuple(int(i) for i in agg["register_attention_block_indices"]),
            cached_layer_indices=tuple(int(i) for i in agg["cached_layer_indices"]),
            rope_base=float(agg.get("rope", {}).get("base", 100.0)),
            rope_normalize_coords=str(agg.get("rope", {}).get("normalize_coords", "max")),
            layer_norm_eps=float(agg.get("layer_norm_eps", 1e-5)),
            image_mean=rgb_triple(norm.get("mean", IMAGENET_MEAN), "normalization.mean"),
            image_std=rgb_triple(norm.get("std", IMAGENET_STD), "normalization.std"),
            backbone=backbone,
        )


def _section(config: dict[str, Any], name: str) -> dict[str, Any]:
    section = config.get(name)
    if not isinstance(section, dict):
        raise TypeError(f"fixture config has no '{name}' section (keys: {sorted(config)})")
    return section


def _expect(section: dict[str, Any], name: str, **expected: Any) -> None:
    """Fail on any present key whose value differs from what the implementation does (None = skip)."""
    for key, value in expected.items():
        if value is not None and key in section and section[key] != value:
            raise ValueError(f"{name}.{key}={section[key]!r} is not supported (expected {value!r})")


def _check_heads(name: str, embed_dim: int, num_heads: int) -> None:
    if num_heads <= 0 or embed_dim % num_heads != 0:
        raise ValueError(f"{name}: embed_dim={embed_dim} is not divisible by num_heads={num_heads}")
    if (embed_dim // num_heads) % 4 != 0:
        raise ValueError(f"{name}: head_dim={embed_dim // num_heads} must be divisible by 4 for axial RoPE")


def _check_positive(name: str, **values: int) -> None:
    for key, value in values.items():
        if value <= 0:
            raise ValueError(f"{name}.{key} must be positive, got {value}")
