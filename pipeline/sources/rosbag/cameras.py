"""Cameras of a bag: sensor_msgs/msg/CameraInfo -> intrinsics, tf / tf_static -> extrinsics (docs/format.md).

A camera with a `camera_info` topic gets intrinsics; with the map's `tf`, every camera gets extrinsics. Both
are looked up at the chosen image message's stamp (the time the frame was exposed, in the camera's time
source), not at the grid time.

Intrinsics: fx, fy, cx, cy from K (row-major 3x3; `k` in ROS 2, `K` in ROS 1) of the latest camera_info at
or before the image (a calibration holds until the next one; an image before the first camera_info has
none). K describes the image as recorded (image_raw: distorted; the distortion is neither applied nor
stored). The camera_info's width x height must be the image's; binning and a region of interest are refused.
When `--image-size` resizes, they are scaled to the stored size (pipeline.cameras.scale_intrinsics).

Extrinsics: the camera-to-world 4x4 of the camera's frame (the image's header.frame_id, or the map's
`frame`) in tf.world_frame, composed along the tf tree (parent <- child transforms). ROS optical frames
(REP 103: x right, y down, z forward) have OpenCV's axes, so the pose of the optical frame is the stored
extrinsic as is. A transform on the static topic holds for all time (the last one per child); one on the
timed topic is interpolated between its messages at or before and after the time (translation linear,
rotation spherical-linear), both within tf.max_age_s (a message exactly at the time alone), as tf2's
lookupTransform; a time outside a transform's messages has no pose (the frame is dropped).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from pipeline.cameras import scale_intrinsics

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")


class CameraError(ValueError):
    """Unusable calibration or tf data; the caller adds the file and topic."""


def intrinsics(msg: Any) -> tuple[np.ndarray, tuple[int, int]]:
    """One CameraInfo -> (float64 [4] fx, fy, cx, cy; (height, width) it was calibrated at)."""
    k = getattr(msg, "k", None)
    if k is None:
        k = getattr(msg, "K", None)
    k = np.asarray(k if k is not None else [], dtype=np.float64).reshape(-1)
    if k.size != 9:
        raise CameraError(f"K has {k.size} values, expected 9 (row-major 3x3)")
    fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    if not (np.isfinite(k).all() and fx > 0 and fy > 0):
        raise CameraError(f"K = {k.tolist()} is not a calibration (fx, fy > 0; uncalibrated cameras send 0)")
    height, width = int(msg.height), int(msg.width)
    bins = [int(getattr(msg, b, 0) or 0) for b in ("binning_x", "binning_y")]
    if any(b > 1 for b in bins):
        raise CameraError(f"binning {bins} is not supported (only full-resolution images)")
    roi = getattr(msg, "roi", None)
    if roi is not None:
        x, y, w, h = (int(getattr(roi, f, 0) or 0) for f in ("x_offset", "y_offset", "width", "height"))
        if (w or h) and (x, y, w, h) != (0, 0, width, height):
            raise CameraError(f"a region of interest {(x, y, w, h)} is not supported (only full images)")
    return np.array([fx, fy, cx, cy]), (height, width)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions x, y, z, w [..., 4] -> rotation matrices [..., 3, 3]."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical-linear interpolation of unit quaternions [K, 4] at fractions w [K] (the shorter arc)."""
    dot = np.sum(q0 * q1, -1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    close = sin < 1e-9  # (nearly) the same rotation: linear, then normalised
    safe = np.where(close, 1.0, sin)
    a = np.where(close, 1 - w, np.sin((1 - w) * theta) / safe)
    b = np.where(close, w, np.sin(w * theta) / safe)
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@dataclasses.dataclass
class _Edge:
    """parent <- child: its transforms by stamp (a static edge has one, valid at every time)."""

    parent: str
    static: bool
    times: np.ndarray  # int64 [M] sorted, distinct
    translation: np.ndarray  # float64 [M, 3]
    rotation: np.ndarray  # float64 [M, 4] unit x, y, z, w


def _frame(name: Any) -> str:
    return str(name).lstrip("/")  # tf2 drops the leading slash of ROS 1 frame ids


class TfTree:
    """The transforms of a bag's tf topics, looked up like tf2 (module doc)."""

    def __init__(self, static_msgs: list[Any], timed_msgs: list[Any], stamp_of):
        """`*_msgs`: TFMessages; stamp_of(TransformStamped) -> its header stamp in ns."""
        rows: dict[tuple[str, bool], list[tuple[int, str, np.ndarray, np.ndarray]]] = {}
        for static, msgs in ((True, static_msgs), (False, timed_msgs)):
            for msg in msgs:
                for tr in msg.transforms:
                    child, parent = _frame(tr.child_frame_id), _frame(tr.header.frame_id)
                    t, r = tr.transform.translation, tr.transform.rotation
                    q = np.array([r.x, r.y, r.z, r.w], dtype=np.float64)
                    norm = float(np.linalg.norm(q))
                    if not np.isfinite(q).all() or norm < 1e-6:
                        raise CameraError(
                            f"transform {parent} <- {child}: rotation {q.tolist()} is not a quaternion"
                        )
                    vec = np.array([t.x, t.y, t.z], dtype=np.float64)
                    if not np.isfinite(vec).all():
                        raise CameraError(
                            f"transform {parent} <- {child}: translation {vec.tolist()} is not finite"
                        )
                    rows.setdefault((child, static), []).append((stamp_of(tr), parent, vec, q / norm))
        self.edges: dict[str, _Edge] = {}
        for (child, static), items in sorted(rows.items()):
            if child in self.edges:
                raise CameraError(f"frame {child!r} has transforms on both the static and the timed topic")
            parents = sorted({p for _, p, _, _ in items})
            if len(parents) > 1:
                raise CameraError(f"frame {child!r} has several parents {parents} (tf is a tree)")
            items = sorted(items, key=lambda x: x[0])  # stable: the later message wins among equal stamps
            if static:
                items = items[-1:]
            times = np.array([x[0] for x in items], dtype=np.int64)
            last = np.append(times[1:] != times[:-1], True)  # one transform per stamp: the last written
            self.edges[child] = _Edge(
                parents[0],
                static,
                times[last],
                np.stack([x[2] for x in items])[last],
                np.stack([x[3] for x in items])[last],
            )

    def frames(self) -> list[str]:
        return sorted(set(self.edges) | {e.parent for e in self.edges.values()})

    def _chain(self, frame: str) -> list[str]:
        """frame, its parent, ..., the root."""
        chain = [frame]
        while chain[-1] in self.edges:
            chain.append(self.edges[chain[-1]].parent)
            if len(chain) > len(self.edges) + 1:
                raise CameraError(f"the tf tree has a cycle through {chain[-1]!r}")
        return chain

    def lookup(
        self, world: str, frame: str, times: np.ndarray, max_age_ns: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pose of `frame` in `world` (4x4 camera-to-world) at each time: (float64 [K, 4, 4], ok bool [K])."""
        world, frame = _frame(world), _frame(frame)
        known = self.frames()
        for name, what in ((world, "tf.world_frame"), (frame, "camera frame")):
            if name not in known:
                raise CameraError(f"{what} {name!r} is not in the tf tree; its frames: {known}")
        up, down = self._chain(frame), self._chain(world)
        common = next((f for f in up if f in down), None)
        if common is None:
            raise CameraError(
                f"frames {frame!r} and {world!r} are not connected (roots {up[-1]!r}, {down[-1]!r})"
            )
        pose_frame, ok_frame = self._to_ancestor(up[: up.index(common)], times, max_age_ns)
        pose_world, ok_world = self._to_ancestor(down[: down.index(common)], times, max_age_ns)
        return np.linalg.inv(pose_world) @ pose_frame, ok_frame & ok_world

    def _to_ancestor(
        self, path: list[str], times: np.ndarray, max_age_ns: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The product parent <- ... <- path[0] over the edges of `path` at each time."""
        pose = np.broadcast_to(np.eye(4), (len(times), 4, 4)).copy()
        ok = np.ones(len(times), dtype=bool)
        for child in path:
            edge_pose, edge_ok = self._edge_at(self.edges[child], times, max_age_ns)
            pose = edge_pose @ pose
            ok &= edge_ok
        return pose, ok

    @staticmethod
    def _edge_at(edge: _Edge, times: np.ndarray, max_age_ns: int) -> tuple[np.ndarray, np.ndarray]:
        n = len(times)
        i0: np.ndarray
        i1: np.ndarray
        w: np.ndarray
        if edge.static:
            i0 = i1 = np.zeros(n, dtype=np.int64)
            w, ok = np.zeros(n), np.ones(n, dtype=bool)
        else:
            before = np.searchsorted(edge.times, times, side="right") - 1
            last = len(edge.times) - 1
            i0 = np.clip(before, 0, last)
            exact = (before >= 0) & (edge.times[i0] == times)
            i1 = np.where(exact, i0, np.clip(before + 1, 0, last))
            both = (before >= 0) & (exact | (before + 1 <= last))
            t0, t1 = edge.times[i0], edge.times[i1]
            ok = both & (times - t0 <= max_age_ns) & (t1 - times <= max_age_ns)
            w = np.where(ok & ~exact, (times - t0) / np.where(t1 > t0, t1 - t0, 1), 0.0)
        pose = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        pose[:, :3, :3] = quaternion_matrix(slerp(edge.rotation[i0], edge.rotation[i1], w))
        pose[:, :3, 3] = (1 - w)[:, None] * edge.translation[i0] + w[:, None] * edge.translation[i1]
        return pose, ok


def frame_id(msg: Any) -> str:
    """An image message's frame id (header.frame_id; foxglove images: frame_id)."""
    header = getattr(msg, "header", None)
    name = getattr(header, "frame_id", None) if header is not None else getattr(msg, "frame_id", None)
    if not name:
        raise CameraError("the image has no frame_id; give the camera's `frame:` in the topic map")
    return _frame(name)


def transform_stamp(tr: Any) -> int:
    """A TransformStamped's header stamp in ns (0 allowed: static broadcasters often leave it unset)."""
    stamp = tr.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(getattr(stamp, "nanosec", getattr(stamp, "nsec", 0)))


def info_at(info_times: np.ndarray, image_times: np.ndarray, index: np.ndarray) -> np.ndarray:
    """The camera_info message at or before each grid frame's chosen image (`index` [N], -1: none): int64
    [N], -1 where there is none."""
    stamps = image_times[np.maximum(index, 0)]
    found = np.searchsorted(info_times, stamps, side="right") - 1
    return np.where(index >= 0, found, -1).astype(np.int64)


def poses_at(
    image_times: np.ndarray,
    image_msgs: list[Any],
    index: np.ndarray,
    tree: TfTree,
    world: str,
    frame: str | None,
    max_age_ns: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The camera-to-world pose of each grid frame's chosen image (`index` [N], -1: none) at its stamp, in
    `frame` (None: the image's frame_id): (float64 [N, 4, 4], NaN where unknown; ok bool [N])."""
    n = len(index)
    chosen = index >= 0
    stamps = image_times[np.maximum(index, 0)]
    extrinsics = np.full((n, 4, 4), np.nan)
    ok = np.zeros(n, dtype=bool)
    names = np.array(
        [frame or frame_id(image_msgs[j]) if j >= 0 else "" for j in index.tolist()], dtype=object
    )
    for name in sorted(set(names[chosen].tolist())):
        rows = chosen & (names == name)
        extrinsics[rows], ok[rows] = tree.lookup(world, name, stamps[rows], max_age_ns)
    return extrinsics, ok


def view_intrinsics(
    info_msgs: list[Any], info_index: np.ndarray, native: list[tuple[int, int]], stored: tuple[int, int]
) -> np.ndarray:
    """fx, fy, cx, cy [K, 4] of the kept frames at the stored size; `native` [K] is each image's recorded
    (H, W), which its camera_info must have been calibrated at."""
    parsed = {j: intrinsics(info_msgs[j]) for j in sorted(set(info_index.tolist()))}
    out = np.zeros((len(info_index), 4))
    for t, (j, size) in enumerate(zip(info_index.tolist(), native, strict=True)):
        k, calibrated = parsed[j]
        if calibrated != tuple(size):
            raise CameraError(
                f"camera_info message {j} is for {calibrated[0]}x{calibrated[1]} images, frame {t}'s image "
                f"is {size[0]}x{size[1]}"
            )
        out[t] = k if tuple(size) == tuple(stored) else scale_intrinsics(k, size, stored)
    return out
