"""Messages -> arrays: time stamps, camera frames (RGB uint8 [H, W, 3]) and state/action vectors (float).

Images:
- sensor_msgs/msg/Image (and foxglove.RawImage): rgb8 as stored, bgr8 reversed to RGB, mono8 repeated
  into three channels; rows are cut to `width` when `step` pads them. Other encodings are refused.
- sensor_msgs/msg/CompressedImage (and foxglove.CompressedImage): JPEG decoded by simplejpeg (to RGB), PNG
  by OpenCV (BGR -> RGB); the bytes decide (the `format` text of image_transport varies), compressedDepth
  and other formats are refused. JPEGs can also pass through undecoded (`jpeg_bytes`, the source decides).
Vectors: JointState selects `joints` by name in the map's order (from position, velocity or effort);
Float64MultiArray / Float32MultiArray take `data`; any other type takes the numeric `fields` (dotted
paths; scalars give one dim, arrays one per element).
Stamps: `header.stamp` (foxglove: `timestamp`) in ns, or the bag's receive time (--stamp receive, and for
messages without a header).
"""

from __future__ import annotations

import base64
from collections.abc import Callable
from typing import Any

import numpy as np

from pipeline.sources.rosbag.topic_map import VectorPart

RAW_IMAGE_TYPES = ("sensor_msgs/msg/Image", "foxglove.RawImage")
COMPRESSED_IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "foxglove.CompressedImage")
IMAGE_TYPES = RAW_IMAGE_TYPES + COMPRESSED_IMAGE_TYPES
JOINT_STATE = "sensor_msgs/msg/JointState"
MULTI_ARRAYS = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
STRING = "std_msgs/msg/String"
RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")


class DecodeError(ValueError):
    """A message that cannot be converted; the caller adds the file, topic and message index."""


def stamp_ns(msg: Any, receive_ns: int, mode: str) -> int:
    """The message's time in ns: its header stamp (mode "header", when it has one) or the receive time."""
    if mode == "receive":
        return receive_ns
    stamp = getattr(getattr(msg, "header", None), "stamp", None) or getattr(msg, "timestamp", None)
    if stamp is None:
        return receive_ns
    sec = getattr(stamp, "sec", None)
    nsec = getattr(stamp, "nanosec", getattr(stamp, "nsec", None))
    if sec is None or nsec is None:
        return receive_ns
    t = int(sec) * 1_000_000_000 + int(nsec)
    if t == 0:
        raise DecodeError("header stamp is 0 (unset by the publisher); use --stamp receive")
    return t


def decode_image(msgtype: str, msg: Any) -> np.ndarray:
    """One camera message -> RGB uint8 [H, W, 3]."""
    if msgtype in RAW_IMAGE_TYPES:
        return _raw_image(msg)
    if msgtype in COMPRESSED_IMAGE_TYPES:
        return _compressed_image(msg)
    raise DecodeError(f"type {msgtype} is not a camera type ({', '.join(IMAGE_TYPES)})")


def jpeg_bytes(msgtype: str, msg: Any) -> bytes | None:
    """The JPEG bytes of a CompressedImage message, or None when it is not a JPEG (or not compressed)."""
    if msgtype not in COMPRESSED_IMAGE_TYPES:
        return None
    data = _uint8(msg.data).tobytes()
    return data if data[:2] == b"\xff\xd8" else None


def _uint8(data: Any) -> np.ndarray:
    """A message's byte field (numpy array, bytes, list or base64 text) as a flat uint8 array."""
    data = _bytes(data)
    if isinstance(data, bytes | bytearray | memoryview):
        return np.frombuffer(data, dtype=np.uint8)
    return np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)


def _bytes(data: Any) -> bytes | np.ndarray:
    if isinstance(data, str):  # JSON (MCAP) messages carry bytes as base64 text
        return base64.b64decode(data)
    return data


def _raw_image(msg: Any) -> np.ndarray:
    encoding = str(msg.encoding).lower()
    if encoding not in RAW_ENCODINGS:
        raise DecodeError(
            f"image encoding {msg.encoding!r} is not supported (supported: {list(RAW_ENCODINGS)})"
        )
    height, width = int(msg.height), int(msg.width)
    channels = 1 if encoding == "mono8" else 3
    data = _uint8(msg.data)
    step = int(msg.step) or width * channels
    if step < width * channels or data.size < height * step:
        raise DecodeError(
            f"{encoding} image {height}x{width} needs {height} rows of {width * channels} bytes (step {step}), "
            f"got {data.size} bytes"
        )
    rows = data[: height * step].reshape(height, step)[:, : width * channels]  # drop row padding
    img = rows.reshape(height, width, channels)
    if encoding == "mono8":
        return np.repeat(img, 3, axis=2)
    if encoding == "bgr8":
        return np.ascontiguousarray(img[:, :, ::-1])
    return np.ascontiguousarray(img)


def _compressed_image(msg: Any) -> np.ndarray:
    fmt = str(getattr(msg, "format", ""))
    data = _uint8(msg.data).tobytes()
    if "compresseddepth" in fmt.lower().replace(" ", ""):
        raise DecodeError(f"compressed format {fmt!r} (depth) is not supported; cameras are jpeg or png")
    if data[:2] == b"\xff\xd8":
        import simplejpeg

        try:
            return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
        except ValueError as e:
            raise DecodeError(f"corrupt JPEG ({e})") from None
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        import cv2

        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DecodeError("corrupt PNG")
        return np.ascontiguousarray(bgr[:, :, ::-1])
    raise DecodeError(
        f"compressed format {fmt!r}: the data is neither JPEG nor PNG (first bytes {data[:4].hex()})"
    )


def vector_names(part: VectorPart, msgtype: str, first: Any) -> tuple[str, ...]:
    """The output names of a state/action part (checked against its first message)."""
    dim = len(vector_reader(part, msgtype, None)(first))
    if part.names is not None:
        if len(part.names) != dim:
            raise DecodeError(f"names has {len(part.names)} entries but the message gives {dim} values")
        return part.names
    if msgtype == JOINT_STATE:
        return part.joints or tuple(str(n) for n in first.name)
    if part.fields is not None:
        return _field_names(part.fields, first)
    base = part.topic.strip("/").replace("/", "_")
    return tuple(f"{base}_{i}" for i in range(dim))


def vector_reader(part: VectorPart, msgtype: str, first: Any) -> Callable[[Any], np.ndarray]:
    """A function message -> float64 [D] for one state/action part (module doc)."""
    if msgtype == JOINT_STATE and part.fields is None:
        return lambda msg: _joints(msg, part.joints, part.field)
    fields = part.fields
    if fields is not None:
        return lambda msg: np.concatenate([_numeric(msg, f) for f in fields])
    if msgtype in MULTI_ARRAYS:
        return lambda msg: np.asarray(msg.data, dtype=np.float64).reshape(-1)
    raise DecodeError(
        f"type {msgtype} needs `fields:` in the topic map (numeric fields to read); JointState and "
        f"{', '.join(MULTI_ARRAYS)} are read without it"
    )


def _joints(msg: Any, joints: tuple[str, ...] | None, field: str) -> np.ndarray:
    names = [str(n) for n in msg.name]
    values = np.asarray(getattr(msg, field), dtype=np.float64).reshape(-1)
    if len(values) != len(names):
        raise DecodeError(f"JointState {field} has {len(values)} values for {len(names)} names {names}")
    if joints is None:
        return values
    index = {n: i for i, n in enumerate(names)}
    missing = [j for j in joints if j not in index]
    if missing:
        raise DecodeError(f"joint {missing[0]!r} is not in the message; its joints are {names}")
    return values[[index[j] for j in joints]]


def _numeric(msg: Any, path: str) -> np.ndarray:
    value = msg
    for part in path.split("."):
        if not hasattr(value, part):
            have = [k for k in dir(value) if not k.startswith("_")]
            raise DecodeError(f"field {path!r} does not exist (at {part!r}; fields there: {have})")
        value = getattr(value, part)
    try:
        return np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DecodeError(f"field {path!r} is not numeric ({type(value).__name__})") from None


def _field_names(fields: tuple[str, ...], first: Any) -> tuple[str, ...]:
    names: list[str] = []
    for f in fields:
        n = len(_numeric(first, f))
        names += [f] if n == 1 else [f"{f}_{i}" for i in range(n)]
    return tuple(names)
