"""Loader throughput: our WindowDataset vs LeRobot's LeRobotDataset (v3, mp4), same episodes, one run.

A window is T = 8 actions + state + every view (two 128 px cameras) at the start frame, read in random
order through a torch DataLoader (batch 8, 2 workers by default). LeRobot gets `delta_timestamps` for the
same action chunk, `return_uint8=True` (no float conversion), and every decoder backend that loads here
(torchcodec when FFmpeg's shared libraries are present, pyav otherwise); the fastest is the reference.
Also reported: two ceilings, bulk memcpy of the bytes one window needs, and JPEG decode alone.

    uv run python benchmarks/bench_loader.py [--episodes 10 --frames 100 --trials 3 --seconds 4]
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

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
from harness import fmt, interleaved_trials, machine_lines, md_table, median, version, write_section
from torch.utils.data import DataLoader, RandomSampler

from common.typed_cli import parse
from pipeline.loader import collate_windows


@dataclasses.dataclass
class LoaderBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    episodes: int = 10
    """synthetic episodes"""
    frames: int = 100
    """frames per episode"""
    size: int = 128
    """image side in px"""
    horizon: int = 8
    """action chunk T"""
    batch_size: int = 8
    """windows per batch"""
    workers: int = 2
    """DataLoader workers"""
    trials: int = 3
    """interleaved trials per case"""
    seconds: float = 4.0
    """timed seconds per trial after warm-up"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not rewrite docs/benchmarks.md"""


def parse_args() -> LoaderBenchOptions:
    return parse(LoaderBenchOptions, sys.argv[1:], prog="benchmarks/bench_loader.py")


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


def loader_rate(dataset, args: LoaderBenchOptions, seed: int, collate_fn=None) -> float:
    """Windows/s through a DataLoader, random order, timed after a warm-up of 2 batches per worker.

    Each side uses its own library's batching: ours `pipeline.loader.collate_windows` (one shared-memory
    segment per batch), LeRobot torch's default collate (what its training script uses)."""
    sampler = RandomSampler(
        dataset, replacement=True, num_samples=10**7, generator=torch.Generator().manual_seed(seed)
    )
    loader = DataLoader(
        dataset, batch_size=args.batch_size, sampler=sampler, num_workers=args.workers, collate_fn=collate_fn
    )
    it = iter(loader)
    for _ in range(2 * max(args.workers, 1)):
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
    torch.set_num_threads(1)
    quiet_third_party_logs()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pipeline.cli import main as pipeline_main
    from pipeline.loader import WindowDataset

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_loader_"))
    try:
        print(f"generating {args.episodes} episodes x {args.frames} frames, {args.size} px, views {VIEWS}")
        episodes = make_episodes(args.episodes, args.frames, args.size)
        for sub in ("src", "ours", "lerobot"):
            shutil.rmtree(work / sub, ignore_errors=True)
        write_libero_files(episodes, work / "src", num_files=2)
        if (
            pipeline_main(
                ["ingest", "libero", str(work / "src"), "--out", str(work / "ours"), "--no-progress"]
            )
            != 0
        ):
            raise SystemExit("pipeline ingest failed")
        print("writing the LeRobot dataset with LeRobotDataset.create + add_frame + save_episode")
        write_lerobot(episodes, work / "lerobot", args.size)

        ours = WindowDataset(str(work / "ours"), horizon=args.horizon)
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
        fidelity = check_same_windows(ours, theirs[working[0]], episodes, args)
        print(
            f"same windows on both sides; PSNR vs truth: ours {fidelity['ours']:.1f} dB, "
            f"LeRobot {fidelity['lerobot']:.1f} dB"
        )

        cases = {"ours": lambda: loader_rate(ours, args, seed=0, collate_fn=collate_windows)}

        def lerobot_case(b: str) -> float:
            if b in failed:
                return float("nan")
            try:
                return loader_rate(theirs[b], args, seed=0)
            except RuntimeError as e:  # torchcodec can fail inside a worker although the probe passed
                failed[b] = f"crashed a DataLoader worker while timed ({str(e).strip().splitlines()[-1]})"
                print(f"LeRobot video_backend={b}: {failed[b]}")
                return float("nan")

        for b in working:
            cases[f"lerobot-{b}"] = lambda b=b: lerobot_case(b)
        print(
            f"timing windows/s ({args.trials} trials x {args.seconds:.0f} s per case, "
            f"{args.workers} workers, batch {args.batch_size}):"
        )
        rates = {k: median(v) for k, v in interleaved_trials(cases, args.trials).items()}
        working = [b for b in working if b not in failed]
        if not working:
            raise SystemExit(f"no LeRobot decoder backend survived the timing: {failed}")

        data = ours.data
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
        decode = {
            bare: median([jpeg_decode_rate(ours, 400, seed=s, bare=bare) for s in range(args.trials)])
            for bare in (True, False)
        }
        report(args, rates, working, failed, fidelity, window_bytes, bandwidth, decode, work)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def report(args, rates, backends, failed, fidelity, window_bytes, bandwidth, decode, work) -> None:
    best = max(backends, key=lambda b: rates[f"lerobot-{b}"])
    ref = rates[f"lerobot-{best}"]
    cores = os.cpu_count() or 1
    memcpy_ceiling = bandwidth * 1e9 / window_bytes
    procs = min(max(args.workers, 1), cores)
    decode_bound = decode[True] * procs
    rows = [["ours (WindowDataset, JPEG shards)", fmt(rates["ours"]), f"{rates['ours'] / ref:.1f}x"]]
    rows += [
        [
            f"LeRobotDataset, video_backend={b}",
            fmt(rates[f"lerobot-{b}"]),
            f"{rates[f'lerobot-{b}'] / ref:.2f}x",
        ]
        for b in backends
    ]
    rows += [
        [f"LeRobotDataset, video_backend={b}", "not timed: " + err.replace("|", "/"), "-"]
        for b, err in failed.items()
    ]
    rows += [
        [
            (
                f"JPEG decode only via pipeline.shards.decode_image, 1 process (x{procs} = "
                f"{fmt(decode[False] * procs)})"
            ),
            fmt(decode[False]),
            f"{decode[False] / ref:.1f}x",
        ],
        [
            f"ceiling: bare cv2.imdecode to RGB, 1 process (x{procs} = {fmt(decode_bound)})",
            fmt(decode[True]),
            f"{decode[True] / ref:.1f}x",
        ],
        [
            f"ceiling: memcpy of {window_bytes / 1024:.1f} KiB/window at {bandwidth:.1f} GB/s",
            fmt(memcpy_ceiling),
            f"{memcpy_ceiling / ref:,.0f}x",
        ],
    ]
    table = md_table(["reader", "windows/s (median)", f"vs LeRobot ({best})"], rows)
    sizes = {
        k: sum(f.stat().st_size for f in (work / k).rglob("*") if f.is_file()) / 2**20
        for k in ("ours", "lerobot")
    }
    lines = machine_lines(
        {
            "decoders that loaded": ", ".join([*backends, *failed]),
            "torchcodec": version("torchcodec"),
            "av": version("av"),
        }
    )
    body = "\n".join(
        [
            (
                f"Script: `uv run python benchmarks/bench_loader.py --episodes {args.episodes} --frames {args.frames} "
                f"--trials {args.trials} --seconds {args.seconds:g}`"
            ),
            "",
            *lines,
            (
                f"- data: {args.episodes} synthetic episodes x {args.frames} frames (smooth moving scenes), 2 views "
                f"{args.size} px; ours: `pipeline ingest libero` of LIBERO-layout HDF5 (JPEG q95, {sizes['ours']:.1f} MiB); "
                f"LeRobot: v3 written by `LeRobotDataset.create/add_frame/save_episode` from the same arrays (default "
                f"codec libsvtav1, {sizes['lerobot']:.1f} MiB)"
            ),
            (
                f"- window: T={args.horizon} action chunk (`delta_timestamps` on LeRobot's side), state, both views at t; "
                f"random order, torch DataLoader batch {args.batch_size}, {args.workers} workers (ours batched with "
                "`pipeline.loader.collate_windows`, LeRobot with torch's default collate); LeRobot with "
                f"`return_uint8=True`; fastest LeRobot decoder here: **{best}**"
            ),
            (
                f"- check: both sides return the same (episode, frame) and action chunk for 16 random indices; image "
                f"PSNR vs the generated truth: ours {fidelity['ours']:.1f} dB, LeRobot {fidelity['lerobot']:.1f} dB"
            ),
            *[f"- LeRobot video_backend={b} was not timed: it {err}" for b, err in failed.items()],
            f"- {args.trials} interleaved trials of {args.seconds:g} s each after warm-up; medians",
            "",
            table,
            "",
            (
                f"**Result: ours / LeRobot ({best}) = {rates['ours'] / ref:.1f}x** (goal >= 10x). Ours reaches "
                f"{rates['ours'] / decode_bound:.0%} of the bare JPEG-decode bound for {procs} processes on {cores} "
                "cores; the memcpy ceiling shows that bytes are not the limit: JPEG decoding, per-item Python and the "
                "DataLoader's worker-to-main transfer are (collate_windows sends one shared-memory segment per batch "
                "instead of one per key)."
            ),
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        write_section("loader", "Loader: windows/s vs LeRobotDataset", body)
        print("\nwrote docs/benchmarks.md (section loader)")


if __name__ == "__main__":
    main()
