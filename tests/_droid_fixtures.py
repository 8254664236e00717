"""Writers of small DROID inputs in the real formats, shared by the tests/test_ingest_droid*.py files.

RLDS: one flat tf.train.Example per episode, keys as TFDS flattens the RLDS FeaturesDict (steps/...,
episode_metadata/...), float64 tensors as float_list, bools as int64_list, images as bytes_list of JPEGs,
written with the `tfrecord` package's writer (masked CRC32C framing). Raw: trajectory.h5 by h5py,
MP4s by PyAV with explicit PTS, metadata_<uuid>.json.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from tfrecord.writer import TFRecordWriter

if TYPE_CHECKING:
    from pipeline.sources.droid.common import DroidIngestOptions

H, W = 24, 32
RLDS_VIEWS = ("exterior_image_1_left", "exterior_image_2_left", "wrist_image_left")
ACTION_DICT = {
    "cartesian_position": 6,
    "cartesian_velocity": 6,
    "gripper_position": 1,
    "gripper_velocity": 1,
    "joint_position": 7,
    "joint_velocity": 7,
}
OBS = {"cartesian_position": 6, "gripper_position": 1, "joint_position": 7}


def droid_args(**over) -> DroidIngestOptions:
    """The options `pipeline ingest droid` would parse (DROID options + the shared ingest options)."""
    from pipeline.sources.droid.common import DroidIngestOptions

    base = {"srcs": ("unused",), "out": "unused", "max_shard_mb": 64.0, "no_progress": True}
    return DroidIngestOptions(**{**base, **over})


def pattern_frame(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """A smooth, seed-dependent RGB image (JPEG/H.264 keep it recognisable)."""
    yy, xx = np.mgrid[0:h, 0:w]
    r = (xx * 255 // max(w - 1, 1) + 37 * seed) % 256
    g = (yy * 255 // max(h - 1, 1) + 91 * seed) % 256
    b = np.full_like(xx, (53 * seed) % 256)
    return np.stack([r, g, b], -1).astype(np.uint8)


def jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def rlds_episode(
    rng: np.random.Generator, T: int, *, file_path: str, lang=("pick the cup", "", ""), seed: int = 0
) -> dict:
    """Flat features of one DROID episode as {key: (value, tfrecord dtype)}; values keep float64 originals
    under the '_raw' side entry for exact comparisons."""
    feats: dict = {}
    raw: dict = {}
    for k, d in OBS.items():
        v = rng.standard_normal((T, d))
        raw[f"observation/{k}"] = v
        feats[f"steps/observation/{k}"] = (v.reshape(-1), "float")
    for k, d in ACTION_DICT.items():
        v = rng.standard_normal((T, d))
        raw[f"action_dict/{k}"] = v
        feats[f"steps/action_dict/{k}"] = (v.reshape(-1), "float")
    feats["steps/action"] = (
        np.concatenate(
            [raw["action_dict/cartesian_position"], raw["action_dict/gripper_position"]], 1
        ).reshape(-1),
        "float",
    )
    for i, view in enumerate(RLDS_VIEWS):
        frames = [jpeg(pattern_frame(seed * 100 + t * 3 + i)) for t in range(T)]
        raw[view] = frames
        feats[f"steps/observation/{view}"] = (frames, "byte")
    first = np.zeros(T, np.int64)
    first[0] = 1
    last = np.zeros(T, np.int64)
    last[-1] = 1
    feats.update(
        {
            "steps/is_first": (first, "int"),
            "steps/is_last": (last, "int"),
            "steps/is_terminal": (last, "int"),
            "steps/discount": (np.ones(T), "float"),
            "steps/reward": (last.astype(float), "float"),
            "steps/language_instruction": ([lang[0].encode()] * T, "byte"),
            "steps/language_instruction_2": ([lang[1].encode()] * T, "byte"),
            "steps/language_instruction_3": ([lang[2].encode()] * T, "byte"),
            "episode_metadata/file_path": ([file_path.encode()], "byte"),
            "episode_metadata/recording_folderpath": (
                [file_path.rsplit("/", 1)[0].encode() + b"/recordings/MP4"],
                "byte",
            ),
            "episode_metadata/extrinsics_exterior_1_left": (rng.standard_normal(6), "float"),
        }
    )
    return {"feats": feats, "raw": raw}


def droid_path(lab: str, outcome: str, date: str, ts: str) -> str:
    return f"gs://xembodiment_data/r2d2/r2d2-data-full/{lab}/{outcome}/{date}/{ts}/trajectory.h5"


def write_rlds(path: Path, episodes: list[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    w = TFRecordWriter(str(path))
    for ep in episodes:
        w.write(ep["feats"])
    w.close()
    return path


def write_mp4(path: Path, frames: list[np.ndarray], pts_ms: list[int]) -> None:
    """H.264 MP4 with one frame per given presentation time (ms)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=15)
        s.height, s.width = frames[0].shape[:2]
        s.pix_fmt = "yuv444p"
        s.options = {"crf": "0", "preset": "ultrafast"}
        s.codec_context.time_base = Fraction(1, 1000)
        for f, pts in zip(frames, pts_ms, strict=True):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = pts
            vf.time_base = Fraction(1, 1000)
            for pkt in s.encode(vf):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


SERIALS = {"wrist": "138422074", "ext1": "24259877", "ext2": "22008760"}


def write_raw_episode(
    root: Path,
    lab: str,
    outcome: str,
    date: str,
    ts: str,
    rng: np.random.Generator,
    T: int,
    *,
    uuid: str,
    task: str = "put the marker in the bowl",
    seed: int = 0,
    drop_step_frames: tuple[int, ...] = (),
    video_frames: int | None = None,
) -> dict:
    """A raw DROID folder. The cameras record one frame every 66.667 ms; a step in `drop_step_frames`
    is captured one frame later than its nominal slot (its frame index is then step + offset), so
    index-based alignment would be wrong and timestamp alignment right."""
    import h5py

    folder = root / lab / outcome / date / ts
    (folder / "recordings" / "MP4").mkdir(parents=True, exist_ok=True)
    frame_of_step = np.arange(T)
    for s in drop_step_frames:
        frame_of_step[s:] += 1
    n_video = int(frame_of_step[-1]) + 1 if video_frames is None else video_frames
    base_ms = 1_690_000_000_000
    raw = {"frame_of_step": frame_of_step}
    with h5py.File(folder / "trajectory.h5", "w") as h5:
        for k in ("joint_positions", "cartesian_position"):
            raw[k] = rng.standard_normal((T, 7 if k == "joint_positions" else 6))
            h5[f"observation/robot_state/{k}"] = raw[k]
        raw["gripper_position"] = rng.random(T)
        h5["observation/robot_state/gripper_position"] = raw["gripper_position"]
        for k, d in ACTION_DICT.items():
            v = rng.standard_normal((T, d)) if d > 1 else rng.random(T)
            raw[f"action/{k}"] = v
            h5[f"action/{k}"] = v
        for i, (role, serial) in enumerate(SERIALS.items()):
            h5[f"observation/camera_type/{serial}"] = np.full(T, 0 if role == "wrist" else 1, np.int64)
            ext = np.tile(rng.standard_normal(6), (T, 1))
            h5[f"observation/camera_extrinsics/{serial}_left"] = ext
            raw[f"extrinsics/{role}"] = ext[0]
            capture = base_ms + np.round(frame_of_step * 1000 / 15).astype(np.int64) + rng.integers(-3, 4, T)
            h5[f"observation/timestamp/cameras/{serial}_estimated_capture"] = capture
            frames = [pattern_frame(seed * 100 + k * 3 + i) for k in range(n_video)]
            raw[f"frames/{role}"] = frames
            write_mp4(
                folder / "recordings" / "MP4" / f"{serial}.mp4",
                frames,
                [round(k * 1000 / 15) for k in range(n_video)],
            )
    meta = {
        "uuid": uuid,
        "lab": lab,
        "date": date,
        "current_task": task,
        "success": outcome == "success",
        "wrist_cam_serial": SERIALS["wrist"],
        "ext1_cam_serial": SERIALS["ext1"],
        "ext2_cam_serial": SERIALS["ext2"],
        "trajectory_length": T,
    }
    (folder / f"metadata_{uuid}.json").write_text(json.dumps(meta))
    raw["folder"] = folder
    return raw


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)
