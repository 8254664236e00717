"""`pipeline ingest robosuite`: robosuite's shipped Lift teleop demos replayed in MuJoCo (a few steps, 64 px).

Rendering costs ~0.15 s per step for two 64 px cameras on this CPU and every demo reloads its model
(~1.3 s), so the tests replay only the first few steps; one module-scoped replay is shared.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.sources.base import BadEpisode, Episode, check_episode
from pipeline.sources.robosuite import (
    RobosuiteIngestOptions,
    RobosuiteSource,
    parse_resolution,
    sorted_demo_names,
    unique_labels,
)
from pipeline.sources.robosuite.replay import Camera, parse_cameras

RES = 64
STEPS = 5
CAMERAS = "agentview:third_person,robot0_eye_in_hand:wrist"


def lift_demo_file() -> Path:
    spec = importlib.util.find_spec("robosuite")
    assert spec is not None and spec.origin is not None, "robosuite is a project dependency"
    path = Path(spec.origin).parent / "models" / "assets" / "demonstrations" / "lift" / "demo.hdf5"
    assert path.exists(), f"robosuite's shipped Lift demos are missing at {path}"
    return path


def make_source(limit_steps: int | None = STEPS, resolution: str = str(RES)) -> RobosuiteSource:
    return RobosuiteSource(
        RobosuiteIngestOptions(
            srcs=("unused",), out="unused", cameras=CAMERAS, resolution=resolution, limit_steps=limit_steps
        )
    )


def read_file(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return {
            "attrs": dict(f["data"].attrs),
            "demos": {
                name: {
                    "states": f["data"][name]["states"][()],
                    "actions": f["data"][name]["actions"][()],
                    "model_file": f["data"][name].attrs["model_file"],
                }
                for name in f["data"]
            },
        }


def write_file(path: Path, attrs: dict, demos: dict) -> Path:
    """A raw robosuite demo file in the layout of robosuite's gather_demonstrations_as_hdf5."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for k, v in attrs.items():
            data.attrs[k] = v
        for name, d in demos.items():
            g = data.create_group(name)
            for key in ("states", "actions"):
                if key in d:
                    g.create_dataset(key, data=d[key])
            if "model_file" in d:
                g.attrs["model_file"] = d["model_file"]
    return path


@pytest.fixture(scope="module")
def lift():
    return read_file(lift_demo_file())


@pytest.fixture(scope="module")
def replay(lift):
    """The Lift file replayed once (first STEPS steps of each demo at RES px); its source keeps the env."""
    src = make_source()
    tasks = src.tasks([str(lift_demo_file())])
    assert [t.options["demo"] for t in tasks] == ["demo_1", "demo_2", "demo_3"]  # one task per demo
    spec = src.spec(tasks[0])
    episodes = [e for t in tasks for e in src.episodes(t)]
    yield src, spec, episodes
    src.close()


def test_option_parsing_and_ordering():
    assert parse_cameras("agentview:third_person,robot0_eye_in_hand:wrist:wrist_cam") == (
        Camera("agentview", "agentview", "third_person"),
        Camera("robot0_eye_in_hand", "wrist_cam", "wrist"),
    )
    for bad in ("agentview", "agentview:side", "a:wrist,a:wrist", ""):
        with pytest.raises(ValueError, match="--cameras"):
            parse_cameras(bad)
    assert parse_resolution("256") == (256, 256) and parse_resolution("128x160") == (128, 160)
    with pytest.raises(ValueError, match="--resolution"):
        parse_resolution("0x4")
    assert sorted_demo_names(["demo_10", "demo_2", "mask", "demo_1"]) == ["demo_1", "demo_2", "demo_10"]
    assert unique_labels([Path("/a/x/lift/demo.hdf5"), Path("/b/y/lift/demo.hdf5")]) == [
        "x/lift/demo.hdf5",
        "y/lift/demo.hdf5",
    ]


def test_replayed_episodes(replay, lift):
    src, spec, episodes = replay
    assert spec.source == "robosuite" and spec.fps == 20.0 and spec.robot_type == "Panda"
    assert [(v.name, v.role, v.height, v.width) for v in spec.views] == [
        ("agentview", "third_person", RES, RES),
        ("robot0_eye_in_hand", "wrist", RES, RES),
    ]
    assert spec.state_names[:9] == (
        "robot0_eef_pos_x",
        "robot0_eef_pos_y",
        "robot0_eef_pos_z",
        "robot0_eef_quat_x",
        "robot0_eef_quat_y",
        "robot0_eef_quat_z",
        "robot0_eef_quat_w",
        "robot0_gripper_qpos_0",
        "robot0_gripper_qpos_1",
    )
    assert spec.state_names[9:] == tuple(f"robot0_joint_pos_{i}" for i in range(7))
    assert spec.action_names == ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
    assert [e.key for e in episodes] == [f"lift/demo.hdf5:demo_{i}" for i in (1, 2, 3)]
    env = src._held["env"]
    robot = env.robots[0]
    joints = 1 + np.asarray(robot._ref_joint_pos_indexes)  # flattened state = [time, qpos, qvel]
    grip = 1 + np.asarray(robot._ref_gripper_joint_pos_indexes)
    for ep in episodes:
        assert isinstance(ep, Episode)
        check_episode(ep, spec)
        demo = lift["demos"][ep.metadata["demo"]]
        for view in ("agentview", "robot0_eye_in_hand"):
            assert ep.images[view].dtype == np.uint8 and ep.images[view].shape == (STEPS, RES, RES, 3)
        assert ep.state.dtype == np.float32 and ep.state.shape == (STEPS, 16)
        np.testing.assert_array_equal(ep.action, demo["actions"][:STEPS].astype(np.float32))
        np.testing.assert_array_equal(ep.state[:, 9:], demo["states"][:STEPS, joints].astype(np.float32))
        np.testing.assert_array_equal(ep.state[:, 7:9], demo["states"][:STEPS, grip].astype(np.float32))
        quat_norm = np.linalg.norm(ep.state[:, 3:7].astype(np.float64), axis=1)
        np.testing.assert_allclose(quat_norm, 1.0, atol=1e-6)
        assert ep.instructions == ["lift the cube"] and ep.success is True
        assert (
            ep.metadata["recorded_steps"] == len(demo["actions"]) and ep.metadata["replayed_steps"] == STEPS
        )
        assert ep.images["agentview"].std() > 10  # a rendered scene, not a blank frame


def test_replay_fidelity(replay, lift):
    """Forced states are reproduced exactly; the state vector matches MuJoCo's own forward kinematics;
    the eef moves in the direction of the recorded OSC action taken from each state."""
    import mujoco

    from pipeline.sources.robosuite import replay as rr

    src, _, _ = replay
    env = src._held["env"]
    demo = lift["demos"]["demo_2"]
    states, actions = demo["states"], demo["actions"]
    rr.load_model(env, demo["model_file"])
    nq = env.sim.model.nq
    ref = mujoco.MjModel.from_xml_string(env.edit_model_xml(demo["model_file"]))  # independent model
    ref_data = mujoco.MjData(ref)
    vec = []
    for k in range(len(states)):
        rr.set_state(env, states[k])
        np.testing.assert_array_equal(env.sim.data.qpos, states[k][1 : 1 + nq])
        np.testing.assert_array_equal(env.sim.data.qvel, states[k][1 + nq :])
        vec.append(rr.state_vector(env))
        if k % 50 == 0:
            ref_data.qpos[:] = states[k][1 : 1 + nq]
            mujoco.mj_kinematics(ref, ref_data)
            np.testing.assert_allclose(vec[-1][:3], ref_data.site("gripper0_grip_site").xpos, atol=1e-12)
            w, x, y, z = ref_data.body("robot0_right_hand").xquat
            np.testing.assert_allclose(vec[-1][3:7], [x, y, z, w], atol=1e-12)
    vec = np.stack(vec)  # (T, 16)
    step = np.diff(vec[:, :3], axis=0)  # (T-1, 3) eef displacement from state k to k+1
    cmd = actions[:-1, :3]  # (T-1, 3) commanded translation delta at state k
    moving = np.linalg.norm(cmd, axis=1) > 0.3
    assert moving.sum() > 20
    cos = (step[moving] * cmd[moving]).sum(1) / (
        np.linalg.norm(step[moving], axis=1) * np.linalg.norm(cmd[moving], axis=1)
    )
    assert np.median(cos) > 0.95 and (cos > 0.5).mean() > 0.95
    assert np.linalg.norm(vec[-1, :3] - vec[0, :3]) > 0.1  # the arm travelled
    rr.set_state(env, states[0])
    assert not env._check_success()  # the cube starts on the table; the last state is a success (above)


def test_second_replay_is_byte_identical(replay):
    """Replaying demo_1 again (after the env has replayed other demos) gives the same bytes; the CLI test
    below compares a replay in a fresh env as well."""
    src, _, episodes = replay
    task = src.tasks([str(lift_demo_file())])[0]
    items = src.episodes(task)
    first = next(items)
    items.close()
    assert first.key == episodes[0].key
    for view, frames in episodes[0].images.items():
        assert first.images[view].tobytes() == frames.tobytes()
    assert first.state.tobytes() == episodes[0].state.tobytes()


def test_images_are_upright(replay, lift):
    """Ingested frames are the vertical mirror of robosuite's raw (OpenGL, bottom-up) render and match
    MuJoCo's own `mujoco.Renderer`, which returns rows top-to-bottom (it flips after reading pixels)."""
    import mujoco

    from pipeline.sources.robosuite import replay as rr

    src, _, episodes = replay
    env = src._held["env"]
    demo = lift["demos"]["demo_1"]
    rr.load_model(env, demo["model_file"])
    rr.set_state(env, demo["states"][0])
    renderer = mujoco.Renderer(env.sim.model._model, RES, RES)
    try:
        for view in ("agentview", "robot0_eye_in_hand"):
            img = episodes[0].images[view][0]  # (H, W, 3) as ingested
            raw = env.sim.render(camera_name=view, height=RES, width=RES)  # (H, W, 3) bottom-up
            np.testing.assert_array_equal(img, raw[::-1])
            renderer.update_scene(env.sim.data._data, camera=view)
            ref = renderer.render().astype(np.int16)  # (H, W, 3) upright, MuJoCo's scene defaults
            err_upright = np.abs(img.astype(np.int16) - ref).mean()
            err_mirrored = np.abs(img[::-1].astype(np.int16) - ref).mean()
            assert err_upright < 25 and err_upright < err_mirrored / 3, (view, err_upright, err_mirrored)
    finally:
        renderer.close()


def test_foreign_asset_paths_replay(replay, lift, tmp_path):
    """A model_file recorded elsewhere (absolute asset paths of another machine) still replays."""
    import mujoco

    src, _, episodes = replay
    demo = lift["demos"]["demo_1"]
    xml = re.sub(
        r'file="[^"]*/robosuite/models/assets/',
        'file="/mnt/other-machine/robosuite/models/assets/',
        demo["model_file"],
    )
    files = re.findall(r'file="([^"]+)"', xml)
    assert files and all(f.startswith("/mnt/other-machine/") and not os.path.exists(f) for f in files)
    with pytest.raises(ValueError):  # as recorded, MuJoCo cannot load it: the rewrite is what makes it work
        mujoco.MjModel.from_xml_string(xml)
    attrs = dict(lift["attrs"])
    attrs["problem_info"] = json.dumps({"language_instruction": "pick up the red cube"})
    path = write_file(tmp_path / "elsewhere" / "copy.hdf5", attrs, {"demo_1": {**demo, "model_file": xml}})
    (task,) = src.tasks([str(path)])
    (ep,) = list(src.episodes(task))
    assert isinstance(ep, Episode), ep
    assert ep.key == "elsewhere/copy.hdf5:demo_1" and ep.instructions == ["pick up the red cube"]
    for view, frames in episodes[0].images.items():
        np.testing.assert_array_equal(ep.images[view], frames)


def test_bad_files_raise(tmp_path, lift):
    src = make_source(limit_steps=1)
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(BadEpisode, match=r"junk\.hdf5: episode -: .*not an HDF5 file"):
        src.tasks([str(junk)])
    with pytest.raises(BadEpisode, match="no such file"):
        src.tasks([str(tmp_path / "missing.hdf5")])
    demo = {"demo_1": lift["demos"]["demo_1"]}
    cases = {
        "no_data.hdf5": (None, "'data'"),
        "no_env_info.hdf5": ({"env": "Lift"}, "'data.attrs.env_info'"),
        "bad_json.hdf5": ({"env_info": "{not json"}, "'data.attrs.env_info'.*not valid JSON"),
        "bad_env.hdf5": (
            {"env_info": json.dumps({"env_name": "NoSuchEnv", "robots": "Panda"})},
            "'env_info.env_name'.*NoSuchEnv",
        ),
    }
    for name, (attrs, pattern) in cases.items():
        if attrs is None:
            with h5py.File(tmp_path / name, "w") as f:
                f.create_group("other")
        else:
            write_file(tmp_path / name, attrs, demo)
        (task,) = src.tasks([str(tmp_path / name)])
        with pytest.raises(BadEpisode, match=re.escape(name) + ".*episode -: key " + pattern):
            src.spec(task)
        with pytest.raises(BadEpisode, match=re.escape(name)):
            list(src.episodes(task))


def test_bad_demos_are_yielded_in_order(replay, tmp_path, lift):
    good = lift["demos"]["demo_1"]
    nan_actions = good["actions"].copy()
    nan_actions[3, 2] = np.nan
    inf_states = good["states"].copy()
    inf_states[7, 4] = np.inf
    demos = {
        "demo_1": {"actions": good["actions"], "model_file": good["model_file"]},
        "demo_2": {**good, "actions": nan_actions},
        "demo_3": {**good, "actions": good["actions"][:-1]},
        "demo_4": {"states": good["states"], "actions": good["actions"]},
        "demo_10": {"states": good["states"], "model_file": good["model_file"]},
        "demo_5": good,
        "demo_6": {**good, "states": inf_states},
        "demo_7": {**good, "states": good["states"][:, :-1]},
    }
    path = write_file(tmp_path / "bad" / "demos.hdf5", lift["attrs"], demos)
    src = replay[0]
    items = [e for t in src.tasks([str(path)]) for e in src.episodes(t)]
    expected = [
        ("demo_1", "states", "dataset missing"),
        ("demo_2", "actions", "non-finite value nan at step 3, dim 2"),
        ("demo_3", "actions", f"{len(good['actions']) - 1} actions != {len(good['states'])} states"),
        ("demo_4", "model_file", "missing"),
        ("demo_5", None, None),
        ("demo_6", "states", "non-finite value inf at step 7, dim 4"),
        ("demo_7", "states", "state width 31 != 1+nq+nv(+na) = 32"),
        ("demo_10", "actions", "dataset missing"),
    ]
    assert len(items) == len(expected)
    for item, (demo, key, text) in zip(items, expected, strict=True):
        if key is None:
            assert isinstance(item, Episode) and item.key == f"bad/demos.hdf5:{demo}" and item.length == STEPS
            continue
        assert isinstance(item, BadEpisode), item
        assert (item.file, item.episode, item.key) == (str(path), demo, key)
        assert text in item.message and str(path) in str(item) and demo in str(item)


def test_cli_ingest_reads_back_windows(replay, lift, tmp_path):
    from pipeline.cli import main
    from pipeline.loader import WindowDataset

    _, _, episodes = replay
    out = tmp_path / "lift_ds"
    rc = main(
        [
            "ingest",
            "robosuite",
            str(lift_demo_file()),
            "--out",
            str(out),
            "--limit-steps",
            "4",
            "--resolution",
            str(RES),
            "--image-encoding",
            "raw",
            "--no-progress",
        ]
    )
    assert rc == 0
    ds = WindowDataset(str(out), horizon=8)
    assert len(ds) == 3 * 4
    item = ds[4 + 2]  # episode demo_2, frame 2
    assert (item["episode_index"], item["frame_index"]) == (1, 2) and item["task"] == "lift the cube"
    np.testing.assert_array_equal(
        item["action"][:2].numpy(), lift["demos"]["demo_2"]["actions"][2:4].astype(np.float32)
    )
    assert item["action_is_pad"].tolist() == [False, False] + [True] * 6
    np.testing.assert_array_equal(item["observation.state"].numpy(), episodes[1].state[2])
    # A replay in a fresh env (the CLI's own source) renders the same bytes as the module's replay.
    for index in range(len(ds)):
        item = ds[index]
        ep, t = episodes[item["episode_index"]], item["frame_index"]
        for view in ("agentview", "robot0_eye_in_hand"):
            assert item[f"observation.images.{view}"].numpy().tobytes() == ep.images[view][t].tobytes()
    descriptor = json.loads((out / "dataset.json").read_text())
    assert descriptor["spec"]["fps"] == 20.0 and "img[::-1]" in descriptor["spec"]["notes"]["images"]
