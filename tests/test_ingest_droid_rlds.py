"""DROID RLDS shards written with the tfrecord package's writer (TFDS flat layout) -> DroidSource."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from _droid_fixtures import RLDS_VIEWS, droid_args, droid_path, jpeg, pattern_frame, rlds_episode, write_rlds

from pipeline.sources.base import BadEpisode, Episode
from pipeline.sources.droid import DroidSource, detect_format
from pipeline.sources.droid import rlds as droid_rlds


def _run(src, **over) -> tuple[DroidSource, list[Episode], list[BadEpisode]]:
    source = DroidSource(droid_args(**over))
    good, bad = [], []
    for task in source.tasks([str(src)]):
        source.spec(task)
        for item in source.episodes(task):
            (bad if isinstance(item, BadEpisode) else good).append(item)
    return source, good, bad


@pytest.fixture
def shard(tmp_path):
    rng = np.random.default_rng(0)
    eps = [
        rlds_episode(
            rng,
            5,
            file_path=droid_path("ILIAD", "success", "2023-07-12", "Wed_Jul_12_15:06:22_2023"),
            lang=("pick the cup", "grab the cup", "pick the cup"),
            seed=1,
        ),
        rlds_episode(
            rng, 4, file_path=droid_path("ILIAD", "failure", "2023-07-12", "Wed_Jul_12_16:00:00_2023"), seed=2
        ),
        rlds_episode(
            rng,
            6,
            file_path=droid_path("AUTOLab", "success", "2023-08-01", "Tue_Aug__1_10:00:00_2023"),
            lang=("", "", ""),
            seed=3,
        ),
    ]
    path = write_rlds(tmp_path / "droid" / "1.0.1" / "droid-train.tfrecord-00000-of-00002", eps)
    return path, eps


def test_exact_values_jpeg_passthrough_and_views(shard):
    path, eps = shard
    assert detect_format([str(path.parent)]) == "rlds"
    source, good, bad = _run(path.parent)
    assert not bad and [e.key for e in good] == [f"{path.name}:0", f"{path.name}:2"]  # failure filtered
    spec = source.spec(source.tasks([str(path.parent)])[0])
    assert [(v.name, v.role, v.height, v.width) for v in spec.views] == [
        ("exterior_1_left", "third_person", 24, 32),
        ("exterior_2_left", "third_person", 24, 32),
        ("wrist_left", "wrist", 24, 32),
    ]
    for ep, src in zip(good, (eps[0], eps[2]), strict=True):
        raw = src["raw"]
        want_state = np.concatenate(
            [raw["observation/joint_position"], raw["observation/gripper_position"]], 1
        )
        want_action = np.concatenate(
            [raw["action_dict/joint_velocity"], raw["action_dict/gripper_position"]], 1
        )
        assert ep.state.dtype == np.float32 and np.array_equal(ep.state, want_state.astype(np.float32))
        assert np.array_equal(ep.action, want_action.astype(np.float32))
        assert ep.images["exterior_1_left"] == raw["exterior_image_1_left"]  # bytes passed through
        assert ep.images["exterior_2_left"] == raw["exterior_image_2_left"]
        assert ep.images["wrist_left"] == raw["wrist_image_left"]
        assert ep.success
    assert good[0].instructions == ["pick the cup", "grab the cup"]
    assert good[1].instructions == [""] and good[1].metadata["unlabelled"]
    assert good[0].metadata["file_path"].endswith("Wed_Jul_12_15:06:22_2023/trajectory.h5")
    assert len(good[0].metadata["extrinsics_exterior_1_left"]) == 6


def test_spaces_failures_unlabelled_limit(shard):
    path, eps = shard
    _, good, _ = _run(
        path,
        state_space="cartesian",
        action_space="cartesian_position",
        include_failures=True,
        drop_unlabelled=True,
    )
    assert [e.key.rsplit(":", 1)[1] for e in good] == ["0", "1"]
    assert not good[1].success
    raw = eps[1]["raw"]
    assert np.array_equal(
        good[1].state,
        np.concatenate(
            [raw["observation/cartesian_position"], raw["observation/gripper_position"]], 1
        ).astype(np.float32),
    )
    assert np.array_equal(
        good[1].action,
        np.concatenate(
            [raw["action_dict/cartesian_position"], raw["action_dict/gripper_position"]], 1
        ).astype(np.float32),
    )
    _, good, _ = _run(path, action_space="joint_position", include_failures=True, limit_episodes=2)
    assert len(good) == 2
    assert np.array_equal(
        good[0].action[:, :7], eps[0]["raw"]["action_dict/joint_position"].astype(np.float32)
    )


def test_annotations_and_idle_ranges(shard, tmp_path):
    path, eps = shard
    ann = tmp_path / "ann.json"
    ann.write_text(
        json.dumps(
            {
                "AUTOLab/success/2023-08-01/Tue_Aug__1_10:00:00_2023": {
                    "language_instruction1": "wipe the table",
                    "language_instruction2": "clean it",
                }
            }
        )
    )
    idle = tmp_path / "ranges.json"
    fp = droid_path("ILIAD", "success", "2023-07-12", "Wed_Jul_12_15:06:22_2023")
    fp2 = droid_path("AUTOLab", "success", "2023-08-01", "Tue_Aug__1_10:00:00_2023")
    idle.write_text(
        json.dumps({f"{fp.rsplit('/', 1)[0]}/recordings/MP4--{fp}": [[0, 2], [3, 5]], f"x--{fp2}": [[1, 6]]})
    )
    _, good, bad = _run(path, annotations=str(ann), idle_ranges=str(idle))
    assert not bad
    assert [e.key.split(":", 1)[1] for e in good] == ["0@0-2", "0@3-5", "2@1-6"]
    raw = eps[0]["raw"]
    assert np.array_equal(good[1].state[:, :7], raw["observation/joint_position"][3:5].astype(np.float32))
    assert good[1].images["wrist_left"] == raw["wrist_image_left"][3:5]
    assert good[1].metadata["source_range"] == [3, 5]
    assert good[2].instructions == ["wipe the table", "clean it"]


def test_decode_jpeg_option(shard):
    path, eps = shard
    _, good, _ = _run(path, decode_jpeg=True)
    frames = good[0].images["wrist_left"]
    assert frames.shape == (5, 24, 32, 3) and frames.dtype == np.uint8
    import cv2

    ref = cv2.imdecode(np.frombuffer(eps[0]["raw"]["wrist_image_left"][0], np.uint8), cv2.IMREAD_COLOR)[
        :, :, ::-1
    ]
    assert np.array_equal(frames[0], ref)


def test_single_step_episode_bytes_list_of_one(tmp_path):
    """A one-step episode has bytes_lists of length 1 (the tfrecord reader API returns bare bytes there)."""
    rng = np.random.default_rng(1)
    ep = rlds_episode(
        rng, 1, file_path=droid_path("RAIL", "success", "2023-09-01", "Fri_Sep__1_09:00:00_2023")
    )
    path = write_rlds(tmp_path / "droid_100-train.tfrecord-00000-of-00001", [ep])
    from tfrecord.reader import tfrecord_loader

    bare = next(iter(tfrecord_loader(str(path), None)))["steps/observation/wrist_image_left"]
    assert isinstance(droid_rlds.bytes_list(bare), list) and droid_rlds.bytes_list(bare)[0][:2] == b"\xff\xd8"
    _, good, bad = _run(path)
    assert not bad and good[0].images["wrist_left"] == ep["raw"]["wrist_image_left"]


def test_features_json_gives_view_sizes(shard):
    path, _ = shard
    image = {
        "pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
        "image": {"shape": {"dimensions": ["24", "32", "3"]}, "dtype": "uint8", "encodingFormat": "jpeg"},
    }
    obs = dict.fromkeys(RLDS_VIEWS, image)
    doc = {
        "featuresDict": {
            "features": {
                "steps": {
                    "sequence": {
                        "feature": {
                            "featuresDict": {"features": {"observation": {"featuresDict": {"features": obs}}}}
                        }
                    }
                }
            }
        }
    }
    (path.parent / "features.json").write_text(json.dumps(doc))
    flat = droid_rlds.read_features_json(path)
    assert flat["steps/observation/wrist_image_left"]["shape"] == [24, 32, 3]
    image["image"]["shape"]["dimensions"] = ["48", "64", "3"]  # declared size differs from the JPEGs
    (path.parent / "features.json").write_text(json.dumps(doc))
    _, good, bad = _run(path)
    assert (
        not good
        and bad[0].key == "steps/observation/exterior_image_1_left"
        and "expected 48x64" in bad[0].message
    )


def _corrupt_episode(tmp_path, name, mutate):
    rng = np.random.default_rng(2)
    fp = droid_path("ILIAD", "success", "2023-07-12", "Wed_Jul_12_15:06:22_2023")
    eps = [rlds_episode(rng, 4, file_path=fp, seed=s) for s in range(2)]
    mutate(eps[0]["feats"])
    return write_rlds(tmp_path / name, eps)


@pytest.mark.parametrize(
    "mutate,key,words",
    [
        (
            lambda f: f.pop("steps/observation/wrist_image_left"),
            "steps/observation/wrist_image_left",
            "missing",
        ),
        (lambda f: f.pop("steps/action_dict/joint_velocity"), "steps/action_dict/joint_velocity", "missing"),
        (
            lambda f: f.__setitem__("steps/observation/joint_position", (np.zeros(21), "float")),
            "steps/observation/joint_position",
            "expected 4 steps",
        ),
        (
            lambda f: f.__setitem__(
                "steps/observation/exterior_image_2_left", ([jpeg(pattern_frame(0))] * 3, "byte")
            ),
            "steps/observation/exterior_image_2_left",
            "3 images",
        ),
        (
            lambda f: f.__setitem__(
                "steps/observation/wrist_image_left", ([b"\x89PNG\r\n\x1a\n" + b"0" * 20] * 4, "byte")
            ),
            "steps/observation/wrist_image_left",
            "not JPEG",
        ),
        (  # JPEG's start marker, then no readable header
            lambda f: f.__setitem__(
                "steps/observation/wrist_image_left", ([b"\xff\xd8" + b"\x00" * 30] * 4, "byte")
            ),
            "steps/observation/wrist_image_left",
            "unreadable JPEG",
        ),
        (
            lambda f: f.__setitem__(
                "steps/observation/gripper_position", (np.array([0.1, np.nan, 0.2, 0.3]), "float")
            ),
            "steps/observation/gripper_position",
            "non-finite",
        ),
        (
            lambda f: f.__setitem__(
                "steps/action_dict/gripper_position", (np.array([0.1, 0.2, np.inf, 0.3]), "float")
            ),
            "steps/action_dict/gripper_position",
            "non-finite",
        ),
    ],
)
def test_bad_episode_named_and_next_one_kept(tmp_path, mutate, key, words):
    path = _corrupt_episode(tmp_path, "droid-train.tfrecord-00001-of-00002", mutate)
    _, good, bad = _run(path)
    assert len(bad) == 1 and len(good) == 1
    err = bad[0]
    assert (err.file, err.episode, err.key) == (str(path), f"{path.name}:0", key)
    assert words in err.message and path.name in str(err)
    assert good[0].key == f"{path.name}:1"


def test_bad_crc_and_truncation(tmp_path):
    path = _corrupt_episode(tmp_path, "droid-train.tfrecord-00000-of-00001", lambda f: None)
    data = bytearray(path.read_bytes())
    (length,) = struct.unpack("<Q", data[:8])
    flipped = bytearray(data)
    flipped[12 + length // 2] ^= 0xFF  # inside record 0's data
    p1 = tmp_path / "crc.tfrecord"
    p1.write_bytes(flipped)
    _, good, bad = _run(p1)
    assert [(b.episode, b.key) for b in bad] == [("record 0", "tfrecord.data_crc")] and len(good) == 1
    header = bytearray(data)
    header[0] ^= 0x01  # length no longer matches its CRC
    p2 = tmp_path / "len.tfrecord"
    p2.write_bytes(header)
    with pytest.raises(BadEpisode) as info:  # nothing in the file is readable: a whole-file error
        _run(p2)
    assert (info.value.file, info.value.episode, info.value.key) == (
        str(p2),
        "record 0",
        "tfrecord.length_crc",
    )
    p3 = tmp_path / "trunc.tfrecord"
    p3.write_bytes(data[: len(data) - 100])  # record 1 cut short
    _, good, bad = _run(p3)
    assert [(b.episode, b.key) for b in bad] == [("record 1", "tfrecord.data")] and len(good) == 1
    assert "truncated" in bad[0].message
    with pytest.raises(BadEpisode, match="truncated"):
        droid_rlds.count_records(str(p3))


def test_the_rlds_reader_does_not_import_torch():
    """Every ingest worker imports the source: `tfrecord/__init__` would import torch (seconds per worker) for
    a module that needs only the Example protobuf. A later `import tfrecord` reuses the same module."""
    import subprocess
    import sys

    code = (
        "import sys; import pipeline.ingest, pipeline.sources.droid.rlds as r;"
        "assert 'torch' not in sys.modules, 'torch imported';"
        "import tfrecord; from tfrecord import example_pb2;"
        "assert example_pb2 is r.example_pb2; print('ok')"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-2000:]
