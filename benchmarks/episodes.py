"""Synthetic but realistic-looking episodes shared by the benchmarks, and writers for both sides.

Frames are smooth rendered scenes (a shaded table with a low-frequency texture, three coloured objects
sliding along smooth paths, a gripper-like bar, a slow camera drift), so video codecs and JPEG see the
temporal and spatial redundancy of real robot footage rather than noise. The same arrays are written
(a) as LIBERO processed-demo HDF5 files (upside-down images, as LIBERO stores them) for `pipeline ingest
libero`, and (b) with LeRobot's own writer (`LeRobotDataset.create` + `add_frame` + `save_episode`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

VIEWS = ("agentview", "eye_in_hand")  # LIBERO camera names, as `pipeline ingest libero` names the views
HDF5_CAMERAS = {"agentview": "agentview_rgb", "eye_in_hand": "eye_in_hand_rgb"}
STATE_DIM, ACTION_DIM, FPS = 15, 7, 20
INSTRUCTION = "put the black bowl on the plate"


@dataclass
class Episode:
    images: dict[str, np.ndarray]  # view -> uint8 [T, H, W, 3], upright
    state: np.ndarray  # float32 [T, 15] (ee_pos 3, ee_ori 3, gripper 2, joints 7)
    action: np.ndarray  # float32 [T, 7]


def render_view(num_frames: int, size: int, rng: np.random.Generator, wrist: bool) -> np.ndarray:
    """uint8 [T, size, size, 3]: smooth moving scene, different layout per view."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size  # [H, W] in [0, 1)
    table = np.array([150, 120, 90], np.float32) if not wrist else np.array([110, 110, 120], np.float32)
    colours = rng.uniform(40, 230, size=(3, 3)).astype(np.float32)  # [objects, rgb]
    centres = rng.uniform(0.25, 0.75, size=(3, 2))
    speeds = rng.uniform(0.3, 1.2, size=(3, 2)) * (1.6 if wrist else 1.0)
    phases = rng.uniform(0, 2 * np.pi, size=(3, 2))
    radius = (0.16 if wrist else 0.08) * rng.uniform(0.8, 1.2, size=3)
    frames = np.empty((num_frames, size, size, 3), np.uint8)
    for t in range(num_frames):
        s = t / FPS
        dx, dy = 0.03 * np.sin(0.7 * s), 0.02 * np.cos(0.5 * s)  # camera drift
        u, v = xx + dx, yy + dy
        texture = 12 * np.sin(23 * u + 3 * np.sin(7 * v)) * np.cos(17 * v)  # wood-like grain [H, W]
        light = 0.75 + 0.35 * (1 - v)  # brighter far side
        img = (table[None, None] + texture[..., None]) * light[..., None]  # [H, W, 3]
        for k in range(3):
            cx = centres[k, 0] + 0.18 * np.sin(speeds[k, 0] * s + phases[k, 0])
            cy = centres[k, 1] + 0.12 * np.sin(speeds[k, 1] * s + phases[k, 1])
            d2 = ((u - cx) ** 2 + (v - cy) ** 2) / radius[k] ** 2  # [H, W]
            mask = np.clip(1.5 - d2, 0, 1)[..., None]  # soft-edged disc
            shade = (1.1 - 0.3 * np.sqrt(np.minimum(d2, 1)))[..., None]
            img = img * (1 - mask) + colours[k] * shade * mask
        bar_x = 0.5 + 0.25 * np.sin(0.9 * s)  # gripper-like bar
        bar = (np.abs(u - bar_x) < 0.04) & (v < 0.35 + 0.1 * np.sin(0.6 * s))
        img[bar] = (60, 60, 65)
        frames[t] = np.clip(img, 0, 255).astype(np.uint8)
    return frames


def make_episodes(num_episodes: int, num_frames: int, size: int = 128, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(num_episodes):
        s = np.arange(num_frames, dtype=np.float32)[:, None] / FPS  # [T, 1]
        freq = rng.uniform(0.2, 1.0, size=(1, STATE_DIM)).astype(np.float32)
        state = np.sin(freq * s + rng.uniform(0, 6, size=(1, STATE_DIM))).astype(np.float32)  # [T, 15]
        action = np.clip(np.gradient(state[:, :ACTION_DIM], axis=0) * FPS, -1, 1).astype(np.float32)  # [T, 7]
        action[:, 6] = np.where(np.sin(0.5 * s[:, 0]) > 0, 1.0, -1.0)
        images = {v: render_view(num_frames, size, rng, wrist=(v == "eye_in_hand")) for v in VIEWS}
        episodes.append(Episode(images=images, state=state, action=action))
    return episodes


def write_libero_files(episodes: list[Episode], out_dir: Path, num_files: int = 2) -> list[Path]:
    """LIBERO processed-demo layout (docs/design.md "LIBERO"), episodes split into `num_files` contiguous blocks, so
    the ingested dataset keeps the episodes in their original order (file names sort in plan order)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [
        out_dir / f"KITCHEN_SCENE{i:03d}_put_the_black_bowl_on_the_plate_demo.hdf5" for i in range(num_files)
    ]
    bounds = np.linspace(0, len(episodes), num_files + 1).round().astype(int)
    for i, path in enumerate(paths):
        mine = episodes[bounds[i] : bounds[i + 1]]
        with h5py.File(path, "w") as f:
            data = f.create_group("data")
            data.attrs["problem_info"] = json.dumps(
                {"problem_name": "bench", "language_instruction": INSTRUCTION}
            )
            data.attrs["macros_image_convention"] = "opengl"
            data.attrs["num_demos"] = len(mine)
            for j, ep in enumerate(mine):
                g = data.create_group(f"demo_{j}")
                g.create_dataset("actions", data=ep.action.astype(np.float64))
                obs = g.create_group("obs")
                for view, key in HDF5_CAMERAS.items():
                    obs.create_dataset(key, data=ep.images[view][:, ::-1])  # stored upside-down
                obs.create_dataset("ee_pos", data=ep.state[:, 0:3])
                obs.create_dataset("ee_ori", data=ep.state[:, 3:6])
                obs.create_dataset("gripper_states", data=ep.state[:, 6:8])
                obs.create_dataset("joint_states", data=ep.state[:, 8:15])
    return paths


def read_libero_file(path: Path) -> list[Episode]:
    """Read one benchmark LIBERO file back into upright episodes (what a LeRobot port script would do)."""
    episodes = []
    with h5py.File(path, "r") as f:
        for name in sorted(f["data"], key=lambda n: int(n.split("_")[1])):
            g = f["data"][name]
            obs = g["obs"]
            state = np.concatenate(
                [obs[k][()] for k in ("ee_pos", "ee_ori", "gripper_states", "joint_states")], 1
            )
            images = {view: np.ascontiguousarray(obs[key][()][:, ::-1]) for view, key in HDF5_CAMERAS.items()}
            episodes.append(
                Episode(
                    images=images, state=state.astype(np.float32), action=g["actions"][()].astype(np.float32)
                )
            )
    return episodes


def lerobot_features(size: int) -> dict:
    features = {
        f"observation.images.{v}": {
            "dtype": "video",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        }
        for v in VIEWS
    }
    features["observation.state"] = {"dtype": "float32", "shape": (STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}
    return features


def write_lerobot(
    episodes_or_files: list[Episode] | list[Path], root: Path, size: int, streaming_encoding: bool = False
) -> Path:
    """Write a LeRobot v3 dataset (mp4 video, LeRobot's default codec) with its own writer. Given HDF5 paths,
    reads each file first, as a port script would."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        "bench/synthetic",
        fps=FPS,
        features=lerobot_features(size),
        root=root,
        robot_type="panda",
        use_videos=True,
        streaming_encoding=streaming_encoding,
    )
    for item in episodes_or_files:
        for ep in read_libero_file(item) if isinstance(item, Path) else [item]:
            for t in range(len(ep.action)):
                frame = {f"observation.images.{v}": ep.images[v][t] for v in VIEWS}
                frame.update({"observation.state": ep.state[t], "action": ep.action[t], "task": INSTRUCTION})
                ds.add_frame(frame)
            ds.save_episode()
    ds.finalize()
    return root


def quiet_third_party_logs() -> None:
    """SVT-AV1 and LeRobot print per-episode banners; keep the benchmark's own output readable."""
    import logging

    for name in ("lerobot", "torchcodec", "libav"):
        logging.getLogger(name).setLevel(logging.ERROR)
    try:
        import av

        av.logging.set_level(av.logging.ERROR)
    except (ImportError, AttributeError):
        pass
