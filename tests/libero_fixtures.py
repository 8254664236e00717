"""Writes LIBERO processed-demo HDF5 files in the official layout (docs/design.md "LIBERO") with h5py.

Images are stored upside-down (OpenGL convention) as LIBERO's create_dataset.py does: the *upright*
content is generated first and flipped on write, so tests can compare against the upright truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

INSTRUCTION = "put the black bowl on the plate"


def upright_frames(rng: np.random.Generator, n: int, size: int, seed_shift: int) -> np.ndarray:
    """Smooth, JPEG-friendly images with a bright band at the TOP (so orientation is checkable)."""
    yy, xx = np.mgrid[0:size, 0:size]
    frames = np.empty((n, size, size, 3), dtype=np.uint8)
    for t in range(n):
        phase = rng.uniform(0, 2 * np.pi)
        base = 90 + 60 * np.sin(xx / 9.0 + phase + seed_shift)[..., None] * np.array([1.0, 0.6, 0.3])
        img = np.clip(base + 20 * np.cos(yy / 13.0)[..., None], 0, 255)
        img[: size // 8] = 250  # top band
        frames[t] = img.astype(np.uint8)
    return frames


def write_libero_file(
    path: Path,
    num_demos: int = 3,
    lengths: list[int] | None = None,
    size: int = 32,
    seed: int = 0,
    noop_steps: int = 0,
) -> dict:
    """Write one LIBERO task file; returns the upright truth per demo for assertions."""
    rng = np.random.default_rng(seed)
    lengths = lengths or [12 + 3 * i for i in range(num_demos)]
    truth = {}
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_spatial_pick_place",
                "domain_name": "robosuite",
                "language_instruction": INSTRUCTION,
            }
        )
        data.attrs["env_args"] = json.dumps(
            {
                "type": 1,
                "env_name": "Libero_Tabletop_Manipulation",
                "env_kwargs": {"camera_heights": size, "camera_widths": size},
            }
        )
        data.attrs["bddl_file_name"] = "libero/libero/bddl_files/libero_spatial/task.bddl"
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["num_demos"] = num_demos
        data.attrs["total"] = int(sum(lengths))
        for i, n in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = "<mujoco model='base'/>"
            g.attrs["init_state"] = rng.normal(size=40)
            actions = rng.uniform(-1, 1, size=(n, 7)).astype(np.float64)
            actions[:, 6] = np.where(rng.uniform(size=n) > 0.5, 1.0, -1.0)
            for k in range(noop_steps):
                actions[k, :6] = 0.0
                actions[k, 6] = -1.0
            g.create_dataset("actions", data=actions)
            agent = upright_frames(rng, n, size, 0)
            wrist = upright_frames(rng, n, size, 1)
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=agent[:, ::-1])  # stored upside-down
            obs.create_dataset("eye_in_hand_rgb", data=wrist[:, ::-1])
            ee_pos = rng.normal(size=(n, 3))
            ee_ori = rng.normal(size=(n, 3))
            grip = rng.uniform(0, 0.04, size=(n, 2))
            joints = rng.normal(size=(n, 7))
            obs.create_dataset("ee_pos", data=ee_pos)
            obs.create_dataset("ee_ori", data=ee_ori)
            obs.create_dataset("ee_states", data=np.concatenate([ee_pos, ee_ori], 1))
            obs.create_dataset("gripper_states", data=grip)
            obs.create_dataset("joint_states", data=joints)
            g.create_dataset("robot_states", data=rng.normal(size=(n, 9)))
            g.create_dataset("states", data=rng.normal(size=(n, 40)))
            g.create_dataset("rewards", data=np.r_[np.zeros(n - 1), 1.0])
            g.create_dataset("dones", data=np.r_[np.zeros(n - 1), 1].astype(np.uint8))
            truth[f"demo_{i}"] = {
                "actions": actions,
                "agentview": agent,
                "eye_in_hand": wrist,
                "state": np.concatenate([ee_pos, ee_ori, grip, joints], 1).astype(np.float32),
            }
    return truth


def ingested_two_demos(root: Path, size: int) -> Path:
    """A dataset directory (2 demos of 9 and 7 steps, two views at `size` px) ingested under `root`."""
    from pipeline.cli import main

    write_libero_file(root / "src" / "a_demo.hdf5", num_demos=2, lengths=[9, 7], size=size)
    assert main(["ingest", "libero", str(root / "src"), "--out", str(root / "ds"), "--no-progress"]) == 0
    return root / "ds"
