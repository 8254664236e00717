"""Atomic local writes and fsspec-aware path handling."""

from __future__ import annotations

import os
from pathlib import Path

import fsspec

from pipeline.schema import FormatError

TMP_SUFFIX = ".tmp"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary sibling + fsync + rename (never a partial file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def open_fs(root: str | os.PathLike) -> tuple[fsspec.AbstractFileSystem | None, str]:
    """A local path -> (None, path); an fsspec URL ("memory://x", "s3://b/x", "file:///x") -> (fs, path)."""
    root = str(root)
    if "://" not in root:
        return None, root.rstrip("/") or "/"
    fs, path = fsspec.core.url_to_fs(root)
    return fs, path.rstrip("/")


def join(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *parts])


class RangedFile:
    """A read-only file (local path or fsspec) opened lazily and once per process, read by (offset, size).

    Picklable without its handle, so readers holding one can be sent into DataLoader workers.
    """

    def __init__(self, path: str, fs: fsspec.AbstractFileSystem | None = None):
        self.path, self.fs = path, fs
        self._f, self._pid = None, None

    def __getstate__(self):
        return {"path": self.path, "fs": self.fs}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._f, self._pid = None, None

    def _handle(self):
        if self._f is None or self._pid != os.getpid():
            self._f = self.fs.open(self.path, "rb") if self.fs is not None else open(self.path, "rb", buffering=0)
            self._pid = os.getpid()
        return self._f

    def size(self) -> int:
        return self._handle().seek(0, os.SEEK_END)

    def read(self, offset: int, size: int) -> bytes:
        """Exactly `size` bytes at `offset`; a short read raises FormatError (truncated file)."""
        f = self._handle()
        f.seek(offset)
        data = f.read(size)
        if len(data) != size:
            raise FormatError(f"{self.path}: truncated (wanted {size} bytes at offset {offset})")
        return data

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
