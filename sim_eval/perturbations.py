"""LIBERO-Plus-style perturbations, applied at run time without extra assets.

Each perturbation has a severity s >= 0 (0 = none; 1..5 the usual levels, larger allowed) and acts on one
of three places: the MuJoCo model/state after the init state is set (camera, light, background, robot,
layout), the policy images (gaussian, blur, fog) or the instruction (language). Randomness comes from a
per-episode generator, so a given (seed, task, trial, condition) is reproducible.

A condition is a `+`-joined list of NAME=SEVERITY items, e.g. `camera=2` or `camera=2+fog=1`.
"""

from __future__ import annotations

import json
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# perturbation name -> LIBERO-Plus dimension (column of the report table)
DIMENSIONS = {
    "camera": "Camera",
    "robot": "Robot",
    "language": "Language",
    "light": "Light",
    "background": "Background",
    "noise": "Noise",
    "gaussian": "Noise",
    "blur": "Noise",
    "fog": "Noise",
    "layout": "Layout",
    "distractor": "Layout",
}
TABLE_COLUMNS = ("Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout")
NOISE_KINDS = ("gaussian", "blur", "fog")

# per unit of severity
CAMERA_AZIMUTH_DEG = 5.0
CAMERA_ELEVATION_DEG = 3.0
CAMERA_DISTANCE_FRAC = 0.05
ROBOT_JOINT_RAD = 0.04
LIGHT_DIFFUSE_FRAC = 0.3
LIGHT_DIR_DEG = 10.0
LIGHT_POS_M = 0.1
BACKGROUND_BLEND = 0.2
LAYOUT_M = 0.015
DISTRACTOR_RING_M = 0.16  # distractors are placed on a ring around the target object, closer with severity
DISTRACTOR_STEP_M = 0.015
GAUSSIAN_SIGMA = 5.0  # uint8 levels
BLUR_SIGMA_PX = 0.6  # at 256 px; scaled with the image width
FOG_BLEND = 0.15
FOG_COLOUR = (200.0, 200.0, 205.0)
BACKGROUND_MATERIALS = ("floorplane", "walls_mat", "table_mat", "table_legs")

SYNONYMS = (
    (r"\bpick up\b", "grab"),
    (r"\bpick\b", "take"),
    (r"\bplace\b", "put"),
    (r"\bput\b", "set"),
    (r"\bturn on\b", "switch on"),
    (r"\bturn off\b", "switch off"),
    (r"\bopen\b", "pull open"),
    (r"\bclose\b", "shut"),
    (r"\bpush\b", "shove"),
    (r"\bon\b", "onto"),
    (r"\bin\b", "into"),
)
TEMPLATES = ("please {x}", "can you {x}?", "{x}, thanks", "your task: {x}", "now {x}")
PREFIXES = ("robot, ", "hey robot, ", "carefully ", "as soon as you can, ")


@dataclass(frozen=True)
class Perturbation:
    """One NAME=SEVERITY item."""

    name: str
    severity: float

    def __post_init__(self) -> None:
        if self.name not in DIMENSIONS:
            raise ValueError(f"unknown perturbation {self.name!r}; choose one of {sorted(DIMENSIONS)}")
        if not np.isfinite(self.severity) or self.severity < 0:
            raise ValueError(f"perturbation {self.name!r}: severity must be >= 0, got {self.severity}")

    @property
    def dimension(self) -> str:
        return DIMENSIONS[self.name]


@dataclass(frozen=True)
class Condition:
    """A set of perturbations applied together to an episode (empty = the standard protocol)."""

    items: tuple[Perturbation, ...] = ()
    paraphrase_file: str | None = None  # JSON {instruction: [paraphrase, ...]} used by `language`

    @property
    def label(self) -> str:
        return "+".join(f"{p.name}={p.severity:g}" for p in self.items) or "none"

    @property
    def dimension(self) -> str | None:
        """The LIBERO-Plus column of a single-dimension condition, else None."""
        dims = {p.dimension for p in self.items if p.severity > 0}
        return dims.pop() if len(dims) == 1 else None

    def rng(self, seed: int, task_id: int, trial: int, name: str) -> np.random.Generator:
        return np.random.default_rng([seed, task_id, trial, zlib.crc32(name.encode())])

    def get(self, name: str) -> float:
        return sum(p.severity for p in self.items if p.name == name)


def parse_condition(text: str, paraphrase_file: str | None = None) -> Condition:
    """`camera=2+fog=1` -> Condition; `none` -> the empty condition."""
    if text.strip() in ("", "none"):
        return Condition((), paraphrase_file)
    items = []
    for part in text.split("+"):
        name, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"--perturb {text!r}: item {part!r} must be NAME=SEVERITY")
        try:
            severity = float(value)
        except ValueError:
            raise ValueError(f"--perturb {text!r}: severity {value!r} of {name!r} is not a number") from None
        items.append(Perturbation(name.strip(), severity))
    return Condition(tuple(items), paraphrase_file)


def expand_conditions(specs: list[str], paraphrase_file: str | None = None) -> list[Condition]:
    """CLI values -> conditions; `all=S` expands to one condition per LIBERO-Plus dimension."""
    out: list[Condition] = []
    for spec in specs or ["none"]:
        if spec.startswith("all="):
            sev = spec.split("=", 1)[1]
            names = ("camera", "robot", "language", "light", "background", "noise", "layout", "distractor")
            out.extend(parse_condition(f"{n}={sev}", paraphrase_file) for n in names)
        else:
            out.append(parse_condition(spec, paraphrase_file))
    return out


# ---------------------------------------------------------------- model / state (called after set_init_state)
def _look_at_quat(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """wxyz quaternion of a MuJoCo camera at pos looking at target (camera looks along -z, y up)."""
    import mujoco

    back = pos - target
    back /= np.linalg.norm(back)  # camera +z
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    mat = np.stack([right, up, back], axis=1)  # columns = camera axes in world
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    return quat


def perturb_camera(model, data, cam_name: str, severity: float, rng: np.random.Generator) -> dict[str, Any]:
    """Orbit the camera about the point it looks at on the table: azimuth, elevation, distance."""
    import mujoco

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam_name)
    if cam < 0:
        raise ValueError(f"camera perturbation: no camera {cam_name!r} in the model")
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    pos = data.cam_xpos[cam].copy()
    fwd = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
    table_z = float(data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot0_base")][2])
    dist = (table_z - pos[2]) / fwd[2] if fwd[2] < -1e-3 else 1.0
    target = pos + fwd * dist
    offset = pos - target
    radius = np.linalg.norm(offset)
    azim = np.arctan2(offset[1], offset[0]) + np.deg2rad(CAMERA_AZIMUTH_DEG * severity * rng.choice([-1, 1]))
    elev = np.arcsin(offset[2] / radius) + np.deg2rad(CAMERA_ELEVATION_DEG * severity * rng.choice([-1, 1]))
    elev = float(np.clip(elev, np.deg2rad(5), np.deg2rad(85)))
    radius *= 1.0 + CAMERA_DISTANCE_FRAC * severity * rng.choice([-1, 1])
    new_pos = target + radius * np.array(
        [np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)]
    )
    new_quat = _look_at_quat(new_pos, target)
    # camera pose is stored relative to its parent body
    body = model.cam_bodyid[cam]
    body_pos, body_mat = data.xpos[body], data.xmat[body].reshape(3, 3)
    body_quat_inv = np.zeros(4)
    mujoco.mju_negQuat(body_quat_inv, data.xquat[body])
    local_quat = np.zeros(4)
    mujoco.mju_mulQuat(local_quat, body_quat_inv, new_quat)
    model.cam_pos[cam] = body_mat.T @ (new_pos - body_pos)
    model.cam_quat[cam] = local_quat
    return {"camera_pos": new_pos.round(4).tolist(), "camera_target": target.round(4).tolist()}


def perturb_light(model, severity: float, rng: np.random.Generator) -> dict[str, Any]:
    """Scale diffuse/specular, rotate the direction and shift the position of every light."""
    sign = rng.choice([-1.0, 1.0])
    scale = max(0.05, 1.0 + sign * LIGHT_DIFFUSE_FRAC * severity)
    model.light_diffuse[:] = np.clip(model.light_diffuse * scale, 0.0, 1.0)
    model.light_specular[:] = np.clip(model.light_specular * scale, 0.0, 1.0)
    for i in range(model.nlight):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(LIGHT_DIR_DEG * severity)
        d = model.light_dir[i]
        # Rodrigues rotation of the direction about a random axis
        d = d * np.cos(angle) + np.cross(axis, d) * np.sin(angle) + axis * (axis @ d) * (1 - np.cos(angle))
        model.light_dir[i] = d / np.linalg.norm(d)
        model.light_pos[i] += rng.uniform(-1, 1, size=3) * LIGHT_POS_M * severity
    return {"light_scale": round(float(scale), 4)}


def perturb_background(model, severity: float, rng: np.random.Generator) -> dict[str, Any]:
    """Blend table/floor/wall material colours toward random colours; from severity 4 drop their textures."""
    import mujoco

    alpha = min(1.0, BACKGROUND_BLEND * severity)
    changed = []
    for name in BACKGROUND_MATERIALS:
        mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
        if mat < 0:
            continue
        colour = rng.uniform(0.0, 1.0, size=3)
        model.mat_rgba[mat, :3] = (1 - alpha) * model.mat_rgba[mat, :3] + alpha * colour
        if severity >= 4:
            model.mat_texid[mat] = -1
        changed.append(name)
    if not changed:
        raise ValueError(
            f"background perturbation: none of the materials {BACKGROUND_MATERIALS} is in the model"
        )
    return {"background_materials": changed}


def perturb_robot(env, severity: float, rng: np.random.Generator) -> dict[str, Any]:
    """Add uniform offsets to the arm's initial joint positions."""
    robot = env.robots[0]
    sim = env.sim
    offsets = rng.uniform(-1.0, 1.0, size=len(robot._ref_joint_pos_indexes)) * ROBOT_JOINT_RAD * severity
    sim.data.qpos[robot._ref_joint_pos_indexes] += offsets
    sim.forward()
    return {"joint_offsets": offsets.round(4).tolist()}


def perturb_layout(env, severity: float, rng: np.random.Generator) -> dict[str, Any]:
    """Displace every free object on the table in x/y by LAYOUT_M * severity in a random direction."""
    sim = env.sim
    moved = {}
    for name, obj in env.objects_dict.items():
        if not obj.joints:
            continue
        addr = sim.model.get_joint_qpos_addr(obj.joints[-1])
        if not isinstance(addr, tuple) or addr[1] - addr[0] != 7:
            continue  # not a free joint (articulated fixture)
        angle = rng.uniform(0, 2 * np.pi)
        delta = LAYOUT_M * severity * np.array([np.cos(angle), np.sin(angle)])
        sim.data.qpos[addr[0] : addr[0] + 2] += delta
        moved[name] = delta.round(4).tolist()
    sim.forward()
    return {"layout_offsets": moved}


def _free_qpos_addr(env, obj) -> int | None:
    if not obj.joints:
        return None
    addr = env.sim.model.get_joint_qpos_addr(obj.joints[-1])
    if not isinstance(addr, tuple) or addr[1] - addr[0] != 7:
        return None  # not a free joint (articulated fixture)
    return addr[0]


def perturb_distractor(env, severity: float, rng: np.random.Generator) -> dict[str, Any]:
    """Distractors where the scene allows: move up to round(severity) of the scene's free objects that the
    goal does not name onto a ring around the goal's first object (radius shrinking with severity)."""
    sim = env.sim
    goal = env.parsed_problem.get("goal_state", [])
    named = {arg for pred in goal for arg in pred[1:]}
    target = next((arg for pred in goal for arg in pred[1:] if arg in env.objects_dict), None)
    if target is None or _free_qpos_addr(env, env.objects_dict[target]) is None:
        return {"distractors": {}, "distractor_note": "no free goal object to crowd in this scene"}
    target_addr = _free_qpos_addr(env, env.objects_dict[target])
    centre = sim.data.qpos[target_addr : target_addr + 2].copy()  # [2] x, y of the target object
    candidates = sorted(
        n for n, o in env.objects_dict.items() if n not in named and _free_qpos_addr(env, o) is not None
    )
    count = min(len(candidates), max(1, int(round(severity))))
    chosen = [candidates[i] for i in rng.permutation(len(candidates))[:count]]
    radius = max(0.06, DISTRACTOR_RING_M - DISTRACTOR_STEP_M * severity)
    start = rng.uniform(0, 2 * np.pi)
    moved = {}
    for i, name in enumerate(chosen):
        addr = _free_qpos_addr(env, env.objects_dict[name])
        angle = start + 2 * np.pi * i / max(count, 1)
        xy = centre + radius * np.array([np.cos(angle), np.sin(angle)])
        sim.data.qpos[addr : addr + 2] = xy
        moved[name] = xy.round(4).tolist()
    sim.forward()
    note = {} if candidates else {"distractor_note": "the scene has no free object outside the goal"}
    return {"distractors": moved, "distractor_target": target, **note}


# ---------------------------------------------------------------- images (policy images, after rotation)
def gaussian_noise(img: np.ndarray, severity: float, rng: np.random.Generator) -> np.ndarray:
    noise = rng.normal(0.0, GAUSSIAN_SIGMA * severity, size=img.shape)
    return np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)


def blur(img: np.ndarray, severity: float) -> np.ndarray:
    import cv2

    sigma = BLUR_SIGMA_PX * severity * img.shape[1] / 256.0
    if sigma <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma)


def fog(img: np.ndarray, severity: float) -> np.ndarray:
    """Uniform haze: blend toward a light grey; the top rows (farther away) get up to 1.5x more."""
    height = img.shape[0]
    base = min(0.9, FOG_BLEND * severity)
    rows = np.linspace(1.5, 1.0, height, dtype=np.float32)[:, None, None]  # [H, 1, 1]
    alpha = np.clip(base * rows, 0.0, 0.95)
    out = (1 - alpha) * img.astype(np.float32) + alpha * np.asarray(FOG_COLOUR, dtype=np.float32)
    return np.clip(out, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- language
def load_paraphrases(path: str | Path) -> dict[str, list[str]]:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"paraphrase file {path}: cannot read JSON ({e})") from e
    if not isinstance(data, dict) or not all(isinstance(v, list) and v for v in data.values()):
        raise ValueError(f"paraphrase file {path}: expected {{instruction: [paraphrase, ...]}}")
    return {k.strip().lower(): [str(x) for x in v] for k, v in data.items()}


def paraphrase(
    text: str, severity: float, rng: np.random.Generator, user: dict[str, list[str]] | None = None
) -> str:
    """Level 1: synonyms; 2: + a template; 3+: + a prefix. A user paraphrase of the instruction wins."""
    if severity <= 0:
        return text
    if user and text.strip().lower() in user:
        options = user[text.strip().lower()]
        return options[int(rng.integers(len(options)))]
    out = text
    for pattern, repl in SYNONYMS:
        if rng.random() < min(1.0, 0.5 + 0.25 * severity):
            out = re.sub(pattern, repl, out)
    if out == text:  # nothing matched: fall back to a template so the instruction always changes
        severity = max(severity, 2)
    if severity >= 2:
        out = TEMPLATES[int(rng.integers(len(TEMPLATES)))].format(x=out)
    if severity >= 3:
        out = PREFIXES[int(rng.integers(len(PREFIXES)))] + out
    return out


@dataclass
class EpisodePerturber:
    """A condition bound to one episode's random generators."""

    condition: Condition
    seed: int
    task_id: int
    trial: int
    applied: dict[str, Any] = field(default_factory=dict)

    def _rng(self, name: str) -> np.random.Generator:
        return self.condition.rng(self.seed, self.task_id, self.trial, name)

    def apply_sim(self, env, camera: str) -> None:
        """Model + state perturbations; `env` is the robosuite env (LIBERO's `ControlEnv.env`)."""
        model, data = env.sim.model._model, env.sim.data._data
        for p in self.condition.items:
            if p.severity <= 0:
                continue
            rng = self._rng(p.name)
            if p.name == "camera":
                self.applied.update(perturb_camera(model, data, camera, p.severity, rng))
            elif p.name == "light":
                self.applied.update(perturb_light(model, p.severity, rng))
            elif p.name == "background":
                self.applied.update(perturb_background(model, p.severity, rng))
            elif p.name == "robot":
                self.applied.update(perturb_robot(env, p.severity, rng))
            elif p.name == "layout":
                self.applied.update(perturb_layout(env, p.severity, rng))
            elif p.name == "distractor":
                self.applied.update(perturb_distractor(env, p.severity, rng))

    def apply_image(self, img: np.ndarray, step: int) -> np.ndarray:
        for p in self.condition.items:
            if p.severity <= 0 or p.dimension != "Noise":
                continue
            kind = p.name if p.name != "noise" else NOISE_KINDS[self.trial % len(NOISE_KINDS)]
            self.applied["noise_kind"] = kind
            if kind == "gaussian":
                img = gaussian_noise(
                    img,
                    p.severity,
                    self.condition.rng(self.seed, self.task_id, self.trial * 100_003 + step, kind),
                )
            elif kind == "blur":
                img = blur(img, p.severity)
            else:
                img = fog(img, p.severity)
        return img

    def apply_language(self, text: str) -> str:
        severity = self.condition.get("language")
        if severity <= 0:
            return text
        user = load_paraphrases(self.condition.paraphrase_file) if self.condition.paraphrase_file else None
        out = paraphrase(text, severity, self._rng("language"), user)
        self.applied["instruction"] = out
        return out
