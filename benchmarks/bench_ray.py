"""The Ray executor on one machine: ingest scaling (1 vs 2 CPUs) against the local pool, the scheduling overhead
per task, and a projection for DROID's 2048 shards.

Input: synthetic DROID-layout RLDS shards (benchmarks/bench_droid_ingest.py writes them: 180x320 JPEG frames of
smooth moving content, 3 views). Cases, each a whole `pipeline ingest droid` in-process through
`pipeline.cli.main` into a fresh output directory (planning, tasks, merge):

- local-w1 / local-w2: the local executor, `--workers 1` / `--workers 2` (forkserver pool started per run);
- ray-1cpu / ray-2cpu: `--executor ray` on a 2-CPU Ray cluster that this script starts once (`ray.init` is
  not timed), with `--ray-max-tasks 1` (one task at a time: one CPU's worth) and without a cap (both CPUs).
  Ray keeps each job's workers, so after the first (untimed, reported) run they are warm, as in one long
  driver over many shards.

Scheduling overhead: N no-op tasks through `pipeline.executors.run_tasks` (Ray Core, the ingest path), through
Ray Data (`from_items(...).map(...)` with one block per item, the alternative considered) and through an
already-started local process pool; per-task time = wall time / N.

    uv run python benchmarks/bench_ray.py [--shards 8 --episodes 4 --steps 60 --trials 5]

>= 5 interleaved trials for a report (fewer only with --no-doc); min / median / max; load average before and
after; each run adds its own dated section to docs/benchmarks.md (earlier runs stay).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from bench_droid_ingest import DROID_FRAMES, HEIGHT, WIDTH, write_shards
from harness import (
    REPO,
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

sys.path.insert(0, str(REPO / "tests"))

DROID_SHARDS = 2048
CASES = {
    "local-w1": ("local executor, `--workers 1`", ["--workers", "1"]),
    "local-w2": ("local executor, `--workers 2`", ["--workers", "2"]),
    "ray-1cpu": ("`--executor ray --ray-max-tasks 1` (1 CPU)", ["--executor", "ray", "--ray-max-tasks", "1"]),
    "ray-2cpu": ("`--executor ray` (2 CPUs)", ["--executor", "ray"]),
}


@dataclasses.dataclass
class RayBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    shards: ranged(int, 1) = 8
    """RLDS shard files (= ingest tasks)"""
    episodes: ranged(int, 1) = 4
    """episodes per shard"""
    steps: ranged(int, 1) = 60
    """steps per episode"""
    source_quality: ranged(int, 1, 100) = 90
    """JPEG quality of the synthetic RLDS frames"""
    trials: ranged(int, 1) = 5
    """interleaved trials per case (>= 5 unless --no-doc)"""
    noop_tasks: ranged(int, 1) = 200
    """no-op tasks per scheduling-overhead trial"""
    cpus: str = "32,128,512"
    """CPU counts of the DROID projection"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.trials < 5 and not self.no_doc:
            raise ValueError(f"--trials {self.trials}: a report needs >= 5 trials (or pass --no-doc)")


def _noop(i: int) -> int:
    return i


def ingest_rate(src: Path, out: Path, extra: list[str], frames: int) -> float:
    """frames/s of one `pipeline ingest droid` into a fresh `out`."""
    from pipeline.cli import main as pipeline_main

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    rc = pipeline_main(
        ["ingest", "droid", str(src), "--out", str(out), "--format", "rlds", "--no-progress", *extra]
    )
    elapsed = time.perf_counter() - start
    if rc != 0:
        raise SystemExit(f"pipeline ingest droid {' '.join(extra)} failed with exit code {rc}")
    return frames / elapsed


def ms_per_task_core(n: int) -> float:
    from pipeline.executors import run_tasks

    start = time.perf_counter()
    run_tasks(_noop, [(i,) for i in range(n)], [0] * n, lambda i, r: None)
    return (time.perf_counter() - start) / n * 1e3


def ms_per_task_data(n: int) -> float:
    import ray.data

    logging.getLogger("ray.data").setLevel(logging.WARNING)  # no per-execution plan and progress lines
    ray.data.DataContext.get_current().enable_progress_bars = False
    start = time.perf_counter()
    rows = (
        ray.data.from_items([{"i": i} for i in range(n)], override_num_blocks=n).map(lambda r: r).take_all()
    )
    if len(rows) != n:
        raise SystemExit(f"Ray Data returned {len(rows)} rows, expected {n}")
    return (time.perf_counter() - start) / n * 1e3


def ms_per_task_pool(pool: ProcessPoolExecutor, n: int) -> float:
    start = time.perf_counter()
    list(pool.map(_noop, range(n)))
    return (time.perf_counter() - start) / n * 1e3


def main() -> None:
    args = parse(RayBenchOptions, sys.argv[1:], prog="benchmarks/bench_ray.py")
    import ray

    from pipeline.ingest import merge_dataset

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_ray_"))
    frames = args.shards * args.episodes * args.steps
    load_before = load_average()
    pool = None
    try:
        src = work / "src"
        shutil.rmtree(src, ignore_errors=True)
        src.mkdir(parents=True)
        print(f"writing {args.shards} RLDS shards x {args.episodes} episodes x {args.steps} steps, 3 views")
        data = write_shards(args, src)  # reads the same fields as bench_droid_ingest's options
        ray.init(num_cpus=2, include_dashboard=False)
        cold = ingest_rate(src, work / "cold", CASES["ray-2cpu"][1], frames)  # starts the job's workers
        pool = ProcessPoolExecutor(max_workers=2, mp_context=get_context("forkserver"))
        list(pool.map(_noop, range(2)))
        ms_per_task_data(2)  # Ray Data's first execution starts its own machinery
        cases = {
            name: (lambda e=extra: ingest_rate(src, work / "out", e, frames))
            for name, (_, extra) in CASES.items()
        }
        print(f"timing frames/s ({args.trials} trials, {frames} frames of 3 views per trial):")
        rates = interleaved_trials(cases, args.trials)
        overhead_cases = {
            "ray-core": lambda: ms_per_task_core(args.noop_tasks),
            "ray-data": lambda: ms_per_task_data(args.noop_tasks),
            "local-pool": lambda: ms_per_task_pool(pool, args.noop_tasks),
        }
        print(f"timing ms per no-op task ({args.trials} trials of {args.noop_tasks} tasks):")
        overhead = interleaved_trials(overhead_cases, args.trials)
        start = time.perf_counter()
        merge_dataset(work / "out")
        merge_ms = (time.perf_counter() - start) / args.shards * 1e3
        report(args, rates, overhead, cold, merge_ms, data, frames, load_before, load_average())
    finally:
        if pool is not None:
            pool.shutdown()
        if ray.is_initialized():
            ray.shutdown()
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def span(values: list[float], digits: int) -> str:
    return f"{fmt(min(values), digits)} / **{fmt(median(values), digits)}** / {fmt(max(values), digits)}"


def duration(seconds: float) -> str:
    h = seconds / 3600
    return f"{h * 60:,.0f} min" if h < 1 else (f"{h:,.1f} h" if h < 48 else f"{h / 24:,.1f} d")


def report(
    args: RayBenchOptions,
    rates: dict[str, list[float]],
    overhead: dict[str, list[float]],
    cold: float,
    merge_ms: float,
    data: dict[str, float],
    frames: int,
    load_before: str,
    load_after: str,
) -> None:
    med = {k: median(v) for k, v in rates.items()}
    rows = [[label, span(rates[k], 0), f"{med[k] / med['local-w1']:.2f}x"] for k, (label, _) in CASES.items()]
    table = md_table(["executor", "frames/s min / median / max", "vs local --workers 1"], rows)
    labels = {
        "ray-core": "Ray Core tasks (`pipeline.executors.run_tasks`, the ingest path)",
        "ray-data": "Ray Data (`from_items(..., override_num_blocks=N).map(...)`)",
        "local-pool": "local process pool (2 forkserver workers, already started)",
    }
    overhead_table = md_table(
        ["scheduler", "ms per no-op task min / median / max"],
        [[labels[k], span(v, 2)] for k, v in overhead.items()],
    )
    # DROID: 2048 equal shards; every CPU sustains the per-CPU rate of ray-2cpu; dynamic scheduling keeps every
    # CPU busy until the last wave, so the wall time is ceil(2048 / N) task times + per-task overhead + merge.
    per_cpu = med["ray-2cpu"] / 2
    task_s = DROID_FRAMES / DROID_SHARDS / per_cpu
    core_ms = median(overhead["ray-core"])
    proj_rows = []
    for n in (int(c) for c in args.cpus.split(",")):
        waves = math.ceil(DROID_SHARDS / n)
        total = waves * task_s + DROID_SHARDS * core_ms / 1e3 + DROID_SHARDS * merge_ms / 1e3
        proj_rows.append([str(n), str(waves), duration(total)])
    proj = md_table(["CPUs", "waves of tasks", "projected wall time"], proj_rows)
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    body = "\n".join(
        [
            (
                f"Script: `uv run python benchmarks/bench_ray.py --shards {args.shards} --episodes {args.episodes} "
                f"--steps {args.steps} --trials {args.trials} --noop-tasks {args.noop_tasks}` ({stamp})"
            ),
            "",
            *machine_lines({"ray": version("ray"), "tfrecord": version("tfrecord")}),
            (
                f"- data: {args.shards} synthetic DROID-layout RLDS shards x {args.episodes} episodes x "
                f"{args.steps} steps = {frames} frames, 3 views {HEIGHT}x{WIDTH} JPEG (q{args.source_quality}, "
                f"{data['src_mib']:.1f} MiB of TFRecords); JPEG passthrough (the default)"
            ),
            (
                "- each case: `pipeline ingest droid SRC --format rlds` in-process through `pipeline.cli.main`, "
                "fresh output, merge included; Ray: a 2-CPU cluster started once (`ray.init(num_cpus=2)`, not "
                f"timed), its workers warm after a first run (workers starting) that took {frames / cold:.1f} s"
            ),
            f"- load average before / after: {load_before} / {load_after}",
            f"- {args.trials} interleaved trials; medians in bold",
            "",
            table,
            "",
            (
                f"Scaling 1 -> 2 CPUs: Ray {med['ray-2cpu'] / med['ray-1cpu']:.2f}x, local pool "
                f"{med['local-w2'] / med['local-w1']:.2f}x; Ray (2 CPUs) / local (--workers 2) = "
                f"{med['ray-2cpu'] / med['local-w2']:.2f}x."
            ),
            "",
            f"Scheduling overhead ({args.noop_tasks} no-op tasks per trial, 2 CPUs; wall time / tasks):",
            "",
            overhead_table,
            "",
            (
                f"Projection for DROID ({DROID_FRAMES / 1e6:.1f} M frames in {DROID_SHARDS} shards) with the Ray "
                f"executor. Assumptions: shards of equal size ({DROID_FRAMES / DROID_SHARDS:,.0f} frames, "
                f"{task_s:,.0f} s each at the per-CPU rate of ray-2cpu here, {fmt(per_cpu, 0)} frames/s); one task "
                "per CPU and every CPU as fast as one of this machine's; reading the TFRecords and writing the shards "
                f"(shared storage) never the limit; the driver's per-task cost ({core_ms:.2f} ms, measured above) "
                f"paid serially; the merge on the driver {merge_ms:.2f} ms per task (measured on this run's output), "
                "serial; no worker lost (a lost one costs one task time more):"
            ),
            "",
            proj,
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        write_dated_section("ray", "Ray executor: ingest scaling and scheduling overhead", body, stamp)


if __name__ == "__main__":
    main()
