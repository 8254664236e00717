"""`pipeline ingest lerobot`: SO-101-shaped LeRobot v3 datasets written with lerobot's own API
(LeRobotDataset.create / add_frame / save_episode / finalize, AV1 videos as lerobot-record writes them, several
episodes per video file), a v2.1 layout converted on a copy, and bad input.

The windows of the ingested dataset are compared with what `LeRobotDataset` itself returns for the same
frames with `delta_timestamps` for the action chunk: state and actions exactly, the same padding flags, and
frames exactly (raw shards; both decode the same AV1 stream with PyAV) or within JPEG's PSNR (jpeg shards,
> 30 dB on these hard-edged patterns).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _droid_fixtures import pattern_frame, psnr
from _lerobot_fixtures import FPS, HORIZON, LENGTHS, NAMES, TASKS, H, W, write_so101  # noqa: F401

from pipeline.dataset import ShardedDataset
from pipeline.loader import WindowDataset
from pipeline.sources.base import BadEpisode
from pipeline.sources.lerobot import LeRobotIngestOptions, LeRobotSource


@pytest.fixture(scope="module")
def so101_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("so101") / "so101_pick"
    return root, write_so101(root)


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def lerobot_windows(root: Path):
    """lerobot's own dataset over the same root: the action chunk through delta_timestamps (PyAV decoder)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(
        "test/so101",
        root=root,
        delta_timestamps={"action": [k / FPS for k in range(HORIZON)]},
        video_backend="pyav",
        return_uint8=True,
    )


@pytest.mark.parametrize("encoding", ["raw", "jpeg"])
def test_windows_equal_lerobot_dataset(so101_root, tmp_path, run_cli, encoding):
    root, truth = so101_root
    before = tree_digest(root)
    out = tmp_path / "ds"
    rc = run_cli(
        "ingest", "lerobot", root, "--out", out, "--no-progress", "--image-encoding", encoding,
        "--episodes-per-task", "2", "--workers", "2",
    )  # fmt: skip
    assert rc == 0
    assert tree_digest(root) == before  # the input is never written
    ours = WindowDataset(str(out), horizon=HORIZON)
    theirs = lerobot_windows(root)
    assert len(ours) == len(theirs) == sum(LENGTHS)
    pads = 0
    for i in range(len(ours)):
        a, b = ours[i], theirs[i]
        assert (a["episode_index"], a["frame_index"]) == (int(b["episode_index"]), int(b["frame_index"]))
        np.testing.assert_array_equal(a["observation.state"].numpy(), b["observation.state"].numpy())
        np.testing.assert_array_equal(a["action"].numpy(), b["action"].numpy())
        np.testing.assert_array_equal(a["action_is_pad"].numpy(), b["action_is_pad"].numpy())
        pads += int(a["action_is_pad"].sum())
        assert a["task"] == b["task"] == TASKS[a["episode_index"]]
        for cam in ("front", "wrist"):
            mine = a[f"observation.images.{cam}"].numpy()  # [H, W, 3]
            ref = b[f"observation.images.{cam}"].numpy().transpose(1, 2, 0)  # [3, H, W] -> [H, W, 3]
            if encoding == "raw":
                np.testing.assert_array_equal(mine, ref, err_msg=f"window {i} {cam}")
            else:
                # JPEG q95 of these synthetic patterns (hard 255 -> 0 wraps): ~32-40 dB; frame identity is
                # the raw case's exact check
                assert psnr(mine, ref) > 30, (i, cam, psnr(mine, ref))
    assert pads == sum(HORIZON * (HORIZON - 1) // 2 for _ in LENGTHS)  # the last 7 windows of each episode
    # every frame is the one written at that step (not a neighbour): closer to its own pattern than to t +/- 1
    data = ShardedDataset(str(out))
    for e, T in enumerate(LENGTHS):
        for t in range(T):
            got = data.frame(e, "front", t)
            own = psnr(got, pattern_frame(e * 40 + t, H, W))
            for n in (t - 1, t + 1):
                if 0 <= n < T:
                    assert own > psnr(got, pattern_frame(e * 40 + n, H, W)) + 3, (e, t, n)
        state, action = data.arrays(e)
        np.testing.assert_array_equal(state, truth[e]["state"])
        np.testing.assert_array_equal(action, truth[e]["action"])


def test_spec_names_roles_units_and_rerun_bytes(so101_root, tmp_path, run_cli):
    root, _ = so101_root
    out = tmp_path / "ds"
    assert run_cli("ingest", "lerobot", root, "--out", out, "--no-progress") == 0
    desc = json.loads((out / "dataset.json").read_text())
    spec = desc["spec"]
    assert spec["state_names"] == spec["action_names"] == NAMES
    assert spec["fps"] == FPS and spec["robot_type"] == "so101_follower" and spec["source"] == "lerobot"
    assert {v["name"]: (v["role"], v["height"], v["width"]) for v in spec["views"]} == {
        "front": ("third_person", H, W),
        "wrist": ("wrist", H, W),
    }
    assert "degrees" in spec["notes"]["units"]
    first = {p.name: p.read_bytes() for p in (out / "shards").iterdir()}
    shutil.rmtree(out)
    assert run_cli("ingest", "lerobot", root, "--out", out, "--no-progress") == 0
    assert {p.name: p.read_bytes() for p in (out / "shards").iterdir()} == first  # deterministic rerun

    out2 = tmp_path / "ds2"
    rc = run_cli(
        "ingest", "lerobot", root, "--out", out2, "--no-progress", "--views", "wrist",
        "--view-roles", "observation.images.wrist=third_person", "--image-size", "32x48",
        "--instruction", "tidy up",
    )  # fmt: skip
    assert rc == 0
    spec2 = json.loads((out2 / "dataset.json").read_text())["spec"]
    assert spec2["views"] == [{"name": "wrist", "role": "third_person", "height": 32, "width": 48}]
    tasks = {json.loads(line)["task"] for line in (out2 / "episodes.jsonl").read_text().splitlines()}
    assert tasks == {"tidy up"}


def _args(root, **over) -> LeRobotIngestOptions:
    return LeRobotIngestOptions(srcs=(str(root),), out="unused", no_progress=True, **over)


def test_bad_input_names_the_key_and_leaves_nothing(so101_root, tmp_path, run_cli, capsys):
    root, _ = so101_root
    cases = [
        (["--views", "top"], "observation.images.top"),
        (["--state-key", "observation.joints"], "observation.joints"),
        (["--view-roles", "wrist=gripper"], "--view-roles"),
    ]
    for extra, named in cases:
        out = tmp_path / f"bad-{named.replace('.', '_')}"
        assert run_cli("ingest", "lerobot", root, "--out", out, "--no-progress", *extra) == 2, extra
        err = capsys.readouterr().err
        assert named in err, (extra, err)
        assert not (out / "dataset.json").exists() and not list(out.glob("shards/*.gwms"))
    assert "front" in err or "wrist" in err or "role" in err

    no_meta = tmp_path / "not_a_dataset"
    (no_meta / "data").mkdir(parents=True)
    assert run_cli("ingest", "lerobot", no_meta, "--out", tmp_path / "o", "--no-progress") == 2
    assert "meta/info.json" in capsys.readouterr().err

    # depth features: skipped by default, refused with --depth error (meta/info.json edited on a copy)
    copy = tmp_path / "with_depth"
    shutil.copytree(root, copy)
    info = json.loads((copy / "meta" / "info.json").read_text())
    info["features"]["observation.images.front_depth"] = {
        **info["features"]["observation.images.front"],
        "info": {"is_depth_map": True},
    }
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    source = LeRobotSource(_args(copy))
    spec = source.spec(source.tasks([str(copy)])[0])
    assert [v.name for v in spec.views] == ["front", "wrist"]
    with pytest.raises(BadEpisode) as e:
        LeRobotSource(_args(copy, depth="error")).tasks([str(copy)])
    assert e.value.key == "observation.images.front_depth"


@pytest.mark.parametrize(
    ("key", "form"), [("video_path", "absolute"), ("video_path", "parent"), ("data_path", "parent")]
)
def test_path_templates_that_leave_the_root_are_refused(so101_root, tmp_path, run_cli, capsys, key, form):
    """meta/info.json edited so a template points at a full copy of the files outside the root (which lerobot
    would read): refused before anything is read or written, naming the key and the resolved path."""
    root, _ = so101_root
    copy = tmp_path / "datasets" / "so101"
    shutil.copytree(root, copy)
    folder = "videos" if key == "video_path" else "data"
    outside = tmp_path / "outside"
    shutil.copytree(copy / folder, outside / folder)
    info = json.loads((copy / "meta" / "info.json").read_text())
    template = info[key]  # lerobot's own, relative to the root
    info[key] = str(outside / template) if form == "absolute" else f"../../outside/{template}"
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    out = tmp_path / "out"
    assert run_cli("ingest", "lerobot", copy, "--out", out, "--no-progress") == 2
    err = capsys.readouterr().err
    assert f"key '{key}'" in err and str(outside / template) in err, err
    assert not out.exists()


def test_a_video_key_that_leaves_the_root_is_refused(so101_root, tmp_path, run_cli, capsys):
    """A feature key with `..` (in info.json and meta/episodes' columns, edited after lerobot's writer) turns
    lerobot's own template into a path outside the root: refused naming the episode, key and path."""
    import pyarrow.parquet as pq

    root, _ = so101_root
    copy = tmp_path / "datasets" / "so101"
    shutil.copytree(root, copy)
    old, new = "observation.images.front", "observation.images.front/../../../outside"
    info = json.loads((copy / "meta" / "info.json").read_text())
    info["features"] = {(new if k == old else k): v for k, v in info["features"].items()}
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    stats = json.loads((copy / "meta" / "stats.json").read_text())
    stats[new] = stats.pop(old)
    (copy / "meta" / "stats.json").write_text(json.dumps(stats))
    for table_file in (copy / "meta" / "episodes").rglob("*.parquet"):
        table = pq.read_table(table_file)
        pq.write_table(
            table.rename_columns([c.replace(f"/{old}/", f"/{new}/") for c in table.column_names]), table_file
        )
    resolved = copy.parent / "outside" / "chunk-000" / "file-000.mp4"  # videos/<key> three levels up
    resolved.parent.mkdir(parents=True)
    shutil.copy(copy / "videos" / old / "chunk-000" / "file-000.mp4", resolved)  # what would be read
    out = tmp_path / "out"
    assert run_cli("ingest", "lerobot", copy, "--out", out, "--no-progress") == 2
    err = capsys.readouterr().err
    assert "episode_000000" in err and "key 'video_path'" in err and f"resolves to {resolved}," in err, err
    assert not out.exists()


def test_truncated_video_is_a_bad_episode_with_skip_bad(so101_root, tmp_path, run_cli):
    root, _ = so101_root
    copy = tmp_path / "cut"
    shutil.copytree(root, copy)
    video = sorted((copy / "videos" / "observation.images.wrist").rglob("*.mp4"))[0]
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])
    out = tmp_path / "o"
    assert run_cli("ingest", "lerobot", copy, "--out", out, "--no-progress") == 2
    assert not (out / "dataset.json").exists()
    assert run_cli("ingest", "lerobot", copy, "--out", out, "--no-progress", "--skip-bad") in (0, 2)
    report = json.loads((out / "ingest_report.json").read_text())
    assert report["skipped"] and all(s["key"] == "observation.images.wrist" for s in report["skipped"])


def test_v21_root_is_converted_on_a_copy(tmp_path, run_cli):
    from test_ingest_droid_lerobot_v21 import LENGTHS as V21_LENGTHS
    from test_ingest_droid_lerobot_v21 import TASKS as V21_TASKS
    from test_ingest_droid_lerobot_v21 import write_v21

    root = tmp_path / "droid_v21"
    truth = write_v21(root)
    before = tree_digest(root)
    out, conv = tmp_path / "ds", tmp_path / "conv"
    assert run_cli("ingest", "lerobot", root, "--out", out, "--no-progress") == 2  # v2.1 needs --convert-dir
    rc = run_cli("ingest", "lerobot", root, "--out", out, "--no-progress", "--convert-dir", conv,
                 "--image-encoding", "raw")  # fmt: skip
    assert rc == 0
    assert tree_digest(root) == before
    data = ShardedDataset(str(out))
    assert list(data.lengths) == list(V21_LENGTHS)
    assert [ep["task"] for ep in data.episodes] == list(V21_TASKS)
    assert sorted(data.view_names) == sorted(f"exterior_image_{k}_left" for k in (1, 2)) + [
        "wrist_image_left"
    ]
    for e, ep in enumerate(truth):
        state, action = data.arrays(e)
        np.testing.assert_array_equal(state, ep["state"])
        np.testing.assert_array_equal(action, ep["action"])
        for name, frames in ep["frames"].items():
            col = {"exterior_1_left": "exterior_image_1_left", "exterior_2_left": "exterior_image_2_left"}
            view = col.get(name, "wrist_image_left")
            for t, frame in enumerate(frames):
                assert psnr(data.frame(e, view, t), frame) > 40
