"""Ingest throughput: `pipeline ingest libero` vs LeRobot's dataset writer (video), same episodes, one run.

Both sides start from the same LIBERO-layout HDF5 files and end with a complete dataset on disk
(statistics and metadata included). Ours runs the CLI entry in-process (`pipeline.cli.main`) with
--workers 1 and 2; LeRobot's side reads each HDF5 file with h5py (what a port script does) and writes
with `LeRobotDataset.create` + `add_frame` + `save_episode` + `finalize`, default codec (libsvtav1), in its
default mode (PNG frames, then encoding, cameras in parallel) and with `streaming_encoding=True`.

    uv run python benchmarks/bench_ingest.py [--episodes 10 --frames 100 --trials 5]

>= 5 interleaved trials; min / median / max of each case; the load average before and after; each run adds its
own section to docs/benchmarks.md (earlier runs stay).
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

from episodes import make_episodes, quiet_third_party_logs, write_lerobot, write_libero_files
from harness import (
    Headline,
    fmt,
    interleaved_trials,
    load_average,
    machine_lines,
    md_table,
    median,
    version,
    write_dated_section,
)

from common.typed_cli import check_ranges, parse, ranged


@dataclasses.dataclass
class IngestBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    episodes: int = 10
    """synthetic episodes"""
    frames: int = 100
    """frames per episode"""
    size: int = 128
    """image side in px"""
    files: int = 2
    """LIBERO task files the episodes are split into"""
    trials: ranged(int, 5) = 5
    """interleaved trials per case (>= 5)"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""

    def __post_init__(self) -> None:
        check_ranges(self)


def parse_args() -> IngestBenchOptions:
    return parse(IngestBenchOptions, sys.argv[1:], prog="benchmarks/bench_ingest.py")


def dir_mib(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20


def main() -> None:
    args = parse_args()
    quiet_third_party_logs()
    import lerobot.datasets.lerobot_dataset

    from pipeline.cli import main as pipeline_main

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_ingest_"))
    frames = args.episodes * args.frames
    sizes: dict[str, float] = {}
    load_before = load_average()
    try:
        print(f"generating {args.episodes} episodes x {args.frames} frames, {args.size} px, 2 views")
        shutil.rmtree(work / "src", ignore_errors=True)
        files = write_libero_files(
            make_episodes(args.episodes, args.frames, args.size), work / "src", args.files
        )

        def ours(workers: int) -> float:
            out = work / f"ours{workers}"
            shutil.rmtree(out, ignore_errors=True)
            start = time.perf_counter()
            rc = pipeline_main(
                [
                    "ingest",
                    "libero",
                    str(work / "src"),
                    "--out",
                    str(out),
                    "--workers",
                    str(workers),
                    "--no-progress",
                ]
            )
            elapsed = time.perf_counter() - start
            if rc != 0:
                raise SystemExit(f"pipeline ingest failed with exit code {rc}")
            sizes[f"ours-w{workers}"] = dir_mib(out)
            return frames / elapsed

        def lerobot(streaming: bool) -> float:
            out = work / f"lerobot{int(streaming)}"
            shutil.rmtree(out, ignore_errors=True)
            start = time.perf_counter()
            write_lerobot(files, out, args.size, streaming_encoding=streaming)
            elapsed = time.perf_counter() - start
            sizes["lerobot-streaming" if streaming else "lerobot-default"] = dir_mib(out)
            return frames / elapsed

        cases = {
            "ours-w1": lambda: ours(1),
            "ours-w2": lambda: ours(2),
            "lerobot-default": lambda: lerobot(False),
            "lerobot-streaming": lambda: lerobot(True),
        }
        print(f"timing frames/s ({args.trials} trials, {frames} frames of 2 views each per trial):")
        trials = interleaved_trials(cases, args.trials)
        report(args, trials, sizes, frames, load_before, load_average())
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def report(
    args,
    trials: dict[str, list[float]],
    sizes: dict[str, float],
    frames: int,
    load_before: str,
    load_after: str,
) -> None:
    rates = {k: median(v) for k, v in trials.items()}
    best = max(("lerobot-default", "lerobot-streaming"), key=rates.get)
    ref = rates[best]
    labels = {
        "ours-w1": "ours: `pipeline ingest libero --workers 1` (JPEG q95)",
        "ours-w2": "ours: `pipeline ingest libero --workers 2` (JPEG q95)",
        "lerobot-default": "LeRobot writer, default (PNG frames, then libsvtav1, cameras in parallel)",
        "lerobot-streaming": "LeRobot writer, `streaming_encoding=True` (libsvtav1)",
    }
    rows = [
        [
            labels[k],
            f"{fmt(min(trials[k]), 1)} / **{fmt(rates[k], 1)}** / {fmt(max(trials[k]), 1)}",
            f"{rates[k] / ref:.2f}x",
            f"{sizes[k]:.1f}",
        ]
        for k in labels
    ]
    table = md_table(["writer", "frames/s min / median / max", f"vs {best} (medians)", "output MiB"], rows)
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    body = "\n".join(
        [
            (
                f"Script: `uv run python benchmarks/bench_ingest.py --episodes {args.episodes} --frames {args.frames} "
                f"--trials {args.trials}` ({stamp})"
            ),
            "",
            *machine_lines({"av": version("av"), "h5py": version("h5py")}),
            (
                f"- data: {args.episodes} synthetic episodes x {args.frames} frames, 2 views {args.size} px, in "
                f"{args.files} LIBERO-layout HDF5 files; a frame = one timestep (both views + state + action)"
            ),
            (
                "- both sides read the same HDF5 files and finish with a complete dataset (stats and metadata); ours "
                "in-process through `pipeline.cli.main`, interpreter and imports already loaded on both sides"
            ),
            f"- load average before / after: {load_before} / {load_after}",
            f"- {args.trials} interleaved trials (ours workers start from a forkserver with the source's modules "
            "preloaded, never more workers than tasks)",
            "",
            table,
            "",
            (
                f"**Result: ours (--workers 1) / LeRobot ({best}) = {rates['ours-w1'] / ref:.1f}x; "
                f"ours (--workers 2) / LeRobot = {rates['ours-w2'] / ref:.1f}x** (goal >= 3x). LeRobot's writer "
                "already uses several processes/threads (one encoder per camera, SVT-AV1 threads). "
                + f"--workers 2 / --workers 1 = {rates['ours-w2'] / rates['ours-w1']:.2f}x on {args.files} input files "
                "(goal >= 1.5x). "
                + "LeRobot's files are smaller (AV1 at crf 30 vs JPEG q95; PSNR of each in the loader section)."
            ),
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        peer = {
            "lerobot-default": "LeRobot writer (default)",
            "lerobot-streaming": "LeRobot writer (`streaming_encoding=True`)",
        }[best]
        headlines = [
            Headline(
                f"ingest frames/s, `pipeline ingest libero --workers {n}`",
                f"{rates[f'ours-w{n}'] / ref:.1f}x",
                peer,
            )
            for n in (1, 2)
        ]
        write_dated_section(
            "ingest", "Ingest: frames/s vs LeRobot's dataset writer", body, stamp, headlines=headlines
        )


if __name__ == "__main__":
    main()
