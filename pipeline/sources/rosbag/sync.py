"""Time synchronisation on a frame grid, and the episode boundaries of a bag.

The grid of an episode segment [start, stop) is one frame per message of the reference topic, or
`start + round(k * 1e9 / fps)` ns for k = 0, 1, ... with a fixed fps. Every feature (camera, state part,
action part) is sampled at each frame time t as its latest message at or before t (never a later one: no
future leakage) and is valid when t - stamp <= its max_age_s. A frame with any feature missing (no message
yet) or stale is dropped and counted under that feature; the report per episode is

    {"grid_frames": N, "kept": K, "dropped": {feature: n}, "worst_gap_s": {feature: s}}

where worst_gap_s is the largest age of the sampled message over the grid frames that had one (null when no
frame had any). The action "next state" (no action topic) samples the state at the next grid frame's time;
the last frame has none and is dropped under "action:next_state".
"""

from __future__ import annotations

import dataclasses

import numpy as np

NS = 1_000_000_000


@dataclasses.dataclass
class Feature:
    """One synchronised stream: its sorted stamps (ns) and its staleness bound."""

    name: str  # report key: "images.<view>", "state:<topic>", "action:<topic>", "action:next_state"
    times: np.ndarray  # int64 [M], sorted
    max_age_ns: int
    shift: int = 0  # sample at grid[i + shift] (1: the next frame's time; past the end = missing)


@dataclasses.dataclass
class SyncResult:
    frame_times: np.ndarray  # int64 [K] kept grid times
    index: dict[str, np.ndarray]  # feature -> int64 [K] message index per kept frame
    report: dict


def fps_grid(start_ns: int, stop_ns: int, fps: float) -> np.ndarray:
    """start + round(k * 1e9 / fps) for every k with a time < stop (int64 ns)."""
    count = int((stop_ns - start_ns) * fps / NS) + 2  # at least one past the end, trimmed below
    grid = start_ns + np.round(np.arange(max(count, 0)) * (NS / fps)).astype(np.int64)
    return grid[grid < stop_ns]


def reference_grid(times: np.ndarray, start_ns: int, stop_ns: int) -> np.ndarray:
    """The reference topic's stamps inside [start, stop), one frame each (duplicates kept once)."""
    return np.unique(times[(times >= start_ns) & (times < stop_ns)])


def median_rate(times: np.ndarray) -> float:
    """Frames per second of a stamp series: 1 / median interval."""
    gaps = np.diff(np.unique(times))
    if gaps.size == 0:
        raise ValueError("needs at least two distinct stamps")
    return NS / float(np.median(gaps))


def synchronise(grid: np.ndarray, features: list[Feature]) -> SyncResult:
    """Sample every feature at every grid frame (latest at or before, within max age); keep complete frames."""
    keep = np.ones(len(grid), dtype=bool)
    index: dict[str, np.ndarray] = {}
    dropped: dict[str, int] = {}
    worst: dict[str, float | None] = {}
    for f in features:
        query = np.full(len(grid), -1, dtype=np.int64)
        has_time = np.arange(len(grid)) + f.shift < len(grid)
        query[has_time] = grid[np.arange(len(grid))[has_time] + f.shift]
        idx = np.searchsorted(f.times, query, side="right") - 1  # latest stamp <= query
        seen = has_time & (idx >= 0)
        age = np.where(seen, query - f.times[np.maximum(idx, 0)], 0) if f.times.size else np.zeros_like(query)
        ok = seen & (age <= f.max_age_ns)
        dropped[f.name] = int((~ok).sum())
        worst[f.name] = float(age[seen].max()) / NS if seen.any() else None
        keep &= ok
        index[f.name] = idx
    report = {
        "grid_frames": int(len(grid)),
        "kept": int(keep.sum()),
        "dropped": dropped,
        "worst_gap_s": worst,
    }
    return SyncResult(grid[keep], {k: v[keep] for k, v in index.items()}, report)


def segments(
    stream_times: list[np.ndarray], split_times: np.ndarray | None = None, split_gap_s: float | None = None
) -> list[tuple[int, int]]:
    """Episode boundaries [start, stop) in ns over the mapped streams' stamps.

    Default: one segment from the first to the last stamp of any stream. split_times: each split message
    starts a segment (what precedes the first one belongs to none). split_gap_s: a silence longer than
    this on every stream ends a segment.
    """
    every = np.unique(np.concatenate(stream_times)) if stream_times else np.zeros(0, np.int64)
    if every.size == 0:
        return []
    end = int(every[-1]) + 1
    if split_times is not None:
        starts = np.unique(split_times)
        return [
            (int(s), int(starts[i + 1]) if i + 1 < len(starts) else max(end, int(s) + 1))
            for i, s in enumerate(starts)
        ]
    if split_gap_s is not None:
        cut = np.flatnonzero(np.diff(every) > split_gap_s * NS)  # last index of each segment but the final
        firsts = np.concatenate([[0], cut + 1])
        lasts = np.concatenate([cut, [len(every) - 1]])
        return [(int(every[a]), int(every[b]) + 1) for a, b in zip(firsts, lasts, strict=True)]
    return [(int(every[0]), end)]
