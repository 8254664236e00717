"""Raw DROID folders (h5py trajectory.h5 + PyAV-written MP4s + metadata JSON) -> DroidSource."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from _droid_fixtures import SERIALS, droid_args, psnr, write_raw_episode

from pipeline.sources.base import BadEpisode
from pipeline.sources.droid import DroidSource, detect_format

T = 6


def _run(srcs, **over):
    source = DroidSource(droid_args(image_size="native", **over))
    good, bad, specs = [], [], []
    for task in source.tasks([str(s) for s in srcs]):
        specs.append(source.spec(task))
        for item in source.episodes(task):
            (bad if isinstance(item, BadEpisode) else good).append(item)
    return source, good, bad, specs


@pytest.fixture
def raw_root(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "droid_raw"
    eps = {
        "a": write_raw_episode(
            root,
            "ILIAD",
            "success",
            "2023-07-12",
            "Wed_Jul_12_15:06:22_2023",
            rng,
            T,
            uuid="ILIAD+50aee79f+2023-07-12-15h-06m-22s",
            seed=1,
            drop_step_frames=(3,),
        ),
        "b": write_raw_episode(
            root,
            "ILIAD",
            "failure",
            "2023-07-12",
            "Wed_Jul_12_16:00:00_2023",
            rng,
            4,
            uuid="ILIAD+50aee79f+2023-07-12-16h-00m-00s",
            seed=2,
        ),
    }
    return root, eps


def test_values_roles_alignment_and_extrinsics(raw_root):
    root, eps = raw_root
    assert detect_format([str(root)]) == "raw"
    _, good, bad, specs = _run([root])
    assert not bad and len(good) == 1  # the failure folder is filtered at planning
    ep, raw = good[0], eps["a"]
    assert ep.key == "ILIAD+50aee79f+2023-07-12-15h-06m-22s"
    want_state = np.concatenate([raw["joint_positions"], raw["gripper_position"][:, None]], 1)
    want_action = np.concatenate([raw["action/joint_velocity"], raw["action/gripper_position"][:, None]], 1)
    assert np.array_equal(ep.state, want_state.astype(np.float32))
    assert np.array_equal(ep.action, want_action.astype(np.float32))
    assert [(v.name, v.role, v.height, v.width) for v in specs[0].views] == [
        ("exterior_1_left", "third_person", 24, 32),
        ("exterior_2_left", "third_person", 24, 32),
        ("wrist_left", "wrist", 24, 32),
    ]
    # ext1/ext2 follow the metadata serials (ascending serial order would swap them); frames follow the
    # capture timestamps: step 3 onwards was captured one frame later.
    for view, role in (("exterior_1_left", "ext1"), ("exterior_2_left", "ext2"), ("wrist_left", "wrist")):
        frames = ep.images[view]
        assert frames.shape == (T, 24, 32, 3)
        for t in range(T):
            want = raw[f"frames/{role}"][raw["frame_of_step"][t]]
            assert psnr(frames[t], want) > 35, (view, t)
            if t >= 3:
                assert psnr(frames[t], raw[f"frames/{role}"][t]) < 25  # index-based alignment would be wrong
        cam = ep.metadata["cameras"][view]
        assert cam["serial"] == SERIALS[role] and cam["constant"]
        assert np.allclose(cam["first"], raw[f"extrinsics/{role}"])
    assert ep.instructions == ["put the marker in the bowl"]
    assert ep.metadata["episode_path"] == "ILIAD/success/2023-07-12/Wed_Jul_12_15:06:22_2023"


def test_failures_spaces_annotations_resize_idle(raw_root, tmp_path):
    root, eps = raw_root
    ann = tmp_path / "ann.json"
    ann.write_text(
        json.dumps({"ILIAD+50aee79f+2023-07-12-16h-00m-00s": {"language_instruction1": "stack cups"}})
    )
    idle = tmp_path / "idle.json"
    idle.write_text(
        json.dumps(
            {
                "r2d2-data-full/ILIAD/failure/2023-07-12/Wed_Jul_12_16:00:00_2023/recordings/MP4--"
                "r2d2-data-full/ILIAD/failure/2023-07-12/Wed_Jul_12_16:00:00_2023/trajectory.h5": [[1, 3]],
                "x--/data/ILIAD/success/2023-07-12/Wed_Jul_12_15:06:22_2023/trajectory.h5": [[0, 6]],
            }
        )
    )
    source = DroidSource(
        droid_args(
            image_size="12x16",
            include_failures=True,
            state_space="cartesian",
            action_space="cartesian_position",
            annotations=str(ann),
            idle_ranges=str(idle),
        )
    )
    tasks = source.tasks([str(root)])
    assert [t.task_id for t in tasks] == [
        "raw-ILIAD_failure_2023-07-12-000",
        "raw-ILIAD_success_2023-07-12-000",
    ]
    got = [e for t in tasks for e in source.episodes(t)]
    assert all(not isinstance(e, BadEpisode) for e in got)
    fail = got[0]
    assert fail.key.endswith("@1-3") and not fail.success and fail.length == 2
    raw = eps["b"]
    assert np.array_equal(
        fail.state,
        np.concatenate([raw["cartesian_position"], raw["gripper_position"][:, None]], 1)[1:3].astype(
            np.float32
        ),
    )
    assert np.array_equal(fail.action[:, :6], raw["action/cartesian_position"][1:3].astype(np.float32))
    assert fail.instructions == ["stack cups", "put the marker in the bowl"]
    assert fail.images["wrist_left"].shape == (2, 12, 16, 3)
    assert source.spec(tasks[0]).view("wrist_left").height == 12


def _break(folder, what):
    traj = folder / "trajectory.h5"
    if what == "missing_key":
        with h5py.File(traj, "a") as h5:
            del h5["action/joint_velocity"]
    elif what == "mismatch":
        with h5py.File(traj, "a") as h5:
            v = h5["action/gripper_position"][()]
            del h5["action/gripper_position"]
            h5["action/gripper_position"] = v[:-1]
    elif what == "nan":
        with h5py.File(traj, "a") as h5:
            h5["observation/robot_state/joint_positions"][2, 4] = np.nan
    elif what == "missing_view":
        (folder / "recordings" / "MP4" / f"{SERIALS['ext2']}.mp4").unlink()
    elif what == "camera_type":
        with h5py.File(traj, "a") as h5:
            h5[f"observation/camera_type/{SERIALS['ext1']}"][...] = 0
    elif what == "not_video":
        (folder / "recordings" / "MP4" / f"{SERIALS['wrist']}.mp4").write_bytes(b"not an mp4 at all")


@pytest.mark.parametrize(
    "what,key,words",
    [
        ("missing_key", "action/joint_velocity", "missing"),
        ("mismatch", "action/gripper_position", "mismatched step counts"),
        ("nan", "observation/robot_state/joint_positions", "non-finite"),
        ("missing_view", f"recordings/MP4/{SERIALS['ext2']}.mp4", "missing"),
        ("camera_type", "observation/camera_type", "1 wrist and 2 exterior"),
        ("not_video", f"recordings/MP4/{SERIALS['wrist']}.mp4", "cannot decode"),
    ],
)
def test_bad_raw_episode(tmp_path, what, key, words):
    rng = np.random.default_rng(3)
    raw = write_raw_episode(
        tmp_path, "RAIL", "success", "2023-09-01", "Fri_Sep__1_09:00:00_2023", rng, 4, uuid="RAIL+1+x"
    )
    write_raw_episode(
        tmp_path, "RAIL", "success", "2023-09-01", "Fri_Sep__1_10:00:00_2023", rng, 4, uuid="RAIL+2+y"
    )
    _break(raw["folder"], what)
    _, good, bad, _ = _run([tmp_path])
    assert len(bad) == 1 and [g.key for g in good] == ["RAIL+2+y"]
    assert (bad[0].file, bad[0].episode, bad[0].key) == (
        str(raw["folder"] / "trajectory.h5"),
        "RAIL+1+x",
        key,
    )
    assert words in bad[0].message


def test_mp4_shorter_than_trajectory(tmp_path):
    rng = np.random.default_rng(4)
    write_raw_episode(
        tmp_path,
        "RAIL",
        "success",
        "2023-09-01",
        "Fri_Sep__1_09:00:00_2023",
        rng,
        8,
        uuid="RAIL+1+x",
        video_frames=5,
    )
    _, good, bad, _ = _run([tmp_path])
    assert not good and bad[0].key == f"recordings/MP4/{SERIALS['ext1']}.mp4"
    assert "shorter than the trajectory" in bad[0].message and "5 frames" in bad[0].message
