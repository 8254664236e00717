"""Official VGGT-Omega image preprocessing ("balanced" mode of `vggt_omega.utils.load_fn`).

1. Centre-crop the aspect ratio (height / width) into [0.5, 2].
2. Resize (PIL bicubic) so that the patch grid has about (image_resolution / patch_size)**2 cells with the
   image's aspect ratio: w = round(sqrt(N / aspect)), h = round(N / sqrt(N / aspect)) patches. The product
   is within rounding of N, not a hard cap (DROID 180x320 at 512 gives 24 x 43 = 1032 patches).
3. Views of different output shapes are padded (centred, white = 1.0) to a common size.

Outputs are float32 [S, 3, H, W] in [0, 1]; mean/std normalisation happens inside the aggregator.
`preprocess_depth` and `preprocess_intrinsics` take a view's ground-truth depth and camera through the same
crop, resize and padding, so they describe the model's input image (encoder pretraining, the probe).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from common.contract import VGGT_PATCH_SIZE, VGGT_RESOLUTION

MIN_ASPECT = 0.5
MAX_ASPECT = 2.0


def aspect_crop_box(height: int, width: int) -> tuple[int, int, int, int]:
    """-> (top, left, crop_height, crop_width) of the centre crop into aspect [0.5, 2]."""
    aspect = height / max(width, 1)
    if aspect < MIN_ASPECT:
        crop_width = min(width, max(1, round(height / MIN_ASPECT)))
        return 0, max((width - crop_width) // 2, 0), height, crop_width
    if aspect > MAX_ASPECT:
        crop_height = min(height, max(1, round(width * MAX_ASPECT)))
        return max((height - crop_height) // 2, 0), 0, crop_height, width
    return 0, 0, height, width


def balanced_target_shape(
    height: int, width: int, image_resolution: int = VGGT_RESOLUTION, patch_size: int = VGGT_PATCH_SIZE
) -> tuple[int, int]:
    """Output (H, W) in pixels, multiples of `patch_size`, for an (already aspect-cropped) input size."""
    if image_resolution <= 0 or patch_size <= 0 or image_resolution % patch_size:
        raise ValueError(
            f"image_resolution={image_resolution} must be a positive multiple of patch_size={patch_size}"
        )
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    token_budget = (image_resolution // patch_size) ** 2
    aspect = height / max(width, 1)
    w_patches = math.sqrt(token_budget / aspect)
    h_patches = token_budget / w_patches
    return max(1, round(h_patches)) * patch_size, max(1, round(w_patches)) * patch_size


def preprocessed_shape(
    height: int, width: int, image_resolution: int = VGGT_RESOLUTION, patch_size: int = VGGT_PATCH_SIZE
) -> tuple[int, int]:
    """Output (H, W) for a raw image of `height` x `width` (crop, then balanced resize)."""
    _, _, crop_h, crop_w = aspect_crop_box(height, width)
    return balanced_target_shape(crop_h, crop_w, image_resolution, patch_size)


def preprocess_image(
    image: np.ndarray, image_resolution: int = VGGT_RESOLUTION, patch_size: int = VGGT_PATCH_SIZE
) -> Tensor:
    """uint8 [H, W, 3] RGB -> float32 [3, h, w] in [0, 1] (crop + PIL bicubic resize)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 [H, W, 3] RGB image, got {image.dtype} {image.shape}")
    top, left, crop_h, crop_w = aspect_crop_box(image.shape[0], image.shape[1])
    cropped = image[top : top + crop_h, left : left + crop_w]  # [h0, w0, 3]
    target_h, target_w = balanced_target_shape(crop_h, crop_w, image_resolution, patch_size)
    resized = Image.fromarray(np.ascontiguousarray(cropped)).resize(
        (target_w, target_h), Image.Resampling.BICUBIC
    )
    array = np.asarray(resized, dtype=np.float32) / 255.0  # [h, w, 3]
    return torch.from_numpy(array).permute(2, 0, 1).contiguous()  # [3, h, w]


def padding_offsets(shape: tuple[int, int], padded: tuple[int, int]) -> tuple[int, int]:
    """(top, left) offset of an image of `shape` inside the centred padding to `padded` (preprocess_views)."""
    return (padded[0] - shape[0]) // 2, (padded[1] - shape[1]) // 2


def preprocess_depth(
    depth: np.ndarray, image_resolution: int, patch_size: int, padded: tuple[int, int]
) -> np.ndarray:
    """Depth [H, W] of a raw view (metres, NaN = none) -> float32 `padded` [h, w] in the model's input frame:
    `preprocess_image`'s centre crop and resize (nearest, so no depths are blended across edges) and
    `preprocess_views`' centred padding (NaN there)."""
    import cv2

    top, left, crop_h, crop_w = aspect_crop_box(*depth.shape)
    target_h, target_w = balanced_target_shape(crop_h, crop_w, image_resolution, patch_size)
    cropped = np.ascontiguousarray(depth[top : top + crop_h, left : left + crop_w], dtype=np.float32)
    resized = cv2.resize(cropped, (target_w, target_h), interpolation=cv2.INTER_NEAREST)  # [h0, w0]
    out = np.full(padded, np.nan, dtype=np.float32)
    pad_top, pad_left = padding_offsets((target_h, target_w), padded)
    out[pad_top : pad_top + target_h, pad_left : pad_left + target_w] = resized
    return out


def preprocess_intrinsics(
    intrinsics: np.ndarray,
    height: int,
    width: int,
    image_resolution: int,
    patch_size: int,
    padded: tuple[int, int],
) -> np.ndarray:
    """Pinhole intrinsics [..., 4] = fx, fy, cx, cy of a raw `height` x `width` view -> K [..., 3, 3]
    (float64) of the model's input image, pixel centres at integer coordinates (the shards' convention): the
    centre crop shifts the principal point, the resize scales by target / crop size per axis with the image's
    edges kept on the edges (u' + 0.5 = s (u + 0.5)), the centred padding shifts it again."""
    values = np.asarray(intrinsics, dtype=np.float64)
    if values.shape[-1] != 4:
        raise ValueError(f"expected intrinsics [..., 4] (fx, fy, cx, cy), got shape {values.shape}")
    top, left, crop_h, crop_w = aspect_crop_box(height, width)
    target_h, target_w = balanced_target_shape(crop_h, crop_w, image_resolution, patch_size)
    pad_top, pad_left = padding_offsets((target_h, target_w), padded)
    scale_x, scale_y = target_w / crop_w, target_h / crop_h
    fx, fy, cx, cy = np.moveaxis(values, -1, 0)  # each [...]
    out = np.zeros((*values.shape[:-1], 3, 3), dtype=np.float64)
    out[..., 0, 0] = fx * scale_x
    out[..., 1, 1] = fy * scale_y
    out[..., 0, 2] = (cx - left + 0.5) * scale_x - 0.5 + pad_left
    out[..., 1, 2] = (cy - top + 0.5) * scale_y - 0.5 + pad_top
    out[..., 2, 2] = 1.0
    return out


def preprocess_views(
    images: Sequence[np.ndarray], image_resolution: int = VGGT_RESOLUTION, patch_size: int = VGGT_PATCH_SIZE
) -> Tensor:
    """S uint8 [H, W, 3] views of one timestep -> float32 [S, 3, H', W'] (white-padded to a common size)."""
    if len(images) == 0:
        raise ValueError("preprocess_views needs at least one image")
    views = [preprocess_image(image, image_resolution, patch_size) for image in images]
    max_h = max(v.shape[1] for v in views)
    max_w = max(v.shape[2] for v in views)
    padded = []
    for view in views:
        pad_top, pad_left = padding_offsets((view.shape[1], view.shape[2]), (max_h, max_w))
        pad_h, pad_w = max_h - view.shape[1], max_w - view.shape[2]
        padding = (pad_left, pad_w - pad_left, pad_top, pad_h - pad_top)  # left, right, top, bottom
        padded.append(torch.nn.functional.pad(view, padding, value=1.0))  # [3, H', W']
    return torch.stack(padded)  # [S, 3, H', W']
