"""A LeRobot v2.1 DROID port (the `IPEC-COMMUNITY/droid_lerobot` layout) -> lerobot's own v2.1 -> v3.0 converter
into --lerobot-convert-dir -> LeRobotDataset -> DroidSource.

The v2.1 fixture is written in the v2.1 layout as lerobot 2.1 wrote it: meta/info.json (codebase_version
v2.1, chunked episode path templates), meta/{episodes,tasks,episodes_stats}.jsonl, one parquet per episode
written by `datasets` with lerobot's feature mapping, one H.264 MP4 per episode and camera (PyAV).
"""

from __future__ import annotations

import hashlib
import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from _droid_fixtures import droid_args, pattern_frame, psnr

from pipeline.sources.base import BadEpisode
from pipeline.sources.droid import DroidSource
from pipeline.sources.lerobot import CONVERTED_MARKER

H, W, FPS = 24, 32, 15
VIEWS = {
    "exterior_1_left": "exterior_image_1_left",
    "exterior_2_left": "exterior_image_2_left",
    "wrist_left": "wrist_image_left",
}  # our view name -> IPEC column suffix
LENGTHS = (5, 4)
TASKS = ("put the marker in the bowl", "open the drawer")
KEYS = {"lerobot_state_key": "observation.state", "lerobot_action_key": "action"}  # whole 8-d columns


def _write_mp4(path: Path, frames: list[np.ndarray]) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=FPS)
        s.height, s.width = H, W
        s.pix_fmt = "yuv444p"
        s.options = {"crf": "0", "preset": "ultrafast"}
        s.codec_context.time_base = Fraction(1, FPS)
        for k, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts, vf.time_base = k, Fraction(1, FPS)
            for pkt in s.encode(vf):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def _stats(x: np.ndarray) -> dict:
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [len(x)],
    }


def write_v21(root: Path) -> list[dict]:
    """Two episodes in the v2.1 layout; returns per episode the state, action and frames written."""
    import datasets
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    video_info = {
        "video.fps": float(FPS),
        "video.height": H,
        "video.width": W,
        "video.channels": 3,
        "video.codec": "h264",
        "video.pix_fmt": "yuv444p",
        "video.is_depth_map": False,
        "has_audio": False,
    }
    features = {
        f"observation.images.{c}": {
            "dtype": "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channel"],
            "info": video_info,
        }
        for c in VIEWS.values()
    }
    features["observation.state"] = {"dtype": "float32", "shape": [8], "names": None}
    features["action"] = {"dtype": "float32", "shape": [8], "names": None}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        features[k] = {"dtype": "int64", "shape": [1], "names": None}
    hf_features = get_hf_features_from_features(
        {k: {**v, "shape": tuple(v["shape"])} for k, v in features.items() if v["dtype"] != "video"}
    )
    rng = np.random.default_rng(0)
    truth, index = [], 0
    (root / "meta").mkdir(parents=True)
    with (
        open(root / "meta" / "episodes.jsonl", "w") as eps,
        open(root / "meta" / "episodes_stats.jsonl", "w") as st,
    ):
        for e, T in enumerate(LENGTHS):
            state = rng.standard_normal((T, 8)).astype(np.float32)
            action = rng.standard_normal((T, 8)).astype(np.float32)
            frames = {
                name: [pattern_frame(e * 50 + t * 3 + i, H, W) for t in range(T)]
                for i, name in enumerate(VIEWS)
            }
            table = {
                "observation.state": state,
                "action": action,
                "timestamp": np.arange(T, dtype=np.float32) / FPS,
                "frame_index": np.arange(T),
                "episode_index": np.full(T, e),
                "index": np.arange(index, index + T),
                "task_index": np.full(T, e),
            }
            path = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            datasets.Dataset.from_dict(
                {k: list(v) for k, v in table.items()}, features=hf_features
            ).to_parquet(path)
            stats = {k: _stats(np.asarray(v, np.float64).reshape(T, -1)) for k, v in table.items()}
            for name, col in VIEWS.items():
                _write_mp4(
                    root / "videos" / "chunk-000" / f"observation.images.{col}" / f"episode_{e:06d}.mp4",
                    frames[name],
                )
                px = np.stack(frames[name]).reshape(-1, 3) / 255.0  # [T*H*W, 3]
                stats[f"observation.images.{col}"] = {
                    k: np.asarray(v).reshape(3, 1, 1).tolist() if k != "count" else v
                    for k, v in _stats(px).items()
                }
            eps.write(json.dumps({"episode_index": e, "tasks": [TASKS[e]], "length": T}) + "\n")
            st.write(json.dumps({"episode_index": e, "stats": stats}) + "\n")
            truth.append({"state": state, "action": action, "frames": frames})
            index += T
    (root / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS))
    )
    info = {
        "codebase_version": "v2.1",
        "robot_type": "franka",
        "total_episodes": len(LENGTHS),
        "total_frames": index,
        "total_tasks": len(TASKS),
        "total_videos": len(LENGTHS) * len(VIEWS),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return truth


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def v21(tmp_path_factory):
    root = tmp_path_factory.mktemp("ipec") / "droid_lerobot"
    return root, write_v21(root)


def _run(root, **over):
    source = DroidSource(droid_args(**over))
    good, bad = [], []
    for task in source.tasks([str(root)]):
        assert source.spec(task).views[2].role == "wrist"
        for item in source.episodes(task):
            (bad if isinstance(item, BadEpisode) else good).append(item)
    return good, bad


def test_v21_converted_by_lerobot_and_read_exactly(v21, tmp_path):
    root, truth = v21
    before = tree_digest(root)
    conv = tmp_path / "conv"
    good, bad = _run(root, lerobot_convert_dir=str(conv), **KEYS)
    assert not bad and [e.key for e in good] == ["episode_000000", "episode_000001"]
    for ep, want, task in zip(good, truth, TASKS, strict=True):
        assert np.array_equal(ep.state, want["state"]) and np.array_equal(ep.action, want["action"])
        assert ep.instructions == [task] and ep.success and ep.source_file == str(root)
        for name, frames in want["frames"].items():
            assert ep.images[name].shape == (len(frames), H, W, 3)
            assert psnr(ep.images[name], np.stack(frames)) > 35.0  # H.264 crf 0 yuv444p (RGB<->YUV rounding)
    assert tree_digest(root) == before  # the v2.1 input is not touched
    (target,) = [p for p in conv.iterdir() if not p.name.startswith(".")]
    assert json.loads((target / "meta" / "info.json").read_text())["codebase_version"] == "v3.0"
    assert json.loads((target / CONVERTED_MARKER).read_text())["source"] == str(root.resolve())
    # A second run reuses the converted copy (no rewrite), a run without the option is refused.
    stamp = {p: p.stat().st_mtime_ns for p in target.rglob("*") if p.is_file()}
    good2, _ = _run(root, lerobot_convert_dir=str(conv), **KEYS)
    assert [np.array_equal(a.state, b.state) for a, b in zip(good, good2, strict=True)] == [True, True]
    assert {p: p.stat().st_mtime_ns for p in target.rglob("*") if p.is_file()} == stamp
    with pytest.raises(BadEpisode) as info:
        _run(root, **KEYS)
    assert info.value.key == "codebase_version" and "--lerobot-convert-dir" in info.value.message


def test_v21_foreign_target_refused_and_stale_copy_rebuilt(v21, tmp_path):
    root, _ = v21
    conv = tmp_path / "conv"
    _run(root, lerobot_convert_dir=str(conv), **KEYS)
    (target,) = list(conv.iterdir())
    marker = json.loads((target / CONVERTED_MARKER).read_text())
    (target / CONVERTED_MARKER).write_text(json.dumps({**marker, "info_sha256": "0" * 64}))  # stale
    good, _ = _run(root, lerobot_convert_dir=str(conv), **KEYS)
    assert len(good) == 2 and json.loads((target / CONVERTED_MARKER).read_text()) == marker
    (target / CONVERTED_MARKER).unlink()  # now a folder this converter did not write
    with pytest.raises(BadEpisode) as info:
        _run(root, lerobot_convert_dir=str(conv), **KEYS)
    assert info.value.key == "--lerobot-convert-dir" and CONVERTED_MARKER in info.value.message


def test_v21_cli_ingest_end_to_end(v21, tmp_path, run_cli):
    root, truth = v21
    out = tmp_path / "out"
    rc = run_cli(
        "ingest",
        "droid",
        root,
        "--out",
        out,
        "--lerobot-convert-dir",
        tmp_path / "conv",
        "--lerobot-state-key",
        "observation.state",
        "--lerobot-action-key",
        "action",
        "--no-progress",
    )
    assert rc == 0
    descriptor = json.loads((out / "dataset.json").read_text())
    assert descriptor["counts"]["episodes"] == 2 and descriptor["counts"]["frames"] == sum(LENGTHS)
    assert (
        "lerobot_convert_dir" not in descriptor["options"]
    )  # where the copy lives does not change the bytes
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["task"] for r in rows] == list(TASKS) and {r["source_file"] for r in rows} == {str(root)}
    stats = json.loads((out / "stats.json").read_text())
    actions = np.concatenate([t["action"] for t in truth]).astype(np.float64)  # [sum T, 8]
    assert np.allclose(stats["action"]["min"], actions.min(0)) and np.allclose(
        stats["action"]["max"], actions.max(0)
    )
