"""ROS bags (ROS 1, ROS 2 sqlite3 / mcap, bare JSON MCAP; written by rosbags and mcap) -> RosbagSource / CLI.

The synchronised result is checked exactly against a grid computed here from the known message times with
a plain loop (latest stamp at or before each frame time, within max_age_s), not with the code under test.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import simplejpeg
from _rosbag_fixtures import (
    JOINTS_IN_BAG,
    TOPIC_MAP,
    jpeg,
    make_recording,
    pattern,
    strip_definitions,
    write_json_mcap,
    write_msg_dir,
    write_partial_mcap,
    write_ros1,
    write_ros2,
    write_topic_map,
)

from pipeline.cli import main
from pipeline.dataset import ShardedDataset
from pipeline.sources.base import BadEpisode
from pipeline.sources.rosbag import RosbagIngestOptions, RosbagSource

NS = 10**9
WRITERS = {
    "ros1": lambda d, rec: write_ros1(d / "run.bag", rec),
    "ros2_sqlite3": lambda d, rec: write_ros2(d / "run_db3", rec, "sqlite3"),
    "ros2_mcap": lambda d, rec: write_ros2(d / "run_mcap", rec, "mcap"),
    "bare_db3": lambda d, rec: next(write_ros2(d / "bare", rec, "sqlite3").glob("*.db3")),
    "bare_mcap": lambda d, rec: next(write_ros2(d / "bare", rec, "mcap").glob("*.mcap")),
    "json_mcap": lambda d, rec: write_json_mcap(d / "run.mcap", rec),
}
HEADERLESS = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/String")


def stamps(rec, topic, mode="header"):
    t = rec[topic]
    return [m.receive if mode == "receive" or t.msgtype in HEADERLESS else m.stamp for m in t.messages]


def latest(times, t, lo=0, hi=None):
    """Index of the last stamp <= t among times[lo:hi] (-1 when none), by a plain scan."""
    best = -1
    for i in range(lo, len(times) if hi is None else hi):
        if times[i] <= t and (best < 0 or times[i] >= times[best]):
            best = i
    return best


def expected_episode(rec, topic_map, start=None, stop=None, mode="header"):
    """Hand-computed sync: grid frames (over the overlap of the synchronised topics inside [start, stop)),
    kept frames, per-feature message indices, stamps and drop counts."""
    default = topic_map.get("max_age_s", 0.1)
    feats = [
        (f"images.{c['view']}", topic, c.get("max_age_s", default), 0)
        for topic, c in topic_map["cameras"].items()
    ]
    state = topic_map["state"] if isinstance(topic_map["state"], list) else [topic_map["state"]]
    feats += [(f"state:{p['topic']}", p["topic"], p.get("max_age_s", default), 0) for p in state]
    action = topic_map.get("action") or []
    action = action if isinstance(action, list) else [action]
    feats += [(f"action:{p['topic']}", p["topic"], p.get("max_age_s", default), 0) for p in action]
    if not action:
        feats += [("action:next_state", p["topic"], p.get("max_age_s", default), 1) for p in state]
    lo_t = -(2**62) if start is None else start
    hi_t = 2**62 if stop is None else stop
    inside = {}  # topic -> (first, last) message positions inside [start, stop) of the stamp-sorted list
    for _, topic, _, _ in feats:
        times = stamps(rec, topic, mode)
        idx = [i for i, s in enumerate(times) if lo_t <= s < hi_t]
        inside[topic] = (min(idx, key=lambda i: (times[i], i)), max(idx, key=lambda i: (times[i], i)))
    first = max(stamps(rec, t, mode)[inside[t][0]] for _, t, _, shift in feats if shift == 0)
    last = min(stamps(rec, t, mode)[inside[t][1]] for _, t, _, shift in feats if shift == 0)
    if "reference" in topic_map:  # one frame per reference stamp inside the segment and the overlap
        ref = stamps(rec, topic_map["reference"], mode)
        grid = sorted({s for s in ref if lo_t <= s < hi_t and first <= s <= last})
    else:
        grid, k = [], 0
        while first + round(k * NS / topic_map["fps"]) <= last:
            grid.append(first + round(k * NS / topic_map["fps"]))
            k += 1
    kept, index, dropped = [], {f[0]: [] for f in feats}, {f[0]: 0 for f in feats}
    chosen_stamps, ages, dropped_frames = {f[0]: [] for f in feats}, {f[0]: [] for f in feats}, []
    for g in range(len(grid)):
        chosen, ok = {}, True
        for name, topic, age, shift in feats:
            times = stamps(rec, topic, mode)
            if g + shift >= len(grid):
                dropped[name] += 1
                ok = False
                continue
            t = grid[g + shift]
            i = latest(times, t, *_bounds(times, lo_t, hi_t))
            if i < 0 or t - times[i] > round(age * NS):
                dropped[name] += 1
                ok = False
            chosen[name] = (i, t)
        if ok:
            kept.append(grid[g])
            for name, (i, t) in chosen.items():
                index[name].append(i)
                topic = next(tp for n, tp, _, _ in feats if n == name)
                chosen_stamps[name].append(stamps(rec, topic, mode)[i])
                ages[name].append(t - stamps(rec, topic, mode)[i])
        else:
            dropped_frames.append(g)
    return {
        "grid": grid,
        "kept": kept,
        "index": index,
        "dropped": dropped,
        "dropped_frames": dropped_frames,
        "stamp_ns": chosen_stamps,
        "age_ns": ages,
    }


def _bounds(times, lo_t, hi_t):
    """Positions [lo, hi) of the messages inside [lo_t, hi_t) (the fixtures' stamps are sorted in order)."""
    idx = [i for i, s in enumerate(times) if lo_t <= s < hi_t]
    return (idx[0], idx[-1] + 1) if idx else (0, 0)


def run_source(paths, topic_map_path, **over):
    opts = RosbagIngestOptions(srcs=("-",), out="-", topics=str(topic_map_path), **over)
    source = RosbagSource(opts)
    specs, good, bad = [], [], []
    for task in source.tasks([str(p) for p in paths]):
        specs.append(source.spec(task))
        for item in source.episodes(task):
            (bad if isinstance(item, BadEpisode) else good).append(item)
    return specs, good, bad


def check_against_truth(ep, rec, want):
    """State, action, images and report of one episode equal the hand-computed sync."""
    assert ep.metadata["report"]["grid_frames"] == len(want["grid"])
    assert ep.metadata["report"]["kept"] == len(want["kept"]) == ep.length
    assert ep.metadata["report"]["dropped"] == want["dropped"]
    assert ep.metadata["report"]["dropped_frames"] == want["dropped_frames"]
    assert ep.metadata["first_frame_ns"] == want["kept"][0]
    assert ep.timestamps_ns.dtype == np.int64 and ep.timestamps_ns.tolist() == want["kept"]
    for name, feature in ep.metadata["report"]["features"].items():
        assert (feature["stamp_ns"], feature["age_ns"]) == (want["stamp_ns"][name], want["age_ns"][name]), (
            name
        )
    js = rec["/joint_states"].messages
    cols = [JOINTS_IN_BAG.index(j) for j in ("shoulder", "elbow", "wrist")]
    want_state = np.array([js[i].value[cols] for i in want["index"]["state:/joint_states"]], np.float32)
    np.testing.assert_array_equal(ep.state, want_state)
    arm = [rec["/arm_cmd"].messages[i].value for i in want["index"]["action:/arm_cmd"]]
    grip = [rec["/gripper_cmd"].messages[i].value[:1] for i in want["index"]["action:/gripper_cmd"]]
    np.testing.assert_array_equal(ep.action, np.concatenate([arm, grip], 1).astype(np.float32))
    for view, topic in (("front", "/cam/front/image_raw"), ("side", "/cam/side/image_raw")):
        frames = [rec[topic].messages[i].value for i in want["index"][f"images.{view}"]]
        np.testing.assert_array_equal(ep.images[view], np.stack(frames))
    wrist = [
        jpeg(rec["/cam/wrist/image_raw/compressed"].messages[i].value) for i in want["index"]["images.wrist"]
    ]
    if isinstance(ep.images["wrist"], list):  # JPEG passthrough: the bag's bytes, unchanged
        assert ep.images["wrist"] == wrist
    else:  # --decode-jpeg
        frames = [simplejpeg.decode_jpeg(data, colorspace="RGB") for data in wrist]
        np.testing.assert_array_equal(ep.images["wrist"], np.stack(frames))
    assert ep.instructions == ["pick up the red cube"]


@pytest.fixture(scope="module")
def recording():
    return make_recording(seed=3)


@pytest.mark.parametrize("fmt", list(WRITERS))
def test_sync_equals_hand_computed_grid(fmt, recording, tmp_path):
    bag = WRITERS[fmt](tmp_path, recording)
    specs, good, bad = run_source([bag], write_topic_map(tmp_path / "map.yaml"))
    assert not bad and len(good) == 1
    spec, ep = specs[0], good[0]
    assert spec.fps == 10.0 and spec.robot_type == "test_arm"
    assert spec.state_names == ("shoulder", "elbow", "wrist")
    assert spec.action_names == ("cmd_shoulder", "cmd_elbow", "cmd_wrist", "position")
    assert [(v.name, v.role, v.height, v.width) for v in spec.views] == [
        ("front", "third_person", 16, 24),
        ("side", "third_person", 16, 24),
        ("wrist", "wrist", 16, 24),
    ]
    assert spec.notes["action"] == "topic" and spec.notes["stamp"] == "header"
    want = expected_episode(recording, TOPIC_MAP)
    assert 0 < len(want["kept"]) < len(want["grid"])  # the side camera's gap drops frames
    assert want["dropped"]["images.side"] >= 3
    check_against_truth(ep, recording, want)
    assert ep.metadata["reader"] == ("mcap" if fmt == "json_mcap" else "rosbags")


def test_receive_stamps(recording, tmp_path):
    """--stamp receive: the grid and the sampling use the bag's receive times (1-4 ms after the stamps)."""
    bag = write_ros2(tmp_path / "run", recording, "sqlite3")
    specs, good, _ = run_source(
        [bag], write_topic_map(tmp_path / "map.yaml"), stamp="receive", decode_jpeg=True
    )
    assert isinstance(good[0].images["wrist"], np.ndarray) and specs[0].notes["images"] == "decoded RGB"
    assert specs[0].notes["stamp"] == "receive"
    want = expected_episode(recording, TOPIC_MAP, mode="receive")
    assert (
        want["stamp_ns"]["images.front"] != expected_episode(recording, TOPIC_MAP)["stamp_ns"]["images.front"]
    )
    check_against_truth(good[0], recording, want)


def test_reference_topic_next_state_and_split_topic(recording, tmp_path):
    """One frame per front-camera message; action = the next frame's state; episodes split by a topic."""
    rec = copy.deepcopy(recording)
    from _rosbag_fixtures import Message, Topic

    split_at = [rec["/cam/front/image_raw"].messages[0].stamp, rec["/cam/front/image_raw"].messages[9].stamp]
    rec["/episode_start"] = Topic("std_msgs/msg/String", [Message(t, t, "start") for t in split_at])
    bag = write_ros2(tmp_path / "bag", rec, "mcap")
    tmap = {k: v for k, v in TOPIC_MAP.items() if k not in ("fps", "action")}
    tmap |= {"reference": "/cam/front/image_raw", "split_topic": "/episode_start"}
    tmap["cameras"] = {k: v for k, v in TOPIC_MAP["cameras"].items() if k != "/cam/side/image_raw"}
    specs, good, bad = run_source([bag], write_topic_map(tmp_path / "map.yaml", tmap))
    assert not bad and len(good) == 2
    front = stamps(rec, "/cam/front/image_raw")
    median = float(np.median(np.diff(front)))
    assert specs[0].fps == round(NS / median, 2)
    assert specs[0].notes["action"] == "next_state" and specs[0].action_names == specs[0].state_names
    cols = [JOINTS_IN_BAG.index(j) for j in ("shoulder", "elbow", "wrist")]
    js = rec["/joint_states"].messages
    every = [
        s
        for t in ("/cam/front/image_raw", "/cam/wrist/image_raw/compressed", "/joint_states")
        for s in stamps(rec, t)
    ]
    bounds = [(split_at[0], split_at[1]), (split_at[1], max(every) + 1)]  # the last: to the last stamp
    for ep, (lo, hi) in zip(good, bounds, strict=True):
        want = expected_episode(rec, tmap, start=lo, stop=hi)
        assert ep.metadata["report"]["grid_frames"] == len(want["grid"])
        assert ep.metadata["report"]["dropped"] == want["dropped"]
        assert want["dropped"]["action:next_state"] >= 1  # the last frame has no next state
        np.testing.assert_array_equal(
            ep.state, np.array([js[i].value[cols] for i in want["index"]["state:/joint_states"]], np.float32)
        )
        np.testing.assert_array_equal(
            ep.action, np.array([js[i].value[cols] for i in want["index"]["action:next_state"]], np.float32)
        )
        assert ep.metadata["first_frame_ns"] == want["kept"][0]


def test_split_on_time_gap(tmp_path):
    """Two recordings 5 s apart in one bag -> two episodes at split_gap_s 1."""
    first, second = make_recording(seed=1, camera_gap=(9, 9)), make_recording(seed=2, camera_gap=(9, 9))
    for topic in second.values():
        for m in topic.messages:
            m.stamp += 5 * NS
            m.receive += 5 * NS
    rec = {k: type(v)(v.msgtype, v.messages + second[k].messages, v.encoding) for k, v in first.items()}
    bag = write_ros1(tmp_path / "two.bag", rec)
    tmap = TOPIC_MAP | {"split_gap_s": 1.0}
    _, good, bad = run_source([bag], write_topic_map(tmp_path / "map.yaml", tmap))
    assert not bad and [ep.key.split("/")[-1] for ep in good] == ["two.bag:0", "two.bag:1"]
    feature_topics = [*TOPIC_MAP["cameras"], "/joint_states", "/arm_cmd", "/gripper_cmd"]
    for ep, part in zip(good, (first, second), strict=True):
        every = [s for t in feature_topics for s in stamps(part, t)]
        want = expected_episode(rec, TOPIC_MAP, start=min(every), stop=max(every) + 1)
        assert ep.metadata["report"]["dropped"] == want["dropped"]
        assert ep.length == len(want["kept"])


def test_definitionless_sqlite_bag_needs_typestore_and_msg_dir(recording, tmp_path):
    bag = write_ros2(tmp_path / "humble", recording, "sqlite3")
    strip_definitions(bag)
    tmap = write_topic_map(tmp_path / "map.yaml")
    with pytest.raises(BadEpisode, match="Image has no definition: the bag embeds none.*--typestore"):
        run_source([bag], tmap)
    with pytest.raises(BadEpisode, match=r"custom_msgs/msg/GripperCommand has no definition.*--msg-dir") as e:
        run_source([bag], tmap, typestore="ros2_humble")
    assert e.value.key == "/gripper_cmd"
    _, good, _ = run_source(
        [bag], tmap, typestore="ros2_humble", msg_dir=str(write_msg_dir(tmp_path / "msgs"))
    )
    check_against_truth(good[0], recording, expected_episode(recording, TOPIC_MAP))


def test_bag_defining_some_types_is_completed_by_msg_dir(recording, tmp_path):
    """A ROS 2 MCAP that embeds every definition but the custom one: rosbags reads it, --msg-dir fills in."""
    bag = write_partial_mcap(tmp_path / "partial.mcap", recording)
    tmap = write_topic_map(tmp_path / "map.yaml")
    with pytest.raises(BadEpisode, match="GripperCommand has no definition: the bag embeds none"):
        run_source([bag], tmap)
    _, good, _ = run_source([bag], tmap, msg_dir=str(write_msg_dir(tmp_path / "msgs")))
    assert good[0].metadata["reader"] == "rosbags"
    check_against_truth(good[0], recording, expected_episode(recording, TOPIC_MAP))


def ingest(*argv):
    return main(["ingest", "rosbag", *map(str, argv), "--no-progress"])


def test_definitionless_bag_through_the_cli(recording, tmp_path, capsys):
    bag = write_ros2(tmp_path / "humble", recording, "sqlite3")
    strip_definitions(bag)
    tmap = write_topic_map(tmp_path / "map.yaml")
    needles = ["humble", "GripperCommand has no definition"]
    assert_bad(tmp_path, capsys, bag, tmap, needles, "--typestore", "ros2_humble")
    msgs = write_msg_dir(tmp_path / "msgs")
    out = tmp_path / "ok"
    assert ingest(bag, "--topics", tmap, "--out", out, "--typestore", "ros2_humble", "--msg-dir", msgs) == 0
    assert (out / "dataset.json").exists()


def test_image_size_resizes_every_view(recording, tmp_path):
    import cv2

    bag = write_ros1(tmp_path / "run.bag", recording)
    specs, good, _ = run_source([bag], write_topic_map(tmp_path / "map.yaml"), image_size="8x12")
    assert {(v.height, v.width) for v in specs[0].views} == {(8, 12)}
    assert specs[0].notes["images"] == "decoded RGB"  # resized JPEGs cannot pass through
    want = expected_episode(recording, TOPIC_MAP)
    frames = [recording["/cam/front/image_raw"].messages[i].value for i in want["index"]["images.front"]]
    resized = [cv2.resize(f, (12, 8), interpolation=cv2.INTER_AREA) for f in frames]
    np.testing.assert_array_equal(good[0].images["front"], np.stack(resized))
    assert good[0].images["wrist"].shape == (len(want["kept"]), 8, 12, 3)


def test_cli_round_trip_report_and_byte_identical_rerun(recording, tmp_path):
    srcs = tmp_path / "bags"
    write_ros1(srcs / "a.bag", recording)
    write_ros2(srcs / "b", make_recording(seed=4), "mcap")
    tmap = write_topic_map(tmp_path / "map.yaml")
    assert ingest(srcs, "--topics", tmap, "--out", tmp_path / "raw", "--image-encoding", "raw") == 0
    ds = ShardedDataset(str(tmp_path / "raw"))
    assert ds.spec.source == "rosbag" and len(ds.episodes) == 2
    ep = next(e for e in ds.episodes if e["key"].endswith("a.bag:0"))
    want = expected_episode(recording, TOPIC_MAP)
    state, action = ds.arrays(ep["episode_index"])
    js = recording["/joint_states"].messages
    cols = [JOINTS_IN_BAG.index(j) for j in ("shoulder", "elbow", "wrist")]
    np.testing.assert_array_equal(
        state, [js[i].value[cols].astype(np.float32) for i in want["index"]["state:/joint_states"]]
    )
    grip = [recording["/gripper_cmd"].messages[i].value[0] for i in want["index"]["action:/gripper_cmd"]]
    np.testing.assert_array_equal(action[:, 3], np.float32(grip))
    for t, i in enumerate(want["index"]["images.side"]):
        np.testing.assert_array_equal(
            ds.frame(ep["episode_index"], "side", t), recording["/cam/side/image_raw"].messages[i].value
        )
    report = json.loads((tmp_path / "raw" / "ingest_report.json").read_text())
    assert report["episodes"][ep["key"]]["dropped"] == want["dropped"]
    assert report["episodes"][ep["key"]]["kept"] == len(want["kept"])
    # JPEG storage: raw Images re-encoded above 30 dB PSNR (q95 on 16x24 frames), CompressedImage JPEGs
    # unchanged; two workers give the same bytes as one
    assert ingest(srcs, "--topics", tmap, "--out", tmp_path / "w2", "--workers", "2") == 0
    assert ingest(srcs, "--topics", tmap, "--out", tmp_path / "w1") == 0
    ds = ShardedDataset(str(tmp_path / "w1"))
    ep = next(e for e in ds.episodes if e["key"].endswith("a.bag:0"))
    for t, i in enumerate(want["index"]["images.front"]):
        got = ds.frame(ep["episode_index"], "front", t).astype(np.float64)
        mse = np.mean((got - recording["/cam/front/image_raw"].messages[i].value) ** 2)
        assert 10 * np.log10(255**2 / max(mse, 1e-12)) > 30
    for t, i in enumerate(want["index"]["images.wrist"]):  # the bag's JPEGs pass through unchanged
        wrist = recording["/cam/wrist/image_raw/compressed"].messages[i].value
        assert ds.frame_bytes(ep["episode_index"], "wrist", t) == jpeg(wrist)
    files = sorted(p.relative_to(tmp_path / "w1") for p in (tmp_path / "w1").rglob("*") if p.is_file())
    assert files == sorted(
        p.relative_to(tmp_path / "w2") for p in (tmp_path / "w2").rglob("*") if p.is_file()
    )
    for rel in files:
        assert (tmp_path / "w1" / rel).read_bytes() == (tmp_path / "w2" / rel).read_bytes(), rel
    before = {rel: (tmp_path / "w1" / rel).read_bytes() for rel in files}
    assert ingest(srcs, "--topics", tmap, "--out", tmp_path / "w1") == 0  # resume: nothing to redo
    assert {rel: (tmp_path / "w1" / rel).read_bytes() for rel in files} == before


def test_so101_preset(tmp_path):
    """--topics so101: two compressed cameras, /joint_states with the six SO-101 joints, next-state action."""
    from _rosbag_fixtures import Message, Topic

    rng = np.random.default_rng(0)
    joints = ["gripper", "wrist_roll", "wrist_flex", "elbow_flex", "shoulder_lift", "shoulder_pan"]
    times = [10 * NS + round(k * NS / 30) for k in range(12)]
    rec = {
        "/camera/front/image_raw/compressed": Topic(
            "sensor_msgs/msg/CompressedImage",
            [Message(t, t, pattern(k)) for k, t in enumerate(times)],
            "jpeg",
        ),
        "/camera/wrist/image_raw/compressed": Topic(
            "sensor_msgs/msg/CompressedImage",
            [Message(t, t, pattern(50 + k)) for k, t in enumerate(times)],
            "jpeg",
        ),
        "/joint_states": Topic(
            "sensor_msgs/msg/JointState",
            [Message(t, t, rng.normal(size=6)) for t in times],
            names=tuple(joints),
        ),
    }
    bag = write_ros1(tmp_path / "so101.bag", rec)
    assert ingest(bag, "--topics", "so101", "--out", tmp_path / "out", "--instruction", "fold the cloth") == 0
    ds = ShardedDataset(str(tmp_path / "out"))
    assert ds.spec.robot_type == "so101_follower" and ds.spec.fps == 30.0
    assert list(ds.spec.state_names) == [
        "shoulder_pan",
        "shoulder_lift",
        "elbow_flex",
        "wrist_flex",
        "wrist_roll",
        "gripper",
    ]
    assert [v.name for v in ds.spec.views] == ["front", "wrist"] and ds.spec.notes["action"] == "next_state"
    state, action = ds.arrays(0)
    order = [joints.index(n) for n in ds.spec.state_names]
    values = np.array([m.value[order] for m in rec["/joint_states"].messages], np.float32)
    np.testing.assert_array_equal(state, values[:-1])
    np.testing.assert_array_equal(action, values[1:])
    assert ds.episodes[0]["instructions"] == ["fold the cloth"]


def test_image_decoders():
    """PNG CompressedImage, mono8 and row-padded bgr8 Images -> RGB; unsupported formats are named."""
    from types import SimpleNamespace

    import cv2

    from pipeline.sources.rosbag.decode import DecodeError, decode_image

    rgb = pattern(7)
    ok, png = cv2.imencode(".png", rgb[:, :, ::-1])
    msg = SimpleNamespace(format="bgr8; png compressed bgr8", data=png.reshape(-1))
    np.testing.assert_array_equal(decode_image("sensor_msgs/msg/CompressedImage", msg), rgb)
    padded = np.zeros((16, 24 * 3 + 8), np.uint8)
    padded[:, : 24 * 3] = rgb[:, :, ::-1].reshape(16, -1)
    msg = SimpleNamespace(height=16, width=24, encoding="bgr8", step=24 * 3 + 8, data=padded.reshape(-1))
    np.testing.assert_array_equal(decode_image("sensor_msgs/msg/Image", msg), rgb)
    mono = SimpleNamespace(height=16, width=24, encoding="mono8", step=24, data=rgb[:, :, 0].reshape(-1))
    np.testing.assert_array_equal(decode_image("sensor_msgs/msg/Image", mono), np.repeat(rgb[:, :, :1], 3, 2))
    depth = SimpleNamespace(format="16UC1; compressedDepth png", data=png.reshape(-1))
    with pytest.raises(DecodeError, match="compressedDepth"):
        decode_image("sensor_msgs/msg/CompressedImage", depth)
    with pytest.raises(DecodeError, match="neither JPEG nor PNG"):
        decode_image("sensor_msgs/msg/CompressedImage", SimpleNamespace(format="tiff", data=b"II*\x00"))


# ---- bad input: exit 2, the message names file / topic / key, nothing left behind ------------------------


def _bad_image_encoding(rec):
    rec["/cam/front/image_raw"].encoding = "16UC1"


def _no_overlap(rec):
    for m in rec["/gripper_cmd"].messages:
        m.stamp += 100 * NS
        m.receive += 100 * NS


def _corrupt_jpeg(rec):
    for m in rec["/cam/wrist/image_raw/compressed"].messages[1:]:
        m.value = jpeg(m.value)[:-60] + b"\xff\xd9"  # entropy data cut short, markers intact


BAD_RECORDINGS = {
    "corrupt_jpeg": (_corrupt_jpeg, ["/cam/wrist/image_raw/compressed", "corrupt JPEG"]),
    "missing_topic": (
        lambda rec: rec.pop("/arm_cmd"),
        ["/arm_cmd", "/joint_states (sensor_msgs/msg/JointState)"],
    ),
    "image_encoding": (_bad_image_encoding, ["/cam/front/image_raw", "16UC1"]),
    "never_overlap": (_no_overlap, ["never overlap", "action:/gripper_cmd"]),
}
BAD_MAPS = {
    "missing_joint": (
        {"state": {"topic": "/joint_states", "joints": ["shoulder", "knee"]}},
        ["'knee'", "extra_joint"],
    ),
    "missing_field": (
        {"action": [{"topic": "/gripper_cmd", "fields": ["velocity"]}]},
        ["/gripper_cmd", "'velocity'", "max_effort"],
    ),
    "custom_without_fields": ({"action": {"topic": "/gripper_cmd"}}, ["GripperCommand needs `fields:`"]),
    "bad_role": (
        {"cameras": {"/cam/front/image_raw": {"view": "front", "role": "top"}}},
        ["cameras./cam/front/image_raw.role"],
    ),
}


def assert_bad(tmp_path, capsys, bag, tmap, needles, *extra):
    out = tmp_path / "out"
    assert ingest(bag, "--topics", tmap, "--out", out, *extra) == 2
    err = capsys.readouterr().err
    for needle in needles:
        assert needle in err, (needle, err)
    assert not (out / "dataset.json").exists()
    assert not out.exists() or not any(out.rglob("*.gwms"))


@pytest.mark.parametrize("case", list(BAD_RECORDINGS))
def test_bad_recording_exits_2(case, recording, tmp_path, capsys):
    rec = copy.deepcopy(recording)
    change, needles = BAD_RECORDINGS[case]
    change(rec)
    bag = write_ros1(tmp_path / "bad.bag", rec)
    assert_bad(tmp_path, capsys, bag, write_topic_map(tmp_path / "map.yaml"), ["bad.bag", *needles])


@pytest.mark.parametrize("case", list(BAD_MAPS))
def test_bad_topic_map_exits_2(case, recording, tmp_path, capsys):
    bag = write_ros1(tmp_path / "run.bag", recording)
    change, needles = BAD_MAPS[case]
    tmap = write_topic_map(tmp_path / "map.yaml", TOPIC_MAP | change)
    assert_bad(tmp_path, capsys, bag, tmap, needles)


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_corrupt_bag_exits_2_and_skip_bad_lists_it(damage, recording, tmp_path, capsys):
    bags = tmp_path / "bags"
    write_ros1(bags / "good.bag", recording)
    bad = write_ros1(bags / "broken.bag", recording)
    data = bad.read_bytes()
    bad.write_bytes(
        data[: len(data) // 2] if damage == "truncated" else data[:13] + b"\x5a" * (len(data) - 13)
    )
    tmap = write_topic_map(tmp_path / "map.yaml")
    assert_bad(tmp_path, capsys, bad, tmap, ["broken.bag", "cannot read the bag"])
    assert ingest(bags, "--topics", tmap, "--out", tmp_path / "skip", "--skip-bad") == 0
    report = json.loads((tmp_path / "skip" / "ingest_report.json").read_text())
    assert [s["file"].split("/")[-1] for s in report["skipped"]] == ["broken.bag"]
    assert list(report["episodes"]) == [f"{bags.name}/good.bag:0"]


def test_bad_options_exit_2(recording, tmp_path, capsys):
    bag = write_ros1(tmp_path / "run.bag", recording)
    tmap = write_topic_map(tmp_path / "map.yaml")
    assert ingest(bag, "--topics", tmap, "--out", tmp_path / "o", "--typestore", "ros3") == 2
    assert "ros2_humble" in capsys.readouterr().err
    assert ingest(bag, "--topics", tmp_path / "nope.yaml", "--out", tmp_path / "o") == 2
    assert "nope.yaml" in capsys.readouterr().err
    assert ingest(bag, "--out", tmp_path / "o") == 2
    assert "--topics" in capsys.readouterr().err
