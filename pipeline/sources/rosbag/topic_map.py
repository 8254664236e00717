"""The topic map of `pipeline ingest rosbag --topics FILE|so101`: which topics become which dataset features.

A small YAML (or JSON) file; every key is checked and a wrong one is named with the file:

    robot_type: so101_follower       # the dataset's robot_type (default "unknown")
    fps: 30                          # the frame grid: a fixed rate ...
    # reference: /camera/front/image_raw/compressed   # ... or one frame per message of a topic
    max_age_s: 0.1                   # default staleness bound of every feature (seconds)
    cameras:                         # topic -> view (sensor_msgs/msg/Image or CompressedImage)
      /camera/front/image_raw/compressed: {view: front, role: third_person}
      /camera/wrist/image_raw/compressed: {view: wrist, role: wrist, max_age_s: 0.05}
    state:                           # one part, or a list of parts concatenated in order
      topic: /joint_states           # sensor_msgs/msg/JointState: `joints` selects and orders by name
      joints: [shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll, gripper]
      # field: position              # JointState array: position (default), velocity or effort
    action:                          # absent: the next frame's state (spec.notes.action = next_state)
      - {topic: /leader/joint_states, joints: [shoulder_pan, shoulder_lift, elbow_flex]}
      - {topic: /gripper_cmd, fields: [position]}   # any type: numeric fields by (dotted) name
    # Float64MultiArray / Float32MultiArray parts take `data`, named by `names:` (default <topic>_<i>)
    instruction: /task               # optional std_msgs/msg/String topic (--instruction is the fallback)
    split_topic: /episode_start      # optional: each message on it starts an episode
    # split_gap_s: 2.0               # optional: a silence longer than this on every mapped topic splits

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
    "state",
    "action",
    "instruction",
    "split_topic",
    "split_gap_s",
)
PART_KEYS = ("topic", "joints", "field", "fields", "names", "max_age_s")


class TopicMapError(ValueError):
    """A topic map that cannot be used; the message names the file and key."""


@dataclasses.dataclass(frozen=True)
class Camera:
    topic: str
    view: str
    role: str
    max_age_s: float


@dataclasses.dataclass(frozen=True)
class VectorPart:
    """One topic contributing dims to the state or the action."""

    topic: str
    max_age_s: float
    joints: tuple[str, ...] | None = None  # JointState: names to select, in this order
    field: str = "position"  # JointState array
    fields: tuple[str, ...] | None = None  # any message type: numeric (dotted) fields
    names: tuple[str, ...] | None = None  # output names (Float64MultiArray / fields)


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

    def topics(self) -> list[str]:
        """Every mapped topic (cameras, state, action, reference, instruction, split), first-seen order."""
        out = [c.topic for c in self.cameras] + [p.topic for p in (*self.state, *self.action)]
        out += [t for t in (self.reference, self.instruction, self.split_topic) if t]
        return list(dict.fromkeys(out))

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
    default_age = _positive(raw.get("max_age_s", DEFAULT_MAX_AGE_S), "max_age_s", fail)
    fps, reference = raw.get("fps"), raw.get("reference")
    if (fps is None) == (reference is None):
        raise fail("fps", "give exactly one of fps (a fixed frame rate) and reference (a topic)")
    fps = None if fps is None else _positive(fps, "fps", fail)
    cameras = raw.get("cameras") or {}
    if not isinstance(cameras, dict) or not cameras:
        raise fail("cameras", "expected a non-empty mapping topic -> {view, role}")
    cams = tuple(_camera(topic, c, default_age, fail) for topic, c in cameras.items())
    views = [c.view for c in cams]
    if len(set(views)) != len(views):
        raise fail("cameras", f"view names repeat: {views}")
    if "state" not in raw:
        raise fail("state", "missing (a topic of sensor_msgs/msg/JointState, Float64MultiArray, ...)")
    state = _parts(raw["state"], "state", default_age, fail)
    action = _parts(raw["action"], "action", default_age, fail) if raw.get("action") is not None else ()
    gap = raw.get("split_gap_s")
    if gap is not None and raw.get("split_topic") is not None:
        raise fail("split_gap_s", "give at most one of split_topic and split_gap_s")
    return TopicMap(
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
        split_gap_s=None if gap is None else _positive(gap, "split_gap_s", fail),
    )


def _camera(topic: Any, c: Any, default_age: float, fail) -> Camera:
    key = f"cameras.{topic}"
    if not isinstance(c, dict):
        raise fail(key, f"expected {{view: NAME, role: wrist|third_person}}, got {c!r}")
    unknown = sorted(set(c) - {"view", "role", "max_age_s"})
    if unknown:
        raise fail(f"{key}.{unknown[0]}", "unknown key (keys: view, role, max_age_s)")
    role = c.get("role")
    if role not in VIEW_ROLES:
        raise fail(f"{key}.role", f"must be one of {list(VIEW_ROLES)}, got {role!r}")
    view = _text(c.get("view"), f"{key}.view", fail)
    if not view.replace("_", "").isalnum():
        raise fail(f"{key}.view", f"view names are letters, digits and _, got {view!r}")
    age = _positive(c.get("max_age_s", default_age), f"{key}.max_age_s", fail)
    return Camera(_text(topic, key, fail), view, role, age)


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
        max_age_s=_positive(raw.get("max_age_s", default_age), f"{key}.max_age_s", fail),
        joints=lists.get("joints"),
        field=field,
        fields=lists.get("fields"),
        names=lists.get("names"),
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


def _positive(raw: Any, key: str, fail) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float) or not raw > 0:
        raise fail(key, f"expected a positive number, got {raw!r}")
    return float(raw)
