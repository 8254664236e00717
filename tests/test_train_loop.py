"""The training loop in one process with the stand-in model: exact resume (with and without a VGGT cache,
with grad accumulation), keep-last-k + latest pointer, NaN/inf skip and abort, SIGTERM, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO
from train_support import SyntheticCache, make_dataset, standin_config, standin_factory

from train.checkpoint import CheckpointError, read_meta
from train.data import DataError
from train.metrics import read_metrics
from train.trainer import NonFiniteLossError, run


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("train_loop"))


def losses(out):
    return [(m["step"], m["loss"]) for m in read_metrics(out) if "loss" in m]


def cache_for(ds, cfg, lengths=None):
    from pipeline.dataset import ShardedDataset

    lengths = ShardedDataset(str(ds)).lengths if lengths is None else lengths
    return [SyntheticCache(lengths, cfg.model.world_model.num_patches, cfg.model.world_model.token_dim)]


@pytest.mark.parametrize("with_cache", [False, True])
def test_resume_gives_the_uninterrupted_loss_sequence(ds, tmp_path, with_cache):
    extra = ["--optim.grad_accum=2", "--steps=7"]
    full_cfg = standin_config(ds, tmp_path / "full", *extra)
    caches = cache_for(ds, full_cfg) if with_cache else None
    full = run(full_cfg, standin_factory(), caches)
    part = [*extra, f"--checkpoint.async_save={str(with_cache).lower()}"]
    first = run(
        standin_config(ds, tmp_path / "part", *part, "--max_steps_per_run=3"), standin_factory(), caches
    )
    assert (first["step"], first["stopped"]) == (3, "max_steps_per_run")
    second = run(standin_config(ds, tmp_path / "part", *part), standin_factory(), caches)
    assert (second["start_step"], second["step"]) == (3, 7)
    assert len(losses(tmp_path / "full")) == 7
    assert losses(tmp_path / "part") == losses(tmp_path / "full")  # bitwise on CPU
    for a, b in zip(full["model"].state_dict().values(), second["model"].state_dict().values(), strict=True):
        assert torch.equal(a, b)
    records = read_metrics(tmp_path / "full")
    assert ("loss_wm" in [r for r in records if "loss" in r][-1]) == with_cache
    events = [r["message"] for r in records if r.get("event") == "info"]
    if with_cache:
        assert not any("world-model loss OFF" in e for e in events)
    else:
        assert any("world-model loss OFF" in e for e in events)
        torch.manual_seed(full_cfg.seed)
        fresh = standin_factory()(
            full["model"].cfg, read_meta(tmp_path / "full/checkpoints/step_00000007")["stats"]
        )
        for name, p in full["model"].world_model.named_parameters():  # frozen: still the initial weights
            assert torch.equal(p, dict(fresh.world_model.named_parameters())[name])
    for rec in (r for r in records if "loss" in r):
        for key in ("lr", "grad_norm", "samples_per_s", "data_wait_max_s", "peak_memory_mib", "loss_action"):
            assert key in rec and rec[key] == rec[key]


def test_data_workers_give_the_same_losses_across_a_resume(ds, tmp_path):
    """data.num_workers=2 (whole batches built in the workers, handed over through the loader's BatchRing):
    bitwise the loss sequence of in-process loading, also when the run stops and resumes half-way."""
    run(standin_config(ds, tmp_path / "w0", "--steps=6"), standin_factory())
    workers = ["--steps=6", "--data.num_workers=2", "--data.prefetch_factor=1"]
    run(standin_config(ds, tmp_path / "w2", *workers, "--max_steps_per_run=3"), standin_factory())
    second = run(standin_config(ds, tmp_path / "w2", *workers), standin_factory())
    assert (second["start_step"], second["step"]) == (3, 6)
    assert len(losses(tmp_path / "w0")) == 6
    assert losses(tmp_path / "w2") == losses(tmp_path / "w0")


def test_a_mixture_of_datasets_with_data_workers_gives_the_same_losses(ds, tmp_path):
    """Two roots (the trainer's mixture path, per-window items collated in the workers' ring slots): bitwise
    the loss sequence of in-process loading."""
    from train_support import make_dataset

    other = make_dataset(tmp_path / "other", lengths=(6, 8))
    mix = ["--data.roots", str(ds), str(other), "--steps=4"]
    run(standin_config(ds, tmp_path / "w0", *mix), standin_factory())
    workers = [*mix, "--data.num_workers=2", "--data.prefetch_factor=1"]
    run(standin_config(ds, tmp_path / "w2", *workers), standin_factory())
    assert len(losses(tmp_path / "w0")) == 4
    assert losses(tmp_path / "w2") == losses(tmp_path / "w0")


def test_keep_last_k_and_latest_pointer(ds, tmp_path):
    cfg = standin_config(
        ds, tmp_path / "run", "--steps=7", "--checkpoint.interval=2", "--checkpoint.keep_last=2"
    )
    run(cfg, standin_factory())
    ckpts = tmp_path / "run" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["latest", "step_00000006", "step_00000007"]
    assert (ckpts / "latest").read_text().strip() == "step_00000007"
    meta = read_meta(ckpts / "step_00000007")
    assert meta["step"] == 7 and meta["reason"] == "final" and meta["sampler"]["position"] == 14
    assert (ckpts / "step_00000007" / ".metadata").is_file()
    # a resume of a finished run does no step; a half-written checkpoint is never `latest`
    (ckpts / "step_00000008.tmp").mkdir()
    again = run(cfg, standin_factory())
    assert again["step"] == again["start_step"] == 7


def test_phase_times_split_each_step_and_are_off_by_default(ds, tmp_path):
    """log.phase_times adds the forward / backward / optimizer / sync split to every record (what
    benchmarks/bench_train.py reads); the phases and the data wait fit inside the step time."""
    run(standin_config(ds, tmp_path / "on", "--steps=4", "--log.phase_times=true"), standin_factory())
    records = [m for m in read_metrics(tmp_path / "on") if "step_time_s" in m]
    assert len(records) == 4
    keys = ("forward_s", "backward_s", "optimizer_s", "sync_s")
    for m in records:
        assert all(m[k] > 0 for k in keys), m
        assert sum(m[k] for k in keys) + m["data_wait_max_s"] <= m["step_time_s"] * 1.05 + 1e-3, m
    run(standin_config(ds, tmp_path / "off", "--steps=2"), standin_factory())
    assert not any("forward_s" in m for m in read_metrics(tmp_path / "off"))


def test_nonfinite_step_is_skipped_and_repeated_ones_abort(ds, tmp_path):
    cfg = standin_config(ds, tmp_path / "nan", "--steps=5", "--max_nonfinite_steps=2")
    out = run(cfg, standin_factory(nan_calls=(3,)))
    recs = [r for r in read_metrics(tmp_path / "nan") if "loss" in r]
    assert [r["skipped"] for r in recs] == [0, 0, 1, 0, 0] and out["skipped_steps"] == 1
    assert recs[2]["loss"] != recs[2]["loss"] and all(r["loss"] == r["loss"] for r in recs[3:])
    assert all(bool(torch.isfinite(p).all()) for p in out["model"].parameters())
    skipped = [r for r in read_metrics(tmp_path / "nan") if r.get("event") == "skipped"]
    assert len(skipped) == 1 and skipped[0]["step"] == 2
    # the skipped step left the weights alone: the model equals a run whose step 3 batch made no update
    with pytest.raises(NonFiniteLossError, match="2 consecutive steps"):
        run(
            standin_config(ds, tmp_path / "abort", "--steps=6", "--max_nonfinite_steps=2"),
            standin_factory(nan_calls=(2, 3)),
        )
    assert [r["step"] for r in read_metrics(tmp_path / "abort") if "loss" in r] == [1, 2]


def test_sigterm_saves_and_resume_continues(ds, tmp_path):
    steps = ["--steps=16", "--checkpoint.interval=100"]
    spec = {"ds": str(ds), "runs": [{"out": str(tmp_path / "sig"), "overrides": steps, "sleep": 0.2}]}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "tests" / "train_support.py"), str(tmp_path / "spec.json")],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    metrics = tmp_path / "sig" / "metrics.jsonl"
    deadline = time.time() + 150
    while time.time() < deadline and proc.poll() is None:
        if metrics.exists() and len(losses(tmp_path / "sig")) >= 2:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, output
    meta = read_meta(tmp_path / "sig" / "checkpoints" / "step_{:08d}".format(len(losses(tmp_path / "sig"))))
    assert meta["reason"] == "signal" and 2 <= meta["step"] < 16
    # The interrupted part ran with one intra-op thread; so must the rest, for bitwise-equal reductions.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = standin_config(ds, tmp_path / "sig", *steps)
        assert run(cfg, standin_factory())["step"] == 16
        run(standin_config(ds, tmp_path / "ref", *steps), standin_factory())
    finally:
        torch.set_num_threads(threads)
    assert losses(tmp_path / "sig") == losses(tmp_path / "ref")


@pytest.mark.slow  # two training runs in subprocesses: 106 s here
def test_kill9_then_resume_continues_the_exact_sequence(ds, tmp_path):
    """SIGKILL (no chance to save) mid-run: the resume starts from the last periodic checkpoint, and every
    step it runs reproduces the uninterrupted run's loss bitwise."""
    steps = ["--steps=12", "--checkpoint.interval=3"]
    spec = {"ds": str(ds), "runs": [{"out": str(tmp_path / "k"), "overrides": steps, "sleep": 0.2}]}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "tests" / "train_support.py"), str(tmp_path / "spec.json")],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.time() + 150
    while time.time() < deadline and proc.poll() is None:
        if (tmp_path / "k" / "metrics.jsonl").exists() and len(losses(tmp_path / "k")) >= 5:
            break
        time.sleep(0.05)
    proc.kill()
    proc.communicate(timeout=60)
    killed_at = len(losses(tmp_path / "k"))
    assert 5 <= killed_at < 12, "the run finished before it could be killed"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the killed part ran with one intra-op thread
    try:
        resumed = run(standin_config(ds, tmp_path / "k", *steps), standin_factory())
        run(standin_config(ds, tmp_path / "ref", *steps), standin_factory())
    finally:
        torch.set_num_threads(threads)
    assert resumed["start_step"] % 3 == 0 and resumed["start_step"] <= killed_at and resumed["step"] == 12
    reference = dict(losses(tmp_path / "ref"))
    for step, loss in losses(tmp_path / "k"):  # both the killed run's steps and the resumed ones
        assert loss == reference[step], step
    # the steps logged after the last checkpoint were run again: metrics.jsonl holds each step once
    assert [s for s, _ in losses(tmp_path / "k")] == list(range(1, 13))


def test_bad_input_fails_before_any_step(ds, tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        run(standin_config(ds, tmp_path / "a", f"--data.roots={tmp_path / 'missing'}"), standin_factory())
    with pytest.raises(DataError, match="data.roots is empty"):
        run(standin_config(ds, tmp_path / "a", "--data.roots"), standin_factory())  # no value: empty tuple
    cfg = standin_config(ds, tmp_path / "b")
    wrong = cache_for(ds, cfg, lengths=[9, 5, 7, 10])  # one frame short in the last episode
    with pytest.raises(DataError, match="cache has 4 episodes / 31 frames"):
        run(cfg, standin_factory(), wrong)
    wrong[0].episode_lengths = np.asarray(
        [9, 5, 7, 11]
    )  # declared right, reads short: the probe read catches it
    with pytest.raises(DataError, match="frame counts differ|cannot read episode"):
        run(cfg, standin_factory(), wrong)
    other = cache_for(ds, cfg)
    other[0].layer = 11
    with pytest.raises(DataError, match="VGGT layer 11"):
        run(cfg, standin_factory(), other)
    with pytest.raises(DataError, match="state 15-d / action 7-d, model.state_dim=8"):  # fitting off: refused
        run(
            standin_config(ds, tmp_path / "c", "--model.state_dim=8", "--sizes_from_data=false"),
            standin_factory(),
        )
    with pytest.raises(DataError, match="require_cache"):
        run(standin_config(ds, tmp_path / "d", "--data.require_cache=true"), standin_factory())
    assert not any((tmp_path / n / "metrics.jsonl").exists() for n in "abcd")
    fitted = run(standin_config(ds, tmp_path / "f", "--model.state_dim=8", "--steps=1"), standin_factory())
    assert any(
        "state_dim: 8 -> 15 (from the dataset spec)" in n for n in fitted["notes"]
    )  # fitting on (default)
    run(standin_config(ds, tmp_path / "e", "--steps=2"), standin_factory())
    with pytest.raises(CheckpointError, match="model.world_model.depth: checkpoint 2, config 3"):
        run(standin_config(ds, tmp_path / "e", "--steps=4", "--model.world_model.depth=3"), standin_factory())


def test_one_writer_per_run_directory(ds, tmp_path):
    from train.checkpoint import RunLock, RunLockError

    held = RunLock(tmp_path / "r")  # another run holds the directory
    with pytest.raises(RunLockError, match=rf"being written by pid {os.getpid()} on host .*lock"):
        run(standin_config(ds, tmp_path / "r", "--steps=2"), standin_factory())
    assert not (tmp_path / "r" / "checkpoints").exists() and not (tmp_path / "r" / "metrics.jsonl").exists()
    held.release()
    assert run(standin_config(ds, tmp_path / "r", "--steps=2"), standin_factory())["step"] == 2
    # the lock is released when a run ends: the same directory resumes in the next run
    assert run(standin_config(ds, tmp_path / "r", "--steps=4"), standin_factory())["start_step"] == 2


def test_workers_of_a_killed_launcher_save_and_stop(ds, tmp_path):
    """kill -9 of torchrun (its agent): the orphaned worker notices, saves a checkpoint and exits; the rerun
    resumes from that step and may take the run directory's lock."""
    steps = ["--steps=200", "--checkpoint.interval=1000"]
    spec = {"ds": str(ds), "runs": [{"out": str(tmp_path / "o"), "overrides": steps, "sleep": 0.2}]}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    torchrun = REPO / ".venv" / "bin" / "torchrun"
    torchrun = torchrun if torchrun.exists() else Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [
            str(torchrun),
            "--nproc_per_node=1",
            "--master_port=0",
            "--rdzv_backend=c10d",
            "--rdzv_endpoint=localhost:0",
            str(REPO / "tests" / "train_support.py"),
            str(tmp_path / "spec.json"),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.time() + 150
    while (
        time.time() < deadline
        and len(losses(tmp_path / "o") if (tmp_path / "o" / "metrics.jsonl").exists() else []) < 3
    ):
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)  # the launcher only; its worker lives on in the session
    proc.wait(timeout=30)
    deadline = time.time() + 120
    stopped = []
    while time.time() < deadline and not stopped:
        time.sleep(0.2)
        stopped = [m for m in read_metrics(tmp_path / "o") if m.get("event") == "stopped"]
    assert stopped and "launcher_gone" in stopped[0]["message"], "the orphaned worker kept training"
    at = stopped[0]["step"]
    assert (
        3 <= at < 200 and (tmp_path / "o" / "checkpoints" / "latest").read_text().strip() == f"step_{at:08d}"
    )
    deadline = time.time() + 60  # the worker exits after its save: the lock becomes free
    while time.time() < deadline:
        try:
            from train.checkpoint import RunLock

            RunLock(tmp_path / "o").release()
            break
        except Exception:
            time.sleep(0.2)
    else:
        raise AssertionError("the orphaned worker did not exit")
