"""Typed descriptions of a dataset directory (see docs/format.md).

Every JSON file of a dataset directory is produced from these dataclasses, written with sorted keys so
that a rerun gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.contract import VIEW_ROLES

IMAGE_ENCODINGS = ("jpeg", "raw")
OPTIONAL_VIEW_FEATURES = ("depth", "intrinsics", "extrinsics")  # ViewSpec flags written only when true

DESCRIPTOR_FILE = "dataset.json"
MANIFEST_FILE = "manifest.json"
EPISODES_FILE = "episodes.jsonl"
STATS_FILE = "stats.json"
REPORT_FILE = "ingest_report.json"
SHARD_DIR = "shards"
CACHE_DIR = "caches"


class FormatError(ValueError):
    """A dataset directory (or a file in it) does not follow docs/format.md."""


@dataclass(frozen=True)
class ViewSpec:
    """One camera stream of the dataset."""

    name: str  # key suffix: observation.images.<name>
    role: str  # "wrist" | "third_person"
    height: int
    width: int
    depth: bool = False  # the shards also hold this view's ground-truth depth (docs/format.md "Depth")
    # the shards also hold this view's per-frame camera (docs/format.md "Cameras"): fx, fy, cx, cy / pose
    intrinsics: bool = False
    extrinsics: bool = False

    def __post_init__(self) -> None:
        if self.role not in VIEW_ROLES:
            raise ValueError(f"view {self.name!r}: role must be one of {VIEW_ROLES}, got {self.role!r}")
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"view {self.name!r}: bad resolution {self.height}x{self.width}")


@dataclass(frozen=True)
class DatasetSpec:
    """What a source declares about the episodes it yields (identical for every episode of a dataset)."""

    source: str  # "libero", "robosuite", "droid", ...
    fps: float
    robot_type: str
    views: tuple[ViewSpec, ...]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    notes: dict[str, Any] = field(default_factory=dict)  # conversions applied (flip, pairing, ...)
    timestamps: bool = False  # the shards also hold every frame's time (docs/format.md "Frame times")

    def view(self, name: str) -> ViewSpec:
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(f"no view {name!r}; views are {[v.name for v in self.views]}")

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        # the optional features are written only when set: datasets without them keep their bytes
        for view in out["views"]:
            for feature in OPTIONAL_VIEW_FEATURES:
                if not view[feature]:
                    del view[feature]
        if not out["timestamps"]:
            del out["timestamps"]
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> DatasetSpec:
        return cls(
            source=d["source"],
            fps=float(d["fps"]),
            robot_type=d["robot_type"],
            views=tuple(ViewSpec(**v) for v in d["views"]),
            state_names=tuple(d["state_names"]),
            action_names=tuple(d["action_names"]),
            notes=dict(d.get("notes", {})),
            timestamps=bool(d.get("timestamps", False)),
        )


def dumps(obj: Any, compact: bool = False) -> bytes:
    """Canonical JSON bytes: sorted keys, fixed whitespace, trailing newline (compact: one line)."""
    if compact:
        text = json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    else:
        text = json.dumps(obj, sort_keys=True, indent=1, ensure_ascii=False, allow_nan=False)
    return (text + "\n").encode()


def load_json(path: Path | str, fs=None) -> Any:
    try:
        if fs is None:
            with open(path, "rb") as f:
                return json.loads(f.read())
        with fs.open(path, "rb") as f:
            return json.loads(f.read())
    except FileNotFoundError:
        raise FormatError(
            f"{path}: missing (is this a dataset directory written by `pipeline ingest`?)"
        ) from None
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: not valid JSON ({e})") from e
