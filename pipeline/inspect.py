"""`pipeline inspect` (summary) and `pipeline verify` (checksums, index consistency, readable windows)."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
from tqdm import tqdm

from common.contract import ACTION_KEY, STATE_KEY
from pipeline.cameras import extrinsics_problem, intrinsics_problem, timestamps_problem
from pipeline.dataset import ShardedDataset
from pipeline.fsutil import join
from pipeline.schema import OPTIONAL_VIEW_FEATURES, FormatError
from pipeline.shards import TIMESTAMPS, camera_key, sha256_file


def summary(ds: ShardedDataset) -> dict[str, Any]:
    d = ds.descriptor
    tasks = Counter(e["task"] for e in ds.episodes)
    return {
        "root": ds.root,
        "source": d["source"],
        "schema_version": d["schema_version"],
        "fps": ds.spec.fps,
        "robot_type": ds.spec.robot_type,
        "episodes": len(ds.episodes),
        "frames": ds.num_frames,
        "episode_length": {
            "min": int(ds.lengths.min()),
            "mean": float(ds.lengths.mean()),
            "max": int(ds.lengths.max()),
        },
        "views": [
            {
                "name": v.name,
                "role": v.role,
                "resolution": f"{v.height}x{v.width}",
                **{feature: True for feature in OPTIONAL_VIEW_FEATURES if getattr(v, feature)},
            }
            for v in ds.spec.views
        ],
        **({"frame_times": frame_times(ds)} if ds.spec.timestamps else {}),
        **({"cameras": cameras(ds)} if any(v.intrinsics or v.extrinsics for v in ds.spec.views) else {}),
        "image_encoding": d["image_encoding"],
        "state_dim": len(ds.spec.state_names),
        "action_dim": len(ds.spec.action_names),
        "shards": d["counts"]["shards"],
        "bytes": d["counts"]["bytes"],
        "skipped_episodes": d["counts"]["skipped"],
        "tasks": len(tasks),
        "stats": ds.stats,
        "notes": ds.spec.notes,
    }


def frame_times(ds: ShardedDataset) -> dict[str, Any]:
    """Frame intervals over every episode (the frame times of docs/format.md): median and largest, and the
    gaps longer than 1.5 frame periods of spec.fps (dropped frames, pauses)."""
    steps = [np.diff(t) for i in range(len(ds.episodes)) if (t := ds.timestamps(i)) is not None]
    dt = np.concatenate(steps) if steps else np.zeros(0, np.int64)  # [frames - episodes] ns
    limit = 1.5e9 / ds.spec.fps
    return {
        "interval_ms_median": float(np.median(dt)) / 1e6 if dt.size else None,
        "interval_ms_max": float(dt.max()) / 1e6 if dt.size else None,
        "gaps": int((dt > limit).sum()),
        "episodes_with_gaps": sum(int((d > limit).any()) for d in steps),
    }


def cameras(ds: ShardedDataset) -> dict[str, Any]:
    """Per view with a camera: episode 0's first intrinsics, and how far the camera moves within an episode
    (largest distance from its first-frame position, over every episode: 0 for a fixed camera)."""
    out: dict[str, Any] = {}
    for view in ds.spec.views:
        if not (view.intrinsics or view.extrinsics):
            continue
        first = ds.camera(0, view.name)
        moves = 0.0
        if view.extrinsics:
            for i in range(len(ds.episodes)):
                cam = ds.camera(i, view.name)
                assert cam is not None and cam.extrinsics is not None
                positions = cam.extrinsics[:, :3, 3]  # [T, 3]
                moves = max(moves, float(np.linalg.norm(positions - positions[0], axis=1).max()))
        out[view.name] = {
            "intrinsics": None
            if first is None or first.intrinsics is None
            else [round(float(x), 3) for x in first.intrinsics[0]],
            "moves_m": round(moves, 4) if view.extrinsics else None,
        }
    return out


def format_summary(s: dict[str, Any]) -> str:
    lines = [
        f"dataset   {s['root']}  (source {s['source']}, schema v{s['schema_version']})",
        f"episodes  {s['episodes']}  frames {s['frames']}  length min/mean/max "
        f"{s['episode_length']['min']}/{s['episode_length']['mean']:.1f}/{s['episode_length']['max']}  "
        f"fps {s['fps']:g}  robot {s['robot_type']}",
        "views     "
        + ", ".join(
            f"{v['name']} ({v['role']}, {v['resolution']}, {s['image_encoding']}"
            + "".join(f", {f}" for f in OPTIONAL_VIEW_FEATURES if v.get(f))
            + ")"
            for v in s["views"]
        ),
        f"shards    {s['shards']}  size {s['bytes'] / 2**20:.1f} MiB  "
        f"({s['bytes'] / max(s['frames'], 1) / 1024:.1f} KiB/frame)  skipped episodes {s['skipped_episodes']}",
        f"tasks     {s['tasks']} distinct instructions",
    ]
    if "frame_times" in s:
        ft = s["frame_times"]
        lines.append(
            f"times     frame interval median {ft['interval_ms_median']} ms, max {ft['interval_ms_max']} ms; "
            f"{ft['gaps']} gaps > 1.5 frame periods in {ft['episodes_with_gaps']} episodes"
        )
    for name, cam in s.get("cameras", {}).items():
        intr = "none" if cam["intrinsics"] is None else " ".join(f"{x:g}" for x in cam["intrinsics"])
        pose = "none" if cam["moves_m"] is None else f"moves up to {cam['moves_m']:g} m within an episode"
        lines.append(f"camera    {name}: fx fy cx cy {intr} (episode 0, frame 0); pose {pose}")
    for key in (STATE_KEY, ACTION_KEY):
        st = s["stats"][key]
        lines.append(f"{key}  dim {len(st['mean'])}  (count {st['count']})")
        lines.append(f"  {'name':<24}{'mean':>10}{'std':>10}{'min':>10}{'max':>10}{'q01':>10}{'q99':>10}")
        for i, name in enumerate(st["names"]):
            vals = "".join(f"{st[k][i]:>10.4f}" for k in ("mean", "std", "min", "max", "q01", "q99"))
            lines.append(f"  {name:<24}{vals}")
    return "\n".join(lines)


def episode_problems(ds: ShardedDataset, index: int) -> list[str]:
    """What is wrong with one episode's arrays: non-finite state/action, and the frame times and cameras
    the dataset declares (present, strictly increasing times, positive focal lengths, rigid poses)."""
    e = ds.episodes[index]
    where = f"{join(ds.path, e['shard'])}: episode {index} ({e['key']})"
    state, action = ds.arrays(index)
    problems = []
    if not (np.isfinite(state).all() and np.isfinite(action).all()):
        problems.append(f"{where}: non-finite state/action")
    times = ds.timestamps(index)
    if ds.spec.timestamps != (times is not None):
        problems.append(f"{where}: {TIMESTAMPS}: present {times is not None}, declared {ds.spec.timestamps}")
    elif times is not None and (problem := timestamps_problem(times, e["length"])):
        problems.append(f"{where}: {TIMESTAMPS}: {problem}")
    for view in ds.spec.views:
        camera = ds.camera(index, view.name)
        for part, declared, check in (
            ("intrinsics", view.intrinsics, intrinsics_problem),
            ("extrinsics", view.extrinsics, extrinsics_problem),
        ):
            value = None if camera is None else getattr(camera, part)
            key = camera_key(view.name, part)
            if declared != (value is not None):
                problems.append(f"{where}: {key}: present {value is not None}, declared {declared}")
            elif value is not None and (problem := check(value, e["length"])):
                problems.append(f"{where}: {key}: {problem}")
    return problems


def verify(
    ds: ShardedDataset, windows: int = 64, seed: int = 0, progress: bool = True, all_frames: bool = False
) -> list[str]:
    """Return a list of problems (empty when the dataset is sound): checksums against the manifest, the index
    against the manifest and the shard footers (every footer checked against its file: dtypes, shapes,
    extents, monotone offset tables), every episode's arrays (`episode_problems`), then frames decoded
    strictly (a libjpeg warning is a problem): `windows` random steps, or every step of every view with
    `all_frames`. Open `ds` with `check_index=False`, so that a bad index is listed here, not raised."""
    problems: list[str] = []
    rows = ds.manifest["shards"]
    listed = {r["file"] for r in rows}
    for r in tqdm(rows, desc="verify checksums", unit="shard", disable=not progress):
        path = join(ds.path, r["file"])
        try:
            digest = sha256_file(path, ds.fs)
        except FileNotFoundError:
            problems.append(f"{r['file']}: missing")
            continue
        if digest != r["sha256"]:
            problems.append(f"{r['file']}: sha256 {digest} != manifest {r['sha256']}")
    counts = Counter()
    frames = Counter()
    for e in ds.episodes:
        if e["shard"] not in listed:
            problems.append(f"episode {e['episode_index']}: shard {e['shard']} not in manifest")
        counts[e["shard"]] += 1
        frames[e["shard"]] += e["length"]
    for r in rows:
        if counts[r["file"]] != r["episodes"] or frames[r["file"]] != r["frames"]:
            problems.append(
                f"{r['file']}: manifest says {r['episodes']} episodes / {r['frames']} frames, "
                f"index has {counts[r['file']]} / {frames[r['file']]}"
            )
    if problems:
        return problems
    # every footer checked against its file (pipeline.shards.read_footer), the index against the footers
    problems = ds.index_problems(ds.read_footers())
    if problems:
        return problems
    refused: set[str] = set()
    for e in ds.episodes:
        if e["shard"] in refused:
            continue
        try:
            ds.reader(e["shard"])  # the array block: frame offset tables monotone inside the frame region
        except FormatError as err:
            problems.append(str(err))
            refused.add(e["shard"])
            continue
        problems += episode_problems(ds, e["episode_index"])
    if problems:
        return problems
    if all_frames:
        picks = np.arange(ds.num_frames)
    else:
        rng = np.random.default_rng(seed)
        picks = rng.integers(0, ds.num_frames, size=min(windows, ds.num_frames))
    starts = np.concatenate([[0], np.cumsum(ds.lengths)])
    what = "verify frames" if all_frames else "verify windows"
    for g in tqdm(picks, desc=what, unit="step", disable=not progress):
        ep = int(np.searchsorted(starts, g, side="right") - 1)
        t = int(g - starts[ep])
        for v in ds.view_names:
            try:
                ds.frame(ep, v, t)
            except FormatError as err:
                problems.append(str(err))
        for v in (view.name for view in ds.spec.views if view.depth):
            try:
                ds.depth(ep, v, t)
            except FormatError as err:
                problems.append(str(err))
    return problems
