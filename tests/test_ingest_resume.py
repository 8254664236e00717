"""Crash safety and partitioning: kill a worker mid-ingest, rerun, same bytes; RANK/WORLD_SIZE shards."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import REPO
from libero_fixtures import write_libero_file

from pipeline.cli import main


def make_inputs(src: Path, files: int, demos: int, length: int, size: int) -> None:
    for i in range(files):
        write_libero_file(
            src / f"task_{i:02d}_demo.hdf5", num_demos=demos, lengths=[length] * demos, size=size, seed=i
        )


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_kill_worker_then_resume_gives_same_bytes(tmp_path):
    src = tmp_path / "src"
    make_inputs(src, files=8, demos=3, length=60, size=96)
    ref = tmp_path / "ref"
    assert main(["ingest", "libero", str(src), "--out", str(ref), "--no-progress"]) == 0

    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "ingest",
        "libero",
        str(src),
        "--out",
        str(out),
        "--workers",
        "2",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    killed = None
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        done = list((out / "shards").glob("*.task.json")) if (out / "shards").exists() else []
        # the pool's workers are forks of the forkserver, the driver's child
        kids = [w for server in children(proc.pid) for w in children(server)]
        # Kill a worker once at least one task is complete and others are in flight.
        if done and len(done) < 8 and kids:
            killed = kids[-1]
            os.kill(killed, signal.SIGKILL)
            break
        time.sleep(0.01)
    _, err = proc.communicate(timeout=120)
    assert killed is not None, "ingest finished before a worker could be killed; make the inputs larger"
    assert proc.returncode != 0
    assert b"rerun the same command to resume" in err or b"died" in err, err
    assert not (out / "dataset.json").exists()
    finished = [p.name for p in (out / "shards").glob("*.task.json")]
    assert 0 < len(finished) < 8

    # Resume: complete tasks are kept (verified by checksum), the rest redone; bytes equal the reference.
    assert main(["ingest", "libero", str(src), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    assert not [p for p in (out / "shards").iterdir() if p.name.endswith(".tmp")]
    assert tree_bytes(out) == tree_bytes(ref)


def test_leftover_temporaries_are_removed(tmp_path):
    src = tmp_path / "src"
    make_inputs(src, files=2, demos=1, length=5, size=16)
    out = tmp_path / "out"
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 0
    ref = tree_bytes(out)
    # Simulate a kill -9 in the middle of a task: a temporary shard and a half-written sidecar.
    (out / "shards" / ".src__task_01_demo-000.gwms.tmp").write_bytes(b"GWMSHRD1partial")
    side = out / "shards" / "src__task_01_demo.task.json"
    side.write_bytes(side.read_bytes()[:50])
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 0
    assert tree_bytes(out) == ref


def test_ranks_write_disjoint_shards_and_merge(tmp_path, monkeypatch):
    src = tmp_path / "src"
    make_inputs(src, files=5, demos=2, length=6, size=16)
    ref = tmp_path / "ref"
    assert main(["ingest", "libero", str(src), "--out", str(ref), "--no-progress"]) == 0
    out = tmp_path / "out"
    written = []
    for rank in (1, 0):  # any order
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        before = set((out / "shards").glob("*.gwms")) if out.exists() else set()
        assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 0
        written.append(set((out / "shards").glob("*.gwms")) - before)
    assert written[0] and written[1] and not written[0] & written[1]
    assert len(written[0]) == 2 and len(written[1]) == 3  # tasks 1,3 on rank 1; 0,2,4 on rank 0
    assert tree_bytes(out) == tree_bytes(ref)  # the last rank merged
    (out / "dataset.json").unlink()
    monkeypatch.delenv("RANK")
    monkeypatch.delenv("WORLD_SIZE")
    assert main(["merge", str(out)]) == 0
    assert tree_bytes(out) == tree_bytes(ref)


def test_the_driver_converts_tasks_while_the_pool_starts(tmp_path):
    """--workers 2: until the pool has finished a task, the driver converts tasks itself from the other end of
    the plan, so worker start-up (the forkserver's imports: longer than these six tiny tasks) never leaves the
    input waiting; the dataset is byte-identical to --workers 1's."""
    from pipeline.cli import ingest_options
    from pipeline.ingest import run_ingest

    src = tmp_path / "src"
    make_inputs(src, files=6, demos=1, length=5, size=16)
    ref = tmp_path / "ref"
    one = run_ingest(
        "libero", [str(src)], ingest_options("libero", [str(src), "--out", str(ref), "--no-progress"])
    )
    assert one["tasks_in_driver"] == 6 and one["episodes"] == 6
    out = tmp_path / "out"
    two = run_ingest(
        "libero",
        [str(src)],
        ingest_options("libero", [str(src), "--out", str(out), "--workers", "2", "--no-progress"]),
    )
    assert 1 <= two["tasks_in_driver"] <= 6
    assert two["episodes"] == 6
    assert tree_bytes(out) == tree_bytes(ref)
