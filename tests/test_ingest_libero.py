"""LIBERO processed HDF5 -> shards -> window loader: exact round trip and format guarantees."""

import fsspec
import numpy as np
import pytest
from libero_fixtures import INSTRUCTION, write_libero_file

from pipeline.cli import main
from pipeline.dataset import ShardedDataset
from pipeline.loader import WindowDataset
from pipeline.shards import decode_image

TASK_A = "put_the_black_bowl_on_the_plate_demo.hdf5"
TASK_B = "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"


@pytest.fixture
def libero_dir(tmp_path):
    src = tmp_path / "libero_spatial"
    truth = {
        TASK_A: write_libero_file(src / TASK_A, num_demos=3, seed=0),
        TASK_B: write_libero_file(src / TASK_B, num_demos=2, seed=1, lengths=[10, 7]),
    }
    return src, truth


def ingest(src, out, *extra):
    rc = main(["ingest", "libero", str(src), "--out", str(out), "--no-progress", *map(str, extra)])
    assert rc == 0
    return ShardedDataset(str(out))


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


def test_raw_round_trip_is_exact(libero_dir, tmp_path):
    src, truth = libero_dir
    ds = ingest(src, tmp_path / "out", "--image-encoding", "raw")
    assert [v.role for v in ds.spec.views] == ["third_person", "wrist"]
    assert len(ds.spec.state_names) == 15 and len(ds.spec.action_names) == 7
    assert len(ds.episodes) == 5
    for ep in ds.episodes:
        fname, demo = ep["key"].split("/")[-1].split(":")
        t = truth[fname][demo]
        state, action = ds.arrays(ep["episode_index"])
        np.testing.assert_array_equal(action, t["actions"].astype(np.float32))
        np.testing.assert_array_equal(state, t["state"])
        for step in (0, len(action) - 1):
            np.testing.assert_array_equal(
                ds.frame(ep["episode_index"], "agentview", step), t["agentview"][step]
            )
            np.testing.assert_array_equal(
                ds.frame(ep["episode_index"], "eye_in_hand", step), t["eye_in_hand"][step]
            )
        assert ep["instructions"][0] == INSTRUCTION
    # Upright: the bright band generated at the top of the picture is at the top after ingest.
    img = ds.frame(0, "agentview", 0)
    assert img[:2].mean() > 240 and img[-2:].mean() < 240
    names = {e["key"].split("/")[-1].split(":")[0]: e["instructions"] for e in ds.episodes}
    assert names[TASK_B] == [INSTRUCTION, "turn on the stove"]


def test_jpeg_round_trip_psnr_and_windows(libero_dir, tmp_path):
    src, truth = libero_dir
    ds = ingest(src, tmp_path / "out", "--jpeg-quality", "95")
    worst = min(
        psnr(
            ds.frame(e["episode_index"], "agentview", s),
            truth[e["key"].split("/")[-1].split(":")[0]][e["metadata"]["demo"]]["agentview"][s],
        )
        for e in ds.episodes
        for s in range(e["length"])
    )
    assert worst > 35.0, f"JPEG q95 PSNR {worst:.1f} dB below the documented 35 dB"
    horizon = 8
    wd = WindowDataset(str(tmp_path / "out"), horizon=horizon)
    assert len(wd) == sum(e["length"] for e in ds.episodes)
    ep = ds.episodes[1]
    last_t = ep["length"] - 3
    index = ep["frame_offset"] + last_t
    item = wd[index]
    fname, demo = ep["key"].split("/")[-1].split(":")
    t = truth[fname][demo]
    assert item["episode_index"] == 1 and item["frame_index"] == last_t
    np.testing.assert_array_equal(item["action"][:3].numpy(), t["actions"][last_t:].astype(np.float32))
    np.testing.assert_array_equal(
        item["action"][3:].numpy(), np.repeat(t["actions"][-1:], 5, 0).astype(np.float32)
    )
    assert item["action_is_pad"].tolist() == [False] * 3 + [True] * 5
    np.testing.assert_array_equal(item["observation.state"].numpy(), t["state"][last_t])
    assert item["observation.images.agentview"].shape == (32, 32, 3)
    assert item["task"] == INSTRUCTION


def test_rerun_is_byte_identical(libero_dir, tmp_path):
    src, _ = libero_dir
    ingest(src, tmp_path / "a", "--workers", "2")
    ingest(src, tmp_path / "b")
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b
    for rel in files_a:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    # A rerun into the same directory skips complete tasks and changes nothing.
    before = {rel: (tmp_path / "a" / rel).read_bytes() for rel in files_a}
    ingest(src, tmp_path / "a")
    assert {rel: (tmp_path / "a" / rel).read_bytes() for rel in files_a} == before


def test_statistics_match_numpy(libero_dir, tmp_path):
    src, truth = libero_dir
    ds = ingest(src, tmp_path / "out")
    acts = (
        np.concatenate([d["actions"] for f in truth.values() for d in f.values()])
        .astype(np.float32)
        .astype(np.float64)
    )
    st = ds.stats["action"]
    np.testing.assert_allclose(st["mean"], acts.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st["std"], acts.std(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(st["min"], acts.min(0))
    np.testing.assert_array_equal(st["max"], acts.max(0))
    # Two tasks: q01/q99 are merged from per-task quantile grids (0.5 % spacing).
    lo, hi = np.quantile(acts, [0.01, 0.99], axis=0)
    spread = acts.max(0) - acts.min(0)
    assert np.all(np.abs(np.asarray(st["q01"]) - lo) < 0.05 * spread)
    assert np.all(np.abs(np.asarray(st["q99"]) - hi) < 0.05 * spread)
    assert st["count"] == len(acts) and st["names"][-1] == "gripper"


def test_single_task_quantiles_are_exact(tmp_path):
    write_libero_file(tmp_path / "src" / TASK_A, num_demos=2, lengths=[40, 33])
    ds = ingest(tmp_path / "src", tmp_path / "out")
    state = np.concatenate([ds.arrays(i)[0] for i in range(2)]).astype(np.float64)
    np.testing.assert_allclose(
        ds.stats["observation.state"]["q01"], np.quantile(state, 0.01, axis=0), rtol=1e-12
    )
    np.testing.assert_allclose(
        ds.stats["observation.state"]["q99"], np.quantile(state, 0.99, axis=0), rtol=1e-12
    )


def test_noops_pairing_and_orientation(tmp_path):
    truth = write_libero_file(tmp_path / "src" / TASK_A, num_demos=1, lengths=[15], noop_steps=4)["demo_0"]
    ds = ingest(
        tmp_path / "src",
        tmp_path / "noop",
        "--drop-noops",
        "--orientation",
        "rotate180",
        "--image-encoding",
        "raw",
    )
    state, action = ds.arrays(0)
    np.testing.assert_array_equal(action, truth["actions"][4:].astype(np.float32))  # 4 leading no-ops gone
    np.testing.assert_array_equal(state, truth["state"][4:])
    np.testing.assert_array_equal(ds.frame(0, "agentview", 0), truth["agentview"][4][:, ::-1])  # mirrored
    ds2 = ingest(tmp_path / "src", tmp_path / "next", "--pairing", "next")
    state2, action2 = ds2.arrays(0)
    np.testing.assert_array_equal(action2, truth["actions"][1:].astype(np.float32))  # obs[k] -> actions[k+1]
    np.testing.assert_array_equal(state2, truth["state"][:-1])
    assert ds2.descriptor["spec"]["notes"]["pairing"] == "next"


def test_read_through_fsspec(libero_dir, tmp_path):
    src, _ = libero_dir
    out = tmp_path / "out"
    local = WindowDataset(str(ingest(src, out).root), horizon=4)
    mem = fsspec.filesystem("memory")
    for p in out.rglob("*"):
        if p.is_file():
            mem.pipe(f"/ds/{p.relative_to(out).as_posix()}", p.read_bytes())
    for url in (f"file://{out}", "memory://ds"):
        remote = WindowDataset(url, horizon=4)
        for i in (0, len(local) - 1):
            a, b = local[i], remote[i]
            for key in ("observation.images.agentview", "observation.state", "action"):
                assert (a[key] == b[key]).all(), (url, key)


def test_shard_bound_splits_whole_episodes(libero_dir, tmp_path):
    src, _ = libero_dir
    ds = ingest(src, tmp_path / "out", "--max-shard-mb", "0.01", "--image-encoding", "raw")
    # every episode exceeds 10 KiB, so each shard holds exactly one whole episode
    assert len(ds.manifest["shards"]) == len(ds.episodes) == 5
    assert all(r["episodes"] == 1 for r in ds.manifest["shards"])
    footer_lengths = [ds.reader(e["shard"]).footer["episodes"][e["position"]]["length"] for e in ds.episodes]
    assert footer_lengths == [e["length"] for e in ds.episodes]


def test_decode_image_rejects_corrupt_jpeg():
    with pytest.raises(ValueError, match="corrupt JPEG"):
        decode_image(b"\xff\xd8garbage\xff\xd9", "jpeg", 8, 8)
