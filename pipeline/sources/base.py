"""The interface between a recording format and the shard writer.

A source turns its inputs into *tasks* (units of work: usually one input file or one input shard, always
a deterministic list for the same inputs and options) and each task into *episodes*. The ingest driver
partitions tasks across ranks and worker processes, writes every task's episodes into whole-episode
shards, and merges the per-task results into the dataset directory. Sources never write files.
"""

from __future__ import annotations

import dataclasses
import re
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.exitcodes import BadInput
from pipeline.cameras import extrinsics_problem, intrinsics_problem, timestamps_problem
from pipeline.options import IngestOptions
from pipeline.schema import DatasetSpec

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def safe_id(text: str) -> str:
    """A filename-safe fragment of a task id ([A-Za-z0-9_.-])."""
    return _UNSAFE.sub("_", text).strip("_") or "x"


class BadEpisode(Exception):
    """An episode (or a whole input file) cannot be converted.

    Always names the file, the episode (or "-" for the whole file) and the key that was wrong.
    """

    def __init__(self, file: str, episode: str, key: str, message: str):
        self.file, self.episode, self.key, self.message = str(file), str(episode), str(key), message
        super().__init__(f"{self.file}: episode {self.episode}: key {self.key!r}: {message}")

    def __reduce__(self):  # keep all four fields when crossing process boundaries
        return (BadEpisode, (self.file, self.episode, self.key, self.message))

    def to_json(self) -> dict[str, str]:
        return {"file": self.file, "episode": self.episode, "key": self.key, "error": self.message}


@dataclass
class Task:
    """A unit of ingest work. `task_id` must be unique, stable and filename-safe ([A-Za-z0-9_.-])."""

    task_id: str
    paths: tuple[str, ...]
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class Camera:
    """One view's camera, per frame (docs/format.md "Cameras"; pipeline/cameras.py).

    intrinsics: float64 [T, 4] = fx, fy, cx, cy in pixels at the stored (upright) image resolution.
    extrinsics: float64 [T, 4, 4] camera-to-world, OpenCV convention (x right, y down, z forward).
    A source that knows only one of them (raw DROID recordings carry poses, no intrinsics) leaves the other
    None; a Camera with neither is refused.
    """

    intrinsics: np.ndarray | None
    extrinsics: np.ndarray | None


@dataclass
class Episode:
    """One episode, ready to be written.

    images[view]: either uint8 [T, H, W, 3] (RGB, upright) or a list of T already-encoded JPEG byte
    strings (passed through without re-encoding; the writer checks that they decode when verifying).
    depth[view]: ground-truth depth in metres, float [T, H, W] upright like the images (NaN = none), for the
    views whose `ViewSpec.depth` is set.
    state: float32 [T, Ds]; action: float32 [T, Da] (action[t] is the action taken from observation t).
    """

    key: str  # unique within the dataset, e.g. "libero_spatial/pick_x_demo.hdf5:demo_3"
    source_file: str
    images: dict[str, Any]
    state: np.ndarray
    action: np.ndarray
    instructions: list[str]  # first one is the training task string
    success: bool = True
    metadata: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable extras (extrinsics, ...)
    depth: dict[str, np.ndarray] | None = None  # view -> float [T, H, W] metres, the spec's depth views
    # frame t's time in integer nanoseconds (docs/format.md "Frame times"), where the source has one: bags the
    # grid time, LeRobot its `timestamp`, fixed-rate sources round(t * 1e9 / fps)
    timestamps_ns: np.ndarray | None = None  # int64 [T]
    cameras: dict[str, Camera] | None = None  # view -> per-frame intrinsics / extrinsics, where known

    @property
    def length(self) -> int:
        return int(self.action.shape[0])


class Source(ABC):
    """Base class of recording formats. Subclasses set `name` and implement the three abstract methods."""

    name: str = ""
    # the options of `pipeline ingest <name>`: IngestOptions or a subclass with the format's own fields
    # (fields that do not change the bytes written are marked with pipeline.options.not_content)
    options: type[IngestOptions] = IngestOptions

    def __init__(self, args: IngestOptions):
        self.args = args

    def dry_run_report(self, srcs: list[str]) -> str:
        """Projected sizes of ingesting `srcs` (`pipeline ingest <name> --dry-run`); a source without a
        projection refuses with exit 2."""
        raise BadInput(f"--dry-run is not supported for {self.name}")

    @abstractmethod
    def tasks(self, srcs: list[str]) -> list[Task]:
        """Enumerate the work (deterministic order). Raise BadEpisode for unreadable inputs."""

    @abstractmethod
    def spec(self, task: Task) -> DatasetSpec:
        """The dataset spec the episodes of this task follow (must agree across tasks)."""

    @abstractmethod
    def episodes(self, task: Task) -> Iterator[Episode | BadEpisode]:
        """Yield the task's episodes in a deterministic order; yield (not raise) a BadEpisode for a bad
        episode so that --skip-bad can continue with the next one; raise BadEpisode for a bad file."""


def check_episode(ep: Episode, spec: DatasetSpec) -> None:
    """Validate shapes, dtypes and finiteness; raise BadEpisode naming the offending key."""
    f, e = ep.source_file, ep.key
    T = ep.action.shape[0] if ep.action.ndim >= 1 else 0
    if T == 0:
        raise BadEpisode(f, e, "action", "episode is empty (0 steps)")
    if ep.action.ndim != 2 or ep.action.shape[1] != len(spec.action_names):
        raise BadEpisode(
            f, e, "action", f"expected shape [T, {len(spec.action_names)}], got {list(ep.action.shape)}"
        )
    if ep.state.ndim != 2 or ep.state.shape[1] != len(spec.state_names):
        raise BadEpisode(
            f, e, "state", f"expected shape [T, {len(spec.state_names)}], got {list(ep.state.shape)}"
        )
    if ep.state.shape[0] != T:
        raise BadEpisode(f, e, "state", f"length {ep.state.shape[0]} != action length {T}")
    for key, arr in (("action", ep.action), ("state", ep.state)):
        bad = ~np.isfinite(arr)
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise BadEpisode(f, e, key, f"non-finite value {arr[t, d]} at step {t}, dim {d}")
    for view in spec.views:
        if view.name not in ep.images:
            raise BadEpisode(f, e, f"images.{view.name}", "view missing")
        frames = ep.images[view.name]
        n = len(frames)
        if n != T:
            raise BadEpisode(f, e, f"images.{view.name}", f"{n} frames != action length {T}")
        if isinstance(frames, np.ndarray) and (
            frames.dtype != np.uint8 or frames.shape[1:] != (view.height, view.width, 3)
        ):
            raise BadEpisode(
                f,
                e,
                f"images.{view.name}",
                f"expected uint8 [T, {view.height}, {view.width}, 3], got {frames.dtype} {list(frames.shape)}",
            )
        depth = (ep.depth or {}).get(view.name)
        if view.depth and depth is None:
            raise BadEpisode(f, e, f"depth.{view.name}", "ground-truth depth missing (the dataset has it)")
        if not view.depth and depth is not None:
            raise BadEpisode(f, e, f"depth.{view.name}", "depth given for a view the spec declares without")
        if depth is not None and np.shape(depth) != (T, view.height, view.width):
            raise BadEpisode(
                f,
                e,
                f"depth.{view.name}",
                f"expected [T={T}, {view.height}, {view.width}], got {list(np.shape(depth))}",
            )
    _check_cameras(ep, spec, T)
    _check_declared(f, e, "timestamps_ns", spec.timestamps, ep.timestamps_ns is not None, "frame times")
    if ep.timestamps_ns is not None:
        problem = timestamps_problem(ep.timestamps_ns, T)
        if problem:
            raise BadEpisode(f, e, "timestamps_ns", problem)


def declare_features(spec: DatasetSpec, ep: Episode) -> DatasetSpec:
    """`spec` with the optional per-frame features that `ep` carries declared (frame times, each view's
    intrinsics / extrinsics), besides those the source declared itself. The ingest driver declares them from
    a task's first episode; `check_episode` then holds every episode of the task to that spec."""
    cameras = ep.cameras or {}

    def view(v):
        cam = cameras.get(v.name)
        return dataclasses.replace(
            v,
            intrinsics=v.intrinsics or (cam is not None and cam.intrinsics is not None),
            extrinsics=v.extrinsics or (cam is not None and cam.extrinsics is not None),
        )

    return dataclasses.replace(
        spec,
        views=tuple(view(v) for v in spec.views),
        timestamps=spec.timestamps or ep.timestamps_ns is not None,
    )


def _check_declared(f: str, e: str, key: str, declared: bool, given: bool, what: str) -> None:
    if declared and not given:
        raise BadEpisode(f, e, key, f"{what} missing (the dataset has them)")
    if given and not declared:
        raise BadEpisode(f, e, key, f"{what} given, the dataset declares none (every episode needs the same)")


def _check_cameras(ep: Episode, spec: DatasetSpec, T: int) -> None:
    f, e = ep.source_file, ep.key
    cameras = ep.cameras or {}
    names = {v.name for v in spec.views}
    for name in cameras:
        if name not in names:
            raise BadEpisode(
                f, e, f"cameras.{name}", f"camera of a view the dataset lacks (views {sorted(names)})"
            )
    for view in spec.views:
        cam = cameras.get(view.name)
        if cam is not None and cam.intrinsics is None and cam.extrinsics is None:
            raise BadEpisode(f, e, f"cameras.{view.name}", "a camera with neither intrinsics nor extrinsics")
        for part, declared, check in (
            ("intrinsics", view.intrinsics, intrinsics_problem),
            ("extrinsics", view.extrinsics, extrinsics_problem),
        ):
            value = None if cam is None else getattr(cam, part)
            key = f"cameras.{view.name}.{part}"
            _check_declared(f, e, key, declared, value is not None, part)
            if value is not None:
                problem = check(value, T)
                if problem:
                    raise BadEpisode(f, e, key, problem)
