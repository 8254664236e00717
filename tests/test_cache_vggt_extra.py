"""`pipeline cache-vggt` beyond the happy path: cache -> loader alignment with a synthetic encoder, resume
after SIGKILL, the torchrun partition (2 CPU ranks, gloo), and bad input leaving nothing behind."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import REPO, artifact
from libero_fixtures import write_libero_file
from safetensors.torch import load_file, save_file

from pipeline.cache import CACHE_DESCRIPTOR, Encoder, run_cache_vggt
from pipeline.cache_format import TokenFileReader
from pipeline.cli import main, parse_command
from pipeline.loader import WindowDataset
from pipeline.schema import load_json
from pipeline.shards import sha256_file

LENGTHS = [7, 5, 4]  # synthetic episodes: demo d, frame t has the constant colour frame_colour(d, t)
HORIZON = 3
GRID = 4  # 32 px images at --resolution 64 -> 64 x 64 input -> 4 x 4 patches
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def frame_colour(demo: int, t: int) -> tuple[int, int, int]:
    """Target (wrist) view colour: R encodes t, G the demo, B = 128 (the third-person view has B = 5)."""
    return 10 + 7 * t, 30 + 50 * demo, 128


def synthetic_encoder(dim: int = 8, fail: bool = False) -> Encoder:
    """Writes what it sees of view 0 into the tokens: channels 0-2 = RGB (0-255) of the constant target-view
    image, channel 3 = patch index (patches) or 100 + token index (registers), channel 4 = layer."""

    def encode(images, layer):
        batch, _, _, height, width = images.shape
        if fail:
            raise RuntimeError("synthetic encoder failure")
        view = images[:, 0]  # [B, 3, H, W]
        assert float((view.amax((-2, -1)) - view.amin((-2, -1))).max()) < 0.5 / 255  # constant images
        rgb = (view.mean((-2, -1)) * 255).round()  # [B, 3]
        num_patches = (height // 16) * (width // 16)
        patch = torch.zeros(batch, num_patches, dim)  # [B, P, D]
        patch[..., :3] = rgb[:, None]
        patch[..., 3] = torch.arange(num_patches, dtype=torch.float32)
        patch[..., 4] = layer
        reg = torch.zeros(batch, 17, dim)  # [B, 17, D]
        reg[..., :3] = rgb[:, None]
        reg[..., 3] = 100 + torch.arange(17, dtype=torch.float32)
        return patch, reg

    return Encoder(encode, depth=3)


def cache_args(ds, ckpt, *extra):
    return parse_command(
        [
            "cache-vggt",
            str(ds),
            "--checkpoint",
            str(ckpt),
            "--resolution",
            "64",
            "--batch-timesteps",
            "3",
            "--no-progress",
            *map(str, extra),
        ]
    )[2]


@pytest.fixture(scope="module")
def synthetic_dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("synthetic")
    src = tmp / "src" / "a_demo.hdf5"
    write_libero_file(src, num_demos=len(LENGTHS), lengths=LENGTHS, size=32)
    with h5py.File(src, "r+") as f:  # replace the images by constant colours that name (demo, t)
        for d, n in enumerate(LENGTHS):
            obs = f[f"data/demo_{d}/obs"]
            wrist = np.zeros((n, 32, 32, 3), np.uint8)
            agent = np.zeros((n, 32, 32, 3), np.uint8)
            for t in range(n):
                wrist[t] = frame_colour(d, t)
                agent[t] = (250 - 7 * t, 5, 5)
            obs["eye_in_hand_rgb"][...] = wrist
            obs["agentview_rgb"][...] = agent
    ckpt = tmp / "synthetic.ckpt"
    ckpt.write_bytes(b"synthetic encoder: names the cache id only")
    out = tmp / "ds"
    assert (
        main(
            [
                "ingest",
                "libero",
                str(src.parent),
                "--out",
                str(out),
                "--image-encoding",
                "raw",
                "--max-shard-mb",
                "0.001",
                "--no-progress",
            ]
        )
        == 0
    )  # one shard per episode
    return out, ckpt


def pooled_patch_index(pool: int) -> np.ndarray:
    """Expected channel 3 after k x k average pooling of the patch-index grid, computed by loops."""
    side = GRID // pool
    out = np.zeros(side * side)
    for i in range(side):
        for j in range(side):
            out[i * side + j] = np.mean(
                [(pool * i + a) * GRID + pool * j + b for a in range(pool) for b in range(pool)]
            )
    return out


@pytest.mark.parametrize("stride,pool", [(1, 1), (2, 2), (3, 2)])
def test_tokens_of_frame_t_belong_to_frame_t(synthetic_dataset, stride, pool):
    ds_path, ckpt = synthetic_dataset
    res = run_cache_vggt(
        cache_args(ds_path, ckpt, "--dtype", "fp16", "--frame-stride", stride, "--pool", pool, "--layer", 1),
        encoder=synthetic_encoder(),
    )
    assert (
        res["complete"] and res["frame_stride"] == stride and res["num_patch_tokens"] == (GRID // pool) ** 2
    )
    windows = WindowDataset(str(ds_path), horizon=HORIZON, cache=res["cache_id"])
    demos_seen, padded = set(), 0
    for index in range(len(windows)):
        item = windows[index]
        ep, t = item["episode_index"], item["frame_index"]
        image = item["observation.images.eye_in_hand"].numpy()  # [H, W, 3]
        r, g, b = (int(c) for c in image[0, 0])
        assert (image == image[0, 0]).all() and r == 10 + 7 * t and b == 128  # the window's own frame is t
        demo = (g - 30) // 50
        demos_seen.add(demo)
        length = int(windows.data.lengths[ep])
        cached = -(-length // stride)  # ceil(length / stride)
        k0 = t // stride
        patch = item["wm.patch_tokens"].float().numpy()  # [T+1, P', D]
        reg = item["wm.register_tokens"].float().numpy()  # [T, 17, D]
        assert patch.shape == (HORIZON + 1, (GRID // pool) ** 2, 8) and reg.shape == (HORIZON, 17, 8)
        for i in range(HORIZON + 1):
            frame = min(k0 + i, cached - 1) * stride  # the dataset frame cached step i stands for
            expected = np.array(frame_colour(demo, frame), np.float32)
            assert (patch[i, :, :3] == expected).all(), (ep, t, i, frame, patch[i, 0, :3])
            np.testing.assert_array_equal(patch[i, :, 3], pooled_patch_index(pool))
            assert (patch[i, :, 4] == 1).all()  # --layer reached the encoder
            assert bool(item["wm.is_pad"][i]) == (k0 + i >= cached)
            if i < HORIZON:
                assert (reg[i, :, :3] == expected).all()
                np.testing.assert_array_equal(reg[i, :, 3], 100 + np.arange(17))
        padded += int(item["wm.is_pad"].any())
    assert demos_seen == set(range(len(LENGTHS))) and padded > 0


def test_ranks_without_process_group_fall_back_to_last_writer(synthetic_dataset, tmp_path, monkeypatch):
    """RANK / WORLD_SIZE without a torchrun rendezvous: rank 0 leaves cache.json to the rank that finishes
    last; the result equals a single-process run byte for byte (sidecars aside from rank / world_size)."""
    import shutil

    ds_path, ckpt = synthetic_dataset
    args = ("--dtype", "int8", "--layer", 0, "--frame-stride", 2)
    split, single = tmp_path / "split", tmp_path / "single"
    for dst in (split, single):
        shutil.copytree(ds_path, dst, ignore=shutil.ignore_patterns("caches"))
    single_res = run_cache_vggt(cache_args(single, ckpt, *args), encoder=synthetic_encoder())
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    first = run_cache_vggt(cache_args(split, ckpt, *args), encoder=synthetic_encoder())
    cdir = Path(first["cache_dir"])
    assert not first["complete"] and not (cdir / CACHE_DESCRIPTOR).exists()
    monkeypatch.setenv("RANK", "1")
    assert run_cache_vggt(cache_args(split, ckpt, *args), encoder=synthetic_encoder())["complete"]
    shards = [r["file"] for r in load_json(split / "manifest.json")["shards"]]
    ranks = {load_json(p)["shard"]: load_json(p)["rank"] for p in cdir.glob("*.tokens.json")}
    assert len(shards) == len(LENGTHS) and ranks == {s: i % 2 for i, s in enumerate(shards)}
    drop = ("rank", "world_size")
    assert cache_files(cdir, drop) == cache_files(Path(single_res["cache_dir"]), drop)


def test_failed_run_leaves_nothing(synthetic_dataset, tmp_path):
    ds_path, ckpt = synthetic_dataset
    before = sorted(p.name for p in (ds_path / "caches").iterdir()) if (ds_path / "caches").exists() else []
    with pytest.raises(RuntimeError, match="synthetic encoder failure"):
        run_cache_vggt(
            cache_args(ds_path, ckpt, "--dtype", "int8", "--layer", 2), encoder=synthetic_encoder(fail=True)
        )
    after = sorted(p.name for p in (ds_path / "caches").iterdir()) if (ds_path / "caches").exists() else []
    assert after == before  # the new cache directory was removed again, the other caches kept


# --- subprocess runs with the reduced official model: resume after SIGKILL, torchrun partition -----------

NUM_SHARDS = 8


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """A dataset of 8 one-episode shards and the cache of one uninterrupted single-process run."""
    fixture = artifact("vggt_omega_parity_a")
    tmp = tmp_path_factory.mktemp("sharded")
    write_libero_file(tmp / "src" / "a_demo.hdf5", num_demos=NUM_SHARDS, lengths=[6] * NUM_SHARDS, size=32)
    pristine = tmp / "pristine"
    assert (
        main(
            [
                "ingest",
                "libero",
                str(tmp / "src"),
                "--out",
                str(pristine),
                "--max-shard-mb",
                "0.001",
                "--no-progress",
            ]
        )
        == 0
    )
    assert len(load_json(pristine / "manifest.json")["shards"]) == NUM_SHARDS
    argv = [
        "--checkpoint",
        str(fixture / "weights.safetensors"),
        "--config",
        str(fixture / "config.json"),
        "--resolution",
        "96",
        "--batch-timesteps",
        "2",
        "--dtype",
        "int8",
        "--no-progress",
    ]
    reference = copy_dataset(pristine, tmp / "reference")
    cache_in_process(reference, argv)
    return pristine, argv, only_cache(reference)


def cache_in_process(ds: Path, argv: list[str]) -> None:
    """`pipeline cache-vggt` in this process with one thread, as the subprocesses run (OMP_NUM_THREADS=1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["cache-vggt", str(ds), *argv]) == 0
    finally:
        torch.set_num_threads(threads)


def copy_dataset(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def only_cache(ds: Path) -> Path:
    caches = [p for p in (ds / "caches").iterdir() if not p.name.endswith(".lock")]
    assert len(caches) == 1, caches
    return caches[0]


def cache_files(cache_dir: Path, drop: tuple[str, ...] = ()) -> dict[str, object]:
    """name -> bytes, sidecars as parsed JSON without the `drop` keys."""
    out: dict[str, object] = {}
    for p in sorted(cache_dir.iterdir()):
        if p.name.endswith(".tokens.json"):
            out[p.name] = {k: v for k, v in load_json(p).items() if k not in drop}
        else:
            out[p.name] = p.read_bytes()
    return out


def test_resume_after_sigkill_gives_identical_bytes(sharded, tmp_path):
    pristine, argv, reference = sharded
    ds = copy_dataset(pristine, tmp_path / "ds")
    cmd = [sys.executable, "-m", "pipeline.cli", "cache-vggt", str(ds), *argv]
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=SUBPROCESS_ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 120
    while not list((ds / "caches").glob("*/*.tokens.json")):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "no shard finished within 120 s"
        time.sleep(0.002)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it was killed: enlarge the workload"
    cdir = only_cache(ds)
    names = sorted(p.name for p in cdir.iterdir())
    assert CACHE_DESCRIPTOR not in names
    sidecars = [n for n in names if n.endswith(".tokens.json")]
    assert 1 <= len(sidecars) < NUM_SHARDS
    for n in names:
        if n.endswith(".tokens.json"):  # a sidecar names a complete token file with its checksum
            meta = load_json(cdir / n)
            assert sha256_file(cdir / meta["file"]) == meta["sha256"]
        elif n.endswith(".tokens"):  # complete (renamed after close), perhaps not yet recorded
            assert len(TokenFileReader(str(cdir / n)).footer["episodes"]) == 1
        else:
            assert n.startswith(".") and n.endswith(".tmp"), n  # temporaries only
    lock = cdir.parent / f".{cdir.name}.lock"
    assert lock.read_text().startswith(f"pid {proc.pid} on host ")  # the killed writer's, no longer held
    cache_in_process(ds, argv)  # the rerun takes the lock, skips the recorded shards and rebuilds the rest
    assert cache_files(cdir) == cache_files(reference)
    assert not lock.exists()  # released: nothing left beside the cache


def test_torchrun_two_ranks_partition_shards(sharded, tmp_path):
    pristine, argv, reference = sharded
    ds = copy_dataset(pristine, tmp_path / "ds")
    torchrun = Path(sys.executable).with_name("torchrun")
    launcher = [str(torchrun)] if torchrun.exists() else [sys.executable, "-m", "torch.distributed.run"]
    run = subprocess.run(
        [*launcher, "--standalone", "--nproc_per_node=2", "-m", "pipeline.cli", "cache-vggt", str(ds), *argv],
        check=False,
        cwd=REPO,
        env=SUBPROCESS_ENV,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.count("wrote ") == 2  # after the gloo barrier both ranks report the complete cache
    cdir = only_cache(ds)
    shards = [r["file"] for r in load_json(ds / "manifest.json")["shards"]]
    by_rank: dict[int, set[str]] = {0: set(), 1: set()}
    for p in cdir.glob("*.tokens.json"):
        meta = load_json(p)
        assert meta["world_size"] == 2
        by_rank[meta["rank"]].add(meta["shard"])
    assert by_rank[0] == set(shards[0::2]) and by_rank[1] == set(shards[1::2])  # disjoint, covering
    assert cache_files(cdir, drop=("rank", "world_size")) == cache_files(
        reference, drop=("rank", "world_size")
    )


# --- bad input: a clear error, exit code != 0, no cache directory left ---------------------------------


@pytest.fixture
def small_dataset(tmp_path):
    write_libero_file(tmp_path / "src" / "a_demo.hdf5", num_demos=1, lengths=[3], size=32)
    out = tmp_path / "ds"
    assert main(["ingest", "libero", str(tmp_path / "src"), "--out", str(out), "--no-progress"]) == 0
    return out


def refused(capsys, ds: Path, ckpt: Path, *extra: str, config: Path | None = None) -> str:
    argv = ["cache-vggt", str(ds), "--checkpoint", str(ckpt), "--resolution", "64", "--no-progress", *extra]
    rc = main(argv + (["--config", str(config)] if config else []))
    err = capsys.readouterr().err
    assert rc != 0, err
    assert not (ds / "caches").exists(), sorted((ds / "caches").rglob("*"))
    return err


def test_bad_checkpoints_and_views_are_refused(small_dataset, tmp_path, capsys):
    fixture = artifact("vggt_omega_parity_a")
    config = fixture / "config.json"
    err = refused(capsys, small_dataset, tmp_path / "absent.safetensors", config=config)
    assert "checkpoint not found" in err and "absent.safetensors" in err

    state = load_file(str(fixture / "weights.safetensors"))
    del state["aggregator.camera_token"]
    state["aggregator.extra_head.weight"] = torch.zeros(3)
    state["aggregator.frame_blocks.0.attn.proj.weight"] = torch.zeros(64, 32)
    save_file(state, str(tmp_path / "wrong.safetensors"))
    err = refused(capsys, small_dataset, tmp_path / "wrong.safetensors", config=config)
    for needle in (
        "1 missing",
        "camera_token",
        "1 unexpected",
        "extra_head.weight",
        "1 wrong shape",
        "frame_blocks.0.attn.proj.weight: checkpoint (64, 32) vs model (64, 64)",
    ):
        assert needle in err, (needle, err)

    marker = tmp_path / "payload_ran"

    class Payload:
        def __reduce__(self):
            return (os.mkdir, (str(marker),))

    torch.save({"aggregator.camera_token": Payload()}, tmp_path / "code.pt")
    err = refused(capsys, small_dataset, tmp_path / "code.pt", config=config)
    assert "refusing to unpickle" in err and not marker.exists()

    err = refused(
        capsys, small_dataset, fixture / "weights.safetensors", "--target-view", "front_camera", config=config
    )
    assert "no view named or with role 'front_camera'" in err and "eye_in_hand" in err
    err = refused(capsys, small_dataset, fixture / "weights.safetensors", "--layer", "4", config=config)
    assert "--layer 4 outside [0, 4)" in err
