"""Training-only options of the from-scratch `main_job` recipe, on the composed model: state dropout, image shift
and several flow-matching draws per window; and the embedded VGGT-Omega encoder."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_model_gwm_vla import STATS, make_batch

from model.action_head import interpolate, velocity_target
from model.configs import ActionHeadConfig, tiny_config
from model.gwm_vla import GWMVLA


def model_with(seed: int = 0, head: dict | None = None, **overrides) -> GWMVLA:
    torch.manual_seed(seed)
    cfg = dataclasses.replace(tiny_config(), **overrides)
    if head:
        cfg.action_head = dataclasses.replace(cfg.action_head, **head)
    return GWMVLA(cfg, STATS)


def _state_grad(model: GWMVLA, batch: dict) -> torch.Tensor:
    batch = dict(batch)
    batch["observation.state"] = batch["observation.state"].clone().requires_grad_(True)
    torch.manual_seed(1)
    loss, _ = model(batch)
    loss.backward()
    return batch["observation.state"].grad


def test_state_dropout_hides_s0_in_training_only():
    batch = make_batch(batch=4, cache=False)
    keep = model_with(wm_loss_weight=0.0).train()
    assert _state_grad(keep, batch).abs().sum() > 0  # p = 0: the head reads s_0
    dropped = model_with(wm_loss_weight=0.0, state_dropout=1.0).train()
    assert _state_grad(dropped, batch).abs().sum() == 0  # p = 1: no gradient can reach s_0
    # eval-mode forward (validation losses) reads s_0 whatever p is
    assert _state_grad(model_with(wm_loss_weight=0.0, state_dropout=1.0).eval(), batch).abs().sum() > 0
    # p = 1 is deployed without s_0 too: the chunk is the same whatever the state
    dropped.eval()
    obs = {k: v[0] for k, v in batch.items() if k.startswith("observation")} | {"task": batch["task"][0]}
    other = dict(obs, **{"observation.state": obs["observation.state"] + 10.0})
    dropped.reset(seed=3)
    a = dropped.predict_action_chunk(obs)
    dropped.reset(seed=3)
    np.testing.assert_array_equal(a, dropped.predict_action_chunk(other))
    # p in (0, 1): s_0 is used at inference
    half = model_with(wm_loss_weight=0.0, state_dropout=0.5).eval()
    half.reset(seed=3)
    a = half.predict_action_chunk(obs)
    half.reset(seed=3)
    assert not np.array_equal(a, half.predict_action_chunk(other))


def test_image_shift_translates_with_edge_replication_in_training_only():
    model = model_with(image_shift=2)
    image = torch.arange(6 * 6 * 3, dtype=torch.uint8).reshape(1, 6, 6, 3).repeat(64, 1, 1, 1)
    torch.manual_seed(0)
    shifted = model.augment({"observation.images.wrist": image, "task": ["x"] * 64})[
        "observation.images.wrist"
    ]
    assert shifted.shape == image.shape and shifted.dtype == torch.uint8
    seen = set()
    for b in range(64):
        # every output pixel (r, c) is the input pixel (clamp(r + dy), clamp(c + dx)) for one (dy, dx) in [-2, 2]
        matches = [
            (dy, dx)
            for dy in range(-2, 3)
            for dx in range(-2, 3)
            if torch.equal(
                shifted[b], image[b][np.clip(np.arange(6) + dy, 0, 5)][:, np.clip(np.arange(6) + dx, 0, 5)]
            )
        ]
        assert matches, f"sample {b} is not an edge-replicated translation"
        seen.update(matches)
    assert len(seen) > 10  # offsets vary per sample
    # eval mode: forward sees the images unchanged (the loss equals the one of an unshifted model)
    batch = make_batch(cache=False)
    plain = model_with(wm_loss_weight=0.0).eval()
    shifty = model_with(wm_loss_weight=0.0, image_shift=4).eval()
    torch.manual_seed(5)
    a, _ = plain(batch)
    torch.manual_seed(5)
    b, _ = shifty(batch)
    assert torch.equal(a, b)


def test_noise_samples_average_independent_draws_of_the_same_loss():
    from model.action_head import FlowMatchingActionHead

    torch.manual_seed(0)
    cfg = ActionHeadConfig(depth=1, width=16, heads=2, noise_samples=3)
    head = FlowMatchingActionHead(cfg, 8, 5, 4, 6)
    actions, cond, state = torch.randn(2, 6, 4), torch.randn(2, 3, 8), torch.randn(2, 5)
    is_pad = torch.zeros(2, 6, dtype=torch.bool)
    is_pad[1, 4:] = True
    noise, gamma = torch.randn(6, 6, 4), torch.rand(6)
    got = head.loss(actions, is_pad, cond, state, noise=noise, gamma=gamma)
    # by hand: window b's draws are rows 3b..3b+2 (sample-major); MSE over the valid steps of all draws
    rows = torch.arange(6) // 3
    v = head.velocity(interpolate(noise, actions[rows], gamma), gamma, cond[rows], state[rows])
    sq = (v - velocity_target(noise, actions[rows])).pow(2)
    valid = ~is_pad[rows]
    expected = sq[valid].sum() / (valid.sum() * 4)
    torch.testing.assert_close(got, expected)
    with pytest.raises(ValueError, match="noise_samples=0"):
        ActionHeadConfig(noise_samples=0)


def test_embedded_encoder_is_deterministic_frozen_and_the_vggt_omega_code_path():
    from model.vggt_omega.aggregator import Aggregator
    from model.vggt_omega.embedded import build_embedded, embedded_config, weights_sha256

    a, b = build_embedded(), build_embedded()
    assert isinstance(a, Aggregator) and a.config == embedded_config()
    assert weights_sha256(a) == weights_sha256(b) != weights_sha256(build_embedded(seed=1))
    assert not any(p.requires_grad for p in a.parameters()) and not a.training
    images = torch.rand(2, 2, 3, 32, 48)
    out = a(images, layers=[3])[3]  # [B, S, 17 + P, 2D]
    assert out.shape == (2, 2, 17 + 2 * 3, 128)
    # not a degenerate init: tokens differ across frames, images and layers
    assert out[:, :, 17:].std(dim=2).mean() > 0.1
    assert not torch.allclose(a(images, layers=[0])[0], out)
    # the official checkpoint's key names, so the same loader code serves both
    keys = set(a.state_dict())
    assert {
        "camera_token",
        "register_token",
        "patch_embed.cls_token",
        "frame_blocks.3.attn.qkv.bias_mask",
    } <= keys
