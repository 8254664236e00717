"""A LeRobot v3 DROID-layout dataset written with lerobot's own LeRobotDataset.create/add_frame/save_episode
(the lerobot/droid_1.0.1 feature names, image storage to keep it quick) -> DroidSource."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _droid_fixtures import droid_args, droid_path, pattern_frame

from pipeline.sources.base import BadEpisode
from pipeline.sources.droid import DroidSource, detect_format

S = 16
VIEWS = ("exterior_1_left", "exterior_2_left", "wrist_left")


def _features(with_subkeys: bool = True) -> dict:
    f = {
        f"observation.images.{v}": {
            "dtype": "image",
            "shape": (S, S, 3),
            "names": ["height", "width", "channel"],
        }
        for v in VIEWS
    }
    f["observation.state"] = {"dtype": "float32", "shape": (8,), "names": None}
    f["action"] = {"dtype": "float32", "shape": (8,), "names": None}
    if with_subkeys:
        for k, d in (("joint_position", 7), ("cartesian_position", 6), ("gripper_position", 1)):
            f[f"observation.state.{k}"] = {"dtype": "float32", "shape": (d,), "names": None}
        for k, d in (
            ("joint_velocity", 7),
            ("joint_position", 7),
            ("cartesian_position", 6),
            ("gripper_position", 1),
        ):
            f[f"action.{k}"] = {"dtype": "float32", "shape": (d,), "names": None}
        f["language_instruction_2"] = {"dtype": "string", "shape": (1,), "names": None}
        f["file_path"] = {"dtype": "string", "shape": (1,), "names": None}
    return f


def write_lerobot(root, with_subkeys=True, lengths=(4, 3)):
    """Two episodes (a success and a failure) with every DROID sub-key; returns the frames written."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(0)
    ds = LeRobotDataset.create(
        repo_id="test/droid",
        fps=15,
        features=_features(with_subkeys),
        root=root,
        robot_type="franka",
        use_videos=False,
    )
    truth = []
    for e, T in enumerate(lengths):
        outcome = "success" if e == 0 else "failure"
        rows = []
        for t in range(T):
            row = {
                f"observation.images.{v}": pattern_frame(e * 100 + t * 3 + i, S, S)
                for i, v in enumerate(VIEWS)
            }
            row["observation.state"] = rng.standard_normal(8).astype(np.float32)
            row["action"] = rng.standard_normal(8).astype(np.float32)
            if with_subkeys:
                for k, d in (("joint_position", 7), ("cartesian_position", 6), ("gripper_position", 1)):
                    row[f"observation.state.{k}"] = rng.standard_normal(d).astype(np.float32)
                for k, d in (
                    ("joint_velocity", 7),
                    ("joint_position", 7),
                    ("cartesian_position", 6),
                    ("gripper_position", 1),
                ):
                    row[f"action.{k}"] = rng.standard_normal(d).astype(np.float32)
                row["language_instruction_2"] = f"alt {e}"
                row["file_path"] = droid_path("ILIAD", outcome, "2023-07-12", f"ts{e}")
            row["task"] = f"task {e}"
            ds.add_frame(dict(row))
            rows.append(row)
        ds.save_episode()
        truth.append(rows)
    ds.finalize()
    return truth


@pytest.fixture(scope="module")
def lerobot_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr") / "droid_1.0.1"
    return root, write_lerobot(root)


def _run(root, **over):
    source = DroidSource(droid_args(**over))
    good, bad, specs = [], [], []
    for task in source.tasks([str(root)]):
        specs.append(source.spec(task))
        for item in source.episodes(task):
            (bad if isinstance(item, BadEpisode) else good).append(item)
    return source, good, bad, specs


def test_lerobot_v3_values_views_language(lerobot_root):
    root, truth = lerobot_root
    assert detect_format([str(root)]) == "lerobot"
    source, good, bad, specs = _run(root)
    assert source.tasks([str(root)])[0].task_id == "lerobot-droid_1.0.1-chunk-000"
    assert not bad and [e.key for e in good] == ["episode_000000"]  # the failure is filtered by file_path
    ep, rows = good[0], truth[0]
    want_state = np.stack(
        [
            np.concatenate([r["observation.state.joint_position"], r["observation.state.gripper_position"]])
            for r in rows
        ]
    )
    want_action = np.stack(
        [np.concatenate([r["action.joint_velocity"], r["action.gripper_position"]]) for r in rows]
    )
    assert np.array_equal(ep.state, want_state) and np.array_equal(ep.action, want_action)
    for v in VIEWS:
        assert np.array_equal(
            ep.images[v], np.stack([r[f"observation.images.{v}"] for r in rows])
        )  # PNG lossless
    assert [(v.name, v.role, v.height) for v in specs[0].views] == [
        ("exterior_1_left", "third_person", S),
        ("exterior_2_left", "third_person", S),
        ("wrist_left", "wrist", S),
    ]
    assert ep.instructions == ["task 0", "alt 0"]


def test_lerobot_spaces_failures_and_annotations(lerobot_root, tmp_path):
    root, truth = lerobot_root
    ann = tmp_path / "a.json"
    ann.write_text(json.dumps({"1": {"language_instruction1": "annotated"}}))
    _, good, _, _ = _run(
        root,
        include_failures=True,
        state_space="cartesian",
        action_space="cartesian_position",
        annotations=str(ann),
    )
    assert [e.success for e in good] == [True, False]
    rows = truth[1]
    assert np.array_equal(
        good[1].state[:, :6], np.stack([r["observation.state.cartesian_position"] for r in rows])
    )
    assert np.array_equal(good[1].action[:, :6], np.stack([r["action.cartesian_position"] for r in rows]))
    assert good[1].instructions == ["annotated", "task 1", "alt 1"]


def test_lerobot_column_overrides_and_missing_column(lerobot_root):
    root, truth = lerobot_root
    _, good, _, _ = _run(root, lerobot_state_key="observation.state", lerobot_action_key="action")
    assert np.array_equal(good[0].state, np.stack([r["observation.state"] for r in truth[0]]))
    assert np.array_equal(good[0].action, np.stack([r["action"] for r in truth[0]]))
    with pytest.raises(BadEpisode) as info:
        _run(root, lerobot_action_key="action.joint_torque")
    assert info.value.key == "action.joint_torque" and "missing" in info.value.message


def test_lerobot_v21_refused_with_converter_hint(tmp_path):
    root = tmp_path / "old"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "features": {}}))
    with pytest.raises(BadEpisode) as info:
        _run(root)
    assert info.value.key == "codebase_version" and "convert_dataset_v21_to_v30" in info.value.message
