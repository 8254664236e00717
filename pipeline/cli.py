"""The `pipeline` command: ingest, merge, inspect, verify, cache-vggt (see docs/cli.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.exitcodes import BAD_INPUT, BUSY, FAILED, OK, BadInput
from pipeline.fsutil import OutputLockError
from pipeline.ingest import IngestError
from pipeline.options import JPEG_QUALITY, bounded, positive
from pipeline.schema import FormatError
from pipeline.sources import SOURCES, get_source_class
from pipeline.sources.base import BadEpisode


def add_ingest_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("srcs", nargs="+", metavar="SRC", help="input files or directories")
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--workers", type=positive(int), default=1, help="worker processes (default 1)")
    p.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip bad episodes/files and list them in ingest_report.json instead of stopping",
    )
    p.add_argument("--image-encoding", choices=["jpeg", "raw"], default="jpeg")
    p.add_argument(
        "--jpeg-quality",
        type=bounded(int, 1, 100),
        default=JPEG_QUALITY,
        help=f"JPEG quality 1-100 (default {JPEG_QUALITY})",
    )
    p.add_argument(
        "--max-shard-mb", type=positive(float), default=256.0, help="shard size bound in MiB (default 256)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an output written with other options")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")
    p.add_argument("--dry-run", action="store_true", help="print the projected sizes and exit (if supported)")


def build_parser(ingest_source: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pipeline", description="GWM-VLA data pipeline")
    sub = parser.add_subparsers(dest="command", required=True)

    ing = sub.add_parser("ingest", help="convert recordings into a sharded dataset directory")
    ing_sub = ing.add_subparsers(dest="source", required=True, metavar="{" + ",".join(SOURCES) + "}")
    for name in SOURCES:
        sp = ing_sub.add_parser(name, help=f"ingest {name} recordings")
        if name == ingest_source:  # import only the chosen format's module
            add_ingest_options(sp)
            get_source_class(name).add_arguments(sp)

    m = sub.add_parser("merge", help="merge the per-task results of a partitioned (multi-rank) ingest")
    m.add_argument("dir")
    i = sub.add_parser("inspect", help="summarise a dataset directory")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true", help="print JSON instead of a table")
    v = sub.add_parser("verify", help="check checksums, index consistency and readable windows")
    v.add_argument("dir")
    v.add_argument(
        "--windows", type=bounded(int, 0), default=64, help="random windows to decode (default 64)"
    )
    v.add_argument(
        "--all-frames",
        action="store_true",
        help="decode every frame of every view (strict: a corrupt JPEG is reported with its shard, "
        "episode, view and frame); about 1 ms per 180x320 frame per core",
    )
    v.add_argument("--no-progress", dest="progress", action="store_false")
    c = sub.add_parser("cache-vggt", help="cache frozen VGGT-Omega tokens of the target view for every frame")
    from pipeline.cache import add_arguments as add_cache_arguments

    add_cache_arguments(c)
    return parser


def cmd_ingest(args: argparse.Namespace) -> int:
    from pipeline.ingest import run_ingest

    if args.dry_run:
        source = get_source_class(args.source)(args)
        if not hasattr(source, "dry_run_report"):
            raise BadInput(f"--dry-run is not supported for {args.source}")
        print(source.dry_run_report(args.srcs))
        return OK
    res = run_ingest(args.source, args.srcs, args)
    if res.get("merged"):
        print(
            f"wrote {args.out}: {res['episodes']} episodes, {res['frames']} frames, {res['shards']} shards, "
            f"{res['bytes'] / 2**20:.1f} MiB; {res['skipped']} skipped"
        )
    else:
        print(
            f"rank {res['rank']}/{res['world_size']}: {res['tasks_done']} tasks complete; other ranks pending "
            f"(the last rank to finish merges, or run `pipeline merge {args.out}`)"
        )
    return OK


def cmd_merge(args: argparse.Namespace) -> int:
    from pipeline.ingest import merge_dataset

    res = merge_dataset(Path(args.dir))
    print(f"merged {args.dir}: {res['episodes']} episodes, {res['frames']} frames, {res['shards']} shards")
    return OK


def cmd_inspect(args: argparse.Namespace) -> int:
    from pipeline.dataset import ShardedDataset
    from pipeline.inspect import format_summary, summary

    s = summary(ShardedDataset(args.dir))
    print(json.dumps(s, indent=1) if args.json else format_summary(s))
    return OK


def cmd_verify(args: argparse.Namespace) -> int:
    from pipeline.dataset import ShardedDataset
    from pipeline.inspect import verify

    ds = ShardedDataset(args.dir)
    problems = verify(ds, windows=args.windows, progress=args.progress, all_frames=args.all_frames)
    if problems:
        for p in problems:
            print(f"FAIL {p}", file=sys.stderr)
        return FAILED
    decoded = "every frame" if args.all_frames else f"{min(args.windows, ds.num_frames)} random windows"
    print(
        f"OK {args.dir}: {len(ds.manifest['shards'])} shards verified, {len(ds.episodes)} episodes consistent, "
        f"{decoded} decoded"
    )
    return OK


def cmd_cache_vggt(args: argparse.Namespace) -> int:
    from pipeline.cache import projected_size, run_cache_vggt
    from pipeline.dataset import ShardedDataset

    if args.dry_run:
        p = projected_size(ShardedDataset(args.dataset), args)
        print(
            f"projected cache: {p['frames']} frames x {p['tokens_per_frame']} tokens "
            f"({p['patch_tokens']} patches at {p['input_shape'][0]}x{p['input_shape'][1]} + 17) x {p['token_dim']} "
            f"{args.dtype} = {p['bytes_per_frame'] / 2**20:.2f} MiB/frame, {p['total_bytes'] / 2**30:.2f} GiB"
        )
        return OK
    res = run_cache_vggt(args)
    if res["complete"]:
        f = res["fidelity"]
        print(
            f"wrote {res['cache_dir']}: {res['frames']} frames, {res['num_patch_tokens']} patch + 17 tokens x "
            f"{res['token_dim']} ({res['dtype']}; relative RMS error {f['relative_rms_error']:.2e}, "
            f"cosine {f['mean_cosine']:.6f})"
        )
    else:
        print(f"rank {res['rank']}: shards done; other ranks pending ({res['cache_dir']})")
    return OK


COMMANDS = {
    "ingest": cmd_ingest,
    "merge": cmd_merge,
    "inspect": cmd_inspect,
    "verify": cmd_verify,
    "cache-vggt": cmd_cache_vggt,
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = argv[1] if len(argv) > 1 and argv[0] == "ingest" and argv[1] in SOURCES else None
    args = build_parser(chosen).parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (BadEpisode, BadInput, FormatError, IngestError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    except OutputLockError as e:
        print(f"error: {e}", file=sys.stderr)
        return BUSY


if __name__ == "__main__":
    sys.exit(main())
