"""Corrupt-input corpus: JPEGs whose entropy-coded data is damaged (markers intact, the RLDS record CRC
recomputed, as a broken encoder or copy leaves them). OpenCV decodes them silently (libjpeg only warns);
ingest, `pipeline verify` and the loader must refuse them, naming the file, episode, view and frame."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from _droid_fixtures import droid_path, jpeg, pattern_frame, rlds_episode, write_rlds

from pipeline.dataset import ShardedDataset
from pipeline.schema import FormatError
from pipeline.shards import decode_image


def corrupt_entropy(data: bytes, pairs: int = 6) -> bytes:
    """Overwrite 2 * `pairs` bytes in the middle of the scan with stuffed 0xFF bytes (FF 00): an all-ones
    bit run, which no JPEG Huffman table codes, so libjpeg warns "bad Huffman code" and decodes on. Every
    marker stays in place and the byte count is unchanged."""
    sos = data.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(data[sos + 2 : sos + 4], "big")  # first entropy-coded byte
    end = data.rindex(b"\xff\xd9")
    mid = (start + end) // 2
    while data[mid - 1] == 0xFF:  # do not split a stuffed pair
        mid += 1
    assert mid + 2 * pairs < end, "frame too small to corrupt in the middle"
    return data[:mid] + b"\xff\x00" * pairs + data[mid + 2 * pairs :]


@pytest.fixture
def bad_frame() -> tuple[bytes, bytes]:
    good = jpeg(pattern_frame(7, 48, 64), quality=95)
    return good, corrupt_entropy(good)


def test_opencv_is_silent_and_decode_image_is_not(bad_frame):
    good, bad = bad_frame
    silent = cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_COLOR)
    assert silent is not None and silent.shape == (48, 64, 3)  # the old decoder accepted it: the hard case
    ref = cv2.imdecode(np.frombuffer(good, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(decode_image(good, "jpeg", 48, 64), ref)  # same pixels as OpenCV
    with pytest.raises(ValueError, match="corrupt JPEG"):
        decode_image(bad, "jpeg", 48, 64)
    with pytest.raises(ValueError, match="corrupt JPEG"):
        decode_image(good[: len(good) // 2], "jpeg", 48, 64)  # truncated


def _rlds_with_corrupt_frame(tmp_path, view: str = "wrist_image_left", step: int = 2):
    rng = np.random.default_rng(3)
    fps = [droid_path("ILIAD", "success", "2023-07-12", f"ts{i}") for i in range(2)]
    eps = [rlds_episode(rng, 4, file_path=fps[i], seed=i + 1) for i in range(2)]
    frames, kind = eps[0]["feats"][f"steps/observation/{view}"]
    frames = list(frames)
    frames[step] = corrupt_entropy(frames[step])
    eps[0]["feats"][f"steps/observation/{view}"] = (frames, kind)
    return write_rlds(tmp_path / "droid" / "1.0.1" / "droid-train.tfrecord-00000-of-00001", eps)  # CRCs valid


@pytest.mark.parametrize("mode", [[], ["--decode-jpeg"]])
def test_ingest_refuses_corrupt_jpeg(tmp_path, run_cli, capsys, mode):
    path = _rlds_with_corrupt_frame(tmp_path)
    out = tmp_path / "out"
    assert run_cli("ingest", "droid", path.parent, "--out", out, "--no-progress", *mode) == 2
    err = capsys.readouterr().err
    assert path.name in err and f"{path.name}:0" in err and "steps/observation/wrist_image_left" in err
    assert "step 2" in err and "corrupt JPEG" in err
    assert not (out / "dataset.json").exists()
    out2 = tmp_path / "out2"
    assert run_cli("ingest", "droid", path.parent, "--out", out2, "--no-progress", "--skip-bad", *mode) == 0
    report = json.loads((out2 / "ingest_report.json").read_text())
    assert [(s["episode"], s["key"]) for s in report["skipped"]] == [
        (f"{path.name}:0", "steps/observation/wrist_image_left")
    ]
    assert json.loads((out2 / "dataset.json").read_text())["counts"]["episodes"] == 1


def test_unchecked_passthrough_is_caught_by_verify_and_the_loader(tmp_path, run_cli, capsys):
    path = _rlds_with_corrupt_frame(tmp_path, view="exterior_image_2_left", step=1)
    out = tmp_path / "out"
    assert run_cli("ingest", "droid", path.parent, "--out", out, "--no-progress", "--no-check-jpeg") == 0
    capsys.readouterr()
    assert run_cli("verify", out, "--windows", "0", "--all-frames", "--no-progress") == 1
    err = capsys.readouterr().err
    assert err.count("FAIL") == 1 and "corrupt JPEG" in err
    assert f"{path.name}:0" in err and "images.exterior_2_left frame 1" in err and ".gwms" in err
    ds = ShardedDataset(str(out))
    ep = next(i for i, e in enumerate(ds.episodes) if e["key"] == f"{path.name}:0")
    with pytest.raises(FormatError, match="exterior_2_left frame 1: corrupt JPEG"):
        ds.frame(ep, "exterior_2_left", 1)  # what the training loader calls
    ds.frame(ep, "exterior_2_left", 0)  # its neighbours decode
    from pipeline.loader import WindowDataset

    windows = WindowDataset(ds, horizon=2)
    at = int(windows.starts[ep])  # window (ep, 0); (ep, 1) holds the bad frame
    with pytest.raises(FormatError, match="exterior_2_left frame 1: corrupt JPEG"):
        windows.batch([at, at + 1])  # the trainer's batch path
    windows.batch([at, at])
    assert run_cli("verify", out, "--no-progress", "--windows", "0") == 0  # the structure itself is sound
