"""Time synchronisation on a frame grid, and the episode boundaries of a bag.

Grid of an episode segment: over its synchronised streams (every camera, state part and action part, only
their messages inside the segment) start = the latest first stamp and end = the earliest last stamp, so
that every stream has begun and none has ended; frame k is at `start + round(k * 1e9 / fps)` ns for every
k with a time <= end, or (a reference topic) one frame per distinct reference stamp in [start, end].

Every feature is sampled at each frame time t by its own selection, from the segment's messages only:
- `latest` (default): the last message at or before t (nothing from the future); distance t - stamp;
- `nearest`: the message closest to t, before or after (a tie goes to the earlier one);
- `interpolate` (state / action parts): the messages at or before and after t, linear in time; a message
  exactly at t is used alone; the distance is the larger of the two.
A feature is valid at t when it has its message(s) and the distance is at most its max_age_s. A frame with
any feature invalid is dropped and counted under that feature. The action "next state" (no action topic)
samples the state at the next grid frame's time; the last frame has none.

The report per episode (Episode.metadata["report"], ingest_report.json "episodes"):

    {"grid": {"start_ns", "end_ns", "fps" | "reference"}, "grid_frames": N, "kept": K,
     "dropped": {feature: n}, "dropped_frames": [grid index, ...], "worst_gap_s": {feature: s | null},
     "features": {feature: {"select", "time", "stamp_ns": [K], "age_ns": [K], "stamp_after_ns": [K]?}}}

stamp_ns is the chosen message's stamp per kept frame (interpolate: the one at or before, stamp_after_ns
the one after), age_ns = frame time - stamp_ns (negative: a later message, only with nearest), worst_gap_s
the largest distance over the grid frames that had a message (null when none had one).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

NS = 1_000_000_000
MAX_GRID_FRAMES = 1_000_000  # ~9 h at 30 fps: a longer grid is a wrong fps or broken stamps


class SyncError(ValueError):
    """An episode that cannot be put on a grid; `key` names the topic or map key at fault."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(message)


@dataclasses.dataclass
class Feature:
    """One synchronised stream: its sorted stamps (ns), the segment's slice of them, and how to sample."""

    name: str  # report key: "images.<view>", "state:<topic>", "action:<topic>", "action:next_state"
    times: np.ndarray  # int64 [M] the whole topic's stamps, sorted
    max_age_ns: int
    select: str = "latest"
    shift: int = 0  # sample at grid[i + shift] (1: the next frame's time; past the end = missing)
    lo: int = 0  # the segment's messages are times[lo:hi]
    hi: int | None = None
    time: str = "header"  # the stream's time source, for the report


@dataclasses.dataclass
class Sample:
    """A feature at every grid frame: message indices into the whole topic, -1 where there is none."""

    index: np.ndarray  # int64 [N] the chosen message (interpolate: the one at or before t)
    after: np.ndarray  # int64 [N] interpolate: the one after t (= index when exact); otherwise = index
    weight: np.ndarray  # float64 [N] (t - stamp[index]) / (stamp[after] - stamp[index]); 0 when not blended
    distance: np.ndarray  # int64 [N] ns to the farthest message used, -1 where there is none
    ok: np.ndarray  # bool [N]


@dataclasses.dataclass
class SyncResult:
    frame_times: np.ndarray  # int64 [K] kept grid times
    kept: np.ndarray  # bool [N] over the grid
    samples: dict[str, Sample]  # feature -> its sample at the kept frames (arrays of length K)
    report: dict[str, Any]


def segment_bounds(times: np.ndarray, start_ns: int, stop_ns: int) -> tuple[int, int]:
    """The slice [lo, hi) of sorted `times` inside [start, stop)."""
    lo, hi = np.searchsorted(times, [start_ns, stop_ns], side="left")
    return int(lo), int(hi)


def overlap(features: list[Feature], topics: dict[str, str]) -> tuple[int, int]:
    """(start, end) of the grid: the latest first and the earliest last stamp of the segment's streams.

    `topics` maps feature name -> topic for the messages; only features with shift 0 count (the next-state
    action samples a state topic that is already there)."""
    firsts, lasts = {}, {}
    for f in features:
        if f.shift:
            continue
        seg = f.times[f.lo : f.hi]
        if seg.size == 0:
            raise SyncError(topics[f.name], "the topic has no message in this episode")
        firsts[f.name], lasts[f.name] = int(seg[0]), int(seg[-1])
    start, end = max(firsts.values()), min(lasts.values())
    if start > end:
        late = max(firsts, key=lambda k: firsts[k])
        early = min(lasts, key=lambda k: lasts[k])
        raise SyncError(
            "sync",
            f"the topics never overlap in time: {late} begins at {start / NS:.3f} s, after {early} ended at "
            f"{end / NS:.3f} s",
        )
    return start, end


def fps_grid(start_ns: int, end_ns: int, fps: float) -> np.ndarray:
    """start + round(k * 1e9 / fps) for every k with a time <= end (int64 ns)."""
    count = int((end_ns - start_ns) * fps / NS) + 2  # at least one past the end, trimmed below
    if count > MAX_GRID_FRAMES + 2:
        raise SyncError(
            "fps",
            f"{(end_ns - start_ns) / NS:.1f} s at fps {fps:g} is {count - 2} grid frames (at most "
            f"{MAX_GRID_FRAMES}); a lower fps, or split_gap_s / split_topic for shorter episodes",
        )
    grid = start_ns + np.round(np.arange(count) * NS / fps).astype(np.int64)
    return grid[grid <= end_ns]


def reference_grid(times: np.ndarray, start_ns: int, end_ns: int) -> np.ndarray:
    """The reference topic's distinct stamps inside [start, end], one frame each."""
    return np.unique(times[(times >= start_ns) & (times <= end_ns)])


def median_rate(times: np.ndarray) -> float:
    """Frames per second of a stamp series: 1 / median interval."""
    gaps = np.diff(np.unique(times))
    if gaps.size == 0:
        raise ValueError("needs at least two distinct stamps")
    return NS / float(np.median(gaps))


def sample(grid: np.ndarray, f: Feature) -> Sample:
    """Feature `f` at every grid frame by its selection (module doc)."""
    n = len(grid)
    seg = f.times[f.lo : f.hi]
    has_time = np.arange(n) + f.shift < n
    query = np.zeros(n, dtype=np.int64)
    query[has_time] = grid[np.flatnonzero(has_time) + f.shift]
    before = np.searchsorted(seg, query, side="right") - 1  # last stamp <= t, -1: none
    after = before + 1  # first stamp > t, len(seg): none
    has_before = has_time & (before >= 0)
    has_after = has_time & (after < seg.size)
    t_before, t_after = _stamps_at(seg, before, has_before), _stamps_at(seg, after, has_after)
    weight: np.ndarray = np.zeros(n)
    if f.select == "latest":
        index, other = before, before
        distance = np.where(has_before, query - t_before, -1)
    elif f.select == "nearest":
        later = has_after & (~has_before | (t_after - query < query - t_before))  # a tie: the earlier
        index = np.where(later, after, before)
        other = index
        distance = np.where(later, t_after - query, np.where(has_before, query - t_before, -1))
    elif f.select == "interpolate":
        exact = has_before & (t_before == query)
        index, other = before, np.where(exact, before, after)
        both = has_before & (exact | has_after)
        span = np.where(both & ~exact, t_after - t_before, 1)
        weight = np.where(both & ~exact, (query - t_before) / span, 0.0)
        distance = np.where(
            both,
            np.maximum(query - t_before, np.where(exact, 0, t_after - query)),
            np.where(has_before, query - t_before, -1),
        )
        has_before = both
    else:
        raise ValueError(f"unknown selection {f.select!r}")
    ok = has_before if f.select != "nearest" else (has_before | has_after)
    ok = ok & (distance >= 0) & (distance <= f.max_age_ns)
    found = index >= 0
    return Sample(
        index=np.where(found, index + f.lo, -1).astype(np.int64),
        after=np.where(found, other + f.lo, -1).astype(np.int64),
        weight=weight,
        distance=distance.astype(np.int64),
        ok=ok,
    )


def _stamps_at(seg: np.ndarray, index: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """seg[index] where valid, 0 elsewhere (int64)."""
    if seg.size == 0:
        return np.zeros(len(index), dtype=np.int64)
    return np.where(valid, seg[np.clip(index, 0, seg.size - 1)], 0)


def synchronise(
    grid: np.ndarray,
    features: list[Feature],
    samples: dict[str, Sample],
    checks: dict[str, np.ndarray] | None = None,
    grid_info: dict[str, Any] | None = None,
) -> SyncResult:
    """Keep the grid frames where every feature is valid (and every extra check, e.g. a camera's pose);
    the report of the module doc."""
    checks = checks or {}
    ok = {f.name: samples[f.name].ok for f in features} | checks
    keep = np.ones(len(grid), dtype=bool)
    for mask in ok.values():
        keep &= mask
    report_features = {}
    for f in features:
        s = samples[f.name]
        stamps = f.times[np.maximum(s.index[keep], 0)]
        entry: dict[str, Any] = {
            "select": f.select,
            "time": f.time,
            "stamp_ns": stamps.tolist(),
            "age_ns": (_query(grid, f.shift)[keep] - stamps).tolist(),
        }
        if f.select == "interpolate":
            entry["stamp_after_ns"] = f.times[np.maximum(s.after[keep], 0)].tolist()
        report_features[f.name] = entry
    report = {
        "grid": grid_info or {},
        "grid_frames": int(len(grid)),
        "kept": int(keep.sum()),
        "dropped": {name: int((~mask).sum()) for name, mask in ok.items()},
        "dropped_frames": np.flatnonzero(~keep).tolist(),
        "worst_gap_s": {
            f.name: float(samples[f.name].distance.max()) / NS
            if (samples[f.name].distance >= 0).any()
            else None
            for f in features
        },
        "features": report_features,
    }
    kept = {
        name: Sample(s.index[keep], s.after[keep], s.weight[keep], s.distance[keep], s.ok[keep])
        for name, s in samples.items()
    }
    return SyncResult(grid[keep], keep, kept, report)


def _query(grid: np.ndarray, shift: int) -> np.ndarray:
    """The time each grid frame samples at (the next frame's for shift 1; the last frame has none: its own)."""
    if not shift:
        return grid
    return np.concatenate([grid[shift:], grid[len(grid) - shift :]]) if len(grid) else grid


def segments(
    stream_times: list[np.ndarray], split_times: np.ndarray | None = None, split_gap_s: float | None = None
) -> list[tuple[int, int]]:
    """Episode segments [start, stop) in ns over the mapped streams' stamps (the grid is then the overlap
    of the streams inside each segment).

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
