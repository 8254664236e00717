"""One evaluation episode under the standard protocol: reset, init state, perturb, settle, step.

Protocol (REFERENCE.md §4): `env.seed(7)` at build; per trial `reset()` then `set_init_state(init[trial])`;
`settle_steps` steps with `[0,0,0,0,0,0,-1]` (not counted); then up to `max_steps` policy steps; success is
the env's `done`. Images are rendered at `resolution` and rotated 180° before the policy sees them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_eval.libero_env import (
    ACTION_DIM,
    AGENTVIEW,
    IMAGE_KEYS,
    SETTLE_ACTION,
    EnvConfig,
    load_init_states,
    make_env,
    task_info,
    to_policy_obs,
)
from sim_eval.perturbations import Condition, EpisodePerturber


@dataclass
class EpisodeTrace:
    """What an episode leaves behind besides its outcome (for --record and --video)."""

    states: list[np.ndarray] = field(default_factory=list)  # flattened MuJoCo state before each action
    actions: list[np.ndarray] = field(
        default_factory=list
    )  # [7] every executed action, settle steps included
    frames: list[np.ndarray] = field(default_factory=list)  # policy agentview images [H, W, 3]
    model_xml: str = ""  # the MuJoCo model XML of the episode (raw demos' `model_file`)


class LiberoEpisode:
    """An env for one task, reused across its trials."""

    def __init__(self, cfg: EnvConfig, record: bool = False):
        self.cfg = cfg
        self.info = task_info(cfg.suite, cfg.task_id)
        self.init_states = load_init_states(cfg.suite, cfg.task_id)  # [N, S]
        self.env = make_env(cfg)
        self.record = record
        self.instruction = self.info.language
        self.goal: list[list[str]] = []
        self.perturber: EpisodePerturber | None = None
        self.trace = EpisodeTrace()
        self.keep_frames = False
        self.steps = 0
        self.env_seconds = 0.0
        self.last_raw: dict[str, np.ndarray] = {}

    def reset(self, trial: int, condition: Condition, keep_frames: bool = False) -> dict[str, Any]:
        """Start trial `trial` (init state `trial % N`) under `condition`; returns the first policy obs."""
        n_init = len(self.init_states)
        self.perturber = EpisodePerturber(condition, self.cfg.seed, self.cfg.task_id, trial)
        self.trace = EpisodeTrace()
        self.keep_frames = keep_frames
        self.steps = 0
        self.env_seconds = 0.0
        self.env.reset()
        self.env.set_init_state(self.init_states[trial % n_init])
        inner = self.env.env  # the robosuite env
        if self.record:
            self.trace.model_xml = inner.sim.model.get_xml()
        self.perturber.apply_sim(inner, AGENTVIEW)
        inner.sim.forward()  # derived quantities (camera/light poses) must reflect the edited model before rendering
        inner._update_observables(force=True)
        self.goal = [list(g) for g in inner.parsed_problem["goal_state"]]
        self.instruction = self.perturber.apply_language(self.info.language)
        raw = None
        for _ in range(self.cfg.settle_steps):
            raw, _, _, _ = self._step_raw(np.asarray(SETTLE_ACTION))
        if raw is None:
            raw = inner._get_observations(force_update=True)
        return self._policy_obs(raw)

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
        obs = to_policy_obs(raw, self.instruction, self.goal)
        assert self.perturber is not None
        for key in IMAGE_KEYS.values():
            if key in obs:
                obs[key] = self.perturber.apply_image(obs[key], self.steps)
        if self.keep_frames and IMAGE_KEYS[AGENTVIEW] in obs:
            self.trace.frames.append(obs[IMAGE_KEYS[AGENTVIEW]])
        return obs

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], bool]:
        """One policy step; returns (policy obs, done)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite with shape ({ACTION_DIM},), got {action.shape}")
        raw, _, done, _ = self._step_raw(action)
        self.steps += 1
        if done and self.record:
            # raw demos pair states[k] with actions[k]; close the demo with the successful state and a hold
            # action (no motion, same gripper) so that its last state satisfies the goal, as LIBERO's demos do
            self.trace.states.append(self.env.get_sim_state().copy())
            self.trace.actions.append(np.array([0, 0, 0, 0, 0, 0, action[-1]], dtype=np.float64))
        return self._policy_obs(raw), bool(done)

    @property
    def out_of_steps(self) -> bool:
        return self.steps >= self.cfg.steps

    def close(self) -> None:
        self.env.close()
