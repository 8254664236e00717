"""`pipeline cache-vggt` with the reduced official VGGT-Omega model of the parity fixture."""

import dataclasses
import shutil

import numpy as np
import pytest
import torch
from conftest import cache_vggt, ingest_libero

from pipeline.cache import CacheOptions, TokenCache, projected_size
from pipeline.cache_format import dequantize, fidelity, pool_patches, quantize
from pipeline.dataset import ShardedDataset
from pipeline.loader import WindowDataset


@pytest.fixture
def dataset(tmp_path):
    return ingest_libero(tmp_path / "ds", [5, 3])


def cache(ds, *extra):
    """The cache of these tests: 4 timesteps per batch (two batches for the 5-frame episode)."""
    return cache_vggt(ds, "--batch-timesteps", "4", *extra)


def direct_tokens(ds_path, model, episode, layer=3):
    from model.vggt_omega.checkpoint import load_aggregator
    from model.vggt_omega.config import AggregatorConfig
    from model.vggt_omega.encode import encode_timesteps
    from model.vggt_omega.preprocess import preprocess_views
    from pipeline.schema import load_json

    weights, config = model
    agg = load_aggregator(weights, AggregatorConfig.from_fixture_config(load_json(config)))
    ds = ShardedDataset(str(ds_path))
    views = ["eye_in_hand", "agentview"]  # target (wrist) first
    images = torch.stack(
        [
            preprocess_views([ds.frame(episode, v, t) for v in views], 64)
            for t in range(int(ds.lengths[episode]))
        ]
    )  # [L, 2, 3, 64, 64]
    return encode_timesteps(agg, images, layer, 0)


def test_bf16_cache_matches_direct_encoding_and_windows(dataset, fixture_model):
    cdir = cache(dataset, "--dtype", "bf16")
    ds = ShardedDataset(str(dataset))
    tc = TokenCache(ds, cdir.name)
    assert tc.descriptor["target_view"] == "eye_in_hand" and tc.descriptor["layer"] == 3
    assert tc.descriptor["num_patch_tokens"] == 16 and tc.descriptor["token_dim"] == 128
    # the content fields of CacheOptions as given; where to read/write and how to run are not content
    recorded = tc.descriptor["options"]
    assert recorded["resolution"] == 64 and recorded["dtype"] == "bf16" and recorded["batch_timesteps"] == 4
    assert recorded["target_view"] == "wrist" and recorded["layer"] is None  # as given (resolved: above)
    assert not {"dataset", "checkpoint", "device", "no_progress", "dry_run"} & set(recorded)
    patch, reg = direct_tokens(dataset, fixture_model, episode=0)  # [5, 16, 128], [5, 17, 128]
    w = tc.read_window(0, 1, horizon=3)
    assert w["wm.patch_tokens"].shape == (4, 16, 128) and w["wm.register_tokens"].shape == (3, 17, 128)
    torch.testing.assert_close(
        w["wm.patch_tokens"].float(), patch[1:5].to(torch.bfloat16).float(), rtol=0, atol=0
    )
    torch.testing.assert_close(
        w["wm.register_tokens"].float(), reg[1:4].to(torch.bfloat16).float(), rtol=0, atol=0
    )
    assert not w["wm.is_pad"].any()
    # Past the end: padded by repeating the last frame, flagged.
    end = tc.read_window(0, 3, horizon=3)
    assert end["wm.is_pad"].tolist() == [False, False, True, True]
    torch.testing.assert_close(end["wm.patch_tokens"][3].float(), patch[4].to(torch.bfloat16).float())
    # Through the loader, by cache id.
    item = WindowDataset(str(dataset), horizon=3, cache=cdir.name)[1]
    assert item["wm.patch_tokens"].shape == (4, 16, 128) and item["episode_index"] == 0
    rel = tc.descriptor["fidelity"]["relative_rms_error"]
    assert 0 < rel < 1e-2  # bf16 has 8 mantissa bits


def test_int8_cache_within_measured_error_and_resume(dataset, fixture_model, tmp_path):
    cdir = cache(dataset, "--dtype", "int8")
    tc = TokenCache(ShardedDataset(str(dataset)), cdir.name)
    patch, _ = direct_tokens(dataset, fixture_model, episode=1)
    got = tc.read_window(1, 0, horizon=2)["wm.patch_tokens"].float()  # [3, 16, 128]
    scale = patch.abs().amax(-1, keepdim=True) / 127
    assert torch.all((got - patch).abs() <= scale * 0.5 + 0.01 * patch.abs() + 1e-6)
    assert tc.descriptor["fidelity"]["mean_cosine"] > 0.999
    # Resume: remove the token file and its sidecar; the rerun rebuilds identical bytes.
    token_files = sorted(cdir.glob("*.tokens"))
    before = {p.name: p.read_bytes() for p in cdir.iterdir()}
    token_files[0].unlink()
    (cdir / "cache.json").unlink()
    cache(dataset, "--dtype", "int8")
    assert {p.name: p.read_bytes() for p in cdir.iterdir()} == before


def test_cache_from_other_dataset_is_refused(dataset, fixture_model, tmp_path):
    cdir = cache(dataset, "--dtype", "fp16")
    other = ingest_libero(tmp_path / "other", [5, 3], seed=7, name="b_demo")
    shutil.copytree(cdir, other / "caches" / cdir.name)
    from pipeline.schema import FormatError

    with pytest.raises(FormatError, match="another dataset"):
        TokenCache(ShardedDataset(str(other)), cdir.name)


def test_quantisation_and_pooling_math():
    x = torch.randn(3, 5, 64) * torch.linspace(0.1, 10, 5)[None, :, None]
    q, s = quantize(x, "int8")
    assert q.dtype == np.int8 and s.shape == (3, 5)
    np.testing.assert_allclose(np.abs(q).max(-1), 127)  # each token uses the full range
    y = dequantize(q, s, "int8").float()
    assert torch.all((y - x).abs() <= torch.from_numpy(s)[..., None] * 0.5 * 1.01 + x.abs() * 2**-8)
    f = fidelity(x, "int8")
    assert f["relative_rms_error"] < 0.01 and f["mean_cosine"] > 0.9999
    grid = torch.arange(2 * 16 * 3, dtype=torch.float32).reshape(2, 16, 3)  # 4x4 grid
    pooled, h, w = pool_patches(grid, 4, 4, 2)
    assert (h, w) == (2, 2) and pooled.shape == (2, 4, 3)
    expected = grid.reshape(2, 4, 4, 3)[:, :2, :2].mean((1, 2))
    torch.testing.assert_close(pooled[:, 0], expected)


def test_dry_run_arithmetic(dataset):
    ds = ShardedDataset(str(dataset))
    args = CacheOptions(
        str(dataset), target_view="wrist", resolution=256, pool=1, frame_stride=1, dtype="fp16"
    )
    p = projected_size(ds, args)
    assert p["patch_tokens"] == 256 and p["bytes_per_frame"] == (256 + 17) * 2048 * 2  # ~1 MiB per frame
    args = dataclasses.replace(args, dtype="int8", frame_stride=3, pool=2)
    p = projected_size(ds, args)
    assert p["frames"] == 2 + 1 and p["bytes_per_frame"] == (64 + 17) * (
        2048 + 4
    )  # + a float32 scale per token


@pytest.mark.parametrize(
    "h,w,resolution,pool", [(180, 320, 512, 1), (180, 320, 512, 2), (128, 128, 64, 1), (180, 320, 96, 3)]
)
def test_projection_is_what_the_encoder_and_pooling_produce(h, w, resolution, pool):
    """frame_layout (used by `cache-vggt --dry-run` and `ingest droid --dry-run`) against the real pipeline:
    preprocess an HxW frame, run the embedded encoder, pool the patch tokens."""
    from model.vggt_omega.preprocess import preprocess_views
    from pipeline.cache import frame_layout, load_encoder
    from pipeline.cache_format import pool_patches

    enc = load_encoder(CacheOptions("unused", encoder="embedded"), torch.device("cpu"), None)
    img = (np.arange(h * w * 3) % 251).astype(np.uint8).reshape(h, w, 3)
    x = preprocess_views([img], resolution)[None]  # [1, 1, 3, H', W']
    patch, reg = enc.encode(x, enc.depth - 1)  # [1, P, D], [1, 17, D]
    grid_h, grid_w = x.shape[-2] // 16, x.shape[-1] // 16
    pooled, _, _ = pool_patches(patch, grid_h, grid_w, pool)
    layout = frame_layout(h, w, resolution, pool)
    assert layout["input_shape"] == list(x.shape[-2:])
    assert (
        layout["patch_tokens"] == pooled.shape[1]
        and layout["tokens_per_frame"] == pooled.shape[1] + reg.shape[1]
    )
    if (h, w, resolution, pool) == (180, 320, 512, 1):
        assert (grid_h, grid_w) == (24, 43)  # the balanced resize of a DROID frame at the 1B model's budget
