"""Loader CPU efficiency: CPU seconds per 1,000 windows summed over every process of the loader (the main process
and its DataLoader workers), beside the bare JPEG decode's CPU for the same windows, at 0 and 2 workers.

A rate in windows/s depends on how many cores the loader gets (at 2 workers on a 2-core machine the workers and
the main process share them); CPU seconds per window do not, so they compare the loader with the work it cannot
avoid, decoding the JPEGs. Per case: `pipeline.loader.window_loader` (the trainer's path: whole batches built by
`WindowDataset.batch`, handed over through the BatchRing with workers) in random order, batch `--batch-size`;
CPU = user + system time of the main process (`resource.getrusage(RUSAGE_SELF)`, all its threads) plus that of
every worker over the timed batches (`/proc/<pid>/stat` of `multiprocessing.active_children()`), after a warm-up
of 2 batches per worker. Bare decode: every view of random windows decoded in one thread from bytes already in
RAM, by `cv2.imdecode` and by simplejpeg (`pipeline.shards.decode_image`, the loader's decoder); the cheaper of
the two is the bound. The cases take turns in >= 5 interleaved trials; min / median / max per case.

Content: `droid` — DROID-shaped episodes (three views of 180x320 JPEG, as DROID's RLDS release stores them: the
synthetic RLDS shards of benchmarks/bench_droid_ingest.py through `pipeline ingest droid` passthrough; the loader
hands frames at the stored size, the resize to the VLM's input happens in the model's processor and cache-vggt's
offline); `96px` — the loader benchmark's set (robosuite's Lift demos re-rendered at 96 px, two views;
`--set96 synthetic`: generated scenes). Goal: <= 1.3x the bare decode's CPU per window. Each run adds a dated
section to docs/benchmarks.md.

    uv run python benchmarks/bench_loader_cpu.py [--trials 5 --windows 2000 --set96 real --no-doc]
"""

from __future__ import annotations

import dataclasses
import itertools
import multiprocessing
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from harness import (
    REPO,
    interleaved_trials,
    load_average,
    machine_lines,
    md_table,
    median,
    write_dated_section,
)
from torch.utils.data import RandomSampler

from common.typed_cli import check_ranges, parse, ranged

sys.path.insert(0, str(REPO / "tests"))

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


@dataclasses.dataclass
class LoaderCpuBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    sets: tuple[Literal["droid", "96px"], ...] = ("droid", "96px")
    """content sets to measure"""
    set96: Literal["real", "synthetic"] = "real"
    """96px set: robosuite's Lift demos re-rendered (as bench_loader.py), or generated scenes"""
    droid_episodes: int = 8
    """DROID-shaped episodes (one RLDS shard holds 4)"""
    droid_steps: int = 60
    """steps per DROID-shaped episode"""
    workers_list: tuple[int, ...] = (0, 2)
    """DataLoader worker counts"""
    batch_size: int = 8
    """windows per batch"""
    horizon: int = 8
    """action chunk T"""
    windows: int = 2000
    """timed windows per loader trial (rounded up to whole batches)"""
    decode_windows: int = 1000
    """windows per bare-decode trial"""
    trials: ranged(int, 1) = 5
    """interleaved trials per case (>= 5 for a result; fewer only to check the script)"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""

    def __post_init__(self) -> None:
        check_ranges(self)


def parse_args() -> LoaderCpuBenchOptions:
    return parse(LoaderCpuBenchOptions, sys.argv[1:], prog="benchmarks/bench_loader_cpu.py")


def make_droid_dataset(work: Path, episodes: int, steps: int) -> Path:
    """`pipeline ingest droid` (RLDS, JPEG passthrough) of bench_droid_ingest's synthetic DROID shards: three
    views of 180x320 smooth moving scenes, 4 episodes per shard -> work/droid_ds (kept when it exists)."""
    from bench_droid_ingest import DroidIngestBenchOptions, cli_args, write_shards

    from pipeline.cli import main as pipeline_main

    out = work / "droid_ds"
    if out.exists():
        return out
    src = work / "droid_src"
    shutil.rmtree(src, ignore_errors=True)
    src.mkdir(parents=True)
    per_shard = min(4, episodes)
    write_shards(
        DroidIngestBenchOptions(shards=-(-episodes // per_shard), episodes=per_shard, steps=steps), src
    )
    if pipeline_main(cli_args(src, out, "passthrough", 1)) != 0:
        raise SystemExit(f"pipeline ingest droid {src} failed")
    return out


def make_96px_dataset(work: Path, content: str) -> Path:
    """bench_loader.py's 96 px content (`pipeline ingest libero` of the same frames, JPEG q95) -> work/96px_ds."""
    from bench_loader import real_episodes
    from episodes import make_episodes, write_libero_files

    from pipeline.cli import main as pipeline_main

    out = work / f"96px_{content}_ds"
    if out.exists():
        return out
    episodes = real_episodes(work, 96) if content == "real" else make_episodes(10, 100, 96)
    write_libero_files(episodes, work / f"96px_{content}_src", num_files=2)
    if pipeline_main(
        ["ingest", "libero", str(work / f"96px_{content}_src"), "--out", str(out), "--no-progress"]
    ):
        raise SystemExit("pipeline ingest libero failed")
    return out


def self_cpu_s() -> float:
    """User + system seconds of this process, all threads."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def pid_cpu_s(pid: int) -> float:
    """User + system seconds of a live process, all threads (/proc/<pid>/stat fields utime, stime)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * TICK_S


def loader_cpu(ds, args: LoaderCpuBenchOptions, workers: int, seed: int) -> tuple[float, float]:
    """(CPU seconds per 1,000 windows over the main process and the workers, windows/s) of the trainer's loader."""
    from pipeline.loader import window_loader

    sampler = RandomSampler(
        ds, replacement=True, num_samples=10**7, generator=torch.Generator().manual_seed(seed)
    )
    loader = window_loader(ds, sampler, args.batch_size, drop_last=True, num_workers=workers)
    it = iter(loader)
    for _ in range(2 * max(workers, 1)):
        next(it)
    pids = [p.pid for p in multiprocessing.active_children()] if workers else []
    if len(pids) != workers:
        raise RuntimeError(f"expected {workers} DataLoader worker processes, found {len(pids)}")
    batches = -(-args.windows // args.batch_size)
    cpu0, wall0 = self_cpu_s() + sum(pid_cpu_s(p) for p in pids), time.perf_counter()
    for _ in range(batches):
        next(it)
    cpu = self_cpu_s() + sum(pid_cpu_s(p) for p in pids) - cpu0
    wall = time.perf_counter() - wall0
    del it
    windows = batches * args.batch_size
    return cpu / windows * 1000, windows / wall


def decode_cpu(ds, windows: int, seed: int, decoder: str) -> float:
    """CPU seconds per 1,000 windows of decoding every view of random windows, one thread, bytes in RAM."""
    import cv2

    from pipeline.shards import decode_image

    rng = np.random.default_rng(seed)
    data = ds.data
    picks = [ds.locate(int(i)) for i in rng.integers(0, len(ds), windows)]
    blobs = [[(data.frame_bytes(e, v, t), data.spec.view(v)) for v in ds.views] for e, t in picks]
    start = self_cpu_s()
    for views in blobs:
        for blob, spec in views:
            if decoder == "cv2":
                cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR_RGB)
            else:
                decode_image(blob, "jpeg", spec.height, spec.width)
    return (self_cpu_s() - start) / windows * 1000


def spread(values: list[float], digits: int = 3) -> str:
    return f"{min(values):.{digits}f} / **{median(values):.{digits}f}** / {max(values):.{digits}f}"


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)  # the main process's intra-op threads would spin and count as loader CPU
    import cv2

    cv2.setNumThreads(1)
    from pipeline.loader import WindowDataset

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_loader_cpu_"))
    load_before = load_average()
    try:
        roots = {}
        for name in args.sets:
            print(f"building the {name} set")
            if name == "droid":
                roots[name] = make_droid_dataset(work, args.droid_episodes, args.droid_steps)
            else:
                roots[name] = make_96px_dataset(work, args.set96)
        datasets = {name: WindowDataset(str(root), horizon=args.horizon) for name, root in roots.items()}
        cases, walls = {}, {}
        draws = itertools.count()
        for name, ds in datasets.items():
            for w in args.workers_list:

                def case(ds=ds, w=w, key=f"{name} loader w{w}") -> float:
                    cpu, rate = loader_cpu(ds, args, w, seed=next(draws))
                    walls.setdefault(key, []).append(rate)
                    return cpu

                cases[f"{name} loader w{w}"] = case
            for decoder in ("cv2", "simplejpeg"):
                cases[f"{name} decode {decoder}"] = lambda ds=ds, d=decoder: decode_cpu(
                    ds, args.decode_windows, next(draws), d
                )
        print(f"CPU seconds per 1,000 windows ({args.trials} interleaved trials per case):")
        results = interleaved_trials(cases, args.trials, log=lambda s: print(s.replace(",", "")))
        report(args, datasets, results, walls, load_before, load_average())
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def report(args, datasets, results, walls, load_before, load_after) -> None:
    rows, headline = [], []
    for name, ds in datasets.items():
        bare = {d: median(results[f"{name} decode {d}"]) for d in ("cv2", "simplejpeg")}
        bound = min(bare.values())
        views = ", ".join(f"{v} {ds.data.spec.view(v).height}x{ds.data.spec.view(v).width}" for v in ds.views)
        for w in args.workers_list:
            key = f"{name} loader w{w}"
            ratio = median(results[key]) / bound
            rows.append(
                [
                    f"{name}: window_loader, {w} workers (main + workers)",
                    spread(results[key]),
                    f"{ratio:.2f}x",
                    f"{median(walls[key]):,.0f}",
                ]
            )
            headline.append(f"{name} {w} workers {ratio:.2f}x ({'met' if ratio <= 1.3 else 'NOT met'})")
        for d in ("cv2", "simplejpeg"):
            label = "cv2.imdecode" if d == "cv2" else "simplejpeg (pipeline.shards.decode_image)"
            rows.append(
                [
                    f"{name}: bare decode, {label}, 1 thread",
                    spread(results[f"{name} decode {d}"]),
                    f"{bare[d] / bound:.2f}x",
                    "-",
                ]
            )
        rows.append(
            [f"{name}: content", f"{len(ds.data.episodes)} episodes, {len(ds):,} windows; {views}", "", ""]
        )
    table = md_table(
        [
            "case",
            "CPU s per 1,000 windows, min / median / max",
            "x the bare decode",
            "windows/s (wall, this machine)",
        ],
        rows,
    )
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    body = "\n".join(
        [
            f"Script: `uv run python benchmarks/bench_loader_cpu.py {' '.join(a for a in sys.argv[1:] if not a.startswith('--work'))}` ({stamp})",
            "",
            *machine_lines(),
            f"- load average before / after: {load_before} / {load_after}",
            f"- batch {args.batch_size}, T = {args.horizon}, random order; {args.windows} timed windows per loader "
            f"trial, {args.decode_windows} per decode trial; {args.trials} interleaved trials",
            "",
            table,
            "",
            "**Result** (goal: <= 1.3x the bare decode's CPU per window): " + "; ".join(headline) + ".",
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        write_dated_section("loader_cpu", "Loader CPU per window vs the bare JPEG decode", body, stamp)


if __name__ == "__main__":
    main()
