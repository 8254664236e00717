"""`pipeline ingest robosuite PATH...`: raw robosuite demos (states, actions, model XML) re-rendered by replay.

Input layout (robosuite's `gather_demonstrations_as_hdf5`): `data` attrs `env` and `env_info` (JSON:
env_name, robots, controller_configs, ...), optionally `problem_info` (JSON with `language_instruction`,
LIBERO's raw demos) and `repository_version`; groups `data/demo_i` with datasets `states` [T, 1+nq+nv]
(flattened MuJoCo state *before* `actions[k]`), `actions` [T, Da] and attr `model_file` (the model XML).

Per input file (one task) the env is rebuilt from `env_info` and for each demo (numeric order: demo_2
before demo_10) the model XML is reloaded (asset paths rewritten onto the installed robosuite), then each
recorded state is forced and the chosen cameras are rendered at the chosen resolution (see
replay.py for the image convention). Frame k pairs the observation of `states[k]` with
`actions[k]` (the action taken from it), so no re-pairing is needed.

State vector per robot (names in DatasetSpec.state_names): eef position (3, world frame, m), eef
quaternion (4, xyzw, robosuite's convention), gripper joint positions (2 for the Panda gripper), arm
joint positions (7 for Panda, rad). Action: the file's `actions[k]` as float32 (7-D OSC_POSE deltas +
gripper for robosuite's Lift demos). fps: `env_info["control_freq"]` (robosuite's default 20 when absent).
success: `env._check_success()` at the last recorded state (of the whole demo, even with --limit-steps).
Cameras: every rendered camera's intrinsics and camera-to-world pose at each step (MuJoCo's `cam_fovy`,
`cam_xpos`, `cam_xmat` converted to OpenCV axes for the upright image; the wrist camera moves with the hand);
frame times at the control rate, round(k * 1e9 / fps) ns for step k (docs/format.md "Cameras", "Frame times").

Scope: the env must be one of robosuite's registered single-arm environments, or a LIBERO problem: raw
LIBERO demos (data attrs `bddl_file_name` / `bddl_file_content`, env_name a LIBERO problem class) are
rebuilt from their BDDL file with LIBERO's OffScreenRenderEnv and replayed the same way
(libero.py); their instruction is `problem_info.language_instruction`.
"""

from __future__ import annotations

import atexit
import dataclasses
import gc
import hashlib
import json
import re
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from common.contract import LIBERO_AGENTVIEW, LIBERO_WRIST, THIRD_PERSON, WRIST
from common.typed_cli import ranged
from pipeline.cameras import fixed_rate_timestamps, mujoco_camera
from pipeline.options import IngestOptions, added_later
from pipeline.schema import DatasetSpec, ViewSpec
from pipeline.sources.base import BadEpisode, Camera, Episode, Source, Task
from pipeline.sources.robosuite import libero as rl
from pipeline.sources.robosuite import replay as rr  # sets MUJOCO_GL=egl when unset, before robosuite loads

DEFAULT_CAMERAS = f"{LIBERO_AGENTVIEW}:{THIRD_PERSON},{LIBERO_WRIST}:{WRIST}"
DEFAULT_RESOLUTION = "256"
DEMO_RE = re.compile(r"^demo_(\d+)$")
SUFFIXES = (".hdf5", ".h5")


def parse_resolution(text: str) -> tuple[int, int]:
    """ "256" -> (256, 256); "128x160" -> (height 128, width 160)."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:[xX]\s*(\d+)\s*)?", str(text))
    if m is None:
        raise ValueError(f"--resolution: expected N or HxW, got {text!r}")
    height = int(m.group(1))
    width = int(m.group(2)) if m.group(2) else height
    if height <= 0 or width <= 0:
        raise ValueError(f"--resolution: sides must be positive, got {text!r}")
    return height, width


@dataclasses.dataclass
class RobosuiteIngestOptions(IngestOptions):
    """Ingest raw robosuite demos (states + actions + model XML), re-rendered by replay."""

    cameras: str = DEFAULT_CAMERAS
    """cameras to render, camera:role[:view],... (role wrist|third_person; the view name defaults to the camera
    name)"""
    resolution: str = DEFAULT_RESOLUTION
    """rendered size: N (square) or HxW"""
    limit_steps: ranged(int, 1, optional=True) = None
    """replay only the first N steps of every demo (quick trials, tests)"""
    depth: bool = added_later(False)
    """also render every camera's ground-truth depth (metres along the optical axis, MuJoCo's depth buffer
    through robosuite's get_real_depth_map) and store it as the view's depth feature (docs/format.md)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        rr.parse_cameras(self.cameras)  # ValueError names the option
        parse_resolution(self.resolution)


@dataclass(frozen=True)
class RobosuiteOptions:
    """What to render from the replays."""

    cameras: tuple[rr.Camera, ...]  # cameras to render, each with its dataset view name and role
    height: int  # rendered image height (px)
    width: int  # rendered image width (px)
    limit_steps: int | None  # replay only the first N steps of every demo (None: all)
    depth: bool = False  # also render ground-truth depth of every camera

    def __post_init__(self) -> None:
        if self.limit_steps is not None and self.limit_steps <= 0:
            raise ValueError(f"--limit-steps must be positive, got {self.limit_steps}")

    @classmethod
    def from_args(cls, args: RobosuiteIngestOptions) -> RobosuiteOptions:
        height, width = parse_resolution(args.resolution)
        limit = args.limit_steps
        return cls(
            rr.parse_cameras(args.cameras),
            height,
            width,
            None if limit is None else int(limit),
            bool(args.depth),
        )


def _attr_str(attrs: h5py.AttributeManager, key: str) -> str | None:
    value = attrs.get(key)
    if value is None:
        return None
    return value.decode() if isinstance(value, bytes) else str(value)


def _json_attr(path: str, attrs: h5py.AttributeManager, key: str) -> dict[str, Any] | None:
    text = _attr_str(attrs, key)
    if text is None:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise BadEpisode(path, "-", f"data.attrs.{key}", f"not valid JSON ({e})") from e
    if not isinstance(value, dict):
        raise BadEpisode(
            path, "-", f"data.attrs.{key}", f"expected a JSON object, got {type(value).__name__}"
        )
    return value


def sorted_demo_names(names) -> list[str]:
    """`demo_<n>` names in numeric order (demo_2 before demo_10); other names are ignored."""
    demos = [n for n in names if DEMO_RE.match(n)]
    return sorted(demos, key=lambda n: int(DEMO_RE.match(n).group(1)))


def unique_labels(paths: list[Path]) -> list[str]:
    """Shortest path suffixes (at least parent/name) that tell the inputs apart, e.g. "lift/demo.hdf5"."""
    parts = [p.parts for p in paths]
    for k in range(2, max(len(p) for p in parts) + 1):
        labels = ["/".join(p[-k:]) for p in parts]
        if len(set(labels)) == len(labels):
            return labels
    return ["/".join(p) for p in parts]


def _find_inputs(srcs: list[str]) -> list[Path]:
    files: list[Path] = []
    for s in srcs:
        p = Path(s)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.is_file() and q.suffix in SUFFIXES)
            if not found:
                raise BadEpisode(s, "-", "-", f"directory holds no {'/'.join(SUFFIXES)} file")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise BadEpisode(s, "-", "-", "no such file or directory")
    return files


def _open(path: str) -> h5py.File:
    if not h5py.is_hdf5(path):
        raise BadEpisode(path, "-", "-", "not an HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise BadEpisode(path, "-", "-", f"unreadable HDF5 file ({e})") from e


@dataclass(frozen=True)
class FileHeader:
    """What a demo file's `data` group says about all its demos."""

    env_info: dict[str, Any]  # JSON attr env_info (env_name filled from attr `env` when absent)
    demos: tuple[str, ...]  # demo_<n> group names, numeric order
    instruction: str  # problem_info.language_instruction, else the env_name template
    instruction_source: str  # "problem_info" | "env_name template"
    recorded_with: str | None  # attr repository_version (robosuite version of the recording)
    libero: rl.LiberoProblem | None  # the BDDL attrs of a raw LIBERO demo; None for robosuite's own tasks


def _read_header(path: str, f: h5py.File) -> FileHeader:
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise BadEpisode(path, "-", "data", "group missing (not a robosuite demo file)")
    data = f["data"]
    env_info = _json_attr(path, data.attrs, "env_info")
    if env_info is None:  # LIBERO's processed layout (and sim_eval/collect.py's) keeps env_args instead
        env_args = _json_attr(path, data.attrs, "env_args")
        if env_args is not None and "env_name" in env_args:
            kwargs = env_args.get("env_kwargs") or {}
            kept = {k: kwargs[k] for k in ("robots", "controller_configs", "control_freq") if k in kwargs}
            env_info = {"env_name": env_args["env_name"], **kept}
    if env_info is None:
        raise BadEpisode(path, "-", "data.attrs.env_info", "attribute missing (nor LIBERO's env_args)")
    if "env_name" not in env_info:
        env_info = {**env_info, "env_name": _attr_str(data.attrs, "env")}
    demos = sorted_demo_names(data.keys())
    if not demos:
        raise BadEpisode(path, "-", "data", "no demo_<n> groups")
    problem_info = _json_attr(path, data.attrs, "problem_info") or {}
    if problem_info.get("language_instruction"):
        instruction, source = str(problem_info["language_instruction"]), "problem_info"
    else:
        instruction, source = rr.instruction_for(str(env_info["env_name"])), "env_name template"
    return FileHeader(
        env_info,
        tuple(demos),
        instruction,
        source,
        _attr_str(data.attrs, "repository_version"),
        rl.read_problem(data.attrs, env_info),
    )


def read_demo(path: str, group: h5py.Group, name: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(states float64 [T, S], actions float64 [T, Da], model_file) of one demo, validated."""
    arrays = {}
    for key in ("states", "actions"):
        if key not in group or not isinstance(group[key], h5py.Dataset):
            raise BadEpisode(path, name, key, "dataset missing")
        try:
            arr = np.asarray(group[key][()], dtype=np.float64)
        except (OSError, TypeError, ValueError) as e:
            raise BadEpisode(path, name, key, f"unreadable ({e})") from e
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise BadEpisode(
                path, name, key, f"expected a non-empty [T, D] array, got shape {list(arr.shape)}"
            )
        bad = ~np.isfinite(arr)
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise BadEpisode(path, name, key, f"non-finite value {arr[t, d]} at step {t}, dim {d}")
        arrays[key] = arr
    states, actions = arrays["states"], arrays["actions"]
    if states.shape[0] != actions.shape[0]:
        raise BadEpisode(path, name, "actions", f"{actions.shape[0]} actions != {states.shape[0]} states")
    model_file = _attr_str(group.attrs, "model_file")
    if not model_file:
        raise BadEpisode(path, name, "model_file", "attribute missing or empty")
    return states, actions, model_file


def _close_held(held: dict[str, Any]) -> None:
    if held["env"] is not None:
        held["env"].close()
        held.update(env=None, key=None)
        gc.collect()  # the replaced sims' render contexts are in reference cycles: free them while EGL is up


class RobosuiteSource(Source):
    """Raw robosuite demos (states + actions + model XML) replayed and rendered in MuJoCo."""

    name = "robosuite"

    options = RobosuiteIngestOptions

    def __init__(self, args: RobosuiteIngestOptions):
        super().__init__(args)
        self.render = RobosuiteOptions.from_args(args)
        # {"env": robosuite env or None, "key": its env_info JSON}; freed with the source (GL context).
        self._held: dict[str, Any] = {"env": None, "key": None, "atexit": False}
        weakref.finalize(self, _close_held, self._held).atexit = False

    # -- environment ----------------------------------------------------------------------------------

    def env_for(self, path: str, header: FileHeader):
        """The replay env of a file (kept while consecutive files share the same env_info and BDDL)."""
        env_info, libero = header.env_info, header.libero
        key = json.dumps(env_info, sort_keys=True) + (libero.cache_key() if libero else "")
        if self._held["env"] is not None and self._held["key"] == key:
            return self._held["env"]
        self.close()
        cams, height, width = self.render.cameras, self.render.height, self.render.width
        try:
            if libero is not None:
                env = rl.make_env(env_info, libero, cams, height, width)
            else:
                env = rr.make_env(env_info, cams, height, width)
            try:
                rr.check_cameras(env, self.render.cameras)
            except rr.ReplayError:
                env.close()
                raise
        except rr.ReplayError as e:
            raise BadEpisode(path, "-", e.key, str(e)) from e
        self._held.update(env=env, key=key)
        if not self._held["atexit"]:
            # Registered after robosuite's own eglTerminate hook, so it runs first (atexit is LIFO).
            atexit.register(_close_held, self._held)
            self._held["atexit"] = True
        return env

    def close(self) -> None:
        """Free the replay env (its GL context) now rather than when the source is collected."""
        _close_held(self._held)

    # -- Source interface -----------------------------------------------------------------------------

    def tasks(self, srcs: list[str]) -> list[Task]:
        files = _find_inputs(srcs)
        resolved = [p.resolve() for p in files]
        if len(set(resolved)) != len(resolved):
            dup = next(str(p) for p in files if resolved.count(p.resolve()) > 1)
            raise BadEpisode(dup, "-", "-", "input given more than once")
        for p in files:
            _open(str(p)).close()
        options = {
            "cameras": [[c.camera, c.view, c.role] for c in self.render.cameras],
            "height": self.render.height,
            "width": self.render.width,
            "limit_steps": self.render.limit_steps,
            **({"depth": True} if self.render.depth else {}),  # absent when off: earlier plans stay valid
        }
        # One task per demo: replay is render-bound, so demos of one file run in parallel workers. A file
        # whose header cannot be read stays one task, so that its error surfaces (or is skipped) there.
        tasks = []
        for p, label in zip(files, unique_labels(resolved), strict=True):
            safe = re.sub(r"[^A-Za-z0-9_.-]", "_", label)
            digest = hashlib.sha1(label.encode()).hexdigest()[:8]
            base = {**options, "label": label}
            try:
                with _open(str(p)) as f:
                    demos = _read_header(str(p), f).demos
            except BadEpisode:
                demos = []
            if not demos:
                tasks.append(Task(task_id=f"{safe}-{digest}", paths=(str(p),), options=base))
            for demo in demos:
                tasks.append(
                    Task(task_id=f"{safe}-{digest}-{demo}", paths=(str(p),), options={**base, "demo": demo})
                )
        return tasks

    def spec(self, task: Task) -> DatasetSpec:
        path = task.paths[0]
        with _open(path) as f:
            header = _read_header(path, f)
            env_info = header.env_info
            action_dim = None
            for name in header.demos:
                actions = f["data"][name].get("actions")
                if isinstance(actions, h5py.Dataset) and actions.ndim == 2:
                    action_dim = int(actions.shape[1])
                    break
            if action_dim is None:
                raise BadEpisode(path, "-", "actions", "no demo has a [T, Da] actions dataset")
        env = self.env_for(path, header)
        views = tuple(
            ViewSpec(
                name=c.view,
                role=c.role,
                height=self.render.height,
                width=self.render.width,
                depth=self.render.depth,
                intrinsics=True,
                extrinsics=True,
            )
            for c in self.render.cameras
        )
        robots = env_info.get("robots")
        return DatasetSpec(
            source=self.name,
            fps=rr.control_freq(env_info),
            robot_type="+".join(robots) if isinstance(robots, list) else str(robots),
            views=views,
            state_names=rr.state_names(env),
            action_names=rr.action_names(env_info, action_dim, len(env.robots)),
            notes={
                "images": "re-rendered by replaying the recorded MuJoCo states; MjSim.render rows are "
                "bottom-up (OpenGL) and were flipped with img[::-1] (no left-right mirror) to upright",
                "cameras": {c.view: c.camera for c in self.render.cameras},
                "state": "per robot: eef pos (3, world, m), eef quat xyzw (4), gripper qpos, arm joint pos (rad)",
                "action": "the file's actions[k], taken from the observation of states[k]",
                "limit_steps": self.render.limit_steps,
                **(
                    {
                        "depth": "ground truth rendered with the images: MuJoCo's depth buffer converted to metres "
                        "along the optical axis by robosuite.utils.camera_utils.get_real_depth_map, flipped upright "
                        "like the images; stored as uint16 millimetres (docs/format.md)"
                    }
                    if self.render.depth
                    else {}
                ),
                "camera_poses": "MuJoCo's cam_fovy / cam_xpos / cam_xmat at each replayed state, converted to "
                "OpenCV axes and the intrinsics of the upright image (pipeline.cameras.mujoco_camera)",
                "frame_times": "control rate: round(k * 1e9 / fps) ns for recorded step k",
            },
            timestamps=True,
        )

    def episodes(self, task: Task) -> Iterator[Episode | BadEpisode]:
        path = task.paths[0]
        label = task.options.get("label", Path(path).name)
        with _open(path) as f:
            header = _read_header(path, f)
            only = task.options.get("demo")
            for name in header.demos:
                if only is not None and name != only:
                    continue
                try:
                    states, actions, model_file = read_demo(path, f["data"][name], name)
                except BadEpisode as err:
                    yield err
                    continue
                env = self.env_for(path, header)
                try:
                    yield self._replay(
                        env, path, f"{label}:{name}", name, states, actions, model_file, header
                    )
                except BadEpisode as err:
                    yield err

    # -- replay ---------------------------------------------------------------------------------------

    def _replay(
        self,
        env,
        path: str,
        key: str,
        demo: str,
        states: np.ndarray,
        actions: np.ndarray,
        model_file: str,
        header: FileHeader,
    ) -> Episode:
        """Force states[:N] of one demo, rendering every camera; states float64 [T, S], actions [T, Da]."""
        try:
            rr.load_model(env, model_file, edit=None if header.libero is None else rl.edit_model_xml)
        except Exception as e:  # MuJoCo/XML errors come as ValueError, ParseError, ... : name the key
            raise BadEpisode(path, demo, "model_file", f"model does not load: {type(e).__name__}: {e}") from e
        width = rr.state_width(env)
        if states.shape[1] != width:
            raise BadEpisode(
                path,
                demo,
                "states",
                f"state width {states.shape[1]} != 1+nq+nv(+na) = {width} of the loaded model_file",
            )
        num_steps = (
            states.shape[0]
            if self.render.limit_steps is None
            else min(states.shape[0], self.render.limit_steps)
        )
        cameras = self.render.cameras
        height, width_px = self.render.height, self.render.width
        images = {c.view: np.empty((num_steps, height, width_px, 3), dtype=np.uint8) for c in cameras}
        depth = (
            {c.view: np.empty((num_steps, height, width_px), dtype=np.float32) for c in cameras}
            if self.render.depth
            else None
        )
        state_vec = []
        poses: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {c.view: [] for c in cameras}
        for k in range(num_steps):
            rr.set_state(env, states[k])
            state_vec.append(rr.state_vector(env))
            for c in cameras:
                poses[c.view].append(rr.camera_pose(env, c.camera))  # the pose this step's render uses
                if depth is None:
                    images[c.view][k] = rr.render_upright(env, c.camera, height, width_px)  # (H, W, 3)
                else:  # one render pass for both
                    images[c.view][k], depth[c.view][k] = rr.render_upright_with_depth(
                        env, c.camera, height, width_px
                    )
        rr.set_state(env, states[-1])
        success = bool(env._check_success())
        stored_cameras = {}
        for c in cameras:
            fovy, xpos, xmat = zip(*poses[c.view], strict=True)
            intrinsics, extrinsics = mujoco_camera(fovy[0], np.stack(xpos), np.stack(xmat), height, width_px)
            stored_cameras[c.view] = Camera(intrinsics=intrinsics, extrinsics=extrinsics)
        return Episode(
            key=key,
            source_file=path,
            images=images,
            state=np.stack(state_vec).astype(np.float32),  # (T, Ds)
            action=actions[:num_steps].astype(np.float32),  # (T, Da)
            instructions=[header.instruction],
            success=success,
            depth=depth,
            timestamps_ns=fixed_rate_timestamps(np.arange(num_steps), rr.control_freq(header.env_info)),
            cameras=stored_cameras,
            metadata={
                "demo": demo,
                "env_name": header.env_info["env_name"],
                "recorded_steps": int(states.shape[0]),
                "replayed_steps": int(num_steps),
                "instruction_source": header.instruction_source,
                "success_source": "env._check_success() at the last recorded state",
                "recorded_with_robosuite": header.recorded_with,
                **({} if header.libero is None else {"bddl_file_name": header.libero.bddl_file_name}),
            },
        )
