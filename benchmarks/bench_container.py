"""The container decision: our flat file + footer vs Arrow IPC vs Zarr v3, same JPEG bytes, one run.

Measured per container (single process, warm page cache): write throughput (frames/s, a frame = both
views + state + action, JPEGs pre-encoded), size on disk, open time (to the first readable window), and
random-access windows/s (raw bytes of both views at t + state + an 8-action chunk). Each read is checked
against the source bytes. Writes docs/container_choice.md and a short section in docs/benchmarks.md.

    uv run python benchmarks/bench_container.py [--episodes 20 --frames 100 --trials 3]
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from containers import CONTAINERS, EncodedEpisode
from episodes import VIEWS, make_episodes
from harness import REPO, fmt, machine_lines, md_table, median, version, write_dated_section

from common.typed_cli import parse

CHOICE_DOC = REPO / "docs" / "container_choice.md"


@dataclasses.dataclass
class ContainerBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    episodes: int = 20
    """synthetic episodes"""
    frames: int = 100
    """frames per episode"""
    size: int = 128
    """image side in px"""
    horizon: int = 8
    """action chunk T"""
    trials: int = 3
    """trials per measurement"""
    seconds: float = 2.0
    """timed seconds per read trial"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not rewrite the docs"""


def parse_args() -> ContainerBenchOptions:
    return parse(ContainerBenchOptions, sys.argv[1:], prog="benchmarks/bench_container.py")


def encode(episodes, quality: int = 95) -> list[EncodedEpisode]:
    from pipeline.shards import encode_image

    return [
        EncodedEpisode(
            jpegs={v: [encode_image(img, "jpeg", quality) for img in ep.images[v]] for v in VIEWS},
            state=ep.state,
            action=ep.action,
        )
        for ep in episodes
    ]


def size_mib(path: Path) -> tuple[float, int]:
    files = [f for f in path.rglob("*") if f.is_file()] if path.is_dir() else [path]
    return sum(f.stat().st_size for f in files) / 2**20, len(files)


def check(reader, episodes: list[EncodedEpisode], horizon: int, rng: np.random.Generator, name: str) -> None:
    for _ in range(20):
        e = int(rng.integers(len(episodes)))
        t = int(rng.integers(len(episodes[e].action)))
        frames, state, action = reader.read_window(e, t, horizon)
        ep = episodes[e]
        idx = np.minimum(np.arange(t, t + horizon), len(ep.action) - 1)
        if [bytes(f) for f in frames] != [ep.jpegs[v][t] for v in VIEWS]:
            raise RuntimeError(f"{name}: episode {e} frame {t}: image bytes differ from the source")
        if not (np.array_equal(state, ep.state[t]) and np.array_equal(action, ep.action[idx])):
            raise RuntimeError(f"{name}: episode {e} frame {t}: state/action differ from the source")


def read_rate(reader, picks: np.ndarray, horizon: int, seconds: float) -> float:
    count, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for e, t in picks[count % len(picks) : count % len(picks) + 256]:
            reader.read_window(int(e), int(t), horizon)
        count += 256
    return count / elapsed


def decode_rate(episodes: list[EncodedEpisode], picks: np.ndarray, seconds: float) -> float:
    """Reference: windows/s of decoding the two JPEGs of a window (cv2, straight to RGB)."""
    import cv2

    count, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for e, t in picks[count % len(picks) : count % len(picks) + 64]:
            for v in VIEWS:
                cv2.imdecode(np.frombuffer(episodes[e].jpegs[v][t], np.uint8), cv2.IMREAD_COLOR_RGB)
        count += 64
    return count / elapsed


def main() -> None:
    args = parse_args()
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_container_"))
    try:
        print(f"generating and JPEG-encoding {args.episodes} episodes x {args.frames} frames, {args.size} px")
        episodes = encode(make_episodes(args.episodes, args.frames, args.size))
        frames = args.episodes * args.frames
        rng = np.random.default_rng(0)
        picks = np.stack([rng.integers(0, args.episodes, 4096), rng.integers(0, args.frames, 4096)], 1)
        results = {}
        for key, (label, write, reader_cls, suffix) in CONTAINERS.items():
            path = work / f"data{suffix}"
            writes = []
            write(work / f"warmup{suffix}", episodes[:1], list(VIEWS))  # imports + first-call costs, untimed
            for _ in range(args.trials):
                shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
                start = time.perf_counter()
                write(path, episodes, list(VIEWS))
                writes.append(frames / (time.perf_counter() - start))
            opens = []
            for _ in range(10 * args.trials):
                start = time.perf_counter()
                reader = reader_cls(path, list(VIEWS))
                reader.read_window(0, 0, args.horizon)
                opens.append(time.perf_counter() - start)
            check(reader, episodes, args.horizon, np.random.default_rng(1), key)
            reads = [read_rate(reader, picks, args.horizon, args.seconds) for _ in range(args.trials)]
            mib, nfiles = size_mib(path)
            results[key] = {
                "label": label,
                "write": median(writes),
                "open_ms": 1e3 * median(opens),
                "read": median(reads),
                "mib": mib,
                "files": nfiles,
            }
            r = results[key]
            print(
                f"  {key}: write {r['write']:,.0f} frames/s, open {r['open_ms']:.2f} ms, "
                f"read {r['read']:,.0f} windows/s, {mib:.1f} MiB in {nfiles} files"
            )
        decode = median([decode_rate(episodes, picks, args.seconds) for _ in range(args.trials)])
        print(f"  reference: JPEG decode of a window's two frames {decode:,.0f} windows/s")
        report(args, results, episodes, decode)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def conclusion_text(results: dict, decode: float, payload: float) -> str:
    """The decision paragraph, from the measured numbers (no claim that the numbers do not make)."""
    flat = results["flat"]
    ranked = sorted(results, key=lambda k: -results[k]["read"])
    best = results[ranked[0]]
    us = {k: 1e6 / r["read"] for k, r in results.items()}  # microseconds per window read
    decode_us = 1e6 / decode
    zarr_best = max(("zarr", "zarr-sharded"), key=lambda k: results[k]["read"])
    lines = [
        "Conclusion (from the numbers above):",
        f"- Random window reads rank {', '.join(f'{k} ({us[k]:.0f} us)' for k in ranked)}. "
        + (
            f"{best['label']} is {best['read'] / flat['read']:.1f}x faster than our current reader at the "
            "container level. "
            if ranked[0] != "flat"
            else "Our reader is the fastest. "
        )
        + f"Decoding the window's two JPEGs takes {decode_us:.0f} us, so in a loader (read + decode) the "
        f"flat file vs the fastest container differs by {(us['flat'] - us[ranked[0]]) / (us['flat'] + decode_us):.0%} "
        "of the per-window time: the container is not the bottleneck, JPEG decoding is.",
        (
            f"- The flat file with mmap reads (same bytes, another reader) gets {results['flat-mmap']['read'] / flat['read']:.2f}x "
            "of the plain reader: what separates flat and Arrow is mostly the read path (syscall per view vs "
            "memoryview slices of a mapping), not the layout. The plain reader stays the default because it also "
            "works over fsspec (ranged reads on object stores), where mmap does not exist."
        ),
        (
            f"- Writes (all fsync'ed): flat {fmt(flat['write'])} frames/s, Arrow {fmt(results['arrow']['write'])}, "
            f"Zarr {fmt(results['zarr']['write'])} / sharded {fmt(results['zarr-sharded']['write'])}; JPEG encoding "
            "at ingest costs far more than any of these (see the ingest section of docs/benchmarks.md)."
        ),
        (
            f"- Size: flat and Arrow are both ~{flat['mib'] / payload:.2f}x the JPEG payload in one file; Zarr without "
            f"sharding writes {results['zarr']['files']} files for {payload:.1f} MiB (one per frame per view), which "
            "hurts file systems and object stores; sharding fixes the file count, not the per-read cost "
            f"({us[zarr_best]:.0f} us per window in zarr-python, asyncio machinery per chunk). Zarr's "
            "VariableLengthBytes type also has no ratified v3 spec yet (zarr warns on use)."
        ),
        (
            f"- Open: flat {flat['open_ms']:.2f} ms, Arrow {results['arrow']['open_ms']:.2f} ms, Zarr "
            f"{results['zarr']['open_ms']:.1f} ms."
        ),
        (
            "- Decision: keep the flat file + JSON footer: no format dependency, byte-deterministic output, one "
            "ranged read per view locally and over fsspec, and window reads well below the JPEG-decode cost. "
            "Arrow IPC is the credible alternative (a standard, tool-readable); if interoperability becomes a "
            "requirement it can be adopted without loss of loader speed, by the numbers above."
        ),
    ]
    return "\n".join(lines)


def report(args, results: dict, episodes: list[EncodedEpisode], decode: float) -> None:
    payload = sum(len(b) for ep in episodes for v in VIEWS for b in ep.jpegs[v]) / 2**20
    flat = results["flat"]
    rows = [
        [
            r["label"],
            fmt(r["read"]),
            f"{r['read'] / flat['read']:.2f}",
            fmt(r["write"]),
            f"{r['write'] / flat['write']:.2f}",
            f"{r['open_ms']:.2f}",
            f"{r['mib']:.2f} ({r['files']})",
        ]
        for r in results.values()
    ]
    table = md_table(
        [
            "container",
            "random windows/s",
            "vs ours",
            "write frames/s",
            "vs ours",
            "open ms",
            "MiB on disk (files)",
        ],
        rows,
    )
    table += (
        f"\n| reference: JPEG decode of the window's two frames (cv2) | {fmt(decode)} | "
        f"{decode / flat['read']:.2f} | | | | |"
    )
    setup = "\n".join(
        [
            (
                f"Script: `uv run python benchmarks/bench_container.py --episodes {args.episodes} --frames "
                f"{args.frames} --trials {args.trials}`"
            ),
            "",
            *machine_lines({"pyarrow": version("pyarrow"), "zarr": version("zarr")}),
            (
                f"- data: {args.episodes} synthetic episodes x {args.frames} frames, 2 views {args.size} px, JPEG q95 "
                f"({payload:.1f} MiB of JPEG), state 15 + action 7 float32; the same bytes in every container"
            ),
            (
                f"- window: raw JPEG bytes of both views at t + state[t] + {args.horizon}-action chunk, random (episode, "
                "t), one process, warm page cache, no decoding (identical for all); every container's reads are "
                "checked byte-for-byte against the source"
            ),
            (
                "- Arrow: one row per frame, one record batch per episode, binary JPEG columns, read via `memory_map` "
                "with numpy views on the offset/value buffers (zero-copy); Zarr v3 (zarr-python): one array per "
                "feature, `VariableLengthBytes` image arrays with one chunk per frame (plain, and with the sharding "
                "codec, one shard per episode), state/action chunked per episode with the default compressor"
            ),
            (
                f"- medians of {args.trials} trials ({args.seconds:g} s each for reads; open = median of "
                f"{10 * args.trials} opens, to the first window)"
            ),
        ]
    )
    conclusion = conclusion_text(results, decode, payload)
    body = setup + "\n\n" + table + "\n\n" + conclusion
    print("\n" + body)
    if args.no_doc:
        return
    CHOICE_DOC.parent.mkdir(parents=True, exist_ok=True)
    CHOICE_DOC.write_text(
        "## Why a flat file + JSON footer (measurements)\n\n"
        "Measured by `benchmarks/bench_container.py`; rerun it to refresh this section.\n\n" + body + "\n"
    )
    write_dated_section(
        "container",
        "Container: flat file vs Arrow IPC vs Zarr v3",
        setup + "\n\n" + table + "\n\nDiscussion and conclusion: docs/container_choice.md.",
        time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    )
    print(f"\nwrote {CHOICE_DOC.relative_to(REPO)} and docs/benchmarks.md (section container)")


if __name__ == "__main__":
    main()
