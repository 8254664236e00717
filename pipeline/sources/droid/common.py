"""What the three DROID readers (RLDS, raw folders, LeRobot ports) share: the options, the state and action
spaces, the camera views, the success filter, language selection and the idle-range split.

State spaces (`--state-space`):
  joint      joint_position (7, rad) + gripper_position (1, 0 = open .. 1 = closed)   [default]
  cartesian  cartesian_position (6: x, y, z m; roll, pitch, yaw rad) + gripper_position (1)
Action spaces (`--action-space`), always read from DROID's `action_dict` (raw: `action/*`), never from the
top-level `action` (which in the RLDS release is cartesian_position + gripper, not what its docs say):
  joint_velocity      action_dict/joint_velocity (7) + action_dict/gripper_position (1)  [default]
  joint_position      action_dict/joint_position (7) + action_dict/gripper_position (1)
  cartesian_position  action_dict/cartesian_position (6) + action_dict/gripper_position (1)
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from common.exitcodes import BadInput
from common.typed_cli import NON_NEGATIVE_INT, POSITIVE_INT, ranged
from pipeline.options import (
    CACHE_DTYPE,
    CACHE_RESOLUTION,
    CacheDtype,
    IngestOptions,
    not_content,
)
from pipeline.schema import DatasetSpec, ViewSpec
from pipeline.sources.base import BadEpisode, Camera, Episode
from pipeline.sources.images import parse_image_size, resize_frames  # noqa: F401  (re-exported)

FPS = 15.0
ROBOT_TYPE = "franka_panda"
FORMATS = ("rlds", "raw", "lerobot")
STATE_SPACES = ("joint", "cartesian")
ACTION_SPACES = ("joint_velocity", "joint_position", "cartesian_position")
CARTESIAN_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
# Output view name -> (role, RLDS step key, index among exterior cameras or None for the wrist camera).
VIEWS: dict[str, tuple[str, str, int | None]] = {
    "exterior_1_left": ("third_person", "exterior_image_1_left", 0),
    "exterior_2_left": ("third_person", "exterior_image_2_left", 1),
    "wrist_left": ("wrist", "wrist_image_left", None),
}
LANGUAGE_KEYS = ("language_instruction", "language_instruction_2", "language_instruction_3")


def state_parts(space: str) -> tuple[tuple[str, int], ...]:
    """(DROID observation key, dim) pairs concatenated into the state vector."""
    first = ("joint_position", 7) if space == "joint" else ("cartesian_position", 6)
    return first, ("gripper_position", 1)


def action_parts(space: str) -> tuple[tuple[str, int], ...]:
    """(DROID action_dict key, dim) pairs concatenated into the action vector."""
    return (space, 6 if space == "cartesian_position" else 7), ("gripper_position", 1)


def state_names(space: str) -> tuple[str, ...]:
    if space == "joint":
        return tuple(f"joint_position_{i}" for i in range(7)) + ("gripper_position",)
    return tuple(f"cartesian_{n}" for n in CARTESIAN_NAMES) + ("gripper_position",)


def action_names(space: str) -> tuple[str, ...]:
    if space == "cartesian_position":
        return tuple(f"cartesian_position_{n}" for n in CARTESIAN_NAMES) + ("gripper_position",)
    return tuple(f"{space}_{i}" for i in range(7)) + ("gripper_position",)


@dataclass
class DroidOptions:
    """The DROID options of `pipeline ingest droid`, parsed and loaded once per process."""

    state_space: str = "joint"  # see module doc
    action_space: str = "joint_velocity"  # see module doc
    include_failures: bool = False  # keep episodes whose path has no /success/ component
    annotations: dict[str, list[str]] = field(default_factory=dict)  # episode id -> instructions
    idle_ranges: dict[str, list[tuple[int, int]]] = field(default_factory=dict)  # episode id -> keep ranges
    drop_unlabelled: bool = False  # drop episodes without any instruction instead of keeping them with ""
    limit_episodes: int = 0  # 0 = all; else only the first N input episodes in task order
    image_size: tuple[int, int] | None = None  # resize frames to (H, W); None keeps the native size
    decode_jpeg: bool = False  # RLDS: decode JPEGs (so the writer re-encodes) instead of passing them through
    check_jpeg: bool = (
        True  # RLDS passthrough: strict-decode every JPEG once at ingest (corrupt data = bad episode)
    )
    lerobot_convert_dir: str | None = None  # lerobot: where v2.1 roots get their v3.0 copy (lerobot.py)

    def __post_init__(self) -> None:
        if self.state_space not in STATE_SPACES:
            raise ValueError(f"state_space must be one of {STATE_SPACES}, got {self.state_space!r}")
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {self.action_space!r}")
        if self.limit_episodes < 0:
            raise ValueError(f"limit_episodes must be >= 0, got {self.limit_episodes}")


@dataclasses.dataclass
class DroidIngestOptions(IngestOptions):
    """Ingest DROID: RLDS shards, raw DROID folders, or a LeRobot-format port."""

    format: Annotated[
        Literal[FORMATS] | None,  # type: ignore[valid-type]
        tyro.conf.arg(help_behavior_hint="(default: detected from the files)"),
    ] = None
    """input layout"""
    state_space: Literal[STATE_SPACES] = "joint"  # type: ignore[valid-type]
    """joint: joint_position(7)+gripper; cartesian: cartesian_position(6)+gripper"""
    action_space: Literal[ACTION_SPACES] = "joint_velocity"  # type: ignore[valid-type]
    """action_dict entry (+ gripper_position) used as the action"""
    include_failures: bool = False
    """also ingest episodes whose file_path has no /success/ (default: successes only)"""
    annotations: str | None = None
    """JSON keyed by episode id with language_instruction1..3 (aggregated-annotations-*.json)"""
    idle_ranges: str | None = None
    """JSON of non-idle [start, end) step ranges per episode (droid_sample_ranges_v1_0_1.json); each range
    becomes its own episode; episodes absent from the file are dropped"""
    drop_unlabelled: bool = False
    """drop episodes without any instruction"""
    limit_episodes: NON_NEGATIVE_INT = 0
    """only the first N input episodes (trials); 0 = all"""
    image_size: Annotated[
        str | None, tyro.conf.arg(help_behavior_hint="(default: native for rlds/lerobot, 180x320 for raw)")
    ] = None
    """HxW or 'native' (180x320 is the RLDS release's size)"""
    decode_jpeg: bool = False
    """rlds: decode the JPEGs (re-encoded by the writer) instead of passing them through"""
    no_check_jpeg: bool = False
    """rlds passthrough: skip the strict decode of every JPEG at ingest (corrupt entropy data then reaches the
    shards unnoticed until `pipeline verify` or training decodes it)"""
    raw_group_size: POSITIVE_INT = 32
    """raw: episode folders per task (max)"""
    lerobot_state_key: str | None = None
    """lerobot: column used as the state (override)"""
    lerobot_action_key: str | None = None
    """lerobot: column used as the action (override)"""
    lerobot_convert_dir: str | None = not_content(None)  # where the v2.1 copy lives: same bytes out
    """lerobot: a v2.1 root (IPEC-COMMUNITY/droid_lerobot) is converted to v3.0 by lerobot's converter into
    DIR/<root>-<hash>/ (about the input's size; reused on rerun)"""
    # the dry run's projection of the VGGT cache (the options of `pipeline cache-vggt`): no content
    cache_resolution: ranged(int, 16) = not_content(CACHE_RESOLUTION)
    """dry run: VGGT token budget side, (R/16)^2 patches"""
    cache_frame_stride: POSITIVE_INT = not_content(1)
    """dry run: cache every k-th frame"""
    cache_pooling: POSITIVE_INT = not_content(1)
    """dry run: k x k average pooling of patch tokens"""
    cache_dtype: CacheDtype = not_content(CACHE_DTYPE)
    """dry run: cached value type"""
    cache_view: str = not_content("wrist_left")
    """dry run: target view of the cache"""
    dry_run_sample: POSITIVE_INT = not_content(8)
    """dry run: episodes converted to measure frame sizes"""


def load_annotations(path: str) -> dict[str, list[str]]:
    """aggregated-annotations JSON: {episode_id: {"language_instruction1": str, ...2, ...3}}."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise BadInput(f"--annotations {path}: cannot read JSON ({e})") from None
    if not isinstance(raw, dict):
        raise BadInput(
            f"--annotations {path}: expected an object keyed by episode id, got {type(raw).__name__}"
        )
    out: dict[str, list[str]] = {}
    for ep_id, entry in raw.items():
        if isinstance(entry, str):
            texts = [entry]
        elif isinstance(entry, dict):
            texts = [entry[k] for k in sorted(entry) if k.startswith("language_instruction")]
        else:
            raise BadInput(f"--annotations {path}: episode {ep_id!r}: expected an object, got {entry!r}")
        out[str(ep_id)] = unique_texts(texts)
    return out


def load_idle_ranges(path: str) -> dict[str, list[tuple[int, int]]]:
    """openpi's keep-range JSON: {"<recording_folderpath>--<file_path>": [[start, end], ...]}, end exclusive.
    Keys are normalised with `episode_path_key` so that raw folders and RLDS episodes both find theirs."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise BadInput(f"--idle-ranges {path}: cannot read JSON ({e})") from None
    out: dict[str, list[tuple[int, int]]] = {}
    for key, ranges in raw.items():
        parsed = []
        for r in ranges:
            if not (isinstance(r, list | tuple) and len(r) == 2 and 0 <= int(r[0]) < int(r[1])):
                raise BadInput(f"--idle-ranges {path}: episode {key!r}: bad range {r!r} (need [start, end))")
            parsed.append((int(r[0]), int(r[1])))
        file_path = key.split("--")[-1]
        out[episode_path_key(file_path) or key] = sorted(parsed)
    return out


def options_from_args(args: DroidIngestOptions, fmt: str) -> DroidOptions:
    size_text = args.image_size or ("180x320" if fmt == "raw" else "native")
    return DroidOptions(
        state_space=args.state_space,
        action_space=args.action_space,
        include_failures=args.include_failures,
        annotations=load_annotations(args.annotations) if args.annotations else {},
        idle_ranges=load_idle_ranges(args.idle_ranges) if args.idle_ranges else {},
        drop_unlabelled=args.drop_unlabelled,
        limit_episodes=args.limit_episodes,
        image_size=parse_image_size(size_text),
        decode_jpeg=args.decode_jpeg,
        check_jpeg=not args.no_check_jpeg,
        lerobot_convert_dir=args.lerobot_convert_dir,
    )


def episode_path_key(file_path: str) -> str:
    """`<lab>/<success|failure>/<date>/<timestamp>` of a DROID trajectory path (RLDS file_path, a raw
    trajectory.h5 or its folder), the part shared by every copy of the data; "" when the path has no
    success/failure component."""
    parts = [p for p in file_path.replace("\\", "/").split("/") if p]
    if parts and parts[-1].endswith(".h5"):
        parts = parts[:-1]
    for i in range(len(parts) - 1, 0, -1):
        if parts[i] in ("success", "failure") and i + 2 < len(parts):
            return "/".join(parts[i - 1 : i + 3])
    return ""


def is_success(file_path: str) -> bool:
    return "/success/" in file_path.replace("\\", "/")


def unique_texts(texts) -> list[str]:
    out: list[str] = []
    for t in texts:
        t = t.decode() if isinstance(t, bytes) else str(t)
        t = t.strip()
        if t and t not in out:
            out.append(t)
    return out


def build_spec(opts: DroidOptions, sizes: dict[str, tuple[int, int]], fmt: str) -> DatasetSpec:
    views = tuple(ViewSpec(name, VIEWS[name][0], *sizes[name]) for name in VIEWS)
    return DatasetSpec(
        source="droid",
        fps=FPS,
        robot_type=ROBOT_TYPE,
        views=views,
        state_names=state_names(opts.state_space),
        action_names=action_names(opts.action_space),
        notes={
            "input_format": fmt,
            "state_space": opts.state_space,
            "action_space": opts.action_space,
            "action_source": "action_dict (raw: action/*), not the top-level action",
            "success_filter": "off (failures included)"
            if opts.include_failures
            else "/success/ in file_path",
            "idle_ranges": "each non-idle [start, end) range is its own episode"
            if opts.idle_ranges
            else "none",
            "images": "JPEG passthrough" if fmt == "rlds" and not opts.decode_jpeg else "decoded RGB",
        },
    )


def instructions_for(opts: DroidOptions, ids: list[str], in_file: list[str]) -> list[str]:
    """Annotations JSON first (looked up by each candidate id in order), then the file's own texts."""
    for i in ids:
        if i and i in opts.annotations:
            return unique_texts(opts.annotations[i] + in_file)
    return unique_texts(in_file)


def finish_episode(opts: DroidOptions, ep: Episode, ids: list[str]) -> Iterator[Episode | BadEpisode]:
    """Apply the unlabelled policy and the idle ranges (looked up by the candidate ids) to a full episode."""
    if not ep.instructions:
        if opts.drop_unlabelled:
            return
        ep.instructions = [""]
        ep.metadata["unlabelled"] = True
    ranges = next((opts.idle_ranges[i] for i in ids if i and i in opts.idle_ranges), None)
    if not opts.idle_ranges:
        yield ep
        return
    if ranges is None:
        return  # an idle-range file lists every episode it keeps; absent ones have no usable range
    for start, end in ranges:
        if end > ep.length:
            yield BadEpisode(
                ep.source_file,
                ep.key,
                "idle_ranges",
                f"range [{start}, {end}) exceeds the episode length {ep.length}",
            )
            return
    for start, end in ranges:
        images = {v: frames[start:end] for v, frames in ep.images.items()}
        yield Episode(
            key=f"{ep.key}@{start}-{end}",
            source_file=ep.source_file,
            images=images,
            state=ep.state[start:end],
            action=ep.action[start:end],
            instructions=list(ep.instructions),
            success=ep.success,
            metadata={**ep.metadata, "source_range": [start, end]},
            timestamps_ns=None if ep.timestamps_ns is None else ep.timestamps_ns[start:end],
            cameras={
                v: Camera(
                    intrinsics=None if cam.intrinsics is None else cam.intrinsics[start:end],
                    extrinsics=None if cam.extrinsics is None else cam.extrinsics[start:end],
                )
                for v, cam in (ep.cameras or {}).items()
            },
        )


def pose_matrices(pose: np.ndarray) -> np.ndarray:
    """DROID poses [T, 6] = x, y, z, then extrinsic x-y-z Euler angles in radians (scipy's "xyz", the
    convention of droid/misc/transformations.py) -> 4 x 4 rigid transforms [T, 4, 4] (R = Rz(c) Ry(b) Rx(a))."""
    pose = np.asarray(pose, dtype=np.float64).reshape(-1, 6)  # [T, 6]
    a, b, c = pose[:, 3], pose[:, 4], pose[:, 5]  # [T] each
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    out = np.tile(np.eye(4), (pose.shape[0], 1, 1))  # [T, 4, 4]
    out[:, 0, :3] = np.stack([cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa], axis=1)
    out[:, 1, :3] = np.stack([sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa], axis=1)
    out[:, 2, :3] = np.stack([-sb, cb * sa, cb * ca], axis=1)
    out[:, :3, 3] = pose[:, :3]
    return out


def check_finite(file: str, episode: str, key: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise BadEpisode(file, episode, key, f"non-finite value {arr[idx]} at index {list(idx)}")
