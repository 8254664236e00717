"""Loader throughput: our WindowDataset vs LeRobot's LeRobotDataset (v3, mp4), same frames, one run.

A window is T = 8 actions + state + both views at the start frame, read in random order through a torch
DataLoader (batch 8). Data (`--content real`, the default): robosuite's shipped Lift demos re-rendered by
`pipeline ingest robosuite` (both cameras, `--size` px); the same frames go to LeRobot's writer (default codec)
and, through LIBERO-layout HDF5, to `pipeline ingest libero` (JPEG q95). `--content synthetic` uses generated
moving scenes instead. LeRobot gets `delta_timestamps` for the action chunk and `return_uint8=True`, with
each decoder backend that loads: torchcodec (its default; FFmpeg from PyAV's wheel, common/ffmpeg_libs.py)
and pyav. Its DataLoader workers start with `spawn` (LeRobot's trainer default) and the parent's decoder cache
is cleared before each loader is built (forked workers would inherit live decoders and crash).

Settings: 0 and 2 DataLoader workers (`--workers-list`), ours also with `decode_threads` 2 (the batch's JPEGs
decoded on threads), and with workers also with prefetch_factor 4 (4 ring slots per worker) and through a plain
DataLoader (torch's own hand-off, no BatchRing).
>= 5 interleaved trials of `--seconds` each; min / median / max of every case; the load average before and after. Ceilings: bare `cv2.imdecode` of both views in one process, and memcpy. Each run adds
its own section to docs/benchmarks.md (earlier runs stay).

    uv run python benchmarks/bench_loader.py [--content real --size 96 --trials 5 --seconds 4]
"""

from __future__ import annotations

import dataclasses
import importlib
import itertools
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from episodes import (
    ACTION_DIM,
    FPS,
    STATE_DIM,
    VIEWS,
    make_episodes,
    quiet_third_party_logs,
    write_lerobot,
    write_libero_files,
)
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
from torch.utils.data import BatchSampler, DataLoader, RandomSampler

from common.ffmpeg_libs import reexec_with_ffmpeg_libs
from common.typed_cli import check_ranges, parse, ranged
from pipeline.loader import BatchedWindows, collate_windows, identity, mixture_loader, window_loader


@dataclasses.dataclass
class LoaderBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    content: Literal["real", "synthetic"] = "real"
    """real: robosuite's Lift demos re-rendered; synthetic: generated moving scenes"""
    episodes: int = 10
    """synthetic episodes (real: robosuite's 3 Lift demos)"""
    frames: int = 100
    """frames per synthetic episode"""
    size: int = 96
    """image side in px"""
    horizon: int = 8
    """action chunk T"""
    batch_size: int = 8
    """windows per batch"""
    workers_list: tuple[int, ...] = (0, 2)
    """DataLoader worker counts, each timed (the main job's trainer uses 0)"""
    trials: ranged(int, 5) = 5
    """interleaved trials per case (>= 5)"""
    seconds: float = 4.0
    """timed seconds per trial after warm-up"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""

    def __post_init__(self) -> None:
        check_ranges(self)


def parse_args() -> LoaderBenchOptions:
    return parse(LoaderBenchOptions, sys.argv[1:], prog="benchmarks/bench_loader.py")


def real_episodes(work: Path, size: int) -> list:
    """robosuite's Lift demos rendered by `pipeline ingest robosuite` (raw frames), as benchmark Episodes: the
    two views, the recorded actions, the state padded/cut to the LIBERO layout's 15 dims (only its bytes
    matter here)."""
    import robosuite
    from episodes import Episode

    from pipeline.cli import main as pipeline_main
    from pipeline.dataset import ShardedDataset

    demo = Path(robosuite.__file__).parent / "models/assets/demonstrations/lift/demo.hdf5"
    out = work / "render"
    if (
        pipeline_main(
            [
                "ingest",
                "robosuite",
                str(demo),
                "--out",
                str(out),
                "--resolution",
                str(size),
                "--image-encoding",
                "raw",
                "--no-progress",
            ]
        )
        != 0
    ):
        raise SystemExit("pipeline ingest robosuite failed")
    data = ShardedDataset(str(out))
    cams = data.view_names  # [third-person, wrist] in the ingest's order
    episodes = []
    for e in range(len(data.episodes)):
        state, action = data.arrays(e)
        length = len(action)
        images = {
            v: np.stack([data.frame(e, cam, t) for t in range(length)])
            for v, cam in zip(VIEWS, cams, strict=True)
        }
        padded = np.zeros((length, STATE_DIM), np.float32)
        padded[:, : min(STATE_DIM, state.shape[1])] = state[:, :STATE_DIM]
        episodes.append(Episode(images, padded, np.asarray(action[:, :ACTION_DIM], np.float32)))
    return episodes


def available_backends() -> list[str]:
    """LeRobot decoder backends that actually load on this machine, torchcodec first."""
    backends = []
    try:
        importlib.import_module("torchcodec.decoders")
        backends.append("torchcodec")
    except (ImportError, OSError, RuntimeError) as e:
        print(f"torchcodec cannot be loaded here ({str(e).splitlines()[0]}); LeRobot falls back to pyav")
    backends.append("pyav")
    return backends


def probe_backend(dataset, name: str) -> str | None:
    """Read every window once in random order (in-process); None when all decode, else a failure summary.
    A backend that fails here would crash DataLoader workers, so it is reported and left out of the timing."""
    failures, first = 0, None
    for index in np.random.default_rng(2).permutation(len(dataset)):
        try:
            dataset[int(index)]
        except (RuntimeError, OSError, ValueError) as e:
            failures += 1
            first = first or f"window {int(index)}: {type(e).__name__}: {str(e).strip().splitlines()[-1]}"
    if failures:
        print(f"LeRobot video_backend={name} failed on {failures}/{len(dataset)} windows (first: {first})")
        return f"failed on {failures}/{len(dataset)} windows in a probe ({first})"
    return None


def clear_lerobot_decoders() -> None:
    """Drop the decoders LeRobot's module-level cache holds (the parent's probe opened them): forked DataLoader
    workers that inherit live torchcodec decoders crash."""
    from lerobot.datasets import video_utils

    video_utils._default_decoder_cache.clear()


def loader_rate(
    dataset,
    args: LoaderBenchOptions,
    workers: int,
    seed: int,
    collate_fn=None,
    batched: bool = False,
    torch_handoff: bool = False,
    prefetch_factor: int | None = None,
) -> float:
    """Windows/s through a DataLoader, random order, timed after a warm-up of 2 batches per worker.

    Each side uses its own library's batching: ours either `pipeline.loader.window_loader` (`batched`: the
    trainer's path, whole batches built by `WindowDataset.batch`) or per-window items batched by
    `collate_windows` (through `mixture_loader`, the trainer's path for several datasets); LeRobot torch's default collate (what its training script uses). `torch_handoff`: the
    trainer's whole batches through a plain DataLoader, so workers hand them over the way torch does (a new
    shared-memory segment per batch) instead of window_loader's BatchRing. `prefetch_factor`: DataLoader's
    (default 2; the ring has that many slots per worker)."""
    clear_lerobot_decoders()
    sampler = RandomSampler(
        dataset, replacement=True, num_samples=10**7, generator=torch.Generator().manual_seed(seed)
    )
    if batched and torch_handoff:
        loader = DataLoader(
            BatchedWindows(dataset),
            sampler=BatchSampler(sampler, args.batch_size, drop_last=True),
            batch_size=None,
            collate_fn=identity,
            num_workers=workers,
        )
    elif batched:
        extra = {"prefetch_factor": prefetch_factor} if prefetch_factor else {}
        loader = window_loader(
            dataset, sampler, args.batch_size, drop_last=True, num_workers=workers, **extra
        )
    elif collate_fn is collate_windows:  # the trainer's path for a mixture of datasets
        loader = mixture_loader(dataset, sampler, args.batch_size, drop_last=True, num_workers=workers)
    else:
        loader = DataLoader(
            dataset, batch_size=args.batch_size, sampler=sampler, num_workers=workers, collate_fn=collate_fn
        )
    it = iter(loader)
    for _ in range(2 * max(workers, 1)):
        next(it)
    batches, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < args.seconds:
        next(it)
        batches += 1
    del it
    return batches * args.batch_size / elapsed


def memcpy_gbps(trials: int = 5, nbytes: int = 256 << 20) -> float:
    src = np.ones(nbytes, np.uint8)
    dst = np.empty_like(src)
    times = []
    for _ in range(trials):
        start = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - start)
    return nbytes / median(times) / 1e9


def jpeg_decode_rate(ours, windows: int, seed: int, bare: bool) -> float:
    """Windows/s of decoding the JPEGs of every view of random windows, one process, bytes already in RAM:
    `bare` = cv2.imdecode straight to RGB; otherwise pipeline.shards.decode_image (what the loader runs)."""
    import cv2

    from pipeline.shards import decode_image

    rng = np.random.default_rng(seed)
    data = ours.data
    picks = [ours.locate(int(i)) for i in rng.integers(0, len(ours), windows)]
    blobs = [[(data.frame_bytes(e, v, t), data.spec.view(v)) for v in ours.views] for e, t in picks]
    start = time.perf_counter()
    for views in blobs:
        for blob, spec in views:
            if bare:
                cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR_RGB)
            else:
                decode_image(blob, "jpeg", spec.height, spec.width)
    return windows / (time.perf_counter() - start)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def check_same_windows(ours, theirs, episodes, args) -> dict[str, float]:
    """Both sides serve the same window for the same index: equal action chunks; image fidelity vs truth."""
    rng = np.random.default_rng(1)
    ps_ours, ps_theirs = [], []
    for index in rng.integers(0, len(ours), 16):
        a, b = ours[int(index)], theirs[int(index)]
        ep, t = a["episode_index"], a["frame_index"]
        if (int(b["episode_index"]), int(b["frame_index"])) != (ep, t):
            raise RuntimeError(
                f"window {index}: ours is ({ep}, {t}), LeRobot's is "
                f"({int(b['episode_index'])}, {int(b['frame_index'])})"
            )
        if not torch.allclose(a["action"], b["action"], atol=1e-6):
            raise RuntimeError(f"window {index}: action chunks differ between ours and LeRobot's")
        for v in VIEWS:
            truth = episodes[ep].images[v][t]
            ps_ours.append(psnr(a[f"observation.images.{v}"].numpy(), truth))
            ps_theirs.append(psnr(b[f"observation.images.{v}"].permute(1, 2, 0).numpy(), truth))  # CHW -> HWC
    return {"ours": median(ps_ours), "lerobot": median(ps_theirs)}


def main() -> None:
    args = parse_args()
    reexec_with_ffmpeg_libs()  # torchcodec finds FFmpeg in PyAV's wheel (restarts this command once)
    torch.set_num_threads(1)
    quiet_third_party_logs()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pipeline.cli import main as pipeline_main
    from pipeline.loader import WindowDataset

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_loader_"))
    load_before = load_average()
    try:
        for sub in ("src", "ours", "lerobot"):  # render/ is kept: a rerun with --work resumes (skips) it
            shutil.rmtree(work / sub, ignore_errors=True)
        if args.content == "real":
            print(f"rendering robosuite's Lift demos at {args.size} px (pipeline ingest robosuite)")
            episodes = real_episodes(work, args.size)
        else:
            print(
                f"generating {args.episodes} episodes x {args.frames} frames, {args.size} px, views {VIEWS}"
            )
            episodes = make_episodes(args.episodes, args.frames, args.size)
        write_libero_files(episodes, work / "src", num_files=2)
        argv = ["ingest", "libero", str(work / "src"), "--out", str(work / "ours"), "--no-progress"]
        if pipeline_main(argv) != 0:
            raise SystemExit("pipeline ingest failed")
        print("writing the LeRobot dataset with LeRobotDataset.create + add_frame + save_episode")
        write_lerobot(episodes, work / "lerobot", args.size)

        ours = {t: WindowDataset(str(work / "ours"), horizon=args.horizon, decode_threads=t) for t in (1, 2)}
        delta = {"action": [k / FPS for k in range(args.horizon)]}
        backends = available_backends()
        theirs = {
            b: LeRobotDataset(
                "bench/synthetic",
                root=work / "lerobot",
                delta_timestamps=delta,
                video_backend=b,
                return_uint8=True,
            )
            for b in backends
        }
        print("probing every LeRobot window once per decoder backend")
        failed = {b: err for b in backends if (err := probe_backend(theirs[b], b)) is not None}
        working = [b for b in backends if b not in failed]
        if not working:
            raise SystemExit(f"no LeRobot decoder backend could read every window: {failed}")
        fidelity = check_same_windows(ours[1], theirs[working[0]], episodes, args)
        print(
            f"same windows on both sides; PSNR vs truth: ours {fidelity['ours']:.1f} dB, "
            f"LeRobot {fidelity['lerobot']:.1f} dB"
        )

        def lerobot_case(b: str, workers: int) -> float:
            if b in failed:
                return float("nan")
            try:
                return loader_rate(theirs[b], args, workers, seed=0)
            except RuntimeError as e:  # a decoder can still fail inside a worker although the probe passed
                failed[b] = f"crashed a DataLoader worker while timed ({str(e).strip().splitlines()[-1]})"
                print(f"LeRobot video_backend={b}: {failed[b]}")
                return float("nan")

        cases = {}
        for w in args.workers_list:
            for t in (1, 2):
                cases[f"ours w{w} t{t}"] = lambda w=w, t=t: loader_rate(ours[t], args, w, 0, batched=True)
                cases[f"ours-items w{w} t{t}"] = lambda w=w, t=t: loader_rate(
                    ours[t], args, w, 0, collate_windows
                )
            if w > 0:
                cases[f"ours-pf4 w{w}"] = lambda w=w: loader_rate(
                    ours[1], args, w, 0, batched=True, prefetch_factor=4
                )
                cases[f"ours-torch w{w}"] = lambda w=w: loader_rate(
                    ours[1], args, w, 0, batched=True, torch_handoff=True
                )
            for b in working:
                cases[f"lerobot-{b} w{w}"] = lambda b=b, w=w: lerobot_case(b, w)
        # the decode bounds take their turn among the interleaved cases, so load drifts hit them alike
        draws = itertools.count()  # each trial decodes other random windows
        for bare in (True, False):
            cases[f"decode bare={bare}"] = lambda bare=bare: jpeg_decode_rate(
                ours[1], 2000, seed=next(draws), bare=bare
            )
        if torch.cuda.is_available() and 0 in args.workers_list:  # nvJPEG through torchvision, main process
            on_gpu = WindowDataset(str(work / "ours"), horizon=args.horizon, decode_device="cuda")
            cases["ours-cuda w0"] = lambda: loader_rate(on_gpu, args, 0, 0, batched=True)
        else:
            print("JPEG decoding on the device (decode_device='cuda', nvJPEG): skipped, no CUDA device here")
        print(
            f"timing windows/s ({args.trials} interleaved trials x {args.seconds:g} s per case, batch {args.batch_size}):"
        )
        rates = interleaved_trials(cases, args.trials)
        working = [b for b in working if b not in failed]
        if not working:
            raise SystemExit(f"no LeRobot decoder backend survived the timing: {failed}")

        data = ours[1].data
        jpeg_bytes = np.mean(
            [
                len(data.frame_bytes(e, v, t))
                for e in range(len(data.episodes))
                for v in VIEWS
                for t in range(0, int(data.lengths[e]), 5)
            ]
        ) * len(VIEWS)
        window_bytes = jpeg_bytes + 4 * STATE_DIM + 4 * ACTION_DIM * args.horizon
        bandwidth = memcpy_gbps()
        decode = {bare: rates.pop(f"decode bare={bare}") for bare in (True, False)}
        report(
            args,
            rates,
            working,
            failed,
            fidelity,
            window_bytes,
            bandwidth,
            decode,
            work,
            episodes,
            load_before,
            load_average(),
        )
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def shown_args() -> str:
    """The command's arguments as the docs show them: without the machine-specific `--work` folder."""
    argv, shown = sys.argv[1:], []
    skip = False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--work":
            skip = True
        elif not arg.startswith("--work="):
            shown.append(arg)
    return " ".join(shown)


def spread(values: list[float]) -> str:
    """min / median / max of the trials."""
    return f"{fmt(min(values))} / **{fmt(median(values))}** / {fmt(max(values))}"


def report(
    args,
    rates,
    backends,
    failed,
    fidelity,
    window_bytes,
    bandwidth,
    decode,
    work,
    episodes,
    load_before,
    load_after,
) -> None:
    cores = os.cpu_count() or 1
    med = {k: median(v) for k, v in rates.items()}
    rows = []
    headline, headlines = [], []
    for w in args.workers_list:
        best = max(backends, key=lambda b: med[f"lerobot-{b} w{w}"])
        ref = med[f"lerobot-{best} w{w}"]
        procs = min(max(w, 1), cores)
        # the decode bound: the faster of bare cv2.imdecode and the loader's own decoder (simplejpeg), x processes
        bound = max(median(decode[True]), median(decode[False])) * procs
        for key, label in [
            *(
                (
                    f"ours w{w} t{t}",
                    f"ours, window_loader (the trainer's path), {w} workers, decode_threads {t}",
                )
                for t in (1, 2)
            ),
            *(
                (
                    f"ours-items w{w} t{t}",
                    f"ours, per-window items + collate_windows (mixture_loader), {w} workers, decode_threads {t}",
                )
                for t in (1, 2)
            ),
        ]:
            rows.append([label, spread(rates[key]), f"{med[key] / ref:.1f}x", f"{med[key] / bound:.0%}"])
        if w > 0:
            key = f"ours-pf4 w{w}"
            label = (
                f"ours, window_loader (the trainer's path), {w} workers, decode_threads 1, prefetch_factor 4"
            )
            rows.append([label, spread(rates[key]), f"{med[key] / ref:.1f}x", f"{med[key] / bound:.0%}"])
            key = f"ours-torch w{w}"
            label = f"ours, whole batches with torch's own worker hand-off (no BatchRing), {w} workers, decode_threads 1"
            rows.append([label, spread(rates[key]), f"{med[key] / ref:.1f}x", f"{med[key] / bound:.0%}"])
        for b in backends:
            key = f"lerobot-{b} w{w}"
            rows.append(
                [
                    f"LeRobotDataset video_backend={b}, {w} workers",
                    spread(rates[key]),
                    f"{med[key] / ref:.2f}x",
                    f"{med[key] / bound:.0%}",
                ]
            )
        top = max((1, 2), key=lambda t: med[f"ours w{w} t{t}"])
        headlines.append(
            Headline(
                f"loader windows/s, trainer's path, {w} workers",
                f"{med[f'ours w{w} t{top}'] / ref:.1f}x",
                f"LeRobotDataset ({best})",
            )
        )
        headline.append(
            f"{w} workers: ours (decode_threads {top}) / LeRobot ({best}) = **{med[f'ours w{w} t{top}'] / ref:.1f}x**, "
            f"ours at {med[f'ours w{w} t{top}'] / bound:.0%} of the JPEG-decode bound for {procs} process(es)"
            + (
                f" (BatchRing / torch's own hand-off: {med[f'ours w{w} t1'] / med[f'ours-torch w{w}']:.2f}x at "
                f"decode_threads 1; with prefetch_factor 4: {med[f'ours-pf4 w{w}'] / bound:.0%} of the bound)"
                if w > 0
                else ""
            )
        )
    if "ours-cuda w0" in rates:
        key = "ours-cuda w0"
        ref0 = med[f"lerobot-{max(backends, key=lambda b: med[f'lerobot-{b} w0'])} w0"]
        rows.append(
            [
                f"ours, window_loader, 0 workers, JPEG decoded on {torch.cuda.get_device_name()} (nvJPEG)",
                spread(rates[key]),
                f"{med[key] / ref0:.1f}x",
                "-",
            ]
        )
    else:
        rows.append(
            ["ours, JPEG decoded on the device (decode_device='cuda')", "skipped: no CUDA device", "-", "-"]
        )
    rows += [
        [f"LeRobotDataset video_backend={b}", "not timed: " + err.replace("|", "/"), "-", "-"]
        for b, err in failed.items()
    ]
    rows += [
        ["JPEG decode only via pipeline.shards.decode_image, 1 process", spread(decode[False]), "-", "-"],
        ["ceiling: bare cv2.imdecode of both views to RGB, 1 process", spread(decode[True]), "-", "-"],
        [
            f"ceiling: memcpy of {window_bytes / 1024:.1f} KiB/window at {bandwidth:.1f} GB/s",
            fmt(bandwidth * 1e9 / window_bytes),
            "-",
            "-",
        ],
    ]
    table = md_table(
        [
            "reader",
            "windows/s min / median / max",
            "vs LeRobot's best (same workers)",
            "of the JPEG-decode bound",
        ],
        rows,
    )
    sizes = {
        k: sum(f.stat().st_size for f in (work / k).rglob("*") if f.is_file()) / 2**20
        for k in ("ours", "lerobot")
    }
    frames = sum(len(e.action) for e in episodes)
    content = (
        f"robosuite's shipped Lift demos ({len(episodes)} episodes, {frames} frames) re-rendered by `pipeline ingest "
        f"robosuite` at {args.size} px, both cameras"
        if args.content == "real"
        else f"{args.episodes} synthetic episodes x {args.frames} frames (smooth moving scenes), {args.size} px"
    )
    lines = machine_lines(
        {
            "decoders that loaded": ", ".join([*backends, *failed]),
            "torchcodec": version("torchcodec"),
            "av": version("av"),
        }
    )
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    body = "\n".join(
        [
            f"Script: `uv run python benchmarks/bench_loader.py {shown_args()}` ({stamp})",
            "",
            *lines,
            f"- load average before / after: {load_before} / {load_after}",
            (
                f"- data: {content}; ours: `pipeline ingest libero` of LIBERO-layout HDF5 holding the same frames "
                f"(JPEG q95, {sizes['ours']:.1f} MiB); LeRobot: v3 written by `LeRobotDataset.create/add_frame/"
                f"save_episode` from the same arrays (default codec libsvtav1, {sizes['lerobot']:.1f} MiB)"
            ),
            (
                f"- window: T={args.horizon} action chunk (`delta_timestamps` on LeRobot's side), state, both views at t; "
                f"random order, torch DataLoader batch {args.batch_size} (ours through `pipeline.loader.window_loader`, "
                "the trainer's path: each batch built whole by `WindowDataset.batch`, images decoded into the batch "
                "buffer, workers hand batches over through its BatchRing; the same batches with torch's own hand-off; "
                "and per-window items batched by `collate_windows` through `mixture_loader` (the trainer's path for several datasets; with workers also through a BatchRing); LeRobot with torch's default collate); LeRobot with "
                "`return_uint8=True`, its decoder cache cleared before each loader, forked workers"
            ),
            (
                f"- check: both sides return the same (episode, frame) and action chunk for 16 random indices; image "
                f"PSNR vs the rendered frames: ours {fidelity['ours']:.1f} dB, LeRobot {fidelity['lerobot']:.1f} dB"
            ),
            *[f"- LeRobot video_backend={b} was not timed: it {err}" for b, err in failed.items()],
            f"- {args.trials} interleaved trials of {args.seconds:g} s per case after warm-up",
            "",
            table,
            "",
            "**Result** (goal: >= 10x LeRobot's default decoder at the trainer's setting, >= 60 % of the decode bound): "
            + "; ".join(headline)
            + ".",
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        write_dated_section("loader", "Loader: windows/s vs LeRobotDataset", body, stamp, headlines=headlines)


if __name__ == "__main__":
    main()
