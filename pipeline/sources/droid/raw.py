"""Raw DROID episode folders: `<lab>/{success,failure}/<date>/<timestamp>/` holding `metadata_<uuid>.json`,
`trajectory.h5` and `recordings/MP4/<serial>.mp4` (left image of each ZED camera; stereo files ignored).

trajectory.h5 (one row per 15 Hz control step):
  observation/robot_state/{joint_positions (7), cartesian_position (6), gripper_position ()}
  action/{joint_velocity, joint_position (7), cartesian_position (6), gripper_position ()}
  observation/camera_type/<serial>             0 = wrist, 1 = exterior (per step, constant)
  observation/camera_extrinsics/<serial>_left  (6) camera pose per step: x, y, z, extrinsic xyz Euler angles
                                               (camera-to-robot-base, OpenCV camera axes)
  observation/camera_intrinsics/<serial>_left  (3, 3) camera matrix per step, at the video's resolution:
                                               written by the DROID code, absent from the 1.0.1 release
  observation/timestamp/cameras/<serial>_estimated_capture   capture time of the step's frame, ms
  observation/timestamp/robot_state/read_start  host clock (ms) when the step's robot state was read
Frames are aligned to steps by these timestamps: the step's capture time relative to step 0 is matched to
the nearest video frame time (PTS) relative to the first frame; a step further than one frame period
from every frame (the MP4 is shorter than the trajectory or lost frames) is an error. Exterior 1/2 follow
the metadata's ext1_cam_serial/ext2_cam_serial, else ascending serial.

Cameras (docs/format.md "Cameras"): each view's per-step extrinsics become its 4 x 4 camera-to-base poses
(common.pose_matrices); intrinsics only where the trajectory has them, scaled to the stored image size. Frame
times: read_start (ms -> ns) when present, else the control rate (15 Hz).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.cameras import fixed_rate_timestamps, scale_intrinsics, timestamps_problem
from pipeline.sources.base import BadEpisode, Camera, Episode
from pipeline.sources.droid.common import (
    FPS,
    VIEWS,
    DroidOptions,
    action_parts,
    check_finite,
    episode_path_key,
    finish_episode,
    instructions_for,
    is_success,
    pose_matrices,
    resize_frames,
)

STATE_KEYS = {
    "joint_position": "joint_positions",
    "cartesian_position": "cartesian_position",
    "gripper_position": "gripper_position",
}


def find_episode_dirs(srcs: list[str]) -> list[Path]:
    """Folders that hold a trajectory.h5 under SRC, sorted, without duplicates."""
    found: set[Path] = set()
    for s in srcs:
        p = Path(s)
        if p.is_file() and p.name == "trajectory.h5":
            found.add(p.parent)
        elif p.is_dir():
            found.update(q.parent for q in p.rglob("trajectory.h5"))
    return sorted(found)


def read_metadata(folder: Path) -> tuple[str, dict[str, Any]]:
    """(episode uuid, metadata dict) from `metadata_<uuid>.json` ("" and {} when absent)."""
    files = sorted(folder.glob("metadata_*.json"))
    if not files:
        return "", {}
    try:
        meta = json.loads(files[0].read_text())
    except json.JSONDecodeError as e:
        raise BadEpisode(str(files[0]), folder.name, files[0].name, f"not valid JSON ({e})") from None
    uuid = files[0].name[len("metadata_") : -len(".json")]
    return str(meta.get("uuid", uuid)), meta


def _dataset(file: str, ep: str, h5, key: str, T: int | None, dim: int) -> np.ndarray:
    if key not in h5:
        raise BadEpisode(file, ep, key, "key missing")
    arr = np.asarray(h5[key][()], dtype=np.float64)
    if arr.ndim == 1 and dim == 1:
        arr = arr[:, None]  # [T] -> [T, 1]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise BadEpisode(file, ep, key, f"shape {list(arr.shape)}, expected [T, {dim}]")
    if T is not None and arr.shape[0] != T:
        raise BadEpisode(file, ep, key, f"{arr.shape[0]} steps, expected {T} (mismatched step counts)")
    check_finite(file, ep, key, arr)
    return arr.astype(np.float32)


def camera_roles(file: str, ep: str, h5, meta: dict[str, Any]) -> dict[str, str]:
    """Output view name -> camera serial, from observation/camera_type (0 wrist, 1 exterior)."""
    if "observation/camera_type" not in h5:
        raise BadEpisode(file, ep, "observation/camera_type", "key missing")
    group = h5["observation/camera_type"]
    wrist, exterior = [], []
    for serial in sorted(group):
        values = np.unique(np.asarray(group[serial][()]))
        if values.size != 1 or int(values[0]) not in (0, 1):
            raise BadEpisode(
                file, ep, f"observation/camera_type/{serial}", f"expected constant 0 or 1, got {values}"
            )
        (wrist if int(values[0]) == 0 else exterior).append(serial)
    if len(wrist) != 1 or len(exterior) != 2:
        raise BadEpisode(
            file,
            ep,
            "observation/camera_type",
            f"need 1 wrist and 2 exterior cameras, got wrist {wrist} exterior {exterior}",
        )
    ext_meta = [str(meta.get("ext1_cam_serial", "")), str(meta.get("ext2_cam_serial", ""))]
    if sorted(ext_meta) == sorted(exterior):
        exterior = ext_meta
    out = {}
    for name, (_, _, ext_index) in VIEWS.items():
        out[name] = wrist[0] if ext_index is None else exterior[ext_index]
    return out


def decode_video(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """All frames of an MP4 as uint8 RGB [N, H, W, 3] and their times in seconds [N] (PTS order)."""
    import av

    frames, times = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            frames.append(frame.to_ndarray(format="rgb24"))
            times.append(float(frame.pts * stream.time_base) if frame.pts is not None else np.nan)
    if not frames:
        return np.zeros((0, 1, 1, 3), np.uint8), np.zeros(0)
    order = np.argsort(np.asarray(times), kind="stable")
    return np.stack(frames)[order], np.asarray(times)[order]


def align_frames(file: str, ep: str, key: str, video_times: np.ndarray, step_ms: np.ndarray) -> np.ndarray:
    """Index of the video frame for each step (nearest frame time, relative to the first frame/step)."""
    T = step_ms.shape[0]
    if video_times.size == 0:
        raise BadEpisode(file, ep, key, f"video has no frames; trajectory has {T} steps")
    if not np.isfinite(video_times).all():
        raise BadEpisode(file, ep, key, "video frames without timestamps")
    rel_video = video_times - video_times[0]
    rel_steps = (step_ms - step_ms[0]) / 1000.0
    period = float(np.median(np.diff(rel_video))) if rel_video.size > 1 else 1.0 / 15.0
    idx = np.clip(np.searchsorted(rel_video, rel_steps), 1, max(rel_video.size - 1, 1))
    if rel_video.size == 1:
        idx = np.zeros(T, dtype=np.int64)
    else:
        left = rel_video[idx - 1]
        idx = np.where(np.abs(rel_steps - left) <= np.abs(rel_video[idx] - rel_steps), idx - 1, idx)
    err = np.abs(rel_video[idx] - rel_steps)
    worst = int(np.argmax(err))
    if err[worst] > period * 0.75 + 1e-6:
        raise BadEpisode(
            file,
            ep,
            key,
            f"step {worst} at {rel_steps[worst]:.3f}s has no frame within {period * 0.75:.3f}s "
            f"(video has {rel_video.size} frames ending at {rel_video[-1]:.3f}s; trajectory has "
            f"{T} steps): MP4 shorter than the trajectory or frames lost",
        )
    return idx


INTRINSICS_KEY = "observation/camera_intrinsics/{serial}_left"
READ_START_KEY = "observation/timestamp/robot_state/read_start"


def _intrinsics(
    file: str, ep: str, h5, serial: str, T: int, video: tuple[int, ...], stored: tuple[int, ...]
) -> np.ndarray | None:
    """fx, fy, cx, cy [T, 4] of a camera at the stored image size, from its per-step 3 x 3 camera matrices at
    the video's size; None when the trajectory has none."""
    key = INTRINSICS_KEY.format(serial=serial)
    if key not in h5:
        return None
    K = np.asarray(h5[key][()], dtype=np.float64)
    if K.shape != (T, 3, 3):
        raise BadEpisode(file, ep, key, f"shape {list(K.shape)}, expected [{T}, 3, 3]")
    check_finite(file, ep, key, K)
    native = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], axis=1)  # [T, 4]
    return scale_intrinsics(native, (int(video[0]), int(video[1])), (int(stored[0]), int(stored[1])))


def _frame_times(file: str, ep: str, h5, T: int) -> np.ndarray:
    """int64 [T] ns: the step's robot-state read time when recorded, else the control rate."""
    if READ_START_KEY not in h5:
        return fixed_rate_timestamps(np.arange(T), FPS)
    ms = np.asarray(h5[READ_START_KEY][()], dtype=np.float64)
    if ms.shape != (T,):
        raise BadEpisode(file, ep, READ_START_KEY, f"shape {list(ms.shape)}, expected [{T}]")
    check_finite(file, ep, READ_START_KEY, ms)
    whole = np.floor(ms)  # ms -> ns in integers: float64 keeps whole epoch ms exactly, not epoch ns
    times = whole.astype(np.int64) * 1_000_000 + np.rint((ms - whole) * 1e6).astype(np.int64)
    problem = timestamps_problem(times, T)
    if problem:
        raise BadEpisode(file, ep, READ_START_KEY, problem)
    return times


def folder_episodes(opts: DroidOptions, folder: Path) -> Iterator[Episode | BadEpisode]:
    import av
    import h5py

    traj = folder / "trajectory.h5"
    file = str(traj)
    uuid, meta = read_metadata(folder)
    ep = uuid or folder.name
    success = is_success(str(folder.resolve()) + "/")
    if not success and not opts.include_failures:
        return
    try:
        h5 = h5py.File(traj, "r")
    except OSError as e:
        raise BadEpisode(file, ep, "-", f"not a readable HDF5 file ({e})") from None
    with h5:
        obs = "observation/robot_state/"
        first_key, first_dim = (
            ("joint_position", 7) if opts.state_space == "joint" else ("cartesian_position", 6)
        )
        parts = [_dataset(file, ep, h5, obs + STATE_KEYS[first_key], None, first_dim)]
        T = parts[0].shape[0]
        if T == 0:
            raise BadEpisode(file, ep, obs + STATE_KEYS[first_key], "episode has 0 steps")
        parts.append(_dataset(file, ep, h5, obs + "gripper_position", T, 1))
        state = np.concatenate(parts, axis=1)  # [T, Ds]
        action = np.concatenate(
            [_dataset(file, ep, h5, f"action/{k}", T, d) for k, d in action_parts(opts.action_space)], axis=1
        )  # [T, Da]
        roles = camera_roles(file, ep, h5, meta)
        images, extrinsics, cameras = {}, {}, {}
        for name, serial in roles.items():
            ts_key = f"observation/timestamp/cameras/{serial}_estimated_capture"
            if ts_key not in h5:
                raise BadEpisode(file, ep, ts_key, "key missing (needed to align video frames)")
            step_ms = np.asarray(h5[ts_key][()], dtype=np.float64)
            if step_ms.shape != (T,):
                raise BadEpisode(file, ep, ts_key, f"shape {list(step_ms.shape)}, expected [{T}]")
            mp4 = folder / "recordings" / "MP4" / f"{serial}.mp4"
            mp4_key = f"recordings/MP4/{serial}.mp4"
            if not mp4.exists():
                raise BadEpisode(file, ep, mp4_key, "video file missing")
            try:
                frames, times = decode_video(mp4)
            except av.FFmpegError as e:  # not a decodable video
                raise BadEpisode(file, ep, mp4_key, f"cannot decode ({e})") from None
            idx = align_frames(file, ep, mp4_key, times, step_ms)
            images[name] = resize_frames(np.ascontiguousarray(frames[idx]), opts.image_size)  # [T, H, W, 3]
            ext_key = f"observation/camera_extrinsics/{serial}_left"
            pose = None
            if ext_key in h5:
                ext = np.asarray(h5[ext_key][()], dtype=np.float64)
                if ext.shape != (T, 6):
                    raise BadEpisode(file, ep, ext_key, f"shape {list(ext.shape)}, expected [{T}, 6]")
                check_finite(file, ep, ext_key, ext)
                pose = pose_matrices(ext)  # [T, 4, 4]
                extrinsics[name] = {
                    "serial": serial,
                    "first": [float(v) for v in ext[0]],
                    "constant": bool(np.allclose(ext, ext[0])),
                }
            else:
                extrinsics[name] = {"serial": serial}
            intrinsics = _intrinsics(file, ep, h5, serial, T, frames.shape[1:3], images[name].shape[1:3])
            if pose is not None or intrinsics is not None:
                cameras[name] = Camera(intrinsics=intrinsics, extrinsics=pose)
        frame_times = _frame_times(file, ep, h5, T)
    path_key = episode_path_key(str(folder.resolve()))
    keep = ("uuid", "lab", "building", "date", "scene_id", "user", "current_task", "robot_serial")
    episode = Episode(
        key=ep,
        source_file=file,
        images=images,
        state=state,
        action=action,
        instructions=instructions_for(opts, [uuid, path_key], [str(meta.get("current_task", ""))]),
        success=success,
        metadata={**{k: meta[k] for k in keep if k in meta}, "episode_path": path_key, "cameras": extrinsics},
        timestamps_ns=frame_times,
        cameras=cameras,
    )
    yield from finish_episode(opts, episode, [uuid, path_key])
