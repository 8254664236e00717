"""One writer per output directory (ingest, cache-vggt, sim_eval run / collect) and the exit codes every
command shares (common.exitcodes: 0 ok, 1 failed, 2 bad input, 75 busy)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _droid_fixtures import droid_path, rlds_episode, write_rlds

from common.exitcodes import BAD_INPUT, BUSY, OK, run_entry
from pipeline.fsutil import LOCK_FILE, OutputLock, OutputLockError

HOLD = """
import time
from pathlib import Path
from pipeline.fsutil import OutputLock
lock = OutputLock({path!r}, "x", "y", remove={remove!r})
print("held", flush=True)
time.sleep(600)
"""


def hold_in_subprocess(path: Path, remove: bool) -> subprocess.Popen:
    """Another process holding the lock file `path` (as a concurrent run would)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD.format(path=str(path), remove=remove)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def rlds_input(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    eps = [rlds_episode(rng, 3, file_path=droid_path("ILIAD", "success", "2023-07-12", "ts0"), seed=1)]
    return write_rlds(tmp_path / "droid" / "1.0.1" / "droid-train.tfrecord-00000-of-00001", eps).parent


def test_second_ingest_is_refused_and_a_killed_holder_blocks_nothing(tmp_path, run_cli, capsys):
    src, out = rlds_input(tmp_path), tmp_path / "out"
    lock = tmp_path / ".out.lock"
    holder = hold_in_subprocess(lock, remove=True)
    try:
        assert run_cli("ingest", "droid", src, "--out", out, "--no-progress") == BUSY
        err = capsys.readouterr().err
        assert (
            f"ingest output {out} is being written by pid {holder.pid} on host " in err and str(lock) in err
        )
        assert not out.exists()  # the refused run wrote nothing
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert lock.exists()  # a killed holder leaves its file; the kernel dropped its lock
    assert run_cli("ingest", "droid", src, "--out", out, "--no-progress") == OK
    assert (
        out / "dataset.json"
    ).exists() and not lock.exists()  # released and removed: nothing left beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["droid", "out"]


def test_ranks_of_one_distributed_run_lock_separately(tmp_path):
    out = tmp_path / "out"
    with OutputLock.beside(out, "rank 0", "-", rank=0, world=2), OutputLock.beside(out, "rank 1", "-", 1, 2):
        with pytest.raises(OutputLockError, match="rank 1 is being written"):
            OutputLock.beside(out, "rank 1", "-", rank=1, world=2)  # a second run of the same rank
        with pytest.raises(OutputLockError):
            OutputLock.beside(out, "rank 0", "-", rank=0, world=2)
    assert not list(tmp_path.iterdir())


def test_second_cache_run_is_refused(tmp_path, run_cli, capsys):
    src, out = rlds_input(tmp_path), tmp_path / "ds"
    assert run_cli("ingest", "droid", src, "--out", out, "--no-progress") == OK
    argv = [
        "cache-vggt",
        out,
        "--encoder",
        "embedded",
        "--resolution",
        "32",
        "--target-view",
        "wrist",
        "--no-progress",
    ]
    capsys.readouterr()
    assert run_cli(*argv) == OK  # the cache id (the lock's name) is known once one run wrote it
    (cache,) = (out / "caches").iterdir()
    with OutputLock.beside(cache, "another cache run", "-"):
        assert run_cli(*argv) == BUSY
    assert f"cache {cache} is being written by pid {os.getpid()}" in capsys.readouterr().err
    assert sorted(p.name for p in (out / "caches").iterdir()) == [cache.name]


@pytest.mark.parametrize("command", ["run", "collect"])
def test_sim_eval_out_has_one_writer(tmp_path, capsys, command):
    if command == "run":
        from sim_eval.run import main

        argv = [
            "--policy",
            "noop",
            "--suite",
            "libero_spatial",
            "--tasks",
            "0",
            "--trials",
            "1",
            "--no-render",
        ]
    else:
        from sim_eval.collect import main

        argv = ["--suite", "libero_spatial", "--tasks", "0", "--episodes", "1", "--no-progress"]
    out = tmp_path / "out"
    with OutputLock(out / LOCK_FILE, "held", "-"):
        assert run_entry(main, [*argv, "--out", str(out)]) == BUSY
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"output {out} is being written by pid {os.getpid()}" in err
    assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE]  # no settings, no results


def test_bad_input_exits_2_everywhere(tmp_path, run_cli, capsys):
    from sim_eval.collect import main as collect_main
    from sim_eval.run import main as run_main
    from train.cli import main as train_main
    from train.export import main as export_main

    bad_tasks = ["--suite", "libero_spatial", "--tasks", "12", "--out", str(tmp_path / "o")]
    assert run_entry(run_main, ["--policy", "noop", "--no-render", *bad_tasks]) == BAD_INPUT
    assert run_entry(collect_main, [*bad_tasks, "--no-progress"]) == BAD_INPUT
    assert run_cli("verify", tmp_path / "missing") == BAD_INPUT
    assert (
        train_main(
            ["--config", "debug", f"--data.roots={tmp_path / 'missing'}", f"--out_dir={tmp_path / 't'}"],
            "debug",
        )
        == BAD_INPUT
    )
    assert train_main(["--config", "debug", "--steps=-1"], "debug") == BAD_INPUT
    assert export_main([str(tmp_path / "missing"), "--out", str(tmp_path / "p")]) == BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("error:") >= 6 and "bad ids [12]" in err


def test_a_lock_file_unlinked_by_its_releasing_holder_is_not_trusted(tmp_path, monkeypatch):
    """The race: this process opens the lock file, its holder unlinks it while releasing, this process then
    locks the orphaned inode. It must notice and lock the file now at the path, or a third process could take
    the path's lock at the same time."""
    import pipeline.fsutil as fsutil

    path = tmp_path / ".x.lock"
    real_open, calls = os.open, []

    def racing_open(p, flags, mode=0o777):
        fd = real_open(p, flags, mode)
        calls.append(fd)
        if len(calls) == 1:
            os.unlink(p)  # the holder releases between our open and our flock
        return fd

    monkeypatch.setattr(fsutil.os, "open", racing_open)
    lock = OutputLock(path, "x", "-", remove=True)
    monkeypatch.setattr(fsutil.os, "open", real_open)
    assert len(calls) == 2 and path.exists()  # retried on the file at the path
    with pytest.raises(OutputLockError):
        OutputLock(path, "x", "-", remove=True)  # and that file is the one locked
    lock.release()
    assert not path.exists()


@pytest.mark.parametrize(
    "command,option,value,words",
    [
        ("run", "--workers", "0", ">= 1"),
        ("run", "--replan-steps", "0", ">= 1"),
        ("run", "--resolution", "8", "[16, 2048]"),
        ("run", "--max-steps", "-5", ">= 1"),
        ("run", "--video", "-1", ">= 0"),
        ("run", "--settle-steps", "x", "integer"),
        ("collect", "--episodes", "0", ">= 1"),
        ("collect", "--action-noise", "-0.1", ">= 0.0"),
        ("collect", "--expert-gain", "0", "> 0"),
        ("collect", "--robot-init-noise", "nan", "finite"),
        ("collect", "--resolution", "4096", "[16, 2048]"),
    ],
)
def test_sim_eval_options_are_checked_at_parse_time(tmp_path, capsys, command, option, value, words):
    if command == "run":
        from sim_eval.run import parse_args

        argv = ["--policy", "noop", "--suite", "libero_spatial"]
    else:
        from sim_eval.collect import parse_args

        argv = ["--suite", "libero_spatial"]
    with pytest.raises(SystemExit) as e:
        parse_args([*argv, "--out", str(tmp_path / "o"), option, value])
    assert e.value.code == BAD_INPUT
    err = capsys.readouterr().err
    assert option in err and words in err
    assert not (tmp_path / "o").exists()
