"""One collected episode -> one HDF5 file in LIBERO's processed-demo layout (see sim_eval/collect.py).

The file is written under a temporary name and renamed into place, so a killed collection never leaves a
partial demo. Its bytes depend only on the episode (no dates), so a rerun writes the same file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sim_eval.libero_env import AGENTVIEW, WRIST, quat2axisangle

OBS_ALIGNMENT = "before_action"  # obs[k] is the observation actions[k] was chosen from
IMAGE_DATASETS = {AGENTVIEW: "agentview_rgb", WRIST: "eye_in_hand_rgb"}  # LIBERO's names


def _problem_name(bddl_file: str) -> str:
    from libero.libero.envs import bddl_utils

    return bddl_utils.get_problem_info(bddl_file)["problem_name"]


def demo_arrays(trace) -> dict[str, np.ndarray]:
    """The per-step datasets of a collected trace (T policy steps)."""
    obs = trace.observations
    eef_pos = np.stack([o["robot0_eef_pos"] for o in obs]).astype(np.float64)  # [T, 3]
    eef_quat = np.stack([o["robot0_eef_quat"] for o in obs]).astype(np.float64)  # [T, 4] xyzw
    axis_angle = np.stack([quat2axisangle(q) for q in eef_quat])  # [T, 3]
    gripper = np.stack([o["robot0_gripper_qpos"] for o in obs]).astype(np.float64)  # [T, 2]
    joints = np.stack([o["robot0_joint_pos"] for o in obs]).astype(np.float64)  # [T, 7]
    steps = len(obs)
    dones = np.zeros(steps, dtype=np.uint8)
    dones[-1] = 1  # kept episodes are successes: the last action reached the goal
    return {
        "actions": np.stack(trace.policy_actions).astype(np.float64),  # [T, 7] as the env received them
        "expert_actions": np.stack(trace.expert_actions).astype(
            np.float64
        ),  # [T, 7] the expert's, noise-free
        "states": np.stack(trace.policy_states).astype(np.float64),  # [T, S]
        "robot_states": np.concatenate([gripper, eef_pos, eef_quat], 1),  # [T, 9]
        "rewards": dones.copy(),
        "dones": dones,
        "obs/agentview_rgb": np.stack([o["agentview_image"] for o in obs]),  # [T, R, R, 3] as rendered
        "obs/eye_in_hand_rgb": np.stack([o["robot0_eye_in_hand_image"] for o in obs]),  # [T, R, R, 3]
        "obs/ee_pos": eef_pos,
        "obs/ee_ori": axis_angle,
        "obs/ee_states": np.concatenate([eef_pos, axis_angle], 1),  # [T, 6]
        "obs/gripper_states": gripper,
        "obs/joint_states": joints,
        **{
            f"cameras/{camera}/{part}": np.stack([o[f"{camera}_{part}"] for o in obs])  # [T], [T, 3], [T, 9]
            for camera in IMAGE_DATASETS
            for part in ("cam_fovy", "cam_xpos", "cam_xmat")
        },
    }


def write_demo(path: Path, info, trace, record: dict[str, Any], settings: dict[str, Any]) -> Path:
    """Write `trace` (a successful collected episode of task `info`) to `path` atomically."""
    arrays = demo_arrays(trace)
    steps = arrays["actions"].shape[0]
    for key, arr in arrays.items():
        if arr.shape[0] != steps:
            raise ValueError(f"{path}: {key} has {arr.shape[0]} steps, actions {steps}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    problem = _problem_name(info.bddl_file)
    try:
        with h5py.File(tmp, "w", track_order=True) as f:
            data = f.create_group("data")
            data.attrs["problem_info"] = json.dumps(
                {"problem_name": problem, "language_instruction": info.language, "task_name": info.name}
            )
            data.attrs["env_args"] = json.dumps(
                {
                    "env_name": problem,
                    "bddl_file": Path(info.bddl_file).name,
                    "env_kwargs": {
                        "camera_heights": settings["resolution"],
                        "camera_widths": settings["resolution"],
                        "camera_names": list(IMAGE_DATASETS),
                    },
                }
            )
            data.attrs["bddl_file_name"] = Path(info.bddl_file).name
            data.attrs["macros_image_convention"] = "opengl"
            data.attrs["obs_alignment"] = OBS_ALIGNMENT
            data.attrs["render"] = json.dumps(
                {
                    "resolution": settings["resolution"],
                    "quality": settings["render_quality"],
                    "cameras": list(IMAGE_DATASETS),
                }
            )
            data.attrs["collection"] = json.dumps(
                {
                    "policy": settings["policy"],
                    "expert": settings.get("expert"),
                    "suite": info.suite,
                    "task_id": info.task_id,
                    "attempt": record["attempt"],
                    "reset_seed": record["seed"],
                    "settle_steps": settings["settle_steps"],
                    "action_noise": settings.get("action_noise", 0.0),
                    "official_init_min_distance": record["official_init_min_distance"],
                }
            )
            data.attrs["total"] = steps
            demo = data.create_group("demo_0")
            demo.attrs["num_samples"] = steps
            demo.attrs["init_state"] = trace.init_state
            demo.attrs["reset_seed"] = record["seed"]
            if trace.model_xml:
                demo.attrs["model_file"] = trace.model_xml
            for key, arr in arrays.items():
                if arr.dtype == np.uint8 and arr.ndim == 4:
                    demo.create_dataset(
                        key, data=arr, chunks=(1, *arr.shape[1:]), compression="gzip", compression_opts=1
                    )
                else:
                    demo.create_dataset(key, data=arr)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
