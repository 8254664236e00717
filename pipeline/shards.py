"""The shard container (docs/format.md §Shard file).

A shard is one file holding whole episodes:

    [magic 8 B "GWMSHRD1"]
    [frame bytes: every image of every episode, view-major within an episode, concatenated]
    [array block: per episode, the state and action arrays, one uint64 offset table per view, and the
     optional per-frame features (frame times, cameras)]
    [footer: canonical JSON (layout of everything above)]
    [footer length: uint64 little-endian][magic 8 B]

The footer and the array block are small (kilobytes per episode); a reader loads both once per shard and
then serves any frame with one ranged read, so a training window costs one read per view (O(1) seeks,
independent of episode length and shard size). Written streaming to a temporary name, then renamed.

Footers are untrusted input: `read_footer` checks every array's name, dtype (the writer's own, ARRAY_DTYPES),
shape and extent against the file before anything is read through it, and the reader checks that the frame
offset tables are monotone inside the frame region; a violation is a FormatError naming the shard, the
episode and the key.
"""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import simplejpeg

from common.contract import ACTION_KEY, STATE_KEY
from pipeline import SCHEMA_VERSION
from pipeline.fsutil import RangedFile, sha256_file  # noqa: F401  (sha256_file re-exported)
from pipeline.schema import FormatError, dumps
from pipeline.sources.base import Camera

MAGIC = b"GWMSHRD1"
TAIL = struct.Struct("<Q8s")  # footer length, magic
TIMESTAMPS = "timestamp_ns"  # the array of frame times, int64 [T]
# the dtypes the writer uses, by array name (a prefix ends with "."); anything else in a footer is refused
ARRAY_DTYPES = {
    STATE_KEY: "<f4",
    ACTION_KEY: "<f4",
    "frames.": "<u8",
    "depth.": "<u8",
    TIMESTAMPS: "<i8",
    "camera.": "<f8",
}


def camera_key(view: str, part: str) -> str:
    """Array name of a view's per-frame camera part ("intrinsics" | "extrinsics")."""
    return f"camera.{view}.{part}"


def encode_image(img: np.ndarray, encoding: str, quality: int) -> bytes:
    """uint8 RGB [H, W, 3] -> bytes (JPEG via OpenCV, deterministic; or raw)."""
    if encoding == "raw":
        return np.ascontiguousarray(img, dtype=np.uint8).tobytes()
    ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV failed to encode a JPEG frame")
    return buf.tobytes()


DEPTH_UNIT_M = 0.001  # depth PNGs hold uint16 millimetres; 0 = no depth (sky / beyond 65.534 m)
DEPTH_MAX_MM = 65534


def encode_depth(depth: np.ndarray) -> bytes:
    """float [H, W] metres (NaN / inf / <= 0 = none) -> 16-bit PNG of millimetres (lossless, deterministic)."""
    depth = np.asarray(depth, dtype=np.float64)
    mm = np.where(np.isfinite(depth) & (depth > 0), np.rint(depth / DEPTH_UNIT_M), 0)
    mm = np.where(mm > DEPTH_MAX_MM, 0, mm).astype(np.uint16)
    ok, buf = cv2.imencode(".png", mm)
    if not ok:
        raise ValueError("OpenCV failed to encode a depth frame")
    return buf.tobytes()


def decode_depth(data: bytes, height: int, width: int) -> np.ndarray:
    """16-bit PNG of millimetres -> float32 [H, W] metres, NaN where there is no depth."""
    mm = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if mm is None or mm.dtype != np.uint16 or mm.shape != (height, width):
        got = "undecodable" if mm is None else f"{mm.dtype} {mm.shape}"
        raise ValueError(f"depth frame is {got}, expected a uint16 {height}x{width} PNG")
    metres = mm.astype(np.float32) / np.float32(
        1 / DEPTH_UNIT_M
    )  # correctly rounded: 501 mm -> float32(0.501)
    metres[mm == 0] = np.nan
    return metres


def decode_jpeg(data: bytes, out: np.ndarray | None = None) -> np.ndarray:
    """JPEG bytes -> uint8 RGB [H, W, 3], strictly: libjpeg's warnings ("Corrupt JPEG data: ...", premature
    end of data), which OpenCV and Pillow only print and decode through, raise ValueError here. libjpeg-turbo
    via simplejpeg; the pixels equal OpenCV's (same library, same IDCT). `out`: a writable C-contiguous uint8
    array to decode into (the returned array is a view of it; check its shape)."""
    try:
        return simplejpeg.decode_jpeg(data, colorspace="rgb", strict=True, buffer=out)
    except ValueError as e:
        raise ValueError(f"corrupt JPEG ({e})") from None


def decode_image(
    data: bytes, encoding: str, height: int, width: int, out: np.ndarray | None = None
) -> np.ndarray:
    """bytes -> uint8 RGB [H, W, 3]; raises ValueError on corrupt data (a libjpeg warning counts). `out`: a
    uint8 [H, W, 3] C-contiguous array to decode into (a batch slot), returned."""
    if encoding == "raw":
        arr = np.frombuffer(data, dtype=np.uint8)
        if arr.size != height * width * 3:
            raise ValueError(f"raw frame has {arr.size} bytes, expected {height * width * 3}")
        if out is None:
            return arr.reshape(height, width, 3)
        out[...] = arr.reshape(height, width, 3)
        return out
    img = decode_jpeg(data, out)
    if img.shape[:2] != (height, width):
        raise ValueError(f"JPEG is {img.shape[1]}x{img.shape[0]}, expected {width}x{height}")
    return img


class ShardWriter:
    """Streams episodes into one shard file at `tmp_path`; `close()` returns the footer dict.

    The caller renames the temporary file into place (see pipeline.ingest), after which it is final.
    """

    def __init__(
        self,
        tmp_path: Path,
        views: list[str],
        encoding: str,
        quality: int,
        depth_views: list[str] | None = None,
        intrinsics_views: list[str] | None = None,
        extrinsics_views: list[str] | None = None,
        timestamps: bool = False,
    ):
        """`depth_views`, `intrinsics_views`, `extrinsics_views`, `timestamps`: the optional features every
        episode of the shard carries (none by default: the bytes of a shard without them are unchanged)."""
        self.path = Path(tmp_path)
        self.views, self.encoding, self.quality = views, encoding, quality
        self.depth_views = list(depth_views or [])
        self.camera_views = {
            "intrinsics": list(intrinsics_views or []),
            "extrinsics": list(extrinsics_views or []),
        }
        self.timestamps = bool(timestamps)
        self.f = open(self.path, "wb")
        self.f.write(MAGIC)
        self.pos = len(MAGIC)
        self.episodes: list[dict[str, Any]] = []
        self._arrays: list[tuple[int, dict[str, np.ndarray]]] = []  # (episode position, arrays)

    @property
    def nbytes(self) -> int:
        return self.pos

    def add_episode(
        self,
        key: str,
        images: dict[str, Any],
        state: np.ndarray,
        action: np.ndarray,
        depth: dict[str, np.ndarray] | None = None,
        timestamps_ns: np.ndarray | None = None,
        cameras: dict[str, Camera] | None = None,
    ) -> None:
        """`depth`: view -> float [T, H, W] metres, for exactly the writer's `depth_views`; `timestamps_ns`
        int64 [T] when the writer has `timestamps`; `cameras`: view -> Camera with the parts of the writer's
        `intrinsics_views` / `extrinsics_views` (validated by check_episode before they get here)."""
        length = int(action.shape[0])
        arrays: dict[str, np.ndarray] = {
            STATE_KEY: np.ascontiguousarray(state, dtype=np.float32),  # [T, Ds]
            ACTION_KEY: np.ascontiguousarray(action, dtype=np.float32),  # [T, Da]
        }
        for view in self.views:
            arrays[f"frames.{view}"] = self._frames(
                images[view],
                length,
                lambda f: (
                    f if isinstance(f, bytes | bytearray) else encode_image(f, self.encoding, self.quality)
                ),
            )
        depth = depth or {}
        if sorted(depth) != sorted(self.depth_views):
            raise ValueError(
                f"episode {key}: depth for views {sorted(depth)}, the dataset has {self.depth_views}"
            )
        for view in self.depth_views:
            if len(depth[view]) != length:
                raise ValueError(f"episode {key}: {len(depth[view])} depth frames of {view}, {length} steps")
            arrays[f"depth.{view}"] = self._frames(depth[view], length, encode_depth)
        if self.timestamps != (timestamps_ns is not None):
            raise ValueError(
                f"episode {key}: frame times given: {timestamps_ns is not None}, "
                f"the shard has them: {self.timestamps}"
            )
        if timestamps_ns is not None:
            arrays[TIMESTAMPS] = np.ascontiguousarray(timestamps_ns, dtype=np.int64)  # [T]
        cameras = cameras or {}
        for part, views in self.camera_views.items():
            given = sorted(v for v, cam in cameras.items() if getattr(cam, part) is not None)
            if given != sorted(views):
                raise ValueError(
                    f"episode {key}: {part} for views {given}, the shard has them for {sorted(views)}"
                )
            for view in views:  # intrinsics [T, 4], extrinsics [T, 4, 4]
                arrays[camera_key(view, part)] = np.ascontiguousarray(
                    getattr(cameras[view], part), dtype=np.float64
                )
        self._arrays.append((len(self.episodes), arrays))
        self.episodes.append({"key": key, "length": length})

    def _frames(self, frames, length: int, encode) -> np.ndarray:
        """Write `length` encoded frames; -> their absolute file offsets uint64 [T + 1]."""
        offsets = np.empty(length + 1, dtype=np.uint64)
        for t in range(length):
            data = encode(frames[t])
            offsets[t] = self.pos
            self.f.write(data)
            self.pos += len(data)
        offsets[length] = self.pos
        return offsets

    def close(self) -> dict[str, Any]:
        """Write the array block and the footer; returns the footer."""
        for position, arrays in self._arrays:
            layout = {}
            for name, arr in arrays.items():
                data = arr.tobytes()
                layout[name] = {"offset": self.pos, "dtype": arr.dtype.str, "shape": list(arr.shape)}
                self.f.write(data)
                self.pos += len(data)
            self.episodes[position]["arrays"] = layout
        footer = {
            "schema_version": SCHEMA_VERSION,
            "image_encoding": self.encoding,
            "views": self.views,
            "episodes": self.episodes,
            # the optional features are listed only when present, so a shard without them keeps its bytes
            **({"depth_views": self.depth_views} if self.depth_views else {}),
            **{f"{part}_views": views for part, views in self.camera_views.items() if views},
            **({"timestamps": True} if self.timestamps else {}),
        }
        data = dumps(footer)
        self.f.write(data)
        self.f.write(TAIL.pack(len(data), MAGIC))
        self.pos += len(data) + TAIL.size
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
        return footer

    def abort(self) -> None:
        """Remove the partial shard; closing flushes, which fails again on a full disk (the file goes anyway)."""
        try:
            self.f.close()
        except OSError:
            pass
        self.path.unlink(missing_ok=True)


def _int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _views_list(path: str, footer: dict[str, Any], key: str, views: list[str]) -> list[str]:
    value = footer.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, str) and v in views for v in value):
        raise FormatError(f"{path}: footer key {key!r}: {value!r} is not a list of the shard's views {views}")
    return value


def _array_dtype(name: str) -> str | None:
    """The dtype the writer uses for array `name` (None: not a name the writer makes)."""
    if name in ARRAY_DTYPES:
        return ARRAY_DTYPES[name]
    prefix = name.split(".", 1)[0] + "."
    return ARRAY_DTYPES.get(prefix) if "." in name else None


def read_footer(file: RangedFile, path: str) -> tuple[dict[str, Any], int]:
    """(footer, its first byte) of a shard, checked against the file before anything is read through it:
    the tail and magic, every episode's `key` / `length`, and every array's name, dtype (ARRAY_DTYPES),
    shape (the writer's shape for its name and length) and extent (inside the array region: after the magic,
    before the footer). Raises FormatError naming `path`, the episode and the key."""
    size = file.size()
    if size < len(MAGIC) + TAIL.size:
        raise FormatError(f"{path}: too small to be a shard ({size} bytes)")
    if file.read(0, len(MAGIC)) != MAGIC:
        raise FormatError(f"{path}: bad magic (not a GWM-VLA shard)")
    footer_len, magic = TAIL.unpack(file.read(size - TAIL.size, TAIL.size))
    if magic != MAGIC or footer_len > size - TAIL.size - len(MAGIC):
        raise FormatError(f"{path}: bad tail (truncated or not a shard)")
    footer_start = size - TAIL.size - footer_len
    try:
        footer = json.loads(file.read(footer_start, footer_len))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(f"{path}: corrupt footer ({e})") from e
    if not isinstance(footer, dict):
        raise FormatError(f"{path}: footer is a JSON {type(footer).__name__}, not an object")
    if footer.get("schema_version") != SCHEMA_VERSION:
        raise FormatError(f"{path}: schema_version {footer.get('schema_version')} != {SCHEMA_VERSION}")
    views = footer.get("views")
    if not isinstance(views, list) or not all(isinstance(v, str) for v in views):
        raise FormatError(f"{path}: footer key 'views': {views!r} is not a list of view names")
    episodes = footer.get("episodes")
    if not isinstance(episodes, list):
        raise FormatError(f"{path}: footer key 'episodes' is not a list")
    depth_views = _views_list(path, footer, "depth_views", views)
    camera_views = {
        part: _views_list(path, footer, f"{part}_views", views) for part in ("intrinsics", "extrinsics")
    }
    timestamps = footer.get("timestamps", False)
    if not isinstance(timestamps, bool):
        raise FormatError(f"{path}: footer key 'timestamps': {timestamps!r} is not true or false")
    for i, ep in enumerate(episodes):
        where = f"{path}: episode {i}"
        if not isinstance(ep, dict) or not isinstance(ep.get("key"), str):
            raise FormatError(f"{where}: not an object with a string 'key'")
        where = f"{path}: episode {i} ({ep['key']})"
        length = ep.get("length")
        if not _int(length) or length < 0:
            raise FormatError(f"{where}: key 'length': {length!r} is not a non-negative integer")
        arrays = ep.get("arrays")
        if not isinstance(arrays, dict):
            raise FormatError(f"{where}: key 'arrays' is not an object")
        expected: dict[str, list[int | None]] = {
            STATE_KEY: [length, None],
            ACTION_KEY: [length, None],
        }
        expected |= {f"frames.{v}": [length + 1] for v in views}
        expected |= {f"depth.{v}": [length + 1] for v in depth_views}
        expected |= {camera_key(v, "intrinsics"): [length, 4] for v in camera_views["intrinsics"]}
        expected |= {camera_key(v, "extrinsics"): [length, 4, 4] for v in camera_views["extrinsics"]}
        if timestamps:
            expected[TIMESTAMPS] = [length]
        missing = sorted(set(expected) - set(arrays))
        if missing:
            raise FormatError(f"{where}: arrays.{missing[0]}: missing (the footer declares it)")
        for name, a in arrays.items():
            _check_array(f"{where}: arrays.{name}", name, a, expected.get(name), footer_start)
    return footer, footer_start


def _check_array(where: str, name: str, a: Any, shape: list[int | None] | None, footer_start: int) -> None:
    """One footer array entry {offset, dtype, shape}: the writer's dtype for its name, the expected shape (None
    entries: any size), and bytes inside [after the magic, footer start). An array this reader does not know
    (a later feature) passes with any of the writer's dtypes and is ignored."""
    if not isinstance(a, dict):
        raise FormatError(f"{where}: not an object with offset, dtype and shape")
    dtype, want = a.get("dtype"), _array_dtype(name)
    allowed = {want} if want is not None else set(ARRAY_DTYPES.values())  # an unknown array: any writer dtype
    if dtype not in allowed:
        raise FormatError(f"{where}: dtype {dtype!r} is not one the writer uses here ({sorted(allowed)})")
    dims, offset = a.get("shape"), a.get("offset")
    if not isinstance(dims, list) or not all(_int(d) and d >= 0 for d in dims):
        raise FormatError(f"{where}: shape {dims!r} is not a list of non-negative integers")
    if shape is not None and (
        len(dims) != len(shape) or any(w is not None and d != w for d, w in zip(dims, shape, strict=True))
    ):
        raise FormatError(
            f"{where}: shape {dims} != {['*' if w is None else w for w in shape]} (the episode's)"
        )
    if not _int(offset):
        raise FormatError(f"{where}: offset {offset!r} is not an integer")
    nbytes = math.prod(dims) * np.dtype(dtype).itemsize
    if offset < len(MAGIC) or offset + nbytes > footer_start:
        raise FormatError(
            f"{where}: {nbytes} bytes at offset {offset} run outside the array region "
            f"[{len(MAGIC)}, {footer_start}) of the file"
        )


@dataclass
class EpisodeArrays:
    state: np.ndarray  # [T, Ds] float32
    action: np.ndarray  # [T, Da] float32
    frame_offsets: dict[str, np.ndarray]  # view -> uint64 [T + 1]
    depth_offsets: dict[str, np.ndarray]  # view -> uint64 [T + 1], the views with ground-truth depth
    timestamps: np.ndarray | None  # int64 [T] frame times (ns), when the shard has them
    cameras: dict[str, Camera]  # view -> per-frame camera, the views the shard has one for


class ShardReader:
    """Random access to one shard, local or through fsspec. Opens its file lazily and per process, so an
    instance can be pickled into DataLoader workers."""

    def __init__(self, path: str, fs=None):
        self.path, self.fs = path, fs
        self.file = RangedFile(path, fs)
        self._read = self.file.read
        self.footer, self.episodes = self._load()

    def __getstate__(self):
        return {
            "path": self.path,
            "fs": self.fs,
            "file": self.file,
            "footer": self.footer,
            "episodes": self.episodes,
        }

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._read = self.file.read

    def _load(self) -> tuple[dict[str, Any], list[EpisodeArrays]]:
        footer, footer_start = read_footer(self.file, self.path)
        # The array block is contiguous: from the first array offset to the footer.
        layouts = [ep["arrays"] for ep in footer["episodes"]]
        offsets = [a["offset"] for lay in layouts for a in lay.values()]
        if not offsets:
            return footer, []
        block_start = min(offsets)
        block = self._read(block_start, footer_start - block_start)
        views, depth_views = footer["views"], footer.get("depth_views", [])
        camera_views = {part: footer.get(f"{part}_views", []) for part in ("intrinsics", "extrinsics")}
        episodes = []
        for i, lay in enumerate(layouts):
            arrs = {}
            for name, a in lay.items():
                arrs[name] = np.frombuffer(
                    block,
                    dtype=np.dtype(a["dtype"]),
                    count=math.prod(a["shape"]),
                    offset=a["offset"] - block_start,
                ).reshape(a["shape"])
            for name in [*(f"frames.{v}" for v in views), *(f"depth.{v}" for v in depth_views)]:
                self._check_offsets(
                    f"episode {i} ({footer['episodes'][i]['key']}): arrays.{name}", arrs[name], block_start
                )
            cameras = {
                v: Camera(
                    intrinsics=arrs.get(camera_key(v, "intrinsics")),
                    extrinsics=arrs.get(camera_key(v, "extrinsics")),
                )
                for v in views
                if v in camera_views["intrinsics"] or v in camera_views["extrinsics"]
            }
            episodes.append(
                EpisodeArrays(
                    state=arrs[STATE_KEY],
                    action=arrs[ACTION_KEY],
                    frame_offsets={v: arrs[f"frames.{v}"] for v in views},
                    depth_offsets={v: arrs[f"depth.{v}"] for v in depth_views},
                    timestamps=arrs.get(TIMESTAMPS),
                    cameras=cameras,
                )
            )
        return footer, episodes

    def _check_offsets(self, where: str, offsets: np.ndarray, frames_end: int) -> None:
        """A frame offset table [T + 1] runs forward inside the frame region [after the magic, array block)."""
        if offsets.size and (int(offsets[0]) < len(MAGIC) or int(offsets[-1]) > frames_end):
            raise FormatError(
                f"{self.path}: {where}: offsets {int(offsets[0])}..{int(offsets[-1])} leave the frame region "
                f"[{len(MAGIC)}, {frames_end})"
            )
        back = np.flatnonzero(offsets[1:] < offsets[:-1])
        if back.size:
            t = int(back[0])
            raise FormatError(
                f"{self.path}: {where}: not monotone: frame {t + 1} starts at {int(offsets[t + 1])}, "
                f"before frame {t} at {int(offsets[t])}"
            )

    def frame_bytes(self, position: int, view: str, t: int) -> bytes:
        offsets = self.episodes[position].frame_offsets[view]
        start, end = int(offsets[t]), int(offsets[t + 1])
        return self._read(start, end - start)

    def depth_bytes(self, position: int, view: str, t: int) -> bytes:
        offsets = self.episodes[position].depth_offsets[view]
        start, end = int(offsets[t]), int(offsets[t + 1])
        return self._read(start, end - start)

    def close(self) -> None:
        self.file.close()
