"""One episode's arrays from the chosen messages: camera frames, state / action vectors and instructions.

The messages were chosen by sync.py (indices into each topic's stamp-sorted messages); here they are
decoded (decode.py), resized (`--image-size`) or passed through as the bag's JPEG bytes, and blended where a
part interpolates. Every failure is a BadEpisode naming the file, the episode, the topic and the message.
"""

from __future__ import annotations

import numpy as np

from pipeline.shards import decode_jpeg
from pipeline.sources.base import BadEpisode
from pipeline.sources.images import resize_frames
from pipeline.sources.rosbag.decode import STRING, DecodeError, decode_image, jpeg_bytes, vector_reader
from pipeline.sources.rosbag.recording import Recording
from pipeline.sources.rosbag.sync import Sample
from pipeline.sources.rosbag.topic_map import VectorPart


def decode_frame(rec: Recording, topic: str, j: int, key: str) -> np.ndarray:
    """Message j of a camera topic -> RGB uint8 [H, W, 3] as recorded."""
    stream = rec.streams[topic]
    try:
        return decode_image(stream.msgtype, stream.msgs[j])
    except DecodeError as e:
        raise BadEpisode(rec.path, key, topic, f"message {j} (stamp {stream.times[j]} ns): {e}") from None


def frames(
    rec: Recording,
    topic: str,
    index: np.ndarray,
    key: str,
    image_size: tuple[int, int] | None,
    passthrough: bool,
) -> tuple[np.ndarray | list[bytes], list[tuple[int, int]]]:
    """The frames of the chosen messages (uint8 [T, H, W, 3], or the bag's JPEG bytes when `passthrough` and
    every one is a JPEG), and each one's recorded (H, W)."""
    stream = rec.streams[topic]
    if passthrough:
        raw = {j: jpeg_bytes(stream.msgtype, stream.msgs[j]) for j in np.unique(index).tolist()}
        jpegs = {j: b for j, b in raw.items() if b is not None}
        if len(jpegs) == len(raw):
            size = _check_jpegs(rec, topic, jpegs, key)
            return [jpegs[j] for j in index.tolist()], [size] * len(index)
    decoded: dict[int, np.ndarray] = {}
    sizes: dict[int, tuple[int, int]] = {}
    out = []
    for j in index.tolist():
        if j not in decoded:
            img = decode_frame(rec, topic, j, key)
            sizes[j] = (int(img.shape[0]), int(img.shape[1]))
            decoded[j] = img if image_size is None else resize_frames(img[None], image_size)[0]
        out.append(decoded[j])
    first = out[0].shape
    for j, f in zip(index.tolist(), out, strict=True):
        if f.shape != first:
            raise BadEpisode(
                rec.path,
                key,
                topic,
                f"message {j} is {f.shape[0]}x{f.shape[1]}, earlier frames {first[0]}x{first[1]}; "
                "give --image-size HxW",
            )
    return np.stack(out), [sizes[j] for j in index.tolist()]  # (T, H, W, 3) uint8


def _check_jpegs(rec: Recording, topic: str, jpegs: dict[int, bytes], key: str) -> tuple[int, int]:
    """Every passed-through JPEG decodes strictly and has the size of the topic's first message (the spec's
    view size); that size."""
    size = decode_frame(rec, topic, 0, key).shape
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
    return int(size[0]), int(size[1])


def vector(rec: Recording, parts: tuple[VectorPart, ...], chosen: dict[str, Sample], key: str) -> np.ndarray:
    """The parts' values at the kept frames, concatenated in map order: float32 [T, D]. An interpolated part
    is (1 - w) * v[before] + w * v[after] (in float64, then float32)."""
    columns = []
    for part in parts:
        stream, s = rec.streams[part.topic], chosen[part.topic]
        try:
            read = vector_reader(part, stream.msgtype, stream.msgs[0])
            dim = len(read(stream.msgs[0]))
            rows = {}
            for j in np.unique(np.concatenate([s.index, s.after])).tolist():
                rows[j] = read(stream.msgs[j])
                if len(rows[j]) != dim:
                    raise DecodeError(f"message {j} gives {len(rows[j])} values, the first gave {dim}")
        except DecodeError as e:
            raise BadEpisode(rec.path, key, part.topic, str(e)) from None
        values = np.stack([rows[j] for j in s.index.tolist()])
        blend = s.weight > 0
        if blend.any():
            later = np.stack([rows[j] for j in s.after[blend].tolist()])
            w = s.weight[blend][:, None]
            values[blend] = (1 - w) * values[blend] + w * later
        columns.append(values)
    return np.concatenate(columns, axis=1).astype(np.float32)  # (T, D)


def episode_instructions(
    rec: Recording, topic: str | None, extra: str | None, first_ns: int, last_ns: int
) -> list[str]:
    """The texts of the instruction topic from the latest at or before the first frame to the last frame,
    then `extra` (--instruction); distinct, in order."""
    texts: list[str] = []
    if topic:
        stream = rec.streams[topic]
        if stream.msgtype != STRING:
            raise BadEpisode(rec.path, "-", topic, f"type {stream.msgtype} is not {STRING}")
        lo = max(int(np.searchsorted(stream.times, first_ns, side="right")) - 1, 0)
        hi = int(np.searchsorted(stream.times, last_ns, side="right"))
        texts = [str(m.data).strip() for m in stream.msgs[lo:hi]]
    if extra:
        texts.append(extra.strip())
    return list(dict.fromkeys(t for t in texts if t))
