"""Frame helpers every source shares: the `--image-size HxW|native` option and the resize it implies."""

from __future__ import annotations

import re

import numpy as np

from common.exitcodes import BadInput

_SIZE = re.compile(r"^(\d+)x(\d+)$")


def parse_image_size(text: str) -> tuple[int, int] | None:
    """ "HxW" -> (H, W); "native" -> None (keep the recording's resolution)."""
    if text == "native":
        return None
    m = _SIZE.match(text)
    if not m or int(m.group(1)) <= 0 or int(m.group(2)) <= 0:
        raise BadInput(f"--image-size: expected HxW (e.g. 180x320) or 'native', got {text!r}")
    return int(m.group(1)), int(m.group(2))


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """uint8 [T, h, w, 3] -> [T, H, W, 3] with area interpolation (no-op when size is None or equal)."""
    if size is None or frames.shape[1:3] == size:
        return frames
    import cv2

    height, width = size
    return np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA) for f in frames])


def resize(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """uint8 [h, w, 3] -> [height, width, 3]; INTER_AREA when shrinking, INTER_LINEAR when enlarging."""
    import cv2

    in_h, in_w, _ = img.shape
    if (in_h, in_w) == (height, width):
        return img
    shrink = height * width < in_h * in_w
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
