"""Bad input: clear errors naming file, demo and key; exit != 0; --skip-bad reports; nothing partial."""

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from libero_fixtures import write_libero_file

from pipeline.cli import main
from pipeline.dataset import ShardedDataset
from pipeline.inspect import verify

GOOD = "put_the_black_bowl_on_the_plate_demo.hdf5"
BAD = "pick_up_the_bowl_demo.hdf5"


def corrupt(path, demo, how):
    with h5py.File(path, "r+") as f:
        g = f["data"][demo]
        if how == "missing_actions":
            del g["actions"]
        elif how == "missing_view":
            del g["obs"]["eye_in_hand_rgb"]
        elif how == "length_mismatch":
            a = g["obs"]["joint_states"][()]
            del g["obs"]["joint_states"]
            g["obs"].create_dataset("joint_states", data=a[:-2])
        elif how == "nan_action":
            a = g["actions"][()]
            a[3, 2] = np.nan
            g["actions"][...] = a
        elif how == "inf_state":
            a = g["obs"]["ee_pos"][()]
            a[1, 0] = np.inf
            g["obs"]["ee_pos"][...] = a
        elif how == "empty":
            for key in ("actions",):
                del g[key]
                g.create_dataset(key, shape=(0, 7), dtype="f8")
        else:
            raise AssertionError(how)


CASES = {
    "missing_actions": ("demo_1", "'actions'"),
    "missing_view": ("demo_1", "'obs/eye_in_hand_rgb'"),
    "length_mismatch": ("demo_1", "'obs/joint_states'"),
    "nan_action": ("demo_1", "'action'"),
    "inf_state": ("demo_1", "'state'"),
    "empty": ("demo_1", "'actions'"),
}


def open_files() -> set[str]:
    """Paths this process holds open (Linux /proc)."""
    fds = Path("/proc/self/fd")
    out = set()
    for fd in fds.iterdir():
        try:
            out.add(os.readlink(fd))
        except OSError:
            pass
    return out


def no_partial_output(out):
    """Nothing but complete shards (readable) may be left; no dataset files without a finished ingest."""
    assert not (out / "dataset.json").exists()
    for p in (out / "shards").iterdir() if (out / "shards").exists() else []:
        assert not p.name.endswith(".tmp"), p


@pytest.mark.parametrize("how", sorted(CASES))
def test_bad_episode_fails_then_skips(tmp_path, capsys, how):
    src = tmp_path / "src"
    write_libero_file(src / GOOD, num_demos=2, seed=0)
    write_libero_file(src / BAD, num_demos=3, seed=1)
    corrupt(src / BAD, "demo_1", how)
    demo, key = CASES[how]
    out = tmp_path / "out"
    rc = main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(src / BAD) in err and demo in err and key in err, err
    no_partial_output(out)
    assert str(src / BAD) not in open_files()  # the failed in-process ingest closed the input it stopped in
    # the failed task left nothing of its own (and a run that completed no task leaves no directory at all)
    assert not (out / "shards").exists() or not [
        p for p in (out / "shards").iterdir() if "pick_up_the_bowl" in p.name
    ]

    rc = main(["ingest", "libero", str(src), "--out", str(tmp_path / "skip"), "--skip-bad", "--no-progress"])
    assert rc == 0
    err = capsys.readouterr().err  # each skipped episode on a line of its own: file, episode, key, error
    (line,) = [line for line in err.splitlines() if line.startswith("skipped ")]
    assert line.startswith(f"skipped {src / BAD}: episode ") and f"{demo}: key {key}: " in line, err
    assert f"1 skipped as bad input (--skip-bad); listed in {tmp_path / 'skip'}/ingest_report.json" in err
    ds = ShardedDataset(str(tmp_path / "skip"))
    keys = [e["key"].split(":")[-1] for e in ds.episodes if BAD in e["key"]]
    assert keys == ["demo_0", "demo_2"]
    report = json.loads((tmp_path / "skip" / "ingest_report.json").read_text())["skipped"]
    assert len(report) == 1 and report[0]["episode"].endswith(demo) and report[0]["file"] == str(src / BAD)
    assert line.endswith(report[0]["error"])  # the same error as the report
    assert ds.descriptor["counts"]["skipped"] == 1
    assert verify(ds, progress=False) == []


@pytest.mark.parametrize("bad_name", ["a_pick_up_the_bowl_demo.hdf5", "z_pick_up_the_bowl_demo.hdf5"])
def test_bad_episode_with_workers_fails_wherever_its_task_runs(tmp_path, capsys, bad_name):
    """--workers 2: the bad file first in the plan (a pool worker takes it) or last (the driver takes it while
    the pool starts): the same clear error and exit code, no partial output, and a rerun with --skip-bad
    finishes."""
    src = tmp_path / "src"
    for i in range(4):
        write_libero_file(src / f"m{i}_put_the_black_bowl_on_the_plate_demo.hdf5", num_demos=1, seed=i)
    write_libero_file(src / bad_name, num_demos=3, seed=9)
    corrupt(src / bad_name, "demo_1", "nan_action")
    out = tmp_path / "out"
    rc = main(["ingest", "libero", str(src), "--out", str(out), "--workers", "2", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(src / bad_name) in err and "demo_1" in err and "'action'" in err, err
    no_partial_output(out)
    skip = tmp_path / "skip"
    rc = main(
        ["ingest", "libero", str(src), "--out", str(skip), "--workers", "2", "--skip-bad", "--no-progress"]
    )
    assert rc == 0 and len(ShardedDataset(str(skip)).episodes) == 6


@pytest.mark.parametrize("kind", ["truncated", "not_hdf5", "no_data_group"])
def test_bad_file(tmp_path, capsys, kind):
    src = tmp_path / "src"
    write_libero_file(src / GOOD, num_demos=2, seed=0)
    bad = src / BAD
    if kind == "truncated":
        write_libero_file(bad, num_demos=2, seed=1)
        data = bad.read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    elif kind == "not_hdf5":
        bad.write_bytes(b"this is not an HDF5 file\n" * 10)
    else:
        with h5py.File(bad, "w") as f:
            f.create_group("something_else")
    rc = main(["ingest", "libero", str(src), "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and str(bad) in err, err
    no_partial_output(tmp_path / "out")
    rc = main(["ingest", "libero", str(src), "--out", str(tmp_path / "skip"), "--skip-bad", "--no-progress"])
    assert rc == 0
    report = json.loads((tmp_path / "skip" / "ingest_report.json").read_text())["skipped"]
    assert [r["file"] for r in report] == [str(bad)]
    assert len(ShardedDataset(str(tmp_path / "skip")).episodes) == 2


def test_verify_detects_corruption(tmp_path, capsys):
    src = tmp_path / "src"
    write_libero_file(src / GOOD, num_demos=2)
    out = tmp_path / "out"
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 0
    assert main(["verify", str(out), "--no-progress"]) == 0
    shard = next((out / "shards").glob("*.gwms"))
    data = bytearray(shard.read_bytes())
    data[100] ^= 0xFF
    shard.write_bytes(bytes(data))
    capsys.readouterr()
    assert main(["verify", str(out), "--no-progress"]) == 1
    assert "sha256" in capsys.readouterr().err


def test_refuses_foreign_output_dir(tmp_path, capsys):
    src = tmp_path / "src"
    write_libero_file(src / GOOD, num_demos=1)
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 2
    assert "choose an empty --out" in capsys.readouterr().err
    assert (out / "precious.txt").exists()
    shutil.rmtree(out)
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 0
    # Other options into the same directory: refused unless --overwrite.
    assert (
        main(["ingest", "libero", str(src), "--out", str(out), "--jpeg-quality", "80", "--no-progress"]) == 2
    )
    assert (
        main(
            [
                "ingest",
                "libero",
                str(src),
                "--out",
                str(out),
                "--jpeg-quality",
                "80",
                "--overwrite",
                "--no-progress",
            ]
        )
        == 0
    )
    assert ShardedDataset(str(out)).descriptor["jpeg_quality"] == 80


def test_a_failed_ingest_that_completed_nothing_leaves_nothing_behind(tmp_path, capsys):
    """The corrected command then runs without --overwrite; --skip-bad with every episode bad writes the
    report its message points at."""
    src = tmp_path / "src"
    write_libero_file(src / BAD, num_demos=2, seed=1)
    corrupt(src / BAD, "demo_0", sorted(CASES)[0])
    out = tmp_path / "out"
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 2
    assert not out.exists()  # created by the failed run, removed by it
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "note.txt").write_text("mine")  # an existing, non-empty --out is refused as before
    assert main(["ingest", "libero", str(src), "--out", str(tmp_path / "kept"), "--no-progress"]) == 2
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == ["note.txt"]
    capsys.readouterr()
    (src / BAD).unlink()  # the input fixed (a new file at the same path): the same command just works
    write_libero_file(src / BAD, num_demos=2, seed=1)
    assert main(["ingest", "libero", str(src), "--out", str(out), "--no-progress"]) == 0
    assert len(ShardedDataset(str(out)).episodes) == 2

    for demo in ("demo_0", "demo_1"):  # every episode bad, with --skip-bad
        corrupt(src / BAD, demo, sorted(CASES)[0])
    skip = tmp_path / "skip"
    assert main(["ingest", "libero", str(src), "--out", str(skip), "--skip-bad", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "all 2 were skipped" in err and str(skip / "ingest_report.json") in err
    lines = [line for line in err.splitlines() if line.startswith("skipped ")]
    assert len(lines) == 2 and all(line.startswith(f"skipped {src / BAD}: episode ") for line in lines)
    assert [line.split(": key ")[0][-6:] for line in lines] == ["demo_0", "demo_1"], err
    report = json.loads((skip / "ingest_report.json").read_text())["skipped"]
    assert sorted(r["episode"].split("/")[-1] for r in report) == ["demo_0", "demo_1"]


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--jpeg-quality", "500", "must be in [1, 100]"),
        ("--jpeg-quality", "0", "must be in [1, 100]"),
        ("--workers", "0", "must be >= 1"),
        ("--max-shard-mb", "-1", "must be > 0"),
        ("--max-shard-mb", "nan", "finite"),
        ("--workers", "two", "not an integer"),
    ],
)
def test_option_values_are_checked_at_parse_time(tmp_path, capsys, option, value, message):
    src = tmp_path / "src"
    write_libero_file(src / GOOD, num_demos=1, seed=0)
    assert main(["ingest", "libero", str(src), "--out", str(tmp_path / "out"), option, value]) == 2
    err = capsys.readouterr().err
    assert option in err and message in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "option, value",
    [("--pool", "0"), ("--frame-stride", "-2"), ("--resolution", "8"), ("--batch-timesteps", "0")],
)
def test_cache_option_values_are_checked_at_parse_time(tmp_path, capsys, option, value):
    assert main(["cache-vggt", str(tmp_path), "--encoder", "embedded", option, value]) == 2
    assert option in capsys.readouterr().err
