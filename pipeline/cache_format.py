"""Token cache files (docs/format.md §Caches): quantisation, pooling, the `.tokens` container, and the
reader that attaches to the window loader.

A `.tokens` file mirrors one dataset shard: for each of its episodes, the cached frames' target-view patch
tokens [F, P, D] and camera+register tokens [F, 17, D] (F = ceil(length / frame_stride)), stored as int8
with a float32 scale per token, or as bf16 / fp16. Layout: magic "GWMCACH1", the arrays, a canonical JSON
footer, then (footer length uint64 LE, magic). A window of T+1 frames is one contiguous read per array.
"""

from __future__ import annotations

import json
import os
import struct
from typing import Any

import numpy as np
import torch

from common.contract import VGGT_SPECIAL_TOKENS
from pipeline.fsutil import RangedFile
from pipeline.options import CACHE_DTYPES
from pipeline.schema import FormatError, dumps

MAGIC = b"GWMCACH1"
TAIL = struct.Struct("<Q8s")
NUM_REGISTER_TOKENS = VGGT_SPECIAL_TOKENS  # camera + register tokens per frame, stored before the patches


def quantize(x: torch.Tensor, dtype: str) -> tuple[np.ndarray, np.ndarray | None]:
    """float [..., N, D] -> (stored values, per-token scale [..., N] or None).

    int8: symmetric per token, scale = max|x| / 127 (0-vectors get scale 1), q = round(x / scale).
    """
    x = x.float()
    if dtype == "int8":
        scale = x.abs().amax(dim=-1).clamp_min(1e-12) / 127.0  # [..., N]
        q = torch.round(x / scale[..., None]).clamp(-127, 127).to(torch.int8)  # [..., N, D]
        return q.numpy(), scale.numpy().astype(np.float32)
    if dtype == "bf16":
        return x.to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16), None
    if dtype == "fp16":
        return x.to(torch.float16).numpy(), None
    raise ValueError(f"unknown cache dtype {dtype!r}; choose one of {CACHE_DTYPES}")


def dequantize(values: np.ndarray, scale: np.ndarray | None, dtype: str) -> torch.Tensor:
    """Inverse of `quantize`: int8 and bf16 -> bfloat16 tensor, fp16 -> float16 tensor."""
    if dtype == "int8":
        return (torch.from_numpy(values).float() * torch.from_numpy(scale)[..., None]).to(torch.bfloat16)
    if dtype == "bf16":
        return torch.from_numpy(values.view(np.int16)).view(torch.bfloat16)
    return torch.from_numpy(values)


def fidelity(x: torch.Tensor, dtype: str) -> dict[str, float]:
    """Measured error of storing `x` [..., N, D] as `dtype`: max abs, relative RMS, mean cosine."""
    x = x.float()
    values, scale = quantize(x, dtype)
    y = dequantize(values, scale, dtype).float()
    err = y - x
    cos = torch.nn.functional.cosine_similarity(
        y.reshape(-1, x.shape[-1]), x.reshape(-1, x.shape[-1]), dim=-1
    )
    return {
        "max_abs_error": float(err.abs().max()),
        "relative_rms_error": float(err.pow(2).mean().sqrt() / x.pow(2).mean().sqrt().clamp_min(1e-12)),
        "mean_cosine": float(cos.mean()),
    }


def pool_patches(patch: torch.Tensor, grid_h: int, grid_w: int, k: int) -> tuple[torch.Tensor, int, int]:
    """k x k average pooling of patch tokens on their grid: [B, P, D] -> [B, P / k^2, D] (grid cropped to
    multiples of k). Returns the pooled tokens and the new grid size."""
    if k == 1:
        return patch, grid_h, grid_w
    batch, num_patches, dim = patch.shape
    if num_patches != grid_h * grid_w:
        raise ValueError(f"{num_patches} patch tokens do not form a {grid_h}x{grid_w} grid")
    grid = patch.reshape(batch, grid_h, grid_w, dim).permute(0, 3, 1, 2)  # [B, D, h, w]
    pooled = torch.nn.functional.avg_pool2d(grid, k)  # [B, D, h/k, w/k]
    new_h, new_w = pooled.shape[-2:]
    return pooled.flatten(2).transpose(1, 2).contiguous(), new_h, new_w  # [B, h*w/k^2, D]


class TokenFileWriter:
    """Writes one `.tokens` file; episodes are added as lists of per-batch chunks."""

    def __init__(self, tmp_path: str, dtype: str):
        self.path, self.dtype = tmp_path, dtype
        self.f = open(tmp_path, "wb")
        self.f.write(MAGIC)
        self.pos = len(MAGIC)
        self.episodes: list[dict[str, Any]] = []

    def _write(self, arr: np.ndarray) -> dict[str, Any]:
        arr = np.ascontiguousarray(arr)
        layout = {"offset": self.pos, "dtype": arr.dtype.str, "shape": list(arr.shape)}
        self.f.write(arr.tobytes())
        self.pos += arr.nbytes
        return layout

    def add_episode(self, key: str, length: int, patch: torch.Tensor, registers: torch.Tensor) -> None:
        """patch [F, P, D], registers [F, 17, D] (float) for the episode's cached frames."""
        arrays = {}
        for name, x in (("patch", patch), ("registers", registers)):
            values, scale = quantize(x, self.dtype)
            arrays[name] = self._write(values)
            if scale is not None:
                arrays[f"{name}_scale"] = self._write(scale)
        self.episodes.append({"key": key, "length": length, "frames": int(patch.shape[0]), "arrays": arrays})

    def close(self) -> None:
        data = dumps({"dtype": self.dtype, "episodes": self.episodes})
        self.f.write(data)
        self.f.write(TAIL.pack(len(data), MAGIC))
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()

    def abort(self) -> None:
        self.f.close()
        if os.path.exists(self.path):
            os.remove(self.path)


class TokenFileReader:
    """Random access to one `.tokens` file (local or fsspec); opens lazily per process."""

    def __init__(self, path: str, fs=None):
        self.path, self.fs = path, fs
        self.file = RangedFile(path, fs)
        self.footer = self._load_footer()

    def _read(self, offset: int, size: int) -> bytes:
        return self.file.read(offset, size)

    def _load_footer(self) -> dict[str, Any]:
        size = self.file.size()
        if size < len(MAGIC) + TAIL.size or self._read(0, len(MAGIC)) != MAGIC:
            raise FormatError(f"{self.path}: not a token cache file")
        length, magic = TAIL.unpack(self._read(size - TAIL.size, TAIL.size))
        if magic != MAGIC:
            raise FormatError(f"{self.path}: bad tail (truncated?)")
        return json.loads(self._read(size - TAIL.size - length, length))

    def frames(self, position: int, name: str, start: int, count: int) -> np.ndarray:
        """Frames [start, start + count) of array `name` of episode `position`."""
        lay = self.footer["episodes"][position]["arrays"][name]
        dtype = np.dtype(lay["dtype"])
        row = int(np.prod(lay["shape"][1:])) * dtype.itemsize
        data = self._read(lay["offset"] + start * row, count * row)
        return np.frombuffer(bytearray(data), dtype=dtype).reshape([count, *lay["shape"][1:]])
