"""One evaluation episode under the standard protocol: reset, init state, perturb, settle, step.

Protocol (docs/design.md "LIBERO"): `env.seed(7)` at build; per trial `np.random.seed(reset_seed(7, trial))` (it
places the fixed fixtures), `reset()`, then `set_init_state(init[trial])`; `settle_steps` steps with
`[0,0,0,0,0,0,-1]` (not counted); then up to `max_steps` policy steps; success is the env's `done`. Images
are rendered at `resolution` and rotated 180° before the policy sees them.

Collection (sim_eval/collect.py) resets with a recorded seed and keeps the placement that LIBERO's own
samplers drew (no init-state file); with `collect=True` the trace holds, for every policy step, the
observation (raw renders, the MuJoCo cameras they were rendered from, and proprioception) beside the action
the environment received from it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_eval.failures import OutcomeTracker, final_facts, peers_of
from sim_eval.libero_env import (
    ACTION_DIM,
    AGENTVIEW,
    IMAGE_KEYS,
    SETTLE_ACTION,
    EnvConfig,
    apply_render_quality,
    load_init_states,
    make_env,
    reset_seed,
    scene_facts,
    task_info,
    to_policy_obs,
)
from sim_eval.perturbations import Condition, EpisodePerturber

# raw robosuite observation keys a collected step keeps (images as rendered: rows bottom-up)
COLLECT_KEYS = (
    "agentview_image",
    "robot0_eye_in_hand_image",
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "robot0_joint_pos",
)


@dataclass
class EpisodeTrace:
    """What an episode leaves behind besides its outcome (for --record, --video and collection)."""

    states: list[np.ndarray] = field(default_factory=list)  # flattened MuJoCo state before each action
    actions: list[np.ndarray] = field(
        default_factory=list
    )  # [7] every executed action, settle steps included
    frames: list[np.ndarray] = field(default_factory=list)  # policy agentview images [H, W, 3]
    model_xml: str = ""  # the MuJoCo model XML of the episode (raw demos' `model_file`)
    # collection: per policy step k, the raw observation actions[k] was chosen from (COLLECT_KEYS) and
    # the flattened MuJoCo state at that moment; settle steps are not part of it
    observations: list[dict[str, np.ndarray]] = field(default_factory=list)
    policy_actions: list[np.ndarray] = field(default_factory=list)  # [7] float64, as the env received them
    expert_actions: list[np.ndarray] = field(
        default_factory=list
    )  # [7] float64, the policy's own (noise-free)
    policy_states: list[np.ndarray] = field(default_factory=list)  # [S] float64
    init_state: np.ndarray | None = None  # flattened MuJoCo state right after the reset (before settling)


class LiberoEpisode:
    """An env for one task, reused across its trials."""

    def __init__(self, cfg: EnvConfig, record: bool = False, collect: bool = False):
        self.cfg = cfg
        self.info = task_info(cfg.suite, cfg.task_id)
        self.init_states = load_init_states(cfg.suite, cfg.task_id)  # [N, S]
        self.env = make_env(cfg)
        self.record = record
        self.collect = collect
        self.instruction = self.info.language
        self.goal: list[list[str]] = []
        self.scene: dict[str, Any] = {}  # libero_env.scene_facts of the current episode (privileged)
        self.tracker: OutcomeTracker | None = None  # failure analysis of the current episode
        self.perturber: EpisodePerturber | None = None
        self.trace = EpisodeTrace()
        self.keep_frames = False
        self.steps = 0
        self.env_seconds = 0.0
        self.last_raw: dict[str, np.ndarray] = {}
        self.seed_used = 0

    def reset(
        self,
        trial: int,
        condition: Condition,
        keep_frames: bool = False,
        sampled_seed: int | None = None,
        instruction_task: int | None = None,
    ) -> dict[str, Any]:
        """Start trial `trial` under `condition`; returns the first policy obs.

        Official init state `trial % N` by default; with `sampled_seed`, the placement LIBERO's samplers
        draw after `np.random.seed(sampled_seed)` (a new initial state, for collecting demonstrations).
        `instruction_task`: the policy is told that task's instruction (of the same suite) instead of this
        one's; the scene, the goal and success stay this task's.
        """
        n_init = len(self.init_states)
        self.perturber = EpisodePerturber(condition, self.cfg.seed, self.cfg.task_id, trial)
        self.trace = EpisodeTrace()
        self.keep_frames = keep_frames
        self.steps = 0
        self.env_seconds = 0.0
        self.seed_used = reset_seed(self.cfg.seed, trial) if sampled_seed is None else int(sampled_seed)
        np.random.seed(self.seed_used)
        self.env.reset()
        apply_render_quality(self.env, self.cfg.render_quality)
        inner = self.env.env  # the robosuite env
        if sampled_seed is None:
            self.env.set_init_state(self.init_states[trial % n_init])
        elif self.cfg.robot_init_noise > 0:  # LIBERO's reset leaves the arm exactly at its init qpos
            joints = inner.robots[0]._ref_joint_pos_indexes
            inner.sim.data.qpos[joints] += np.random.randn(len(joints)) * self.cfg.robot_init_noise
            inner.sim.forward()
        self.trace.init_state = self.env.get_sim_state().copy()
        if self.record or self.collect:
            self.trace.model_xml = inner.sim.model.get_xml()
        self.perturber.apply_sim(inner, AGENTVIEW)
        inner.sim.forward()  # derived quantities (camera/light poses) must reflect the edited model before rendering
        inner._update_observables(force=True)
        self.goal = [list(g) for g in inner.parsed_problem["goal_state"]]
        told = self.info if instruction_task is None else task_info(self.cfg.suite, instruction_task)
        self.instruction = self.perturber.apply_language(told.language)
        raw = None
        for _ in range(self.cfg.settle_steps):
            raw, _, _, _ = self._step_raw(np.asarray(SETTLE_ACTION))
        if raw is None:
            raw = inner._get_observations(force_update=True)
        # after the settle steps: the objects of an init state drop a few cm onto their supports first
        self.scene = scene_facts(inner)
        obs = self._policy_obs(raw)
        obj = self.goal[0][1] if self.goal and len(self.goal[0]) == 3 else ""
        self.tracker = OutcomeTracker.start(self.goal, peers_of(inner, obj), obs["privileged"])
        return obs

    def _step_raw(self, action: np.ndarray):
        if self.record:
            self.trace.states.append(self.env.get_sim_state().copy())
            self.trace.actions.append(np.asarray(action, dtype=np.float64).copy())
        start = time.perf_counter()
        out = self.env.step(action)
        self.env_seconds += time.perf_counter() - start
        return out

    def _policy_obs(self, raw: dict[str, np.ndarray]) -> dict[str, Any]:
        self.last_raw = raw  # the robosuite observation the policy obs was made from
        obs = to_policy_obs(raw, self.instruction, self.goal, self.scene)
        assert self.perturber is not None
        for key in IMAGE_KEYS.values():
            if key in obs:
                obs[key] = self.perturber.apply_image(obs[key], self.steps)
        if self.keep_frames and IMAGE_KEYS[AGENTVIEW] in obs:
            self.trace.frames.append(obs[IMAGE_KEYS[AGENTVIEW]])
        return obs

    def step(self, action: np.ndarray, chosen: np.ndarray | None = None) -> tuple[dict[str, Any], bool]:
        """One policy step; returns (policy obs, done). `chosen`: the policy's own action when `action` is a
        perturbed version of it (collection with action noise); recorded beside the executed one."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite with shape ({ACTION_DIM},), got {action.shape}")
        if self.collect:  # the observation this action was chosen from, and the action as the env gets it
            missing = [k for k in COLLECT_KEYS if k not in self.last_raw]
            if missing:
                raise KeyError(f"collection needs {missing} in the robosuite observation (cameras rendered?)")
            self.trace.observations.append(
                {**{k: np.array(self.last_raw[k]) for k in COLLECT_KEYS}, **self._camera_poses()}
            )
            self.trace.policy_states.append(self.env.get_sim_state().copy())
            self.trace.policy_actions.append(action.copy())
            self.trace.expert_actions.append(
                np.asarray(action if chosen is None else chosen, np.float64).copy()
            )
        raw, _, done, _ = self._step_raw(action)
        self.steps += 1
        if done and self.record:
            # raw demos pair states[k] with actions[k]; close the demo with the successful state and a hold
            # action (no motion, same gripper) so that its last state satisfies the goal, as LIBERO's demos do
            self.trace.states.append(self.env.get_sim_state().copy())
            self.trace.actions.append(np.array([0, 0, 0, 0, 0, 0, action[-1]], dtype=np.float64))
        obs = self._policy_obs(raw)
        if self.tracker is not None:
            self.tracker.update(obs["privileged"])
        return obs, bool(done)

    def outcome(self, success: bool, error: str | None) -> dict[str, Any]:
        """Failure analysis of the episode that just ended (sim_eval/failures.py)."""
        if self.tracker is None:
            return {"failure": None if success else ("error" if error else "unclassified")}
        held, on_target = final_facts(self.env.env, self.tracker)
        return self.tracker.outcome(success, error, held, on_target)

    def _camera_poses(self) -> dict[str, np.ndarray]:
        """`<camera>_cam_fovy` (degrees), `_cam_xpos` [3], `_cam_xmat` [9] of every rendered camera: the MuJoCo
        camera the current observation's images were rendered from (no forward pass since that render)."""
        model, data = self.env.env.sim.model, self.env.env.sim.data
        out = {}
        for camera in self.cfg.cameras:
            cam_id = model.camera_name2id(camera)
            out[f"{camera}_cam_fovy"] = np.array(model.cam_fovy[cam_id], dtype=np.float64)  # ()
            out[f"{camera}_cam_xpos"] = np.array(data.cam_xpos[cam_id], dtype=np.float64)  # [3]
            out[f"{camera}_cam_xmat"] = np.array(data.cam_xmat[cam_id], dtype=np.float64).reshape(9)  # [9]
        return out

    def official_init_distance(self) -> float:
        """Smallest, over the official init states, of the largest movable-object displacement (m) between it
        and the current episode's initial state: how new a sampled placement is."""
        inner = self.env.env
        rows = []
        for obj in inner.objects_dict.values():
            start, _ = inner.sim.model.get_joint_qpos_addr(obj.joints[-1])
            rows.append(1 + int(start) + np.arange(3))  # flattened state = [time, qpos, qvel]
        idx = np.stack(rows)  # [objects, 3]
        assert self.trace.init_state is not None
        delta = self.init_states[:, idx] - self.trace.init_state[idx][None]  # [N, objects, 3]
        return float(np.linalg.norm(delta, axis=-1).max(axis=1).min())

    @property
    def out_of_steps(self) -> bool:
        return self.steps >= self.cfg.steps

    def close(self) -> None:
        self.env.close()
