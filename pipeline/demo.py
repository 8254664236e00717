"""`pipeline demo`: the embedded default job of the README.

Replays robosuite's own shipped Lift teleoperation demos (inside the robosuite wheel) to render both
cameras, writes a dataset directory, verifies it and prints its summary. Later stages (cache, train, eval)
extend this same command.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def lift_demo_path() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("robosuite")
    if spec is None or spec.origin is None:
        raise SystemExit("error: robosuite is not installed (run the README's setup command)")
    path = Path(spec.origin).parent / "models" / "assets" / "demonstrations" / "lift" / "demo.hdf5"
    if not path.exists():
        raise SystemExit(f"error: robosuite's shipped Lift demos are missing at {path}")
    return path


def run_demo(args: argparse.Namespace) -> int:
    from pipeline.cli import build_parser, cmd_ingest, cmd_inspect, cmd_verify

    out = Path(args.out)
    dataset = out / "lift_dataset"
    src = lift_demo_path()
    print(f"[1/3] ingest robosuite {src.name} (3 teleop demos, replayed at {args.resolution} px) -> {dataset}")
    argv = ["ingest", "robosuite", str(src), "--out", str(dataset), "--resolution", str(args.resolution),
            "--workers", str(args.workers)]
    if args.limit_steps:
        argv += ["--limit-steps", str(args.limit_steps)]
    rc = cmd_ingest(build_parser("robosuite").parse_args(argv))
    if rc:
        return rc
    print("[2/3] verify")
    rc = cmd_verify(argparse.Namespace(dir=str(dataset), windows=64, progress=True))
    if rc:
        return rc
    print("[3/3] inspect")
    return cmd_inspect(argparse.Namespace(dir=str(dataset), json=False))
