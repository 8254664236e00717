"""Shared helpers for HDF5-based recording formats (LIBERO processed demos, raw robosuite demos)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py

from pipeline.sources.base import BadEpisode


def expand_inputs(srcs: list[str], pattern: str = "*.hdf5") -> list[Path]:
    """Files given directly, or found recursively under given directories; sorted, de-duplicated."""
    files: list[Path] = []
    for s in srcs:
        p = Path(s)
        if p.is_dir():
            files.extend(sorted(p.rglob(pattern)))
        elif p.exists():
            files.append(p)
        else:
            raise BadEpisode(s, "-", "-", "no such file or directory")
    return sorted({f.resolve() for f in files})


def task_ids(files: list[Path]) -> list[str]:
    """Stable, filename-safe, unique ids: '<parent>__<stem>' (+ '__<n>' on collisions)."""
    ids, seen = [], {}
    for f in files:
        base = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{f.parent.name}__{f.stem}")[:150]
        n = seen.get(base, 0)
        seen[base] = n + 1
        ids.append(base if n == 0 else f"{base}__{n}")
    return ids


def open_hdf5(path: str) -> h5py.File:
    """Open read-only, turning h5py's errors into a BadEpisode naming the file."""
    try:
        return h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise BadEpisode(path, "-", "-", f"not a readable HDF5 file ({e})") from e


def demo_names(f: h5py.File, path: str) -> list[str]:
    if "data" not in f:
        raise BadEpisode(path, "-", "data", "group missing")
    names = [k for k in f["data"] if k.startswith("demo_")]

    def order(name: str):
        tail = name[len("demo_") :]
        return (0, int(tail), "") if tail.isdigit() else (1, 0, tail)

    return sorted(names, key=order)


def json_attr(group: h5py.Group, key: str, path: str, episode: str = "-"):
    """Parse a JSON string attribute; None when absent."""
    if key not in group.attrs:
        return None
    raw = group.attrs[key]
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError) as e:
        raise BadEpisode(path, episode, key, f"attribute is not valid JSON ({e})") from e


def read_array(group: h5py.Group, key: str, path: str, episode: str, prefix: str = ""):
    """group[key][()], or a BadEpisode naming `prefix + key` (e.g. 'obs/agentview_rgb')."""
    if key not in group:
        raise BadEpisode(path, episode, prefix + key, "dataset missing")
    try:
        return group[key][()]
    except (OSError, KeyError) as e:
        raise BadEpisode(path, episode, prefix + key, f"unreadable ({e})") from e
