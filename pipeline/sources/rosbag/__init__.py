"""ROS bags (REFERENCE.md §5): ROS 1 `.bag`, ROS 2 bag folders (metadata.yaml) and bare `.db3` / `.mcap`
files, one task per bag, mapped to dataset features by a topic map (`--topics FILE|so101`, topic_map.py).

Conversions (recorded in the dataset descriptor's `spec.notes`):
- reading: readers.py (rosbags' AnyReader; the mcap library for a bare .mcap in non-ROS encodings);
  message types from the bag's own definitions, then `--typestore` and `--msg-dir` for the ones it lacks.
- time: each message's header stamp (`--stamp header`, default; messages without a header use the bag's
  receive time) or the receive time (`--stamp receive`).
- episodes: one per bag, or one per message of the map's `split_topic`, or split at silences longer than
  `split_gap_s` (sync.segments).
- frames: a fixed-rate grid (the map's `fps`, or one frame per message of its `reference` topic); every
  feature is its latest message at or before the frame time within its `max_age_s`; frames missing a
  feature are dropped and counted in `Episode.metadata["report"]` (ingest_report.json "episodes"). The
  spec's fps is the grid rate: `fps`, or the reference topic's median rate rounded to 0.01 Hz.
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
from pipeline.shards import decode_jpeg
from pipeline.sources.base import BadEpisode, Episode, Source, Task
from pipeline.sources.images import parse_image_size, resize_frames
from pipeline.sources.rosbag.decode import (
    IMAGE_TYPES,
    STRING,
    DecodeError,
    decode_image,
    jpeg_bytes,
    vector_names,
    vector_reader,
)
from pipeline.sources.rosbag.readers import load_msg_dir, read_bag
from pipeline.sources.rosbag.recording import Recording, bag_task_ids, build_recording, find_bags
from pipeline.sources.rosbag.sync import (
    NS,
    Feature,
    fps_grid,
    median_rate,
    reference_grid,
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
    """topic map: a YAML/JSON file (cameras, state, action, frame grid, episode split; docs/format.md) or
    'so101' (the built-in SO-101 preset)"""
    instruction: str | None = None
    """task instruction of every episode (after the texts of the map's instruction topic, if any)"""
    stamp: Literal["header", "receive"] = "header"
    """message time: header.stamp (messages without a header: the receive time) or the bag's receive time"""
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
            contents = read_bag(path, self.map.topics(), self.args.typestore, self.msg_types)
            self._loaded = (task.task_id, build_recording(contents, self.args.stamp))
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
            if self.image_size is not None:
                height, width = self.image_size
            else:
                height, width = self._decode(rec, cam.topic, 0, "-").shape[:2]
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
            notes={
                "topic_map": self.map.to_json(),
                "grid": f"fps {self.map.fps}"
                if self.map.fps
                else f"reference {self.map.reference} (median rate)",
                "sync": "latest message at or before each frame time within its max_age_s; frames missing a "
                "feature are dropped (ingest_report.json episodes)",
                "stamp": self.args.stamp,
                "action": "next_state" if not self.map.action else "topic",
                "image_size": self.args.image_size,
                "images": "JPEG CompressedImage passthrough, others decoded RGB"
                if self._passthrough
                else "decoded RGB",
                "units": "as recorded",
            },
        )

    def _nonempty(self, rec: Recording, topic: str):
        stream = rec.streams[topic]
        if not stream.msgs:
            raise BadEpisode(rec.path, "-", topic, f"topic has no messages ({stream.msgtype})")
        return stream

    def _fps(self, rec: Recording) -> float:
        if self.map.fps is not None:
            return self.map.fps
        times = self._nonempty(rec, self.map.reference).times
        try:
            return round(median_rate(times), FPS_DECIMALS)
        except ValueError as e:
            raise BadEpisode(rec.path, "-", self.map.reference, f"reference topic {e}") from None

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
            for i, (start, stop) in enumerate(self._segments(rec)):
                try:
                    yield self._episode(rec, i, start, stop)
                except BadEpisode as err:
                    yield err
        finally:
            self._loaded = None

    def _segments(self, rec: Recording) -> list[tuple[int, int]]:
        feature_topics = [c.topic for c in self.map.cameras] + [
            p.topic for p in (*self.map.state, *self.map.action)
        ]
        split = None
        if self.map.split_topic:
            split = rec.streams[self.map.split_topic].times
            if split.size == 0:
                raise BadEpisode(rec.path, "-", self.map.split_topic, "split_topic has no messages")
        return segments([rec.streams[t].times for t in feature_topics], split, self.map.split_gap_s)

    def _features(self, rec: Recording) -> list[Feature]:
        out = [
            Feature(f"images.{c.view}", rec.streams[c.topic].times, _ns(c.max_age_s))
            for c in self.map.cameras
        ]
        out += [
            Feature(f"state:{p.topic}", rec.streams[p.topic].times, _ns(p.max_age_s)) for p in self.map.state
        ]
        out += [
            Feature(f"action:{p.topic}", rec.streams[p.topic].times, _ns(p.max_age_s))
            for p in self.map.action
        ]
        if not self.map.action:  # the next frame's state
            for p in self.map.state:
                out.append(
                    Feature(self._next_state(p), rec.streams[p.topic].times, _ns(p.max_age_s), shift=1)
                )
        return out

    def _next_state(self, part: VectorPart) -> str:
        """Report key of a state part sampled at the next frame (the action when no action topic is mapped)."""
        return "action:next_state" if len(self.map.state) == 1 else f"action:next_state:{part.topic}"

    def _episode(self, rec: Recording, i: int, start: int, stop: int) -> Episode:
        key = f"{Path(rec.path).parent.name}/{Path(rec.path).name}:{i}"
        if stop - start > MAX_EPISODE_S * NS:
            raise BadEpisode(
                rec.path,
                key,
                "stamps",
                f"the episode spans {(stop - start) / NS:.0f} s of stamps; inconsistent header stamps? "
                "(try --stamp receive, or split_gap_s in the topic map)",
            )
        if self.map.reference:
            grid = reference_grid(rec.streams[self.map.reference].times, start, stop)
        else:
            grid = fps_grid(start, stop, self.map.fps)
        features = self._features(rec)
        res = synchronise(grid, features)
        if res.report["kept"] == 0:
            spans = ", ".join(f"{f.name} {_span(f.times)}" for f in features if f.shift == 0)
            raise BadEpisode(
                rec.path,
                key,
                "sync",
                f"no frame of {len(grid)} has every feature within its max_age_s (the topics never overlap "
                f"in time); dropped per feature {res.report['dropped']}; stamps (s): {spans}",
            )
        images = {
            c.view: self._frames(rec, c.topic, res.index[f"images.{c.view}"], key) for c in self.map.cameras
        }
        state = self._vector(rec, self.map.state, res.index, "state", key)
        if self.map.action:
            action = self._vector(rec, self.map.action, res.index, "action", key)
        else:
            shifted = {f"state:{p.topic}": res.index[self._next_state(p)] for p in self.map.state}
            action = self._vector(rec, self.map.state, shifted, "state", key)
        instructions = self._instructions(rec, int(res.frame_times[0]), int(res.frame_times[-1]))
        metadata: dict[str, Any] = {
            "report": res.report,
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
        )

    def _decode(self, rec: Recording, topic: str, j: int, key: str) -> np.ndarray:
        stream = rec.streams[topic]
        try:
            return decode_image(stream.msgtype, stream.msgs[j])
        except DecodeError as e:
            raise BadEpisode(rec.path, key, topic, f"message {j} (stamp {stream.times[j]} ns): {e}") from None

    def _frames(self, rec: Recording, topic: str, index: np.ndarray, key: str) -> np.ndarray | list[bytes]:
        stream = rec.streams[topic]
        if self._passthrough:
            unique = np.unique(index).tolist()
            jpegs = {j: jpeg_bytes(stream.msgtype, stream.msgs[j]) for j in unique}
            if all(b is not None for b in jpegs.values()):
                self._check_jpegs(rec, topic, jpegs, key)
                return [jpegs[j] for j in index.tolist()]
        decoded: dict[int, np.ndarray] = {}
        frames = []
        for j in index.tolist():
            if j not in decoded:
                img = self._decode(rec, topic, j, key)
                if self.image_size is not None:
                    img = resize_frames(img[None], self.image_size)[0]
                decoded[j] = img
            frames.append(decoded[j])
        first = frames[0].shape
        for j, f in zip(index.tolist(), frames, strict=True):
            if f.shape != first:
                raise BadEpisode(
                    rec.path,
                    key,
                    topic,
                    f"message {j} is {f.shape[0]}x{f.shape[1]}, earlier frames {first[0]}x{first[1]}; "
                    "give --image-size HxW",
                )
        return np.stack(frames)  # (T, H, W, 3) uint8

    def _check_jpegs(self, rec: Recording, topic: str, jpegs: dict[int, bytes], key: str) -> None:
        """Every passed-through JPEG decodes strictly and has the size of the topic's first message (the
        spec's view size)."""
        size = self._decode(rec, topic, 0, key).shape
        for j, data in jpegs.items():
            try:
                shape = decode_jpeg(data).shape  # (H, W, 3)
            except ValueError as e:
                raise BadEpisode(rec.path, key, topic, f"message {j}: {e}") from None
            if shape != size:
                raise BadEpisode(
                    rec.path,
                    key,
                    topic,
                    f"message {j} is {shape[0]}x{shape[1]}, the topic's first {size[0]}x{size[1]}; "
                    "give --image-size HxW",
                )

    def _vector(
        self, rec: Recording, parts: tuple[VectorPart, ...], index: dict[str, np.ndarray], kind: str, key: str
    ) -> np.ndarray:
        columns = []
        for part in parts:
            stream = rec.streams[part.topic]
            try:
                read = vector_reader(part, stream.msgtype, stream.msgs[0])
                dim = len(read(stream.msgs[0]))
                rows = {}
                for j in np.unique(index[f"{kind}:{part.topic}"]).tolist():
                    rows[j] = read(stream.msgs[j])
                    if len(rows[j]) != dim:
                        raise DecodeError(f"message {j} gives {len(rows[j])} values, the first gave {dim}")
            except DecodeError as e:
                raise BadEpisode(rec.path, key, part.topic, str(e)) from None
            columns.append(np.stack([rows[j] for j in index[f"{kind}:{part.topic}"].tolist()]))
        return np.concatenate(columns, axis=1).astype(np.float32)  # (T, D)

    def _instructions(self, rec: Recording, first_ns: int, last_ns: int) -> list[str]:
        texts: list[str] = []
        if self.map.instruction:
            stream = rec.streams[self.map.instruction]
            if stream.msgtype != STRING:
                raise BadEpisode(
                    rec.path, "-", self.map.instruction, f"type {stream.msgtype} is not {STRING}"
                )
            lo = max(int(np.searchsorted(stream.times, first_ns, side="right")) - 1, 0)
            hi = int(np.searchsorted(stream.times, last_ns, side="right"))
            texts = [str(m.data).strip() for m in stream.msgs[lo:hi]]
        if self.args.instruction:
            texts.append(self.args.instruction.strip())
        return list(dict.fromkeys(t for t in texts if t))


def _ns(seconds: float) -> int:
    return int(round(seconds * NS))


def _span(times: np.ndarray) -> str:
    return f"[{times[0] / NS:.3f}, {times[-1] / NS:.3f}]" if times.size else "[no messages]"
