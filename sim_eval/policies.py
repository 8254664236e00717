"""Policies the harness can evaluate, all behind the policy contract of docs/design.md.

`predict_action_chunk(observation) -> float32 [T, 7]` and `reset()`; optionally
`predict_action_chunks(list[observation]) -> list[float32 [T, 7]]`, which the worker pool calls once per round
with every waiting observation of the envs that share the policy object (sim_eval/workers.py). The observation is the dict made by
`libero_env.to_policy_obs` (rotated images, 8-d state, `task`, and `privileged` simulator state that only
the scripted expert reads). A `checkpoint:` policy whose export records its training `dataset` spec gets
that observation rebuilt in its training layout instead (view names, orientation, resolution, state by
name: sim_eval/obs_adapter.py). `make_policy_factory(spec)` turns a `--policy` value into a factory that builds
one policy per env slot (policies may keep per-episode state); heavy models are loaded once and shared.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sim_eval.libero_env import ACTION_DIM, SETTLE_ACTION
from sim_eval.obs_adapter import PROTOCOL_OBSERVATION, ObsAdapter, ObservationError, load_obs_adapter


class Policy(Protocol):
    def predict_action_chunk(self, observation: dict[str, Any]) -> np.ndarray: ...  # float32 [T, 7]

    def reset(self) -> None: ...


class BatchedPolicy(Policy, Protocol):
    # float32 [T, 7] per observation, in order
    def predict_action_chunks(self, observations: list[dict[str, Any]]) -> list[np.ndarray]: ...


def loop_chunks(policy: Policy, observations: list[dict[str, Any]]) -> list[np.ndarray]:
    """The batched call for policies without a batched forward: one predict_action_chunk per observation."""
    return [policy.predict_action_chunk(obs) for obs in observations]


class PolicyLoadError(RuntimeError):
    """A --policy value that does not give a usable policy."""


class NoopPolicy:
    """Holds still with the gripper open (the settle action); must never succeed."""

    def predict_action_chunk(self, observation: dict[str, Any]) -> np.ndarray:
        return np.asarray([SETTLE_ACTION], dtype=np.float32)  # [1, 7]

    def predict_action_chunks(self, observations: list[dict[str, Any]]) -> list[np.ndarray]:
        return loop_chunks(self, observations)

    def reset(self) -> None:
        pass


class RandomPolicy:
    """Uniform actions in [-1, 1]^7, chunks of `chunk` steps, reproducible from `seed`."""

    def __init__(self, seed: int = 0, chunk: int = 8):
        self.seed, self.chunk = seed, chunk
        self.episode = 0
        self.rng = np.random.default_rng(seed)

    def predict_action_chunk(self, observation: dict[str, Any]) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=(self.chunk, ACTION_DIM)).astype(np.float32)  # [T, 7]

    def predict_action_chunks(self, observations: list[dict[str, Any]]) -> list[np.ndarray]:
        return loop_chunks(self, observations)

    def reset(self) -> None:
        self.episode += 1
        self.rng = np.random.default_rng([self.seed, self.episode])


@dataclass(frozen=True)
class ScriptedConfig:
    """Waypoints of the rim-grasp pick-and-place expert (docs/design.md "LIBERO"), metres relative to objects."""

    grasp_offset_y: float = -0.045  # grasp the bowl rim this far along y from its centre
    approach_height: float = 0.10  # hover above the grasp point before descending
    grasp_height: float = 0.005  # eef height above the bowl origin when closing
    lift_height: float = 0.18  # lift to this height above the grasp height
    place_height: float = 0.06  # eef height above the target origin when releasing
    close_steps: int = 12  # steps with the gripper closing before lifting
    open_steps: int = 10  # steps with the gripper opening at the target
    gain: float = 40.0  # action = clip(gain * (target - eef)), i.e. (target - eef) / 0.05 * 2
    tolerance: float = 0.01  # waypoint reached when the eef is this close (m)
    max_phase_steps: int = 60  # give up on a waypoint after this many steps and move on
    stall_steps: int = 8  # approach/descend: eef moved < stall_distance over this many steps -> blocked
    stall_distance: float = 0.003  # (m) progress under which the eef counts as blocked
    near_distance: float = 0.03  # (m) a descend stalled this close to the grasp point closes there
    min_lift: float = 0.04  # after lifting, the object must have risen this much (m), else it was not held
    max_attempts: int = 3  # grasp attempts; each retry grasps the rim from the other side (y offset negated)
    yaw_gain: float = 2.0  # drawer grasps: z-rotation action = clip(yaw_gain * yaw error (rad)), 1 = 0.5 rad
    yaw_tolerance: float = 0.05  # (rad) turned grasps: the approach waits until the hand is turned this close
    # the Panda hand's collision box around the eef (robosuite's hand_collision geom): half length along the
    # finger axis, half width across it, and its bottom above the eef; a grasp whose hand box would meet
    # another object's or fixture's footprint (libero_env.scene_facts) is not chosen
    hand_half_length: float = 0.104
    hand_half_width: float = 0.032
    hand_bottom: float = 0.024
    hand_margin: float = 0.005  # (m) added around the hand box


class ScriptedPickPlace:
    """Privileged-pose expert for `on(obj, target)` pick-and-place goals (libero_spatial).

    The fingers straddle the bowl's rim along the rim axis, the grasp point `grasp_offset_y` from the bowl's
    centre along it. The rim axis is chosen at the first step from the privileged scene (libero_env.scene_facts:
    the BDDL initial state, fixture positions, footprints):
    - an object that starts `in` a fixture's region (a drawer): perpendicular to the line from the fixture to
      the object, the grasp point on the rim side that faces the hand. Along that line the drawer's front wall
      and the cabinet's top panel above its back leave no room for the open fingers (libero_spatial task 4
      failed 10/10 there); across the drawer they fit;
    - else world y as the hand starts (grasp point at -y first, then +y), unless the hand's collision box at
      that grasp would meet the footprint of another object or fixture (not the one the object stands on):
      then world x, the grasp point facing the hand first (libero_spatial task 6: a cabinet beside the bowl at
      -y and the cookie box at +y stopped the hand on both sides).
    A turned rim axis turns the hand about z before the descent (P control on the yaw, `yaw_gain`); on world y
    it never turns. Retries grasp the other side of the same axis.
    """

    PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")

    def __init__(self, cfg: ScriptedConfig | None = None):
        self.cfg = cfg or ScriptedConfig()
        self.reset()

    def reset(self) -> None:
        self.phase = 0
        self.phase_steps = 0
        self.grasp_z = 0.0
        self.attempt = 0  # retries flip the grasp side: something (a fixture) blocked the hand or the lift
        self.obj_z0: float | None = None  # object height when the attempt's lift began
        self.recent: list[np.ndarray] = []  # eef positions of the current phase (stall detection)
        self.rim_axis: np.ndarray | None = None  # unit xy axis of the grasp offset, chosen at the first step
        self.turn = False  # the hand turns to the rim axis (an object in a drawer)

    def _retry(self) -> bool:
        """Start over from `approach` on the other side of the rim; False when the attempts are used up."""
        if self.attempt + 1 >= self.cfg.max_attempts:
            return False
        self.attempt += 1
        self.phase, self.phase_steps, self.recent = 0, 0, []
        return True

    def _stalled(self, eef: np.ndarray) -> bool:
        """The eef moved less than `stall_distance` over the last `stall_steps` steps of this phase."""
        cfg = self.cfg
        self.recent.append(eef)
        if len(self.recent) <= cfg.stall_steps:
            return False
        return float(np.linalg.norm(eef - self.recent[-1 - cfg.stall_steps])) < cfg.stall_distance

    def _goal(self, priv: dict[str, Any]) -> tuple[str, str]:
        goal = priv.get("goal_state") or []
        if not goal or goal[0][0] not in ("on", "in") or len(goal[0]) != 3:
            raise ValueError(f"scripted expert handles a single on/in(obj, target) goal; goal is {goal}")
        _, obj, target = goal[0]
        for name in (obj, target):
            if f"{name}_pos" not in priv:
                raise ValueError(f"scripted expert: no '{name}_pos' in the observation (goal {goal[0]})")
        return obj, target

    def _container(self, priv: dict[str, Any], obj: str) -> str | None:
        """The fixture whose region `obj` starts in (`in(obj, <fixture>_<region>)`), if its position is known."""
        for pred in priv.get("initial_state") or []:
            if len(pred) == 3 and pred[0] == "in" and pred[1] == obj:
                fixtures = [k[: -len("_pos")] for k in priv if k.endswith("_pos")]
                owners = [f for f in fixtures if pred[2].startswith(f + "_")]
                return max(owners, key=len) if owners else None
        return None

    def _choose_rim_axis(self, priv: dict[str, Any]) -> None:
        """The rim axis of the class doc, signed so that the first grasp point (offset `grasp_offset_y` along
        the axis) is the one to try first."""
        obj, _ = self._goal(priv)
        obj_xy = np.asarray(priv[f"{obj}_pos"], dtype=np.float64)[:2]
        toward_hand = np.asarray(priv["robot0_eef_pos"], dtype=np.float64)[:2] - obj_xy

        def facing_hand(axis: np.ndarray) -> np.ndarray:
            return axis if self.cfg.grasp_offset_y * float(axis @ toward_hand) >= 0 else -axis

        fixture = self._container(priv, obj)
        if fixture is not None:
            out = obj_xy - np.asarray(priv[f"{fixture}_pos"], dtype=np.float64)[:2]  # the drawer's opening
            across = np.array([-out[1], out[0]]) / max(float(np.linalg.norm(out)), 1e-9)
            self.rim_axis, self.turn = facing_hand(across), True
            return
        x_axis = facing_hand(np.array([1.0, 0.0]))
        candidates = [np.array([0.0, 1.0]), np.array([0.0, -1.0]), x_axis, -x_axis]
        clear = [axis for axis in candidates if not self._hand_blocked(priv, obj, axis)]
        self.rim_axis = clear[0] if clear else candidates[0]
        self.turn = bool(self.rim_axis[0] != 0.0)

    def _hand_blocked(self, priv: dict[str, Any], obj: str, axis: np.ndarray) -> bool:
        """The hand's collision box at the first grasp point on `axis` (a world axis) would overlap the
        footprint of another object or fixture that rises above the hand's bottom; the object's own support
        (the body its initial `on`/`in` region belongs to) does not count."""
        cfg = self.cfg
        obj_pos = np.asarray(priv[f"{obj}_pos"], dtype=np.float64)
        centre = obj_pos[:2] + cfg.grasp_offset_y * axis  # [2] the eef at the grasp
        half = (
            np.abs(axis) * cfg.hand_half_length + np.abs(axis[::-1]) * cfg.hand_half_width + cfg.hand_margin
        )
        bottom = obj_pos[2] + cfg.grasp_height + cfg.hand_bottom
        regions = [p[2] for p in priv.get("initial_state") or [] if len(p) == 3 and p[1] == obj]
        for name, box in (priv.get("footprints") or {}).items():
            support = any(r == name or r.startswith(name + "_") for r in regions)
            if name == obj or support or box[5] <= bottom:
                continue
            if all(box[i] < centre[i] + half[i] and box[i + 3] > centre[i] - half[i] for i in (0, 1)):
                return True
        return False

    def _yaw_error(self, priv: dict[str, Any]) -> float:
        """Rotation about world z (rad, in [-pi/2, pi/2)) that brings the finger axis onto the rim axis."""
        from robosuite.utils.transform_utils import quat2mat

        assert self.rim_axis is not None
        fingers = quat2mat(np.asarray(priv["robot0_eef_quat"], dtype=np.float64))[:2, 1]  # eef y: finger axis
        error = math.atan2(self.rim_axis[1], self.rim_axis[0]) - math.atan2(fingers[1], fingers[0])
        return (error + math.pi / 2) % math.pi - math.pi / 2  # the fingers are symmetric: mod pi

    def _waypoint(self, priv: dict[str, Any]) -> tuple[np.ndarray, float]:
        cfg = self.cfg
        obj, target = self._goal(priv)
        side = -1.0 if self.attempt % 2 else 1.0
        assert self.rim_axis is not None
        offset = np.array([*(side * cfg.grasp_offset_y * self.rim_axis), 0.0])
        obj_pos, target_pos = np.asarray(priv[f"{obj}_pos"]), np.asarray(priv[f"{target}_pos"])
        name = self.PHASES[self.phase]
        grasp = obj_pos + offset + np.array([0.0, 0.0, cfg.grasp_height])
        lift_z = self.grasp_z + cfg.lift_height
        if name == "approach":
            return grasp + np.array([0.0, 0.0, cfg.approach_height]), -1.0
        if name == "descend":
            return grasp, -1.0
        if name == "close":
            return np.asarray(priv["robot0_eef_pos"]), 1.0
        if name == "lift":
            return np.array([*np.asarray(priv["robot0_eef_pos"])[:2], lift_z]), 1.0
        if name == "carry":
            return np.array([*(target_pos + offset)[:2], lift_z]), 1.0
        if name == "lower":
            return target_pos + offset + np.array([0.0, 0.0, cfg.place_height]), 1.0
        if name == "release":
            return np.asarray(priv["robot0_eef_pos"]), -1.0
        return np.array([*np.asarray(priv["robot0_eef_pos"])[:2], lift_z]), -1.0  # retreat

    def predict_action_chunk(self, observation: dict[str, Any]) -> np.ndarray:
        cfg = self.cfg
        priv = observation["privileged"]
        eef = np.asarray(priv["robot0_eef_pos"], dtype=np.float64)
        if self.rim_axis is None:
            self._choose_rim_axis(priv)
        yaw_error = self._yaw_error(priv) if self.turn else 0.0
        target, gripper = self._waypoint(priv)
        name = self.PHASES[self.phase]
        obj_z = float(np.asarray(priv[f"{self._goal(priv)[0]}_pos"])[2])
        # stalled far from the waypoint: blocked (retry on the other side); stalled near it while descending:
        # resting on the surface under the object (a stove, a box), so close there
        stalled = name in ("approach", "descend") and self._stalled(eef)
        near = float(np.linalg.norm(target - eef)) < cfg.near_distance
        blocked = stalled and not near
        dropped = name == "carry" and self.obj_z0 is not None and obj_z - self.obj_z0 < cfg.min_lift
        if (blocked or dropped) and self._retry():
            target, gripper = self._waypoint(priv)
            name = self.PHASES[self.phase]
        timed = {"close": cfg.close_steps, "release": cfg.open_steps}
        reached = (
            self.phase_steps >= timed[name] if name in timed else np.linalg.norm(target - eef) < cfg.tolerance
        )
        reached = reached or (stalled and near and name == "descend")
        reached = reached and (name != "approach" or abs(yaw_error) < cfg.yaw_tolerance)
        if (reached or self.phase_steps >= cfg.max_phase_steps) and self.phase < len(self.PHASES) - 1:
            if name == "descend":
                self.grasp_z = float(eef[2])
            if name == "close":
                self.obj_z0 = obj_z
            self.phase += 1
            self.phase_steps = 0
            self.recent = []
            target, gripper = self._waypoint(priv)
        self.phase_steps += 1
        delta = np.clip(cfg.gain * (target - eef), -1.0, 1.0)
        yaw = float(np.clip(cfg.yaw_gain * yaw_error, -1.0, 1.0))  # OSC_POSE: about world z, 1 = 0.5 rad
        return np.asarray([[*delta, 0.0, 0.0, yaw, gripper]], dtype=np.float32)  # [1, 7]

    def predict_action_chunks(self, observations: list[dict[str, Any]]) -> list[np.ndarray]:
        """One object per env slot (it keeps the episode's phase), so the pool hands it that env's obs only."""
        return loop_chunks(self, observations)


# observation key the env workers add (sim_eval.workers.sampling_seed): the seed of the policy's sampling noise
# for this query of this episode, a function of (eval seed, suite, task, trial, condition, query index) only
SAMPLING_SEED = "sampling_seed"


class CheckpointPolicy:
    """Adapter over a model policy object (model.gwm_vla): checks the contract, shares one loaded model.

    With an `ObsAdapter` the observation is rebuilt in the training layout; without, the protocol
    observation minus the privileged simulator state is passed on.

    Sampling noise: one model serves every env worker, and the order in which the main process serves the
    waiting workers depends on timing. When the model's `reset` takes a `seed` (GWMVLA.reset) and the
    observation carries `sampling_seed`, the model is reseeded before each query, so an episode's chunks
    depend on that episode alone: the same policy gives the same episodes run to run, whatever the worker
    count or arrival order (such queries are answered one by one, not in one batched call).
    """

    def __init__(self, inner: Any, source: str, adapter: ObsAdapter | None = None):
        for attr in ("predict_action_chunk", "reset"):
            if not callable(getattr(inner, attr, None)):
                raise PolicyLoadError(
                    f"{source}: loaded object {type(inner).__name__} has no callable {attr}()"
                )
        self.inner, self.source, self.adapter = inner, source, adapter
        self.reseeds = "seed" in inspect.signature(inner.reset).parameters

    def predict_action_chunk(self, observation: dict[str, Any]) -> np.ndarray:
        return self.predict_action_chunks([observation])[0]

    def predict_action_chunks(self, observations: list[dict[str, Any]]) -> list[np.ndarray]:
        """Every waiting env's observation in one call: the model's batched call if it has one, else a loop
        (always a loop, reseeded per query, for observations with a sampling seed: see the class doc)."""
        seeds = [obs.get(SAMPLING_SEED) for obs in observations]
        public = [self._public(obs) for obs in observations]
        if self.reseeds and any(seed is not None for seed in seeds):
            chunks = []
            for obs, seed in zip(public, seeds, strict=True):
                if seed is not None:
                    self.inner.reset(seed=int(seed))
                chunks.append(self.inner.predict_action_chunk(obs))
            return [np.asarray(c, dtype=np.float32) for c in chunks]
        batched = getattr(self.inner, "predict_action_chunks", None)
        if callable(batched):
            chunks = batched(public)
        else:
            chunks = [self.inner.predict_action_chunk(o) for o in public]
        return [np.asarray(c, dtype=np.float32) for c in chunks]

    def _public(self, observation: dict[str, Any]) -> dict[str, Any]:
        observation = {k: v for k, v in observation.items() if k != SAMPLING_SEED}
        if self.adapter is not None:
            return self.adapter.from_protocol(observation)
        # a learned policy sees no sim state
        return {k: v for k, v in observation.items() if k != "privileged"}

    def reset(self) -> None:
        self.inner.reset()


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def checkpoint_hash(path: Path) -> str:
    """sha256 of a checkpoint file, or of its files' (name, sha256) list for a directory."""
    if path.is_file():
        return file_sha256(path)
    digest = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(f"{f.relative_to(path)}:{file_sha256(f)}\n".encode())
    return digest.hexdigest()


def load_checkpoint(path_text: str) -> Any:
    """Load a GWM-VLA policy from a checkpoint through `model.gwm_vla.load_policy(path)`."""
    path = Path(path_text)
    if not path.exists():
        raise PolicyLoadError(f"--policy checkpoint:{path_text}: no such file or directory")
    from model.gwm_vla import load_policy  # torch-heavy: imported only for checkpoint policies

    try:
        return load_policy(path)
    except Exception as e:  # the model package raises its own types for bad files; name the checkpoint
        raise PolicyLoadError(
            f"--policy checkpoint:{path_text}: failed to load ({type(e).__name__}: {e})"
        ) from e


def load_python_factory(spec: str) -> Callable[[], Any]:
    """`python:package.module:attr` -> a zero-argument factory of policy objects (for custom/test policies)."""
    module_name, sep, attr = spec.partition(":")
    if not sep:
        raise PolicyLoadError(f"--policy python:{spec}: expected python:MODULE:ATTR")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as e:
        raise PolicyLoadError(f"--policy python:{spec}: {type(e).__name__}: {e}") from e
    if not callable(factory):
        raise PolicyLoadError(f"--policy python:{spec}: {attr} is not callable")
    return factory


@dataclass
class PolicySpec:
    """A parsed --policy value: a factory of per-slot policies plus what goes in the report header."""

    name: str
    factory: Callable[[int], Policy]  # slot index -> policy
    checkpoint_sha256: str | None = None
    observation: dict[str, Any] | None = None  # the observation layout it gets (ObsAdapter.describe)

    def __post_init__(self) -> None:
        if self.observation is None:
            self.observation = dict(PROTOCOL_OBSERVATION)


def make_policy_factory(spec: str, seed: int = 7) -> PolicySpec:
    if spec == "noop":
        return PolicySpec(spec, lambda slot: NoopPolicy())
    if spec == "random":
        return PolicySpec(spec, lambda slot: RandomPolicy(seed=seed * 1000 + slot))
    if spec == "scripted":
        return PolicySpec(spec, lambda slot: ScriptedPickPlace())
    if spec.startswith("checkpoint:"):
        path = spec.split(":", 1)[1]
        try:
            adapter = load_obs_adapter(Path(path))  # before the model: a bad spec fails fast
        except ObservationError as e:
            raise PolicyLoadError(f"--policy {spec}: {e}") from e
        inner = load_checkpoint(path)
        shared = CheckpointPolicy(inner, spec, adapter)
        # one model for all slots: slots share it, so its reset() is called per episode by each slot
        observation = adapter.describe() if adapter is not None else None
        return PolicySpec(spec, lambda slot: shared, checkpoint_hash(Path(path)), observation)
    if spec.startswith("python:"):
        factory = load_python_factory(spec.split(":", 1)[1])
        return PolicySpec(spec, lambda slot: CheckpointPolicy(factory(), spec))
    raise PolicyLoadError(
        f"--policy {spec!r}: choose checkpoint:PATH, scripted, noop, random or python:MODULE:ATTR"
    )


def validate_chunk(chunk: Any) -> tuple[np.ndarray | None, str | None]:
    """(chunk float32 [T, 7], None) or (None, reason) for a wrong shape / non-finite output."""
    try:
        arr = np.asarray(chunk, dtype=np.float32)
    except (TypeError, ValueError) as e:
        return None, f"policy output is not numeric ({e})"
    if arr.ndim == 1 and arr.shape[0] == ACTION_DIM:
        arr = arr[None]  # a single action -> chunk of 1
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != ACTION_DIM:
        return None, f"policy output shape {tuple(arr.shape)}, expected [T, {ACTION_DIM}]"
    if not np.all(np.isfinite(arr)):
        return None, "policy output contains NaN or inf"
    return arr, None
