"""Latent world model: time-causal mask, FlexAttention == SDPA, teacher forcing, the L_wm equation."""

from __future__ import annotations

import pytest
import torch

from model.configs import WorldModelConfig
from model.world_model import (
    HAS_FLEX,
    LatentWorldModel,
    time_causal_mask,
    time_causal_mask_mod,
    valid_steps,
    world_model_loss,
)

T, K, H, P, D = 3, 2, 6, 4, 8


def make_model(attention: str = "sdpa", seed: int = 0, **kw) -> LatentWorldModel:
    torch.manual_seed(seed)
    cfg = WorldModelConfig(depth=2, width=16, heads=2, token_dim=D, num_patches=P, attention=attention, **kw)
    return LatentWorldModel(cfg, action_width=H, queries_per_step=K, horizon=T)


def inputs(batch: int = 2, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    actions = torch.randn(batch, T, K, H, generator=g)
    registers = torch.randn(batch, T, 17, D, generator=g)
    patches = torch.randn(batch, T, P, D, generator=g)
    return actions, registers, patches


def test_mask_is_block_causal():
    steps, per_step = 3, 4
    mask = time_causal_mask(steps, per_step)
    for i in range(steps * per_step):
        for j in range(steps * per_step):
            assert bool(mask[i, j]) == (i // per_step >= j // per_step), (i, j)
    # within a step every token sees every other token (bidirectional), including later positions
    assert mask[4:8, 4:8].all()
    assert not mask[0:4, 4:].any()


@pytest.mark.skipif(not HAS_FLEX, reason="this torch has no FlexAttention")
def test_flex_mask_mod_equals_boolean_mask():
    from torch.nn.attention.flex_attention import create_mask

    steps, per_step = 4, 5
    length = steps * per_step
    dense = create_mask(time_causal_mask_mod(per_step), 1, 1, length, length, device="cpu")[0, 0]
    assert torch.equal(dense, time_causal_mask(steps, per_step))


@pytest.mark.skipif(not HAS_FLEX, reason="this torch has no FlexAttention")
@pytest.mark.filterwarnings("ignore:flex_attention called without torch.compile")
def test_flex_and_sdpa_backends_agree():
    sdpa = make_model("sdpa")
    flex = make_model("flex")
    flex.load_state_dict(sdpa.state_dict())
    with torch.no_grad():  # FlexAttention has no CPU backward
        a = sdpa(*inputs())
        b = flex(*inputs())
    assert a.shape == (2, T, P, D)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_future_steps_do_not_change_past_predictions():
    model = make_model()
    actions, registers, patches = inputs()
    with torch.no_grad():
        base = model(actions, registers, patches)
        for t in range(T):  # perturb everything of step t
            a2, r2, p2 = actions.clone(), registers.clone(), patches.clone()
            a2[:, t] += 1.0
            r2[:, t] += 1.0
            p2[:, t] += 1.0
            out = model(a2, r2, p2)
            torch.testing.assert_close(out[:, :t], base[:, :t], atol=0, rtol=0)  # steps < t unchanged
            assert (out[:, t:] - base[:, t:]).abs().amax(dim=(0, 2, 3)).min() > 1e-4  # steps >= t change


def test_tokens_within_a_step_see_each_other():
    model = make_model()
    actions, registers, patches = inputs()
    with torch.no_grad():
        base = model(actions, registers, patches)
        a2 = actions.clone()
        a2[:, 1] += 1.0  # only the latent actions of step 1: patch predictions of step 1 must move
        assert (model(a2, registers, patches)[:, 1] - base[:, 1]).abs().max() > 1e-4
        r2 = registers.clone()
        r2[:, 2] += 1.0
        assert (model(actions, r2, patches)[:, 2] - base[:, 2]).abs().max() > 1e-4


def test_steps_with_identical_inputs_are_told_apart_by_the_step_embedding():
    """The same (A, r, p) at every step: only the learned step embedding separates the predictions (under the
    block-causal mask alone, attending to t+1 identical groups equals attending to one)."""
    model = make_model()
    actions, registers, patches = inputs(batch=1)
    same = [x[:, :1].expand(-1, T, *x.shape[2:]).contiguous() for x in (actions, registers, patches)]
    with torch.no_grad():
        out = model(*same)  # [1, T, P, D]
        assert (out[:, 1] - out[:, 0]).abs().max() > 1e-4 and (out[:, 2] - out[:, 1]).abs().max() > 1e-4
        model.step_pos.zero_()  # without it the steps are indistinguishable
        out = model(*same)
    torch.testing.assert_close(out[:, 1], out[:, 0], rtol=1e-5, atol=1e-5)


def test_teacher_forcing_uses_ground_truth_inputs_only():
    """GWMVLA feeds patches[:, :T] (ground truth p_0..p_{T-1}); the last frame p_T is a target, never an input."""
    model = make_model()
    actions, registers, _ = inputs()
    cached = torch.randn(2, T + 1, P, D, generator=torch.Generator().manual_seed(5))  # wm.patch_tokens
    with torch.no_grad():
        pred = model(actions, registers, cached[:, :T])
        # step-t prediction equals a fresh run on the ground-truth prefix p_0..p_t alone
        for t in range(T):
            prefix = model(actions[:, : t + 1], registers[:, : t + 1], cached[:, : t + 1])
            torch.testing.assert_close(prefix[:, t], pred[:, t], atol=1e-5, rtol=1e-5)


def test_world_model_loss_matches_hand_computation_with_padding():
    pred = torch.tensor(
        [[[[1.0, 2.0]], [[0.0, 0.0]], [[5.0, 5.0]]], [[[1.0, 1.0]], [[2.0, 2.0]], [[3.0, 3.0]]]]
    )
    target = torch.tensor(
        [[[[0.0, 0.0]], [[1.0, 3.0]], [[0.0, 0.0]]], [[[1.0, 1.0]], [[0.0, 0.0]], [[0.0, 9.0]]]]
    )
    # pred/target [B=2, T=3, P=1, D=2]; wm.is_pad [B, T+1]: sample 0 ends after frame 2 (step 2 invalid)
    is_pad = torch.tensor([[False, False, False, True], [False, False, False, False]])
    step_valid = valid_steps(is_pad)
    assert step_valid.tolist() == [[True, True, False], [True, True, True]]
    # paper: (1/T_b) sum_t ||p_hat - p||_1 / (P*D), then mean over samples
    sample0 = ((1 + 2) / 2 + (1 + 3) / 2) / 2  # step 2 excluded
    sample1 = (0 / 2 + (2 + 2) / 2 + (3 + 6) / 2) / 3
    expected = (sample0 + sample1) / 2
    got = world_model_loss(pred, target, step_valid)
    assert got.item() == pytest.approx(expected, abs=1e-6)
    # a huge error on the padded step does not move the loss
    pred2 = pred.clone()
    pred2[0, 2] = 1e6
    assert world_model_loss(pred2, target, step_valid).item() == pytest.approx(expected, abs=1e-6)


def test_world_model_beats_copy_last_frame_on_toy_dynamics():
    """Tokens move deterministically with the action: p_{t+1} = p_t + a_t (a_t carried by A_t); 150 steps."""
    torch.manual_seed(0)
    cfg = WorldModelConfig(depth=2, width=32, heads=2, token_dim=D, num_patches=P, num_registers=1)
    model = LatentWorldModel(cfg, action_width=D, queries_per_step=1, horizon=T)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, foreach=True)

    def rollout(batch: int, g: torch.Generator):
        p0 = torch.randn(batch, 1, P, D, generator=g)
        moves = torch.randn(batch, T, 1, D, generator=g)  # one latent action token per step
        frames = torch.cat([p0, p0 + moves.cumsum(1)], 1)  # [B, T+1, P, D]: every patch shifted by a_t
        return moves, torch.zeros(batch, T, 1, D), frames

    g = torch.Generator().manual_seed(0)
    all_valid = torch.ones(32, T, dtype=torch.bool)
    for _ in range(150):
        moves, registers, frames = rollout(32, g)
        loss = world_model_loss(model(moves, registers, frames[:, :T]), frames[:, 1:], all_valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
    moves, registers, frames = rollout(256, torch.Generator().manual_seed(99))
    with torch.no_grad():
        model_loss = world_model_loss(
            model(moves, registers, frames[:, :T]),
            frames[:, 1:],
            valid_steps(torch.zeros(256, T + 1, dtype=torch.bool)),
        )
    copy_loss = world_model_loss(frames[:, :T], frames[:, 1:], torch.ones(256, T, dtype=torch.bool))
    assert model_loss < 0.5 * copy_loss, (model_loss.item(), copy_loss.item())
