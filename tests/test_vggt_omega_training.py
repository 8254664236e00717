"""What encoder pretraining rests on in model/vggt_omega: VGGT's losses against values computed by hand from
their equations, the ground-truth normalisation and the camera-to-world -> relative world-to-camera conversion
on known poses, the camera errors of the probe, the input-frame intrinsics, and the export in the official key
layout that records its own size (read back by the strict loaders)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from model.vggt_omega.geometry import camera_errors, quaternion_to_rotation, relative_extrinsics
from model.vggt_omega.losses import (
    GeometryLossConfig,
    SceneTargets,
    camera_loss,
    depth_loss,
    geometry_loss,
    multi_scale_gradient_loss,
    normalize_scene,
    quantile_filter,
)

ARTIFACTS = Path(__file__).parent / "artifacts"


def rotation_y(degrees: float) -> torch.Tensor:
    a = math.radians(degrees)
    return torch.tensor(
        [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64
    )


def pose(rotation: torch.Tensor, translation) -> torch.Tensor:
    out = torch.eye(4, dtype=torch.float64)
    out[:3, :3], out[:3, 3] = rotation, torch.tensor(translation, dtype=torch.float64)
    return out


def test_camera_loss_is_the_mean_l1_of_each_component():
    pred = torch.tensor([[1.0, 2, 3, 0, 0, 0, 1, 0.5, 0.6], [150.0, 0, 0, 0, 0, 0, 1, 0.4, 0.4]])
    target = torch.tensor([[0.0, 0, 0, 0, 0, 0.1, 1, 0.4, 0.4], [0.0, 0, 0, 0, 0, 0, 1, 0.4, 0.4]])
    got = camera_loss(pred, target)
    # T: (1 + 2 + 3 + min(150, 100) + 0 + 0) / 6; R: 0.1 / 8; FoV: (0.1 + 0.2 + 0 + 0) / 4
    assert got["loss_T"].item() == pytest.approx(106 / 6)
    assert got["loss_R"].item() == pytest.approx(0.1 / 8)
    assert got["loss_FL"].item() == pytest.approx(0.3 / 4)


def _half_wrong(height: int = 10, width: int = 10) -> tuple[torch.Tensor, ...]:
    """Depth 2 on the left half (x < 5) and 1 on the right against a truth of 1; confidence 2."""
    target = torch.ones(1, 1, height, width)
    depth = target.clone()
    depth[..., :5] = 2.0
    return depth, torch.full_like(depth, 2.0), target, torch.ones_like(depth, dtype=torch.bool)


def test_depth_loss_by_hand():
    depth, conf, target, valid = _half_wrong()
    got = depth_loss(depth, conf, target, valid, GeometryLossConfig())
    assert got["loss_reg"].item() == pytest.approx(0.5)  # |error| 1 on 50 of 100 pixels
    assert got["loss_conf"].item() == pytest.approx(0.5 * 1 * 2 - 0.2 * math.log(2))  # mean(|e| C - a log C)
    # the error map steps once per row: 10 rows / 100 pixels at stride 1, 5 / 25 at 2, 3 / 9 at 4, 2 / 4 at 8
    assert got["loss_grad"].item() == pytest.approx((10 / 100 + 5 / 25 + 3 / 9 + 2 / 4) / 4)
    # an invalid column at the step hides it from the gradient term; 90 valid pixels are too few for any loss
    valid[..., 4] = False
    assert multi_scale_gradient_loss(depth[0], target[0], valid[0], 1).item() == 0.0
    none = depth_loss(depth, conf, target, valid, GeometryLossConfig())
    assert all(v.item() == 0.0 for v in none.values())
    # the objective: w_depth (conf + reg + grad) + w_camera (w_T T + w_R R + w_FL FL)
    depth, conf, target, valid = _half_wrong()
    pose_pred = torch.tensor([[[1.0, 0, 0, 0, 0, 0, 1, 0.5, 0.5]]])
    pose_true = torch.tensor([[[0.0, 0, 0, 0, 0, 0, 1, 0.3, 0.5]]])
    targets = SceneTargets(pose_encoding=pose_true, depth=target, valid=valid, scale=torch.ones(1))
    total, terms = geometry_loss(
        {"pose_enc": pose_pred, "depth": depth[..., None], "depth_conf": conf}, targets, GeometryLossConfig()
    )
    expected_depth = 0.5 + (1 - 0.2 * math.log(2)) + (10 / 100 + 5 / 25 + 3 / 9 + 2 / 4) / 4
    expected_camera = 1 / 3 + 0 + 0.5 * 0.2 / 2
    assert terms["loss_camera"].item() == pytest.approx(expected_camera)
    assert total.item() == pytest.approx(5 * expected_camera + expected_depth)


def test_quantile_filter_by_hand():
    values = torch.arange(2000, dtype=torch.float64) / 100  # 0.00 .. 19.99
    # rank round(0.9 * 1999) + 1 = 1800 -> threshold 17.99; 1799 values below it are kept
    kept = quantile_filter(values, 0.9)
    assert kept.numel() == 1799 and kept.mean().item() == pytest.approx(17.98 / 2)
    # rank round(0.4 * 1999) + 1 = 801 -> 8.00: 800 below it is not more than 1000, so all stay
    assert quantile_filter(values, 0.4).numel() == 2000
    big = torch.cat([values, torch.tensor([150.0])])
    assert quantile_filter(big, 0.4).max().item() == 100.0  # clamped at 100 before the cut
    assert torch.equal(quantile_filter(values[:1000], 0.1), values[:1000])  # 1000 values: untouched
    assert torch.equal(quantile_filter(big, 0.0), big)  # off


def test_relative_extrinsics_and_scene_normalisation_of_a_known_pose():
    """Camera 0 at the world origin; camera 1 one metre along +x, turned 90 degrees about y (its +z looks along
    world +x). One pixel each at the principal point: depth 2 -> (0, 0, 2); depth 3 -> world (4, 0, 0)."""
    c2w = torch.stack([pose(torch.eye(3, dtype=torch.float64), [0, 0, 0]), pose(rotation_y(90), [1, 0, 0])])
    extrinsics = relative_extrinsics(c2w)
    assert torch.allclose(extrinsics[0], torch.eye(4, dtype=torch.float64))
    expected = pose(rotation_y(-90), [0, 0, -1])  # C1^-1: R^T, -R^T t
    assert torch.allclose(extrinsics[1], expected, atol=1e-12)
    # the same relative poses from any first pose: E_i maps first-camera coordinates into camera i
    moved = pose(rotation_y(30), [0.5, -2, 3])[None] @ c2w  # both cameras moved rigidly
    assert torch.allclose(relative_extrinsics(moved), extrinsics, atol=1e-12)

    depth = torch.tensor([2.0, 3.0]).view(1, 2, 1, 1)
    intrinsics = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]).expand(1, 2, 3, 3)
    got = normalize_scene(c2w[None].float(), depth, intrinsics)
    scale = (2 + 4) / (2 + 1e-3)  # mean distance from camera 0, VGGT's + 1e-3 in the count
    assert got.scale.item() == pytest.approx(scale)
    assert torch.allclose(got.depth.view(2).double(), torch.tensor([2.0, 3.0]).double() / scale)
    half = math.sqrt(0.5)  # -90 degrees about y: q = (0, -sin 45, 0, cos 45)
    fov = 2 * math.atan(0.5)  # H = W = 1 pixel, f = 1
    first = torch.tensor([0, 0, 0, 0, 0, 0, 1, fov, fov])
    second = torch.tensor([0, 0, -1 / scale, 0, -half, 0, half, fov, fov])
    assert torch.allclose(got.pose_encoding[0], torch.stack([first, second]).float(), atol=1e-6)
    # invalid depth (NaN, 0) counts for nothing
    nan = normalize_scene(c2w[None].float(), torch.tensor([2.0, float("nan")]).view(1, 2, 1, 1), intrinsics)
    assert nan.scale.item() == pytest.approx(2 / (1 + 1e-3)) and nan.valid.view(2).tolist() == [True, False]


def test_camera_errors_of_known_perturbations():
    fov = 0.6
    truth = torch.tensor([[0.0, 0, 0, 0, 0, 0, 1, fov, fov], [1.0, 0, 0, 0, 0, 0, 1, fov, fov]])
    ten = math.radians(10)
    pred = truth.clone()
    pred[1, :3] = torch.tensor([1.0, 1, 0])  # 45 degrees off the true direction
    pred[1, 3:7] = torch.tensor([0, 0, math.sin(ten / 2), math.cos(ten / 2)])  # 10 degrees about z
    pred[0, 7] = fov - 0.1
    got = camera_errors(pred, truth, (64, 64))
    assert got["rotation_deg"].tolist() == pytest.approx([10.0])
    assert got["translation_deg"].tolist() == pytest.approx([45.0])
    assert got["fov_deg"].flatten().tolist() == pytest.approx([math.degrees(0.1), 0, 0, 0])
    # a prediction whose first camera is not the identity is compared pair-wise: a common rotation cancels
    turn = quaternion_to_rotation(torch.tensor([0.0, math.sin(0.3), 0, math.cos(0.3)]).double())
    from model.vggt_omega.geometry import camera_to_pose_encoding, pose_encoding_to_camera

    extrinsics, intrinsics = pose_encoding_to_camera(truth.double(), (64, 64))
    turned = torch.cat([extrinsics[:, :, :3] @ turn, extrinsics[:, :, 3:]], dim=-1)  # world rotated by turn
    same = camera_errors(camera_to_pose_encoding(turned, intrinsics, (64, 64)).float(), truth, (64, 64))
    assert same["rotation_deg"].item() < 1e-4 and same["translation_deg"].item() < 1e-4


def test_intrinsics_and_depth_follow_the_crop_resize_and_padding():
    from model.vggt_omega.preprocess import preprocess_depth, preprocess_intrinsics, preprocessed_shape

    # 100 x 400 at 512: centre crop to 100 x 200 (left 100), resize to 368 x 720, padded to 512 x 720 (top 72)
    assert preprocessed_shape(100, 400, 512) == (368, 720)
    k = preprocess_intrinsics(np.array([200.0, 210.0, 200.0, 50.0]), 100, 400, 512, 16, (512, 720))
    # pixel centres at integers: a resize by s keeps the edges, u' + 0.5 = s (u + 0.5)
    expected = [
        [200 * 3.6, 0, (200 - 100 + 0.5) * 3.6 - 0.5],
        [0, 210 * 3.68, (50 + 0.5) * 3.68 - 0.5 + 72],
        [0, 0, 1],
    ]
    np.testing.assert_allclose(k, expected)
    assert preprocess_intrinsics(np.zeros((5, 3, 4)), 100, 400, 512, 16, (512, 720)).shape == (5, 3, 3, 3)
    depth = np.arange(16, dtype=np.float32).reshape(4, 4)
    out = preprocess_depth(depth, 32, 16, (32, 48))  # 4 x 4 -> 32 x 32 (nearest), 8 NaN columns each side
    assert out.shape == (32, 48) and np.isnan(out[:, :8]).all() and np.isnan(out[:, 40:]).all()
    np.testing.assert_array_equal(out[::8, 8:40:8], depth)  # every source pixel is an 8 x 8 block


def test_export_records_its_size_and_loads_strictly(tmp_path):
    from model.vggt_omega.checkpoint import load_aggregator, load_vggt_omega
    from model.vggt_omega.embedded import build_embedded_with_heads, embedded_heads_config
    from model.vggt_omega.export import fixture_config, recorded_config, recorded_note, save_vggt_omega
    from model.vggt_omega.heads import VGGTOmegaConfig

    model = build_embedded_with_heads(3)
    path = save_vggt_omega(model, tmp_path / "encoder.safetensors", "a test encoder")
    assert recorded_config(path) == embedded_heads_config() and recorded_note(path) == "a test encoder"
    for i in range(4):  # the same weights, the same bytes (a cache id holds their sha256)
        again = save_vggt_omega(model, tmp_path / f"again_{i}.safetensors", "a test encoder")
        assert again.read_bytes() == path.read_bytes()
    official = {k for k, _, _ in json.loads((ARTIFACTS / "vggt_omega_1b_512_keys.json").read_text())}
    assert set(model.state_dict()) <= official  # the official names, fewer blocks
    full = load_vggt_omega(path)  # no config given: the recorded one
    for key, value in model.state_dict().items():
        assert torch.equal(full.state_dict()[key], value), key
    aggregator = load_aggregator(path)
    assert aggregator.config == embedded_heads_config().aggregator
    for key, value in model.aggregator.state_dict().items():
        assert torch.equal(aggregator.state_dict()[key], value), key
    # the heads fixture's own config reads back through the layout it is written in
    fixture = json.loads((ARTIFACTS / "vggt_omega_heads_parity_a" / "config.json").read_text())
    config = VGGTOmegaConfig.from_fixture_config(fixture)
    assert VGGTOmegaConfig.from_fixture_config(fixture_config(config)) == config
    # the official .pt layout records nothing: the 1B default
    torch.save(model.state_dict(), tmp_path / "plain.pt")
    assert recorded_config(tmp_path / "plain.pt") is None
    with pytest.raises(ValueError, match="does not match"):
        load_aggregator(tmp_path / "plain.pt")  # the 1B architecture: every shape differs
