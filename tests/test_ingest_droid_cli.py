"""End to end: `pipeline ingest droid SRC --out DIR` (RLDS and raw inputs) -> pipeline.loader.WindowDataset;
bad input through the CLI; the --dry-run projection and its arithmetic (docs/design.md, "Storage arithmetic of caches")."""

from __future__ import annotations

import json

import cv2
import numpy as np
from _droid_fixtures import droid_args, droid_path, psnr, rlds_episode, write_raw_episode, write_rlds

from pipeline.cache import bytes_per_frame, frame_layout
from pipeline.loader import WindowDataset
from pipeline.sources.droid import DroidSource
from pipeline.sources.droid.dryrun import dry_run_report, model_token_dim


def _shards(tmp_path):
    rng = np.random.default_rng(5)
    fp = [droid_path("ILIAD", "success", "2023-07-12", f"ts{i}") for i in range(3)]
    a = [rlds_episode(rng, 5, file_path=fp[0], seed=1), rlds_episode(rng, 3, file_path=fp[1], seed=2)]
    b = [rlds_episode(rng, 4, file_path=fp[2], lang=("open the drawer", "", ""), seed=3)]
    src = tmp_path / "droid" / "1.0.1"
    write_rlds(src / "droid-train.tfrecord-00000-of-00002", a)
    write_rlds(src / "droid-train.tfrecord-00001-of-00002", b)
    return src, a + b


def test_rlds_cli_roundtrip_through_loader(tmp_path, run_cli):
    src, eps = _shards(tmp_path)
    out = tmp_path / "out"
    assert run_cli("ingest", "droid", src, "--out", out, "--no-progress") == 0
    desc = json.loads((out / "dataset.json").read_text())
    assert desc["counts"]["episodes"] == 3 and desc["counts"]["frames"] == 12
    assert desc["spec"]["notes"]["input_format"] == "rlds"
    ds = WindowDataset(str(out), horizon=4)
    assert len(ds) == 12
    for e, src_ep in enumerate(eps):
        raw = src_ep["raw"]
        state, action = ds.data.arrays(e)
        assert np.array_equal(
            state,
            np.concatenate(
                [raw["observation/joint_position"], raw["observation/gripper_position"]], 1
            ).astype(np.float32),
        )
        assert np.array_equal(
            action,
            np.concatenate(
                [raw["action_dict/joint_velocity"], raw["action_dict/gripper_position"]], 1
            ).astype(np.float32),
        )
        for t in range(len(raw["wrist_image_left"])):
            assert ds.data.frame_bytes(e, "wrist_left", t) == raw["wrist_image_left"][t]  # passthrough
    item = ds[5]  # episode 1, t = 0: horizon 4 over a 3-step episode -> one padded step
    assert item["episode_index"] == 1 and item["frame_index"] == 0
    assert item["action_is_pad"].tolist() == [False, False, False, True]
    ref = cv2.imdecode(np.frombuffer(eps[1]["raw"]["exterior_image_2_left"][0], np.uint8), 1)[:, :, ::-1]
    assert np.array_equal(item["observation.images.exterior_2_left"].numpy(), ref)
    assert ds[8]["task"] == "open the drawer"


def test_raw_cli_roundtrip_through_loader(tmp_path, run_cli):
    rng = np.random.default_rng(6)
    raw = write_raw_episode(
        tmp_path / "raw",
        "RAIL",
        "success",
        "2023-09-01",
        "Fri_Sep__1_09:00:00_2023",
        rng,
        5,
        uuid="RAIL+1+x",
        seed=4,
    )
    out = tmp_path / "out"
    assert (
        run_cli(
            "ingest",
            "droid",
            tmp_path / "raw",
            "--out",
            out,
            "--no-progress",
            "--image-size",
            "native",
            "--image-encoding",
            "raw",
        )
        == 0
    )
    ds = WindowDataset(str(out), horizon=2)
    state, action = ds.data.arrays(0)
    assert np.array_equal(
        action,
        np.concatenate([raw["action/joint_velocity"], raw["action/gripper_position"][:, None]], 1).astype(
            np.float32
        ),
    )
    assert np.array_equal(state[:, :7], raw["joint_positions"].astype(np.float32))
    for t in range(5):  # H.264 crf 0 yuv444 -> RGB, stored raw: within 35 dB of the frame written
        assert psnr(ds.data.frame(0, "wrist_left", t), raw["frames/wrist"][t]) > 35
    row = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
    assert row["metadata"]["cameras"]["exterior_1_left"]["serial"] == "24259877"


def test_cli_bad_input_exit_code_and_skip_bad(tmp_path, run_cli, capsys):
    src, _ = _shards(tmp_path)
    shard = src / "droid-train.tfrecord-00001-of-00002"
    data = bytearray(shard.read_bytes())
    data[40] ^= 0xFF
    shard.write_bytes(data)
    out = tmp_path / "out"
    assert run_cli("ingest", "droid", src, "--out", out, "--no-progress") == 2
    err = capsys.readouterr().err
    assert shard.name in err and "record 0" in err and "tfrecord.data_crc" in err
    # no dataset files; only the complete task's shards stay (for resume), none of the bad task's
    assert not (out / "dataset.json").exists()
    assert not list((out / "shards").glob("*00001-of-00002*"))
    out2 = tmp_path / "out2"
    assert run_cli("ingest", "droid", src, "--out", out2, "--no-progress", "--skip-bad") == 0
    report = json.loads((out2 / "ingest_report.json").read_text())
    assert [(s["episode"], s["key"]) for s in report["skipped"]] == [("record 0", "tfrecord.data_crc")]
    assert json.loads((out2 / "dataset.json").read_text())["counts"]["episodes"] == 2


def test_dry_run_uses_the_cache_stage_projection(tmp_path):
    """The storage arithmetic of docs/design.md, through the cache stage's own functions (which the dry run calls)."""
    assert model_token_dim() == 2048
    assert bytes_per_frame(256, 2048, "fp16") == 2**20  # 256 tokens fp16 = 1 MiB per frame
    assert abs(bytes_per_frame(1369, 2048, "fp16") / 2**20 - 5.35) < 0.01  # 1369 tokens = 5.3 MiB
    assert bytes_per_frame(100, 2048, "int8") == 100 * 2048 + 100 * 4  # + one float32 scale per token
    assert abs(27.6e6 * bytes_per_frame(256, 2048, "fp16") / 1e12 - 28.9) < 0.1  # the 29 TB of 27.6 M frames
    assert frame_layout(180, 320, 512, 1)["patch_tokens"] == 24 * 43  # a DROID frame at the 1B budget


def test_dry_run_projection(tmp_path, run_cli, capsys):
    src, _ = _shards(tmp_path)
    args = droid_args(
        dry_run_sample=2, cache_resolution=32, cache_frame_stride=2, cache_dtype="int8", cache_pooling=1
    )
    report = dry_run_report(DroidSource(args), [str(src)], args)
    # sample = the 2 episodes of shard 0 (5 + 3 frames); 3 input episodes -> 3 * 4 = 12 frames projected
    assert "3 input episodes" in report and "12 frames" in report
    # 24x32 at a budget of (32/16)^2 = 4 patches: the encoder's crop + balanced resize gives 32x32 = 2 x 2
    # patches (test_cache_vggt checks frame_layout against the encoder itself), plus 17 register tokens
    assert frame_layout(24, 32, 32, 1) == {"input_shape": [32, 32], "patch_tokens": 4, "tokens_per_frame": 21}
    per_frame = 21 * (2048 + 4)  # int8 values + a float32 scale per token
    assert "4 patch + 17 register tokens" in report
    assert (
        "x 8 frames" in report
    )  # ceil(5/2) + ceil(3/2) = 5 cached frames per 2 episodes: 3 * 2.5 = 7.5 -> 8
    assert f"{per_frame * 7.5 / 1024:.1f} KiB" in report
    assert run_cli("ingest", "droid", src, "--out", tmp_path / "o", "--dry-run") == 0
    assert "VGGT cache (wrist_left" in capsys.readouterr().out and not (tmp_path / "o").exists()


def test_wrong_format_messages_say_what_was_expected(tmp_path, run_cli, capsys):
    from _droid_fixtures import jpeg, pattern_frame

    bridge = {
        "steps/observation/image_0": ([jpeg(pattern_frame(1))] * 3, "byte"),
        "steps/observation/state": (np.zeros(21), "float"),
        "steps/action": (np.zeros(21), "float"),
        "steps/language_instruction": ([b"put the spoon in the pot"] * 3, "byte"),
    }
    shard = write_rlds(
        tmp_path / "bridge" / "bridge_dataset-train.tfrecord-00000-of-00001", [{"feats": bridge}]
    )
    assert run_cli("ingest", "droid", shard.parent, "--out", tmp_path / "o1", "--no-progress") == 2
    err = capsys.readouterr().err
    assert (
        "not DROID: these DROID keys are missing" in err and "steps/observation/exterior_image_1_left" in err
    )
    assert str(shard) in err and "record 0" in err
    (tmp_path / "empty").mkdir()
    assert run_cli("ingest", "droid", tmp_path / "empty", "--out", tmp_path / "o2", "--no-progress") == 2
    err = capsys.readouterr().err
    assert "found no DROID input" in err and "trajectory.h5" in err and "pass --format" not in err
