"""The `pipeline` command: ingest, merge, inspect, verify, cache-vggt, probe (see docs/cli.md)."""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common.exitcodes import BAD_INPUT, BUSY, FAILED, OK, BadInput
from common.typed_cli import CliError, parse
from pipeline.fsutil import OutputLockError
from pipeline.ingest import IngestError
from pipeline.options import DatasetDir, IngestOptions, InspectOptions, VerifyOptions
from pipeline.schema import FormatError
from pipeline.sources import SOURCES, get_source_class
from pipeline.sources.base import BadEpisode

if TYPE_CHECKING:
    from pipeline.cache import CacheOptions


@dataclasses.dataclass
class MergeOptions(DatasetDir):
    """Merge the per-task results of a partitioned (multi-rank) ingest."""


def _cache_options() -> type:
    from pipeline.cache import CacheOptions

    return CacheOptions


def _probe_options() -> type:
    from pipeline.probe import ProbeOptions

    return ProbeOptions


# verb -> (one-line help, options class loader); sources and the cache stage load only when chosen
VERBS: dict[str, tuple[str, Callable[[], type]]] = {
    "ingest": ("convert recordings into a sharded dataset directory", lambda: IngestOptions),
    "merge": ("merge the per-task results of a partitioned (multi-rank) ingest", lambda: MergeOptions),
    "inspect": ("summarise a dataset directory", lambda: InspectOptions),
    "verify": ("check checksums, index consistency and readable windows", lambda: VerifyOptions),
    "cache-vggt": ("cache frozen VGGT-Omega tokens of the target view for every frame", _cache_options),
    "probe": ("VGGT-Omega depth, cameras and points of chosen frames (PNG, PLY, COLMAP)", _probe_options),
}


def usage() -> str:
    lines = ["usage: pipeline <command> [options]   (pipeline <command> --help for its options)", ""]
    lines += ["GWM-VLA data pipeline. Commands:", ""]
    lines += [f"  {verb:<12}{text}" for verb, (text, _) in VERBS.items()]
    lines += ["", f"  ingest <source>: sources {', '.join(SOURCES)}"]
    return "\n".join(lines)


def parse_command(argv: list[str]) -> tuple[str, str | None, Any]:
    """(verb, source or None, typed options) of a `pipeline` command line; exits 2 on a bad one."""
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        raise SystemExit(OK if argv else BAD_INPUT)
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(
            f"error: unknown command {verb!r}; choose one of {', '.join(VERBS)}\n\n{usage()}", file=sys.stderr
        )
        raise SystemExit(BAD_INPUT)
    if verb != "ingest":
        return verb, None, parse(VERBS[verb][1](), rest, prog=f"pipeline {verb}")
    if not rest or rest[0] not in SOURCES:
        hint = "" if not rest or rest[0] in ("-h", "--help") else f"unknown source {rest[0]!r}; "
        print(
            f"{'error: ' if hint else ''}{hint}usage: pipeline ingest <{'|'.join(SOURCES)}> SRC... --out DIR",
            file=sys.stderr,
        )
        raise SystemExit(BAD_INPUT if hint or not rest else OK)
    source = rest[0]
    return verb, source, parse(get_source_class(source).options, rest[1:], prog=f"pipeline ingest {source}")


def ingest_options(source: str, argv: list[str]) -> IngestOptions:
    """The options `pipeline ingest <source> ARGV...` parses to (for scripts and benchmarks)."""
    return parse_command(["ingest", source, *argv])[2]


def cmd_ingest(args: IngestOptions, source_name: str) -> int:
    from pipeline.ingest import run_ingest

    if args.dry_run:
        print(get_source_class(source_name)(args).dry_run_report(list(args.srcs)))
        return OK
    res = run_ingest(source_name, list(args.srcs), args)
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


def cmd_merge(args: MergeOptions, source_name: None = None) -> int:
    from pipeline.ingest import merge_dataset

    res = merge_dataset(Path(args.dir))
    print(f"merged {args.dir}: {res['episodes']} episodes, {res['frames']} frames, {res['shards']} shards")
    return OK


def cmd_inspect(args: InspectOptions, source_name: None = None) -> int:
    from pipeline.dataset import ShardedDataset
    from pipeline.inspect import format_summary, summary

    s = summary(ShardedDataset(args.dir))
    print(json.dumps(s, indent=1) if args.json else format_summary(s))
    return OK


def cmd_verify(args: VerifyOptions, source_name: None = None) -> int:
    from pipeline.dataset import ShardedDataset
    from pipeline.inspect import verify

    ds = ShardedDataset(args.dir, check_index=False)  # the index problems become FAIL lines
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


def cmd_cache_vggt(args: CacheOptions, source_name: None = None) -> int:
    from pipeline.cache import projected_size, run_cache_vggt
    from pipeline.dataset import ShardedDataset

    if args.dry_run:
        p = projected_size(ShardedDataset(args.dataset), args)
        print(
            f"projected cache: {p['frames']} frames x {p['layers']} layer(s) x {p['tokens_per_frame']} tokens "
            f"({p['patch_tokens']} patches at {p['input_shape'][0]}x{p['input_shape'][1]} + 17) x {p['token_dim']} "
            f"{args.dtype} = {p['bytes_per_frame'] / 2**20:.2f} MiB/frame, {p['total_bytes'] / 2**30:.2f} GiB"
        )
        return OK
    if args.executor == "ray":
        from pipeline.executors import ExecutorError

        try:
            res = run_cache_vggt(args)
        except ExecutorError as e:  # the cluster lost a worker more often than Ray retries; rerun resumes
            print(f"error: {e}", file=sys.stderr)
            return FAILED
    else:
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


def cmd_probe(args: Any, source_name: None = None) -> int:
    from pipeline.probe import probe

    probe(args)
    return OK


COMMANDS = {
    "ingest": cmd_ingest,
    "merge": cmd_merge,
    "inspect": cmd_inspect,
    "verify": cmd_verify,
    "cache-vggt": cmd_cache_vggt,
    "probe": cmd_probe,
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        verb, source, args = parse_command(argv)
    except SystemExit as e:  # a bad command line (reported) or --help
        return int(e.code or 0) if isinstance(e.code, int) else BAD_INPUT
    try:
        return COMMANDS[verb](args, source)
    except (BadEpisode, BadInput, CliError, FormatError, IngestError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return BAD_INPUT
    except OutputLockError as e:
        print(f"error: {e}", file=sys.stderr)
        return BUSY


if __name__ == "__main__":
    sys.exit(main())
