"""`pipeline ingest lerobot` throughput on an SO-101-sized LeRobot v3 dataset: frames/s per worker, beside the cost
of decoding alone and beside reading every frame through `LeRobotDataset` itself.

Input: written with lerobot's own writer (`LeRobotDataset.create` / `add_frame` / `save_episode`, its default
AV1 encoder, as `lerobot-record` writes), 2 cameras 480x640 (`front`, `wrist`) of smooth moving scenes
(benchmarks/episodes.py) at 30 fps, 6-D state and action (SO-101). Three measurements over the same episodes,
interleaved, in one process (1 worker; imports done before timing):

- ingest: the driver's per-task function (`pipeline.ingest.process_task`) over every task: rows, sequential
  decoding, JPEG q95 encoding, shard writing, statistics (what one `--workers` process sustains);
- decode only: `sources.lerobot.decode_video` of every episode and view to RGB arrays (the floor of the above);
- LeRobotDataset[i]: lerobot's own item access over every frame (each item decodes its frames with one seek;
  the way a reader without a sequential path gets every frame; PyAV, or torchcodec when it loads).

A frame = one timestep (2 images + state + action).

    uv run python benchmarks/bench_lerobot_ingest.py [--episodes 2 --seconds 5 --trials 5]
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from harness import (
    Headline,
    fmt,
    interleaved_trials,
    machine_lines,
    md_table,
    median,
    version,
    write_dated_section,
)

from common.typed_cli import POSITIVE_INT, parse

HEIGHT, WIDTH, FPS = 480, 640, 30
CAMERAS = ("front", "wrist")


@dataclasses.dataclass
class LeRobotIngestBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    episodes: POSITIVE_INT = 2
    """episodes in the synthetic dataset"""
    seconds: POSITIVE_INT = 5
    """length of each episode, s (at 30 fps)"""
    trials: POSITIVE_INT = 5
    """interleaved trials per case"""
    work: str | None = None
    """keep the inputs and outputs here (default: a temporary folder, removed)"""
    no_doc: bool = False
    """print only, leave docs/benchmarks.md alone"""


def write_dataset(root: Path, episodes: int, frames: int) -> None:
    from episodes import render_view
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    names = [f"{m}.pos" for m in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")]
    names.append("gripper.pos")
    features = {
        f"observation.images.{c}": {
            "dtype": "video",
            "shape": (HEIGHT, WIDTH, 3),
            "names": ["height", "width", "channels"],
        }
        for c in CAMERAS
    }
    features["observation.state"] = {"dtype": "float32", "shape": (6,), "names": names}
    features["action"] = {"dtype": "float32", "shape": (6,), "names": names}
    ds = LeRobotDataset.create(
        "bench/so101", fps=FPS, features=features, root=root, robot_type="so101_follower"
    )
    rng = np.random.default_rng(0)
    for e in range(episodes):
        views = {c: render_view(frames, WIDTH, rng, wrist=c == "wrist")[:, :HEIGHT] for c in CAMERAS}
        state = rng.uniform(-90, 90, (frames, 6)).astype(np.float32)
        for t in range(frames):
            ds.add_frame(
                {
                    **{f"observation.images.{c}": views[c][t] for c in CAMERAS},
                    "observation.state": state[t],
                    "action": state[t] + 1,
                    "task": "pick up the cube",
                }
            )
        ds.save_episode()
        print(f"  wrote episode {e + 1}/{episodes}", flush=True)
    ds.finalize()


def main() -> None:
    args = parse(LeRobotIngestBenchOptions, sys.argv[1:], prog="benchmarks/bench_lerobot_ingest.py")
    from pipeline.ingest import process_task
    from pipeline.schema import SHARD_DIR
    from pipeline.sources.lerobot import LeRobotIngestOptions, LeRobotSource, decode_video, open_rows

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_lerobot_"))
    root, out = work / "so101", work / "out"
    frames_per_ep = args.seconds * FPS
    total = args.episodes * frames_per_ep
    try:
        if not (root / "meta" / "info.json").exists():
            print(f"writing {args.episodes} episodes x {frames_per_ep} frames, 2 x {HEIGHT}x{WIDTH} AV1")
            write_dataset(root, args.episodes, frames_per_ep)
        opts = LeRobotIngestOptions(srcs=(str(root),), out=str(out), no_progress=True, episodes_per_task=1)
        source = LeRobotSource(opts)
        tasks = source.tasks([str(root)])

        def ingest() -> float:
            shutil.rmtree(out, ignore_errors=True)
            (out / SHARD_DIR).mkdir(parents=True)
            start = time.perf_counter()
            done = sum(process_task("lerobot", opts, t, out)["frames"] for t in tasks)
            assert done == total, (done, total)
            return total / (time.perf_counter() - start)

        def decode_only() -> float:
            start = time.perf_counter()
            ds, table, ep_col = open_rows(root, list(range(args.episodes)))
            n = 0
            for e in range(args.episodes):
                ts = np.asarray(table["timestamp"])[ep_col == e].astype(np.float64)
                for c in CAMERAS:
                    key = f"observation.images.{c}"
                    t0 = float(ds.meta.episodes[e][f"videos/{key}/from_timestamp"])
                    got = decode_video(root / ds.meta.get_video_file_path(e, key), t0 + ts, 1e-4, lambda f: f,
                                       ("bench", str(e), key))  # fmt: skip
                    n += len(got)
            assert n == total * len(CAMERAS)
            return total / (time.perf_counter() - start)

        def lerobot_items() -> float:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            start = time.perf_counter()
            ds = LeRobotDataset("bench/so101", root=root, return_uint8=True)
            for i in range(len(ds)):
                item = ds[i]
            assert item["observation.images.front"].shape == (3, HEIGHT, WIDTH)
            return total / (time.perf_counter() - start)

        cases = {"ingest": ingest, "decode only": decode_only, "LeRobotDataset[i]": lerobot_items}
        for fn in cases.values():  # warm-up: imports, file cache
            fn()
        print(f"timing frames/s ({args.trials} trials, {total} frames of 2 views per trial):")
        trials = interleaved_trials(cases, args.trials)
        mib = sum(f.stat().st_size for f in (out / SHARD_DIR).glob("*.gwms")) / 2**20
        src_mib = sum(f.stat().st_size for f in (root / "videos").rglob("*.mp4")) / 2**20
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)

    rates = {k: median(v) for k, v in trials.items()}
    rows = [
        [name, fmt(min(v), 1), fmt(median(v), 1), fmt(max(v), 1), f"{rates[name] / rates['ingest']:.2f}x"]
        for name, v in trials.items()
    ]
    from pipeline.sources.lerobot import _offline

    _offline()
    from lerobot.utils.import_utils import get_safe_default_video_backend

    body = "\n".join(
        [
            *machine_lines({"av": version("av")}),
            f"- input: {args.episodes} episodes x {frames_per_ep} frames (30 fps), 2 cameras {HEIGHT}x{WIDTH}, "
            f"lerobot's default AV1 encoder, {src_mib:.1f} MiB of video; output: JPEG q95 shards, {mib:.1f} MiB",
            f"- lerobot's decoder here: {get_safe_default_video_backend()}; 1 process, {args.trials} interleaved trials",
            "",
            md_table(["case (frames/s, 1 worker)", "min", "median", "max", "vs ingest"], rows),
            "",
            f"Result: one worker ingests **{rates['ingest']:.1f} frames/s** (2 views of 480x640 each); decoding "
            f"alone runs at {rates['decode only']:.1f} frames/s, so decoding is "
            f"{rates['ingest'] / rates['decode only'] * 100:.0f} % of the ingest time and JPEG encoding, "
            "statistics and writing the rest; reading every frame through LeRobotDataset[i] runs at "
            f"{rates['LeRobotDataset[i]']:.1f} frames/s.",
        ]
    )
    print(body)
    if not args.no_doc:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        headline = Headline(
            "LeRobot (SO-101) ingest, one worker",
            f"{rates['ingest']:.1f} frames/s",
            f"decoding alone: {rates['decode only']:.1f} frames/s",
        )
        write_dated_section(
            "lerobot_ingest",
            "LeRobot (SO-101) ingest: frames/s per worker",
            body,
            stamp,
            headlines=[headline],
        )


if __name__ == "__main__":
    main()
