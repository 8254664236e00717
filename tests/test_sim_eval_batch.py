"""Policy inference batched across env workers: one predict_action_chunks call per round, chunks routed back.

Rendering is off and episodes are a few steps, so the cost is two worker start-ups.
"""

from __future__ import annotations

import numpy as np

from sim_eval.policies import CheckpointPolicy
from sim_eval.workers import _predict


class _SharedRecorder:
    """One policy object shared by every slot; records each batched call's size. The action's gripper value
    says which task's observation it answers (+1 for `close_task`, -1 otherwise), so misrouting shows."""

    def __init__(self, close_task: str):
        self.close_task = close_task
        self.batch_sizes: list[int] = []
        self.seeds: dict[str, list[int]] = {}

    def reset(self) -> None:
        pass

    def predict_action_chunk(self, obs):
        raise AssertionError("the pool must use predict_action_chunks when the policy has it")

    def predict_action_chunks(self, observations):
        self.batch_sizes.append(len(observations))
        out = []
        for obs in observations:
            self.seeds.setdefault(obs["task"], []).append(obs["sampling_seed"])
            gripper = 1.0 if obs["task"] == self.close_task else -1.0
            out.append(np.array([[0, 0, 0, 0, 0, 0, gripper]], dtype=np.float32))  # [1, 7]
        return out


def test_two_workers_one_batched_call_per_round():
    from sim_eval.libero_env import setup_libero, task_info
    from sim_eval.perturbations import Condition
    from sim_eval.workers import EpisodeJob, WorkerPool, WorkerSettings, sampling_seed

    setup_libero(render=False)
    close_task = task_info("libero_spatial", 0).language
    policy = _SharedRecorder(close_task)
    settings = WorkerSettings(
        resolution=32, render=False, seed=7, settle_steps=1, max_steps=4, replan_steps=1, batch_wait_s=20.0
    )
    pool = WorkerPool(2, settings, lambda slot: policy)
    jobs = [EpisodeJob("libero_spatial", t, 0, Condition(), record=True) for t in (0, 1)]
    results = []
    try:
        pool.run(jobs, lambda r, trace: results.append((r, trace)))
    finally:
        pool.close()
    assert sorted(r["task_id"] for r, _ in results) == [0, 1]
    assert all(r["error"] is None and r["steps"] == 4 for r, _ in results)
    queries = sum(r["policy_queries"] for r, _ in results)
    assert sum(policy.batch_sizes) == queries == 8
    # some rounds served both envs in one call
    assert 2 in policy.batch_sizes and len(policy.batch_sizes) < queries
    for r, trace in results:  # each env executed the chunks computed from its own observations
        grippers = np.array(trace.actions)[settings.settle_steps :, -1]  # after the settle step(s)
        np.testing.assert_array_equal(grippers, 1.0 if r["task_id"] == 0 else -1.0)
    # every query carried its episode's own sampling seed, in query order (a function of the job only)
    for job in jobs:
        task = task_info("libero_spatial", job.task_id).language
        assert policy.seeds[task] == [sampling_seed(7, job, q) for q in range(4)]
    assert len({s for seeds in policy.seeds.values() for s in seeds}) == 8


class _Single:
    def __init__(self):
        self.calls = 0

    def reset(self):
        pass

    def predict_action_chunk(self, obs):
        self.calls += 1
        return np.full((2, 7), obs["x"], dtype=np.float32)


class _Batched(_Single):
    def __init__(self):
        super().__init__()
        self.batches: list[list] = []

    def predict_action_chunks(self, observations):
        self.batches.append([o["x"] for o in observations])
        return [np.full((3, 7), o["x"], dtype=np.float32) for o in observations]


def test_checkpoint_adapter_batches_or_loops():
    obs = [{"x": 0.25, "privileged": {"secret": 1}}, {"x": -0.5, "privileged": {"secret": 2}}]
    looped = _Single()
    chunks = CheckpointPolicy(looped, "test").predict_action_chunks(obs)
    assert looped.calls == 2 and [c.shape for c in chunks] == [(2, 7), (2, 7)]
    assert [float(c[0, 0]) for c in chunks] == [0.25, -0.5]
    batched = _Batched()
    chunks = CheckpointPolicy(batched, "test").predict_action_chunks(obs)
    assert batched.calls == 0 and batched.batches == [[0.25, -0.5]] and chunks[1].shape == (3, 7)


def test_predict_reports_bad_batched_output():
    class WrongCount(_Batched):
        def predict_action_chunks(self, observations):
            return [np.zeros((1, 7), dtype=np.float32)]

    class OneNaN(_Batched):
        def predict_action_chunks(self, observations):
            return [np.zeros((1, 7), np.float32), np.full((1, 7), np.nan, np.float32)]

    obs = [{"x": 0.0}, {"x": 1.0}]
    out = _predict(WrongCount(), obs)
    assert [c for c, _ in out] == [None, None] and "1 chunks for 2 observations" in out[0][1]
    (ok, ok_reason), (bad, bad_reason) = _predict(OneNaN(), obs)
    assert ok.shape == (1, 7) and ok_reason is None and bad is None and "NaN" in bad_reason
    fallback = _predict(_Single(), obs)  # no batched call: one predict_action_chunk per observation
    assert [float(c[0, 0]) for c, _ in fallback] == [0.0, 1.0]


def test_checkpoint_policy_noise_follows_the_episode_not_the_serving_order():
    """A real (tiny) GWMVLA behind CheckpointPolicy: with sampling seeds, each observation's chunk is the same
    whether it is served alone, first or second in a round; without them the noise comes from the global RNG,
    so the same observation gets another chunk on every call (what made evaluations differ run to run)."""
    from test_model_gwm_vla import make_batch, make_model

    model = make_model().eval()
    batch = make_batch(batch=2, cache=False)

    def obs(i: int, seed: int | None) -> dict:
        o = {
            "observation.images.wrist": batch["observation.images.wrist"][i].numpy(),
            "observation.images.agentview": batch["observation.images.agentview"][i].numpy(),
            "observation.state": batch["observation.state"][i].numpy(),
            "task": batch["task"][i],
        }
        return o if seed is None else {**o, "sampling_seed": seed}

    policy = CheckpointPolicy(model, "test")
    assert policy.reseeds
    a, b = obs(0, 11), obs(1, 12)
    first, second = policy.predict_action_chunks([a, b])
    b_first, a_second = policy.predict_action_chunks([b, a])
    np.testing.assert_array_equal(first, a_second)
    np.testing.assert_array_equal(second, b_first)
    np.testing.assert_array_equal(policy.predict_action_chunk(b), second)
    assert not np.array_equal(policy.predict_action_chunk(obs(0, 13)), first)  # the seed is used
    unseeded = [policy.predict_action_chunk(obs(0, None)) for _ in range(2)]
    assert not np.array_equal(*unseeded)
