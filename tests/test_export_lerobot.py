"""`pipeline export lerobot`: a dataset directory -> a LeRobot v3.0 dataset written by lerobot's own writer, read
back with `LeRobotDataset` itself.

Round trips: an SO-101-shaped v3 dataset written by lerobot's writer (tests/_lerobot_fixtures.py) -> `pipeline
ingest lerobot` -> `pipeline export lerobot` -> `LeRobotDataset`, and a DROID RLDS shard (tests/_droid_fixtures.py)
-> `pipeline ingest droid` -> export -> `LeRobotDataset`: the same episodes, lengths, state, action and task
bitwise, the frames exactly with `--images` (PNG) and within AV1's loss with video (lerobot's default encoder,
libsvtav1 crf 30; PSNR against the shard frames, measured 2026-12-21: 30.9 dB minimum / 33.7 median on the
SO-101 64x96 patterns, 28.1 / 29.7 on DROID's 24x32 ones; the tests ask for 28 and 26 dB). Cameras and frame
times (a recording source with both), parts, workers, resume after kill -9, refusals, and `lerobot-train` (ACT)
training on an export.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pytest
from _droid_fixtures import droid_path, pattern_frame, psnr, rlds_episode, write_rlds
from _lerobot_fixtures import FPS, LENGTHS, NAMES, TASKS, H, W, write_so101

from pipeline.cli import main
from pipeline.dataset import ShardedDataset
from pipeline.export_lerobot import MARKER, work_dir
from pipeline.schema import DatasetSpec, ViewSpec
from pipeline.sources.base import Camera, Episode, Source, Task

VIDEO_PSNR = 28.0  # dB against the shard frames, 64x96 (measured minimum 30.9, see the module doc)
DROID_PSNR = 26.0  # the same at DROID's fixture size 24x32 (measured minimum 28.1)


def lerobot(root: Path, repo_id: str = "local/export"):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root, return_uint8=True, video_backend="pyav")


def image(item: dict, key: str) -> np.ndarray:
    """uint8 [H, W, 3] of an item's image (video frames come back uint8, PNG images float in [0, 1])."""
    x = item[key]
    if x.is_floating_point():
        x = (x * 255).round().byte()
    return x.numpy().transpose(1, 2, 0)  # [3, H, W] -> [H, W, 3]


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def so101(tmp_path_factory):
    """(original LeRobot root, its truth, our dataset ingested from it, its default export)."""
    work = tmp_path_factory.mktemp("export")
    root = work / "so101_pick"
    truth = write_so101(root)
    data = work / "ds"
    assert main(["ingest", "lerobot", str(root), "--out", str(data), "--no-progress"]) == 0
    exported = work / "lr"
    assert main(["export", "lerobot", str(data), "--out", str(exported), "--no-progress"]) == 0
    return root, truth, data, exported


def check_round_trip(original, exported, data: ShardedDataset, video: bool) -> None:
    """Items of the export equal the original's (indices, state, action, task, timestamp) and the shard frames
    (exactly, or within VIDEO_PSNR for video)."""
    assert len(exported) == len(original) and exported.meta.total_episodes == original.meta.total_episodes
    assert list(exported.meta.episodes["length"]) == list(original.meta.episodes["length"])
    worst = np.inf
    for i in range(len(original)):
        a, b = exported[i], original[i]
        for key in ("episode_index", "frame_index", "observation.state", "action", "timestamp"):
            assert a[key].dtype == b[key].dtype and bool((a[key] == b[key]).all()), (i, key, a[key], b[key])
        assert a["task"] == b["task"]
        e, t = int(a["episode_index"]), int(a["frame_index"])
        for view in data.view_names:
            got, shard = image(a, f"observation.images.{view}"), data.frame(e, view, t)
            if video:
                worst = min(worst, psnr(got, shard))
            else:
                np.testing.assert_array_equal(got, shard, err_msg=f"item {i} {view}")
    assert not video or worst > VIDEO_PSNR, worst


def test_so101_round_trip_video_and_images(so101, tmp_path, run_cli):
    root, truth, data_dir, exported = so101
    original, data = lerobot(root, "test/so101"), ShardedDataset(str(data_dir))
    out = lerobot(exported)
    check_round_trip(original, out, data, video=True)
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert (
        info["codebase_version"] == "v3.0" and info["fps"] == FPS and info["robot_type"] == "so101_follower"
    )
    assert info["features"]["observation.state"]["names"] == info["features"]["action"]["names"] == NAMES
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    assert info["features"]["observation.images.front"]["info"]["video.codec"] == "av1"  # lerobot's default
    assert [out[int(i)]["task"] for i in out.meta.episodes["dataset_from_index"]] == list(TASKS)
    # every exported frame is the one of its own step (closer to its pattern than to the neighbours')
    for i in range(len(out)):
        e, t = int(out[i]["episode_index"]), int(out[i]["frame_index"])
        got = image(out[i], "observation.images.front")
        for n in (t - 1, t + 1):
            if 0 <= n < LENGTHS[e]:
                assert psnr(got, pattern_frame(e * 40 + t, H, W)) > psnr(got, pattern_frame(e * 40 + n, H, W))
    # meta/stats.json by lerobot's stats code, checked against numpy over the recorded values
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    state = np.concatenate([ep["state"] for ep in truth])
    np.testing.assert_array_equal(stats["observation.state"]["min"], state.min(0))
    np.testing.assert_array_equal(stats["observation.state"]["max"], state.max(0))
    np.testing.assert_allclose(
        stats["observation.state"]["mean"], state.astype(np.float64).mean(0), rtol=1e-6
    )
    assert stats["action"]["count"] == [sum(LENGTHS)]
    assert json.loads((exported / MARKER).read_text())["options"]["images"] is False

    images = tmp_path / "lr_images"
    assert run_cli("export", "lerobot", data_dir, "--out", images, "--images", "--no-progress") == 0
    check_round_trip(original, lerobot(images), data, video=False)
    assert not list(images.rglob("*.mp4"))


def test_droid_rlds_round_trip(tmp_path, run_cli):
    rng = np.random.default_rng(3)
    eps = [
        rlds_episode(rng, 5, file_path=droid_path("ILIAD", "success", "2023-07-12", "a"), seed=1),
        rlds_episode(rng, 4, file_path=droid_path("ILIAD", "failure", "2023-07-12", "b"), seed=2),
        rlds_episode(
            rng, 6, file_path=droid_path("AUTOLab", "success", "2023-08-01", "c"), lang=("", "", ""), seed=3
        ),
    ]
    src = tmp_path / "droid" / "1.0.1"
    write_rlds(src / "droid-train.tfrecord-00000-of-00001", eps)
    data_dir, out = tmp_path / "ds", tmp_path / "lr"
    assert run_cli("ingest", "droid", src, "--out", data_dir, "--no-progress") == 0
    assert run_cli("export", "lerobot", data_dir, "--out", out, "--repo-id", "me/droid", "--no-progress") == 0
    data, lr = ShardedDataset(str(data_dir)), lerobot(out, "me/droid")
    kept = [eps[0], eps[2]]  # failures are not ingested by default
    assert lr.meta.total_episodes == 2 and list(lr.meta.episodes["length"]) == [5, 6]
    assert lr.meta.features["observation.state"]["names"] == list(data.spec.state_names)
    worst = np.inf
    for i in range(len(lr)):
        item = lr[i]
        e, t = int(item["episode_index"]), int(item["frame_index"])
        raw = kept[e]["raw"]
        state = np.concatenate([raw["observation/joint_position"], raw["observation/gripper_position"]], 1)
        action = np.concatenate([raw["action_dict/joint_velocity"], raw["action_dict/gripper_position"]], 1)
        np.testing.assert_array_equal(item["observation.state"].numpy(), state[t].astype(np.float32))
        np.testing.assert_array_equal(item["action"].numpy(), action[t].astype(np.float32))
        assert item["task"] == ("pick the cup" if e == 0 else "")
        assert abs(float(item["timestamp"]) - t / 15) < 1e-6
        for view in data.view_names:
            worst = min(worst, psnr(image(item, f"observation.images.{view}"), data.frame(e, view, t)))
    assert worst > DROID_PSNR, worst


class RecordingSource(Source):
    """The recording format of the camera test: one .npz per episode (frames of two 32x48 views, state,
    action, frame times, the front camera's intrinsics and both cameras' poses), read into episodes that
    the ingest driver validates and writes like any source's."""

    name = "npz-recording"

    def tasks(self, srcs: list[str]) -> list[Task]:
        return [Task(Path(s).stem, (s,)) for s in srcs]

    def spec(self, task: Task) -> DatasetSpec:
        views = (ViewSpec("front", "third_person", 32, 48), ViewSpec("wrist", "wrist", 32, 48))
        return DatasetSpec("npz-recording", 10.0, "test_arm", views, ("s0", "s1"), ("a0", "a1"))

    def episodes(self, task: Task):
        z = np.load(task.paths[0])
        cameras = {"front": Camera(z["intrinsics"], z["front_pose"]), "wrist": Camera(None, z["wrist_pose"])}
        yield Episode(
            task.task_id, task.paths[0], {v: z[v] for v in ("front", "wrist")}, z["state"], z["action"],
            ["stack the cups"], timestamps_ns=z["times"], cameras=cameras,
        )  # fmt: skip


def write_recording(path: Path, T: int, jitter_ns: int, seed: int) -> dict[str, np.ndarray]:
    """An episode at 10 fps whose frame times wander up to `jitter_ns` off the grid; moving cameras."""
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 0.5, T)  # [T] the cameras turn about z and slide along x
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = (
        np.cos(angle),
        -np.sin(angle),
        np.sin(angle),
        np.cos(angle),
    )
    pose[:, :3, 3] = np.stack([angle, np.full(T, 0.2), np.full(T, 1.1)], 1)
    wrist = pose.copy()
    wrist[:, 2, 3] -= rng.uniform(0.1, 0.3, T)
    rec = {
        "front": np.stack([pattern_frame(seed * 50 + t, 32, 48) for t in range(T)]),
        "wrist": np.stack([pattern_frame(seed * 50 + t + 9, 32, 48) for t in range(T)]),
        "state": rng.normal(size=(T, 2)).astype(np.float32),
        "action": rng.normal(size=(T, 2)).astype(np.float32),  # a [1] feature reads back as a scalar
        "times": 1_700_000_000_000_000_000
        + np.arange(T) * 100_000_000
        + rng.integers(-jitter_ns, jitter_ns + 1, T),
        "intrinsics": np.tile([40.0, 41.0, 23.5, 15.5], (T, 1)) + rng.uniform(0, 1e-3, (T, 1)),
        "front_pose": pose,
        "wrist_pose": wrist,
    }
    np.savez(path, **rec)
    return rec


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Datasets ingested from npz recordings with cameras and frame times: `one` holds an episode 20 us off the
    1 / fps grid (within LeRobot's 1e-4 s), `both` also one 5 ms off; with the recordings' arrays."""
    from pipeline import sources

    tmp = tmp_path_factory.mktemp("recordings")
    near = write_recording(tmp / "near.npz", 7, 20_000, seed=1)
    far = write_recording(tmp / "far.npz", 6, 5_000_000, seed=2)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sources.SOURCES, "npz-recording", "test_export_lerobot:RecordingSource")
        for name, inputs in (("one", ["near.npz"]), ("both", ["near.npz", "far.npz"])):
            argv = ["ingest", "npz-recording", *(str(tmp / f) for f in inputs), "--out", str(tmp / name)]
            assert main([*argv, "--image-encoding", "raw", "--no-progress"]) == 0
    return tmp / "one", tmp / "both", near, far


def test_cameras_and_frame_times(recordings, tmp_path, run_cli, capsys):
    """Camera parts a view declares become float32 features equal to the stored float64 values cast; frame
    times become `timestamp` (from the episode's first frame); with video, times off LeRobot's 1 / fps grid are
    refused, `--images` keeps them and `--timestamps grid` writes t / fps."""
    one, both, near, far = recordings

    def check(out: Path, recs: list[dict], times: str, exact: bool = False) -> None:
        lr = lerobot(out)
        info = json.loads((out / "meta" / "info.json").read_text())["features"]
        assert info["observation.cameras.front.intrinsics"]["names"] == ["fx", "fy", "cx", "cy"]
        assert info["observation.cameras.wrist.extrinsics"]["shape"] == [16]
        assert "observation.cameras.wrist.intrinsics" not in info  # the wrist view declares no intrinsics
        for i in range(len(lr)):
            item = lr[i]
            e, t = int(item["episode_index"]), int(item["frame_index"])
            rec = recs[e]
            got = {
                k: item[f"observation.cameras.{k}"].numpy()
                for k in ("front.intrinsics", "front.extrinsics", "wrist.extrinsics")
            }
            np.testing.assert_array_equal(got["front.intrinsics"], rec["intrinsics"][t].astype(np.float32))
            np.testing.assert_array_equal(
                got["front.extrinsics"], rec["front_pose"][t].astype(np.float32).reshape(16)
            )
            np.testing.assert_array_equal(
                got["wrist.extrinsics"].reshape(4, 4), rec["wrist_pose"][t].astype(np.float32)
            )
            want = (rec["times"][t] - rec["times"][0]) / 1e9 if times == "frames" else t / 10
            assert item["timestamp"].numpy() == np.float32(want), (i, item["timestamp"], want)
            frame = image(item, "observation.images.wrist")
            if exact:  # raw shards -> PNG: the recorded pixels
                np.testing.assert_array_equal(frame, rec["wrist"][t])
            else:  # the frame of step t, read at its timestamp: 22-30 dB on these 32x48 patterns, <= 11 dB to others
                own = psnr(frame, rec["wrist"][t])
                others = [psnr(frame, f) for j, f in enumerate(rec["wrist"]) if j != t]
                assert own > 20 and own > max(others) + 10, (i, own, others)

    video = tmp_path / "video"
    assert run_cli("export", "lerobot", one, "--out", video, "--no-progress") == 0
    check(video, [near], "frames")  # frames found at the exported times (within the reader's tolerance)

    assert run_cli("export", "lerobot", both, "--out", tmp_path / "refused", "--no-progress") == 2
    err = capsys.readouterr().err
    assert "far" in err and "'timestamps'" in err and "--images" in err and "--timestamps grid" in err
    assert not (tmp_path / "refused").exists() and not work_dir(tmp_path / "refused").exists()

    images = tmp_path / "images"
    assert run_cli("export", "lerobot", both, "--out", images, "--images", "--no-progress") == 0
    check(images, [near, far], "frames", exact=True)
    # and back: `pipeline ingest lerobot` reads the exported cameras and frame times as its own
    back = tmp_path / "back"
    assert (
        run_cli("ingest", "lerobot", images, "--out", back, "--image-encoding", "raw", "--no-progress") == 0
    )
    data = ShardedDataset(str(back))
    assert [(v.name, v.intrinsics, v.extrinsics) for v in data.spec.views] == [
        ("front", True, True),
        ("wrist", False, True),
    ]
    for e, rec in enumerate((near, far)):
        state, action = data.arrays(e)
        np.testing.assert_array_equal(state, rec["state"])
        np.testing.assert_array_equal(action, rec["action"])
        front, wrist = data.camera(e, "front"), data.camera(e, "wrist")
        assert front is not None and wrist is not None and wrist.intrinsics is None
        np.testing.assert_array_equal(front.intrinsics, rec["intrinsics"].astype(np.float32))
        np.testing.assert_array_equal(front.extrinsics, rec["front_pose"].astype(np.float32))
        np.testing.assert_array_equal(wrist.extrinsics, rec["wrist_pose"].astype(np.float32))
        times = data.timestamps(e)
        assert times is not None
        assert np.abs(times - (rec["times"] - rec["times"][0])).max() < 100  # ns: float32 seconds in between
        np.testing.assert_array_equal(data.frame(e, "wrist", 3), rec["wrist"][3])
    grid = tmp_path / "grid"
    assert run_cli("export", "lerobot", both, "--out", grid, "--timestamps", "grid", "--no-progress") == 0
    check(grid, [near, far], "grid")
    bare = tmp_path / "bare"
    assert run_cli("export", "lerobot", one, "--out", bare, "--no-cameras", "--no-progress") == 0
    assert not [k for k in lerobot(bare).meta.features if k.startswith("observation.cameras.")]


def test_parts_workers_and_kill_resume_give_the_same_bytes(so101, tmp_path, run_cli):
    _, _, data_dir, single = so101
    parts = tmp_path / "parts"
    args = ["--episodes-per-part", "1", "--no-progress"]
    assert run_cli("export", "lerobot", data_dir, "--out", parts, *args) == 0
    a, b = lerobot(parts), lerobot(single)  # 3 parts merged by lerobot's aggregate_datasets vs one part
    assert len(a) == len(b)
    for i in range(len(a)):  # each episode is encoded alone either way: the same frames
        for key in (
            "observation.state",
            "action",
            "timestamp",
            "observation.images.front",
            "observation.images.wrist",
        ):
            assert bool((a[i][key] == b[i][key]).all()), (i, key)
        assert a[i]["task"] == b[i]["task"]
    reference = tree_digest(parts)

    pool = tmp_path / "pool"
    assert run_cli("export", "lerobot", data_dir, "--out", pool, "--workers", "2", *args) == 0
    assert tree_digest(pool) == reference

    # kill -9 once the first part is complete, then rerun the same command
    killed = tmp_path / "killed"
    argv = ["export", "lerobot", str(data_dir), "--out", str(killed), *args]
    child = get_context("fork").Process(target=main, args=(argv,))
    child.start()
    first = work_dir(killed) / "parts" / "part-00000.json"
    deadline = time.time() + 120
    while not first.exists() and child.is_alive() and time.time() < deadline:
        time.sleep(0.005)
    os.kill(child.pid, signal.SIGKILL)
    child.join()
    assert first.exists() and not killed.exists(), "the export finished before it could be killed"
    assert main(argv) == 0
    assert tree_digest(killed) == reference
    assert not work_dir(killed).exists() and not (tmp_path / ".killed.lock").exists()

    # a finished export is not redone; another plan for the same OUT needs --overwrite
    assert main(argv) == 0 and tree_digest(killed) == reference
    assert run_cli("export", "lerobot", data_dir, "--out", killed, "--images", "--no-progress") == 2
    assert tree_digest(killed) == reference
    assert (
        run_cli("export", "lerobot", data_dir, "--out", killed, "--images", "--no-progress", "--overwrite")
        == 0
    )
    assert list(killed.rglob("*.mp4")) == []


def test_bad_dataset_is_refused_before_anything_is_written(so101, tmp_path, run_cli, capsys):
    _, _, data_dir, _ = so101

    bad = tmp_path / "bad"
    shutil.copytree(data_dir, bad)
    before = sorted(p.name for p in tmp_path.iterdir())

    def refused(data: Path, *extra: str) -> str:
        assert run_cli("export", "lerobot", data, "--out", tmp_path / "out", "--no-progress", *extra) == 2
        assert sorted(p.name for p in tmp_path.iterdir()) == before, "files left behind"
        return capsys.readouterr().err

    shard = sorted((bad / "shards").glob("*.gwms"))[0]
    good = shard.read_bytes()
    shard.write_bytes(good[:100] + bytes([good[100] ^ 0xFF]) + good[101:])  # a byte inside the first JPEG
    assert shard.name in refused(bad)
    shard.write_bytes(good)

    desc = json.loads((bad / "dataset.json").read_text())
    desc["spec"]["fps"] = 29.97
    (bad / "dataset.json").write_text(json.dumps(desc))
    err = refused(bad)
    assert "spec.fps" in err and "29.97" in err

    assert "--vcodec" in refused(data_dir, "--vcodec", "no_such_codec")
    assert "--vcodec" in refused(data_dir, "--images", "--vcodec", "h264")

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    before = sorted(p.name for p in tmp_path.iterdir())
    assert run_cli("export", "lerobot", data_dir, "--out", foreign, "--no-progress", "--overwrite") == 2
    assert MARKER in capsys.readouterr().err and (foreign / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_lerobot_train_trains_act_on_an_export(recordings, tmp_path):
    """LeRobot's own trainer (`lerobot-train`, a tiny ACT, CPU, offline) trains on an export with camera
    features and frame-time timestamps (video frames read at those times) and saves a checkpoint."""
    one, _, near, _ = recordings
    exported = tmp_path / "lr"
    assert main(["export", "lerobot", str(one), "--out", str(exported), "--no-progress"]) == 0
    cmd = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--dataset.repo_id=local/lr", f"--dataset.root={exported}", "--dataset.video_backend=pyav",
        "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null", "--policy.use_vae=false", "--policy.dim_model=32",
        "--policy.n_heads=2", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1",
        "--policy.chunk_size=4", "--policy.n_action_steps=4",
        "--steps=2", "--batch_size=2", "--num_workers=0", "--log_freq=1", "--save_freq=2",
        "--wandb.enable=false", f"--output_dir={tmp_path / 'train'}",
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = proc.stdout + proc.stderr
    assert "dataset.num_episodes=1" in log and f"dataset.num_frames={len(near['action'])}" in log
    losses = [float(x) for x in re.findall(r"\bloss:([-+.\deE]+)", log)]
    assert len(losses) == 2 and np.isfinite(losses).all(), losses
    assert (
        tmp_path / "train" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors"
    ).is_file()
