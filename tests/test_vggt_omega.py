"""VGGT-Omega aggregator: parity with the official outputs (fixture A), strict checkpoint loading, the
full-size key list, balanced preprocessing and the bf16 autocast path."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO
from safetensors.torch import load_file, save_file

from model.vggt_omega import (
    IGNORED_PREFIXES,
    Aggregator,
    AggregatorConfig,
    encode_timesteps,
    load_aggregator,
    preprocess_image,
    preprocess_views,
    preprocessed_shape,
)
from model.vggt_omega.parity import load_fixture
from model.vggt_omega.parity import main as parity_main

ARTIFACTS = REPO / "tests" / "artifacts"  # copied from the shared fixtures (official reduced-size outputs)
FIXTURE = ARTIFACTS / "vggt_omega_parity_a"
KEYS_JSON = ARTIFACTS / "vggt_omega_1b_512_keys.json"
ATOL = 2e-5  # fixture README: a faithful fp32 re-implementation matches within ~1e-5


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.fail(f"test artifact {path} is absent")  # never a skip: parity must run in every clone
    return path


@pytest.fixture(scope="module")
def fixture_a():
    """(model, images, outputs, intermediates, config dict) of parity fixture A."""
    root = _require(FIXTURE)
    model, images, outputs = load_fixture(root)
    intermediates = load_file(str(root / "intermediates.safetensors"))
    return model, images, outputs, intermediates, json.loads((root / "config.json").read_text())


def _max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return (a.float() - b.float()).abs().max().item()


def test_parity_returned_layers(fixture_a):
    model, images, outputs, _, _ = fixture_a
    with torch.autocast("cpu", enabled=False), torch.no_grad():
        produced = model(images)
    assert [i for i, t in enumerate(produced) if t is not None] == [0, 1, 3]  # layer 2 is not cached
    for index in (0, 1, 3):
        assert _max_err(produced[index], outputs[f"layer_{index}"]) < ATOL, index


def test_parity_intermediates_and_any_layer(fixture_a):
    model, images, _, inter, _ = fixture_a
    with torch.no_grad():
        normalized = model.normalize(images)  # [3, 3, 64, 96]
        assert _max_err(normalized, inter["images_normalized"]) < 1e-6
        feats = model.patch_embed.forward_features(normalized)
        assert _max_err(feats["x_prenorm"], inter["backbone.x_prenorm"]) < ATOL
        assert _max_err(feats["x_norm_patchtokens"], inter["backbone.x_norm_patchtokens"]) < ATOL
        sin, cos = model.rope_embed(4, 6)
        assert _max_err(sin, inter["rope.sin"]) < 1e-6 and _max_err(cos, inter["rope.cos"]) < 1e-6
        tokens_in = torch.cat([model.special_tokens(1, 3), feats["x_norm_patchtokens"]], dim=1).view(
            1, 3, 41, 64
        )
        assert _max_err(tokens_in, inter["tokens_in"]) < ATOL
        every = model(images, layers=range(4))  # the switch: any layer, including the uncached 2
        for index in range(4):
            assert _max_err(every[index][..., :64], inter[f"block_{index}.frame_out"]) < ATOL, index
            assert _max_err(every[index][..., 64:], inter[f"block_{index}.inter_out"]) < ATOL, index
        only_one = model(images, layers=[1])
        assert [i for i, t in enumerate(only_one) if t is not None] == [1]
        assert _max_err(only_one[1], every[1]) == 0.0
    with pytest.raises(ValueError, match=r"\[4\]"):
        model(images, layers=[4])


def test_batched_timesteps_are_independent(fixture_a):
    model, images, outputs, _, _ = fixture_a
    other = images.flip(-1)  # a different timestep
    batch = torch.cat([images, other, images], dim=0)  # [3, S, 3, H, W]
    patches, registers = encode_timesteps(model, batch, layer=3, target_view=2)
    ref = outputs["layer_3"][0, 2]  # [41, 128]
    assert patches.shape == (3, 24, 128) and registers.shape == (3, 17, 128)
    for row in (0, 2):
        assert _max_err(patches[row], ref[17:]) < ATOL and _max_err(registers[row], ref[:17]) < ATOL
    assert _max_err(patches[1], ref[17:]) > 1e-2
    with pytest.raises(ValueError, match="target_view=3"):
        encode_timesteps(model, images, layer=3, target_view=3)


def test_each_target_view_keeps_its_own_slot(fixture_a):
    """Patches AND the 17 camera/register tokens come from the target view's slot of the official layer
    output, for every view (a target that is not the last one catches tokens taken from the last view)."""
    model, images, outputs, _, _ = fixture_a
    num_views = images.shape[1]
    ref = outputs["layer_3"][0]  # [S, 41, 128]: 17 camera/register tokens + 24 patches per view
    assert num_views == 3 and _max_err(ref[0, :17], ref[-1, :17]) > 1e-2  # the views' tokens differ
    for view in range(num_views):
        patches, registers = encode_timesteps(model, images, layer=3, target_view=view)
        assert _max_err(patches[0], ref[view, 17:]) < ATOL, view
        assert _max_err(registers[0], ref[view, :17]) < ATOL, view


def test_bf16_autocast_close_to_fp32(fixture_a):
    model, images, _, _, _ = fixture_a
    p32, r32 = encode_timesteps(model, images, layer=3, target_view=0)
    p16, r16 = encode_timesteps(model, images, layer=3, target_view=0, autocast_dtype=torch.bfloat16)
    for low, full in ((p16, p32), (r16, r32)):
        diff = (low.float() - full).abs()
        assert diff.max().item() > 1e-4  # autocast really ran in bf16
        assert diff.max().item() < 0.25 and (diff.norm() / full.norm()).item() < 0.02


def test_parity_cli_exit_codes(tmp_path, capsys):
    root = _require(FIXTURE)
    run = subprocess.run(
        [sys.executable, "-m", "model.vggt_omega.parity", str(root)],
        check=False,
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert all(f"layer_{i}: max abs error" in run.stdout for i in (0, 1, 3)) and "layer_2" not in run.stdout

    corrupted = tmp_path / "corrupted"
    shutil.copytree(root, corrupted, copy_function=shutil.copyfile)
    corrupted.chmod(0o755)  # the shared fixture is read-only
    weights = load_file(str(root / "weights.safetensors"))
    weights["aggregator.inter_frame_blocks.3.ls2.gamma"] += 1e-2  # only the last layer moves
    save_file(weights, str(corrupted / "weights.safetensors"))
    assert parity_main([str(corrupted)]) == 1
    printed = capsys.readouterr().out
    assert "layer_0: max abs error" in printed and "layer_3" in printed and "FAIL" in printed
    assert parity_main([str(corrupted), "--tol", "1.0"]) == 0  # the tolerance option is honoured

    del weights["aggregator.frame_blocks.0.attn.q_norm.weight"]
    save_file(weights, str(corrupted / "weights.safetensors"))
    assert parity_main([str(corrupted)]) == 2
    assert "frame_blocks.0.attn.q_norm.weight" in capsys.readouterr().err


def test_full_model_keys_match_official_checkpoint():
    entries = json.loads(_require(KEYS_JSON).read_text())
    with torch.device("meta"):
        model = Aggregator(AggregatorConfig.full())
    ours = {
        f"aggregator.{k}": (list(v.shape), str(v.dtype).removeprefix("torch."))
        for k, v in model.state_dict().items()
    }
    official = {k: (shape, dtype) for k, shape, dtype in entries if k.startswith("aggregator.")}
    assert sorted(set(official) - set(ours)) == [] and sorted(set(ours) - set(official)) == []
    assert [k for k in official if ours[k] != official[k]] == []
    heads = [k for k, _, _ in entries if not k.startswith("aggregator.")]
    assert heads and [k for k in heads if not k.startswith(IGNORED_PREFIXES)] == []
    assert sum(v.numel() for v in model.parameters()) == sum(
        int(np.prod(s))
        for k, s, _ in entries
        if k.startswith("aggregator.") and not k.endswith(("periods", "bias_mask"))
    )


def test_load_aggregator_strictness(tmp_path, fixture_a):
    _, images, outputs, _, config_dict = fixture_a
    config = AggregatorConfig.from_fixture_config(config_dict)
    state = load_file(str(FIXTURE / "weights.safetensors"))
    good = {**state, "camera_head.trunk.0.ls1.gamma": torch.ones(4), "dense_head.norm.bias": torch.zeros(4)}
    torch.save(good, tmp_path / "good.pt")
    model = load_aggregator(tmp_path / "good.pt", config)
    with torch.no_grad():
        assert _max_err(model(images)[3], outputs["layer_3"]) < ATOL

    torch.save({**good, "track_head.w": torch.zeros(1)}, tmp_path / "unknown.pt")
    with pytest.raises(ValueError, match="track_head.w"):
        load_aggregator(tmp_path / "unknown.pt", config)
    bad_shape = {**state, "aggregator.camera_token": torch.zeros(1, 2, 1, 32)}
    save_file(bad_shape, str(tmp_path / "shape.safetensors"))
    with pytest.raises(ValueError, match=r"camera_token: checkpoint \(1, 2, 1, 32\)"):
        load_aggregator(tmp_path / "shape.safetensors", config)
    with pytest.raises(ValueError, match="missing"):
        load_aggregator(
            tmp_path / "good.pt",
            AggregatorConfig.from_fixture_config(
                {
                    **config_dict,
                    "aggregator": {**config_dict["aggregator"], "depth": 5, "cached_layer_indices": [4]},
                }
            ),
        )

    class Payload:
        def __reduce__(self):
            return (print, ("this pickle runs code",))

    torch.save({"aggregator.camera_token": Payload()}, tmp_path / "code.pt")
    with pytest.raises(ValueError, match="refusing to unpickle"):
        load_aggregator(tmp_path / "code.pt", config)


def test_fixture_config_rejects_unsupported_values(fixture_a):
    config_dict = fixture_a[4]
    config = AggregatorConfig.from_fixture_config(config_dict)
    assert config.register_attention_block_indices == (1,) and config.cached_layer_indices == (0, 1, 3)
    assert config.backbone.depth == 2 and config.backbone.num_heads == 4 and config.patch_token_start == 17
    swiglu = {**config_dict, "backbone": {**config_dict["backbone"], "ffn_layer": "swiglu"}}
    with pytest.raises(ValueError, match="backbone.ffn_layer='swiglu'"):
        AggregatorConfig.from_fixture_config(swiglu)


@pytest.mark.parametrize(
    ("height", "width", "resolution", "expected"),
    [
        (512, 512, 512, (512, 512)),  # square: 32 x 32 patches
        (128, 128, 256, (256, 256)),  # upscaled square: 16 x 16
        (180, 320, 512, (384, 688)),  # DROID: w = round(sqrt(1024 / 0.5625)) = 43, h = round(24.0) = 24
        (480, 640, 256, (224, 288)),  # w = round(18.48) = 18, h = round(13.86) = 14
        (720, 1280, 256, (192, 336)),  # w = round(21.33) = 21, h = round(12.0) = 12
        (100, 400, 512, (368, 720)),  # aspect 0.25 cropped to 100 x 200: w = round(45.25), h = round(22.63)
        (400, 100, 512, (720, 368)),  # aspect 4 cropped to 200 x 100: w = round(22.63), h = round(45.25)
    ],
)
def test_balanced_resize_hand_computed(height, width, resolution, expected):
    assert preprocessed_shape(height, width, image_resolution=resolution, patch_size=16) == expected


def test_balanced_resize_invariants():
    for height in range(40, 1400, 97):
        for width in range(40, 1400, 89):
            for resolution in (256, 512):
                out_h, out_w = preprocessed_shape(height, width, resolution, 16)
                assert out_h % 16 == 0 and out_w % 16 == 0
                budget, h_p, w_p = (resolution // 16) ** 2, out_h // 16, out_w // 16
                assert abs(h_p * w_p - budget) <= 0.5 * (h_p + w_p) + 0.25  # only rounding away from N
                # the aspect crop keeps h/w in [0.5, 2]; rounding moves each side by at most half a patch
                assert (h_p - 0.5) / (w_p + 0.5) <= 2.0 and (h_p + 0.5) / (w_p - 0.5) >= 0.5


def test_preprocess_crops_centre_and_pads_white():
    image = np.zeros((100, 400, 3), dtype=np.uint8)
    image[:, :100, 0] = 255  # red left quarter: cropped away
    image[:, 100:300, 1] = 255  # green centre half: kept
    image[:, 300:, 2] = 255  # blue right quarter: cropped away
    out = preprocess_image(image, image_resolution=512)
    assert out.shape == (3, 368, 720) and out.dtype == torch.float32
    assert torch.allclose(out[1], torch.ones(368, 720), atol=1e-6) and out[[0, 2]].abs().max() < 1e-6
    square = np.full((64, 64, 3), 0, dtype=np.uint8)
    views = preprocess_views([image, square], image_resolution=512)  # (368, 720) and (512, 512)
    assert views.shape == (2, 3, 512, 720)
    assert torch.all(views[0, :, :72] == 1.0) and torch.all(views[1, :, :, :104] == 1.0)  # white padding
    assert views[1, :, :, 104:616].abs().max() < 1e-6  # the black square itself
