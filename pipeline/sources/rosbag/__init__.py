"""ROS bags: ROS 1 `.bag`, ROS 2 bag folders (metadata.yaml) and bare `.db3` / `.mcap` files, one task per
bag, mapped to dataset features by a topic map (`--topics FILE|so101`, topic_map.py).

Conversions (recorded in the dataset descriptor's `spec.notes`):
- reading: readers.py (rosbags' readers; the mcap library for a bare .mcap in non-ROS encodings);
  message types from the bag's own definitions for the mapped topics, then `--typestore` and `--msg-dir`
  for the ones it lacks; unmapped channels whose definitions do not parse are skipped and listed.
- time: per topic its header stamp (default `--stamp header`; messages without a header use the bag's
  receive time) or the receive time (`--stamp receive`, or `stamp:` on a camera / part of the map).
- episodes: one per bag, or one per message of the map's `split_topic`, or split at silences longer than
  `split_gap_s` (sync.segments).
- frames: a fixed-rate grid (the map's `fps`, or one frame per message of its `reference` topic) over the
  overlap of the synchronised topics (from the latest first stamp to the earliest last stamp, sync.py);
  every feature is sampled by its `select` (latest at or before, default; nearest; interpolate for state /
  action parts) within its `max_age_s`; frames missing a feature are dropped. Each kept frame's grid time
  is `Episode.timestamps_ns`; `Episode.metadata["report"]` (ingest_report.json "episodes") has the grid,
  the dropped grid indices and per feature the chosen messages' stamps and ages. The spec's fps is the grid
  rate: `fps`, or the reference topic's median rate rounded to 0.01 Hz.
- cameras: `Episode.cameras[view]` has intrinsics from the camera's `camera_info` topic and, when the map
  has `tf`, extrinsics camera-to-world from tf / tf_static, both at the chosen image's stamp (cameras.py);
  frames without them are dropped like those missing a feature.
- images: decode.py (rgb8 / bgr8 / mono8 Image, jpeg / png CompressedImage -> RGB uint8), then
  `--image-size HxW` (area resize) or native. A camera whose frames are all JPEG CompressedImages passes
  them into the shards unchanged (after a strict decode check) when the size is native and
  `--image-encoding jpeg`, unless `--decode-jpeg` (then the writer re-encodes at --jpeg-quality).
- state / action: JointState joints selected and ordered by name, Float64MultiArray data, or named numeric
  fields of any type (custom types included); several parts are concatenated in map order. Without an
  action topic the action is the next frame's state (`spec.notes.action = "next_state"`; the last frame of
  an episode is dropped). Values as recorded (ROS JointState: radians), float32.
- instructions: the texts of the map's `instruction` topic (std_msgs/msg/String) from the latest one at or
  before the episode's first frame to its last frame, then `--instruction`; none: "" (metadata unlabelled).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from common.exitcodes import BadInput
from pipeline.options import IngestOptions
from pipeline.schema import DatasetSpec, ViewSpec
from pipeline.sources.base import BadEpisode, Camera, Episode, Source, Task
from pipeline.sources.images import parse_image_size
from pipeline.sources.rosbag.cameras import (
    CAMERA_INFO,
    TF_TYPES,
    CameraError,
    TfTree,
    info_at,
    poses_at,
    transform_stamp,
    view_intrinsics,
)
from pipeline.sources.rosbag.decode import IMAGE_TYPES, DecodeError, vector_names
from pipeline.sources.rosbag.frames import decode_frame, episode_instructions, frames, vector
from pipeline.sources.rosbag.readers import load_msg_dir, read_bag
from pipeline.sources.rosbag.recording import Recording, bag_task_ids, build_recording, find_bags
from pipeline.sources.rosbag.sync import (
    NS,
    Feature,
    Sample,
    SyncError,
    fps_grid,
    median_rate,
    overlap,
    reference_grid,
    sample,
    segment_bounds,
    segments,
    synchronise,
)
from pipeline.sources.rosbag.topic_map import TopicMap, TopicMapError, VectorPart, load_topic_map

FPS_DECIMALS = 2  # a reference topic's median rate is rounded so that bags of one rig share a spec
MAX_EPISODE_S = 24 * 3600  # longer spans come from broken stamps (a grid that size would not fit memory)


def _store_names() -> list[str]:
    from rosbags.typesys import Stores

    return [s.value for s in Stores]


@dataclasses.dataclass
class RosbagIngestOptions(IngestOptions):
    """Ingest ROS bags (ROS 1 .bag, ROS 2 bag folders, bare .db3 / .mcap) through a topic map."""

    topics: Annotated[str, tyro.conf.arg(metavar="MAP", help_behavior_hint="(required)")] = dataclasses.field(
        kw_only=True
    )
    """topic map: a YAML/JSON file (cameras with camera_info / tf, state, action, frame grid, per-topic
    selection and time source, episode split; docs/format.md) or 'so101' (the built-in SO-101 preset)"""
    instruction: str | None = None
    """task instruction of every episode (after the texts of the map's instruction topic, if any)"""
    stamp: Literal["header", "receive"] = "header"
    """message time of every topic whose map entry sets no `stamp:`: header.stamp (messages without a header:
    the receive time) or the bag's receive time"""
    typestore: str | None = None
    """rosbags type store for message types the bag does not define (ROS 2 sqlite3 bags before Iron define
    none): ros2_humble, ros2_jazzy, ros1_noetic, ..."""
    msg_dir: str | None = None
    """folder of <pkg>/msg/<Name>.msg files for custom types the bag does not define"""
    image_size: str = "native"
    """HxW (area resize) or 'native'"""
    decode_jpeg: bool = False
    """decode CompressedImage JPEGs and re-encode them at --jpeg-quality (default: they pass into the shards
    unchanged, after a strict decode check, when --image-size is native and --image-encoding jpeg)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        load_topic_map(self.topics)  # TopicMapError (a ValueError) names the file and key
        parse_image_size(self.image_size)
        if self.typestore is not None and self.typestore not in _store_names():
            raise ValueError(f"--typestore {self.typestore!r}: choose one of {_store_names()}")


class RosbagSource(Source):
    name = "rosbag"
    options = RosbagIngestOptions
    args: RosbagIngestOptions

    def __init__(self, args: RosbagIngestOptions):
        super().__init__(args)
        try:
            self.map: TopicMap = load_topic_map(args.topics)
            self.msg_types = load_msg_dir(args.msg_dir)
        except (TopicMapError, ValueError) as e:
            raise BadInput(str(e)) from None
        self.image_size = parse_image_size(args.image_size)
        self._loaded: tuple[str, Recording] | None = None  # spec() and episodes() of one task read once
        self._passthrough = self.image_size is None and args.image_encoding == "jpeg" and not args.decode_jpeg

    def tasks(self, srcs: list[str]) -> list[Task]:
        bags = find_bags(srcs)
        return [Task(tid, (str(b),)) for tid, b in zip(bag_task_ids(bags), bags, strict=True)]

    def _recording(self, task: Task) -> Recording:
        if self._loaded is None or self._loaded[0] != task.task_id:
            self._loaded = None
            path = task.paths[0]
            contents = read_bag(
                path, self.map.topics(), self.args.typestore, self.msg_types, tuple(self.map.tf_topics())
            )
            modes = self.map.stamp_modes(self.args.stamp)
            self._loaded = (task.task_id, build_recording(contents, modes, self.args.stamp))
        return self._loaded[1]

    # ---- spec -------------------------------------------------------------------------------------------

    def spec(self, task: Task) -> DatasetSpec:
        rec = self._recording(task)
        views = []
        for cam in self.map.cameras:
            stream = self._nonempty(rec, cam.topic)
            if stream.msgtype not in IMAGE_TYPES:
                raise BadEpisode(
                    rec.path, "-", cam.topic, f"type {stream.msgtype} is not one of {list(IMAGE_TYPES)}"
                )
            if cam.camera_info and self._nonempty(rec, cam.camera_info).msgtype != CAMERA_INFO:
                raise BadEpisode(
                    rec.path,
                    "-",
                    cam.camera_info,
                    f"type {rec.streams[cam.camera_info].msgtype} is not {CAMERA_INFO}",
                )
            if self.image_size is not None:
                height, width = self.image_size
            else:
                height, width = decode_frame(rec, cam.topic, 0, "-").shape[:2]
            views.append(ViewSpec(cam.view, cam.role, int(height), int(width)))
        state_names = self._names(rec, self.map.state, "state")
        action_names = self._names(rec, self.map.action, "action") if self.map.action else state_names
        return DatasetSpec(
            source="rosbag",
            fps=self._fps(rec),
            robot_type=self.map.robot_type,
            views=tuple(views),
            state_names=state_names,
            action_names=action_names,
            notes=self._notes(),
        )

    def _notes(self) -> dict[str, Any]:
        m = self.map
        selection = {f"images.{c.view}": f"{c.select} within {c.max_age_s:g} s" for c in m.cameras}
        selection |= {f"state:{p.topic}": f"{p.select} within {p.max_age_s:g} s" for p in m.state}
        selection |= {f"action:{p.topic}": f"{p.select} within {p.max_age_s:g} s" for p in m.action}
        notes: dict[str, Any] = {
            "topic_map": m.to_json(),
            "grid": (f"fps {m.fps}" if m.fps else f"reference {m.reference} (median rate)")
            + " over the overlap of the synchronised topics (latest first stamp to earliest last stamp)",
            "sync": selection,
            "stamp": self.args.stamp,
            "action": "next_state" if not m.action else "topic",
            "image_size": self.args.image_size,
            "images": "JPEG CompressedImage passthrough, others decoded RGB"
            if self._passthrough
            else "decoded RGB",
            "units": "as recorded",
        }
        if m.tf is not None:
            notes["cameras"] = (
                f"intrinsics from camera_info K at the stored size, extrinsics camera-to-world (OpenCV axes: "
                f"ROS optical frames) in {m.tf.world_frame} from {m.tf.topic} + {m.tf.static_topic}, at the "
                "chosen image's stamp"
            )
        return notes

    def _nonempty(self, rec: Recording, topic: str):
        stream = rec.streams[topic]
        if not stream.msgs:
            raise BadEpisode(rec.path, "-", topic, f"topic has no messages ({stream.msgtype})")
        return stream

    def _fps(self, rec: Recording) -> float:
        if self.map.fps is not None:
            return self.map.fps
        reference = str(self.map.reference)  # the map has a reference when it has no fps
        try:
            return round(median_rate(self._nonempty(rec, reference).times), FPS_DECIMALS)
        except ValueError as e:
            raise BadEpisode(rec.path, "-", reference, f"reference topic {e}") from None

    def _names(self, rec: Recording, parts: tuple[VectorPart, ...], key: str) -> tuple[str, ...]:
        names: list[str] = []
        for part in parts:
            stream = self._nonempty(rec, part.topic)
            try:
                names += vector_names(part, stream.msgtype, stream.msgs[0])
            except DecodeError as e:
                raise BadEpisode(rec.path, "-", part.topic, f"{key}: {e}") from None
        if len(set(names)) != len(names):
            raise BadEpisode(rec.path, "-", key, f"names repeat across parts: {names}; give names: per part")
        return tuple(names)

    # ---- episodes ---------------------------------------------------------------------------------------

    def episodes(self, task: Task) -> Iterator[Episode | BadEpisode]:
        rec = self._recording(task)
        try:
            tree = self._tf_tree(rec)
            for i, (start, stop) in enumerate(self._segments(rec)):
                try:
                    yield self._episode(rec, tree, i, start, stop)
                except BadEpisode as err:
                    yield err
        finally:
            self._loaded = None

    def _segments(self, rec: Recording) -> list[tuple[int, int]]:
        split = None
        if self.map.split_topic:
            split = rec.streams[self.map.split_topic].times
            if split.size == 0:
                raise BadEpisode(rec.path, "-", self.map.split_topic, "split_topic has no messages")
        return segments([rec.streams[t].times for t in self._feature_topics()], split, self.map.split_gap_s)

    def _feature_topics(self) -> list[str]:
        return [c.topic for c in self.map.cameras] + [p.topic for p in (*self.map.state, *self.map.action)]

    def _tf_tree(self, rec: Recording) -> TfTree | None:
        """The bag's tf tree when the map asks for camera poses (a file-level error when it is unusable)."""
        tf = self.map.tf
        if tf is None:
            return None
        present = [t for t in (tf.topic, tf.static_topic) if t in rec.streams]
        if not present:
            raise BadEpisode(rec.path, "-", tf.topic, f"the bag has neither {tf.topic} nor {tf.static_topic}")
        for topic in present:
            if rec.streams[topic].msgtype not in TF_TYPES:
                raise BadEpisode(
                    rec.path, "-", topic, f"type {rec.streams[topic].msgtype} is not one of {list(TF_TYPES)}"
                )
        msgs = {t: rec.streams[t].msgs if t in rec.streams else [] for t in (tf.topic, tf.static_topic)}
        try:
            return TfTree(msgs[tf.static_topic], msgs[tf.topic], transform_stamp)
        except CameraError as e:
            raise BadEpisode(rec.path, "-", " + ".join(present), str(e)) from None

    def _features(self, rec: Recording, start: int, stop: int) -> tuple[list[Feature], dict[str, str]]:
        """The synchronised features of one segment, and feature name -> topic."""
        entries = [(f"images.{c.view}", c.topic, c.max_age_s, c.select, 0) for c in self.map.cameras]
        entries += [(f"state:{p.topic}", p.topic, p.max_age_s, p.select, 0) for p in self.map.state]
        entries += [(f"action:{p.topic}", p.topic, p.max_age_s, p.select, 0) for p in self.map.action]
        if not self.map.action:  # the next frame's state
            entries += [(self._next_state(p), p.topic, p.max_age_s, p.select, 1) for p in self.map.state]
        features = []
        for name, topic, age, select, shift in entries:
            stream = rec.streams[topic]
            lo, hi = segment_bounds(stream.times, start, stop)
            features.append(Feature(name, stream.times, _ns(age), select, shift, lo, hi, stream.time))
        return features, {name: topic for name, topic, *_ in entries}

    def _next_state(self, part: VectorPart) -> str:
        """Report key of a state part sampled at the next frame (the action when no action topic is mapped)."""
        return "action:next_state" if len(self.map.state) == 1 else f"action:next_state:{part.topic}"

    def _grid(self, rec: Recording, features: list[Feature], topics: dict[str, str], start: int, stop: int):
        """The episode's grid over the overlap of its synchronised topics, and its description."""
        first, last = overlap(features, topics)
        if last - first > MAX_EPISODE_S * NS:
            raise SyncError(
                "stamps",
                f"the episode spans {(last - first) / NS:.0f} s of stamps; inconsistent header stamps? "
                "(try --stamp receive, or split_gap_s in the topic map)",
            )
        info: dict[str, Any] = {"start_ns": first, "end_ns": last}
        if self.map.reference:
            times = rec.streams[self.map.reference].times
            lo, hi = segment_bounds(times, start, stop)
            info["reference"] = self.map.reference
            return reference_grid(times[lo:hi], first, last), info
        fps = float(self.map.fps or 0)  # the map has fps when it has no reference
        info["fps"] = fps
        return fps_grid(first, last, fps), info

    def _episode(self, rec: Recording, tree: TfTree | None, i: int, start: int, stop: int) -> Episode:
        key = f"{Path(rec.path).parent.name}/{Path(rec.path).name}:{i}"
        features, topics = self._features(rec, start, stop)
        try:
            grid, grid_info = self._grid(rec, features, topics, start, stop)
        except SyncError as e:
            raise BadEpisode(rec.path, key, e.key, str(e)) from None
        samples = {f.name: sample(grid, f) for f in features}
        poses, checks = self._poses(rec, tree, samples, key)
        res = synchronise(grid, features, samples, checks, grid_info)
        if res.report["kept"] == 0:
            raise BadEpisode(
                rec.path,
                key,
                "sync",
                f"no frame of {len(grid)} has every feature within its max_age_s; dropped per feature "
                f"{res.report['dropped']}",
            )
        images, native = {}, {}
        for c in self.map.cameras:
            index = res.samples[f"images.{c.view}"].index
            images[c.view], native[c.view] = frames(
                rec, c.topic, index, key, self.image_size, self._passthrough
            )
        state = vector(
            rec, self.map.state, {p.topic: res.samples[f"state:{p.topic}"] for p in self.map.state}, key
        )
        if self.map.action:
            chosen = {p.topic: res.samples[f"action:{p.topic}"] for p in self.map.action}
            action = vector(rec, self.map.action, chosen, key)
        else:
            chosen = {p.topic: res.samples[self._next_state(p)] for p in self.map.state}
            action = vector(rec, self.map.state, chosen, key)
        cameras = self._cameras(rec, poses, res.kept, native, key)
        instructions = episode_instructions(
            rec,
            self.map.instruction,
            self.args.instruction,
            int(res.frame_times[0]),
            int(res.frame_times[-1]),
        )
        report = res.report | ({"skipped_channels": rec.skipped_channels} if rec.skipped_channels else {})
        metadata: dict[str, Any] = {
            "report": report,
            "bag": Path(rec.path).name,
            "reader": rec.reader,
            "episode": i,
            "first_frame_ns": int(res.frame_times[0]),
        }
        if not instructions:
            instructions, metadata["unlabelled"] = [""], True
        return Episode(
            key=key,
            source_file=rec.path,
            images=images,
            state=state,
            action=action,
            instructions=instructions,
            success=True,
            metadata=metadata,
            timestamps_ns=res.frame_times.astype(np.int64),
            cameras=cameras,
        )

    # ---- cameras ----------------------------------------------------------------------------------------

    def _poses(
        self, rec: Recording, tree: TfTree | None, samples: dict[str, Sample], key: str
    ) -> tuple[dict[str, tuple[np.ndarray | None, np.ndarray | None]], dict[str, np.ndarray]]:
        """Per camera, at every grid frame's chosen image: its camera_info message (a camera with
        camera_info) and its pose (a map with tf), and the masks `intrinsics.<view>` / `extrinsics.<view>`
        that drop the frames without them."""
        poses: dict[str, tuple[np.ndarray | None, np.ndarray | None]] = {}
        checks: dict[str, np.ndarray] = {}
        for c in self.map.cameras:
            image, index = rec.streams[c.topic], samples[f"images.{c.view}"].index
            info_index = extrinsics = None
            if c.camera_info:
                info_index = info_at(rec.streams[c.camera_info].times, image.times, index)
                checks[f"intrinsics.{c.view}"] = info_index >= 0
            if tree is not None and self.map.tf is not None:
                world, age = self.map.tf.world_frame, _ns(self.map.tf.max_age_s)
                try:
                    extrinsics, ok = poses_at(image.times, image.msgs, index, tree, world, c.frame, age)
                except CameraError as e:
                    raise BadEpisode(rec.path, key, f"cameras.{c.view}", str(e)) from None
                checks[f"extrinsics.{c.view}"] = ok
            if info_index is not None or extrinsics is not None:
                poses[c.view] = (info_index, extrinsics)
        return poses, checks

    def _cameras(
        self,
        rec: Recording,
        poses: dict[str, tuple[np.ndarray | None, np.ndarray | None]],
        kept: np.ndarray,
        native: dict[str, list[tuple[int, int]]],
        key: str,
    ) -> dict[str, Camera] | None:
        """Episode.cameras at the kept frames: intrinsics at the stored size (cameras with camera_info) and
        extrinsics (a map with tf)."""
        out = {}
        for c in self.map.cameras:
            if c.view not in poses:
                continue
            info_index, extrinsics = poses[c.view]
            k = None
            if info_index is not None:
                info = rec.streams[str(c.camera_info)]
                stored = self.image_size or native[c.view][0]
                try:
                    k = view_intrinsics(info.msgs, info_index[kept], native[c.view], stored)
                except CameraError as e:
                    raise BadEpisode(rec.path, key, info.topic, str(e)) from None
            out[c.view] = Camera(intrinsics=k, extrinsics=None if extrinsics is None else extrinsics[kept])
        return out or None


def _ns(seconds: float) -> int:
    return int(round(seconds * NS))
