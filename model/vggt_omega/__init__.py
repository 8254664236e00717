"""Own implementation of the VGGT-Omega aggregator (DINOv3 ViT-L/16 patch embed + alternating frame /
inter-frame attention) and of its camera and dense (depth) heads, loading the official checkpoint strictly.

Files: config (typed configs, 1B-512 default), rope (DINOv3 axial RoPE), layers (attention blocks),
backbone (DINOv3 ViT), aggregator (the model), heads (camera + dense heads, aggregator + heads model),
geometry (pose encoding <-> cameras, depth unprojection), checkpoint (strict loading), preprocess
(balanced resize), encode (batched per-timestep encoding for the cache), parity (CLI against
official-output fixtures).
"""

from model.vggt_omega.aggregator import Aggregator
from model.vggt_omega.checkpoint import IGNORED_PREFIXES, load_aggregator, load_model_state, load_vggt_omega
from model.vggt_omega.config import AggregatorConfig, BackboneConfig
from model.vggt_omega.encode import encode_timesteps
from model.vggt_omega.geometry import (
    camera_to_pose_encoding,
    depth_to_camera_points,
    depth_to_world_points,
    pose_encoding_to_camera,
)
from model.vggt_omega.heads import (
    CameraHead,
    CameraHeadConfig,
    DenseHead,
    DenseHeadConfig,
    VGGTOmegaConfig,
    VGGTOmegaWithHeads,
)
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
    "CameraHead",
    "CameraHeadConfig",
    "DenseHead",
    "DenseHeadConfig",
    "VGGTOmegaConfig",
    "VGGTOmegaWithHeads",
    "balanced_target_shape",
    "camera_to_pose_encoding",
    "depth_to_camera_points",
    "depth_to_world_points",
    "encode_timesteps",
    "load_aggregator",
    "load_model_state",
    "load_vggt_omega",
    "pose_encoding_to_camera",
    "preprocess_image",
    "preprocess_views",
    "preprocessed_shape",
]
