"""The topic map of `pipeline ingest rosbag --topics FILE|so101`: which topics become which dataset features.

A small YAML (or JSON) file; every key is checked and a wrong one is named with the file:

    robot_type: so101_follower       # the dataset's robot_type (default "unknown")
    fps: 30                          # the frame grid: a fixed rate (0.01-1000 Hz) ...
    # reference: /camera/front/image_raw/compressed   # ... or one frame per message of a topic
    max_age_s: 0.1                   # default staleness bound of every feature (seconds, at most 3600)
    cameras:                         # topic -> view (sensor_msgs/msg/Image or CompressedImage)
      /camera/front/image_raw/compressed: {view: front, role: third_person}
      /camera/wrist/image_raw/compressed:
        view: wrist
        role: wrist
        max_age_s: 0.05
        select: nearest              # latest (at or before the frame time, default) or nearest
        stamp: receive               # this topic's time: header (default: --stamp) or receive
        camera_info: /camera/wrist/camera_info   # sensor_msgs/msg/CameraInfo -> per-frame intrinsics
        # frame: wrist_optical_frame # the optical frame in tf (default: the image's header.frame_id)
    tf: {world_frame: world}         # /tf + /tf_static -> every camera's extrinsics (camera-to-world)
    state:                           # one part, or a list of parts concatenated in order
      topic: /joint_states           # sensor_msgs/msg/JointState: `joints` selects and orders by name
      joints: [shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll, gripper]
      # field: position              # JointState array: position (default), velocity or effort
      # select: interpolate          # latest (default), nearest, or interpolate (linear, parts only)
    action:                          # absent: the next frame's state (spec.notes.action = next_state)
      - {topic: /leader/joint_states, joints: [shoulder_pan, shoulder_lift, elbow_flex]}
      - {topic: /gripper_cmd, fields: [position]}   # any type: numeric fields by (dotted) name
    # Float64MultiArray / Float32MultiArray parts take `data`, named by `names:` (default <topic>_<i>)
    instruction: /task               # optional std_msgs/msg/String topic (--instruction is the fallback)
    split_topic: /episode_start      # optional: each message on it starts an episode
    # split_gap_s: 2.0               # optional: a silence longer than this on every mapped topic splits

`tf` keys: world_frame (required), topic (/tf), static_topic (/tf_static), max_age_s (the map's). Numbers
are bounded so that a typo cannot ask for an impossible grid (fps 1e9 would be 10^9 frames a second).
`--topics so101` is the built-in preset `SO101_PRESET` below.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import yaml

from pipeline.schema import VIEW_ROLES

DEFAULT_MAX_AGE_S = 0.1
MIN_FPS, MAX_FPS = 0.01, 1000.0  # a frame every 100 s .. 1 kHz (the fastest robot state streams)
MAX_AGE_S = 3600.0  # staleness bounds and gaps beyond an hour are typos (a grid must fit memory)
MAX_GAP_S = 24 * 3600.0
SELECT = ("latest", "nearest", "interpolate")  # interpolate: state / action parts only
CAMERA_SELECT = ("latest", "nearest")
STAMPS = ("header", "receive")
JOINT_FIELDS = ("position", "velocity", "effort")
SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
SO101_PRESET: dict[str, Any] = {
    "robot_type": "so101_follower",
    "fps": 30,
    "max_age_s": 0.1,
    "cameras": {
        "/camera/front/image_raw/compressed": {"view": "front", "role": "third_person"},
        "/camera/wrist/image_raw/compressed": {"view": "wrist", "role": "wrist"},
    },
    "state": {"topic": "/joint_states", "joints": list(SO101_JOINTS)},
}
PRESETS = {"so101": SO101_PRESET}
TOP_KEYS = (
    "robot_type",
    "fps",
    "reference",
    "max_age_s",
    "cameras",
    "tf",
    "state",
    "action",
    "instruction",
    "split_topic",
    "split_gap_s",
)
CAMERA_KEYS = ("view", "role", "max_age_s", "select", "stamp", "camera_info", "frame")
PART_KEYS = ("topic", "joints", "field", "fields", "names", "max_age_s", "select", "stamp")
TF_KEYS = ("world_frame", "topic", "static_topic", "max_age_s")


class TopicMapError(ValueError):
    """A topic map that cannot be used; the message names the file and key."""


@dataclasses.dataclass(frozen=True)
class Camera:
    topic: str
    view: str
    role: str
    max_age_s: float
    select: str = "latest"
    stamp: str | None = None  # None: the --stamp default
    camera_info: str | None = None  # sensor_msgs/msg/CameraInfo topic -> intrinsics
    frame: str | None = (
        None  # the optical frame in tf, for the extrinsics (None: the image's header.frame_id)
    )


@dataclasses.dataclass(frozen=True)
class VectorPart:
    """One topic contributing dims to the state or the action."""

    topic: str
    max_age_s: float
    joints: tuple[str, ...] | None = None  # JointState: names to select, in this order
    field: str = "position"  # JointState array
    fields: tuple[str, ...] | None = None  # any message type: numeric (dotted) fields
    names: tuple[str, ...] | None = None  # output names (Float64MultiArray / fields)
    select: str = "latest"
    stamp: str | None = None  # None: the --stamp default


@dataclasses.dataclass(frozen=True)
class TfSpec:
    """Where every camera's pose comes from: transforms on `topic` (timed) and `static_topic` (hold for all
    time)."""

    world_frame: str
    topic: str = "/tf"
    static_topic: str = "/tf_static"
    max_age_s: float = DEFAULT_MAX_AGE_S  # a timed transform is interpolated between messages this close


@dataclasses.dataclass(frozen=True)
class TopicMap:
    source: str  # the file or preset name, for messages
    robot_type: str
    fps: float | None
    reference: str | None
    cameras: tuple[Camera, ...]
    state: tuple[VectorPart, ...]
    action: tuple[VectorPart, ...]  # empty: the next state
    instruction: str | None
    split_topic: str | None
    split_gap_s: float | None
    tf: TfSpec | None = None

    def topics(self) -> list[str]:
        """Every mapped topic that must be in the bag (cameras, camera_info, state, action, reference,
        instruction, split), first-seen order; the tf topics are optional (tf_topics)."""
        out = [c.topic for c in self.cameras] + [c.camera_info for c in self.cameras if c.camera_info]
        out += [p.topic for p in (*self.state, *self.action)]
        out += [t for t in (self.reference, self.instruction, self.split_topic) if t]
        return list(dict.fromkeys(out))

    def tf_topics(self) -> list[str]:
        return [] if self.tf is None else [self.tf.topic, self.tf.static_topic]

    def stamp_modes(self, default: str) -> dict[str, str]:
        """Topic -> time source (header / receive): a camera's or part's own `stamp`, else `default`; a
        camera_info topic follows its camera."""
        modes = dict.fromkeys(self.topics(), default)
        for c in self.cameras:
            modes[c.topic] = c.stamp or default
            if c.camera_info:
                modes[c.camera_info] = c.stamp or default
        for p in (*self.state, *self.action):
            modes[p.topic] = p.stamp or default
        return modes

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def load_topic_map(spec: str) -> TopicMap:
    """A preset name (`so101`) or a YAML/JSON file -> TopicMap; TopicMapError names the file and key."""
    if spec in PRESETS:
        return parse_topic_map(PRESETS[spec], f"preset {spec}")
    path = Path(spec)
    try:
        text = path.read_text()
    except OSError as e:
        raise TopicMapError(
            f"--topics {spec}: cannot read the topic map ({e}); give a YAML/JSON file or one of {sorted(PRESETS)}"
        ) from None
    try:
        raw = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise TopicMapError(f"--topics {spec}: not valid {path.suffix[1:] or 'YAML'} ({e})") from None
    return parse_topic_map(raw, str(path))


def parse_topic_map(raw: Any, where: str) -> TopicMap:
    def fail(key: str, message: str) -> TopicMapError:
        return TopicMapError(f"topic map {where}: key {key!r}: {message}")

    if not isinstance(raw, dict):
        raise fail("-", f"expected a mapping, got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(TOP_KEYS))
    if unknown:
        raise fail(unknown[0], f"unknown key (keys: {', '.join(TOP_KEYS)})")
    default_age = _bounded(raw.get("max_age_s", DEFAULT_MAX_AGE_S), "max_age_s", fail, hi=MAX_AGE_S)
    fps, reference = raw.get("fps"), raw.get("reference")
    if (fps is None) == (reference is None):
        raise fail("fps", "give exactly one of fps (a fixed frame rate) and reference (a topic)")
    fps = None if fps is None else _bounded(fps, "fps", fail, lo=MIN_FPS, hi=MAX_FPS)
    cameras = raw.get("cameras") or {}
    if not isinstance(cameras, dict) or not cameras:
        raise fail("cameras", "expected a non-empty mapping topic -> {view, role}")
    cams = tuple(_camera(topic, c, default_age, fail) for topic, c in cameras.items())
    views = [c.view for c in cams]
    if len(set(views)) != len(views):
        raise fail("cameras", f"view names repeat: {views}")
    tf = None if raw.get("tf") is None else _tf(raw["tf"], default_age, fail)
    for c in cams:
        if c.frame and tf is None:
            raise fail(
                f"cameras.{c.topic}.frame", "frame is the camera's frame in tf: give tf: {world_frame: NAME}"
            )
    if "state" not in raw:
        raise fail("state", "missing (a topic of sensor_msgs/msg/JointState, Float64MultiArray, ...)")
    state = _parts(raw["state"], "state", default_age, fail)
    action = _parts(raw["action"], "action", default_age, fail) if raw.get("action") is not None else ()
    gap = raw.get("split_gap_s")
    if gap is not None and raw.get("split_topic") is not None:
        raise fail("split_gap_s", "give at most one of split_topic and split_gap_s")
    topic_map = TopicMap(
        source=where,
        robot_type=_text(raw.get("robot_type", "unknown"), "robot_type", fail),
        fps=fps,
        reference=None if reference is None else _text(reference, "reference", fail),
        cameras=cams,
        state=state,
        action=action,
        instruction=None
        if raw.get("instruction") is None
        else _text(raw["instruction"], "instruction", fail),
        split_topic=None
        if raw.get("split_topic") is None
        else _text(raw["split_topic"], "split_topic", fail),
        split_gap_s=None if gap is None else _bounded(gap, "split_gap_s", fail, hi=MAX_GAP_S),
        tf=tf,
    )
    _check_stamps(topic_map, fail)
    return topic_map


def _check_stamps(topic_map: TopicMap, fail) -> None:
    """One time source per topic: a topic mapped twice must not ask for two."""
    seen: dict[str, tuple[str, str]] = {}
    entries = [(f"cameras.{c.topic}", c.topic, c.stamp) for c in topic_map.cameras]
    entries += [(f"state:{p.topic}", p.topic, p.stamp) for p in topic_map.state]
    entries += [(f"action:{p.topic}", p.topic, p.stamp) for p in topic_map.action]
    for key, topic, stamp in entries:
        if stamp is None:
            continue
        if topic in seen and seen[topic][1] != stamp:
            raise fail(
                f"{key}.stamp", f"{topic} is also mapped by {seen[topic][0]} with stamp {seen[topic][1]}"
            )
        seen.setdefault(topic, (key, stamp))


def _choice(raw: Any, key: str, choices: tuple[str, ...], fail, why: str = "") -> str:
    if raw not in choices:
        raise fail(key, f"must be one of {list(choices)}{why}, got {raw!r}")
    return raw


def _camera(topic: Any, c: Any, default_age: float, fail) -> Camera:
    key = f"cameras.{topic}"
    if not isinstance(c, dict):
        raise fail(key, f"expected {{view: NAME, role: wrist|third_person}}, got {c!r}")
    unknown = sorted(set(c) - set(CAMERA_KEYS))
    if unknown:
        raise fail(f"{key}.{unknown[0]}", f"unknown key (keys: {', '.join(CAMERA_KEYS)})")
    role = c.get("role")
    if role not in VIEW_ROLES:
        raise fail(f"{key}.role", f"must be one of {list(VIEW_ROLES)}, got {role!r}")
    view = _text(c.get("view"), f"{key}.view", fail)
    if not view.replace("_", "").isalnum():
        raise fail(f"{key}.view", f"view names are letters, digits and _, got {view!r}")
    age = _bounded(c.get("max_age_s", default_age), f"{key}.max_age_s", fail, hi=MAX_AGE_S)
    why = " (interpolate is for low-dimensional state / action parts, not images)"
    return Camera(
        topic=_text(topic, key, fail),
        view=view,
        role=role,
        max_age_s=age,
        select=_choice(c.get("select", "latest"), f"{key}.select", CAMERA_SELECT, fail, why),
        stamp=None if c.get("stamp") is None else _choice(c["stamp"], f"{key}.stamp", STAMPS, fail),
        camera_info=None
        if c.get("camera_info") is None
        else _text(c["camera_info"], f"{key}.camera_info", fail),
        frame=None if c.get("frame") is None else _text(c["frame"], f"{key}.frame", fail),
    )


def _tf(raw: Any, default_age: float, fail) -> TfSpec:
    if not isinstance(raw, dict):
        raise fail("tf", f"expected {{world_frame: NAME, topic?, static_topic?, max_age_s?}}, got {raw!r}")
    unknown = sorted(set(raw) - set(TF_KEYS))
    if unknown:
        raise fail(f"tf.{unknown[0]}", f"unknown key (keys: {', '.join(TF_KEYS)})")
    spec = TfSpec(
        world_frame=_text(raw.get("world_frame"), "tf.world_frame", fail),
        topic=_text(raw.get("topic", "/tf"), "tf.topic", fail),
        static_topic=_text(raw.get("static_topic", "/tf_static"), "tf.static_topic", fail),
        max_age_s=_bounded(raw.get("max_age_s", default_age), "tf.max_age_s", fail, hi=MAX_AGE_S),
    )
    if spec.topic == spec.static_topic:
        raise fail("tf.static_topic", f"must differ from tf.topic ({spec.topic})")
    return spec


def _parts(raw: Any, key: str, default_age: float, fail) -> tuple[VectorPart, ...]:
    items = raw if isinstance(raw, list) else [raw]
    if not items:
        raise fail(key, "expected a part {topic: ...} or a non-empty list of parts")
    return tuple(
        _part(item, f"{key}[{i}]" if isinstance(raw, list) else key, default_age, fail)
        for i, item in enumerate(items)
    )


def _part(raw: Any, key: str, default_age: float, fail) -> VectorPart:
    if isinstance(raw, str):
        raw = {"topic": raw}
    if not isinstance(raw, dict):
        raise fail(key, f"expected {{topic: ..., joints|fields|names: [...]}}, got {raw!r}")
    unknown = sorted(set(raw) - set(PART_KEYS))
    if unknown:
        raise fail(f"{key}.{unknown[0]}", f"unknown key (keys: {', '.join(PART_KEYS)})")
    field = raw.get("field", "position")
    if field not in JOINT_FIELDS:
        raise fail(f"{key}.field", f"must be one of {list(JOINT_FIELDS)}, got {field!r}")
    lists = {k: _names(raw[k], f"{key}.{k}", fail) for k in ("joints", "fields", "names") if k in raw}
    if "joints" in lists and "fields" in lists:
        raise fail(f"{key}.fields", "give joints (JointState) or fields (other types), not both")
    return VectorPart(
        topic=_text(raw.get("topic"), f"{key}.topic", fail),
        max_age_s=_bounded(raw.get("max_age_s", default_age), f"{key}.max_age_s", fail, hi=MAX_AGE_S),
        joints=lists.get("joints"),
        field=field,
        fields=lists.get("fields"),
        names=lists.get("names"),
        select=_choice(raw.get("select", "latest"), f"{key}.select", SELECT, fail),
        stamp=None if raw.get("stamp") is None else _choice(raw["stamp"], f"{key}.stamp", STAMPS, fail),
    )


def _names(raw: Any, key: str, fail) -> tuple[str, ...]:
    if not isinstance(raw, list) or not raw or not all(isinstance(x, str) and x for x in raw):
        raise fail(key, f"expected a non-empty list of names, got {raw!r}")
    if len(set(raw)) != len(raw):
        raise fail(key, f"names repeat: {raw}")
    return tuple(raw)


def _text(raw: Any, key: str, fail) -> str:
    if not isinstance(raw, str) or not raw:
        raise fail(key, f"expected a non-empty string, got {raw!r}")
    return raw


def _bounded(raw: Any, key: str, fail, hi: float, lo: float = 0.0) -> float:
    """A number in (0, hi] (or [lo, hi] for lo > 0); NaN, infinities and non-numbers are refused."""
    ok = not isinstance(raw, bool) and isinstance(raw, int | float) and lo <= raw <= hi and raw > 0
    if not ok:
        where = f"[{lo:g}, {hi:g}]" if lo > 0 else f"(0, {hi:g}]"
        raise fail(key, f"expected a number in {where}, got {raw!r}")
    return float(raw)
