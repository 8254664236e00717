"""DROID -> LeRobot v3.0 conversion: frames/s of `pipeline export lerobot` (and of RLDS ingest + export) against
LeRobot's own dataset writer fed the same frames.

Input: synthetic DROID-layout RLDS shards (benchmarks/bench_droid_ingest.py's writer: 3 views 180x320 JPEG of
smooth moving content, 15 fps). The peer is what LeRobot's DROID port does once its TensorFlow reader has the
frames: `LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize` with lerobot's defaults (AV1 video),
fed the RLDS frames already decoded to arrays in memory (decoding is not timed for it). Ours, each trial into a
fresh output:

- export: `pipeline export lerobot DS --out OUT --workers N` in-process through `pipeline.cli.main`, from the
  ingested dataset (checks, shard reads and JPEG decoding, lerobot's writer in N processes, lerobot's
  aggregation of the parts);
- ingest + export: `pipeline ingest droid SRC` (JPEG passthrough) then the export with N workers: the whole
  conversion from the RLDS files.

Both sides write the same features with the same encoder settings (lerobot's defaults). Cases interleave over
`--trials` trials after one warm-up run of each; a frame is one timestep (3 images + state + action).

    uv run python benchmarks/bench_lerobot_export.py [--shards 4 --episodes 2 --steps 60 --trials 5]
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

from bench_droid_ingest import FPS, HEIGHT, WIDTH, DroidIngestBenchOptions, write_shards
from harness import (
    REPO,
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

sys.path.insert(0, str(REPO / "tests"))


@dataclasses.dataclass
class LeRobotExportBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    shards: POSITIVE_INT = 4
    """RLDS shard files"""
    episodes: POSITIVE_INT = 2
    """episodes per shard"""
    steps: POSITIVE_INT = 60
    """steps per episode"""
    episodes_per_part: POSITIVE_INT = 2
    """the export's --episodes-per-part (parts are what --workers share)"""
    trials: POSITIVE_INT = 5
    """interleaved trials per case"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""


def peer_inputs(src: Path) -> list[dict]:
    """Every episode of the RLDS shards as LeRobot frames (decoded images, state, action, task), through the
    project's RLDS reader (its output equals what a TFDS reader yields; tests/test_ingest_droid_rlds.py)."""
    from pipeline.shards import decode_jpeg
    from pipeline.sources.base import BadEpisode
    from pipeline.sources.droid import DroidSource
    from pipeline.sources.droid.common import DroidIngestOptions

    source = DroidSource(DroidIngestOptions(srcs=(str(src),), out="unused", no_progress=True))
    episodes = []
    for task in source.tasks([str(src)]):
        for ep in source.episodes(task):
            if isinstance(ep, BadEpisode):
                raise ep
            episodes.append(
                {
                    "images": {v: [decode_jpeg(b) for b in frames] for v, frames in ep.images.items()},
                    "state": ep.state,
                    "action": ep.action,
                    "task": ep.instructions[0],
                }
            )
    return episodes


def lerobot_writer(episodes: list[dict], out: Path, frames: int) -> float:
    """frames/s of LeRobot's own writer (defaults) over the decoded episodes."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    shutil.rmtree(out, ignore_errors=True)
    first = episodes[0]
    features: dict[str, dict] = {
        f"observation.images.{v}": {
            "dtype": "video",
            "shape": (HEIGHT, WIDTH, 3),
            "names": ["height", "width", "channels"],
        }
        for v in first["images"]
    }
    features["observation.state"] = {"dtype": "float32", "shape": (first["state"].shape[1],), "names": None}
    features["action"] = {"dtype": "float32", "shape": (first["action"].shape[1],), "names": None}
    start = time.perf_counter()
    ds = LeRobotDataset.create("bench/droid", fps=FPS, features=features, root=out, robot_type="franka")
    for ep in episodes:
        for t in range(len(ep["action"])):
            frame = {f"observation.images.{v}": imgs[t] for v, imgs in ep["images"].items()}
            ds.add_frame(
                {**frame, "observation.state": ep["state"][t], "action": ep["action"][t], "task": ep["task"]}
            )
        ds.save_episode()
    ds.finalize()
    elapsed = time.perf_counter() - start
    if ds.meta.total_frames != frames:
        raise SystemExit(f"LeRobot's writer wrote {ds.meta.total_frames} frames, expected {frames}")
    return frames / elapsed


def run(argv: list[str]) -> None:
    from pipeline.cli import main as pipeline_main

    if pipeline_main(argv) != 0:
        raise SystemExit(f"pipeline {' '.join(argv[:2])} failed: {argv}")


def export(data: Path, out: Path, workers: int, args: LeRobotExportBenchOptions) -> list[str]:
    shutil.rmtree(out, ignore_errors=True)
    return ["export", "lerobot", str(data), "--out", str(out), "--workers", str(workers),
            "--episodes-per-part", str(args.episodes_per_part), "--no-progress"]  # fmt: skip


def ours(src: Path, data: Path, out: Path, workers: int, ingest: bool, args, frames: int) -> float:
    """frames/s of the export (and, with `ingest`, of the RLDS ingest before it) into fresh outputs."""
    start = time.perf_counter()
    if ingest:
        shutil.rmtree(data, ignore_errors=True)
        run(["ingest", "droid", str(src), "--out", str(data), "--format", "rlds", "--no-progress"])
    run(export(data, out, workers, args))
    return frames / (time.perf_counter() - start)


def main() -> None:
    args = parse(LeRobotExportBenchOptions, sys.argv[1:], prog="benchmarks/bench_lerobot_export.py")
    from pipeline.export_lerobot import quiet_encoders
    from pipeline.sources.lerobot import _offline

    _offline()
    quiet_encoders()  # the same console for both sides
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_lerobot_export_"))
    frames = args.shards * args.episodes * args.steps
    try:
        src, data = work / "src", work / "ds"
        shutil.rmtree(src, ignore_errors=True)
        src.mkdir(parents=True)
        print(
            f"writing {args.shards} RLDS shards x {args.episodes} episodes x {args.steps} steps, 3 views {HEIGHT}x{WIDTH}"
        )
        sizes = write_shards(
            DroidIngestBenchOptions(shards=args.shards, episodes=args.episodes, steps=args.steps), src
        )
        run(["ingest", "droid", str(src), "--out", str(data), "--format", "rlds", "--no-progress"])
        episodes = peer_inputs(src)
        assert sum(len(e["action"]) for e in episodes) == frames
        cases = {
            "LeRobot writer": lambda: lerobot_writer(episodes, work / "peer", frames),
            "export w1": lambda: ours(src, data, work / "out", 1, False, args, frames),
            "export w2": lambda: ours(src, data, work / "out", 2, False, args, frames),
            "ingest + export w2": lambda: ours(src, work / "ds2", work / "out", 2, True, args, frames),
        }
        print("warm-up: every case once (imports, file cache)")
        for fn in cases.values():
            fn()
        print(f"timing frames/s ({args.trials} trials, {frames} frames of 3 views per trial):")
        trials = interleaved_trials(cases, args.trials)
        mib = {
            k: sum(f.stat().st_size for f in (work / k).rglob("*") if f.is_file()) / 2**20
            for k in ("peer", "out")
        }
        check_outputs(work / "peer", work / "out", frames)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    report(args, trials, sizes, mib, frames)


def check_outputs(peer: Path, out: Path, frames: int) -> None:
    """Both outputs load in LeRobotDataset with every frame, and decode to the same first and last images (the
    same frames through the same encoder)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    a = LeRobotDataset("bench/droid", root=peer, return_uint8=True, video_backend="pyav")
    b = LeRobotDataset("bench/out", root=out, return_uint8=True, video_backend="pyav")
    assert len(a) == len(b) == frames and a.meta.video_keys == b.meta.video_keys, (len(a), len(b), frames)
    for i in (0, frames - 1):
        for key in a.meta.video_keys:
            assert bool((a[i][key] == b[i][key]).all()), f"frame {i} {key}: the two outputs differ"


def report(
    args, trials: dict[str, list[float]], sizes: dict[str, float], mib: dict[str, float], frames: int
) -> None:
    rates = {k: median(v) for k, v in trials.items()}
    peer = rates["LeRobot writer"]
    rows = [
        [name, fmt(min(v), 1), fmt(median(v), 1), fmt(max(v), 1), f"{rates[name] / peer:.2f}x"]
        for name, v in trials.items()
    ]
    body = "\n".join(
        [
            (
                f"Script: `uv run python benchmarks/bench_lerobot_export.py --shards {args.shards} --episodes "
                f"{args.episodes} --steps {args.steps} --episodes-per-part {args.episodes_per_part} --trials "
                f"{args.trials}`"
            ),
            "",
            *machine_lines({"av": version("av")}),
            (
                f"- data: {args.shards} synthetic DROID-layout RLDS shards x {args.episodes} episodes x {args.steps} "
                f"steps = {frames} frames, 3 views {HEIGHT}x{WIDTH} JPEG ({sizes['src_mib']:.1f} MiB of TFRecords); "
                f"outputs: LeRobot's writer {mib['peer']:.1f} MiB, ours {mib['out']:.1f} MiB (lerobot's default AV1)"
            ),
            (
                "- LeRobot writer: create / add_frame / save_episode / finalize, lerobot's defaults, fed frames decoded "
                "in memory beforehand; export: `pipeline export lerobot` from the ingested dataset with N workers "
                f"(--episodes-per-part {args.episodes_per_part}, aggregation of the parts included); ingest + export: "
                "`pipeline ingest droid` (passthrough) then the export, from the RLDS files"
            ),
            f"- {args.trials} interleaved trials; frames/s (a frame = one timestep of 3 images + state + action)",
            "",
            md_table(["case", "min", "median", "max", "vs LeRobot writer"], rows),
            "",
            (
                f"Result: the export converts **{rates['export w2']:.1f} frames/s** with 2 workers "
                f"({rates['export w1']:.1f} with 1), LeRobot's own writer {peer:.1f} frames/s on frames it is handed "
                f"decoded; from the RLDS files (ingest + export, 2 workers) {rates['ingest + export w2']:.1f} frames/s."
            ),
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        write_dated_section(
            "lerobot_export",
            "DROID -> LeRobot v3.0: frames/s vs LeRobot's own writer",
            body,
            stamp,
            headlines=[
                Headline(
                    "`pipeline export lerobot` frames/s, 2 workers (DROID layout, 3 views)",
                    f"{rates['export w2']:.1f} ({rates['export w2'] / peer:.2f}x)",
                    f"LeRobot's writer on decoded frames: {peer:.1f}",
                )
            ],
        )


if __name__ == "__main__":
    main()
