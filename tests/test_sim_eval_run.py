"""sim_eval/run.py end to end: scripted expert vs noop, --record raw demos + replay, resume, worker faults.

Rendering is off (privileged-state policies) so a 220-step episode costs a few seconds of physics.
"""

from __future__ import annotations

import json
import os
import re
import signal

import h5py
import numpy as np
import pytest

from sim_eval.run import main


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


@pytest.fixture(scope="module")
def scripted_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("scripted")
    summary = main(
        [
            "--policy",
            "scripted",
            "--suite",
            "libero_spatial",
            "--tasks",
            "0",
            "--trials",
            "1",
            "--no-render",
            "--out",
            str(root / "out"),
            "--record",
            str(root / "rec"),
        ]
    )
    return root, summary


def test_scripted_succeeds_noop_fails(scripted_run, tmp_path, capfd):
    root, summary = scripted_run
    capfd.readouterr()
    (rec,) = _lines(root / "out" / "results.jsonl")
    assert rec["success"] is True and 10 < rec["steps"] <= 220 and rec["error"] is None
    noop = main(
        [
            "--policy",
            "noop",
            "--suite",
            "libero_spatial",
            "--tasks",
            "0",
            "--trials",
            "1",
            "--no-render",
            "--out",
            str(tmp_path / "noop"),
        ]
    )
    (nrec,) = _lines(tmp_path / "noop" / "results.jsonl")
    assert nrec["success"] is False and nrec["steps"] == 220  # ran the full protocol length without success
    assert noop["successes"] == 0 and summary["successes"] == 1
    assert "using task orders" not in "".join(capfd.readouterr())  # LIBERO's repeated print is silenced


def test_record_reopens_and_replays(scripted_run):
    from sim_eval.libero_env import EnvConfig, make_env

    root, _ = scripted_run
    (path,) = (root / "rec" / "libero_spatial").glob("*.hdf5")
    with h5py.File(path, "r") as f:
        data = f["data"]
        env_info = json.loads(data.attrs["env_info"])
        assert env_info["env_name"] and env_info["controller_configs"]["type"] == "OSC_POSE"
        assert "language_instruction" in json.loads(data.attrs["problem_info"])
        assert data.attrs["bddl_file_name"].endswith(".bddl")
        demo = data["demo_1"]
        states, actions, model_xml = demo["states"][()], demo["actions"][()], demo.attrs["model_file"]
    assert states.shape[0] == actions.shape[0] and actions.shape[1] == 7
    np.testing.assert_array_equal(actions[:10], np.tile([0, 0, 0, 0, 0, 0, -1.0], (10, 1)))  # settle steps
    env = make_env(EnvConfig("libero_spatial", 0, render=False))
    try:
        env.reset()
        env.reset_from_xml_string(model_xml)
        env.env.sim.reset()
        nq = env.env.sim.model.nq
        env.set_state(states[0])
        env.env.sim.forward()
        assert not env.check_success()
        # states[k] is the state before actions[k]: stepping the recorded actions retraces the recorded states
        for k in range(30):
            env.step(actions[k])
            np.testing.assert_allclose(env.get_sim_state()[1 : 1 + nq], states[k + 1][1 : 1 + nq], atol=1e-3)
        env.set_state(states[-1])
        env.env.sim.forward()
        assert env.check_success()  # the demo ends in the goal state
    finally:
        env.close()


def test_resume_skips_finished_episodes(tmp_path):
    out = str(tmp_path / "out")
    base = [
        "--policy",
        "random",
        "--suite",
        "libero_spatial",
        "--tasks",
        "1",
        "--no-render",
        "--max-steps",
        "2",
        "--out",
        out,
    ]
    main(base + ["--trials", "2"])
    first = _lines(tmp_path / "out" / "results.jsonl")
    main(base + ["--trials", "3"])
    lines = _lines(tmp_path / "out" / "results.jsonl")
    assert [r["trial"] for r in lines] == [r["trial"] for r in first] + [2]
    assert lines[:2] == first
    log = _lines(tmp_path / "out" / "run_log.jsonl")
    assert [r["episodes"] for r in log] == [2, 1]
    with pytest.raises(SystemExit, match="other settings"):
        main(base[:-4] + ["--max-steps", "3", "--out", out, "--trials", "3"])


class _KillOncePolicy:
    """Noop that SIGKILLs its worker on the first query (crash recovery), or returns NaN (bad output)."""

    def __init__(self, pool_ref, mode):
        self.pool_ref, self.mode, self.calls = pool_ref, mode, 0

    def reset(self):
        pass

    def predict_action_chunk(self, obs):
        self.calls += 1
        if self.mode == "nan":
            return np.full((2, 7), np.nan, dtype=np.float32)
        if self.calls == 1:
            os.kill(self.pool_ref[0].slots[0].process.pid, signal.SIGKILL)
        return np.zeros((1, 7), dtype=np.float32)


@pytest.mark.parametrize("mode", ["crash", "nan"])
def test_worker_crash_and_bad_policy_output(mode):
    from sim_eval.libero_env import setup_libero
    from sim_eval.perturbations import Condition
    from sim_eval.workers import EpisodeJob, WorkerPool, WorkerSettings

    setup_libero(render=False)
    pool_ref: list = []
    settings = WorkerSettings(
        resolution=32, render=False, seed=7, settle_steps=2, max_steps=3, replan_steps=1
    )
    pool = WorkerPool(1, settings, lambda slot: _KillOncePolicy(pool_ref, mode))
    pool_ref.append(pool)
    results = []
    try:
        pool.run([EpisodeJob("libero_spatial", 0, 0, Condition())], lambda r, t: results.append(r))
    finally:
        pool.close()
    (res,) = results
    if mode == "crash":
        assert (
            pool.restarts == 1 and res["error"] is None and res["steps"] == 3
        )  # retried once, then completed
    else:
        assert res["success"] is False and "NaN" in res["error"] and res["steps"] == 0


def test_trials_option_and_render_of_a_collected_policy():
    import argparse

    from sim_eval.run import parse_trials, resolve_render

    assert parse_trials("3") == [0, 1, 2]
    assert parse_trials("30-32") == [30, 31, 32]
    assert parse_trials("5,1,5") == [1, 5]
    with pytest.raises(ValueError, match="--trials 'x'"):
        parse_trials("x")
    trained = {"render": {"resolution": 128, "quality": "fast"}}

    def args(**kw):
        base = {
            "resolution": None,
            "render_quality": None,
            "allow_render_mismatch": False,
            "no_render": False,
            "policy": "checkpoint:p",
        }
        return argparse.Namespace(**{**base, **kw})

    assert resolve_render(args(), trained) == (128, "fast")  # defaults follow the training data
    assert resolve_render(args(), {}) == (256, "standard")  # the protocol otherwise
    with pytest.raises(
        SystemExit,
        match=r"trained on renders at 128 px, quality 'fast'; this run renders at "
        r"256 px, quality 'fast'",
    ):
        resolve_render(args(resolution=256), trained)
    assert resolve_render(args(resolution=256, allow_render_mismatch=True), trained) == (256, "fast")


def test_help_shows_defaults_and_what_the_default_run_costs(capsys):
    from sim_eval.run import parse_args

    with pytest.raises(SystemExit) as e:
        parse_args(["--help"])
    assert e.value.code == 0
    out = " ".join(re.sub("[│╭╮╰╯─]", " ", capsys.readouterr().out).split())  # tyro's help boxes
    assert "(default: 50)" in out and "(default: 5)" in out and "(default: 7)" in out  # trials, replan, seed
    assert "500 episodes" in out and "(default: None)" not in out
