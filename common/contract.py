"""The cross-stage contract: the names and numbers more than one stage relies on, each defined here once.

Every stage imports them from here (docs/design_notes.md, "What moved where"): the batch keys the loader
writes and the model, the LeRobot plugin and the simulator adapter read; the view roles of the dataset spec
and the world model's targets; the parameter dtype names of the model and the trainer; the VGGT-Omega token
layout the encoder port, the cache stage and the world model share; the LIBERO names the sources, the
evaluation and the main job use; and the cache id, built by `pipeline cache-vggt` and read back from
folder names by the scripts. This module imports nothing of the project (tests/test_import_graph.py).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# Batch keys: LeRobot's names (a window of the loader, an observation of the simulator, a LeRobot batch).
IMAGE_PREFIX = "observation.images."  # + view name: uint8 [H, W, 3] per view
STATE_KEY = "observation.state"  # float32 [Ds]
ACTION_KEY = "action"  # float32 [T, Da] (a chunk of T steps in a training window)


def image_key(view: str) -> str:
    """The batch key of view `view`'s image: observation.images.<view>."""
    return IMAGE_PREFIX + view


# View roles of the dataset spec (every view has one); the world model's target view is one of them.
WRIST, THIRD_PERSON = "wrist", "third_person"
VIEW_ROLES = (WRIST, THIRD_PERSON)

# Parameter / mixed-precision dtype names of the model config and the trainer (torch attribute names).
DTYPES = ("float32", "bfloat16")

# VGGT-Omega token layout: per frame 1 camera token + 16 register tokens ("special" tokens, first), then one
# patch token per 16 x 16 pixel patch; the released model is trained at 512 px (the token budget side).
VGGT_CAMERA_TOKENS = 1
VGGT_REGISTER_TOKENS = 16
VGGT_SPECIAL_TOKENS = VGGT_CAMERA_TOKENS + VGGT_REGISTER_TOKENS  # 17: cached with the patch tokens
VGGT_PATCH_SIZE = 16
VGGT_RESOLUTION = 512

# LIBERO in robosuite: the two cameras of the benchmark and the official evaluation init states per task.
LIBERO_AGENTVIEW = "agentview"  # the third-person camera
LIBERO_WRIST = "robot0_eye_in_hand"  # the wrist camera
LIBERO_INIT_STATES = 50  # official init states per task (trials beyond it reuse them: trial % 50)


# The encoder names a cache id starts with: the VGGT-Omega model of a checkpoint, the embedded random-init one.
VGGT_ENCODER = "vggt-omega"
EMBEDDED_ENCODER = "vggt-omega-embedded"


@dataclass(frozen=True)
class CacheId:
    """The name of a token cache folder (`DIR/caches/<cache id>`): what decides its content, readable."""

    encoder: str  # VGGT_ENCODER or EMBEDDED_ENCODER
    weights: str  # the first 12 hex digits of the weights' sha256
    layers: tuple[int, ...]  # aggregator layers, stored in this order
    resolution: int  # token budget side
    target_view: str  # the view whose tokens are cached
    pool: int  # k x k patch pooling
    frame_stride: int  # every k-th frame
    dtype: str  # stored value type


_CACHE_ID = re.compile(
    r"(?P<encoder>.+)-(?P<weights>[0-9a-f]+)-L(?P<layers>\d+(?:\+\d+)*)-r(?P<resolution>\d+)-"
    r"(?P<target_view>.+)-pool(?P<pool>\d+)-s(?P<frame_stride>\d+)-(?P<dtype>[A-Za-z0-9]+)"
)


def build_cache_id(cid: CacheId) -> str:
    """<encoder>-<weights>-L<layer>[+<layer>...]-r<resolution>-<view>-pool<k>-s<stride>-<dtype>."""
    layers = "+".join(map(str, cid.layers))
    return (
        f"{cid.encoder}-{cid.weights}-L{layers}-r{cid.resolution}-{cid.target_view}-pool{cid.pool}"
        f"-s{cid.frame_stride}-{cid.dtype}"
    )


def parse_cache_id(name: str) -> CacheId | None:
    """The CacheId a folder name spells (the inverse of build_cache_id), or None when the name is not a
    cache id (another folder beside the caches)."""
    m = _CACHE_ID.fullmatch(name)
    if m is None:
        return None
    return CacheId(
        encoder=m["encoder"],
        weights=m["weights"],
        layers=tuple(int(x) for x in m["layers"].split("+")),
        resolution=int(m["resolution"]),
        target_view=m["target_view"],
        pool=int(m["pool"]),
        frame_stride=int(m["frame_stride"]),
        dtype=m["dtype"],
    )
