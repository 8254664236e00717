"""`pipeline ingest droid --dry-run`: projected output size and projected VGGT-Omega cache size.

Counts come from the inputs (TFRecord record counts by seeking over the framing, raw folder counts,
LeRobot meta/info.json); frames per episode, the kept fraction (success filter, idle ranges) and bytes
per output frame come from converting a small sample of the first episodes with the chosen options.

The cache projection is the cache stage's own (pipeline.cache.frame_layout / bytes_per_frame: the
encoder's crop + balanced resize, pool_patches' grid, the token file's value and scale sizes) at the 1B
model's token width; cached frames = sum over episodes of ceil(T / frame stride).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.sources.base import BadEpisode, Episode, Source, Task
from pipeline.sources.droid.common import DroidIngestOptions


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
    from pipeline.sources.droid import rlds as droid_rlds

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


def dry_run_report(source: Source, srcs: list[str], args: DroidIngestOptions) -> str:
    """Human-readable projection of the dataset and VGGT cache sizes for `source` over `srcs`."""
    tasks = source.tasks(srcs)
    counts = _input_counts(source, tasks)
    n_in = sum(counts)
    sample_n, encoding, quality = args.dry_run_sample, args.image_encoding, args.jpeg_quality
    stride, pooling, resolution = args.cache_frame_stride, args.cache_pooling, args.cache_resolution
    dtype, target = args.cache_dtype, args.cache_view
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
