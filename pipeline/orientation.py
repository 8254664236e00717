"""Image orientation, one home for ingest (LIBERO files, robosuite replay) and evaluation (sim_eval).

robosuite / MuJoCo render rows bottom-up (OpenGL), and LIBERO's HDF5 files store the renders that way. A
dataset declares how its frames were turned (`notes.orientation`, docs/format.md):

    upright    raw[::-1]        rows flipped: top-down, no left-right mirror (the format's default)
    rotate180  raw[::-1, ::-1]  rows and columns flipped: the LIBERO evaluation protocol's images

Both act on the last three axes, so a frame [H, W, 3] and a stack [T, H, W, 3] turn alike; each is its own
inverse.
"""

from __future__ import annotations

import numpy as np

ORIENTATIONS = ("upright", "rotate180")
DEFAULT_ORIENTATION = "upright"


def orient(raw: np.ndarray, orientation: str) -> np.ndarray:
    """A render as robosuite returns it ([..., H, W, 3], rows bottom-up) -> `orientation` (a view)."""
    if orientation == "upright":
        return raw[..., ::-1, :, :]
    if orientation == "rotate180":
        return raw[..., ::-1, ::-1, :]
    raise ValueError(f"orientation {orientation!r}; expected one of {ORIENTATIONS}")


def reorient(frames: np.ndarray, source: str, target: str) -> np.ndarray:
    """Frames turned as `source` -> turned as `target` (each orientation is its own inverse, so the raw render
    is `orient(frames, source)`)."""
    if source == target:
        if source not in ORIENTATIONS:
            raise ValueError(f"orientation {source!r}; expected one of {ORIENTATIONS}")
        return frames
    return orient(orient(frames, source), target)
