"""VGGT's training losses for the camera and dense heads, and the ground-truth normalisation they are computed
against (written from facebookresearch/vggt `training/loss.py`, `train_utils/normalization.py` and its default
training config; encoder pretraining, `train/pretrain_encoder.py`).

Ground truth (`normalize_scene`): the cameras become VGGT's extrinsics, camera-from-world with the first view as
the world (`relative_extrinsics`, E_0 = I); the scene scale s is the mean distance from the first camera of
every valid ground-truth point of every view (depth unprojected by its camera, moved into the first camera's
frame; valid = finite and > 0); depths and translations are divided by s. The true pose encoding is
[t (3), q (4, xyzw, w >= 0), fov_h, fov_w] of those extrinsics and the intrinsics of the model's input image.

Camera loss (one pose stage: VGGT-Omega's camera head has one iteration): L1 per component, averaged over
frames and components: L_T (each |dt| clamped at 100), L_R (quaternion), L_FL (both fields of view);
L_camera = w_T L_T + w_R L_R + w_FL L_FL (VGGT: 1, 1, 0.5).

Depth loss over the valid pixels (D prediction, D* truth, C >= 1 the dense head's confidence):
- L_conf = mean(gamma |D - D*| C - alpha log C)   (VGGT: gamma 1, alpha 0.2);
- L_reg = mean(|D - D*|)   (the unweighted term VGGT's code adds to the paper's equation);
- L_grad = the mean over scales k = 0..K-1 (stride 2^k subsampling, VGGT: K = 4) of
  sum_pixels(|dx(m (D - D*))| m_x + |dy(m (D - D*))| m_y) / sum(m): the L1 difference of the horizontal and
  vertical neighbour differences of the masked error (m the valid mask, m_x / m_y both neighbours valid, each
  term clamped at 100), normalised by the valid pixel count;
- the per-pixel L_conf and L_reg values are clamped at 100 and cut at their `valid_quantile` quantile (VGGT
  0.98) when there are more than 1000 of them; fewer than 100 valid pixels give zero depth losses.
L_depth = L_conf + L_reg + L_grad. The objective is w_camera L_camera + w_depth L_depth (VGGT: 5 and 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from model.vggt_omega.geometry import (
    camera_to_pose_encoding,
    depth_to_camera_points,
    invert_rigid,
    relative_extrinsics,
)

MIN_VALID_PIXELS = 100  # VGGT: fewer valid ground-truth pixels in a batch -> no depth loss
QUANTILE_MIN_ELEMENTS = 1000  # VGGT's filter_by_quantile: smaller sets are left as they are
PIXEL_LOSS_MAX = 100.0  # VGGT: per-pixel losses and gradient differences are clamped here


@dataclass(frozen=True)
class GeometryLossConfig:
    """Weights of VGGT's camera + depth objective (defaults: VGGT's training config)."""

    camera_weight: float = 5.0  # w_camera
    translation_weight: float = 1.0  # w_T
    rotation_weight: float = 1.0  # w_R
    fov_weight: float = 0.5  # w_FL
    depth_weight: float = 1.0  # w_depth
    conf_alpha: float = 0.2  # alpha of - alpha log C
    conf_gamma: float = 1.0  # gamma of gamma |D - D*| C
    gradient_scales: int = 4  # K: scales of the gradient term (strides 1, 2, 4, 8)
    valid_quantile: float = 0.98  # per-pixel L_conf / L_reg above this quantile are dropped; <= 0: off

    def __post_init__(self) -> None:
        weights = (self.camera_weight, self.translation_weight, self.rotation_weight, self.fov_weight)
        if min(*weights, self.depth_weight, self.conf_alpha, self.conf_gamma) < 0:
            raise ValueError(f"loss weights must be >= 0, got {self}")
        if self.gradient_scales < 0 or self.valid_quantile > 1:
            raise ValueError(
                f"loss.gradient_scales={self.gradient_scales} must be >= 0 and loss.valid_quantile="
                f"{self.valid_quantile} <= 1"
            )


@dataclass
class SceneTargets:
    """Normalised ground truth of a batch (`normalize_scene`)."""

    pose_encoding: Tensor  # [B, S, 9] float32
    depth: Tensor  # [B, S, H, W] float32, metres / scale (0 where invalid)
    valid: Tensor  # [B, S, H, W] bool
    scale: Tensor  # [B] float64, the scene scale s in metres


def normalize_scene(camera_to_world: Tensor, depth: Tensor, intrinsics: Tensor) -> SceneTargets:
    """camera_to_world [B, S, 4, 4] (OpenCV axes), depth [B, S, H, W] metres (NaN / <= 0 = none), intrinsics
    [B, S, 3, 3] of the model's input image -> the normalised targets (module docstring). Float64 inside."""
    batch, views, height, width = depth.shape
    if camera_to_world.shape != (batch, views, 4, 4) or intrinsics.shape != (batch, views, 3, 3):
        raise ValueError(
            f"expected camera_to_world [{batch}, {views}, 4, 4] and intrinsics [{batch}, {views}, 3, 3] for depth "
            f"{tuple(depth.shape)}, got {tuple(camera_to_world.shape)} and {tuple(intrinsics.shape)}"
        )
    depth64 = depth.double()
    valid = torch.isfinite(depth64) & (depth64 > 0)  # [B, S, H, W]
    depth64 = torch.where(valid, depth64, torch.zeros_like(depth64))
    extrinsics = relative_extrinsics(camera_to_world.double())  # [B, S, 4, 4], E_0 = I
    points = depth_to_camera_points(depth64[..., None], intrinsics.double())  # [B, S, H, W, 3]
    to_first = invert_rigid(extrinsics)  # [B, S, 4, 4]: camera i -> first camera
    rotation = to_first[:, :, None, None, :3, :3]  # [B, S, 1, 1, 3, 3]
    translation = to_first[:, :, None, None, :3, 3]  # [B, S, 1, 1, 3]
    in_first = (rotation @ points[..., None])[..., 0] + translation  # [B, S, H, W, 3]
    distance = torch.where(valid, in_first.norm(dim=-1), torch.zeros_like(depth64))  # [B, S, H, W]
    count = valid.sum(dim=(1, 2, 3)).double()  # [B]
    scale = (distance.sum(dim=(1, 2, 3)) / (count + 1e-3)).clamp(1e-6, 1e6)  # [B] (VGGT's + 1e-3)
    extrinsics = extrinsics.clone()
    extrinsics[..., :3, 3] = extrinsics[..., :3, 3] / scale[:, None, None]  # [B, S, 4, 4]
    pose = camera_to_pose_encoding(extrinsics[..., :3, :], intrinsics.double(), (height, width))  # [B, S, 9]
    return SceneTargets(
        pose_encoding=pose.float(),
        depth=(depth64 / scale[:, None, None, None]).float(),
        valid=valid,
        scale=scale,
    )


def camera_loss(pred: Tensor, target: Tensor) -> dict[str, Tensor]:
    """Pose encodings [..., 9] -> {'loss_T', 'loss_R', 'loss_FL'}: the mean L1 of each component."""
    if pred.shape != target.shape or pred.shape[-1] != 9:
        raise ValueError(
            f"expected pose encodings [..., 9], got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    return {
        "loss_T": (pred[..., :3] - target[..., :3]).abs().clamp(max=PIXEL_LOSS_MAX).mean(),
        "loss_R": (pred[..., 3:7] - target[..., 3:7]).abs().mean(),
        "loss_FL": (pred[..., 7:] - target[..., 7:]).abs().mean(),
    }


def quantile_filter(values: Tensor, quantile: float, min_elements: int = QUANTILE_MIN_ELEMENTS) -> Tensor:
    """VGGT's outlier cut of per-pixel losses [N]: more than `min_elements` values are clamped at 100 and those
    at or above their `quantile` quantile (nearest rank, k = round(q (N - 1)) + 1) dropped, unless that would
    leave `min_elements` or fewer; `quantile` <= 0 leaves the values as they are."""
    if quantile <= 0 or values.numel() <= min_elements:
        return values
    values = values.clamp(max=PIXEL_LOSS_MAX)
    rank = round(quantile * (values.numel() - 1)) + 1
    threshold = min(float(torch.kthvalue(values.detach().flatten(), rank).values), PIXEL_LOSS_MAX)
    keep = values < threshold
    return values[keep] if int(keep.sum()) > min_elements else values


def gradient_loss(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """[N, H, W] depths and valid mask -> the L1 difference of neighbour differences of the masked error,
    summed over both directions and normalised by the valid pixel count (0 without valid pixels)."""
    mask = valid.to(pred.dtype)  # [N, H, W]
    error = torch.where(valid, pred - target, torch.zeros_like(pred))  # [N, H, W]
    grad_x = (error[:, :, 1:] - error[:, :, :-1]).abs() * (mask[:, :, 1:] * mask[:, :, :-1])  # [N, H, W-1]
    grad_y = (error[:, 1:] - error[:, :-1]).abs() * (mask[:, 1:] * mask[:, :-1])  # [N, H-1, W]
    total = grad_x.clamp(max=PIXEL_LOSS_MAX).sum() + grad_y.clamp(max=PIXEL_LOSS_MAX).sum()
    count = mask.sum()
    return total / count if count > 0 else pred.sum() * 0.0


def multi_scale_gradient_loss(pred: Tensor, target: Tensor, valid: Tensor, scales: int) -> Tensor:
    """The mean of `gradient_loss` on the stride-2^k subsampled maps, k = 0..scales-1 ([N, H, W] inputs)."""
    if scales == 0:
        return pred.sum() * 0.0
    terms = []
    for scale in range(scales):
        step = 2**scale
        terms.append(
            gradient_loss(pred[:, ::step, ::step], target[:, ::step, ::step], valid[:, ::step, ::step])
        )
    return torch.stack(terms).mean()


def depth_loss(
    depth: Tensor, conf: Tensor, target: Tensor, valid: Tensor, config: GeometryLossConfig
) -> dict[str, Tensor]:
    """depth, conf, target [B, S, H, W] and valid (bool, same shape) -> {'loss_conf', 'loss_reg', 'loss_grad'}
    (module docstring; target is the normalised ground truth)."""
    if not depth.shape == conf.shape == target.shape == valid.shape:
        raise ValueError(
            f"depth {tuple(depth.shape)}, conf {tuple(conf.shape)}, target {tuple(target.shape)} and valid "
            f"{tuple(valid.shape)} must have one shape"
        )
    if int(valid.sum()) < MIN_VALID_PIXELS:
        zero = depth.sum() * 0.0 + conf.sum() * 0.0
        return {"loss_conf": zero, "loss_reg": zero, "loss_grad": zero}
    error = (depth - target)[valid].abs()  # [n]
    confidence = conf[valid]  # [n]
    weighted = config.conf_gamma * error * confidence - config.conf_alpha * torch.log(confidence)  # [n]
    flat = depth.flatten(0, 1), target.flatten(0, 1), valid.flatten(0, 1)  # each [B*S, H, W]
    return {
        "loss_conf": quantile_filter(weighted, config.valid_quantile).mean(),
        "loss_reg": quantile_filter(error, config.valid_quantile).mean(),
        "loss_grad": multi_scale_gradient_loss(*flat, config.gradient_scales),
    }


def geometry_loss(
    outputs: dict[str, Tensor], targets: SceneTargets, config: GeometryLossConfig
) -> tuple[Tensor, dict[str, Tensor]]:
    """The model's outputs ('pose_enc' [B, S, 9], 'depth' [B, S, H, W, 1], 'depth_conf' [B, S, H, W]) against
    the normalised targets -> (objective, its terms: loss_camera, loss_T, loss_R, loss_FL, loss_depth,
    loss_conf, loss_reg, loss_grad)."""
    camera = camera_loss(outputs["pose_enc"], targets.pose_encoding)
    loss_camera = (
        config.translation_weight * camera["loss_T"]
        + config.rotation_weight * camera["loss_R"]
        + config.fov_weight * camera["loss_FL"]
    )
    depth = depth_loss(outputs["depth"][..., 0], outputs["depth_conf"], targets.depth, targets.valid, config)
    loss_depth = depth["loss_conf"] + depth["loss_reg"] + depth["loss_grad"]
    total = config.camera_weight * loss_camera + config.depth_weight * loss_depth
    return total, {"loss_camera": loss_camera, **camera, "loss_depth": loss_depth, **depth}
