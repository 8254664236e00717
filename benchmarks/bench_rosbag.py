"""ROS bag ingest throughput: `pipeline ingest rosbag` frames/s per worker beside reading + JPEG decoding alone.

The synthetic bags are ROS 2 mcap folders written by rosbags' writer: three cameras (480x640
sensor_msgs/msg/CompressedImage, JPEG q90 of `episodes.render_view` scenes) at 30 fps and a 6-joint
sensor_msgs/msg/JointState at 100 Hz, header stamps jittered by up to 2 ms. The ingest side runs the CLI
in-process (`pipeline.cli.main`, fps 30 grid, next-state action, JPEG q95 shards) with --workers 1 and
--workers 2; the decode side reads the same messages with rosbags' AnyReader, deserialises them and decodes
every JPEG with simplejpeg (the floor any converter pays). A frame = one grid timestep (3 views + state).

    uv run python benchmarks/bench_rosbag.py [--seconds 10 --bags 2 --trials 5]
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from episodes import render_view
from harness import (
    Headline,
    fmt,
    interleaved_trials,
    machine_lines,
    md_table,
    median,
    version,
    write_dated_section,
)

from common.typed_cli import parse

CAMERAS = ("front", "side", "wrist")
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
HEIGHT, WIDTH, CAMERA_HZ, JOINT_HZ = 480, 640, 30, 100


@dataclasses.dataclass
class RosbagBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    seconds: float = 10.0
    """recording length of each bag"""
    bags: int = 2
    """bags (one ingest task each)"""
    trials: int = 5
    """interleaved trials per case"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not rewrite docs/benchmarks.md"""


def write_bag(path: Path, seconds: float, seed: int) -> int:
    """One ROS 2 mcap bag folder; returns its number of camera messages per camera."""
    import cv2
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Compressed, JointState = (
        ts.types["sensor_msgs/msg/CompressedImage"],
        ts.types["sensor_msgs/msg/JointState"],
    )
    rng = np.random.default_rng(seed)
    n_frames = int(seconds * CAMERA_HZ)
    t0 = 1_700_000_000 * 10**9

    def header(t: int):
        return Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="base")

    messages = []  # (receive ns, topic, serialised)
    for cam in CAMERAS:
        frames = render_view(n_frames, WIDTH, rng, wrist=cam == "wrist")[:, :HEIGHT]  # (T, 480, 640, 3)
        for i, rgb in enumerate(frames):
            t = t0 + round(i * 1e9 / CAMERA_HZ) + int(rng.integers(-2_000_000, 2_000_000))
            ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            msg = Compressed(header=header(t), format="jpeg", data=np.frombuffer(buf.tobytes(), np.uint8))
            topic = f"/camera/{cam}/image_raw/compressed"
            messages.append((t + 3_000_000, topic, ts.serialize_cdr(msg, Compressed.__msgtype__)))
    for i in range(int(seconds * JOINT_HZ)):
        t = t0 + round(i * 1e9 / JOINT_HZ) + int(rng.integers(-1_000_000, 1_000_000))
        empty = np.zeros(0)
        msg = JointState(
            header=header(t), name=list(JOINTS), position=rng.normal(size=6), velocity=empty, effort=empty
        )
        messages.append((t + 1_000_000, "/joint_states", ts.serialize_cdr(msg, JointState.__msgtype__)))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {
            topic: w.add_connection(topic, msgtype, typestore=ts)
            for topic, msgtype in [
                (f"/camera/{c}/image_raw/compressed", Compressed.__msgtype__) for c in CAMERAS
            ]
            + [("/joint_states", JointState.__msgtype__)]
        }
        for receive, topic, data in sorted(messages, key=lambda m: (m[0], m[1])):
            w.write(conns[topic], receive, data)
    return n_frames


def topic_map(path: Path) -> Path:
    import yaml

    cameras = {
        f"/camera/{c}/image_raw/compressed": {"view": c, "role": "wrist" if c == "wrist" else "third_person"}
        for c in CAMERAS
    }
    body = {
        "robot_type": "so101_follower",
        "fps": CAMERA_HZ,
        "max_age_s": 0.05,
        "cameras": cameras,
        "state": {"topic": "/joint_states", "joints": list(JOINTS)},
    }
    path.write_text(yaml.safe_dump(body, sort_keys=False))
    return path


def decode_only(bags: list[Path]) -> int:
    """Read + deserialise every mapped message and decode every JPEG; returns the camera frames decoded."""
    import simplejpeg
    from rosbags.highlevel import AnyReader

    decoded = 0
    for bag in bags:
        with AnyReader([bag]) as reader:
            for conn, _, raw in reader.messages(connections=reader.connections):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.msgtype == "sensor_msgs/msg/CompressedImage":
                    simplejpeg.decode_jpeg(msg.data.tobytes(), colorspace="RGB")
                    decoded += 1
    return decoded


def main() -> None:
    args = parse(RosbagBenchOptions, sys.argv[1:], prog="benchmarks/bench_rosbag.py")
    from pipeline.cli import main as pipeline_main

    work = Path(args.work or tempfile.mkdtemp(prefix="bench_rosbag_"))
    try:
        src = work / "bags"
        shutil.rmtree(src, ignore_errors=True)
        src.mkdir(parents=True)
        print(
            f"writing {args.bags} bags of {args.seconds:g} s: 3 x {HEIGHT}x{WIDTH} jpeg at 30 fps + JointState 100 Hz"
        )
        per_camera = sum(write_bag(src / f"bag_{b}", args.seconds, seed=b) for b in range(args.bags))
        bag_mib = sum(f.stat().st_size for f in src.rglob("*") if f.is_file()) / 2**20
        tmap = topic_map(work / "topics.yaml")
        frames: dict[str, int] = {}

        def ingest(workers: int, *extra: str) -> float:
            out = work / f"out{workers}{'-'.join(extra)}"
            shutil.rmtree(out, ignore_errors=True)
            argv = ["ingest", "rosbag", str(src), "--topics", str(tmap), "--out", str(out), *extra]
            start = time.perf_counter()
            rc = pipeline_main([*argv, "--workers", str(workers), "--no-progress"])
            elapsed = time.perf_counter() - start
            if rc != 0:
                raise SystemExit(f"pipeline ingest rosbag failed with exit code {rc}")
            import json

            frames["ingest"] = json.loads((out / "dataset.json").read_text())["counts"]["frames"]
            return frames["ingest"] / elapsed

        def decode() -> float:
            start = time.perf_counter()
            n = decode_only(sorted(src.iterdir()))
            return n / len(CAMERAS) / (time.perf_counter() - start)

        cases = {
            "ingest-w1": lambda: ingest(1),
            "ingest-w2": lambda: ingest(2),
            "reencode-w1": lambda: ingest(1, "--decode-jpeg"),
            "decode-only": decode,
        }
        print(f"timing frames/s ({args.trials} interleaved trials):")
        results = interleaved_trials(cases, args.trials)
        report(args, results, frames["ingest"], per_camera, bag_mib)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def report(args, results: dict[str, list[float]], frames: int, per_camera: int, bag_mib: float) -> None:
    labels = {
        "ingest-w1": "`pipeline ingest rosbag --workers 1` (JPEG passthrough after a strict decode check)",
        "ingest-w2": "`pipeline ingest rosbag --workers 2`",
        "reencode-w1": "`pipeline ingest rosbag --workers 1 --decode-jpeg` (decode, re-encode at q95)",
        "decode-only": "rosbags AnyReader read + deserialise + simplejpeg decode of the same messages",
    }
    ref = median(results["decode-only"])
    workers = {"ingest-w1": 1, "ingest-w2": 2, "reencode-w1": 1, "decode-only": 1}
    rows = [
        [
            labels[k],
            fmt(min(results[k]), 1),
            fmt(median(results[k]), 1),
            fmt(max(results[k]), 1),
            fmt(median(results[k]) / workers[k], 1),
            f"{median(results[k]) / ref:.2f}x",
        ]
        for k in labels
    ]
    header = ["case", "frames/s min", "median", "max", "median per worker", "vs decode-only"]
    table = md_table(header, rows)
    w1, w2, re1 = (median(results[k]) for k in ("ingest-w1", "ingest-w2", "reencode-w1"))
    body = "\n".join(
        [
            f"Script: `uv run python benchmarks/bench_rosbag.py --seconds {args.seconds:g} --bags {args.bags} "
            f"--trials {args.trials}`",
            "",
            *machine_lines({"rosbags": version("rosbags"), "simplejpeg": version("simplejpeg")}),
            (
                f"- data: {args.bags} ROS 2 mcap bags (rosbags writer) of {args.seconds:g} s, {bag_mib:.0f} MiB in all: "
                f"3 cameras {HEIGHT}x{WIDTH} CompressedImage (JPEG q90) at 30 fps ({per_camera} messages per "
                "camera) + JointState at 100 Hz, stamps jittered"
            ),
            (
                f"- a frame = one 30 fps grid timestep (3 views + state); the ingest kept {frames} frames; "
                "decode-only counts camera messages / 3"
            ),
            f"- {args.trials} interleaved trials (min / median / max)",
            "",
            table,
            "",
            (
                f"**Result: with one worker the ingest runs at {w1 / ref:.2f}x the decode-only rate "
                f"({fmt(w1, 1)} vs {fmt(ref, 1)} frames/s), {fmt(w2, 1)} frames/s with two workers; re-encoding the "
                f"JPEGs (`--decode-jpeg`) gives {fmt(re1, 1)} frames/s.** The passthrough decodes every JPEG once "
                "(the strict check) but does not re-encode it, so decode-only is its ceiling; `--decode-jpeg` adds "
                "the writer's q95 encode of every frame. With two workers each bag is one task in its own spawned "
                "process: a fresh interpreter and its imports (about 2 s here) per worker, which a run of two ~1 s "
                "tasks does not amortise; it pays off with many bags."
            ),
        ]
    )
    print("\n" + body)
    if not args.no_doc:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        headline = Headline(
            "ROS bag ingest frames/s, one worker",
            f"{w1 / ref:.2f}x ({fmt(w1, 1)} vs {fmt(ref, 1)} frames/s)",
            "decoding alone",
        )
        write_dated_section(
            "rosbag", "Ingest: ROS bags, frames/s vs decoding alone", body, stamp, headlines=[headline]
        )


if __name__ == "__main__":
    main()
