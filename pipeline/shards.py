"""The shard container (docs/format.md §Shard file).

A shard is one file holding whole episodes:

    [magic 8 B "GWMSHRD1"]
    [frame bytes: every image of every episode, view-major within an episode, concatenated]
    [array block: per episode, the state and action arrays and one uint64 offset table per view]
    [footer: canonical JSON (layout of everything above)]
    [footer length: uint64 little-endian][magic 8 B]

The footer and the array block are small (kilobytes per episode); a reader loads both once per shard and
then serves any frame with one ranged read, so a training window costs one read per view (O(1) seeks,
independent of episode length and shard size). Written streaming to a temporary name, then renamed.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import simplejpeg

from pipeline import SCHEMA_VERSION
from pipeline.fsutil import RangedFile, sha256_file  # noqa: F401  (sha256_file re-exported)
from pipeline.schema import FormatError, dumps

MAGIC = b"GWMSHRD1"
TAIL = struct.Struct("<Q8s")  # footer length, magic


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
    ):
        self.path = Path(tmp_path)
        self.views, self.encoding, self.quality = views, encoding, quality
        self.depth_views = list(depth_views or [])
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
    ) -> None:
        """`depth`: view -> float [T, H, W] metres, for exactly the writer's `depth_views`."""
        length = int(action.shape[0])
        arrays: dict[str, np.ndarray] = {
            "observation.state": np.ascontiguousarray(state, dtype=np.float32),  # [T, Ds]
            "action": np.ascontiguousarray(action, dtype=np.float32),  # [T, Da]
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
            **(
                {"depth_views": self.depth_views} if self.depth_views else {}
            ),  # absent: no depth (same bytes)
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
        self.f.close()
        self.path.unlink(missing_ok=True)


@dataclass
class EpisodeArrays:
    state: np.ndarray  # [T, Ds] float32
    action: np.ndarray  # [T, Da] float32
    frame_offsets: dict[str, np.ndarray]  # view -> uint64 [T + 1]
    depth_offsets: dict[str, np.ndarray]  # view -> uint64 [T + 1], the views with ground-truth depth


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
        size = self.file.size()
        if size < len(MAGIC) + TAIL.size:
            raise FormatError(f"{self.path}: too small to be a shard ({size} bytes)")
        if self._read(0, len(MAGIC)) != MAGIC:
            raise FormatError(f"{self.path}: bad magic (not a GWM-VLA shard)")
        footer_len, magic = TAIL.unpack(self._read(size - TAIL.size, TAIL.size))
        if magic != MAGIC or footer_len > size:
            raise FormatError(f"{self.path}: bad tail (truncated or not a shard)")
        footer_start = size - TAIL.size - footer_len
        try:
            footer = json.loads(self._read(footer_start, footer_len))
        except json.JSONDecodeError as e:
            raise FormatError(f"{self.path}: corrupt footer ({e})") from e
        if footer.get("schema_version") != SCHEMA_VERSION:
            raise FormatError(
                f"{self.path}: schema_version {footer.get('schema_version')} != {SCHEMA_VERSION}"
            )
        # The array block is contiguous: from the first array offset to the footer.
        layouts = [ep["arrays"] for ep in footer["episodes"]]
        if not layouts:
            return footer, []
        block_start = min(a["offset"] for lay in layouts for a in lay.values())
        block = self._read(block_start, footer_start - block_start)
        episodes = []
        for lay in layouts:
            arrs = {}
            for name, a in lay.items():
                dtype = np.dtype(a["dtype"])
                count = int(np.prod(a["shape"]))
                arrs[name] = np.frombuffer(
                    block, dtype=dtype, count=count, offset=a["offset"] - block_start
                ).reshape(a["shape"])
            episodes.append(
                EpisodeArrays(
                    state=arrs["observation.state"],
                    action=arrs["action"],
                    frame_offsets={v: arrs[f"frames.{v}"] for v in footer["views"]},
                    depth_offsets={v: arrs[f"depth.{v}"] for v in footer.get("depth_views", [])},
                )
            )
        return footer, episodes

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
