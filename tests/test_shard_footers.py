"""Shard footers and the episode index are untrusted input (docs/format.md, "Shard file"): a footer with an
object dtype, an array that runs past the file, a negative offset or a frame offset table that runs backwards
or out of the frame region is refused by ShardReader with a FormatError naming the shard, the episode and the
key, and by `pipeline verify` with a FAIL line (exit 1), never a NumPy or OS error; an episodes.jsonl that
disagrees with the footers (length, position, key) is refused when ShardedDataset opens, not at a later read."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from libero_fixtures import write_libero_file

from pipeline.cli import main as pipeline_main
from pipeline.dataset import ShardedDataset
from pipeline.schema import FormatError
from pipeline.shards import MAGIC, TAIL, ShardReader


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("footers")
    write_libero_file(root / "src" / "a_demo.hdf5", num_demos=2, lengths=[5, 4], size=16)
    out = root / "ds"
    argv = [
        "ingest",
        "libero",
        str(root / "src"),
        "--out",
        str(out),
        "--image-encoding",
        "raw",
        "--no-progress",
    ]
    assert pipeline_main(argv) == 0
    return out


def _copy(clean: Path, tmp_path: Path) -> tuple[Path, Path]:
    ds = tmp_path / "ds"
    shutil.copytree(clean, ds)
    (shard,) = sorted((ds / "shards").glob("*.gwms"))
    return ds, shard


def _split(data: bytes) -> tuple[bytes, dict]:
    footer_len, _ = TAIL.unpack(data[-TAIL.size :])
    start = len(data) - TAIL.size - footer_len
    return data[:start], json.loads(data[start : len(data) - TAIL.size])


def _rewrite(ds: Path, shard: Path, body: bytes, footer: dict) -> None:
    """Write `body` + `footer` as the shard and update manifest.json's checksum and size, so that only the
    footer (or the body's content) is wrong, as a crafted file would be."""
    text = json.dumps(footer).encode()
    data = body + text + TAIL.pack(len(text), MAGIC)
    shard.write_bytes(data)
    manifest = json.loads((ds / "manifest.json").read_text())
    for row in manifest["shards"]:
        if row["file"] == f"shards/{shard.name}":
            row["sha256"], row["bytes"] = hashlib.sha256(data).hexdigest(), len(data)
    (ds / "manifest.json").write_text(json.dumps(manifest))


def _array(footer: dict, name: str, episode: int = 0) -> dict:
    return footer["episodes"][episode]["arrays"][name]


def _object_dtype(body: bytes, footer: dict) -> bytes:
    _array(footer, "observation.state")["dtype"] = "|O"
    return body


def _huge_shape(body: bytes, footer: dict) -> bytes:
    footer["episodes"][0]["arrays"]["extra"] = {"offset": 8, "dtype": "<f4", "shape": [10**12, 4]}
    return body


def _negative_offset(body: bytes, footer: dict) -> bytes:
    _array(footer, "action")["offset"] = -64
    return body


def _past_the_block(body: bytes, footer: dict) -> bytes:
    _array(footer, "action", 1)["offset"] = len(body) - 8  # its 4 x 7 floats would run into the footer
    return body


def _wrong_shape(body: bytes, footer: dict) -> bytes:
    _array(footer, "frames.agentview", 1)["shape"] = [99]
    return body


def _missing_array(body: bytes, footer: dict) -> bytes:
    del footer["episodes"][1]["arrays"]["frames.eye_in_hand"]
    return body


def _offsets_backwards(body: bytes, footer: dict) -> bytes:
    a = _array(footer, "frames.agentview")
    table = np.frombuffer(body, np.uint64, a["shape"][0], a["offset"]).copy()
    table[2], table[3] = table[3], table[2]
    return body[: a["offset"]] + table.tobytes() + body[a["offset"] + table.nbytes :]


def _offsets_into_the_array_block(body: bytes, footer: dict) -> bytes:
    a = _array(footer, "frames.eye_in_hand", 1)
    table = np.frombuffer(body, np.uint64, a["shape"][0], a["offset"]).copy()
    table[-1] = len(body)  # the last frame would end inside the array block
    return body[: a["offset"]] + table.tobytes() + body[a["offset"] + table.nbytes :]


CRAFTED: dict[str, tuple[Callable[[bytes, dict], bytes], str]] = {
    "object dtype": (_object_dtype, r"episode 0 \(.*\): arrays\.observation\.state: dtype '\|O' is not"),
    "10^12 rows": (
        _huge_shape,
        r"episode 0 \(.*\): arrays\.extra: 16000000000000 bytes at offset 8 run outside",
    ),
    "negative offset": (_negative_offset, r"episode 0 \(.*\): arrays\.action: .* at offset -64 run outside"),
    "past the block": (
        _past_the_block,
        r"episode 1 \(.*\): arrays\.action: 112 bytes at offset .* run outside",
    ),
    "wrong shape": (_wrong_shape, r"episode 1 \(.*\): arrays\.frames\.agentview: shape \[99\] != \[5\]"),
    "missing array": (_missing_array, r"episode 1 \(.*\): arrays\.frames\.eye_in_hand: missing"),
    "offsets backwards": (_offsets_backwards, r"episode 0 \(.*\): arrays\.frames\.agentview: not monotone"),
    "offsets into the block": (
        _offsets_into_the_array_block,
        r"episode 1 \(.*\): arrays\.frames\.eye_in_hand: offsets .* leave the frame region",
    ),
}


@pytest.mark.parametrize("case", sorted(CRAFTED))
def test_a_crafted_footer_is_named_by_the_reader_and_by_verify(clean, tmp_path, case, capsys):
    craft, words = CRAFTED[case]
    ds, shard = _copy(clean, tmp_path)
    body, footer = _split(shard.read_bytes())
    _rewrite(ds, shard, craft(body, footer), footer)
    with pytest.raises(FormatError, match=rf"{shard.name}: {words}"):
        ShardReader(str(shard))
    capsys.readouterr()
    assert pipeline_main(["verify", str(ds), "--no-progress"]) == 1
    fails = [line for line in capsys.readouterr().err.splitlines() if line.startswith("FAIL ")]
    assert len(fails) == 1 and shard.name in fails[0], fails
    assert re.search(words, fails[0]), fails


def test_the_crafted_footers_pass_unchanged(clean, tmp_path):
    """The rewrite itself (footer as plain JSON, manifest updated) leaves a sound dataset."""
    ds, shard = _copy(clean, tmp_path)
    body, footer = _split(shard.read_bytes())
    _rewrite(ds, shard, body, footer)
    assert pipeline_main(["verify", str(ds), "--all-frames", "--no-progress"]) == 0


def _edit_index(ds: Path, line: int, **changes) -> None:
    rows = [json.loads(x) for x in (ds / "episodes.jsonl").read_text().splitlines()]
    rows[line].update(changes)
    (ds / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"length": 6}, r"line 2 \(episode 1\): key 'length': 6, but shards/.* episode 1 has 4"),
        ({"position": 2}, r"line 2 \(episode 1\): key 'position': 2, but shards/.* holds 2 episodes"),
        ({"key": "other"}, r"line 2 \(episode 1\): key 'key': 'other', but shards/.* episode 1 has"),
    ],
)
def test_an_index_that_disagrees_with_the_footers_is_refused_at_open(clean, tmp_path, changes, words, capsys):
    ds, _ = _copy(clean, tmp_path)
    _edit_index(ds, 1, **changes)
    with pytest.raises(FormatError, match=rf"episodes\.jsonl {words}"):
        ShardedDataset(str(ds))
    if "length" in changes:  # verify compares the index with the manifest first: make that agree too
        manifest = json.loads((ds / "manifest.json").read_text())
        manifest["shards"][0]["frames"] += changes["length"] - 4
        (ds / "manifest.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    assert pipeline_main(["verify", str(ds), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert re.search(rf"FAIL .*episodes\.jsonl {words}", err), err


def test_a_footer_whose_features_disagree_with_the_descriptor_is_refused(clean, tmp_path):
    """dataset.json declares frame times (LIBERO at its control rate); a shard footer without them is named."""
    ds, shard = _copy(clean, tmp_path)
    body, footer = _split(shard.read_bytes())
    del footer["timestamps"]
    for ep in footer["episodes"]:
        del ep["arrays"]["timestamp_ns"]
    _rewrite(ds, shard, body, footer)
    with pytest.raises(
        FormatError, match=rf"{shard.name}: footer key 'timestamps': False, but .*dataset.json"
    ):
        ShardedDataset(str(ds))


def test_a_truncated_tail_is_named(clean, tmp_path):
    ds, shard = _copy(clean, tmp_path)
    data = shard.read_bytes()
    shard.write_bytes(data[:-16] + struct.pack("<Q8s", len(data), MAGIC))  # footer longer than the file
    with pytest.raises(FormatError, match=f"{shard.name}: bad tail"):
        ShardReader(str(shard))


def _with_recorded_cameras(path: Path) -> None:
    """Add the per-frame MuJoCo cameras sim_eval/collect.py records (a fixed camera at 1 m, looking down)."""
    import h5py

    with h5py.File(path, "a") as f:
        for name in [k for k in f["data"] if k.startswith("demo_")]:
            T = f[f"data/{name}/actions"].shape[0]
            for camera in ("agentview", "robot0_eye_in_hand"):
                g = f.create_group(f"data/{name}/cameras/{camera}")
                g["cam_fovy"] = np.full(T, 45.0)
                g["cam_xpos"] = np.tile([0.0, 0.0, 1.0], (T, 1))
                g["cam_xmat"] = np.tile(np.eye(3).reshape(9), (T, 1))


@pytest.mark.parametrize(
    "array, index, value, words",
    [
        ("camera.agentview.extrinsics", (1, 0, 0), 2.0, "rotation at step 1 is not orthonormal"),
        ("camera.eye_in_hand.intrinsics", (0, 1), -3.0, "focal length fy = -3.0 at step 0 is not positive"),
        ("timestamp_ns", (2,), 0, "not strictly increasing: frame 2 at 0 ns"),
    ],
)
def test_verify_checks_the_stored_cameras_and_frame_times(tmp_path, array, index, value, words, capsys):
    """Values the writer would never write (check_episode refuses them), put into a shard's array block."""
    src = tmp_path / "src" / "a_demo.hdf5"
    write_libero_file(src, num_demos=1, lengths=[4], size=16)
    _with_recorded_cameras(src)
    ds = tmp_path / "ds"
    assert pipeline_main(["ingest", "libero", str(src.parent), "--out", str(ds), "--no-progress"]) == 0
    assert pipeline_main(["verify", str(ds), "--no-progress"]) == 0
    (shard,) = sorted((ds / "shards").glob("*.gwms"))
    body, footer = _split(shard.read_bytes())
    a = _array(footer, array)
    values = np.frombuffer(body, np.dtype(a["dtype"]), int(np.prod(a["shape"])), a["offset"]).copy()
    values.reshape(a["shape"])[index] = value
    _rewrite(ds, shard, body[: a["offset"]] + values.tobytes() + body[a["offset"] + values.nbytes :], footer)
    capsys.readouterr()
    assert pipeline_main(["verify", str(ds), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert re.search(rf"FAIL .*{shard.name}: episode 0 \(.*\): {re.escape(array)}: {words}", err), err
