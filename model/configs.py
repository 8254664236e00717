"""Typed configs of the GWM-VLA model and its two named recipes, `tiny` (CPU tests) and `paper`.

Sizes of the `paper` recipe: the VLM is Qwen3-VL-2B exactly (docs/design.md "Paper-size model"); the VGGT-Omega token width
is 2048 (frame + global halves of the 1024-d aggregator, docs/design.md "VGGT-Ω"); the world model (depth 12, width
1024, 8 heads) follows VLA-JEPA's block-causal predictor; the action head (16 layers, width 768, 12 heads)
follows VLA-JEPA's DiT-B head. K = 8 queries per step as in VLA-JEPA. T = 8 and P = 256 (a 256 px wrist view
at patch 16) are this project's choices: the GWM-VLA paper does not state them.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from common.contract import DTYPES, VGGT_SPECIAL_TOKENS, VIEW_ROLES

ATTENTION_BACKENDS = ("auto", "flex", "sdpa")
TARGET_VIEWS = (*VIEW_ROLES, "mixed")
CONDITIONING = ("direct", "embodied")
NORMALIZATION = ("mean_std", "quantile")
TIME_SAMPLING = ("uniform", "beta")


@dataclass
class VLMConfig:
    """Qwen3-VL backbone; the sizes are used only when `pretrained_path` is None (random init)."""

    pretrained_path: str | None = None  # local Qwen3-VL dir (config, safetensors, tokenizer, preprocessor)
    processor_path: str | None = (
        None  # local tokenizer+preprocessor dir for random init; None = tiny tokenizer
    )
    image_size: int = 224  # every view is resized to image_size x image_size (multiple of patch * merge)
    vocab_size: int = 151936  # text vocabulary
    text_hidden_size: int = 2048  # H, the width of the latent actions A
    text_layers: int = 28  # decoder layers
    text_heads: int = 16  # attention heads
    text_kv_heads: int = 8  # key/value heads (GQA)
    text_head_dim: int = 128  # per-head width
    text_intermediate_size: int = 6144  # SwiGLU width
    rope_theta: float = 5_000_000.0  # M-RoPE base
    mrope_section: tuple[int, int, int] = (24, 20, 20)  # (t, h, w) rotary pairs; sums to head_dim / 2
    vision_depth: int = 24  # ViT blocks
    vision_hidden_size: int = 1024  # ViT width
    vision_heads: int = 16  # ViT heads
    vision_intermediate_size: int = 4096  # ViT MLP width
    vision_patch_size: int = 16  # ViT patch
    vision_merge_size: int = 2  # 2x2 patches merge into one LLM token
    vision_num_position_embeddings: int = 2304  # learned position grid (a square number)
    deepstack_indexes: tuple[int, ...] = (5, 11, 17)  # ViT layers injected into the first decoder layers
    attn_implementation: str = "sdpa"  # transformers attention backend of the VLM

    def __post_init__(self) -> None:
        factor = self.vision_patch_size * self.vision_merge_size
        if self.image_size % factor:
            raise ValueError(
                f"VLMConfig.image_size={self.image_size} must be a multiple of patch*merge={factor}"
            )
        if 2 * sum(self.mrope_section) != self.text_head_dim:
            raise ValueError(
                f"VLMConfig.mrope_section={self.mrope_section} must sum to text_head_dim/2={self.text_head_dim // 2}"
            )
        side = round(self.vision_num_position_embeddings**0.5)
        if side * side != self.vision_num_position_embeddings:
            raise ValueError(
                f"VLMConfig.vision_num_position_embeddings={self.vision_num_position_embeddings} is not square"
            )


@dataclass
class WorldModelConfig:
    """Block-causal latent world model F_phi over [A_t (K), r_t (17), p_t (P)] groups."""

    depth: int = 12  # transformer blocks
    width: int = 1024  # d, the model width
    heads: int = 8  # attention heads
    mlp_ratio: float = 4.0  # MLP hidden = mlp_ratio * width
    token_dim: int = 2048  # D, width of the cached VGGT-Omega tokens
    num_patches: int = 256  # P, target-view patch tokens per frame in the cache
    num_registers: int = VGGT_SPECIAL_TOKENS  # camera + register tokens per frame
    attention: str = "auto"  # "flex" (FlexAttention block mask), "sdpa" (boolean mask), "auto" = flex on CUDA

    def __post_init__(self) -> None:
        if self.attention not in ATTENTION_BACKENDS:
            raise ValueError(
                f"WorldModelConfig.attention={self.attention!r}; expected one of {ATTENTION_BACKENDS}"
            )
        if self.width % self.heads:
            raise ValueError(f"WorldModelConfig.width={self.width} not divisible by heads={self.heads}")


@dataclass
class ActionHeadConfig:
    """Flow-matching action head v_psi(u_gamma, gamma | A, s_0)."""

    depth: int = 16  # blocks of self-attention + cross-attention to A + MLP
    width: int = 768  # model width
    heads: int = 12  # attention heads
    mlp_ratio: float = 4.0  # MLP hidden = mlp_ratio * width
    num_inference_steps: int = 10  # Euler steps N at inference
    time_sampling: str = "uniform"  # "uniform": gamma ~ U(0,1) (paper); "beta": gamma = 1 - Beta(1.5, 1)
    # (gamma, eps) draws per window in the loss, averaged: an unbiased estimate of the same L_action with a
    # lower variance; the VLM and the world model still run once per window (only the head repeats)
    noise_samples: int = 1
    # inference only: the sampler starts from inference_noise_scale * eps (1 = the flow's prior N(0, I); 0 = one
    # deterministic chunk per observation, integrated from the prior's mean)
    inference_noise_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.inference_noise_scale <= 1.0:
            raise ValueError(
                f"ActionHeadConfig.inference_noise_scale={self.inference_noise_scale} must be in [0, 1]"
            )
        if self.time_sampling not in TIME_SAMPLING:
            raise ValueError(
                f"ActionHeadConfig.time_sampling={self.time_sampling!r}; expected {TIME_SAMPLING}"
            )
        if self.noise_samples < 1:
            raise ValueError(f"ActionHeadConfig.noise_samples={self.noise_samples} must be >= 1")
        if self.num_inference_steps < 1:
            raise ValueError(f"ActionHeadConfig.num_inference_steps={self.num_inference_steps} must be >= 1")
        if self.width % self.heads:
            raise ValueError(f"ActionHeadConfig.width={self.width} not divisible by heads={self.heads}")


@dataclass
class GWMVLAConfig:
    """The whole model: VLM + world model + action head, the shared horizon and the ablation switches."""

    vlm: VLMConfig = field(default_factory=VLMConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    action_head: ActionHeadConfig = field(default_factory=ActionHeadConfig)
    horizon: int = 8  # T: latent-action groups, world-model steps and action chunk length
    queries_per_step: int = 8  # K latent-action queries per step (distinct learnable embeddings)
    state_dim: int | None = 8  # Ds; None: set by the trainer from the dataset's spec
    action_dim: int | None = 7  # Da; None: set by the trainer from the dataset's spec
    views: tuple[str, ...] | None = (
        None  # observation.images.<view> fed to the VLM, in order; None = all, sorted
    )
    target_view: str = "wrist"  # world-model target view: "wrist" | "third_person" | "mixed"
    mixed_wrist_prob: float = 0.8  # with target_view="mixed": per-sample probability of the wrist cache
    vggt_layer: int = 23  # VGGT-Omega layer index of the cache (23 = "layer 24"); selects the cache id
    conditioning: str = "direct"  # "direct": head attends to A; "embodied": to extra queries only (VLA-JEPA)
    num_embodied_queries: int = 32  # extra queries of the "embodied" variant
    wm_loss_weight: float = 0.1  # lambda in L = L_action + lambda * L_wm
    normalization: str = (
        "mean_std"  # state/action normalisation: "mean_std" or "quantile" (q01/q99 -> [-1, 1])
    )
    # training-only regularisers of a policy trained from scratch (0 = off, the paper's setting): with
    # probability state_dropout a sample's s_0 is replaced by the dataset mean (normalised 0), so the latent
    # actions must carry what the images show; image_shift translates each view by up to +-image_shift
    # pixels (edge-replicated), per sample
    state_dropout: float = 0.0
    image_shift: int = 0
    dtype: str = "float32"  # parameter dtype: "float32" or "bfloat16" (losses are always computed in fp32)

    def __post_init__(self) -> None:
        checks = {
            "target_view": (self.target_view, TARGET_VIEWS),
            "conditioning": (self.conditioning, CONDITIONING),
            "normalization": (self.normalization, NORMALIZATION),
            "dtype": (self.dtype, DTYPES),
        }
        for name, (value, allowed) in checks.items():
            if value not in allowed:
                raise ValueError(f"GWMVLAConfig.{name}={value!r}; expected one of {allowed}")
        if not 0.0 <= self.mixed_wrist_prob <= 1.0:
            raise ValueError(f"GWMVLAConfig.mixed_wrist_prob={self.mixed_wrist_prob} not in [0, 1]")
        if not 0 <= self.vggt_layer <= 23:
            raise ValueError(
                f"GWMVLAConfig.vggt_layer={self.vggt_layer} not in [0, 23] (VGGT-Omega has 24 layers)"
            )
        if not 0.0 <= self.state_dropout <= 1.0 or self.image_shift < 0:
            raise ValueError(
                f"GWMVLAConfig.state_dropout={self.state_dropout} must be in [0, 1] and image_shift="
                f"{self.image_shift} >= 0"
            )
        if self.wm_loss_weight < 0:
            raise ValueError(f"GWMVLAConfig.wm_loss_weight={self.wm_loss_weight} must be >= 0")
        for name in ("horizon", "queries_per_step", "state_dim", "action_dim", "num_embodied_queries"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"GWMVLAConfig.{name}={getattr(self, name)} must be >= 1")

    @property
    def num_queries(self) -> int:
        """Query tokens appended to the VLM prompt: T*K latent actions (+ embodied queries)."""
        extra = self.num_embodied_queries if self.conditioning == "embodied" else 0
        return self.horizon * self.queries_per_step + extra


def tiny_config() -> GWMVLAConfig:
    """A few-hundred-thousand-parameter model whose forward+backward takes well under a second on CPU."""
    vlm = VLMConfig(
        image_size=64,
        vocab_size=272,  # >= the tiny tokenizer's 270 tokens
        text_hidden_size=64,
        text_layers=2,
        text_heads=4,
        text_kv_heads=2,
        text_head_dim=16,
        text_intermediate_size=128,
        rope_theta=10_000.0,
        mrope_section=(4, 2, 2),
        vision_depth=2,
        vision_hidden_size=32,
        vision_heads=2,
        vision_intermediate_size=64,
        vision_num_position_embeddings=16,
        deepstack_indexes=(0,),
    )
    world_model = WorldModelConfig(depth=2, width=32, heads=2, token_dim=32, num_patches=16)
    action_head = ActionHeadConfig(depth=2, width=32, heads=2, num_inference_steps=10)
    return GWMVLAConfig(
        vlm=vlm,
        world_model=world_model,
        action_head=action_head,
        horizon=4,
        queries_per_step=2,
        state_dim=8,
        action_dim=7,
        num_embodied_queries=4,
    )


def paper_config() -> GWMVLAConfig:
    """Qwen3-VL-2B + VGGT-Omega 2048-d tokens; see the module docstring for where each size comes from."""
    return GWMVLAConfig(dtype="bfloat16")


CONFIGS = {"tiny": tiny_config, "paper": paper_config}


def get_config(name: str) -> GWMVLAConfig:
    """A named recipe ("tiny" or "paper")."""
    if name not in CONFIGS:
        raise KeyError(f"unknown model config {name!r}; known: {sorted(CONFIGS)}")
    return CONFIGS[name]()


# fields that older checkpoints and exports record and this version no longer has; they never changed the
# weights, so reading such a config drops them: GWMVLAConfig.gradient_checkpointing moved to
# parallel.activation_checkpointing (applied from outside, train/distributed.py)
RETIRED_FIELDS: dict[str, frozenset[str]] = {"GWMVLAConfig": frozenset({"gradient_checkpointing"})}


def config_from_dict(cls: type, values: dict[str, Any]) -> Any:
    """Rebuild a (nested) config dataclass from `dataclasses.asdict` output; JSON lists become tuples."""
    retired = RETIRED_FIELDS.get(cls.__name__, frozenset())
    values = {k: v for k, v in values.items() if k not in retired}
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {unknown}")
    kwargs = {}
    for name, value in values.items():
        hint = hints[name]
        union = typing.get_origin(hint) in (typing.Union, types.UnionType)
        options = typing.get_args(hint) if union else (hint,)
        sub = next((o for o in options if isinstance(o, type) and dataclasses.is_dataclass(o)), None)
        if sub is not None and isinstance(value, dict):
            value = config_from_dict(sub, value)
        elif isinstance(value, list) and any(typing.get_origin(o) is tuple for o in options):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)
