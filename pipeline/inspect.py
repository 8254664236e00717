"""`pipeline inspect` (summary) and `pipeline verify` (checksums, index consistency, readable windows)."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
from tqdm import tqdm

from pipeline.dataset import ShardedDataset
from pipeline.fsutil import join
from pipeline.schema import FormatError
from pipeline.shards import sha256_file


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
            {"name": v.name, "role": v.role, "resolution": f"{v.height}x{v.width}"} for v in ds.spec.views
        ],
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


def format_summary(s: dict[str, Any]) -> str:
    lines = [
        f"dataset   {s['root']}  (source {s['source']}, schema v{s['schema_version']})",
        f"episodes  {s['episodes']}  frames {s['frames']}  length min/mean/max "
        f"{s['episode_length']['min']}/{s['episode_length']['mean']:.1f}/{s['episode_length']['max']}  "
        f"fps {s['fps']:g}  robot {s['robot_type']}",
        "views     "
        + ", ".join(
            f"{v['name']} ({v['role']}, {v['resolution']}, {s['image_encoding']})" for v in s["views"]
        ),
        f"shards    {s['shards']}  size {s['bytes'] / 2**20:.1f} MiB  "
        f"({s['bytes'] / max(s['frames'], 1) / 1024:.1f} KiB/frame)  skipped episodes {s['skipped_episodes']}",
        f"tasks     {s['tasks']} distinct instructions",
    ]
    for key in ("observation.state", "action"):
        st = s["stats"][key]
        lines.append(f"{key}  dim {len(st['mean'])}  (count {st['count']})")
        lines.append(f"  {'name':<24}{'mean':>10}{'std':>10}{'min':>10}{'max':>10}{'q01':>10}{'q99':>10}")
        for i, name in enumerate(st["names"]):
            vals = "".join(f"{st[k][i]:>10.4f}" for k in ("mean", "std", "min", "max", "q01", "q99"))
            lines.append(f"  {name:<24}{vals}")
    return "\n".join(lines)


def verify(
    ds: ShardedDataset, windows: int = 64, seed: int = 0, progress: bool = True, all_frames: bool = False
) -> list[str]:
    """Return a list of problems (empty when the dataset is sound). Frames are decoded strictly (a libjpeg
    warning is a problem): `windows` random steps, or every step of every view with `all_frames`."""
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
    for e in ds.episodes:
        try:
            reader = ds.reader(e["shard"])
            meta = reader.footer["episodes"][e["position"]]
        except (FormatError, IndexError) as err:
            problems.append(f"episode {e['episode_index']}: {err}")
            continue
        if meta["key"] != e["key"] or meta["length"] != e["length"]:
            problems.append(
                f"episode {e['episode_index']}: index says {e['key']}/{e['length']}, "
                f"shard says {meta['key']}/{meta['length']}"
            )
        state, action = ds.arrays(e["episode_index"])
        if not (np.isfinite(state).all() and np.isfinite(action).all()):
            problems.append(f"episode {e['episode_index']}: non-finite state/action")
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
