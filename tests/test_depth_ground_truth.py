"""Ground-truth depth: rendered by the simulator at ingest (`pipeline ingest robosuite --depth`), stored as a
view's depth feature (uint16 mm PNG frames), read back by `ShardedDataset.depth`, scored by the probe."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

# a camera 1 m above the floor looking straight down (MuJoCo cameras look along -z, image up = +y); a box
# whose top face is at z = 0.3 sits at +y, i.e. in the upper half of an upright image
SCENE = """
<mujoco>
  <visual><map znear="0.01" zfar="50"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="5 5 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="box" type="box" pos="0 0.15 0.15" size="0.5 0.15 0.15" rgba="0.2 0.4 0.9 1"/>
    <camera name="down" pos="0 0 1" euler="0 0 0" fovy="60"/>
  </worldbody>
</mujoco>
"""


def test_rendered_depth_is_the_distance_along_the_optical_axis():
    from robosuite.utils.binding_utils import MjRenderContextOffscreen, MjSim

    from pipeline.sources.robosuite.replay import render_upright_with_depth

    sim = MjSim.from_xml_string(SCENE)
    MjRenderContextOffscreen(sim, device_id=-1)  # attaches itself to the sim, as robosuite's envs do
    sim.forward()
    rgb, depth = render_upright_with_depth(SimpleNamespace(sim=sim), "down", 48, 48)
    assert rgb.shape == (48, 48, 3) and depth.shape == (48, 48) and depth.dtype == np.float32
    # fovy 60: at the top face (0.7 m away) the image spans y in [-0.404, 0.404]; the face covers y in [0, 0.3]
    # -> rows 6..24 of 48
    top_face, floor = depth[14:22, 10:38], depth[30:, :]
    np.testing.assert_allclose(top_face, 0.7, atol=2e-3)  # 1 m - 0.3 m
    np.testing.assert_allclose(floor, 1.0, atol=2e-3)  # z-depth: the same 1 m at the image corners
    assert np.allclose(depth[:4, :], 1.0, atol=2e-3)  # beyond the box (y > 0.3): floor again


def test_depth_frames_round_trip_in_millimetres():
    from pipeline.shards import decode_depth, encode_depth

    depth = np.array([[0.5, 0.5004, 0.5006], [np.nan, np.inf, 70.0], [0.0, -1.0, 65.534]], np.float32)
    got = decode_depth(encode_depth(depth), 3, 3)
    np.testing.assert_array_equal(got[0], np.float32([0.5, 0.5, 0.501]))  # rounded to the millimetre
    assert np.isnan(got[1]).all() and np.isnan(got[2, :2]).all()  # none, inf, beyond 65.534 m, <= 0
    assert got[2, 2] == np.float32(65.534)
    with pytest.raises(ValueError, match="expected a uint16 4x3"):
        decode_depth(encode_depth(depth), 4, 3)


@pytest.fixture(scope="module")
def lift_with_depth(tmp_path_factory):
    from test_ingest_robosuite import lift_demo_file

    from pipeline.cli import main

    root = tmp_path_factory.mktemp("depth")
    argv = ["ingest", "robosuite", str(lift_demo_file()), "--resolution", "32", "--limit-steps", "2"]
    argv += ["--cameras", "agentview:third_person,robot0_eye_in_hand:wrist", "--no-progress"]
    assert main([*argv, "--out", str(root / "depth"), "--depth"]) == 0
    assert main([*argv, "--out", str(root / "plain")]) == 0
    return root


def test_ingest_stores_the_replay_depth(lift_with_depth):
    from test_ingest_robosuite import lift_demo_file

    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset
    from pipeline.sources.robosuite import RobosuiteIngestOptions, RobosuiteSource

    ds = ShardedDataset(str(lift_with_depth / "depth"))
    assert [(v.name, v.depth) for v in ds.spec.views] == [("agentview", True), ("robot0_eye_in_hand", True)]
    src = RobosuiteSource(
        RobosuiteIngestOptions(
            srcs=("unused",),
            out="unused",
            cameras="agentview:third_person,robot0_eye_in_hand:wrist",
            resolution="32",
            limit_steps=2,
            depth=True,
        )
    )
    try:
        task = src.tasks([str(lift_demo_file())])[1]
        (episode,) = list(src.episodes(task))
    finally:
        src.close()
    index = next(i for i, e in enumerate(ds.episodes) if e["key"] == episode.key)
    for view in ("agentview", "robot0_eye_in_hand"):
        for t in range(2):
            stored, rendered = ds.depth(index, view, t), episode.depth[view][t]
            assert np.nanmin(rendered) > 0.01 and np.nanmax(rendered) < 20  # fingers to the far wall, metres
            np.testing.assert_allclose(stored, rendered, atol=5e-4 + 1e-6)  # rounded to the millimetre
    assert main(["verify", str(lift_with_depth / "depth"), "--all-frames", "--no-progress"]) == 0

    plain = ShardedDataset(str(lift_with_depth / "plain"))  # without --depth: no depth key anywhere
    descriptor = json.loads((lift_with_depth / "plain" / "dataset.json").read_text())
    assert all("depth" not in v for v in descriptor["spec"]["views"])  # the spec of a dataset without depth
    assert (
        "depth" not in descriptor["options"]
    )  # an option added later: at its default, earlier plans stay valid
    from pipeline.schema import FormatError

    with pytest.raises(FormatError, match="agentview has no depth"):
        plain.depth(0, "agentview", 0)


def test_an_episode_without_its_declared_depth_is_named():
    from pipeline.schema import DatasetSpec, ViewSpec
    from pipeline.sources.base import BadEpisode, Episode, check_episode

    spec = DatasetSpec("x", 10.0, "r", (ViewSpec("cam", "wrist", 4, 4, depth=True),), ("s",), ("a",))
    ep = Episode(
        "k", "f.hdf5", {"cam": np.zeros((2, 4, 4, 3), np.uint8)}, np.zeros((2, 1)), np.zeros((2, 1)), [""]
    )
    with pytest.raises(BadEpisode, match="depth.cam.*missing"):
        check_episode(ep, spec)
    ep.depth = {"cam": np.ones((2, 4, 3))}
    with pytest.raises(BadEpisode, match=r"depth.cam.*expected \[T=2, 4, 4\]"):
        check_episode(ep, spec)
    ep.depth = {"cam": np.ones((2, 4, 4))}
    check_episode(ep, spec)


def test_depth_errors_after_median_scaling():
    from model.depth_probe import depth_errors

    gt = np.array([[1.0, 2.0], [4.0, np.nan]])
    assert depth_errors(3 * gt, gt) == {"abs_rel": 0.0, "delta_1.25": 1.0, "pixels": 3}  # scale-free
    pred = np.array([[1.0, 2.0], [8.0, 5.0]])  # median 2 = gt's median: scale 1; errors 0, 0, 1 on 3 pixels
    err = depth_errors(pred, gt)
    assert (
        err is not None
        and err["abs_rel"] == pytest.approx(1 / 3)
        and err["delta_1.25"] == pytest.approx(2 / 3)
    )
    assert depth_errors(pred, np.full((2, 2), np.nan)) is None


def test_probe_reports_depth_error_against_the_simulator(lift_with_depth, tmp_path):
    from pipeline.cli import main

    out = tmp_path / "probe"
    argv = [str(lift_with_depth / "depth"), "--out", str(out), "--encoder", "embedded", "--resolution", "32"]
    assert main(["probe", *argv, "--episodes", "0,1", "--frames", "0,1"]) == 0
    summary = json.loads((out / "probe.json").read_text())
    frame = summary["episodes"]["1"]["frames"]["1"]
    for view in ("agentview", "robot0_eye_in_hand"):
        err = frame["depth_error"][view]
        assert err["pixels"] == 32 * 32 and 0 <= err["delta_1.25"] <= 1 and err["abs_rel"] >= 0
        assert summary["depth_error"][view]["frames"] == 4
