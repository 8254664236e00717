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
