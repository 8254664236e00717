"""The embedded encoder: the VGGT-Omega aggregator code path at a reduced size, RANDOMLY INITIALISED.

The official VGGT-Omega weights are gated and cannot ship with the project. So that the whole method (the
world-model loss included) runs on a fresh machine, `pipeline cache-vggt --encoder embedded` builds this
model: the same `Aggregator` class as the 1B model (DINOv3 backbone, frame / inter-frame blocks, register
attention, first-frame tokens, RoPE), at the reduced size of the shared parity fixture A (width 64, 4
aggregator layers with register attention at layer 1, a 2-layer backbone), initialised from a fixed seed
with the fixture's recipe and frozen. Its tokens are random features of the images, NOT pretrained
geometry: they let the world model and its loss run and be tested; they say nothing about VGGT-Omega's
representation. The cache descriptor, the logs and the README say so.

Init recipe (the fixture's, chosen there so that attention is not uniform at width 64): Linear/Conv2d
weights N(0, fan_in^-1/2), their biases N(0, 0.1); LayerNorm weights 1 + N(0, 0.2), biases N(0, 0.1);
LayerScale gammas U(0.1, 1); camera/register/cls/storage/mask tokens N(0, 1); parameters are visited in
registration order with one CPU generator seeded with `seed`. The weights' sha256 (over the safetensors
bytes) names the encoder in the cache id.
"""

from __future__ import annotations

import hashlib

import torch
from safetensors.torch import save
from torch import nn

from model.vggt_omega.aggregator import Aggregator
from model.vggt_omega.config import AggregatorConfig, BackboneConfig

EMBEDDED_SEED = 0
EMBEDDED_NOTE = (
    "embedded encoder: VGGT-Omega aggregator code at a reduced size (width 64, 4 layers), random init from "
    "seed {seed}, frozen; NOT the pretrained VGGT-Omega (its tokens are random image features)"
)


def embedded_config() -> AggregatorConfig:
    """The reduced size of the parity fixture vggt_omega_parity_a (token width 2 x 64 = 128)."""
    backbone = BackboneConfig(patch_size=16, embed_dim=64, depth=2, num_heads=4)
    return AggregatorConfig(
        patch_size=16,
        embed_dim=64,
        depth=4,
        num_heads=4,
        register_attention_block_indices=(1,),
        cached_layer_indices=(0, 1, 2, 3),  # every layer: the dense head reads all four
        backbone=backbone,
    )


@torch.no_grad()
def init_weights(model: nn.Module, seed: int) -> None:
    """The fixture's init recipe (module docstring), deterministic for a seed."""
    generator = torch.Generator().manual_seed(seed)

    def normal(shape, std: float) -> torch.Tensor:
        return torch.randn(shape, generator=generator) * std

    for module in model.modules():
        for name, param in module.named_parameters(recurse=False):
            if isinstance(module, nn.LayerNorm):
                param.copy_(1.0 + normal(param.shape, 0.2) if name == "weight" else normal(param.shape, 0.1))
            elif name == "weight" and param.ndim >= 2:  # Linear (incl. the k-masked qkv), Conv2d
                fan_in = param[0].numel()
                param.copy_(normal(param.shape, fan_in**-0.5))
            elif name == "bias":
                param.copy_(normal(param.shape, 0.1))
            elif name == "gamma":  # LayerScale
                param.copy_(torch.rand(param.shape, generator=generator) * 0.9 + 0.1)
            else:  # camera / register / cls / storage / mask tokens
                param.copy_(normal(param.shape, 1.0))


def build_embedded(seed: int = EMBEDDED_SEED, device: str | torch.device = "cpu") -> Aggregator:
    """The embedded encoder in eval mode, gradients off."""
    model = Aggregator(embedded_config())
    init_weights(model, seed)
    model.requires_grad_(False)
    return model.eval().to(device)


def weights_sha256(model: nn.Module) -> str:
    """sha256 of the state dict serialised as safetensors (deterministic bytes for the same tensors)."""
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    return hashlib.sha256(save(state)).hexdigest()


def embedded_heads_config():
    """Aggregator + camera head + dense head at the heads fixture's reduced size (vggt_omega_heads_parity_a):
    the embedded aggregator, a 2-block camera trunk, a dense head on layers 0-3 with 8 fusion channels."""
    from model.vggt_omega.heads import CameraHeadConfig, DenseHeadConfig, VGGTOmegaConfig

    width = 2 * embedded_config().embed_dim
    return VGGTOmegaConfig(
        aggregator=embedded_config(),
        camera_head=CameraHeadConfig(dim_in=width, trunk_depth=2, num_heads=16),
        dense_head=DenseHeadConfig(
            dim_in=width, features=8, out_channels=(8, 16, 32, 32), intermediate_layer_idx=(0, 1, 2, 3)
        ),
    )


def build_embedded_with_heads(seed: int = EMBEDDED_SEED, device: str | torch.device = "cpu"):
    """The embedded encoder with camera and dense heads, RANDOMLY INITIALISED (their depth and cameras are
    not geometry): the aggregator is `build_embedded(seed)`'s exactly (the tokens the cache holds), the heads
    use the same recipe from seeds seed + 1 and seed + 2. Eval mode, gradients off."""
    from model.vggt_omega.heads import VGGTOmegaWithHeads

    model = VGGTOmegaWithHeads(embedded_heads_config())
    init_weights_with_heads(model, seed)
    model.requires_grad_(False)
    return model.eval().to(device)


def init_weights_with_heads(model, seed: int) -> None:
    """The embedded init of aggregator + heads (any size): the aggregator from `seed`, the camera head from
    seed + 1, the dense head from seed + 2 (encoder pretraining starts from it)."""
    init_weights(model.aggregator, seed)
    init_weights(model.camera_head, seed + 1)
    init_weights(model.dense_head, seed + 2)
    model.aggregator.reset_constants()
