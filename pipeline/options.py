"""Typed options of the `pipeline` commands (parsed by common/typed_cli.py) and the defaults they share.

A field whose value does not change the bytes a command writes (where to write, how many workers, progress
bars, dry-run knobs) is marked `metadata={"content": False}` (`not_content(...)`); `content_options` lists
the others, which become the dataset's (or cache's) recorded options and decide whether a rerun may resume.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, Literal

import tyro

from common.contract import VGGT_RESOLUTION
from common.typed_cli import NON_NEGATIVE_INT, POSITIVE_FLOAT, POSITIVE_INT, check_ranges, ranged

JPEG_QUALITY = 95  # ingest's JPEG quality (the CLI default; the DROID dry run projects sizes with the same)
# cache-vggt's value types and defaults (the DROID dry run projects with the same)
CACHE_DTYPES = ("int8", "bf16", "fp16")  # int8: per-token float32 scale (pipeline.cache_format)
CACHE_DTYPE = "bf16"
CACHE_RESOLUTION = VGGT_RESOLUTION  # token budget side; the official checkpoint's training resolution
CacheDtype = Literal["int8", "bf16", "fp16"]
# where ingest / cache-vggt run their per-task function (pipeline.executors, docs/cluster.md)
Executor = Literal["local", "ray"]


def not_content(default: Any = dataclasses.MISSING) -> Any:
    """A dataclass field whose value does not change what is written (excluded from `content_options`);
    without a default the option is required."""
    return dataclasses.field(default=default, metadata={"content": False})


def added_later(default: Any) -> Any:
    """A content option added after outputs were written without it: at its default it is left out of
    `content_options`, so those outputs (plans, descriptors) stay valid and byte-identical."""
    return dataclasses.field(default=default, metadata={"omit_at_default": True})


def content_options(opts: Any) -> dict[str, Any]:
    """{field: value} of the fields that change what is written (JSON scalars; other values as repr)."""
    out = {}
    for f in dataclasses.fields(opts):
        if f.metadata.get("content", True) and f.init:
            v = getattr(opts, f.name)
            if f.metadata.get("omit_at_default") and v == f.default:
                continue
            out[f.name] = v if isinstance(v, str | int | float | bool | type(None)) else repr(v)
    return dict(sorted(out.items()))


@dataclasses.dataclass
class IngestOptions:
    """Convert recordings into a sharded dataset directory (options of every source)."""

    srcs: Annotated[
        tuple[str, ...],
        tyro.conf.Positional,
        tyro.conf.arg(metavar="SRC...", help_behavior_hint="(required)"),
    ] = not_content()
    """input files or directories"""
    out: str = not_content()
    """output dataset directory"""
    workers: POSITIVE_INT = not_content(1)
    """worker processes"""
    skip_bad: bool = False
    """skip bad episodes/files instead of stopping; each is listed on stderr and in ingest_report.json"""
    image_encoding: Literal["jpeg", "raw"] = "jpeg"
    """how frames are stored in the shards"""
    jpeg_quality: ranged(int, 1, 100) = JPEG_QUALITY
    """JPEG quality; q95 keeps PSNR above 35 dB on LIBERO-like frames (tested)"""
    max_shard_mb: POSITIVE_FLOAT = 256.0
    """shard size bound in MiB"""
    overwrite: bool = not_content(False)
    """replace an output written with other options"""
    no_progress: bool = not_content(False)
    """hide progress bars"""
    dry_run: bool = not_content(False)
    """print the projected sizes and exit (if the source supports it)"""
    executor: Executor = not_content("local")
    """local: --workers processes on this machine (with RANK/WORLD_SIZE or SLURM_PROCID/SLURM_NTASKS set:
    this rank's tasks i % WORLD_SIZE); ray: Ray tasks on a cluster, largest first, retried when a worker dies
    (docs/cluster.md)"""
    ray_address: str | None = not_content(None)
    """--executor ray: the cluster to join (ray.init(address=...)); default: RAY_ADDRESS, else the latest
    cluster started on this machine, else a new local one"""
    ray_max_tasks: ranged(int, 1, optional=True) = not_content(None)
    """--executor ray: at most N tasks submitted at once (None: no cap, the cluster's free CPUs decide)"""

    def __post_init__(self) -> None:
        check_ranges(self)
        self.srcs = tuple(self.srcs)
        if not self.srcs:
            raise ValueError("give at least one input (SRC...)")
        if self.executor != "ray" and (self.ray_address is not None or self.ray_max_tasks is not None):
            raise ValueError("--ray-address and --ray-max-tasks need --executor ray")
        if self.executor == "ray" and self.workers != 1:
            raise ValueError(
                f"--workers {self.workers} sizes the local process pool; with --executor ray the cluster's "
                "CPUs run the tasks (cap them with --ray-max-tasks)"
            )

    @property
    def progress(self) -> bool:
        return not self.no_progress


@dataclasses.dataclass
class DatasetDir:
    """A dataset directory written by `pipeline ingest`."""

    dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """dataset directory"""


@dataclasses.dataclass
class InspectOptions(DatasetDir):
    """Summarise a dataset directory."""

    json: bool = False
    """print JSON instead of a table"""


@dataclasses.dataclass
class VerifyOptions(DatasetDir):
    """Check checksums, index consistency and readable windows."""

    windows: NON_NEGATIVE_INT = 64
    """random windows to decode"""
    all_frames: bool = False
    """decode every frame of every view (strict: a corrupt JPEG is reported with its shard, episode, view and
    frame); about 1 ms per 180x320 frame per core"""
    no_progress: bool = False
    """hide progress bars"""

    def __post_init__(self) -> None:
        check_ranges(self)

    @property
    def progress(self) -> bool:
        return not self.no_progress


@dataclasses.dataclass
class LeRobotExportOptions:
    """Write a dataset directory as a LeRobot v3.0 dataset through lerobot's own writer (docs/format.md,
    "Export to LeRobot")."""

    dataset: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DATASET")]
    """dataset directory written by `pipeline ingest` (checked like `pipeline verify` before anything is
    written)"""
    out: str = not_content()
    """the LeRobot dataset root to write; it must not exist (or hold this export, finished or not: the rerun
    resumes)"""
    repo_id: str | None = not_content(None)
    """the id to load and push it under (LeRobotDataset(repo_id, root=OUT), lerobot-train --dataset.repo_id);
    LeRobot's files do not record it; default local/<OUT's name>"""
    video: bool = not_content(False)
    """store every view as video (the default, encoded by lerobot's encoder with --vcodec)"""
    images: bool = False
    """store every view as PNG images inside the Parquet files instead of video (keeps any frame times)"""
    vcodec: str | None = None
    """video codec handed to lerobot's encoder (RGBEncoderConfig.vcodec: libsvtav1, h264, hevc, auto, ...);
    default lerobot's own (libsvtav1 in 0.6.1), with its other settings (crf 30, GOP 2, yuv420p)"""
    timestamps: Literal["frames", "grid"] = "frames"
    """per-frame `timestamp`: frames = the dataset's frame times from each episode's first frame (t / fps
    where it has none; with video they must lie within 1e-4 s of t / fps, where LeRobot's reader looks for the
    frames); grid = t / fps, as lerobot's add_frame writes it"""
    no_cameras: bool = False
    """leave the views' camera intrinsics / extrinsics out (by default exported where the dataset has them)"""
    episodes_per_part: POSITIVE_INT = 64
    """consecutive episodes per part: each part is a LeRobot dataset of its own, written by one worker and
    kept on a rerun; the parts are merged by lerobot's aggregate_datasets"""
    workers: POSITIVE_INT = not_content(1)
    """worker processes (each writes whole parts)"""
    overwrite: bool = not_content(False)
    """replace an earlier export to OUT made from another dataset or with other options"""
    no_progress: bool = not_content(False)
    """hide progress bars"""

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.video and self.images:
            raise ValueError("--video and --images exclude each other (video is the default)")
        if self.images and self.vcodec is not None:
            raise ValueError("--vcodec sets the video encoder; --images stores no video")

    @property
    def progress(self) -> bool:
        return not self.no_progress
