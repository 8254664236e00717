"""Own implementation of the VGGT-Omega aggregator (DINOv3 ViT-L/16 patch embed + alternating frame /
inter-frame attention) that loads the official checkpoint strictly.

Files: config (typed configs, 1B-512 default), rope (DINOv3 axial RoPE), layers (attention blocks),
backbone (DINOv3 ViT), aggregator (the model), checkpoint (strict loading), preprocess (balanced resize),
encode (batched per-timestep encoding for the cache), parity (CLI against official-output fixtures).
"""

from model.vggt_omega.aggregator import Aggregator
from model.vggt_omega.checkpoint import IGNORED_PREFIXES, load_aggregator
from model.vggt_omega.config import AggregatorConfig, BackboneConfig
from model.vggt_omega.encode import encode_timesteps
from model.vggt_omega.preprocess import (
    balanced_target_shape,
    preprocess_image,
    preprocess_views,
    preprocessed_shape,
)

__all__ = [
    "IGNORED_PREFIXES",
    "Aggregator",
    "AggregatorConfig",
    "BackboneConfig",
    "balanced_target_shape",
    "encode_timesteps",
    "load_aggregator",
    "preprocess_image",
    "preprocess_views",
    "preprocessed_shape",
]
