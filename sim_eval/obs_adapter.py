"""The observation of a checkpoint policy in the layout of its training data (the export's `dataset` spec).

`train.export` writes the training dataset's descriptor `spec` into the policy dir's config.json as
`"dataset"`. From it, every policy observation is built like a training window's t = 0 frame:

- images: each training view gets the render of the camera of its role, keyed by the view's name:
      role third_person -> camera `agentview`           -> observation.images.<view name>
      role wrist        -> camera `robot0_eye_in_hand`  -> observation.images.<view name>
  (two views of one role both get that camera). Orientation as `spec.notes.orientation` says (absent:
  "upright", the format's default, e.g. robosuite-replay datasets): robosuite renders rows bottom-up
  (OpenGL), so `upright` -> raw[::-1], `rotate180` -> raw[::-1, ::-1]. Then resized to the view's
  height x width when the render differs (cv2 INTER_AREA shrinking, INTER_LINEAR enlarging).
- observation.state: assembled by state NAME from the raw robosuite observation (table below); a name
  without a mapping is an error that names it.

| state names (source)                                  | raw robosuite observation            |
|-------------------------------------------------------|--------------------------------------|
| ee_x, ee_y, ee_z (LIBERO ingest: ee_pos/ee_states)     | robot0_eef_pos[0..2]                 |
| ee_axis_angle_x/y/z (LIBERO ingest: ee_ori/ee_states)  | quat2axisangle(robot0_eef_quat)[0..2]|
| gripper_finger_left/right (LIBERO: gripper_states)     | robot0_gripper_qpos[0], [1]          |
| joint_0..joint_6 (LIBERO ingest: joint_states)         | robot0_joint_pos[0..6]               |
| robotN_eef_pos_x/y/z (robosuite replay)                | robotN_eef_pos[0..2]                 |
| robotN_eef_quat_x/y/z/w (robosuite replay)             | robotN_eef_quat[0..3] (xyzw)         |
| robotN_gripper_qpos_i (robosuite replay)               | robotN_gripper_qpos[i]               |
| robotN_joint_pos_i (robosuite replay)                  | robotN_joint_pos[i]                  |

Policies without a spec (noop / random / scripted / python: / older exports) get the protocol observation
of `libero_env.to_policy_obs` (images rotated 180°, 8-d state) unchanged.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.contract import IMAGE_PREFIX
from pipeline.orientation import DEFAULT_ORIENTATION, ORIENTATIONS, orient
from pipeline.sources.images import resize
from pipeline.sources.libero import STATE_KEYS
from sim_eval.libero_env import AGENTVIEW, IMAGE_KEYS, STATE_KEY, WRIST, quat2axisangle

ROLE_CAMERA = {"third_person": AGENTVIEW, "wrist": WRIST}

# quantity -> (raw observation key suffix, how to compute it from the raw observation of a robot prefix)
QUANTITIES: dict[str, Callable[[Mapping[str, Any], str], np.ndarray]] = {
    "eef_pos": lambda raw, p: np.asarray(raw[f"{p}eef_pos"]),  # (3,) world frame, m
    "eef_axis_angle": lambda raw, p: quat2axisangle(raw[f"{p}eef_quat"]),  # (3,) from the xyzw quaternion
    "eef_quat": lambda raw, p: np.asarray(raw[f"{p}eef_quat"]),  # (4,) xyzw
    "gripper_qpos": lambda raw, p: np.asarray(raw[f"{p}gripper_qpos"]),  # (G,)
    "joint_pos": lambda raw, p: np.asarray(raw[f"{p}joint_pos"]),  # (J,) rad
}
RAW_KEY = {"eef_axis_angle": "eef_quat"}  # quantities computed from another raw key
# LIBERO ingest's state names -> (quantity, index), robot0: from the ingest's own table
LIBERO_STATE = {name: (quantity, i) for parts in STATE_KEYS.values() for name, quantity, i in parts}
# pipeline/sources/robosuite/replay.py state_names: <prefix><quantity>_<component>
ROBOSUITE_STATE = re.compile(r"^(robot\d+_)(eef_pos|eef_quat|gripper_qpos|joint_pos)_([xyzw]|\d+)$")
AXES = {"eef_pos": "xyz", "eef_quat": "xyzw"}


class ObservationError(ValueError):
    """A dataset spec that cannot be served, or an observation that lacks what the spec needs."""


@dataclass(frozen=True)
class StateSource:
    """Where one state dimension comes from in the raw robosuite observation."""

    name: str  # the training state name
    prefix: str  # robot prefix, "robot0_"
    quantity: str  # key of QUANTITIES
    index: int  # component of the quantity


@dataclass(frozen=True)
class ViewPlan:
    """One training view and the camera that renders it."""

    name: str  # training view name: observation.images.<name>
    role: str  # "third_person" | "wrist"
    camera: str  # LIBERO camera rendered for it
    height: int  # training resolution
    width: int


def state_source(name: str, where: str, dim: int) -> StateSource:
    """The mapping of one state name; ObservationError naming it when there is none."""
    if name in LIBERO_STATE:
        quantity, index = LIBERO_STATE[name]
        return StateSource(name, "robot0_", quantity, index)
    match = ROBOSUITE_STATE.match(name)
    if match:
        prefix, quantity, comp = match.groups()
        axes = AXES.get(quantity)
        if comp.isdigit() != (axes is None) or (axes is not None and comp not in axes):
            raise ObservationError(
                f"{where}: state name {name!r} (dimension {dim}): component {comp!r} does not fit {quantity}"
            )
        return StateSource(name, prefix, quantity, axes.index(comp) if axes else int(comp))
    raise ObservationError(
        f"{where}: state name {name!r} (dimension {dim}) has no mapping to the robosuite observation; known: "
        f"{sorted(LIBERO_STATE)} and robotN_(eef_pos_x..z|eef_quat_x..w|gripper_qpos_i|joint_pos_i) "
        "(table in sim_eval/obs_adapter.py)"
    )


class ObsAdapter:
    """Raw robosuite observation (or the harness's protocol observation) -> the training layout."""

    def __init__(self, spec: Mapping[str, Any], where: str):
        self.where = where
        notes = spec.get("notes") or {}
        self.orientation = str(notes.get("orientation", DEFAULT_ORIENTATION))
        # how the training frames were rendered, when the data says (sim_eval/collect.py demos):
        # {"resolution": px, "quality": "standard" | "fast"}; run.py renders the same unless told otherwise
        self.render = dict(notes["render"]) if isinstance(notes.get("render"), dict) else None
        if self.orientation not in ORIENTATIONS:
            raise ObservationError(
                f"{where}: dataset.notes.orientation={self.orientation!r}; "
                f"expected one of {sorted(ORIENTATIONS)}"
            )
        views = []
        for i, v in enumerate(spec.get("views") or []):
            role = v.get("role")
            if role not in ROLE_CAMERA:
                raise ObservationError(
                    f"{where}: dataset.views[{i}] ({v.get('name')!r}) has role {role!r}; "
                    f"expected one of {sorted(ROLE_CAMERA)}"
                )
            views.append(ViewPlan(str(v["name"]), role, ROLE_CAMERA[role], int(v["height"]), int(v["width"])))
        if not views:
            raise ObservationError(f"{where}: dataset.views is empty")
        self.views = tuple(views)
        names = list(spec.get("state_names") or [])
        self.state = tuple(state_source(n, where, d) for d, n in enumerate(names))

    def image(self, raw_image: np.ndarray, view: ViewPlan) -> np.ndarray:
        """A raw render [H, W, 3] (rows bottom-up) -> the training view's uint8 [height, width, 3]."""
        oriented = orient(np.asarray(raw_image), self.orientation)  # [H, W, 3]
        return np.ascontiguousarray(resize(np.ascontiguousarray(oriented), view.height, view.width))

    def state_vector(self, raw: Mapping[str, Any]) -> np.ndarray:
        """float32 [Ds] in the training state order."""
        out = np.empty(len(self.state), dtype=np.float32)
        cache: dict[tuple[str, str], np.ndarray] = {}
        for d, s in enumerate(self.state):
            key = (s.prefix, s.quantity)
            if key not in cache:
                raw_key = s.prefix + RAW_KEY.get(s.quantity, s.quantity)
                if raw_key not in raw:
                    raise ObservationError(
                        f"{self.where}: state {s.name!r} needs {raw_key!r}, absent from the "
                        f"robosuite observation (keys: {sorted(raw)})"
                    )
                cache[key] = np.asarray(QUANTITIES[s.quantity](raw, s.prefix), dtype=np.float64).reshape(-1)
            values = cache[key]
            if s.index >= len(values):
                raise ObservationError(
                    f"{self.where}: state {s.name!r} is component {s.index} of "
                    f"{s.prefix}{s.quantity}, which has {len(values)}"
                )
            out[d] = values[s.index]
        return out

    def from_raw(self, raw: Mapping[str, Any], task: str) -> dict[str, Any]:
        """Raw robosuite observation (`<camera>_image` as rendered) -> the policy observation."""
        obs: dict[str, Any] = {}
        for view in self.views:
            key = f"{view.camera}_image"
            if key not in raw:
                raise ObservationError(
                    f"{self.where}: view {view.name!r} ({view.role}) needs the {view.camera} "
                    "render, absent from the observation (cameras off: --no-render?)"
                )
            obs[IMAGE_PREFIX + view.name] = self.image(raw[key], view)
        obs[STATE_KEY] = self.state_vector(raw)
        obs["task"] = task
        return obs

    def from_protocol(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """The harness's observation (to_policy_obs: renders rotated 180°, perturbed; raw state under
        `privileged`) -> the policy observation; the rotation is undone exactly (an index permutation)."""
        raw = dict(observation.get("privileged") or {})
        for view in self.views:
            key = IMAGE_KEYS[view.camera]
            if key in observation:
                rotated = np.asarray(observation[key])  # [H, W, 3] = orient(rendered, "rotate180")
                raw[f"{view.camera}_image"] = orient(
                    rotated, "rotate180"
                )  # [H, W, 3] as rendered (self-inverse)
        return self.from_raw(raw, observation["task"])

    def describe(self) -> dict[str, Any]:
        """What the run header / settings.json record about the observation."""
        return {
            "layout": "dataset",
            "orientation": self.orientation,
            **({"render": self.render} if self.render else {}),
            "images": {
                IMAGE_PREFIX + v.name: f"{v.camera} ({v.role}) -> {v.height}x{v.width}" for v in self.views
            },
            "state": [s.name for s in self.state],
        }


PROTOCOL_OBSERVATION = {
    "layout": "protocol",
    "orientation": "rotate180",
    "images": {key: cam for cam, key in IMAGE_KEYS.items()},
    "state": "eef pos (3) + eef axis-angle (3) + gripper qpos (2)",
}


def load_obs_adapter(policy_path: Path) -> ObsAdapter | None:
    """The adapter of an exported policy dir's `config.json["dataset"]`; None when it has none."""
    config_path = Path(policy_path) / "config.json"
    if not config_path.is_file():
        return None
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as e:
        raise ObservationError(f"{config_path}: not valid JSON ({e})") from e
    spec = config.get("dataset") if isinstance(config, dict) else None
    if not spec:
        return None
    return ObsAdapter(spec, f"{config_path} dataset")
