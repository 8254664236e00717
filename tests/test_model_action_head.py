"""Flow-matching action head: the paper's interpolation/target convention, the loss, Euler sampling."""

from __future__ import annotations

import pytest
import torch

from model.action_head import (
    FlowMatchingActionHead,
    euler_integrate,
    interpolate,
    sample_gamma,
    velocity_target,
)
from model.configs import ActionHeadConfig

B, T, DA, DS, N, H = 3, 4, 2, 5, 6, 8


def make_head(seed: int = 0, **kw) -> FlowMatchingActionHead:
    torch.manual_seed(seed)
    cfg = ActionHeadConfig(depth=1, width=16, heads=2, **kw)
    return FlowMatchingActionHead(cfg, cond_width=H, state_dim=DS, action_dim=DA, horizon=T)


def test_interpolation_is_the_papers_direction_not_openpis():
    noise = torch.full((1, 1, 1), 10.0)
    actions = torch.full((1, 1, 1), 2.0)
    gamma = torch.tensor([0.25])
    u_gamma = interpolate(noise, actions, gamma)
    assert u_gamma.item() == pytest.approx(0.75 * 10 + 0.25 * 2)  # (1 - g) eps + g u = 8.0
    assert u_gamma.item() != pytest.approx(0.25 * 10 + 0.75 * 2)  # openpi: t * noise + (1 - t) a = 4.0
    assert interpolate(noise, actions, torch.tensor([0.0])).item() == 10.0  # gamma = 0 is noise
    assert interpolate(noise, actions, torch.tensor([1.0])).item() == 2.0  # gamma = 1 is data
    assert velocity_target(noise, actions).item() == -8.0  # u - eps (openpi's target is eps - u = +8)
    # the target is the derivative of the path: finite difference along gamma
    du = (interpolate(noise, actions, torch.tensor([0.26])) - u_gamma) / 0.01
    assert du.item() == pytest.approx(velocity_target(noise, actions).item(), rel=1e-4)


def test_loss_equals_hand_computation_with_fixed_seed_and_padding():
    head = make_head()
    seen = {}

    def fake_velocity(u_gamma, gamma, cond, state):  # a known velocity field: v = 2 u_gamma
        seen["gamma"] = gamma
        return 2.0 * u_gamma

    head.velocity = fake_velocity
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(B, T, DA, generator=g)
    is_pad = torch.tensor([[False] * T, [False, False, True, True], [False] * T])
    cond, state = torch.randn(B, N, H, generator=g), torch.randn(B, DS, generator=g)
    got = head.loss(actions, is_pad, cond, state, generator=torch.Generator().manual_seed(7))
    # the same draws by hand: noise first, then gamma ~ U(0, 1)
    g7 = torch.Generator().manual_seed(7)
    eps = torch.randn(B, T, DA, generator=g7)
    gamma = torch.rand(B, generator=g7)
    torch.testing.assert_close(seen["gamma"], gamma)
    total, count = 0.0, 0
    for b in range(B):
        for t in range(T):
            if is_pad[b, t]:
                continue
            for d in range(DA):
                u_g = (1 - gamma[b]) * eps[b, t, d] + gamma[b] * actions[b, t, d]
                total += float((2 * u_g - (actions[b, t, d] - eps[b, t, d])) ** 2)
                count += 1
    assert got.item() == pytest.approx(total / count, rel=1e-5)
    # padded steps do not count
    actions2 = actions.clone()
    actions2[1, 2:] = 1e4
    again = head.loss(actions2, is_pad, cond, state, generator=torch.Generator().manual_seed(7))
    assert again.item() == pytest.approx(got.item(), rel=1e-6)


def test_euler_reproduces_exact_solution_of_analytic_field():
    """v(x, g) = (u* - x) / (1 - g) has the straight path x(g) = (1 - g) x0 + g u*; Euler is exact on it."""
    g = torch.Generator().manual_seed(1)
    x0, target = torch.randn(B, T, DA, generator=g), torch.randn(B, T, DA, generator=g)
    visited = []

    def field(x, gamma):
        visited.append(gamma[0].item())
        return (target - x) / (1 - gamma.view(-1, 1, 1))

    out = euler_integrate(field, x0, num_steps=10)
    torch.testing.assert_close(out, target, atol=1e-5, rtol=1e-5)
    assert visited == pytest.approx([k / 10 for k in range(10)])  # gamma runs from 0 (noise) upwards
    # a constant (linear-in-gamma path) field: x(1) = x0 + c
    c = torch.randn(B, T, DA, generator=g)
    torch.testing.assert_close(
        euler_integrate(lambda x, gm: c, x0, num_steps=3), x0 + c, atol=1e-6, rtol=1e-6
    )


def test_sampler_integrates_from_noise_to_data():
    head = make_head(num_inference_steps=5)
    target = torch.randn(1, T, DA, generator=torch.Generator().manual_seed(3))
    head.velocity = lambda u, gamma, cond, state: (target - u) / (1 - gamma.view(-1, 1, 1))
    out = head.sample(torch.zeros(1, N, H), torch.zeros(1, DS), noise=torch.randn(1, T, DA))
    torch.testing.assert_close(out, target, atol=1e-5, rtol=1e-5)


def test_time_sampling_distributions():
    g = torch.Generator().manual_seed(0)
    uniform = sample_gamma(20000, "uniform", "cpu", g)
    beta = sample_gamma(20000, "beta", "cpu", g)
    assert uniform.mean().item() == pytest.approx(0.5, abs=0.01)
    # gamma = 1 - s, s ~ Beta(1.5, 1): E[gamma] = 1 - 0.6; P(gamma < 0.5) = 1 - 0.5 ** 1.5
    assert beta.mean().item() == pytest.approx(0.4, abs=0.01)
    assert (beta < 0.5).float().mean().item() == pytest.approx(1 - 0.5**1.5, abs=0.015)
    assert beta.min() >= 0 and beta.max() <= 1


def test_bimodal_actions_sampled_in_both_modes_after_training():
    """Given one fixed A, the chunk is +1 or -1 with equal probability; samples must cover both modes."""
    torch.manual_seed(0)
    cfg = ActionHeadConfig(depth=1, width=32, heads=2, num_inference_steps=10)
    head = FlowMatchingActionHead(cfg, cond_width=H, state_dim=DS, action_dim=1, horizon=2)
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3, foreach=True)
    cond = torch.randn(1, N, H)
    g = torch.Generator().manual_seed(0)
    batch = 64
    for _ in range(100):
        sign = torch.randint(0, 2, (batch, 1, 1), generator=g).float() * 2 - 1
        actions = sign.expand(batch, 2, 1)
        loss = head.loss(
            actions,
            torch.zeros(batch, 2, dtype=torch.bool),
            cond.expand(batch, -1, -1),
            torch.zeros(batch, DS),
            generator=g,
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    samples = head.sample(
        cond.expand(256, -1, -1), torch.zeros(256, DS), generator=torch.Generator().manual_seed(1)
    )
    first = samples[:, 0, 0]
    positive = (first > 0).float().mean().item()
    assert 0.2 < positive < 0.8, positive
    assert (first.abs() - 1).abs().median() < 0.35  # mass near the modes, not at 0
