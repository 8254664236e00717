"""`pipeline ingest droid --dry-run`: projected output size and projected VGGT-Omega cache size.

Counts come from the inputs (TFRecord record counts by seeking over the framing, raw folder counts,
LeRobot meta/info.json); frames per episode, the kept fraction (success filter, idle ranges) and bytes
per output frame come from converting a small sample of the first episodes with the chosen options.

Cache arithmetic (REFERENCE.md section 2; the cache stores the target view only, default wrist):
  bytes per cached frame = tokens x 2048 x bytes/value (+ one fp16 scale per token for int8),
  tokens = patch tokens / pooling^2 + 17 camera/register tokens,
  patch tokens of the balanced resize to a budget of (R/16)^2 patches (sides multiples of 16, aspect
  clamped to [0.5, 2]), or floor(H/16) x floor(W/16) at the native resolution,
  cached frames = sum over episodes of ceil(T / frame stride).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from pipeline.options import JPEG_QUALITY, positive
from pipeline.sources.base import BadEpisode, Episode, Source, Task

PATCH = 16
REGISTER_TOKENS = 17
TOKEN_DIM = 2048
DTYPE_BYTES = {"fp32": 4, "fp16": 2, "bf16": 2, "int8": 1}
# Options that only shape the projection (not the written bytes): exclude them from content fingerprints.
DRY_RUN_ARGS = (
    "cache_resolution", "cache_frame_stride", "cache_pooling", "cache_dtype", "cache_view", "dry_run_sample",
)


def add_dry_run_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("dry run projection")
    g.add_argument("--cache-resolution", default="512", help="VGGT input: token-budget side (e.g. 512) or 'native'")
    g.add_argument("--cache-frame-stride", type=positive(int), default=1, help="cache every k-th frame")
    g.add_argument("--cache-pooling", type=positive(int), default=1, help="k x k average pooling of patch tokens")
    g.add_argument("--cache-dtype", choices=sorted(DTYPE_BYTES), default="fp16", help="cached value type")
    g.add_argument("--cache-view", default="wrist_left", help="target view of the cache")
    g.add_argument("--dry-run-sample", type=positive(int), default=8, help="episodes converted to measure frame sizes")


def balanced_patches(height: int, width: int, budget_side: int) -> tuple[int, int]:
    """(rows, cols) of 16-px patches of the balanced resize of an HxW image to (budget_side/16)^2 patches."""
    budget = (budget_side // PATCH) ** 2
    aspect = min(max(width / height, 0.5), 2.0)
    rows = max(1, round(math.sqrt(budget / aspect)))
    cols = max(1, round(rows * aspect))
    while rows * cols > budget:
        cols -= 1
    return rows, cols


def tokens_per_frame(height: int, width: int, resolution: str, pooling: int) -> tuple[int, int]:
    """(patch tokens after pooling, total tokens incl. the 17 camera/register tokens)."""
    if resolution == "native":
        rows, cols = height // PATCH, width // PATCH
    else:
        rows, cols = balanced_patches(height, width, int(resolution))
    patches = math.ceil(rows / pooling) * math.ceil(cols / pooling)
    return patches, patches + REGISTER_TOKENS


def cache_bytes_per_frame(tokens: int, dtype: str) -> int:
    scale = 2 * tokens if dtype == "int8" else 0  # one fp16 scale per token
    return tokens * TOKEN_DIM * DTYPE_BYTES[dtype] + scale


def human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def frame_bytes(ep: Episode, encoding: str, quality: int) -> float:
    """Mean stored bytes per frame over all views + float32 state and action."""
    import cv2

    total = 4 * (ep.state.shape[1] + ep.action.shape[1]) * ep.length
    for frames in ep.images.values():
        if isinstance(frames, list):
            total += sum(len(b) for b in frames)
        elif encoding == "raw":
            total += frames.nbytes
        else:
            for f in frames:
                _, buf = cv2.imencode(".jpg", f[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
                total += len(buf)
    return total / ep.length


def _input_counts(source, tasks) -> list[int]:
    """Input episodes per task (TFRecord records, raw folders, LeRobot episodes)."""
    from pipeline.sources import droid_rlds

    if source.fmt == "rlds":
        return [t.options.get("max_records") or droid_rlds.count_records(t.paths[0]) for t in tasks]
    if source.fmt == "raw":
        return [len(t.paths) for t in tasks]
    return [len(t.options["episodes"]) for t in tasks]


def _head(source, task: Task, n: int) -> Task:
    """The same task restricted to its first n input episodes."""
    if source.fmt == "rlds":
        cap = task.options.get("max_records")
        return Task(task.task_id, task.paths, {**task.options, "max_records": n if cap is None else min(n, cap)})
    if source.fmt == "raw":
        return Task(task.task_id, task.paths[:n], dict(task.options))
    return Task(task.task_id, task.paths, {**task.options, "episodes": list(task.options["episodes"])[:n]})


def dry_run_report(source: Source, srcs: list[str], args: argparse.Namespace) -> str:
    """Human-readable projection of the dataset and VGGT cache sizes for `source` over `srcs`."""
    tasks = source.tasks(srcs)
    counts = _input_counts(source, tasks)
    n_in = sum(counts)
    sample_n = max(1, int(getattr(args, "dry_run_sample", 8)))
    encoding = getattr(args, "image_encoding", "jpeg")
    quality = int(getattr(args, "jpeg_quality", JPEG_QUALITY))
    stride = max(1, int(getattr(args, "cache_frame_stride", 1)))
    pooling = max(1, int(getattr(args, "cache_pooling", 1)))
    resolution = str(getattr(args, "cache_resolution", "512"))
    dtype = str(getattr(args, "cache_dtype", "fp16"))
    target = str(getattr(args, "cache_view", None) or "wrist_left")
    lengths, per_frame, cached, inputs_seen, bad = [], [], [], 0, 0
    spec = None
    for task, count in zip(tasks, counts, strict=True):
        if inputs_seen >= sample_n:
            break
        take = min(count, sample_n - inputs_seen)
        spec = spec or source.spec(task)
        for item in source.episodes(_head(source, task, take)):
            if isinstance(item, BadEpisode):
                bad += 1
                continue
            lengths.append(item.length)
            per_frame.append(frame_bytes(item, encoding, quality))
            cached.append(math.ceil(item.length / stride))
        inputs_seen += take
    if spec is None or not lengths:
        return f"droid dry run ({source.fmt}): {n_in} input episodes; none kept in a sample of {inputs_seen}"
    kept_ratio = len(lengths) / inputs_seen  # output episodes per input episode (filters, idle splits)
    out_episodes = n_in * kept_ratio
    out_frames = out_episodes * float(np.mean(lengths))
    out_bytes = out_frames * float(np.mean(per_frame))
    view = spec.view(target)
    patches, tokens = tokens_per_frame(view.height, view.width, resolution, pooling)
    cached_frames = out_episodes * float(np.mean(cached))
    cache_bytes = cached_frames * cache_bytes_per_frame(tokens, dtype)
    lines = [
        f"droid dry run: format {source.fmt}, {len(tasks)} tasks, {n_in} input episodes",
        (f"  sample: {inputs_seen} input episodes -> {len(lengths)} output episodes ({bad} bad), "
         f"mean {np.mean(lengths):.1f} frames, {human(float(np.mean(per_frame)))}/frame ({encoding})"),
        f"  projected dataset: {out_episodes:.0f} episodes, {out_frames:.0f} frames, {human(out_bytes)}",
        (f"  VGGT cache ({target}, {view.height}x{view.width} -> resolution {resolution}, pooling {pooling}, "
         f"stride {stride}, {dtype}): {patches} patch + {REGISTER_TOKENS} register tokens = "
         f"{human(cache_bytes_per_frame(tokens, dtype))}/frame x {cached_frames:.0f} frames = {human(cache_bytes)}"),
    ]
    return "\n".join(lines)
