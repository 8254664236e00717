"""ROS bags of an SO-101-like rig (tests/_rosbag_fixtures.py: make_so101_recording; written by rosbags as ROS 1,
ROS 2 sqlite3 and ROS 2 mcap): the grid over the overlap of the synchronised topics, the frame times, each
selection (latest / nearest / interpolate) and time source (header / receive), camera_info -> intrinsics and
tf -> extrinsics, rosbag2's service-event channels, bounded topic-map values and a full disk.

Every expected value is computed here from the fixture's own stamps and values with plain loops (and the
camera poses from the fixture's closed-form motion, composed by hand), never with the code under test.
"""

from __future__ import annotations

import copy
import errno
import json
import math

import numpy as np
import pytest
from _rosbag_fixtures import (
    BASE_FRONT,
    FRONT_K,
    SERVICE_TOPIC,
    SO101_BAG_JOINTS,
    SO101_JOINTS,
    SO101_MAP,
    SO101_TOPICS,
    T0,
    WORLD_BASE,
    WRIST_K,
    WRIST_OPTICAL_T,
    Message,
    Topic,
    jpeg,
    make_so101_recording,
    pattern,
    wrist_motion,
    write_ros1,
    write_ros2,
    write_service_mcap,
    write_topic_map,
)

from pipeline.cli import main
from pipeline.sources.base import BadEpisode
from pipeline.sources.rosbag import RosbagIngestOptions, RosbagSource

NS = 10**9
FORMATS = {
    "ros1": lambda d, rec: write_ros1(d / "so101.bag", rec),
    "ros2_sqlite3": lambda d, rec: write_ros2(d / "so101_db3", rec, "sqlite3"),
    "ros2_mcap": lambda d, rec: write_ros2(d / "so101_mcap", rec, "mcap"),
}
OPTICAL = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # link <- optical (REP 103), by hand


@pytest.fixture(scope="module")
def rig():
    return make_so101_recording(seed=5)


def run(bag, tmap_path, **over):
    source = RosbagSource(RosbagIngestOptions(srcs=("-",), out="-", topics=str(tmap_path), **over))
    (task,) = source.tasks([str(bag)])
    spec = source.spec(task)
    items = list(source.episodes(task))
    bad = [i for i in items if isinstance(i, BadEpisode)]
    assert not bad, bad
    return spec, items


def ingest(*argv):
    return main(["ingest", "rosbag", *map(str, argv), "--no-progress"])


# ---- the expected synchronisation, by plain loops ---------------------------------------------------------


def times_of(rec, topic, mode):
    times = [m.receive if mode == "receive" else m.stamp for m in rec[topic].messages]
    assert times == sorted(times)  # the fixture's messages are in stamp order: indices are message numbers
    return times


def pick(times, t, select, max_age_ns):
    """(i, j, w, ok): the message(s) a selection uses at time t and the blend weight, by scanning."""
    before = max((i for i, s in enumerate(times) if s <= t), default=-1)
    after = min((i for i, s in enumerate(times) if s > t), default=-1)
    if select == "latest":
        return before, before, 0.0, before >= 0 and t - times[before] <= max_age_ns
    if select == "nearest":
        cands = [i for i in (before, after) if i >= 0]
        i = min(cands, key=lambda i: (abs(t - times[i]), times[i]))  # a tie: the earlier
        return i, i, 0.0, abs(t - times[i]) <= max_age_ns
    if before >= 0 and times[before] == t:
        return before, before, 0.0, True
    if before < 0 or after < 0:
        return before, before, 0.0, False
    w = (t - times[before]) / (times[after] - times[before])
    ok = t - times[before] <= max_age_ns and times[after] - t <= max_age_ns
    return before, after, w, ok


def features_of(tmap, default_mode):
    """(report name, topic, select, max_age_ns, time source) of every synchronised feature of a map."""
    age = tmap.get("max_age_s", 0.1)
    out = []
    for topic, c in tmap["cameras"].items():
        mode = c.get("stamp", default_mode)
        out.append(
            (
                f"images.{c['view']}",
                topic,
                c.get("select", "latest"),
                round(c.get("max_age_s", age) * NS),
                mode,
            )
        )
    for kind in ("state", "action"):
        p = tmap[kind]
        mode = p.get("stamp", default_mode)
        out.append(
            (
                f"{kind}:{p['topic']}",
                p["topic"],
                p.get("select", "latest"),
                round(p.get("max_age_s", age) * NS),
                mode,
            )
        )
    return out


def expected(rec, tmap, default_mode="header"):
    feats = features_of(tmap, default_mode)
    first = max(times_of(rec, topic, mode)[0] for _, topic, _, _, mode in feats)
    last = min(times_of(rec, topic, mode)[-1] for _, topic, _, _, mode in feats)
    grid, k = [], 0
    while first + round(k * NS / tmap["fps"]) <= last:
        grid.append(first + round(k * NS / tmap["fps"]))
        k += 1
    out = {"first": first, "last": last, "grid": grid, "kept": [], "dropped_frames": [], "picks": {}}
    out["picks"] = {name: [] for name, *_ in feats}
    for g, t in enumerate(grid):
        picks = {name: pick(times_of(rec, topic, mode), t, sel, age) for name, topic, sel, age, mode in feats}
        calibrated = [
            camera_ok(rec, tmap, topic, picks[name][0], mode) for name, topic, _, _, mode in feats[:2]
        ]
        if all(p[3] for p in picks.values()) and all(calibrated):
            out["kept"].append(t)
            for name, p in picks.items():
                out["picks"][name].append(p)
        else:
            out["dropped_frames"].append(g)
    out["feats"] = feats
    return out


def camera_ok(rec, tmap, topic, i, mode):
    """A camera_info at or before the chosen image (in the camera's time source), when the camera has one,
    and its pose, when the map has tf: static for the front camera, the moving wrist link's /tf messages
    bracketing the image's time within tf max_age_s."""
    if i < 0:
        return False
    c = tmap["cameras"][topic]
    image_time = times_of(rec, topic, c.get("stamp", mode))[i]
    if "camera_info" in c and not any(
        s <= image_time for s in times_of(rec, c["camera_info"], c.get("stamp", mode))
    ):
        return False
    if "tf" not in tmap or c["view"] == "front":
        return True
    tf_age = round(tmap["tf"].get("max_age_s", tmap["max_age_s"]) * NS)
    return pick([m.stamp for m in rec["/tf"].messages], image_time, "interpolate", tf_age)[3]


def check_sync(ep, rec, want):
    report = ep.metadata["report"]
    assert report["grid"]["start_ns"] == want["first"] and report["grid"]["end_ns"] == want["last"]
    assert report["grid_frames"] == len(want["grid"])
    assert report["dropped_frames"] == want["dropped_frames"]
    assert ep.timestamps_ns.dtype == np.int64 and ep.timestamps_ns.tolist() == want["kept"]
    for name, topic, select, _, mode in want["feats"]:
        times = times_of(rec, topic, mode)
        got = report["features"][name]
        assert (got["select"], got["time"]) == (select, mode)
        assert got["stamp_ns"] == [times[i] for i, _, _, _ in want["picks"][name]], name
        ages = [t - times[i] for t, (i, *_) in zip(want["kept"], want["picks"][name], strict=True)]
        assert got["age_ns"] == ages, name
        if select == "interpolate":
            assert got["stamp_after_ns"] == [times[j] for _, j, _, _ in want["picks"][name]]
    order = [SO101_BAG_JOINTS.index(j) for j in SO101_JOINTS]
    for kind, array in (("state", ep.state), ("action", ep.action)):
        topic = SO101_MAP[kind]["topic"]
        values = [m.value[order] for m in rec[topic].messages]
        rows = [(1 - w) * values[i] + w * values[j] for i, j, w, _ in want["picks"][f"{kind}:{topic}"]]
        np.testing.assert_allclose(array, np.float32(rows), rtol=0, atol=1e-6)
    front = [jpeg(rec[SO101_TOPICS["front"]].messages[i].value) for i, *_ in want["picks"]["images.front"]]
    assert ep.images["front"] == front  # the bag's JPEGs pass through
    wrist = [rec[SO101_TOPICS["wrist"]].messages[i].value for i, *_ in want["picks"]["images.wrist"]]
    np.testing.assert_array_equal(ep.images["wrist"], np.stack(wrist))


# ---- the camera poses, composed by hand -------------------------------------------------------------------


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def pose(r, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def world_base():
    return pose(rot_z(WORLD_BASE[1]), WORLD_BASE[0])


def front_pose():
    """world <- base_link <- front_link (yaw pi, then pitch) <- front_optical."""
    return (
        world_base() @ pose(rot_z(math.pi) @ rot_y(BASE_FRONT[1]), BASE_FRONT[0]) @ pose(OPTICAL, (0, 0, 0))
    )


def wrist_pose(stamp, optical=True):
    """world <- base_link <- wrist_link (moving, at the image's stamp) <- wrist_optical."""
    translation, yaw = wrist_motion(stamp)
    link = world_base() @ pose(rot_z(yaw), translation)
    return link @ pose(OPTICAL, WRIST_OPTICAL_T) if optical else link


def check_cameras(ep, rec, want, mode="header", wrist_optical=True):
    assert set(ep.cameras) == {"front", "wrist"}
    front, wrist = ep.cameras["front"], ep.cameras["wrist"]
    n = len(want["kept"])
    assert front.intrinsics.dtype == np.float64 and front.intrinsics.shape == (n, 4)
    np.testing.assert_array_equal(front.intrinsics, np.tile(FRONT_K, (n, 1)))
    np.testing.assert_array_equal(wrist.intrinsics, np.tile(WRIST_K, (n, 1)))
    assert front.extrinsics.shape == (n, 4, 4)
    np.testing.assert_allclose(front.extrinsics, np.broadcast_to(front_pose(), (n, 4, 4)), atol=1e-9)
    times = times_of(rec, SO101_TOPICS["wrist"], mode)
    hand = [wrist_pose(times[i], wrist_optical) for i, *_ in want["picks"]["images.wrist"]]
    np.testing.assert_allclose(wrist.extrinsics, np.stack(hand), atol=1e-9)


# ---- tests -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_grid_spans_the_overlap_with_frame_times_and_cameras(fmt, rig, tmp_path):
    bag = FORMATS[fmt](tmp_path, rig)
    spec, (ep,) = run(bag, write_topic_map(tmp_path / "map.yaml", SO101_MAP))
    want = expected(rig, SO101_MAP)
    # the grid starts where the camera that starts last (the wrist) begins, not at the 100 Hz joint states
    assert want["first"] == rig[SO101_TOPICS["wrist"]].messages[0].stamp
    union = [
        m.stamp
        for t in (SO101_TOPICS[k] for k in ("front", "wrist", "state", "leader"))
        for m in rig[t].messages
    ]
    assert len(want["grid"]) < (max(union) - min(union)) * 30 // NS  # fewer frames than from the first stamp
    # the wrist's 0.33 s dropout drops one run of grid frames (older than its max_age_s 0.1)
    drops = want["dropped_frames"]
    assert len(drops) >= 5 and drops == list(range(drops[0], drops[-1] + 1))
    check_sync(ep, rig, want)
    check_cameras(ep, rig, want)
    assert ep.metadata["report"]["dropped"]["images.wrist"] == len(drops)
    assert spec.fps == 30.0 and spec.notes["sync"]["images.wrist"] == "latest within 0.1 s"


SELECTIONS = {
    "nearest_cameras": ({"cameras": {"select": "nearest"}}, "header"),
    "interpolate_state_receive_leader": (
        {"state": {"select": "interpolate"}, "action": {"stamp": "receive"}},
        "header",
    ),
    "receive_everywhere": ({}, "receive"),
    "nearest_leader_interpolate_state_receive": (
        {"state": {"select": "interpolate", "stamp": "receive"}, "action": {"select": "nearest"}},
        "header",
    ),
}


@pytest.mark.parametrize("case", list(SELECTIONS))
def test_selection_and_time_source(case, rig, tmp_path):
    change, default_mode = SELECTIONS[case]
    tmap = copy.deepcopy(SO101_MAP)
    for key, extra in change.items():
        if key == "cameras":
            for c in tmap["cameras"].values():
                c.update(extra)
        else:
            tmap[key].update(extra)
    bag = write_ros2(tmp_path / "bag", rig, "mcap")
    _, (ep,) = run(bag, write_topic_map(tmp_path / "map.yaml", tmap), stamp=default_mode)
    want = expected(rig, tmap, default_mode)
    assert (
        want["kept"] != expected(rig, SO101_MAP)["kept"] or want["picks"] != expected(rig, SO101_MAP)["picks"]
    )
    check_sync(ep, rig, want)
    check_cameras(ep, rig, want, mode=default_mode)
    ages = [a for f in ep.metadata["report"]["features"].values() for a in f["age_ns"]]
    if "nearest" in case:  # a later message is chosen for some frames: a negative age
        assert min(ages) < 0
    else:
        assert min(ages) >= 0


def test_resized_intrinsics_and_the_frame_override(rig, tmp_path):
    """--image-size 8x12 halves the images: fx/2, (cx + 0.5)/2 - 0.5; `frame: wrist_link` poses that frame."""
    tmap = copy.deepcopy(SO101_MAP)
    tmap["cameras"][SO101_TOPICS["wrist"]]["frame"] = "wrist_link"
    bag = write_ros1(tmp_path / "so101.bag", rig)
    spec, (ep,) = run(bag, write_topic_map(tmp_path / "map.yaml", tmap), image_size="8x12")
    assert {(v.height, v.width) for v in spec.views} == {(8, 12)}
    fx, fy, cx, cy = FRONT_K
    np.testing.assert_allclose(
        ep.cameras["front"].intrinsics[0], [fx / 2, fy / 2, (cx + 0.5) / 2 - 0.5, (cy + 0.5) / 2 - 0.5]
    )
    want = expected(rig, tmap)
    times = times_of(rig, SO101_TOPICS["wrist"], "header")
    hand = [wrist_pose(times[i], optical=False) for i, *_ in want["picks"]["images.wrist"]]
    np.testing.assert_allclose(ep.cameras["wrist"].extrinsics, np.stack(hand), atol=1e-9)


def test_service_event_channels_are_skipped_and_listed(rig, tmp_path, capsys):
    """rosbag2 records a service as `<name>/_service_event` with the raw .srv text as its schema; rosbags'
    AnyReader refuses the whole file on it. Unmapped, it is skipped and listed; mapped, it is named."""
    from rosbags.highlevel import AnyReader

    bag = write_service_mcap(tmp_path / "with_services.mcap", rig)
    with pytest.raises(Exception, match="Could not parse"), AnyReader([bag]):
        pass
    tmap = write_topic_map(tmp_path / "map.yaml", SO101_MAP)
    _, (ep,) = run(bag, tmap)
    (skipped,) = ep.metadata["report"]["skipped_channels"].items()
    assert (
        skipped[0] == SERVICE_TOPIC
        and "does not parse" in skipped[1]
        and "SRV: example_interfaces" in skipped[1]
    )
    check_sync(ep, rig, expected(rig, SO101_MAP))
    assert ingest(bag, "--topics", tmap, "--out", tmp_path / "out") == 0
    report = json.loads((tmp_path / "out" / "ingest_report.json").read_text())
    assert SERVICE_TOPIC in next(iter(report["episodes"].values()))["skipped_channels"]
    mapped = copy.deepcopy(SO101_MAP) | {
        "action": {"topic": SERVICE_TOPIC, "fields": ["info.sequence_number"]}
    }
    out = tmp_path / "bad"
    assert ingest(bag, "--topics", write_topic_map(tmp_path / "m2.yaml", mapped), "--out", out) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and len(err) < 400, err
    assert SERVICE_TOPIC in err and "AddTwoInts_Event does not parse" in err and "with_services.mcap" in err
    assert not (out / "dataset.json").exists()


def _set(path, value):
    """A change of the map: the value at a key path (None: the key removed)."""

    def change(tmap):
        for k in path[:-1]:
            tmap = tmap[k]
        if value is None:
            del tmap[path[-1]]
        else:
            tmap[path[-1]] = value

    return change


WRIST = SO101_TOPICS["wrist"]
BAD_MAPS = {
    "fps_1e9": ([_set(("fps",), 1e9)], ["'fps'", "[0.01, 1000]", "1000000000.0"]),
    "fps_tiny": ([_set(("fps",), 1e-9)], ["'fps'", "[0.01, 1000]"]),
    "fps_inf": ([_set(("fps",), float("inf"))], ["'fps'", "inf"]),
    "max_age_nan": ([_set(("max_age_s",), float("nan"))], ["'max_age_s'", "nan"]),
    "max_age_year": (
        [_set(("cameras", WRIST, "max_age_s"), 3.2e7)],
        [f"'cameras.{WRIST}.max_age_s'", "(0, 3600]"],
    ),
    "tf_age_negative": ([_set(("tf", "max_age_s"), -1)], ["'tf.max_age_s'"]),
    "split_gap_huge": ([_set(("split_gap_s",), 1e12)], ["'split_gap_s'", "(0, 86400]"]),
    "interpolate_camera": ([_set(("cameras", WRIST, "select"), "interpolate")], ["select", "not images"]),
    "select_typo": ([_set(("state", "select"), "closest")], ["'state.select'", "'closest'"]),
    "stamp_typo": ([_set(("action", "stamp"), "bag")], ["'action.stamp'", "receive"]),
    "frame_without_tf": (
        [_set(("cameras", WRIST, "frame"), "wrist_link"), _set(("tf",), None)],
        [f"cameras.{WRIST}.frame", "give tf: {world_frame"],
    ),
    "two_time_sources": (
        [
            _set(("action",), {"topic": SO101_TOPICS["state"], "stamp": "receive"}),
            _set(("state", "stamp"), "header"),
        ],
        ["action:/joint_states.stamp", "also mapped by state:/joint_states"],
    ),
}


@pytest.mark.parametrize("case", list(BAD_MAPS))
def test_topic_map_values_are_bounded(case, rig, tmp_path, capsys):
    changes, needles = BAD_MAPS[case]
    tmap = copy.deepcopy(SO101_MAP)
    for change in changes:
        change(tmap)
    bag = write_ros1(tmp_path / "so101.bag", rig)
    out = tmp_path / "out"
    assert ingest(bag, "--topics", write_topic_map(tmp_path / "map.yaml", tmap), "--out", out) == 2
    err = capsys.readouterr().err
    assert "map.yaml" in err and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    assert not out.exists() or not any(out.rglob("*.gwms"))


def test_a_grid_too_long_for_memory_is_refused(tmp_path, capsys):
    """fps 1000 over 1100 s of overlap would be 1.1 M grid frames: refused before any is made."""
    span = 1100 * NS
    rec = {
        "/cam": Topic(
            "sensor_msgs/msg/CompressedImage",
            [Message(T0 + t, T0 + t, pattern(t % 7)) for t in (0, span)],
            "jpeg",
        ),
        "/joints": Topic(
            "sensor_msgs/msg/JointState", [Message(T0 + t, T0 + t, np.zeros(4)) for t in (0, span)]
        ),
    }
    bag = write_ros1(tmp_path / "long.bag", rec)
    tmap = {
        "fps": 1000,
        "cameras": {"/cam": {"view": "front", "role": "third_person"}},
        "state": {"topic": "/joints"},
    }
    out = tmp_path / "out"
    assert ingest(bag, "--topics", write_topic_map(tmp_path / "map.yaml", tmap), "--out", out) == 2
    err = capsys.readouterr().err
    assert "long.bag" in err and "'fps'" in err and "1100000 grid frames" in err, err
    assert not (out / "dataset.json").exists()


CAMERA_ERRORS = {
    "unknown_world": (
        lambda rec: None,
        {"tf": {"world_frame": "map"}},
        ["'map' is not in the tf tree", "base_link"],
    ),
    "info_size": (
        lambda rec: [
            setattr(m, "value", (*FRONT_K, 32, 48)) for m in rec[SO101_TOPICS["front_info"]].messages
        ],
        {},
        [SO101_TOPICS["front_info"], "32x48 images", "16x24"],
    ),
    "uncalibrated": (
        lambda rec: [
            setattr(m, "value", (0.0, 0.0, 0.0, 0.0, 16, 24))
            for m in rec[SO101_TOPICS["wrist_info"]].messages
        ],
        {},
        [SO101_TOPICS["wrist_info"], "not a calibration"],
    ),
    "no_tf_topics": (lambda rec: [rec.pop("/tf"), rec.pop("/tf_static")], {}, ["neither /tf nor /tf_static"]),
}


@pytest.mark.parametrize("case", list(CAMERA_ERRORS))
def test_unusable_cameras_exit_2(case, rig, tmp_path, capsys):
    change, map_change, needles = CAMERA_ERRORS[case]
    rec = copy.deepcopy(rig)
    change(rec)
    bag = write_ros2(tmp_path / "bag", rec, "sqlite3")
    out = tmp_path / "out"
    assert (
        ingest(bag, "--topics", write_topic_map(tmp_path / "map.yaml", SO101_MAP | map_change), "--out", out)
        == 2
    )
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, (needle, err)
    assert not (out / "dataset.json").exists()


class _FullDisk:
    """A file on a disk that fills after `room` bytes: writes (and the flush of a close) raise ENOSPC without a
    file name, as the OS reports it."""

    def __init__(self, f, room: int):
        self.f, self.room = f, room

    def write(self, data):
        self.room -= len(data)
        if self.room < 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.f.write(data)

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


@pytest.mark.parametrize("stage", ["shard", "merge"])
def test_a_full_disk_is_one_line_and_leaves_nothing_partial(stage, rig, tmp_path, capsys, monkeypatch):
    import builtins

    import pipeline.fsutil
    import pipeline.shards

    real_open = builtins.open

    def filling(path, mode="r", *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        return _FullDisk(f, 64) if "w" in mode and (stage == "shard" or "stats.json" in str(path)) else f

    monkeypatch.setattr(
        pipeline.shards if stage == "shard" else pipeline.fsutil, "open", filling, raising=False
    )
    bag = write_ros1(tmp_path / "so101.bag", rig)
    out = tmp_path / "out"
    assert ingest(bag, "--topics", write_topic_map(tmp_path / "map.yaml", SO101_MAP), "--out", out) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"error: {out}: No space left on device (free space and rerun: finished work is kept)"
    assert not (out / "dataset.json").exists()
    left = sorted(p.name for p in out.rglob("*") if p.is_file())
    assert not [n for n in left if n.endswith(".tmp")], left
    assert not [n for n in left if n.endswith(".gwms")] or stage == "merge", left
    monkeypatch.undo()
    assert ingest(bag, "--topics", tmp_path / "map.yaml", "--out", out) == 0  # the rerun completes
    assert (out / "dataset.json").exists()


@pytest.mark.parametrize("alone", ["intrinsics", "extrinsics"])
def test_intrinsics_or_extrinsics_alone(alone, rig, tmp_path):
    """camera_info without tf: intrinsics only; tf without camera_info: every camera's extrinsics only."""
    tmap = copy.deepcopy(SO101_MAP)
    if alone == "intrinsics":
        del tmap["tf"]
    else:
        for c in tmap["cameras"].values():
            del c["camera_info"]
    bag = write_ros2(tmp_path / "bag", rig, "sqlite3")
    _, (ep,) = run(bag, write_topic_map(tmp_path / "map.yaml", tmap))
    want = expected(rig, tmap)
    check_sync(ep, rig, want)
    n = len(want["kept"])
    front, wrist = ep.cameras["front"], ep.cameras["wrist"]
    if alone == "intrinsics":
        assert front.extrinsics is None and wrist.extrinsics is None
        np.testing.assert_array_equal(wrist.intrinsics, np.tile(WRIST_K, (n, 1)))
        assert "extrinsics.wrist" not in ep.metadata["report"]["dropped"]
    else:
        assert front.intrinsics is None and wrist.intrinsics is None
        times = times_of(rig, WRIST, "header")
        hand = [wrist_pose(times[i]) for i, *_ in want["picks"]["images.wrist"]]
        np.testing.assert_allclose(wrist.extrinsics, np.stack(hand), atol=1e-9)
        assert "intrinsics.wrist" not in ep.metadata["report"]["dropped"]


def test_ingest_round_trip_frame_times_and_cameras(rig, tmp_path, capsys):
    """Through `pipeline ingest rosbag` into shards and back with ShardedDataset.timestamps / .camera; a world
    point in front of the front camera projects (pipeline.cameras.project) onto the pixel computed by hand."""
    from pipeline.cameras import project
    from pipeline.dataset import ShardedDataset

    bag = write_ros2(tmp_path / "bag", rig, "sqlite3")
    out = tmp_path / "out"
    assert ingest(bag, "--topics", write_topic_map(tmp_path / "map.yaml", SO101_MAP), "--out", out) == 0
    assert main(["verify", str(out), "--no-progress"]) == 0, capsys.readouterr().err
    ds = ShardedDataset(str(out))
    want = expected(rig, SO101_MAP)
    assert ds.spec.timestamps and all(v.intrinsics and v.extrinsics for v in ds.spec.views)
    np.testing.assert_array_equal(ds.timestamps(0), np.array(want["kept"], np.int64))
    front, wrist = ds.camera(0, "front"), ds.camera(0, "wrist")
    n = len(want["kept"])
    np.testing.assert_array_equal(front.intrinsics, np.tile(FRONT_K, (n, 1)))
    np.testing.assert_allclose(front.extrinsics, np.broadcast_to(front_pose(), (n, 4, 4)), atol=1e-9)
    times = times_of(rig, WRIST, "header")
    hand = [wrist_pose(times[i]) for i, *_ in want["picks"]["images.wrist"]]
    np.testing.assert_allclose(wrist.extrinsics, np.stack(hand), atol=1e-9)
    x, y, z = 0.1, -0.05, 1.5  # in the front camera's optical frame (OpenCV axes)
    point = (front_pose() @ np.array([x, y, z, 1.0]))[:3]
    uv, depth = project(point[None], front.intrinsics[0], front.extrinsics[0])
    fx, fy, cx, cy = FRONT_K
    np.testing.assert_allclose(uv[0], [fx * x / z + cx, fy * y / z + cy], atol=1e-9)
    np.testing.assert_allclose(depth, [z], atol=1e-12)
    report = json.loads((out / "ingest_report.json").read_text())
    (entry,) = report["episodes"].values()
    assert entry["dropped_frames"] == want["dropped_frames"]


def test_world_frame_on_another_branch(rig, tmp_path):
    """tf.world_frame front_link (a frame of the tree, not its root, not above the wrist camera): poses are
    inv(world <- front_link) times the poses in world, composed by hand."""
    tmap = copy.deepcopy(SO101_MAP)
    tmap["tf"] = {"world_frame": "front_link", "max_age_s": 0.05}
    bag = write_ros2(tmp_path / "bag", rig, "mcap")
    _, (ep,) = run(bag, write_topic_map(tmp_path / "map.yaml", tmap))
    want = expected(rig, tmap)
    world_front_link = world_base() @ pose(rot_z(math.pi) @ rot_y(BASE_FRONT[1]), BASE_FRONT[0])
    to_front_link = np.linalg.inv(world_front_link)
    n = len(want["kept"])
    front = np.broadcast_to(to_front_link @ front_pose(), (n, 4, 4))
    np.testing.assert_allclose(ep.cameras["front"].extrinsics, front, atol=1e-9)
    np.testing.assert_allclose(front[0], pose(OPTICAL, (0, 0, 0)), atol=1e-12)  # front_link <- front_optical
    times = times_of(rig, WRIST, "header")
    hand = [to_front_link @ wrist_pose(times[i]) for i, *_ in want["picks"]["images.wrist"]]
    np.testing.assert_allclose(ep.cameras["wrist"].extrinsics, np.stack(hand), atol=1e-9)
