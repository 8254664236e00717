"""LIBERO's processed demo HDF5 files (docs/design.md "LIBERO"): one file per task, `data/demo_i/...`.

Conversions (recorded in the dataset descriptor's `spec.notes`):
- images: both cameras, stored upside-down in the files (OpenGL convention); `--orientation upright`
  (default) flips them vertically (`img[::-1]`), `rotate180` applies `img[::-1, ::-1]` like the evaluation
  protocol's 180-degree rotation of rendered frames. agentview -> view "agentview" (third_person),
  eye_in_hand -> view "eye_in_hand" (wrist).
- state: the concatenation of `--state-keys` from `obs/` (default ee_pos(3) + ee_ori(3, axis-angle) +
  gripper_states(2) + joint_states(7) = 15 dims; names in the descriptor).
- action: `actions` [T, 7] (OSC_POSE deltas + gripper), unchanged (`--action-key` picks another dataset, e.g.
  `expert_actions` of collected files).
- pairing: `recorded` (default) keeps obs[k] with actions[k] as stored; `next` pairs obs[k] with
  actions[k+1] (obs[k] is recorded after actions[k] was executed; the last step is dropped). Files that
  declare `data.attrs["obs_alignment"] = "before_action"` (sim_eval/collect.py: obs[k] is the observation
  actions[k] was chosen from) are already paired: `recorded` is exact for them and `next` is refused.
- render: a file's `data.attrs["render"]` (JSON: resolution, quality, cameras of a collection) is kept in
  `spec.notes.render`; sim_eval renders the same for a policy trained on it.
- `--drop-noops`: removes steps whose action is a no-op as OpenVLA's regenerated LIBERO sets do
  (|action[:6]| < 1e-4 and the gripper command unchanged from the previous kept step).
- instructions: `problem_info.language_instruction`, then the file-name-derived task language.
- cameras: files written by sim_eval/collect.py keep, beside each rendered frame, the MuJoCo camera it was
  rendered from (`data/demo_i/cameras/<camera>/cam_fovy` [T] degrees, `cam_xpos` [T, 3], `cam_xmat` [T, 9]:
  `model.cam_fovy`, `data.cam_xpos`, `data.cam_xmat`); they become the views' intrinsics and extrinsics of the
  upright images (pipeline.cameras.mujoco_camera, docs/format.md "Cameras"). LIBERO-layout files from
  elsewhere have none, and none are stored; nor with `--orientation rotate180` (a mirrored image has no camera).
- frame times: the control rate (20 Hz), round(k * 1e9 / fps) ns for the frame's recorded step k.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from common.contract import LIBERO_AGENTVIEW, LIBERO_WRIST, THIRD_PERSON, WRIST
from pipeline.cameras import fixed_rate_timestamps, mujoco_camera
from pipeline.options import IngestOptions
from pipeline.orientation import DEFAULT_ORIENTATION, ORIENTATIONS, orient
from pipeline.schema import DatasetSpec, ViewSpec
from pipeline.sources.base import BadEpisode, Camera, Episode, Source, Task
from pipeline.sources.hdf5_util import demo_names, expand_inputs, json_attr, open_hdf5, read_array, task_ids

# obs/ image dataset, view name, role, the MuJoCo camera it was rendered from (`cameras/<camera>` of a demo)
CAMERAS = (
    ("agentview_rgb", "agentview", THIRD_PERSON, LIBERO_AGENTVIEW),
    ("eye_in_hand_rgb", "eye_in_hand", WRIST, LIBERO_WRIST),
)
CAMERA_GROUP = "cameras"  # data/demo_i/cameras/<camera>/{cam_fovy [T], cam_xpos [T, 3], cam_xmat [T, 9]}
CAMERA_DATASETS = ("cam_fovy", "cam_xpos", "cam_xmat")
# LIBERO obs/ key -> (the state names it contributes, the robosuite observation quantity each name reads;
# sim_eval.obs_adapter serves a trained policy's state from the same table)
STATE_KEYS: dict[str, tuple[tuple[str, str, int], ...]] = {
    "ee_pos": tuple((f"ee_{a}", "eef_pos", i) for i, a in enumerate("xyz")),
    "ee_ori": tuple((f"ee_axis_angle_{a}", "eef_axis_angle", i) for i, a in enumerate("xyz")),
    "gripper_states": (
        ("gripper_finger_left", "gripper_qpos", 0),
        ("gripper_finger_right", "gripper_qpos", 1),
    ),
    "joint_states": tuple((f"joint_{i}", "joint_pos", i) for i in range(7)),
}
STATE_KEYS["ee_states"] = STATE_KEYS["ee_pos"] + STATE_KEYS["ee_ori"]
STATE_NAMES = {key: [name for name, _, _ in parts] for key, parts in STATE_KEYS.items()}
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
NOOP_THRESHOLD = 1e-4
LIBERO_FPS = 20.0


def language_from_filename(path: str) -> str:
    """'KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5' -> 'turn on the stove' (LIBERO's task naming)."""
    stem = Path(path).stem
    stem = re.sub(r"_demo$", "", stem)
    words = stem.split("_")
    while words and re.fullmatch(r"[A-Z0-9]+", words[0]) and len(words) > 1:
        words = words[1:]
    return " ".join(words)


def noop_mask(actions: np.ndarray) -> np.ndarray:
    """True for steps OpenVLA's LIBERO regeneration drops (compared with the previous *kept* action)."""
    drop = np.zeros(len(actions), dtype=bool)
    prev = None
    for k, a in enumerate(actions):
        small = np.linalg.norm(a[:-1]) < NOOP_THRESHOLD
        drop[k] = small if prev is None else (small and a[-1] == prev[-1])
        if not drop[k]:
            prev = a
    return drop


@dataclasses.dataclass
class LiberoOptions(IngestOptions):
    """Ingest LIBERO's processed demos (HDF5: data/demo_*/obs, actions)."""

    state_keys: str = "ee_pos,ee_ori,gripper_states,joint_states"
    """comma-separated obs/ keys concatenated into observation.state"""
    orientation: Literal[ORIENTATIONS] = DEFAULT_ORIENTATION  # type: ignore[valid-type]
    """how to undo LIBERO's upside-down images: img[::-1] (upright) or img[::-1, ::-1] (the evaluation
    protocol's 180-degree rotation)"""
    pairing: Literal["recorded", "next"] = "recorded"
    """recorded: obs[k] with actions[k] as stored; next: obs[k] with actions[k+1] (LIBERO's files record obs[k]
    after actions[k]); files that declare obs_alignment = before_action (sim_eval/collect.py) are exact with
    recorded and refuse next"""
    drop_noops: bool = False
    """remove no-op steps (OpenVLA style)"""
    action_key: str = "actions"
    """per-demo dataset holding the action labels: actions (what the env received) or expert_actions
    (sim_eval/collect.py --action-noise: the expert's own noise-free commands, DART-style labels)"""


class LiberoSource(Source):
    name = "libero"
    options = LiberoOptions
    args: LiberoOptions

    def tasks(self, srcs: list[str]) -> list[Task]:
        files = expand_inputs(srcs)
        return [Task(tid, (str(f),)) for tid, f in zip(task_ids(files), files, strict=True)]

    def _state_keys(self) -> list[str]:
        return [k.strip() for k in self.args.state_keys.split(",") if k.strip()]

    def spec(self, task: Task) -> DatasetSpec:
        path = task.paths[0]
        with open_hdf5(path) as f:
            declared = self._declared(f, path)
            demos = demo_names(f, path)
            if not demos:
                raise BadEpisode(path, "-", "data", "no demo_* groups")
            obs = f["data"][demos[0]].get("obs")
            if obs is None:
                raise BadEpisode(path, demos[0], "obs", "group missing")
            views, state_names = [], []
            recorded = f["data"][demos[0]].get(CAMERA_GROUP) or {}
            with_cameras = self.args.orientation == "upright" and all(c in recorded for *_, c in CAMERAS)
            for key, name, role, _ in CAMERAS:
                if key not in obs:
                    raise BadEpisode(path, demos[0], f"obs/{key}", "dataset missing")
                _, h, w, _ = obs[key].shape
                views.append(
                    ViewSpec(
                        name=name,
                        role=role,
                        height=int(h),
                        width=int(w),
                        intrinsics=with_cameras,
                        extrinsics=with_cameras,
                    )
                )
            for key in self._state_keys():
                if key not in obs:
                    raise BadEpisode(path, demos[0], f"obs/{key}", "dataset missing")
                dim = int(np.prod(obs[key].shape[1:]))
                names = STATE_NAMES.get(key, [])
                state_names += names if len(names) == dim else [f"{key}_{i}" for i in range(dim)]
        return DatasetSpec(
            source="libero",
            fps=LIBERO_FPS,
            robot_type="panda",
            views=tuple(views),
            state_names=tuple(state_names),
            action_names=ACTION_NAMES,
            notes={
                "orientation": self.args.orientation,
                "stored_convention": "opengl (upside-down)",
                "pairing": self.args.pairing,
                "drop_noops": bool(self.args.drop_noops),
                "state_keys": self._state_keys(),
                "action_key": self.args.action_key,
                **declared,
                **self._camera_note(bool(recorded), with_cameras),
                "frame_times": f"control rate: round(k * 1e9 / {LIBERO_FPS:g}) ns for recorded step k",
            },
            timestamps=True,
        )

    def _camera_note(self, recorded: bool, stored: bool) -> dict:
        if stored:
            return {
                "cameras": "recorded MuJoCo cameras (data/demo_i/cameras), as the upright images' OpenCV cameras"
            }
        if recorded:
            return {
                "cameras": "not stored: --orientation rotate180 mirrors the images left-right, which no camera "
                "describes (docs/format.md, Cameras)"
            }
        return {}

    def _declared(self, f, path: str) -> dict:
        """What a collected file declares about itself (obs alignment, render), checked against --pairing."""
        data = f.get("data")
        if data is None:
            return {}
        out = {}
        alignment = data.attrs.get("obs_alignment")
        if alignment is not None:
            alignment = alignment.decode() if isinstance(alignment, bytes) else str(alignment)
            if alignment != "before_action":
                raise BadEpisode(
                    path,
                    "-",
                    "data.attrs.obs_alignment",
                    f"{alignment!r}; the only declared alignment is 'before_action'",
                )
            if self.args.pairing == "next":
                raise BadEpisode(
                    path,
                    "-",
                    "data.attrs.obs_alignment",
                    "'before_action': obs[k] already pairs with actions[k]; --pairing next "
                    "would shift the actions by one step (use --pairing recorded)",
                )
            out["obs_alignment"] = alignment
        render = json_attr(data, "render", path)
        if render is not None:
            if not isinstance(render, dict) or "resolution" not in render:
                raise BadEpisode(
                    path,
                    "-",
                    "data.attrs.render",
                    f"expected a JSON object with 'resolution', got {render!r}",
                )
            out["render"] = render
        return out

    def episodes(self, task: Task) -> Iterator[Episode | BadEpisode]:
        path = task.paths[0]
        spec = self.spec(task)
        with_cameras = {v.name: v.extrinsics for v in spec.views}
        with open_hdf5(path) as f:
            demos = demo_names(f, path)
            problem = json_attr(f["data"], "problem_info", path) or {}
            instructions = [
                s
                for s in (problem.get("language_instruction", "").strip(), language_from_filename(path))
                if s
            ]
            extra = {k: f["data"].attrs[k] for k in ("bddl_file_name",) if k in f["data"].attrs}
            extra = {k: v.decode() if isinstance(v, bytes) else str(v) for k, v in extra.items()}
            for demo in demos:
                try:
                    yield self._episode(f["data"][demo], path, demo, instructions, extra, with_cameras)
                except BadEpisode as err:
                    yield err

    def _episode(
        self, g, path: str, demo: str, instructions: list[str], extra: dict, with_cameras: dict[str, bool]
    ) -> Episode:
        key = self.args.action_key
        actions = np.asarray(read_array(g, key, path, demo), dtype=np.float32)  # [T, 7]
        if actions.ndim != 2 or actions.shape[0] == 0:
            raise BadEpisode(path, demo, key, f"expected a non-empty [T, 7] array, got {list(actions.shape)}")
        if "obs" not in g:
            raise BadEpisode(path, demo, "obs", "group missing")
        obs = g["obs"]
        n = actions.shape[0]
        images = {}
        cameras = {}
        for key, name, _, camera in CAMERAS:
            img = read_array(obs, key, path, demo, prefix="obs/")  # [T, H, W, 3], upside-down
            if img.shape[0] != n:
                raise BadEpisode(path, demo, f"obs/{key}", f"{img.shape[0]} frames but {n} actions")
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3:
                raise BadEpisode(
                    path,
                    demo,
                    f"obs/{key}",
                    f"expected uint8 [T, H, W, 3], got {img.dtype} {list(img.shape)}",
                )
            img = orient(img, self.args.orientation)
            images[name] = np.ascontiguousarray(img)
            if with_cameras[name]:
                cameras[name] = self._camera(g, path, demo, camera, n, img.shape[1:3])
        parts = []
        for key in self._state_keys():
            x = np.asarray(read_array(obs, key, path, demo, prefix="obs/"), dtype=np.float32)
            if x.shape[0] != n:
                raise BadEpisode(path, demo, f"obs/{key}", f"{x.shape[0]} steps but {n} actions")
            parts.append(x.reshape(n, -1))
        state = np.concatenate(parts, axis=1)  # [T, Ds]
        keep = np.arange(n)
        if self.args.pairing == "next":
            actions, keep = actions[1:], keep[:-1]  # obs[k] -> actions[k+1]
        if self.args.drop_noops:
            kept = ~noop_mask(actions)
            keep, actions = keep[kept], actions[kept]
        if len(keep) == 0:
            raise BadEpisode(path, demo, "actions", "no steps left after pairing / no-op removal")
        return Episode(
            key=f"{Path(path).parent.name}/{Path(path).name}:{demo}",
            source_file=path,
            images={k: v[keep] for k, v in images.items()},
            state=state[keep],
            action=actions,
            instructions=instructions,
            success=True,
            metadata={"demo": demo, "num_raw_steps": int(n), **extra},
            timestamps_ns=fixed_rate_timestamps(keep, LIBERO_FPS),
            cameras={
                k: Camera(intrinsics=c.intrinsics[keep], extrinsics=c.extrinsics[keep])
                for k, c in cameras.items()
            },
        )

    def _camera(self, g, path: str, demo: str, camera: str, n: int, size: tuple[int, int]) -> Camera:
        """The recorded MuJoCo camera `camera` of demo group `g` as the stored camera of its n upright frames."""
        group = g.get(CAMERA_GROUP)
        if group is None or camera not in group:
            raise BadEpisode(path, demo, f"{CAMERA_GROUP}/{camera}", "missing (the file's first demo has it)")
        arrays = {}
        for key, shape in zip(CAMERA_DATASETS, ((n,), (n, 3), (n, 9)), strict=True):
            where = f"{CAMERA_GROUP}/{camera}/{key}"
            arr = np.asarray(read_array(group[camera], key, path, demo, prefix=f"{CAMERA_GROUP}/{camera}/"))
            if arr.shape != shape or not np.issubdtype(arr.dtype, np.floating):
                raise BadEpisode(
                    path, demo, where, f"expected float {list(shape)}, got {arr.dtype} {list(arr.shape)}"
                )
            arrays[key] = arr.astype(np.float64)
        intrinsics, extrinsics = mujoco_camera(
            arrays["cam_fovy"], arrays["cam_xpos"], arrays["cam_xmat"], *size
        )
        return Camera(intrinsics=intrinsics, extrinsics=extrinsics)
