"""Finding bags among the inputs, and one bag's mapped topics as time-sorted streams."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sources.base import BadEpisode, safe_id
from pipeline.sources.rosbag.decode import DecodeError, stamp_ns
from pipeline.sources.rosbag.readers import BagContents

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
ROS2_METADATA = "metadata.yaml"


@dataclasses.dataclass
class Stream:
    """One mapped topic: its messages sorted by stamp (stable: bag order among equal stamps)."""

    topic: str
    msgtype: str
    times: np.ndarray  # int64 [M] stamps in ns, sorted
    msgs: list[Any]
    time: str = "header"  # the time source of `times`: header (receive for messages without one) or receive


@dataclasses.dataclass
class Recording:
    path: str
    reader: str  # "rosbags" or "mcap"
    streams: dict[str, Stream]
    skipped_channels: dict[str, str] = dataclasses.field(default_factory=dict)  # unmapped, untyped topics


def find_bags(srcs: list[str]) -> list[Path]:
    """Bags given directly (.bag, .db3, .mcap, ROS 2 bag folders) or found under directories; sorted."""
    found: list[Path] = []
    for s in srcs:
        p = Path(s)
        if not p.exists():
            raise BadEpisode(s, "-", "-", "no such file or directory")
        if p.is_file():
            if p.suffix not in BAG_SUFFIXES:
                raise BadEpisode(s, "-", "-", f"not a bag ({', '.join(BAG_SUFFIXES)} or a ROS 2 bag folder)")
            found.append(p)
        elif (p / ROS2_METADATA).exists():
            found.append(p)
        else:
            folders = sorted(m.parent for m in p.rglob(ROS2_METADATA))
            found += folders
            for f in sorted(p.rglob("*")):
                inside = any(folder in f.parents for folder in folders)
                if f.is_file() and f.suffix in BAG_SUFFIXES and not inside:
                    found.append(f)
    return sorted({f.resolve() for f in found})


def bag_task_ids(bags: list[Path]) -> list[str]:
    """Stable, filename-safe, unique ids '<parent>__<name>' (+ '__<n>' on collisions)."""
    ids: list[str] = []
    seen: dict[str, int] = {}
    for b in bags:
        base = safe_id(f"{b.parent.name}__{b.name}")[:150]
        n = seen.get(base, 0)
        seen[base] = n + 1
        ids.append(base if n == 0 else f"{base}__{n}")
    return ids


def build_recording(contents: BagContents, modes: dict[str, str], default: str) -> Recording:
    """Stamp every message (its topic's time source in `modes`, else `default`: header or receive) and
    sort each topic by stamp."""
    streams = {}
    for topic, items in contents.messages.items():
        stamps = []
        mode = modes.get(topic, default)
        for i, (receive_ns, msg) in enumerate(items):
            try:
                stamps.append(stamp_ns(msg, receive_ns, mode))
            except DecodeError as e:
                raise BadEpisode(contents.path, "-", topic, f"message {i}: {e}") from None
        times = np.asarray(stamps, dtype=np.int64)
        order = np.argsort(times, kind="stable")
        streams[topic] = Stream(
            topic, contents.topic_types[topic], times[order], [items[i][1] for i in order], mode
        )
    return Recording(contents.path, contents.reader, streams, contents.skipped_channels)
