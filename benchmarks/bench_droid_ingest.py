"""DROID RLDS ingest throughput: frames/s per worker, JPEG passthrough vs decode + re-encode, 1 vs 2 workers.

Input: synthetic DROID-like RLDS shards written as TFDS writes DROID (one flat tf.train.Example per episode,
float_list / int64 / bytes_list of JPEGs, TFRecord framing by the `tfrecord` writer; tests/_droid_fixtures.py),
180x320 JPEG frames of smooth moving content (a textured table panning under a drifting camera, sliding
objects, a gripper bar), 3 views. Two measurements of the same conversion:

- end-to-end: the CLI entry in-process (`pipeline.cli.main ingest droid ... --workers N`): planning, worker
  start (spawn, imports), shards, sidecars, merge; what a user waits for on this small input.
- steady state: the driver's per-task function `pipeline.ingest.process_task` in N already-started worker
  processes (imports done), one task per shard; what each worker sustains over DROID's 2048 shards, where
  start-up is amortised. The DROID projection uses this rate.

    uv run python benchmarks/bench_droid_ingest.py [--shards 8 --episodes 4 --steps 60 --trials 5]

A frame is one timestep (3 views + state + action). The DROID projection assumes that every further core
adds what the second one added (linear scaling with the per-worker rate measured at 2 workers).
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from harness import (
    REPO,
    fmt,
    interleaved_trials,
    machine_lines,
    md_table,
    median,
    version,
    write_dated_section,
)

from common.typed_cli import parse

sys.path.insert(0, str(REPO / "tests"))

HEIGHT, WIDTH, FPS = 180, 320, 15
DROID_FRAMES = 27.6e6  # docs/design.md, "Storage arithmetic of caches" (timesteps of 3 views each)
MODES = {"passthrough": [], "decode": ["--decode-jpeg"]}  # mode -> extra CLI args
VIEW_KEYS = ("exterior_image_1_left", "exterior_image_2_left", "wrist_image_left")  # RLDS step keys


@dataclasses.dataclass
class DroidIngestBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    shards: int = 8
    """RLDS shard files (= ingest tasks)"""
    episodes: int = 4
    """episodes per shard"""
    steps: int = 60
    """steps per episode"""
    source_quality: int = 90
    """JPEG quality of the synthetic RLDS frames"""
    trials: int = 5
    """interleaved trials per case"""
    cores: str = "8,32,128,512"
    """core counts for the DROID projection"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not rewrite docs/benchmarks.md"""


def parse_args() -> DroidIngestBenchOptions:
    return parse(DroidIngestBenchOptions, sys.argv[1:], prog="benchmarks/bench_droid_ingest.py")


def render_view(steps: int, rng: np.random.Generator, wrist: bool) -> np.ndarray:
    """uint8 [T, 180, 320, 3]: a smooth scene whose camera drifts and whose objects slide."""
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    yy, xx = yy / HEIGHT, xx / WIDTH  # [H, W] in [0, 1)
    table = rng.uniform(80, 170, size=3).astype(np.float32)  # rgb
    colours = rng.uniform(30, 230, size=(3, 3)).astype(np.float32)  # [objects, rgb]
    centres, phases = rng.uniform(0.25, 0.75, size=(3, 2)), rng.uniform(0, 2 * np.pi, size=(3, 2))
    speeds = rng.uniform(0.3, 1.2, size=(3, 2)) * (2.0 if wrist else 1.0)
    radius = (0.18 if wrist else 0.07) * rng.uniform(0.8, 1.2, size=3)
    grain = rng.uniform(15, 35, size=2)
    frames = np.empty((steps, HEIGHT, WIDTH, 3), np.uint8)
    for t in range(steps):
        s = t / FPS
        pan = (0.2 if wrist else 0.04) * s
        u, v = xx + pan + 0.03 * np.sin(0.7 * s), yy + 0.02 * np.cos(0.5 * s)  # camera motion [H, W]
        texture = 14 * np.sin(grain[0] * u + 3 * np.sin(7 * v)) * np.cos(grain[1] * v)  # wood-like grain
        img = (table[None, None] + texture[..., None]) * (0.75 + 0.35 * (1 - v))[..., None]  # [H, W, 3]
        for k in range(3):
            cx = centres[k, 0] + pan + 0.18 * np.sin(speeds[k, 0] * s + phases[k, 0])
            cy = centres[k, 1] + 0.12 * np.sin(speeds[k, 1] * s + phases[k, 1])
            d2 = (((u - cx) * WIDTH / HEIGHT) ** 2 + (v - cy) ** 2) / radius[k] ** 2  # [H, W]
            mask = np.clip(1.5 - d2, 0, 1)[..., None]  # soft-edged disc
            img = img * (1 - mask) + colours[k] * (1.1 - 0.3 * np.sqrt(np.minimum(d2, 1)))[..., None] * mask
        bar = (np.abs(xx - 0.5 - 0.25 * np.sin(0.9 * s)) < 0.03) & (yy < 0.35 + 0.1 * np.sin(0.6 * s))
        img[bar] = (60, 60, 65)
        frames[t] = np.clip(img, 0, 255).astype(np.uint8)
    return frames


def warm_worker() -> None:
    """Runs once in each pool process: the imports a worker needs, then a pause so every process gets one."""
    import pipeline.ingest
    import pipeline.sources.droid  # noqa: F401

    time.sleep(1.0)


def episode_features(rng: np.random.Generator, steps: int, file_path: str, quality: int) -> tuple[dict, int]:
    """Flat TFDS features of one DROID episode ({key: (value, tfrecord dtype)}) and its JPEG bytes."""
    from _droid_fixtures import ACTION_DICT, OBS, jpeg

    feats: dict = {}
    s = np.arange(steps)[:, None] / FPS  # [T, 1]
    for group, dims in (("observation", OBS), ("action_dict", ACTION_DICT)):
        for k, d in dims.items():
            v = np.sin(rng.uniform(0.2, 1.0, (1, d)) * s + rng.uniform(0, 6, (1, d)))  # [T, d] smooth
            feats[f"steps/{group}/{k}"] = (v.reshape(-1), "float")
    feats["steps/action"] = (rng.standard_normal(steps * 7), "float")
    nbytes = 0
    for view in VIEW_KEYS:
        frames = [jpeg(f, quality) for f in render_view(steps, rng, wrist=view.startswith("wrist"))]
        nbytes += sum(map(len, frames))
        feats[f"steps/observation/{view}"] = (frames, "byte")
    first, last = np.zeros(steps, np.int64), np.zeros(steps, np.int64)
    first[0], last[-1] = 1, 1
    text = b"put the marker in the bowl"
    feats.update(
        {
            "steps/is_first": (first, "int"),
            "steps/is_last": (last, "int"),
            "steps/is_terminal": (last, "int"),
            "steps/discount": (np.ones(steps), "float"),
            "steps/reward": (last.astype(float), "float"),
            "steps/language_instruction": ([text] * steps, "byte"),
            "steps/language_instruction_2": ([b""] * steps, "byte"),
            "steps/language_instruction_3": ([b""] * steps, "byte"),
            "episode_metadata/file_path": ([file_path.encode()], "byte"),
            "episode_metadata/recording_folderpath": ([file_path.rsplit("/", 1)[0].encode()], "byte"),
        }
    )
    return feats, nbytes


def write_shards(args: DroidIngestBenchOptions, src: Path) -> dict[str, float]:
    from _droid_fixtures import droid_path, write_rlds

    rng = np.random.default_rng(0)
    jpeg_bytes = 0
    for i in range(args.shards):
        episodes = []
        for e in range(args.episodes):
            path = droid_path("AUTOLab", "success", "2023-07-12", f"Wed_Jul_12_{i:02d}:{e:02d}:00_2023")
            feats, n = episode_features(rng, args.steps, path, args.source_quality)
            jpeg_bytes += n
            episodes.append({"feats": feats})
        write_rlds(src / f"droid-train.tfrecord-{i:05d}-of-{args.shards:05d}", episodes)
    images = args.shards * args.episodes * args.steps * len(VIEW_KEYS)
    return {
        "mean_jpeg_kib": jpeg_bytes / images / 1024,
        "src_mib": sum(f.stat().st_size for f in src.iterdir()) / 2**20,
    }


def cli_args(src: Path, out: Path, mode: str, workers: int) -> list[str]:
    return [
        "ingest",
        "droid",
        str(src),
        "--out",
        str(out),
        "--format",
        "rlds",
        "--workers",
        str(workers),
        "--no-progress",
        *MODES[mode],
    ]


def end_to_end(src: Path, out: Path, mode: str, workers: int, frames: int) -> float:
    """frames/s of one `pipeline ingest droid` run through the CLI entry (fresh output directory)."""
    from pipeline.cli import main as pipeline_main

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    rc = pipeline_main(cli_args(src, out, mode, workers))
    elapsed = time.perf_counter() - start
    if rc != 0:
        raise SystemExit(f"pipeline ingest droid ({mode}, {workers} workers) failed with exit code {rc}")
    return frames / elapsed


def steady(pool: ProcessPoolExecutor, src: Path, out: Path, mode: str, workers: int, frames: int) -> float:
    """frames/s of the driver's process_task over every shard in an already-started pool of `workers`."""
    from pipeline.cli import ingest_options
    from pipeline.ingest import process_task
    from pipeline.schema import SHARD_DIR
    from pipeline.sources.droid import DroidSource

    shutil.rmtree(out, ignore_errors=True)
    (out / SHARD_DIR).mkdir(parents=True)
    args = ingest_options("droid", cli_args(src, out, mode, workers)[2:])
    tasks = DroidSource(args).tasks([str(src)])
    start = time.perf_counter()
    results = list(
        pool.map(process_task, ["droid"] * len(tasks), [args] * len(tasks), tasks, [out] * len(tasks))
    )
    elapsed = time.perf_counter() - start
    done = sum(r["frames"] for r in results)
    if done != frames:
        raise SystemExit(f"steady {mode} x{workers}: converted {done} frames, expected {frames}")
    return frames / elapsed


def main() -> None:
    args = parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_droid_ingest_"))
    frames = args.shards * args.episodes * args.steps
    pools: dict[int, ProcessPoolExecutor] = {}
    try:
        src = work / "src"
        shutil.rmtree(src, ignore_errors=True)
        src.mkdir(parents=True)
        print(
            f"writing {args.shards} RLDS shards x {args.episodes} episodes x {args.steps} steps, "
            f"3 views {HEIGHT}x{WIDTH}"
        )
        data = write_shards(args, src)
        for n in (1, 2):
            pools[n] = ProcessPoolExecutor(max_workers=n, mp_context=get_context("spawn"))
            for f in [pools[n].submit(warm_worker) for _ in range(n)]:
                f.result()
        cases = {}
        for mode in MODES:
            for n in (1, 2):
                cases[f"e2e-{mode}-w{n}"] = lambda m=mode, n=n: end_to_end(src, work / "out", m, n, frames)
                cases[f"steady-{mode}-w{n}"] = lambda m=mode, n=n: steady(
                    pools[n], src, work / "out", m, n, frames
                )
        print(f"timing frames/s ({args.trials} trials, {frames} frames of 3 views per trial):")
        trials = interleaved_trials(cases, args.trials)
        out_mib = {}
        for mode in MODES:  # output size of each mode (same bytes for every worker count)
            end_to_end(src, work / mode, mode, 1, frames)
            out_mib[mode] = sum(f.stat().st_size for f in (work / mode / "shards").glob("*.gwms")) / 2**20
        report(args, trials, out_mib, data, frames)
    finally:
        for pool in pools.values():
            pool.shutdown()
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def hours(frames_per_s: float) -> str:
    h = DROID_FRAMES / frames_per_s / 3600
    if h < 1:
        return f"{h * 60:,.0f} min"
    return f"{h:,.1f} h" if h < 48 else f"{h / 24:,.1f} d"


def report(
    args, trials: dict[str, list[float]], out_mib: dict[str, float], data: dict[str, float], frames: int
) -> None:
    rates = {k: median(v) for k, v in trials.items()}
    labels = {
        "passthrough": "JPEG passthrough (default)",
        "decode": "decode + re-encode (`--decode-jpeg`, q95)",
    }
    rows = []
    for mode in MODES:
        for n in (1, 2):
            s, e = rates[f"steady-{mode}-w{n}"], rates[f"e2e-{mode}-w{n}"]
            spread = trials[f"steady-{mode}-w{n}"]
            rows.append(
                [
                    labels[mode],
                    str(n),
                    fmt(s, 0),
                    fmt(s / n, 0),
                    f"{min(spread):,.0f}-{max(spread):,.0f}",
                    fmt(e, 0),
                    f"{out_mib[mode]:.1f}",
                ]
            )
    table = md_table(
        [
            "mode",
            "workers",
            "steady frames/s",
            "per worker",
            "steady min-max",
            "end-to-end frames/s",
            "shards MiB",
        ],
        rows,
    )
    cores = [int(c) for c in args.cores.split(",")]
    proj_rows = []
    for mode in MODES:
        per_worker = rates[f"steady-{mode}-w2"] / 2
        proj_rows.append([labels[mode], fmt(per_worker, 0)] + [hours(per_worker * n) for n in cores])
    proj = md_table(["mode", "frames/s per worker (2 workers)"] + [f"{n} cores" for n in cores], proj_rows)
    scale = {m: rates[f"steady-{m}-w2"] / rates[f"steady-{m}-w1"] for m in MODES}
    e2e = {m: rates[f"e2e-{m}-w2"] / rates[f"e2e-{m}-w1"] for m in MODES}
    speed = {n: rates[f"steady-passthrough-w{n}"] / rates[f"steady-decode-w{n}"] for n in (1, 2)}
    body = "\n".join(
        [
            (
                f"Script: `uv run python benchmarks/bench_droid_ingest.py --shards {args.shards} --episodes "
                f"{args.episodes} --steps {args.steps} --trials {args.trials}`"
            ),
            "",
            *machine_lines({"tfrecord": version("tfrecord"), "protobuf": version("protobuf")}),
            (
                f"- data: {args.shards} synthetic DROID-layout RLDS shards x {args.episodes} episodes x {args.steps} "
                f"steps = {frames} frames, 3 views {HEIGHT}x{WIDTH} JPEG (q{args.source_quality}, mean "
                f"{data['mean_jpeg_kib']:.1f} KiB per image; {data['src_mib']:.1f} MiB of TFRecords); smooth moving "
                "content (textured table under a drifting camera, sliding objects, gripper bar)"
            ),
            (
                "- steady: `pipeline.ingest.process_task` (the driver's per-task function, one task per shard) in N "
                "already-started spawn workers; end-to-end: `pipeline ingest droid SRC --format rlds --workers N` "
                "in-process through `pipeline.cli.main` (planning, worker start-up, merge included)"
            ),
            f"- {args.trials} interleaved trials, medians; a frame = one timestep (3 images + state + action)",
            "",
            table,
            "",
            (
                f"Passthrough / decode + re-encode (steady): {speed[1]:.1f}x at 1 worker, {speed[2]:.1f}x at 2 workers. "
                f"Scaling 1 -> 2 workers (steady): passthrough {scale['passthrough']:.2f}x, decode + re-encode "
                f"{scale['decode']:.2f}x, on 2 logical cores shared with other jobs (when the load average is above 2, "
                "the second worker competes for a busy core, so this understates what free cores give and the "
                "per-worker rate at 2 workers used below is a pessimistic CPU share). End-to-end, 2 workers / 1: "
                f"passthrough {e2e['passthrough']:.2f}x, decode + re-encode {e2e['decode']:.2f}x: the pool's "
                "start-up (the forkserver's imports) is paid once per command, and the driver converts tasks "
                "itself until the pool has finished its first; over DROID's 2048 shards it is amortised."
            ),
            "",
            (
                f"Projected wall time for all of DROID ({DROID_FRAMES / 1e6:.1f} M frames, 3 views), **assuming linear "
                "scaling**: N cores deliver N x the steady per-worker rate measured with 2 workers here (one worker per "
                "core, input reads not the limit; reading TFRecords from network storage can be):"
            ),
            "",
            proj,
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        write_dated_section(
            "droid_ingest", "DROID RLDS ingest: frames/s per worker, passthrough vs re-encode", body, stamp
        )


if __name__ == "__main__":
    main()
