"""Atomic local writes and fsspec-aware path handling."""

from __future__ import annotations

import os
from pathlib import Path

import fsspec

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
