"""Replaying recorded robosuite simulator states: environment construction, state vector, upright renders.

A raw robosuite demo stores the flattened MuJoCo state before every action (`states[k]` = [time, qpos,
qvel] before `actions[k]`; robosuite's DataCollectionWrapper records the initial state and then the state
after each action, and `gather_demonstrations_as_hdf5` drops the last one). Replaying means forcing those
states one by one (`set_state_from_flattened` + `forward`), exactly as robosuite's own
`scripts/playback_demonstrations_from_hdf5.py` does, and rendering the cameras at each of them.

Images: `MjSim.render` returns rows bottom-to-top (OpenGL). We call it directly (not through robosuite's
camera observables, so `robosuite.macros.IMAGE_CONVENTION` plays no part) and flip the rows once
(`img[::-1]`, no left-right mirror), which gives upright images. Cameras: the pose MuJoCo renders from
(`camera_pose`), converted to the stored convention (OpenCV axes, intrinsics of the upright image) by
`pipeline.cameras.mujoco_camera`.

Rendering backend: MuJoCo reads MUJOCO_GL when robosuite is first imported; this module sets it to "egl"
when unset (headless, works with Mesa llvmpipe on CPU). Where EGL is unavailable, set
`MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa` before running; there is no automatic fallback.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.libero_offline import quiet_robosuite

quiet_robosuite()  # before robosuite loads

import robosuite
import robosuite.utils.transform_utils as T
from robosuite.environments.base import REGISTERED_ENVS
from robosuite.robots.single_arm import SingleArm

from pipeline.orientation import orient
from pipeline.schema import VIEW_ROLES

DEFAULT_CONTROL_FREQ = 20.0  # robosuite's default control rate (Hz) when env_info does not say

# Instructions for robosuite's own tasks (raw robosuite demos carry none; LIBERO's carry `problem_info`).
INSTRUCTIONS: dict[str, str] = {
    "Lift": "lift the cube",
    "Stack": "stack the red cube on top of the green cube",
    "Door": "open the door",
    "Wipe": "wipe the markings off the table",
    "NutAssembly": "fit the square nut onto the square peg and the round nut onto the round peg",
    "NutAssemblySingle": "fit the nut onto its peg",
    "NutAssemblySquare": "fit the square nut onto the square peg",
    "NutAssemblyRound": "fit the round nut onto the round peg",
    "PickPlace": "place each object into its bin",
    "PickPlaceSingle": "place the object into its bin",
    "PickPlaceMilk": "place the milk carton into its bin",
    "PickPlaceBread": "place the bread into its bin",
    "PickPlaceCereal": "place the cereal box into its bin",
    "PickPlaceCan": "place the can into its bin",
    "TwoArmLift": "lift the pot with both arms",
    "TwoArmPegInHole": "insert the peg into the hole",
    "TwoArmHandover": "hand the hammer over to the other arm",
}


def instruction_for(env_name: str) -> str:
    """The instruction template of a robosuite task; unknown names become their words ("MyTask" -> "my task")."""
    if env_name in INSTRUCTIONS:
        return INSTRUCTIONS[env_name]
    return " ".join(w.lower() for w in re.findall(r"[A-Z]+[a-z0-9]*|[a-z0-9]+", env_name)) or env_name


class ReplayError(ValueError):
    """The environment of a file cannot be rebuilt; `key` names the offending attribute."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(message)


@dataclass(frozen=True)
class Camera:
    """One rendered camera: robosuite camera name, dataset view name and role."""

    camera: str  # MuJoCo camera name, e.g. "agentview", "robot0_eye_in_hand"
    view: str  # dataset view name (observation.images.<view>)
    role: str  # "wrist" | "third_person"


def parse_cameras(text: str) -> tuple[Camera, ...]:
    """ "cam:role[:view],..." (the --cameras option); the view name defaults to the camera name."""
    out = []
    for item in [s.strip() for s in text.split(",") if s.strip()]:
        parts = item.split(":")
        if len(parts) not in (2, 3) or not all(parts):
            raise ValueError(f"--cameras: bad entry {item!r}; expected camera:role or camera:role:view")
        if parts[1] not in VIEW_ROLES:
            raise ValueError(f"--cameras: entry {item!r}: role must be one of {VIEW_ROLES}, got {parts[1]!r}")
        out.append(Camera(camera=parts[0], view=parts[2] if len(parts) == 3 else parts[0], role=parts[1]))
    if not out:
        raise ValueError(f"--cameras: no camera given in {text!r}")
    views = [c.view for c in out]
    if len(set(views)) != len(views):
        raise ValueError(f"--cameras: duplicate view names in {text!r}")
    return tuple(out)


def control_freq(env_info: dict[str, Any]) -> float:
    """The control rate of the recording (the dataset fps)."""
    return float(env_info.get("control_freq", DEFAULT_CONTROL_FREQ))


def make_env(env_info: dict[str, Any], cameras: tuple[Camera, ...], height: int, width: int):
    """Build an offscreen-rendering robosuite env from a demo file's `env_info` (JSON attr of `data`)."""
    env_name = env_info.get("env_name")
    if env_name not in REGISTERED_ENVS:
        raise ReplayError(
            "env_info.env_name",
            f"{env_name!r} is not a registered robosuite {robosuite.__version__} environment "
            f"(registered: {sorted(REGISTERED_ENVS)}); a LIBERO problem needs the data attr bddl_file_name or "
            "bddl_file_content",
        )
    kwargs = dict(env_info)
    kwargs.update(
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=True,
        camera_names=[c.camera for c in cameras],
        camera_heights=height,
        camera_widths=width,
        camera_depths=False,
        ignore_done=True,
        reward_shaping=True,
        hard_reset=False,  # a soft reset suffices: every demo reloads its own model XML anyway
        control_freq=control_freq(env_info),
    )
    try:
        env = robosuite.make(**kwargs)
    except Exception as e:  # robosuite raises many types for a bad config; name the offending attr
        raise ReplayError(
            "env_info", f"robosuite.make({env_name!r}, ...) failed: {type(e).__name__}: {e}"
        ) from e
    for robot in env.robots:
        if not isinstance(robot, SingleArm):
            env.close()
            raise ReplayError(
                "env_info.robots", f"only single-arm robots are supported, got {type(robot).__name__}"
            )
    return env


def check_cameras(env, cameras: tuple[Camera, ...]) -> None:
    """Raise ReplayError when a requested camera is not in the env's model."""
    names = list(env.sim.model.camera_names)
    for c in cameras:
        if c.camera not in names:
            raise ReplayError("cameras", f"camera {c.camera!r} not in the model; cameras are {names}")


def load_model(env, model_file: str, edit: Callable[[str], str] | None = None) -> None:
    """Reload `env` from a demo's recorded model XML, as robosuite 1.4's playback script does.

    `edit` (default `env.edit_model_xml`) rewrites the recorded asset paths onto this machine: robosuite's
    rule puts every mesh/texture path after its last "robosuite" component onto the installed robosuite
    package, so a model recorded on another machine (absolute asset paths) loads here.
    """
    env.reset()
    xml = (edit or env.edit_model_xml)(model_file)
    env.reset_from_xml_string(xml)
    env.sim.reset()


def state_width(env) -> int:
    """Length of a flattened MuJoCo state of the loaded model: 1 (time) + nq + nv (+ na)."""
    model = env.sim.model
    return 1 + int(model.nq) + int(model.nv) + int(model.na)


def set_state(env, state: np.ndarray) -> None:
    """Force a recorded flattened state and recompute derived quantities (kinematics, sites)."""
    env.sim.set_state_from_flattened(state)
    env.sim.forward()


def state_names(env) -> tuple[str, ...]:
    """Names of the state vector: per robot eef pos (3), eef quat xyzw (4), gripper qpos, joint pos."""
    names: list[str] = []
    for robot in env.robots:
        pf = robot.robot_model.naming_prefix  # "robot0_"
        names += [f"{pf}eef_pos_{a}" for a in "xyz"]
        names += [f"{pf}eef_quat_{a}" for a in "xyzw"]
        names += [f"{pf}gripper_qpos_{i}" for i in range(len(robot._ref_gripper_joint_pos_indexes))]
        names += [f"{pf}joint_pos_{i}" for i in range(len(robot._ref_joint_pos_indexes))]
    return tuple(names)


def state_vector(env) -> np.ndarray:
    """float64 [Ds] at the current sim state; the same quantities robosuite's robot observables compute."""
    data = env.sim.data
    parts: list[np.ndarray] = []
    for robot in env.robots:
        parts.append(np.array(data.site_xpos[robot.eef_site_id]))  # (3,) eef pos, world frame
        parts.append(
            T.convert_quat(np.array(data.get_body_xquat(robot.robot_model.eef_name)), to="xyzw")
        )  # (4,)
        parts.append(np.array([data.qpos[i] for i in robot._ref_gripper_joint_pos_indexes]))  # (G,)
        parts.append(np.array([data.qpos[i] for i in robot._ref_joint_pos_indexes]))  # (J,)
    return np.concatenate(parts).astype(np.float64)  # (Ds,)


def render_upright(env, camera: str, height: int, width: int) -> np.ndarray:
    """uint8 [H, W, 3] upright RGB of `camera` at the current sim state."""
    raw = env.sim.render(camera_name=camera, height=height, width=width, depth=False)  # (H, W, 3) bottom-up
    return np.ascontiguousarray(orient(raw, "upright"))  # (H, W, 3) rows top-to-bottom


def render_upright_with_depth(env, camera: str, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 [H, W, 3] upright RGB, float32 [H, W] upright depth in metres along the optical axis) of `camera`
    at the current sim state, from one render pass (MuJoCo's normalised depth buffer converted by robosuite's
    `get_real_depth_map` with the model's near / far planes)."""
    from robosuite.utils.camera_utils import get_real_depth_map

    rgb, buffer = env.sim.render(camera_name=camera, height=height, width=width, depth=True)  # bottom-up
    metres = get_real_depth_map(env.sim, buffer)  # (H, W)
    return (
        np.ascontiguousarray(orient(rgb, "upright")),
        np.ascontiguousarray(orient(metres[..., None], "upright")[..., 0], dtype=np.float32),
    )


def camera_pose(env, camera: str) -> tuple[float, np.ndarray, np.ndarray]:
    """(vertical field of view in degrees, world position [3], world rotation [3, 3] with the camera's axes
    as columns, MuJoCo convention) of `camera` at the current sim state: what the next render uses
    (`data.cam_xpos` / `data.cam_xmat`, computed by the last forward pass)."""
    model, data = env.sim.model, env.sim.data
    cam_id = model.camera_name2id(camera)
    return (
        float(model.cam_fovy[cam_id]),
        np.array(data.cam_xpos[cam_id], dtype=np.float64),  # (3,)
        np.array(data.cam_xmat[cam_id], dtype=np.float64).reshape(3, 3),  # (3, 3)
    )


def action_names(env_info: dict[str, Any], action_dim: int, num_robots: int) -> tuple[str, ...]:
    """Names of the recorded action dims; named for OSC_POSE / OSC_POSITION arms with a 1-D gripper."""
    ctype = (env_info.get("controller_configs") or {}).get("type")
    per_robot = {
        "OSC_POSE": ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"),
        "OSC_POSITION": ("dx", "dy", "dz", "gripper"),
    }.get(ctype)
    if per_robot is not None and action_dim == len(per_robot) * num_robots:
        if num_robots == 1:
            return per_robot
        return tuple(f"robot{r}_{n}" for r in range(num_robots) for n in per_robot)
    return tuple(f"action_{i}" for i in range(action_dim))
