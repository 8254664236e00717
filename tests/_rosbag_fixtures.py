"""Small ROS bags in the real formats, written by the real libraries, for tests/test_ingest_rosbag.py.

A `Recording` is the ground truth: per topic, each message's header stamp, receive time and content.
`write_ros1` writes it with `rosbags.rosbag1.Writer`, `write_ros2` with `rosbags.rosbag2.Writer` (sqlite3 or
mcap storage), `strip_definitions` turns a sqlite3 bag into one without embedded definitions (the schema-3
layout of a ROS 2 Humble recording, via Python's sqlite3), `write_json_mcap` writes a bare MCAP with JSON
channels and `write_partial_mcap` a ROS 2 MCAP lacking one type's definition, both with the `mcap` library;
`write_service_mcap` adds a ROS 2 service-event channel whose schema is the raw .srv text, as rosbag2 records
services. Messages: Image (rgb8, bgr8), CompressedImage (jpeg), JointState, Float64MultiArray, String,
CameraInfo, TFMessage and the custom `custom_msgs/msg/GripperCommand` registered from its .msg text.

`make_so101_recording` is the SO-101-like rig (30 Hz front and 15 Hz wrist cameras, the wrist with a 0.33 s
dropout, 100 Hz joint states, a 30 Hz leader arm, header stamps 2-8 ms before the receive times, camera_info
per camera, a moving wrist camera in /tf and the static transforms in /tf_static); `wrist_pose` and
`front_pose` are its camera poses in closed form.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import sqlite3
from pathlib import Path
from typing import Any

import cv2
import numpy as np

H, W = 16, 24
T0 = 1_700_000_000 * 10**9  # the recordings' first stamp (ns)
GRIPPER_TYPE = "custom_msgs/msg/GripperCommand"
GRIPPER_MSG = "std_msgs/Header header\nfloat64 position\nfloat64 max_effort\n"
JOINTS_IN_BAG = ("elbow", "extra_joint", "shoulder", "wrist")  # the JointState's own order
ARM_COMMANDS = 3
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"


@dataclasses.dataclass
class Message:
    stamp: int  # header stamp (ns); for messages without a header only the receive time counts
    receive: int  # bag receive time (ns)
    value: Any  # image: RGB uint8 [H, W, 3] (CompressedImage: or its bytes); vector: float64 [D]; text: str


@dataclasses.dataclass
class Topic:
    msgtype: str
    messages: list[Message]
    encoding: str = ""  # Image: rgb8 / bgr8 / mono8 / anything else; CompressedImage: jpeg / png
    names: tuple[str, ...] = JOINTS_IN_BAG  # JointState: the message's joint names, in its order
    frame_id: str = "base"  # header.frame_id


Recording = dict[str, Topic]


def pattern(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """A smooth seed-dependent RGB frame (distinct per message, recognisable after JPEG)."""
    yy, xx = np.mgrid[0:h, 0:w]
    r = xx * 150 // max(w - 1, 1) + (37 * seed) % 100  # gradients without wrap-around edges
    g = yy * 150 // max(h - 1, 1) + (91 * seed) % 100
    b = np.full_like(xx, (53 * seed) % 256)
    return np.stack([r, g, b], -1).astype(np.uint8)


def jpeg(rgb: np.ndarray, quality: int = 92) -> bytes:
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def _times(rng, start_s: float, stop_s: float, hz: float, jitter_s: float, skip=()) -> list[int]:
    out = []
    k = 0
    while start_s + k / hz < stop_s:
        t = start_s + k / hz
        if not any(a <= t < b for a, b in skip):
            out.append(T0 + int(round((t + rng.uniform(-jitter_s, jitter_s)) * 1e9)))
        k += 1
    return sorted(out)


def _latency(rng) -> int:
    return int(rng.integers(1_000_000, 4_000_000))  # 1-4 ms between stamp and receive


def make_recording(seed: int = 0, duration_s: float = 2.0, camera_gap=(0.9, 1.25)) -> Recording:
    """Cameras at 10 / 12 / 15 Hz (one with a gap of `camera_gap` seconds), JointState at 50 Hz, arm commands
    (Float64MultiArray) at 25 Hz, the custom gripper command at 20 Hz, one instruction; all jittered."""
    rng = np.random.default_rng(seed)
    rec: Recording = {}

    def images(topic, msgtype, encoding, hz, start, skip=()):
        msgs = []
        for i, t in enumerate(_times(rng, start, duration_s, hz, 0.004, skip)):
            msgs.append(Message(t, t + _latency(rng), pattern(seed * 1000 + len(rec) * 100 + i)))
        rec[topic] = Topic(msgtype, msgs, encoding)

    images("/cam/front/image_raw", "sensor_msgs/msg/Image", "rgb8", 10.0, 0.02)
    images("/cam/side/image_raw", "sensor_msgs/msg/Image", "bgr8", 12.0, 0.0, skip=(camera_gap,))
    images("/cam/wrist/image_raw/compressed", "sensor_msgs/msg/CompressedImage", "jpeg", 15.0, 0.01)
    rec["/joint_states"] = Topic(
        "sensor_msgs/msg/JointState",
        [
            Message(t, t + _latency(rng), rng.normal(size=len(JOINTS_IN_BAG)))
            for t in _times(rng, 0.0, duration_s, 50.0, 0.002)
        ],
    )
    rec["/arm_cmd"] = Topic(
        "std_msgs/msg/Float64MultiArray",
        [Message(t, t, rng.normal(size=ARM_COMMANDS)) for t in _times(rng, 0.03, duration_s, 25.0, 0.003)],
    )
    rec["/gripper_cmd"] = Topic(
        GRIPPER_TYPE,
        [
            Message(t, t + _latency(rng), rng.uniform(0, 1, size=2))
            for t in _times(rng, 0.0, duration_s, 20.0, 0.003)
        ],
    )
    rec["/task"] = Topic("std_msgs/msg/String", [Message(T0, T0, "pick up the red cube")])
    return rec


def typestore(ros1: bool):
    """The store the fixtures serialise with (the gripper type added from its .msg text)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(GRIPPER_MSG, GRIPPER_TYPE))
    if TF_TYPE not in ts.fielddefs:  # ROS 1 Noetic's store lacks tf2_msgs
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", TF_TYPE))
    return ts


def _header(ts, stamp: int, frame_id: str = "base"):
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    kw = {"seq": 0} if "seq" in [f for f, _ in ts.fielddefs["std_msgs/msg/Header"][1]] else {}
    return Header(**kw, stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame_id)


def _camera_info(ts, topic: Topic, m: Message):
    """m.value = (fx, fy, cx, cy, height, width)."""
    fx, fy, cx, cy, height, width = m.value
    k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], np.float64)
    p = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], np.float64)
    fields = [f for f, _ in ts.fielddefs[CAMERA_INFO][1]]
    upper = "K" in fields  # ROS 1 names the matrices D, K, R, P
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    mats = {"d": np.zeros(5), "k": k, "r": np.eye(3).reshape(-1), "p": p}
    return ts.types[CAMERA_INFO](
        header=_header(ts, m.stamp, topic.frame_id),
        height=height,
        width=width,
        distortion_model="plumb_bob",
        **{(n.upper() if upper else n): v for n, v in mats.items()},
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def _tf_message(ts, m: Message):
    """m.value = [(parent, child, stamp, translation [3], quaternion xyzw [4]), ...]."""
    types = ts.types
    transforms = []
    for parent, child, stamp, t, q in m.value:
        transforms.append(
            types["geometry_msgs/msg/TransformStamped"](
                header=_header(ts, stamp, parent),
                child_frame_id=child,
                transform=types["geometry_msgs/msg/Transform"](
                    translation=types["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                    rotation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )
        )
    return types[TF_TYPE](transforms=transforms)


def build_message(ts, msgtype: str, topic: Topic, m: Message):
    types = ts.types
    if msgtype == CAMERA_INFO:
        return _camera_info(ts, topic, m)
    if msgtype == TF_TYPE:
        return _tf_message(ts, m)
    if msgtype == "sensor_msgs/msg/Image":
        img = m.value if topic.encoding != "bgr8" else m.value[:, :, ::-1]
        channels = 1 if topic.encoding == "mono8" else 3
        return types[msgtype](
            header=_header(ts, m.stamp, topic.frame_id),
            height=H,
            width=W,
            encoding=topic.encoding,
            is_bigendian=0,
            step=W * channels,
            data=np.ascontiguousarray(img[..., :channels]).reshape(-1),
        )
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return types[msgtype](
            header=_header(ts, m.stamp, topic.frame_id),
            format=topic.encoding,
            data=np.frombuffer(_jpeg_of(m), np.uint8),
        )
    if msgtype == "sensor_msgs/msg/JointState":
        empty = np.zeros(0, np.float64)
        return types[msgtype](
            header=_header(ts, m.stamp),
            name=list(topic.names),
            position=m.value,
            velocity=empty,
            effort=empty,
        )
    if msgtype == "std_msgs/msg/Float64MultiArray":
        layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        return types[msgtype](layout=layout, data=np.asarray(m.value, np.float64))
    if msgtype == "std_msgs/msg/String":
        return types[msgtype](data=m.value)
    if msgtype == GRIPPER_TYPE:
        return types[msgtype](
            header=_header(ts, m.stamp), position=float(m.value[0]), max_effort=float(m.value[1])
        )
    raise ValueError(msgtype)


def _jpeg_of(m: Message) -> bytes:
    return m.value if isinstance(m.value, bytes) else jpeg(m.value)  # bytes: given as is (damaged ones)


def _ordered(rec: Recording):
    items = [(m.receive, topic, m) for topic, t in rec.items() for m in t.messages]
    return sorted(items, key=lambda x: (x[0], x[1]))


def write_ros1(path: Path, rec: Recording) -> Path:
    from rosbags.rosbag1 import Writer

    ts = typestore(ros1=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as w:
        conns = {topic: w.add_connection(topic, t.msgtype, typestore=ts) for topic, t in rec.items()}
        for receive, topic, m in _ordered(rec):
            msg = build_message(ts, rec[topic].msgtype, rec[topic], m)
            w.write(conns[topic], receive, ts.serialize_ros1(msg, rec[topic].msgtype))
    return path


def write_ros2(path: Path, rec: Recording, storage: str = "sqlite3") -> Path:
    """A ROS 2 bag folder (metadata.yaml + one .db3 or .mcap) of format version 9."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = typestore(ros1=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {topic: w.add_connection(topic, t.msgtype, typestore=ts) for topic, t in rec.items()}
        for receive, topic, m in _ordered(rec):
            msg = build_message(ts, rec[topic].msgtype, rec[topic], m)
            w.write(conns[topic], receive, ts.serialize_cdr(msg, rec[topic].msgtype))
    return path


def strip_definitions(bag_dir: Path) -> None:
    """Make a rosbags-written sqlite3 bag look like a ROS 2 Humble recording: schema 3, no definitions."""
    (db,) = bag_dir.glob("*.db3")
    con = sqlite3.connect(db)
    con.execute("DROP TABLE message_definitions")
    con.execute("UPDATE schema SET schema_version = 3")
    con.commit()
    con.close()


def write_json_mcap(path: Path, rec: Recording) -> Path:
    """A bare MCAP with JSON channels (jsonschema schemas named by ROS type; foxglove.CompressedImage for the
    jpeg camera), as bridges and Foxglove tools record; rosbags cannot open it."""
    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        channels = {}
        for topic, t in rec.items():
            name = "foxglove.CompressedImage" if t.msgtype == "sensor_msgs/msg/CompressedImage" else t.msgtype
            schema = w.register_schema(name=name, encoding="jsonschema", data=b'{"type": "object"}')
            channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=schema)
        for receive, topic, m in _ordered(rec):
            w.add_message(
                channels[topic],
                log_time=receive,
                data=json.dumps(_json(rec[topic], m)).encode(),
                publish_time=receive,
            )
        w.finish()
    return path


def _json(topic: Topic, m: Message) -> dict:
    stamp = {"sec": m.stamp // 10**9, "nanosec": m.stamp % 10**9}
    header = {"stamp": stamp, "frame_id": "base"}
    if topic.msgtype == "sensor_msgs/msg/Image":
        img = m.value if topic.encoding != "bgr8" else m.value[:, :, ::-1]
        data = base64.b64encode(np.ascontiguousarray(img).tobytes()).decode()
        return {
            "header": header,
            "height": H,
            "width": W,
            "encoding": topic.encoding,
            "step": W * 3,
            "data": data,
        }
    if topic.msgtype == "sensor_msgs/msg/CompressedImage":
        stamp = {"sec": m.stamp // 10**9, "nsec": m.stamp % 10**9}
        return {
            "timestamp": stamp,
            "frame_id": "base",
            "format": "jpeg",
            "data": base64.b64encode(jpeg(m.value)).decode(),
        }
    if topic.msgtype == "sensor_msgs/msg/JointState":
        return {
            "header": header,
            "name": list(topic.names),
            "position": list(m.value),
            "velocity": [],
            "effort": [],
        }
    if topic.msgtype == "std_msgs/msg/Float64MultiArray":
        return {"layout": {"dim": [], "data_offset": 0}, "data": list(m.value)}
    if topic.msgtype == "std_msgs/msg/String":
        return {"data": m.value}
    return {"header": header, "position": float(m.value[0]), "max_effort": float(m.value[1])}


def write_partial_mcap(path: Path, rec: Recording, undefined: str = GRIPPER_TYPE) -> Path:
    """A bare ROS 2 MCAP (profile ros2, CDR) written with the `mcap` library whose `undefined` type has a
    schema without definition (encoding ""), as recorders that lack a type's .msg leave it."""
    from mcap.writer import Writer

    ts = typestore(ros1=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        channels = {}
        for topic, t in rec.items():
            if t.msgtype == undefined:
                schema = w.register_schema(name=t.msgtype, encoding="", data=b"")
            else:
                text, _ = ts.generate_msgdef(t.msgtype, ros_version=2)
                schema = w.register_schema(name=t.msgtype, encoding="ros2msg", data=text.encode())
            channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schema)
        for receive, topic, m in _ordered(rec):
            data = ts.serialize_cdr(build_message(ts, rec[topic].msgtype, rec[topic], m), rec[topic].msgtype)
            w.add_message(channels[topic], log_time=receive, data=bytes(data), publish_time=receive)
        w.finish()
    return path


SERVICE_TOPIC = "/add_two_ints/_service_event"
SERVICE_TYPE = "example_interfaces/srv/AddTwoInts_Event"
SERVICE_SCHEMA = "=" * 80 + "\nSRV: example_interfaces/srv/AddTwoInts\nint64 a\nint64 b\n---\nint64 sum\n"
_EVENT = "example_interfaces/msg/AddTwoInts_Event"  # the event's layout under a message name, to serialise it
_SERVICE_TYPES = {  # what the event messages are (serialised for real), not what the schema says
    "service_msgs/msg/ServiceEventInfo": "uint8 event_type\nbuiltin_interfaces/Time stamp\n"
    "char[16] client_gid\nint64 sequence_number\n",
    "example_interfaces/msg/AddTwoInts_Request": "int64 a\nint64 b\n",
    "example_interfaces/msg/AddTwoInts_Response": "int64 sum\n",
    _EVENT: "service_msgs/msg/ServiceEventInfo info\nexample_interfaces/msg/AddTwoInts_Request[<=1] request\n"
    "example_interfaces/msg/AddTwoInts_Response[<=1] response\n",
}


def write_service_mcap(path: Path, rec: Recording, events: int = 3) -> Path:
    """A bare ROS 2 MCAP (profile ros2, CDR, every definition embedded) that also records a service: its
    `_service_event` channel's schema holds the raw .srv text, as rosbag2 (Jazzy) writes it; rosbags cannot
    parse that as a message definition."""
    from mcap.writer import Writer
    from rosbags.typesys import get_types_from_msg

    ts = typestore(ros1=False)
    for name, text in _SERVICE_TYPES.items():
        ts.register(get_types_from_msg(text, name))
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        channels = {}
        for topic, t in rec.items():
            text, _ = ts.generate_msgdef(t.msgtype, ros_version=2)
            schema = w.register_schema(name=t.msgtype, encoding="ros2msg", data=text.encode())
            channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schema)
        schema = w.register_schema(name=SERVICE_TYPE, encoding="ros2msg", data=SERVICE_SCHEMA.encode())
        service = w.register_channel(topic=SERVICE_TOPIC, message_encoding="cdr", schema_id=schema)
        for receive, topic, m in _ordered(rec):
            data = ts.serialize_cdr(build_message(ts, rec[topic].msgtype, rec[topic], m), rec[topic].msgtype)
            w.add_message(channels[topic], log_time=receive, data=bytes(data), publish_time=receive)
        types = ts.types
        for k in range(events):
            info = types["service_msgs/msg/ServiceEventInfo"](
                event_type=0,
                stamp=types["builtin_interfaces/msg/Time"](sec=T0 // 10**9, nanosec=k),
                client_gid=np.zeros(16, np.uint8),
                sequence_number=k,
            )
            request = types["example_interfaces/msg/AddTwoInts_Request"](a=k, b=2 * k)
            event = types[_EVENT](info=info, request=[request], response=[])
            w.add_message(
                service,
                log_time=T0 + k,
                data=bytes(ts.serialize_cdr(event, _EVENT)),
                publish_time=T0 + k,
            )
        w.finish()
    return path


# ---- the SO-101-like rig ---------------------------------------------------------------------------------

SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
SO101_BAG_JOINTS = ("gripper", "wrist_roll", "shoulder_pan", "wrist_flex", "shoulder_lift", "elbow_flex")
FRONT_K = (20.0, 21.0, 11.5, 7.25)  # fx, fy, cx, cy at H x W
WRIST_K = (18.0, 18.5, 12.25, 8.0)
WORLD_BASE = ((0.1, -0.2, 0.05), 0.5236)  # translation, yaw about z (rad)
BASE_FRONT = ((0.5, 0.0, 0.4), 0.35)  # translation, pitch about y (rad) after a yaw of pi
WRIST_OPTICAL_T = (0.0, 0.0, 0.03)
OPTICAL_Q = (
    -0.5,
    0.5,
    -0.5,
    0.5,
)  # link (x forward, z up) <- optical (z forward, y down): rpy (-pi/2, 0, -pi/2)
SO101_TOPICS = {
    "front": "/camera/front/image_raw/compressed",
    "wrist": "/camera/wrist/image_raw",
    "front_info": "/camera/front/camera_info",
    "wrist_info": "/camera/wrist/camera_info",
    "state": "/joint_states",
    "leader": "/leader/joint_states",
}


def _qmul(a, b):
    """Hamilton product of quaternions x, y, z, w."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _qz(angle: float):
    return (0.0, 0.0, float(np.sin(angle / 2)), float(np.cos(angle / 2)))


def wrist_motion(stamp: int):
    """base_link <- wrist_link at a time: translation (0.3 + 0.1 s, 0, 0.2 + 0.05 s), yaw 0.5 s rad (s: seconds
    since T0)."""
    sec = (stamp - T0) / 1e9
    return (0.3 + 0.1 * sec, 0.0, 0.2 + 0.05 * sec), 0.5 * sec


def make_so101_recording(seed: int = 0, duration_s: float = 2.0, dropout=(1.0, 1.33)) -> Recording:
    """The SO-101-like rig of the module doc; header stamps jittered by 1 ms, receive times 2-8 ms later."""
    rng = np.random.default_rng(seed)
    rec: Recording = {}

    def late(t: int) -> int:
        return t + int(rng.integers(2_000_000, 8_000_001))

    def camera(view, msgtype, encoding, hz, start, k, skip=()):
        times = _times(rng, start, duration_s, hz, 0.001, skip)
        frames = [Message(t, late(t), pattern(seed * 1000 + len(rec) * 100 + i)) for i, t in enumerate(times)]
        rec[SO101_TOPICS[view]] = Topic(msgtype, frames, encoding, frame_id=f"{view}_optical")
        info = [Message(t, late(t), (*k, H, W)) for t in times]  # published with every image
        rec[SO101_TOPICS[f"{view}_info"]] = Topic(CAMERA_INFO, info, frame_id=f"{view}_optical")

    camera("front", "sensor_msgs/msg/CompressedImage", "jpeg", 30.0, 0.0, FRONT_K)
    camera("wrist", "sensor_msgs/msg/Image", "rgb8", 15.0, 0.3, WRIST_K, skip=(dropout,))
    for topic, hz, start in ((SO101_TOPICS["state"], 100.0, 0.0), (SO101_TOPICS["leader"], 30.0, 0.05)):
        msgs = [Message(t, late(t), rng.normal(size=6)) for t in _times(rng, start, duration_s, hz, 0.001)]
        rec[topic] = Topic("sensor_msgs/msg/JointState", msgs, names=SO101_BAG_JOINTS)
    moving = []
    for t in _times(rng, 0.0, duration_s, 50.0, 0.001):
        translation, yaw = wrist_motion(t)
        moving.append(Message(t, late(t), [("base_link", "wrist_link", t, translation, _qz(yaw))]))
    rec["/tf"] = Topic(TF_TYPE, moving)
    (wb_t, wb_yaw), (bf_t, bf_pitch) = WORLD_BASE, BASE_FRONT
    front_q = _qmul(_qz(np.pi), (0.0, float(np.sin(bf_pitch / 2)), 0.0, float(np.cos(bf_pitch / 2))))
    static = [
        ("world", "base_link", T0, wb_t, _qz(wb_yaw)),
        ("base_link", "front_link", T0, bf_t, front_q),
        ("front_link", "front_optical", T0, (0.0, 0.0, 0.0), OPTICAL_Q),
        ("wrist_link", "wrist_optical", T0, WRIST_OPTICAL_T, OPTICAL_Q),
    ]
    rec["/tf_static"] = Topic(TF_TYPE, [Message(T0, late(T0), static)])
    return rec


SO101_MAP = {
    "robot_type": "so101_follower",
    "fps": 30,
    "max_age_s": 0.05,
    "cameras": {
        SO101_TOPICS["front"]: {
            "view": "front",
            "role": "third_person",
            "camera_info": SO101_TOPICS["front_info"],
        },
        SO101_TOPICS["wrist"]: {
            "view": "wrist",
            "role": "wrist",
            "max_age_s": 0.1,
            "camera_info": SO101_TOPICS["wrist_info"],
        },
    },
    "tf": {"world_frame": "world"},
    "state": {"topic": SO101_TOPICS["state"], "joints": list(SO101_JOINTS)},
    "action": {"topic": SO101_TOPICS["leader"], "joints": list(SO101_JOINTS)},
}


def write_msg_dir(root: Path) -> Path:
    """<root>/custom_msgs/msg/GripperCommand.msg (what --msg-dir reads)."""
    path = root / "custom_msgs" / "msg" / "GripperCommand.msg"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(GRIPPER_MSG)
    return root


TOPIC_MAP = {
    "robot_type": "test_arm",
    "fps": 10,
    "max_age_s": 0.08,
    "instruction": "/task",
    "cameras": {
        "/cam/front/image_raw": {"view": "front", "role": "third_person", "max_age_s": 0.12},
        "/cam/side/image_raw": {"view": "side", "role": "third_person", "max_age_s": 0.1},
        "/cam/wrist/image_raw/compressed": {"view": "wrist", "role": "wrist"},
    },
    "state": {"topic": "/joint_states", "joints": ["shoulder", "elbow", "wrist"], "max_age_s": 0.03},
    "action": [
        {"topic": "/arm_cmd", "names": ["cmd_shoulder", "cmd_elbow", "cmd_wrist"]},
        {"topic": "/gripper_cmd", "fields": ["position"], "max_age_s": 0.06},
    ],
}


def write_topic_map(path: Path, topic_map: dict | None = None) -> Path:
    import yaml

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(topic_map or TOPIC_MAP, sort_keys=False))
    return path
