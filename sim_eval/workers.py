"""Env worker processes with policy inference batched in the main process.

Each worker owns one LIBERO env (rebuilt when the task changes) and runs whole episodes; whenever it needs
actions it sends the policy observation to the main process and waits for a chunk. The main process
collects the observations of every waiting worker, runs the policies for all of them in one pass, and
sends each worker its chunk, which the worker executes open-loop for `replan_steps` steps.

Batching: workers whose slots share one policy object (a `checkpoint:` model) form a group. When that
object has `predict_action_chunks(list[obs]) -> list[float32 [T, 7]]`, the group's waiting observations go
to it in ONE call per round; the round waits up to `batch_wait_s` for busy workers of the group that have
not sent their observation yet (they run in step with each other after the first rounds). Per-slot policies
(scripted, noop, random: one object per env, they keep per-episode state) form groups of one.

Messages: main -> worker `("episode", job)`, `("chunk", array [K, 7])`, `("abort", reason)`, `("stop",)`;
worker -> main `("ready",)`, `("obs", obs)`, `("done", result, trace)`, `("error", text)`.
A worker that dies (EOF on its pipe, or no message within `stall_timeout_s`) is replaced and its episode
retried once; a second failure is reported as a failed episode with the reason.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback
import zlib
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import numpy as np

from sim_eval.libero_env import EnvConfig, setup_libero
from sim_eval.perturbations import Condition
from sim_eval.policies import SAMPLING_SEED, Policy, validate_chunk


@dataclass(frozen=True)
class EpisodeJob:
    """One (task, trial, condition) episode."""

    suite: str
    task_id: int
    trial: int
    condition: Condition
    keep_frames: bool = False  # return the agentview frames (for a video)
    record: bool = False  # return states/actions (for --record)
    sampled_seed: int | None = None  # reset with this np.random seed and keep LIBERO's sampled placement
    collect: bool = False  # return every policy step's observation and action (sim_eval/collect.py)
    action_noise: float = 0.0  # std of gaussian noise on the executed xyz action (collection; DART-style)
    instruction_task: int | None = (
        None  # tell the policy this task's instruction instead (run.py --instruction-shift)
    )

    @property
    def key(self) -> tuple[str, int, int, str]:
        return (self.suite, self.task_id, self.trial, self.condition.label)


@dataclass(frozen=True)
class WorkerSettings:
    """What every worker needs to build envs and run episodes."""

    resolution: int
    render: bool
    seed: int
    settle_steps: int
    max_steps: int | None
    replan_steps: int
    config_dir: str | None = None
    render_quality: str = "standard"  # libero_env.RENDER_QUALITIES
    robot_init_noise: float = 0.0  # rad, sampled initial states only (EnvConfig.robot_init_noise)
    stall_timeout_s: float = 600.0  # a worker silent this long is considered hung and replaced
    batch_wait_s: float = 0.1  # wait this long for the rest of a shared policy's workers before inferring


def _worker_main(conn: Connection, settings: WorkerSettings) -> None:
    """Worker loop (child process)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    setup_libero(Path(settings.config_dir) if settings.config_dir else None, render=settings.render)
    from sim_eval.episode import LiberoEpisode

    episode: LiberoEpisode | None = None
    conn.send(("ready",))
    while True:
        msg = conn.recv()
        if msg[0] == "stop":
            break
        job: EpisodeJob = msg[1]
        try:
            cfg = EnvConfig(
                job.suite,
                job.task_id,
                settings.resolution,
                settings.render,
                seed=settings.seed,
                settle_steps=settings.settle_steps,
                max_steps=settings.max_steps,
                render_quality=settings.render_quality,
                robot_init_noise=settings.robot_init_noise,
            )
            if (
                episode is None
                or episode.cfg != cfg
                or episode.record != job.record
                or episode.collect != job.collect
            ):
                if episode is not None:
                    episode.close()
                episode = LiberoEpisode(cfg, record=job.record, collect=job.collect)
            result, trace = _run_episode(conn, episode, job, settings.replan_steps)
            conn.send(("done", result, trace))
        except Exception:  # noqa: BLE001 - any episode failure is reported to the main process
            conn.send(("error", traceback.format_exc()))
    if episode is not None:
        episode.close()


def sampling_seed(seed: int, job: EpisodeJob, query: int) -> int:
    """Seed of a stochastic policy's noise for query `query` of `job` (sent as obs["sampling_seed"]; see
    policies.CheckpointPolicy): a function of the eval seed and the episode's identity only."""
    base = job.sampled_seed if job.sampled_seed is not None else job.trial
    episode = zlib.crc32(f"{job.suite}/{job.task_id}/{job.condition.label}".encode())
    return int(np.random.SeedSequence([seed, base, episode, query]).generate_state(1)[0])


def _run_episode(conn: Connection, episode, job: EpisodeJob, replan_steps: int):
    start = time.perf_counter()
    obs = episode.reset(
        job.trial,
        job.condition,
        keep_frames=job.keep_frames,
        sampled_seed=job.sampled_seed,
        instruction_task=job.instruction_task,
    )
    done, reason, queries = False, None, 0
    # noise on the executed translation (never on the policy's own action, which is recorded beside it): its
    # own stream per episode, so the kept set depends on the seeds only
    noise_rng = np.random.default_rng(job.sampled_seed if job.sampled_seed is not None else job.trial)
    while not done and not episode.out_of_steps:
        conn.send(("obs", {**obs, SAMPLING_SEED: sampling_seed(episode.cfg.seed, job, queries)}))
        queries += 1
        msg = conn.recv()
        if msg[0] == "abort":
            reason = msg[1]
            break
        for action in msg[1][:replan_steps]:
            if job.action_noise > 0:
                executed = np.array(action, dtype=np.float64)
                executed[:3] = np.clip(executed[:3] + noise_rng.normal(0.0, job.action_noise, 3), -1.0, 1.0)
                obs, done = episode.step(executed, chosen=action)
            else:
                obs, done = episode.step(action)
            if done or episode.out_of_steps:
                break
    result = {
        "suite": job.suite,
        "task_id": job.task_id,
        "task": episode.info.name,
        "trial": job.trial,
        "init_state": job.trial % len(episode.init_states) if job.sampled_seed is None else "sampled",
        "reset_seed": episode.seed_used,
        "condition": job.condition.label,
        "dimension": job.condition.dimension,
        "instruction": episode.instruction,
        "instruction_task": job.task_id if job.instruction_task is None else job.instruction_task,
        "success": bool(done),
        "steps": episode.steps,
        "policy_queries": queries,
        "error": reason,
        "env_seconds": round(episode.env_seconds, 4),
        "episode_seconds": round(time.perf_counter() - start, 4),
        "perturbation": episode.perturber.applied if episode.perturber else {},
        "outcome": episode.outcome(bool(done), reason),
    }
    if job.sampled_seed is not None:  # how far the sampled placement is from every official init state
        result["official_init_min_distance"] = round(episode.official_init_distance(), 6)
    trace = episode.trace if (job.record or job.keep_frames or job.collect) else None
    return result, trace


@dataclass
class _Slot:
    index: int
    process: Any
    conn: Connection
    job: EpisodeJob | None = None
    last_message: float = field(default_factory=time.monotonic)
    waiting_obs: Any = None
    waiting_since: float = 0.0  # monotonic time its observation arrived


class WorkerPool:
    """N env workers; `run(jobs, on_result)` drives all episodes to completion."""

    def __init__(
        self,
        n_workers: int,
        settings: WorkerSettings,
        policy_factory: Callable[[int], Policy],
        start_method: str = "spawn",
    ):
        if n_workers < 1:
            raise ValueError(f"--workers must be >= 1, got {n_workers}")
        self.settings = settings
        self.ctx = mp.get_context(start_method)
        self.policies = [policy_factory(i) for i in range(n_workers)]
        self.slots = [self._spawn(i) for i in range(n_workers)]
        self.policy_seconds = 0.0
        self.restarts = 0
        self.idle = {s.index: False for s in self.slots}  # True once a worker said ready / finished a job

    def _spawn(self, index: int) -> _Slot:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(
            target=_worker_main, args=(child, self.settings), daemon=True, name=f"sim_eval-worker-{index}"
        )
        proc.start()
        child.close()
        return _Slot(index, proc, parent)

    def _replace(self, slot: _Slot) -> None:
        if slot.process.is_alive():
            slot.process.kill()
        slot.process.join(timeout=10)
        fresh = self._spawn(slot.index)
        slot.process, slot.conn, slot.job, slot.waiting_obs = fresh.process, fresh.conn, None, None
        slot.last_message = time.monotonic()
        self.restarts += 1

    def run(self, jobs: Iterable[EpisodeJob], on_result: Callable[[dict, Any], None]) -> None:
        queue: deque[EpisodeJob] = deque(jobs)
        retries: dict[tuple, int] = {}
        idle = self.idle  # kept across run() calls: a pool can run several job lists
        while queue or any(s.job is not None for s in self.slots):
            for slot in self.slots:
                if idle[slot.index] and slot.job is None and queue:
                    slot.job = queue.popleft()
                    idle[slot.index] = False
                    self.policies[slot.index].reset()
                    slot.conn.send(("episode", slot.job))
            ready = wait([s.conn for s in self.slots], timeout=self._wait_timeout())
            now = time.monotonic()
            for slot in self.slots:
                if slot.conn in ready:
                    try:
                        msg = slot.conn.recv()
                    except (EOFError, OSError):
                        self._on_crash(slot, queue, retries, on_result, "worker process died")
                        idle[slot.index] = False
                        continue
                    slot.last_message = now
                    idle[slot.index] = self._handle(slot, msg, on_result) or idle[slot.index]
                elif slot.job is not None and now - slot.last_message > self.settings.stall_timeout_s:
                    self._on_crash(
                        slot, queue, retries, on_result, f"worker silent for {self.settings.stall_timeout_s}s"
                    )
                elif not slot.process.is_alive() and slot.job is not None:
                    self._on_crash(slot, queue, retries, on_result, "worker process died")
            self._infer_batch()

    def _handle(self, slot: _Slot, msg: tuple, on_result) -> bool:
        """Process one worker message; True when the worker is now idle."""
        kind = msg[0]
        if kind == "ready":
            return True
        if kind == "obs":
            slot.waiting_obs = msg[1]
            slot.waiting_since = time.monotonic()
            return False
        job, slot.job = slot.job, None
        if kind == "done":
            on_result(msg[1], msg[2])
        else:  # "error": the episode raised inside the worker; report it, the worker carries on
            assert job is not None
            on_result(_failed_result(job, msg[1].strip().splitlines()[-1], msg[1]), None)
        return True

    def _on_crash(self, slot: _Slot, queue: deque, retries: dict, on_result, why: str) -> None:
        job = slot.job
        self._replace(slot)
        if job is None:
            return
        retries[job.key] = retries.get(job.key, 0) + 1
        if retries[job.key] <= 1:
            queue.appendleft(job)
        else:
            on_result(_failed_result(job, f"{why} twice (episode retried once)", None), None)

    def _groups(self) -> list[list[_Slot]]:
        """Slots grouped by the policy object they share (in slot order)."""
        groups: dict[int, list[_Slot]] = {}
        for slot in self.slots:
            groups.setdefault(id(self.policies[slot.index]), []).append(slot)
        return list(groups.values())

    def _group_due(self, group: list[_Slot], now: float) -> bool:
        """True when the group's waiting observations should be inferred now."""
        waiting = [s for s in group if s.waiting_obs is not None]
        if not waiting:
            return False
        busy = [s for s in group if s.job is not None]
        oldest = min(s.waiting_since for s in waiting)
        return len(waiting) >= len(busy) or now - oldest >= self.settings.batch_wait_s

    def _wait_timeout(self) -> float:
        """How long the main loop may block: until the earliest group's batch wait runs out."""
        timeout = 5.0
        now = time.monotonic()
        for group in self._groups():
            waiting = [s.waiting_since for s in group if s.waiting_obs is not None]
            if waiting:
                timeout = min(timeout, max(0.0, min(waiting) + self.settings.batch_wait_s - now))
        return timeout

    def _infer_batch(self) -> None:
        """One policy pass over every due group of waiting workers (one batched call per group)."""
        now = time.monotonic()
        start = time.perf_counter()
        for group in self._groups():
            if not self._group_due(group, now):
                continue
            waiting = [s for s in group if s.waiting_obs is not None]
            observations = [s.waiting_obs for s in waiting]
            for slot in waiting:
                slot.waiting_obs = None
            policy = self.policies[waiting[0].index]
            for slot, (chunk, reason) in zip(waiting, _predict(policy, observations), strict=True):
                slot.conn.send(("chunk", chunk) if chunk is not None else ("abort", reason))
        self.policy_seconds += time.perf_counter() - start

    def close(self) -> None:
        for slot in self.slots:
            try:
                slot.conn.send(("stop",))
            except (BrokenPipeError, OSError):
                pass
        for slot in self.slots:
            slot.process.join(timeout=20)
            if slot.process.is_alive():
                slot.process.kill()
                slot.process.join(timeout=5)


def _predict(policy: Policy, observations: list[Any]) -> list[tuple[Any, str | None]]:
    """(chunk float32 [T, 7], None) or (None, reason) per observation; batched when the policy can."""
    batched = getattr(policy, "predict_action_chunks", None)
    if not callable(batched):
        out = []
        for obs in observations:
            try:
                out.append(validate_chunk(policy.predict_action_chunk(obs)))
            except Exception as e:  # noqa: BLE001 - a policy bug fails this episode, not the run
                out.append((None, f"policy raised {type(e).__name__}: {e}"))
        return out
    try:
        chunks = list(batched(observations))
    except Exception as e:  # noqa: BLE001 - a policy bug fails these episodes, not the run
        return [(None, f"policy raised {type(e).__name__}: {e}")] * len(observations)
    if len(chunks) != len(observations):
        reason = f"predict_action_chunks returned {len(chunks)} chunks for {len(observations)} observations"
        return [(None, reason)] * len(observations)
    return [validate_chunk(c) for c in chunks]


def _failed_result(job: EpisodeJob, reason: str, detail: str | None) -> dict[str, Any]:
    return {
        "suite": job.suite,
        "task_id": job.task_id,
        "task": None,
        "trial": job.trial,
        "init_state": None,
        "condition": job.condition.label,
        "dimension": job.condition.dimension,
        "instruction": None,
        "instruction_task": job.task_id if job.instruction_task is None else job.instruction_task,
        "success": False,
        "steps": 0,
        "policy_queries": 0,
        "error": reason,
        "error_detail": detail,
        "env_seconds": 0.0,
        "episode_seconds": 0.0,
        "perturbation": {},
        "outcome": {"failure": "error"},
    }
