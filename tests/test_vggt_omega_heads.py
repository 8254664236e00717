"""VGGT-Omega camera and dense heads: parity with the official outputs (heads fixture A), composed and on the
stored aggregator layers, intermediates, pose encoding <-> cameras, depth unprojection, strict loading of
the head keys, the full-size key list and the parity CLI on a heads fixture."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO
from safetensors.torch import load_file, save_file

from model.vggt_omega import (
    CameraHeadConfig,
    VGGTOmegaConfig,
    VGGTOmegaWithHeads,
    camera_to_pose_encoding,
    depth_to_camera_points,
    depth_to_world_points,
    load_model_state,
    load_vggt_omega,
    pose_encoding_to_camera,
)
from model.vggt_omega.geometry import quaternion_to_rotation, rotation_to_quaternion
from model.vggt_omega.parity import HEADS_TOLERANCES, load_heads_fixture
from model.vggt_omega.parity import main as parity_main

ARTIFACTS = REPO / "tests" / "artifacts"  # copied from the shared fixtures (official reduced-size outputs)
FIXTURE = ARTIFACTS / "vggt_omega_heads_parity_a"
KEYS_JSON = ARTIFACTS / "vggt_omega_1b_512_keys.json"
POSE_ATOL, DEPTH_RTOL = 5e-6, 3e-5  # the fixture README's suggested tolerances
CAMERA_INTER_ATOL, DENSE_INTER_ATOL = 1e-5, 3e-5


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.fail(f"test artifact {path} is absent")  # never a skip: parity must run in every clone
    return path


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """The fixture model is tiny: one thread avoids oversubscribing shared CPU cores (results are identical
    for 1 and 2 threads, fixture README)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def heads_a():
    """(model, images, outputs, intermediates, config dict) of heads fixture A."""
    root = _require(FIXTURE)
    model, images, outputs, intermediates = load_heads_fixture(root)
    return model, images, outputs, intermediates, json.loads((root / "config.json").read_text())


def _max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return (a.double() - b.double()).abs().max().item()


def _max_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return ((a.double() - b.double()).abs() / b.double().abs()).max().item()


def _stored_layers(inter: dict[str, torch.Tensor]) -> list[torch.Tensor | None]:
    return [inter[f"aggregator.layer_{i}"] for i in range(4)]


def test_composed_model_matches_fixture(heads_a):
    model, images, outputs, _, _ = heads_a
    with torch.autocast("cpu", enabled=False), torch.no_grad():
        produced = model(images)
    assert _max_abs(produced["pose_enc"], outputs["pose_enc"]) < POSE_ATOL
    assert _max_rel(produced["depth"], outputs["depth"]) < DEPTH_RTOL
    assert _max_rel(produced["depth_conf"], outputs["depth_conf"]) < DEPTH_RTOL
    assert _max_abs(produced["camera_and_register_tokens"], outputs["camera_and_register_tokens"]) < 2e-5
    extrinsics, intrinsics = pose_encoding_to_camera(produced["pose_enc"], (64, 96))
    assert _max_abs(extrinsics, outputs["derived.extrinsics"]) < 1e-5
    assert (
        (intrinsics - outputs["derived.intrinsics"])
        .abs()
        .le(5e-5 * outputs["derived.intrinsics"].abs())
        .all()
    )
    points = depth_to_world_points(produced["depth"], extrinsics, intrinsics)
    ref = outputs["derived.world_points_from_depth"]
    assert ((points - ref).norm(dim=-1) / ref.norm(dim=-1)).max().item() < 5e-5


def test_heads_stay_float32_under_autocast(heads_a):
    """The caller's bf16 autocast reaches the aggregator only; the heads run in float32."""
    model, images, outputs, _, _ = heads_a
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        produced = model(images)
    assert all(produced[k].dtype == torch.float32 for k in ("pose_enc", "depth", "depth_conf"))
    assert 1e-5 < _max_abs(produced["pose_enc"], outputs["pose_enc"]) < 0.2  # the aggregator ran in bf16


def test_heads_alone_on_stored_layers(heads_a):
    model, _, outputs, inter, _ = heads_a
    layers = _stored_layers(inter)
    with torch.no_grad():
        pose_enc = model.camera_head(layers, 17)
        depth, depth_conf = model.dense_head(layers, (64, 96), 17)
    assert _max_abs(pose_enc, outputs["pose_enc"]) < POSE_ATOL
    assert _max_rel(depth, outputs["depth"]) < DEPTH_RTOL and depth.shape == (1, 2, 64, 96, 1)
    assert _max_rel(depth_conf, outputs["depth_conf"]) < DEPTH_RTOL and depth_conf.shape == (1, 2, 64, 96)
    assert (outputs["pose_enc"][..., 7:] == 0.01).any()  # the fixture exercises the FoV ReLU
    with pytest.raises(ValueError, match="aggregator layer 2 is missing"):
        model.dense_head([layers[0], layers[1], None, layers[3]], (64, 96), 17)
    with pytest.raises(ValueError, match="last aggregator layer is None"):
        model.camera_head([*layers[:3], None], 17)


def test_head_intermediates_match_fixture(heads_a):
    """Forward hooks on our modules (named as the official ones) against the recorded intermediates."""
    model, _, _, inter, _ = heads_a
    camera, dense = model.camera_head, model.dense_head
    recorded: dict[str, torch.Tensor] = {}

    def out(name):
        return lambda _m, _i, o: recorded.__setitem__(name, o)

    hooks = [camera.token_norm.register_forward_hook(out("camera_head.token_norm_out"))]
    hooks += [b.register_forward_hook(out(f"camera_head.trunk_{j}_out")) for j, b in enumerate(camera.trunk)]
    hooks.append(camera.trunk_norm.register_forward_hook(out("camera_head.trunk_norm_out")))
    hooks.append(camera.camera_branch.register_forward_hook(out("camera_head.camera_branch_out")))
    for k in range(4):
        hooks.append(dense.projects[k].register_forward_hook(out(f"dense_head.project_{k}_out")))
        hooks.append(
            dense.resize_layers[k].register_forward_hook(
                lambda _m, i, o, k=k: recorded.update(
                    {f"dense_head.resize_{k}_in": i[0], f"dense_head.resize_{k}_out": o}
                )
            )
        )
    for n in range(1, 5):
        hooks.append(
            getattr(dense.scratch, f"layer{n}_rn").register_forward_hook(out(f"dense_head.layer{n}_rn_out"))
        )
        hooks.append(
            getattr(dense.scratch, f"refinenet{n}").register_forward_hook(out(f"dense_head.refinenet{n}_out"))
        )
    hooks.append(dense.proj.register_forward_hook(out("dense_head.proj_out")))
    try:
        with torch.no_grad():
            model.camera_head(_stored_layers(inter), 17)
            model.dense_head(_stored_layers(inter), (64, 96), 17)
    finally:
        for hook in hooks:
            hook.remove()
    expected = sorted(k for k in inter if not k.startswith("aggregator."))
    assert sorted(recorded) == expected
    for name in expected:
        tol = CAMERA_INTER_ATOL if name.startswith("camera_head.") else DENSE_INTER_ATOL
        assert _max_abs(recorded[name], inter[name]) < tol, name


def test_dense_head_frame_chunks_are_independent(heads_a):
    model, _, outputs, inter, _ = heads_a
    chunked = VGGTOmegaWithHeads(
        VGGTOmegaConfig(
            model.config.aggregator,
            model.config.camera_head,
            dataclasses.replace(model.config.dense_head, frames_chunk_size=1),
        )
    )
    chunked.load_state_dict(model.state_dict())
    with torch.no_grad():
        depth, conf = chunked.dense_head(_stored_layers(inter), (64, 96), 17)
    assert (
        _max_rel(depth, outputs["depth"]) < DEPTH_RTOL and _max_rel(conf, outputs["depth_conf"]) < DEPTH_RTOL
    )


def test_decoding_the_fixture_pose_encoding():
    """Decoding the stored pose_enc and unprojecting the stored depth reproduce the stored derived outputs."""
    outputs = load_file(str(_require(FIXTURE / "outputs.safetensors")))
    extrinsics, intrinsics = pose_encoding_to_camera(outputs["pose_enc"], (64, 96))
    assert _max_abs(extrinsics, outputs["derived.extrinsics"]) < 1e-6
    assert (
        _max_abs(intrinsics, outputs["derived.intrinsics"]) < 1e-3 * outputs["derived.intrinsics"].abs().max()
    )
    assert intrinsics[0, 0, 0, 2] == 48.0 and intrinsics[0, 0, 1, 2] == 32.0 and intrinsics[0, 0, 2, 2] == 1.0
    points = depth_to_world_points(outputs["depth"], extrinsics, intrinsics)
    ref = outputs["derived.world_points_from_depth"]
    assert ((points - ref).norm(dim=-1) / ref.norm(dim=-1)).max().item() < 1e-6


def _random_unit_quaternions(n: int, generator: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[:, 3:] < 0, -q, q)  # w >= 0: the encoding's standard form


def test_pose_encoding_round_trip():
    generator = torch.Generator().manual_seed(0)
    n = 64
    quaternions = _random_unit_quaternions(n, generator)
    half = math.sqrt(0.5)
    quaternions[:3] = torch.tensor(  # identity, 180 degrees about x (w = 0), 90 degrees about y
        [[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], [0.0, half, 0.0, half]], dtype=torch.float64
    )
    translation = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    fov = 0.2 + 2.5 * torch.rand(n, 2, generator=generator, dtype=torch.float64)
    encoding = torch.cat([translation, quaternions, fov], dim=-1).view(4, 16, 9)  # [B, S, 9]
    extrinsics, intrinsics = pose_encoding_to_camera(encoding, (120, 200))
    rotation = extrinsics[..., :3]
    eye = torch.eye(3, dtype=torch.float64)
    assert (rotation @ rotation.transpose(-1, -2) - eye).abs().max() < 1e-12
    assert (torch.linalg.det(rotation) - 1).abs().max() < 1e-12
    assert torch.equal(rotation[0, 0], eye) and torch.allclose(
        rotation[0, 2] @ torch.tensor([0.0, 0, 1]).double(), torch.tensor([1.0, 0, 0]).double()
    )
    back = camera_to_pose_encoding(extrinsics, intrinsics, (120, 200))
    assert (back - encoding).abs().max() < 1e-10
    # camera -> encoding -> camera for any rotation; an unnormalised quaternion decodes like its unit version
    again_e, again_k = pose_encoding_to_camera(back, (120, 200))
    assert (again_e - extrinsics).abs().max() < 1e-12 and (again_k - intrinsics).abs().max() < 1e-9
    assert (
        quaternion_to_rotation(3.0 * quaternions) - quaternion_to_rotation(quaternions)
    ).abs().max() < 1e-12
    assert (rotation_to_quaternion(quaternion_to_rotation(-quaternions)) - quaternions).abs().max() < 1e-12
    # a 90-degree FoV puts the focal length at half the image side
    _, k90 = pose_encoding_to_camera(
        torch.tensor([0, 0, 0, 0, 0, 0, 1, math.pi / 2, math.pi / 2.0]), (120, 200)
    )
    assert torch.allclose(k90, torch.tensor([[100.0, 0, 100], [0, 60, 60], [0, 0, 1]]))


def test_unprojecting_a_plane_gives_points_on_the_plane():
    height, width = 48, 64
    normal, offset = torch.tensor([0.2, -0.3, 1.0], dtype=torch.float64), 5.0  # plane n . p = offset (world)
    normal = normal / normal.norm()
    angle = 0.4
    rotation = torch.tensor(  # camera-from-world: rotation about y
        [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]],
        dtype=torch.float64,
    )
    translation = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    extrinsics = torch.cat([rotation, translation[:, None]], dim=-1)[None]  # [1, 3, 4]
    intrinsics = torch.tensor([[70.0, 0, 32], [0, 65, 24], [0, 0, 1]], dtype=torch.float64)[None]  # [1, 3, 3]
    # camera frame: p_w = R^T (p_c - T), so the plane is (R n) . p_c = offset + (R n) . T
    normal_cam = rotation @ normal
    offset_cam = offset + normal_cam @ translation
    ys, xs = torch.meshgrid(torch.arange(height).double(), torch.arange(width).double(), indexing="ij")
    rays = torch.stack([(xs - 32) / 70, (ys - 24) / 65, torch.ones_like(xs)], dim=-1)  # [H, W, 3], z = 1
    depth = (offset_cam / (rays @ normal_cam))[None, :, :, None]  # [1, H, W, 1]
    assert (depth > 0).all()
    points = depth_to_world_points(depth, extrinsics, intrinsics)  # [1, H, W, 3]
    assert points.shape == (1, height, width, 3) and points.dtype == torch.float64
    assert ((points @ normal) - offset).abs().max() < 1e-9
    camera = depth_to_camera_points(depth, intrinsics)
    assert torch.allclose(
        camera[0, 24, 32], torch.tensor([0.0, 0.0, depth[0, 24, 32, 0]], dtype=torch.float64)
    )
    # the points project back onto their own pixels
    cam_again = points @ rotation.T + translation  # [1, H, W, 3]
    pixels = (
        cam_again[..., :2] / cam_again[..., 2:] * torch.tensor([70.0, 65]).double()
        + torch.tensor([32.0, 24]).double()
    )
    assert torch.allclose(pixels[0], torch.stack([xs, ys], dim=-1), atol=1e-9)
    # float32 input keeps its dtype (computed in float64 inside)
    assert depth_to_world_points(depth.float(), extrinsics.float(), intrinsics.float()).dtype == torch.float32
    with pytest.raises(ValueError, match=r"\[\.\.\., H, W, 1\]"):
        depth_to_world_points(depth[..., 0], extrinsics, intrinsics)


def test_full_size_keys_match_official_checkpoint():
    entries = json.loads(_require(KEYS_JSON).read_text())
    config = VGGTOmegaConfig.full()
    assert config.camera_head.trunk_depth == 4 and config.dense_head.intermediate_layer_idx == (4, 11, 17, 23)
    with torch.device("meta"):
        model = VGGTOmegaWithHeads(config)
    ours = {k: (list(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in model.state_dict().items()}
    official = {k: (shape, dtype) for k, shape, dtype in entries}
    assert sorted(set(official) - set(ours)) == [] and sorted(set(ours) - set(official)) == []
    assert [k for k in official if ours[k] != official[k]] == []
    for prefix in ("camera_head.", "dense_head."):
        count = sum(
            int(np.prod(s)) for k, s, _ in entries if k.startswith(prefix) and not k.endswith("bias_mask")
        )
        assert count == sum(v.numel() for k, v in model.named_parameters() if k.startswith(prefix)), prefix


def test_fixture_config_builds_the_reduced_heads(heads_a):
    config_dict = heads_a[4]
    config = VGGTOmegaConfig.from_fixture_config(config_dict)
    assert config.camera_head == CameraHeadConfig(dim_in=128, trunk_depth=2, num_heads=16)
    assert config.dense_head.features == 8 and config.dense_head.out_channels == (8, 16, 32, 32)
    assert config.dense_head.intermediate_layer_idx == (0, 1, 2, 3) and config.head_layers == (0, 1, 2, 3)
    dense = config_dict["dense_head"]
    fusion = dense["feature_fusion_block"]
    corner = {**fusion, "interpolate": {**fusion["interpolate"], "align_corners": False}}
    with pytest.raises(ValueError, match="align_corners=False"):
        VGGTOmegaConfig.from_fixture_config(
            {**config_dict, "dense_head": {**dense, "feature_fusion_block": corner}}
        )
    wide = {**config_dict["camera_head"], "dim_in": 256}
    with pytest.raises(ValueError, match="2 \\* aggregator.embed_dim = 128"):
        VGGTOmegaConfig.from_fixture_config({**config_dict, "camera_head": wide})


def test_missing_head_keys_are_named(tmp_path, heads_a):
    model, _, _, _, config_dict = heads_a
    config = VGGTOmegaConfig.from_fixture_config(config_dict)
    state = load_file(str(FIXTURE / "weights.safetensors"))
    aggregator_only = {k: v for k, v in state.items() if k.startswith("aggregator.")}
    save_file(aggregator_only, str(tmp_path / "aggregator_only.safetensors"))
    with pytest.raises(ValueError) as error:
        load_vggt_omega(tmp_path / "aggregator_only.safetensors", config)
    message = str(error.value)
    assert "aggregator_only.safetensors" in message
    assert "missing `camera_head.*` keys (none of them is in the checkpoint)" in message
    assert "missing `dense_head.*` keys (none of them is in the checkpoint)" in message
    assert "camera_head.camera_branch.0.weight" in message and "dense_head.norm.weight" in message
    one_gone = {k: v for k, v in state.items() if k != "dense_head.proj_conf.bias"}
    with pytest.raises(ValueError, match=r"1 missing `dense_head\.\*` keys: dense_head\.proj_conf\.bias$"):
        load_model_state(VGGTOmegaWithHeads(config), one_gone)
    with pytest.raises(ValueError, match=r"unexpected: track_head\.w"):
        load_model_state(VGGTOmegaWithHeads(config), {**state, "track_head.w": torch.zeros(1)})
    fresh = load_model_state(VGGTOmegaWithHeads(config), {**state, "alignment_head.x": torch.zeros(1)})
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in fresh.state_dict().items())


def test_parity_cli_on_heads_fixture(tmp_path, capsys):
    root = _require(FIXTURE)
    assert parity_main([str(root)]) == 0  # `python -m` itself is run by test_vggt_omega.py
    printed = capsys.readouterr().out
    for name in HEADS_TOLERANCES:
        assert f"{name}: max abs error" in printed, name
    assert "depth: max abs error" in printed and "max rel error" in printed
    assert "aggregator.layer_3: max abs error" in printed and "parity: passed" in printed

    corrupted = tmp_path / "corrupted"
    shutil.copytree(root, corrupted, copy_function=shutil.copyfile)
    corrupted.chmod(0o755)  # in case the artifacts are read-only
    weights = load_file(str(root / "weights.safetensors"))
    weights["dense_head.proj.bias"] += 1e-3  # log-depth moves by 1e-3: only depth and world points fail
    save_file(weights, str(corrupted / "weights.safetensors"))
    assert parity_main([str(corrupted)]) == 1
    printed = capsys.readouterr().out
    fails = {line.split(":")[0] for line in printed.splitlines() if "(FAIL" in line}
    assert fails == {"depth", "derived.world_points_from_depth"}, printed

    del weights["camera_head.trunk.1.ls2.gamma"]
    save_file(weights, str(corrupted / "weights.safetensors"))
    assert parity_main([str(corrupted)]) == 2
    assert "camera_head.trunk.1.ls2.gamma" in capsys.readouterr().err

    shutil.copyfile(root / "weights.safetensors", corrupted / "weights.safetensors")
    outputs = load_file(str(root / "outputs.safetensors"))
    outputs["depth"] = outputs["depth"][..., :48, :].contiguous()  # a fixture of another image size
    save_file(outputs, str(corrupted / "outputs.safetensors"))
    assert parity_main([str(corrupted)]) == 2
    assert "depth: model shape (1, 2, 64, 96, 1) vs fixture (1, 2, 64, 48, 1)" in capsys.readouterr().err
