"""`pipeline ingest droid --dry-run`: projected output size and projected VGGT-Omega cache size.

Counts come from the inputs (TFRecord record counts by seeking over the framing, raw folder counts,
LeRobot meta/info.json); frames per episode, the kept fraction (success filter, idle ranges) and bytes
per output frame come from converting a small sample of the first episodes with the chosen options.

The cache projection is the cache stage's own (pipeline.cache.frame_layout / bytes_per_frame: the
encoder's crop + balanced resize, pool_patches' grid, the token file's value and scale sizes) at the 1B
model's token width; cached frames = sum over episodes of ceil(T / frame stride).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from pipeline.options import CACHE_DTYPE, CACHE_DTYPES, CACHE_RESOLUTION, JPEG_QUALITY, bounded, positive
from pipeline.sources.base import BadEpisode, Episode, Source, Task

# Options that only shape the projection (not the written bytes): exclude them from content fingerprints.
DRY_RUN_ARGS = (
    "cache_resolution",
    "cache_frame_stride",
    "cache_pooling",
    "cache_dtype",
    "cache_view",
    "dry_run_sample",
)


def add_dry_run_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("dry run projection (the options of `pipeline cache-vggt`)")
    g.add_argument(
        "--cache-resolution",
        type=bounded(int, 16),
        default=CACHE_RESOLUTION,
        help="VGGT token budget side: (R/16)^2 patches",
    )
    g.add_argument("--cache-frame-stride", type=positive(int), default=1, help="cache every k-th frame")
    g.add_argument(
        "--cache-pooling", type=positive(int), default=1, help="k x k average pooling of patch tokens"
    )
    g.add_argument("--cache-dtype", choices=CACHE_DTYPES, default=CACHE_DTYPE, help="cached value type")
    g.add_argument("--cache-view", default="wrist_left", help="target view of the cache")
    g.add_argument(
        "--dry-run-sample", type=positive(int), default=8, help="episodes converted to measure frame sizes"
    )


def model_token_dim() -> int:
    """Token width of the official 1B VGGT-Omega (what `cache-vggt --checkpoint` would store)."""
    from model.vggt_omega.config import AggregatorConfig

    return 2 * AggregatorConfig().embed_dim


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
        return Task(
            task.task_id, task.paths, {**task.options, "max_records": n if cap is None else min(n, cap)}
        )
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
    resolution = int(getattr(args, "cache_resolution", CACHE_RESOLUTION))
    dtype = str(getattr(args, "cache_dtype", CACHE_DTYPE))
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
    from pipeline.cache import NUM_REGISTER_TOKENS, bytes_per_frame, frame_layout

    view = spec.view(target)
    layout = frame_layout(view.height, view.width, resolution, pooling)
    patches = layout["patch_tokens"]
    per_cached = bytes_per_frame(layout["tokens_per_frame"], model_token_dim(), dtype)
    cached_frames = out_episodes * float(np.mean(cached))
    cache_bytes = cached_frames * per_cached
    lines = [
        f"droid dry run: format {source.fmt}, {len(tasks)} tasks, {n_in} input episodes",
        (
            f"  sample: {inputs_seen} input episodes -> {len(lengths)} output episodes ({bad} bad), "
            f"mean {np.mean(lengths):.1f} frames, {human(float(np.mean(per_frame)))}/frame ({encoding})"
        ),
        f"  projected dataset: {out_episodes:.0f} episodes, {out_frames:.0f} frames, {human(out_bytes)}",
        (
            f"  VGGT cache ({target}, {view.height}x{view.width} -> resolution {resolution}, pooling {pooling}, "
            f"stride {stride}, {dtype}): {patches} patch + {NUM_REGISTER_TOKENS} register tokens = "
            f"{human(per_cached)}/frame x {cached_frames:.0f} frames = {human(cache_bytes)}"
        ),
    ]
    return "\n".join(lines)
