"""The Ray executor (pipeline.executors) on a real single-node Ray cluster, started once for this module
(ray.init(num_cpus=2); Ray has no local mode): ingest and cache-vggt through Ray write the same bytes as the
local executor; a worker killed mid-task is retried and the result is the same; bad input stops the run once
(and with --skip-bad is listed in the report); a driver killed mid-run resumes on rerun without redoing the
tasks that had finished."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import ray
from _droid_fixtures import droid_path, rlds_episode, write_rlds
from conftest import REPO
from test_ingest_resume import make_inputs, tree_bytes

from pipeline.executors import CRASH_HOOK, largest_first, run_tasks, task_bytes
from pipeline.sources.base import Task

RLDS_EPISODES = (3, 1, 2, 1)  # episodes per RLDS shard: shards (= ingest tasks) of different sizes
LIBERO_FILES = 6


@pytest.fixture(scope="module")
def cluster():
    """One Ray cluster for every test here (ray.init takes ~15 s on a 2-core machine); its GCS address."""
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def droid_src(tmp_path_factory) -> Path:
    """A DROID-layout RLDS directory: one TFRecord shard per entry of RLDS_EPISODES."""
    rng = np.random.default_rng(3)
    src = tmp_path_factory.mktemp("droid") / "droid" / "1.0.1"
    for k, n in enumerate(RLDS_EPISODES):
        eps = [
            rlds_episode(
                rng,
                4 + j,
                file_path=droid_path("ILIAD", "success", "2023-07-12", f"ts{k}_{j}"),
                seed=10 * k + j,
            )
            for j in range(n)
        ]
        write_rlds(src / f"droid-train.tfrecord-{k:05d}-of-{len(RLDS_EPISODES):05d}", eps)
    return src


@pytest.fixture(scope="module")
def droid_local(droid_src, tmp_path_factory) -> Path:
    """The reference: the same input through the local executor."""
    from pipeline.cli import main

    out = tmp_path_factory.mktemp("local") / "ds"
    assert main(["ingest", "droid", str(droid_src), "--out", str(out), "--no-progress"]) == 0
    return out


def test_submission_order_and_size_estimate(droid_src):
    assert largest_first([3, 7, 7, 1, 5]) == [1, 2, 4, 0, 3]  # largest first, plan order among equals
    files = sorted(droid_src.iterdir())
    assert task_bytes(Task("t", (str(files[0]),))) == os.path.getsize(files[0])
    assert task_bytes(Task("t", (str(droid_src),))) == sum(os.path.getsize(f) for f in files)


def _attempt(name: str, folder: str) -> str:
    """A task for run_tasks: records each attempt as a file; "crash" kills its worker on the first attempt,
    "bad" raises (bad input)."""
    n = len(list(Path(folder).glob(f"{name}.*")))
    Path(folder, f"{name}.{n}").touch()
    if name == "crash" and n == 0:
        os._exit(1)
    if name == "bad":
        raise ValueError(f"bad input in task {name}")
    return name


def test_run_tasks_retries_dead_workers_never_exceptions(cluster, tmp_path):
    # registered by value: the Ray workers do not import this test module
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    attempts = lambda name: len(list(tmp_path.glob(f"{name}.*")))  # noqa: E731
    done: list[tuple[int, str]] = []
    calls = [("small", str(tmp_path)), ("crash", str(tmp_path)), ("large", str(tmp_path))]
    run_tasks(_attempt, calls, [1, 2, 3], lambda i, r: done.append((i, r)), max_in_flight=1)
    assert done == [(2, "large"), (1, "crash"), (0, "small")]  # one at a time: largest first
    assert (attempts("small"), attempts("crash"), attempts("large")) == (1, 2, 1)  # the dead worker: retried
    with pytest.raises(ValueError, match="bad input in task bad"):  # the task's own exception, as itself
        run_tasks(_attempt, [("bad", str(tmp_path))], [1], lambda i, r: None)
    assert attempts("bad") == 1  # reported once, not retried


def test_ingest_on_ray_equals_local(cluster, droid_src, droid_local, tmp_path, run_cli, monkeypatch):
    # a SLURM batch shell's variables: the Ray driver is one driver and does not take a static share
    monkeypatch.setenv("SLURM_PROCID", "0")
    monkeypatch.setenv("SLURM_NTASKS", "4")
    out = tmp_path / "ray"
    assert run_cli("ingest", "droid", droid_src, "--out", out, "--executor", "ray", "--no-progress") == 0
    assert tree_bytes(out) == tree_bytes(droid_local)


def test_killed_worker_is_retried_with_the_same_bytes(
    cluster, droid_src, droid_local, tmp_path, run_cli, monkeypatch
):
    marker = tmp_path / "crashed"
    monkeypatch.setenv(CRASH_HOOK, str(marker))  # the first task to create it dies mid-task (os._exit)
    out = tmp_path / "ray"
    assert run_cli("ingest", "droid", droid_src, "--out", out, "--executor", "ray", "--no-progress") == 0
    assert marker.exists()  # a worker died: the hook fired
    assert tree_bytes(out) == tree_bytes(droid_local)  # its partial and stray files were replaced on retry


def test_bad_input_stops_once_and_skip_bad_lists_it(cluster, droid_src, tmp_path, run_cli, capsys):
    src = tmp_path / "src"
    shutil.copytree(droid_src, src)
    bad = sorted(src.iterdir())[1]
    data = bytearray(bad.read_bytes())
    data[40] ^= 0xFF  # inside record 0's payload: its data CRC fails
    bad.write_bytes(data)
    out = tmp_path / "ray"
    assert run_cli("ingest", "droid", src, "--out", out, "--executor", "ray", "--no-progress") == 2
    err = capsys.readouterr().err
    assert err.count(f"{bad.name}: episode record 0: key 'tfrecord.data_crc'") == 1, err  # reported once
    sidecars = sorted(p.name for p in (out / "shards").glob("*.task.json"))
    kept = [f"rlds-{f.name}.task.json" for f in sorted(src.iterdir()) if f != bad]
    assert sidecars == kept  # the other tasks completed: a rerun resumes from them
    assert not list((out / "shards").glob(f"*{bad.name}*")) and not (out / "dataset.json").exists()

    local, ray_out = tmp_path / "local-skip", tmp_path / "ray-skip"
    assert run_cli("ingest", "droid", src, "--out", local, "--skip-bad", "--no-progress") == 0
    argv = ("ingest", "droid", src, "--out", ray_out, "--skip-bad", "--executor", "ray", "--no-progress")
    assert run_cli(*argv) == 0
    assert tree_bytes(ray_out) == tree_bytes(local)
    report = (ray_out / "ingest_report.json").read_text()
    assert bad.name in report and "tfrecord.data_crc" in report


def test_cache_on_ray_equals_local_with_a_killed_actor(cluster, droid_local, tmp_path, run_cli, monkeypatch):
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    for d in (local, on_ray):
        shutil.copytree(droid_local, d)
    argv = ("--encoder", "embedded", "--resolution", "32", "--batch-timesteps", "2", "--no-progress")
    assert run_cli("cache-vggt", local, *argv) == 0
    marker = tmp_path / "crashed"
    monkeypatch.setenv(CRASH_HOOK, str(marker))  # the first actor call to create it kills its actor process
    assert run_cli("cache-vggt", on_ray, *argv, "--executor", "ray", "--ray-actors", "2") == 0
    assert marker.exists()
    caches = tree_bytes(on_ray / "caches")
    assert len([n for n in caches if n.endswith(".tokens")]) == len(RLDS_EPISODES)  # one per dataset shard
    assert caches == tree_bytes(local / "caches")


def _stamps(out: Path, sidecars: list[Path]) -> dict[str, tuple[int, int]]:
    """(inode, mtime_ns) of the sidecars and of the shards they list."""
    import json

    files = list(sidecars)
    for side in sidecars:
        files += [out / row["file"] for row in json.loads(side.read_text())["shards"]]
    return {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in files}


def test_driver_killed_then_rerun_resumes(cluster, tmp_path, run_cli):
    src = tmp_path / "src"
    make_inputs(src, files=LIBERO_FILES, demos=2, length=40, size=64)
    ref = tmp_path / "ref"
    assert run_cli("ingest", "libero", src, "--out", ref, "--no-progress") == 0
    out = tmp_path / "out"
    # one task at a time, so that the driver can be killed between two of them
    argv = ["ingest", "libero", str(src), "--out", str(out), "--executor", "ray", "--ray-address", cluster]
    argv += ["--ray-max-tasks", "1", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *argv], cwd=REPO, env=env)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if (out / "shards").is_dir() and list((out / "shards").glob("*.task.json")):
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the driver finished before it could be killed"
    finished = sorted((out / "shards").glob("*.task.json"))
    assert 0 < len(finished) < LIBERO_FILES and not (out / "dataset.json").exists()
    before = _stamps(out, finished)

    assert run_cli(*argv) == 0  # the same command again
    assert _stamps(out, finished) == before  # the finished tasks were not redone
    assert tree_bytes(out) == tree_bytes(ref)
