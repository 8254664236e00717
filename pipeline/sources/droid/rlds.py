"""DROID RLDS/TFDS shards (`droid-train.tfrecord-NNNNN-of-02048`, `droid_100`) without TensorFlow.

A TFRecord file is a sequence of records framed as
  uint64 length | uint32 masked_crc32c(length) | data[length] | uint32 masked_crc32c(data)
and every record of a DROID shard is ONE flat `tf.train.Example` per episode: step features are stored
concatenated over the T steps under keys like `steps/observation/joint_position` (float_list of T*7;
TFDS writes float64 tensors as float32 float_list), bools as int64_list, images as a bytes_list of T JPEGs,
texts as a bytes_list of T strings, episode metadata under `episode_metadata/*`. Both CRCs are checked.
The Example is parsed with the protobuf module the `tfrecord` package ships; a bytes_list of length 1 is
kept a list (the `tfrecord` reader's convenience API returns bare bytes then, which would turn a one-step
episode's JPEG into a byte sequence). That module is loaded by itself, without the package's `__init__`,
which imports torch (`tfrecord.torch`): seconds per ingest worker, for a module that needs only protobuf.
"""

from __future__ import annotations

import importlib.util
import io
import json
import struct
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import crc32c
import numpy as np
import simplejpeg
from google.protobuf.message import DecodeError

from pipeline.cameras import fixed_rate_timestamps
from pipeline.shards import decode_jpeg
from pipeline.sources.base import BadEpisode, Episode
from pipeline.sources.droid.common import (
    FPS,
    LANGUAGE_KEYS,
    VIEWS,
    DroidOptions,
    action_parts,
    check_finite,
    episode_path_key,
    finish_episode,
    instructions_for,
    is_success,
    resize_frames,
    state_parts,
)


def _load_example_pb2() -> Any:
    """`tfrecord.example_pb2` without running `tfrecord/__init__` (which imports torch). The module is
    registered under its own name, so a later `import tfrecord` reuses it (one protobuf registration)."""
    name = "tfrecord.example_pb2"
    if name in sys.modules:
        return sys.modules[name]
    package = importlib.util.find_spec("tfrecord")  # locates the package without importing it
    if package is None or not package.submodule_search_locations:
        raise ImportError("the `tfrecord` package is not installed (it provides the Example protobuf)")
    location = Path(next(iter(package.submodule_search_locations))) / "example_pb2.py"
    spec = importlib.util.spec_from_file_location(name, location)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


example_pb2 = _load_example_pb2()

_MASK_DELTA = 0xA282EAD8
JPEG_SOI = b"\xff\xd8"


def masked_crc(data: bytes | memoryview) -> int:
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def is_tfrecord(path: Path) -> bool:
    return path.is_file() and ".tfrecord" in path.name


def find_shards(srcs: list[str]) -> list[Path]:
    """TFRecord files named by SRC (files, or folders searched recursively), sorted, without duplicates."""
    found: set[Path] = set()
    for s in srcs:
        p = Path(s)
        if p.is_dir():
            found.update(q for q in p.rglob("*.tfrecord*") if is_tfrecord(q))
        elif is_tfrecord(p):
            found.add(p)
    return sorted(found)


def read_records(path: str, skip_data: bool = False) -> Iterator[tuple[int, bytes | None] | BadEpisode]:
    """Yield (record index, record bytes) with CRC checks; a corrupt record is yielded as a BadEpisode. A
    bad length CRC or a truncated record ends the file (nothing after it can be located)."""
    with open(path, "rb") as f:
        index = 0
        while True:
            header = f.read(12)
            if not header:
                return
            ep = f"record {index}"
            if len(header) < 12:
                yield BadEpisode(
                    path, ep, "tfrecord.length", f"truncated record header ({len(header)} of 12 bytes)"
                )
                return
            length_bytes, (length_crc,) = header[:8], struct.unpack("<I", header[8:])
            if masked_crc(length_bytes) != length_crc:
                yield BadEpisode(path, ep, "tfrecord.length_crc", "length CRC mismatch (corrupt file)")
                return
            (length,) = struct.unpack("<Q", length_bytes)
            if skip_data:
                here = f.tell()
                f.seek(0, io.SEEK_END)
                if f.tell() < here + length + 4:
                    yield BadEpisode(path, ep, "tfrecord.data", f"truncated record (needs {length} bytes)")
                    return
                f.seek(here + length + 4)
                yield index, None
                index += 1
                continue
            data = f.read(length)
            footer = f.read(4)
            if len(data) < length or len(footer) < 4:
                yield BadEpisode(
                    path, ep, "tfrecord.data", f"truncated record ({len(data)} of {length} data bytes)"
                )
                return
            if masked_crc(data) != struct.unpack("<I", footer)[0]:
                yield BadEpisode(path, ep, "tfrecord.data_crc", "data CRC mismatch (corrupt record)")
            else:
                yield index, data
            index += 1


def count_records(path: str) -> int:
    """Number of records, seeking over the data (raises BadEpisode for a broken framing)."""
    n = 0
    for item in read_records(path, skip_data=True):
        if isinstance(item, BadEpisode):
            raise item
        n += 1
    return n


def parse_example(data: bytes) -> dict[str, Any]:
    """Flat Example -> {key: list[bytes] | np.ndarray(float32) | np.ndarray(int64)}."""
    ex = example_pb2.Example()
    ex.ParseFromString(data)
    out: dict[str, Any] = {}
    for key, feat in ex.features.feature.items():
        kind = feat.WhichOneof("kind")
        if kind == "bytes_list":
            out[key] = list(feat.bytes_list.value)
        elif kind == "float_list":
            out[key] = np.asarray(feat.float_list.value, dtype=np.float32)
        elif kind == "int64_list":
            out[key] = np.asarray(feat.int64_list.value, dtype=np.int64)
        else:
            out[key] = []
    return out


def bytes_list(value: Any) -> list[bytes]:
    """A bytes feature as a list, also when a reader returned a length-1 bytes_list as bare bytes."""
    if isinstance(value, bytes | bytearray):
        return [bytes(value)]
    if isinstance(value, np.ndarray) and value.dtype.kind == "S":
        return [bytes(v) for v in value]
    return list(value)


def read_features_json(shard: Path) -> dict[str, dict[str, Any]]:
    """Flat {key: {"kind", "shape", "dtype"}} from the TFDS features.json beside a shard ({} when absent)."""
    path = shard.parent / "features.json"
    if not path.exists():
        return {}
    try:
        root = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise BadEpisode(str(path), "-", "features.json", f"not valid JSON ({e})") from None
    out: dict[str, dict[str, Any]] = {}

    def walk(node: dict[str, Any], prefix: str) -> None:
        if "featuresDict" in node:
            for k, v in node["featuresDict"]["features"].items():
                walk(v, f"{prefix}{k}/")
        elif "sequence" in node:
            walk(node["sequence"]["feature"], prefix)
        else:
            for kind in ("image", "tensor", "text", "scalar"):
                if kind in node:
                    info = node[kind] or {}
                    shape = [int(d) for d in info.get("shape", {}).get("dimensions", [])]
                    out[prefix.rstrip("/")] = {"kind": kind, "shape": shape, "dtype": info.get("dtype", "")}
                    return

    walk(root, "")
    return out


def read_dataset_info(shard: Path) -> dict[str, Any]:
    """The TFDS dataset_info.json beside a shard ({} when absent)."""
    path = shard.parent / "dataset_info.json"
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise BadEpisode(str(path), "-", "dataset_info.json", f"not valid JSON ({e})") from None


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(H, W) from a JPEG header (no pixel decode; libjpeg-turbo's header reader, ~50x Pillow's per image).
    Raises ValueError on an unreadable header."""
    height, width, _, _ = simplejpeg.decode_jpeg_header(data)
    return height, width


def first_image_sizes(path: str) -> dict[str, tuple[int, int]]:
    """View sizes from the first decodable episode of a shard (used when no features.json is present)."""
    first_error, missing = None, None
    for index, item in enumerate(read_records(path)):
        if isinstance(item, BadEpisode):
            first_error = first_error or item
            continue
        try:
            feats = parse_example(item[1])
        except DecodeError:
            continue
        wanted = [f"steps/observation/{key}" for _, key, _ in VIEWS.values()]
        absent = [k for k in wanted if k not in feats]
        if absent:  # a readable record without DROID's image keys: another dataset's RLDS
            missing = missing or (index, absent, sorted(feats)[:12])
            continue
        try:
            return {
                name: jpeg_size(bytes_list(feats[f"steps/observation/{key}"])[0])
                for name, (_, key, _) in VIEWS.items()
            }
        except (KeyError, IndexError, ValueError):
            continue
    if first_error is not None:  # the file is unreadable as a whole
        raise first_error
    if missing is not None:
        index, absent, found = missing
        raise BadEpisode(
            path,
            f"record {index}",
            absent[0],
            f"not DROID: these DROID keys are missing: {absent} (the record has {found} ...)",
        )
    raise BadEpisode(path, "-", "steps/observation", "no readable episode to take the image sizes from")


def _metadata(feats: dict[str, Any]) -> dict[str, Any]:
    meta: dict[str, Any] = {}
    for key, value in sorted(feats.items()):
        if not key.startswith("episode_metadata/"):
            continue
        name = key.split("/", 1)[1]
        if isinstance(value, list):
            texts = [v.decode(errors="replace") for v in value]
            meta[name] = texts[0] if len(texts) == 1 else texts
        else:
            vals = [float(v) if value.dtype.kind == "f" else int(v) for v in value]
            meta[name] = vals[0] if len(vals) == 1 else vals
    return meta


def _steps(file: str, ep: str, feats: dict[str, Any], key: str, T: int, dim: int) -> np.ndarray:
    full = f"steps/{key}"
    if full not in feats:
        raise BadEpisode(file, ep, full, "key missing")
    arr = feats[full]
    if not isinstance(arr, np.ndarray) or arr.dtype.kind != "f":
        raise BadEpisode(file, ep, full, "expected a float_list")
    if arr.size != T * dim:
        raise BadEpisode(file, ep, full, f"{arr.size} values, expected {T} steps x {dim} = {T * dim}")
    out = arr.reshape(T, dim)  # [T*dim] -> [T, dim]
    check_finite(file, ep, full, out)
    return out


def _images(
    file: str,
    ep: str,
    feats: dict[str, Any],
    key: str,
    T: int,
    size: tuple[int, int],
    decode: bool,
    check: bool = True,
) -> list[bytes] | np.ndarray:
    """One view's JPEGs: decoded (`decode`), or passed through after a strict decode of each (`check`)."""
    full = f"steps/observation/{key}"
    if full not in feats:
        raise BadEpisode(file, ep, full, "key missing (view absent)")
    frames = bytes_list(feats[full])
    if len(frames) != T:
        raise BadEpisode(file, ep, full, f"{len(frames)} images, expected {T} steps")
    for t, data in enumerate(frames):
        if data[:2] != JPEG_SOI:
            raise BadEpisode(file, ep, full, f"step {t}: not JPEG bytes (starts with {data[:4]!r})")
        try:
            got = jpeg_size(data)
        except ValueError as e:
            raise BadEpisode(file, ep, full, f"step {t}: unreadable JPEG ({e})") from None
        if got != size:
            raise BadEpisode(
                file, ep, full, f"step {t}: image {got[0]}x{got[1]}, expected {size[0]}x{size[1]}"
            )
    if not (decode or check):
        return frames
    decoded = []
    for t, data in enumerate(
        frames
    ):  # a full strict decode: libjpeg warnings (corrupt entropy data) are errors
        try:
            rgb = decode_jpeg(data)
        except ValueError as e:
            raise BadEpisode(file, ep, full, f"step {t}: {e}") from None
        if decode:
            decoded.append(rgb)
    return np.stack(decoded) if decode else frames  # [T, H, W, 3] | the checked JPEG bytes


def convert_example(
    opts: DroidOptions, file: str, index: int, feats: dict[str, Any], sizes: dict[str, tuple[int, int]]
) -> Iterator[Episode | BadEpisode]:
    """One parsed RLDS Example -> Episode(s) (several when idle ranges split it), or nothing if filtered."""
    ep = f"{Path(file).name}:{index}"
    meta = _metadata(feats)
    file_path = str(meta.get("file_path", ""))
    success = is_success(file_path)
    if not success and not opts.include_failures:
        return
    if "steps/is_first" not in feats:
        raise BadEpisode(file, ep, "steps/is_first", "key missing (cannot count steps)")
    T = int(feats["steps/is_first"].size)
    if T == 0:
        raise BadEpisode(file, ep, "steps/is_first", "episode has 0 steps")
    state = np.concatenate(
        [_steps(file, ep, feats, f"observation/{k}", T, d) for k, d in state_parts(opts.state_space)], axis=1
    )  # [T, Ds]
    action = np.concatenate(
        [_steps(file, ep, feats, f"action_dict/{k}", T, d) for k, d in action_parts(opts.action_space)],
        axis=1,
    )  # [T, Da]
    decode = opts.decode_jpeg or opts.image_size is not None
    images: dict[str, Any] = {}
    for name, (_, key, _) in VIEWS.items():
        frames = _images(file, ep, feats, key, T, sizes[name], decode, opts.check_jpeg)
        images[name] = resize_frames(frames, opts.image_size) if decode else frames
    texts: list[bytes] = []
    for k in LANGUAGE_KEYS:
        vals = bytes_list(feats.get(f"steps/{k}", []))
        if vals and len(vals) != T:
            raise BadEpisode(file, ep, f"steps/{k}", f"{len(vals)} strings, expected {T} steps")
        texts.extend(vals[:1])
    path_key = episode_path_key(file_path)
    ids = [str(meta.get("uuid", "")), path_key, f"{meta.get('recording_folderpath', '')}--{file_path}"]
    episode = Episode(
        key=ep,
        source_file=file,
        images=images,
        state=state,
        action=action,
        instructions=instructions_for(opts, ids, texts),
        success=success,
        metadata={**meta, "record_index": index},
        timestamps_ns=fixed_rate_timestamps(np.arange(T), FPS),  # RLDS keeps no per-step time
    )
    yield from finish_episode(opts, episode, ids)


def shard_episodes(
    opts: DroidOptions, path: str, sizes: dict[str, tuple[int, int]], max_records: int | None
) -> Iterator[Episode | BadEpisode]:
    for item in read_records(path):
        if isinstance(item, BadEpisode):
            yield item
            continue
        index, data = item
        if max_records is not None and index >= max_records:
            return
        try:
            feats = parse_example(data)
        except DecodeError as e:  # the record is not an Example
            yield BadEpisode(path, f"{Path(path).name}:{index}", "tf.train.Example", f"cannot parse ({e})")
            continue
        try:
            yield from convert_example(opts, path, index, feats, sizes)
        except BadEpisode as err:
            yield err
