"""Cameras and frame times as data (docs/format.md "Cameras", "Frame times").

The stored convention is checked three ways: against robosuite's own camera utilities, by projection (a marker
at a known 3-D point in a replayed robosuite scene lands, through the camera read back from the shards, on the
pixel where MuJoCo rendered it: the fixed agentview and the wrist camera that moves with the hand), and by the
checks every episode passes at ingest. A dataset without cameras or frame times keeps the bytes of the writer
that predates them (tests/artifacts/pre_camera_format, written by that writer).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from pipeline.cameras import mujoco_camera, project, scale_intrinsics
from pipeline.schema import DatasetSpec, ViewSpec
from pipeline.sources.base import BadEpisode, Camera, Episode, check_episode, declare_features

RES = 128
MARKER = np.array([0.0, 0.07, 0.81])  # on the Lift table (top at z = 0.8), beside the cube
MARKER_RADIUS = 0.005
DEMO, STEPS = "demo_3", np.arange(140, 281, 20)  # the hand sweeps ~13 cm in x and drops ~10 cm over these


def test_mujoco_conversion_agrees_with_robosuite_camera_utils():
    """A tilted, rolled camera with a 50 degree fovy rendering a wide image: our pose equals robosuite's
    axis-corrected extrinsic matrix; focal lengths equal, principal point half a pixel apart (robosuite puts
    pixel corners at integers, OpenCV and the shards put pixel centres there)."""
    from robosuite.utils.binding_utils import MjSim
    from robosuite.utils.camera_utils import get_camera_extrinsic_matrix, get_camera_intrinsic_matrix

    sim = MjSim.from_xml_string(
        '<mujoco><worldbody><camera name="c" pos="0.3 -0.2 1.1" euler="0.4 -0.3 1.2" fovy="50"/>'
        "</worldbody></mujoco>"
    )
    sim.forward()
    cam = sim.model.camera_name2id("c")
    intrinsics, extrinsics = mujoco_camera(
        sim.model.cam_fovy[cam], sim.data.cam_xpos[cam][None], sim.data.cam_xmat[cam][None], 48, 64
    )
    np.testing.assert_allclose(extrinsics[0], get_camera_extrinsic_matrix(sim, "c"), atol=1e-12)
    K = get_camera_intrinsic_matrix(sim, "c", 48, 64)
    np.testing.assert_allclose(intrinsics[0], [K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5], atol=1e-12)


def test_resizing_keeps_the_image_edges():
    """A 2x downscale maps the principal point of a centred camera to the new centre, and a point on the edge
    of the old image to the edge of the new one."""
    got = scale_intrinsics(np.array([[100.0, 90.0, 63.5, 47.5]]), (96, 128), (48, 64))
    np.testing.assert_allclose(got, [[50.0, 45.0, 31.5, 23.5]])


def _marker_demo(tmp_path: Path) -> Path:
    """robosuite's Lift demo_3 at STEPS, its model with a small green, self-lit sphere (no collisions, visual
    group 1, the group robosuite renders) at MARKER."""
    from test_ingest_robosuite import lift_demo_file, read_file, write_file

    lift = read_file(lift_demo_file())
    demo = lift["demos"][DEMO]
    root = ET.fromstring(demo["model_file"])
    asset, world = root.find("asset"), root.find("worldbody")
    assert asset is not None and world is not None
    ET.SubElement(asset, "material", name="marker", rgba="0 1 0 1", emission="1", specular="0")
    ET.SubElement(
        world,
        "geom",
        name="marker",
        type="sphere",
        size=str(MARKER_RADIUS),
        pos=" ".join(map(str, MARKER)),
        material="marker",
        contype="0",
        conaffinity="0",
        group="1",
    )
    demos = {
        "demo_0": {
            "states": demo["states"][STEPS],
            "actions": demo["actions"][STEPS],
            "model_file": ET.tostring(root, encoding="unicode"),
        }
    }
    return write_file(tmp_path / "src" / "lift" / "marker.hdf5", lift["attrs"], demos)


@pytest.fixture(scope="module")
def marker_dataset(tmp_path_factory):
    from pipeline.cli import main

    tmp = tmp_path_factory.mktemp("marker")
    argv = ["ingest", "robosuite", str(_marker_demo(tmp)), "--out", str(tmp / "ds"), "--resolution", str(RES)]
    assert main([*argv, "--image-encoding", "raw", "--no-progress"]) == 0
    return tmp / "ds"


def _marker_pixel(img: np.ndarray) -> np.ndarray | None:
    """Centroid (u, v) of the rendered marker's pixels, None when it is not in view."""
    mask = (img[..., 1] > 150) & (img[..., 0] < 80) & (img[..., 2] < 80)  # [H, W] the self-lit green
    rows, cols = np.nonzero(mask)
    return None if rows.size < 3 else np.array([cols.mean(), rows.mean()])


def test_a_marker_projects_through_the_stored_cameras_onto_its_rendered_pixel(marker_dataset):
    from pipeline.dataset import ShardedDataset

    ds = ShardedDataset(str(marker_dataset))
    assert [(v.name, v.intrinsics, v.extrinsics) for v in ds.spec.views] == [
        ("agentview", True, True),
        ("robot0_eye_in_hand", True, True),
    ]
    positions = {}
    for view in ("agentview", "robot0_eye_in_hand"):
        camera = ds.camera(0, view)
        assert camera is not None and camera.intrinsics is not None and camera.extrinsics is not None
        assert camera.intrinsics.shape == (len(STEPS), 4) and camera.extrinsics.shape == (len(STEPS), 4, 4)
        positions[view] = camera.extrinsics[:, :3, 3]  # [T, 3]
        for t in range(len(STEPS)):
            seen = _marker_pixel(ds.frame(0, view, t))
            assert seen is not None, (view, t)
            uv, depth = project(MARKER[None], camera.intrinsics[t], camera.extrinsics[t])
            assert depth[0] > 0.05
            assert np.abs(uv[0] - seen).max() <= 1.0, (view, t, uv[0], seen)
    assert np.ptp(positions["agentview"], axis=0).max() == 0  # the fixed camera
    travel = np.linalg.norm(np.diff(positions["robot0_eye_in_hand"], axis=0), axis=1)  # [T - 1] metres
    assert (travel > 0.005).sum() >= 4 and np.ptp(positions["robot0_eye_in_hand"][:, 0]) > 0.1  # it moves


def test_replay_frame_times_verify_and_inspect(marker_dataset, capsys):
    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset

    ds = ShardedDataset(str(marker_dataset))
    times = ds.timestamps(0)
    assert times is not None and times.dtype == np.int64
    np.testing.assert_array_equal(times, np.arange(len(STEPS)) * 50_000_000)  # 20 Hz: 50 ms per recorded step
    assert main(["verify", str(marker_dataset), "--all-frames", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["inspect", str(marker_dataset), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frame_times"] == {
        "interval_ms_median": 50.0,
        "interval_ms_max": 50.0,
        "gaps": 0,
        "episodes_with_gaps": 0,
    }
    assert summary["cameras"]["agentview"]["moves_m"] == 0
    assert summary["cameras"]["robot0_eye_in_hand"]["moves_m"] > 0.1
    fx = RES / (2 * np.tan(np.deg2rad(45.0) / 2))  # agentview's fovy in robosuite's Lift arena: 45 degrees
    assert summary["cameras"]["agentview"]["intrinsics"] == pytest.approx([fx, fx, 63.5, 63.5], abs=1e-3)
    assert main(["inspect", str(marker_dataset)]) == 0
    text = capsys.readouterr().out
    assert (
        "camera    robot0_eye_in_hand: fx fy cx cy" in text and "times     frame interval median 50" in text
    )


def _episode(T: int = 3, **extra) -> Episode:
    return Episode(
        "k",
        "f.hdf5",
        {"cam": np.zeros((T, 4, 4, 3), np.uint8)},
        np.zeros((T, 1)),
        np.zeros((T, 1)),
        [""],
        **extra,
    )


def _spec(**view) -> DatasetSpec:
    return DatasetSpec("x", 10.0, "r", (ViewSpec("cam", "wrist", 4, 4, **view),), ("s",), ("a",))


def _pose(T: int = 3) -> np.ndarray:
    return np.tile(np.eye(4), (T, 1, 1))


def _intrinsics(T: int = 3) -> np.ndarray:
    return np.tile([3.0, 3.0, 1.5, 1.5], (T, 1))


BAD = {
    "rotation scaled": (
        "extrinsics",
        lambda: _pose() * np.array([1.1, 1, 1, 1])[:, None],
        "not orthonormal",
    ),
    "reflection": ("extrinsics", lambda: _pose() @ np.diag([1.0, -1.0, 1.0, 1.0]), "determinant -1"),
    "last row": ("extrinsics", lambda: _pose() + np.pad(np.ones((1, 1)), ((3, 0), (0, 3))), "is not 0 0 0 1"),
    "non-finite pose": ("extrinsics", lambda: _pose() * np.array([1, 1, 1, np.nan])[:, None], "non-finite"),
    "pose shape": ("extrinsics", lambda: _pose()[:, :3], r"expected \[T=3, 4, 4\]"),
    "zero focal": ("intrinsics", lambda: _intrinsics() * [1, 0, 1, 1], "fy = 0.0 at step 0 is not positive"),
    "intrinsics shape": ("intrinsics", lambda: _intrinsics()[:2], r"expected \[T=3, 4\]"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_camera_is_named(case):
    part, make, words = BAD[case]
    cam = Camera(intrinsics=_intrinsics(), extrinsics=_pose())
    setattr(cam, part, make())
    with pytest.raises(BadEpisode, match=rf"key 'cameras\.cam\.{part}'.*{words}"):
        check_episode(_episode(cameras={"cam": cam}), _spec(intrinsics=True, extrinsics=True))


def test_frame_times_and_declared_features_are_checked():
    spec = _spec()
    with pytest.raises(BadEpisode, match="'timestamps_ns'.*not strictly increasing: frame 2 at 10 ns"):
        check_episode(_episode(timestamps_ns=np.array([0, 10, 10])), _spec_t())
    with pytest.raises(BadEpisode, match="'timestamps_ns'.*expected int64"):
        check_episode(_episode(timestamps_ns=np.array([0.0, 1.0, 2.0])), _spec_t())
    with pytest.raises(BadEpisode, match="'timestamps_ns'.*frame times missing"):
        check_episode(_episode(), _spec_t())
    with pytest.raises(BadEpisode, match="'timestamps_ns'.*the dataset declares none"):
        check_episode(_episode(timestamps_ns=np.arange(3, dtype=np.int64)), spec)
    with pytest.raises(BadEpisode, match="'cameras.cam.extrinsics'.*extrinsics missing"):
        check_episode(
            _episode(cameras={"cam": Camera(_intrinsics(), None)}), _spec(intrinsics=True, extrinsics=True)
        )
    with pytest.raises(BadEpisode, match="'cameras.other'.*a view the dataset lacks"):
        check_episode(_episode(cameras={"other": Camera(_intrinsics(), _pose())}), spec)
    with pytest.raises(BadEpisode, match="'cameras.cam'.*neither intrinsics nor extrinsics"):
        check_episode(_episode(cameras={"cam": Camera(None, None)}), spec)
    # the first episode of a task declares what it carries; a later one must carry the same
    first = _episode(timestamps_ns=np.arange(3, dtype=np.int64), cameras={"cam": Camera(None, _pose())})
    declared = declare_features(spec, first)
    assert declared.timestamps and declared.views[0].extrinsics and not declared.views[0].intrinsics
    check_episode(first, declared)
    with pytest.raises(BadEpisode, match="'cameras.cam.extrinsics'.*extrinsics missing"):
        check_episode(_episode(timestamps_ns=np.arange(3, dtype=np.int64)), declared)


def _spec_t() -> DatasetSpec:
    return DatasetSpec("x", 10.0, "r", (ViewSpec("cam", "wrist", 4, 4),), ("s",), ("a",), timestamps=True)


REFERENCE_VIEWS = ("left", "wrist")


def reference_episodes():
    """Two small episodes (raw 2 x 3 frames), the content of tests/artifacts/pre_camera_format/shard.gwms."""
    for i, (key, T) in enumerate((("ep0", 3), ("ep1", 2))):
        images = {
            v: ((np.arange(T * 18) * 37 + 11 * i + 5 * j) % 256).astype(np.uint8).reshape(T, 2, 3, 3)
            for j, v in enumerate(REFERENCE_VIEWS)
        }
        state = (np.arange(T * 2, dtype=np.float32) / 7 - i).reshape(T, 2)
        yield key, images, state, np.linspace(-1, 1, T)[:, None] * (i + 1)


def test_without_cameras_and_times_the_bytes_are_those_of_the_earlier_writer(tmp_path):
    """The shard and the spec of a dataset without the optional features equal what the writer wrote before
    they existed (tests/artifacts/pre_camera_format: made by that writer, its README says how)."""
    from conftest import artifact

    from pipeline.schema import dumps
    from pipeline.shards import ShardReader, ShardWriter

    writer = ShardWriter(tmp_path / "shard.gwms", list(REFERENCE_VIEWS), "raw", 95)
    for key, images, state, action in reference_episodes():
        writer.add_episode(key, images, state, action, depth=None, timestamps_ns=None, cameras=None)
    writer.close()
    assert (tmp_path / "shard.gwms").read_bytes() == artifact("pre_camera_format", "shard.gwms").read_bytes()
    spec = DatasetSpec(
        "x", 10.0, "r", tuple(ViewSpec(v, "wrist", 2, 3) for v in REFERENCE_VIEWS), ("s0", "s1"), ("a0",)
    )
    assert dumps(spec.to_json()) == artifact("pre_camera_format", "spec.json").read_bytes()
    reader = ShardReader(str(artifact("pre_camera_format", "shard.gwms")))  # and the reader reads it back
    assert [(e.timestamps, e.cameras) for e in reader.episodes] == [(None, {}), (None, {})]


def test_libero_files_without_recorded_cameras_store_none_but_frame_times(tmp_path):
    """LIBERO's own processed files carry no cameras: none are stored (no spec key), frame times are the control
    rate, and --drop-noops leaves the removed steps' gap in them."""
    import h5py
    from libero_fixtures import write_libero_file

    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset

    path = tmp_path / "src" / "a_demo.hdf5"
    write_libero_file(path, num_demos=1, lengths=[6], size=16)
    with h5py.File(path, "a") as f:  # steps 2 and 3 become no-ops (zero motion, gripper unchanged)
        actions = f["data/demo_0/actions"][()]
        actions[2:4, :6] = 0
        actions[1:4, 6] = actions[1, 6]
        f["data/demo_0/actions"][...] = actions
    assert (
        main(
            [
                "ingest",
                "libero",
                str(tmp_path / "src"),
                "--out",
                str(tmp_path / "ds"),
                "--drop-noops",
                "--no-progress",
            ]
        )
        == 0
    )
    ds = ShardedDataset(str(tmp_path / "ds"))
    assert ds.camera(0, "eye_in_hand") is None and ds.camera(0, "agentview") is None
    descriptor = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert descriptor["spec"]["timestamps"] is True
    assert all("intrinsics" not in v and "extrinsics" not in v for v in descriptor["spec"]["views"])
    np.testing.assert_array_equal(ds.timestamps(0), np.array([0, 1, 4, 5]) * 50_000_000)


def test_droid_raw_poses_intrinsics_and_frame_times(tmp_path):
    """Raw DROID: per-step extrinsics (x, y, z + extrinsic xyz Euler, DROID's scipy convention) become 4 x 4
    camera-to-base poses; intrinsics only where the trajectory has them (here: the wrist camera), scaled to the
    stored size; frame times from the robot-state read time; idle-range splits keep their slices."""
    import h5py
    from _droid_fixtures import SERIALS, droid_args, write_raw_episode
    from scipy.spatial.transform import Rotation

    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset
    from pipeline.sources.droid import DroidSource

    T = 5
    raw = write_raw_episode(
        tmp_path / "raw", "ILIAD", "success", "2023-07-12", "Wed_Jul_12_15:06:22_2023",
        np.random.default_rng(0), T, uuid="ILIAD+50aee79f+2023-07-12-15h-06m-22s",
    )  # fmt: skip
    wrist_pose = np.column_stack([np.linspace(0.3, 0.5, T), np.zeros(T), np.full(T, 0.4), np.linspace(-2, 2, T),
                                  np.linspace(0.5, -0.5, T), np.linspace(0, 3, T)])  # fmt: skip
    K = np.array([[20.0, 0, 15.5], [0, 21.0, 11.5], [0, 0, 1]])  # at the 24 x 32 video
    read_start = 1_690_000_000_000 + np.array([0, 67, 133, 201, 266])  # ms
    with h5py.File(raw["folder"] / "trajectory.h5", "a") as h5:
        h5[f"observation/camera_extrinsics/{SERIALS['wrist']}_left"][...] = wrist_pose
        h5[f"observation/camera_intrinsics/{SERIALS['wrist']}_left"] = np.tile(K, (T, 1, 1))
        h5["observation/timestamp/robot_state/read_start"] = read_start
    out = tmp_path / "ds"
    argv = ["ingest", "droid", str(tmp_path / "raw"), "--format", "raw", "--image-size", "12x16"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    ds = ShardedDataset(str(out))
    wrist, ext1 = ds.camera(0, "wrist_left"), ds.camera(0, "exterior_1_left")
    assert wrist is not None and ext1 is not None and wrist.extrinsics is not None
    want = np.tile(np.eye(4), (T, 1, 1))
    want[:, :3, :3] = Rotation.from_euler("xyz", wrist_pose[:, 3:]).as_matrix()
    want[:, :3, 3] = wrist_pose[:, :3]
    np.testing.assert_allclose(wrist.extrinsics, want, atol=1e-12)
    np.testing.assert_allclose(wrist.intrinsics, np.tile([10.0, 10.5, 7.5, 5.5], (T, 1)))  # 2x smaller
    assert ext1.intrinsics is None and ext1.extrinsics is not None  # the release's case: poses only
    assert ds.spec.view("wrist_left").intrinsics and not ds.spec.view("exterior_1_left").intrinsics
    np.testing.assert_array_equal(ds.timestamps(0), read_start * 1_000_000)

    idle = tmp_path / "idle.json"
    idle.write_text(
        json.dumps({"x--/d/ILIAD/success/2023-07-12/Wed_Jul_12_15:06:22_2023/trajectory.h5": [[1, 4]]})
    )
    source = DroidSource(droid_args(image_size="12x16", idle_ranges=str(idle)))
    (task,) = source.tasks([str(tmp_path / "raw")])
    (part,) = list(source.episodes(task))
    assert part.key.endswith("@1-4") and part.cameras is not None and part.timestamps_ns is not None
    np.testing.assert_array_equal(part.timestamps_ns, read_start[1:4] * 1_000_000)
    np.testing.assert_allclose(part.cameras["wrist_left"].extrinsics, want[1:4], atol=1e-12)


def test_lerobot_camera_features_and_timestamps(tmp_path):
    """A LeRobot dataset with the exporter's camera features (observation.cameras.<view>.intrinsics [4],
    .extrinsics [16] row-major camera-to-world) written by lerobot's own writer: the shards hold them (the
    intrinsics scaled with --image-size) and every frame's `timestamp` as its time."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset

    fps, T, H, W = 10, 5, 16, 24
    features = {
        "observation.images.front": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        "observation.cameras.front.intrinsics": {"dtype": "float32", "shape": (4,), "names": ["fx", "fy", "cx", "cy"]},
        "observation.cameras.front.extrinsics": {"dtype": "float32", "shape": (16,), "names": None},
    }  # fmt: skip
    root = tmp_path / "lr"
    ds = LeRobotDataset.create(
        repo_id="test/cams", fps=fps, features=features, root=root, robot_type="so101_follower"
    )
    poses = []
    for t in range(T):
        pose = np.eye(4)
        angle = 0.3 * t
        pose[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
        pose[:3, 3] = [0.1 * t, 0.2, 0.5]
        poses.append(pose)
        ds.add_frame(
            {
                "observation.images.front": np.full((H, W, 3), 10 * t, np.uint8),
                "observation.images.wrist": np.full((H, W, 3), 20 * t, np.uint8),
                "observation.state": np.array([t, -t], np.float32),
                "action": np.array([t, t], np.float32),
                "observation.cameras.front.intrinsics": np.array([30.0, 31.0, 11.5, 7.5], np.float32),
                "observation.cameras.front.extrinsics": pose.astype(np.float32).reshape(16),
                "task": "look",
            }
        )
    ds.save_episode()
    ds.finalize()
    out = tmp_path / "ds"
    argv = ["ingest", "lerobot", str(root), "--out", str(out), "--image-size", "8x12", "--no-progress"]
    assert main(argv) == 0
    got = ShardedDataset(str(out))
    front = got.camera(0, "front")
    assert front is not None and front.extrinsics is not None and got.camera(0, "wrist") is None
    np.testing.assert_allclose(front.extrinsics, np.stack(poses), atol=1e-6)  # float32 in the dataset
    np.testing.assert_allclose(front.intrinsics, np.tile([15.0, 15.5, 5.5, 3.5], (T, 1)))  # half the size
    times = got.timestamps(0)
    assert times is not None and np.abs(times - np.arange(T) * 1e9 / fps).max() < 1_000  # float32 seconds
