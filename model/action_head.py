"""Flow-matching action head v_psi(u_gamma, gamma | A_{0..T-1}, s_0), in the GWM-VLA paper's convention.

    u_gamma = (1 - gamma) * eps + gamma * u,   eps ~ N(0, I),   target velocity = u - eps,   loss = MSE.

gamma = 0 is pure noise and gamma = 1 the data; inference integrates d u / d gamma = v from gamma = 0 to 1
with N Euler steps. (openpi uses the opposite direction: x_t = t * noise + (1 - t) * a, target noise - a,
integrating from t = 1 to 0.) gamma ~ U(0, 1) as in the paper; "beta" samples gamma = 1 - s with
s ~ Beta(1.5, 1), i.e. openpi's noise-heavy Beta(1.5, 1) expressed in this convention. `noise_samples` = n
draws n (gamma, eps) pairs per window and averages their losses: the same objective E_{gamma, eps}[...] with
n times fewer noisy gradient samples of the head, while the conditioning (VLM) is computed once per window.

Network: the sequence [s_0 token, T action tokens]. Action token t = MLP([W_a u_gamma,t ; tau(gamma)])
(tau: sinusoidal time embedding + MLP, as in pi0), plus a learned position embedding. Each block: self-
attention over the sequence (bidirectional), cross-attention to the conditioning tokens (A flattened to
[B, T*K, H], or the embodied queries), MLP; all pre-norm. The velocity is read at the action tokens.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from model.configs import ActionHeadConfig


def interpolate(noise: torch.Tensor, actions: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """u_gamma = (1 - gamma) * eps + gamma * u; noise, actions [B, T, Da], gamma [B] -> [B, T, Da]."""
    g = gamma.view(-1, 1, 1)  # [B, 1, 1]
    return (1.0 - g) * noise + g * actions  # [B, T, Da]


def velocity_target(noise: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """d u_gamma / d gamma = u - eps; [B, T, Da]."""
    return actions - noise  # [B, T, Da]


def sample_gamma(batch: int, mode: str, device, generator: torch.Generator | None = None) -> torch.Tensor:
    """gamma [B] in [0, 1]: "uniform" U(0, 1); "beta" 1 - Beta(1.5, 1) (mass near the noise end)."""
    if mode == "uniform":
        return torch.rand(batch, device=device, generator=generator)  # [B]
    if mode == "beta":
        # Beta(1.5, 1) has CDF s^1.5, so s = U^(1/1.5) by inverse transform.
        s = torch.rand(batch, device=device, generator=generator) ** (1.0 / 1.5)  # [B]
        return 1.0 - s  # [B]
    raise ValueError(f"time sampling {mode!r}; expected 'uniform' or 'beta'")


def euler_integrate(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor, num_steps: int
) -> torch.Tensor:
    """Integrate du/dgamma = velocity(u, gamma [B]) from gamma = 0 (u = noise [B, T, Da]) to gamma = 1."""
    batch = noise.shape[0]
    dt = 1.0 / num_steps
    u = noise
    for step in range(num_steps):
        gamma = torch.full((batch,), step * dt, device=noise.device, dtype=noise.dtype)  # [B]
        u = u + dt * velocity(u, gamma)  # [B, T, Da]
    return u


def time_embedding(gamma: torch.Tensor, width: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal embedding of gamma [B] in [0, 1] -> float32 [B, width] (scaled by 1000 like DiT)."""
    half = width // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, device=gamma.device, dtype=torch.float32) / half
    )
    angles = 1000.0 * gamma.float()[:, None] * freqs[None]  # [B, half]
    emb = torch.cat([angles.cos(), angles.sin()], -1)  # [B, 2*half]
    return F.pad(emb, (0, width - 2 * half))  # [B, width]


class HeadBlock(nn.Module):
    """Self-attention + cross-attention to the conditioning tokens + MLP (pre-norm)."""

    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        hidden = int(width * mlp_ratio)
        self.norm_self = nn.LayerNorm(width)
        self.self_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm_cross = nn.LayerNorm(width)
        self.cross_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width)
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x [B, 1+T, w], cond [B, N, w] -> [B, 1+T, w]."""
        h = self.norm_self(x)
        x = x + self.self_attn(h, h, h, need_weights=False)[0]  # [B, 1+T, w]
        x = x + self.cross_attn(self.norm_cross(x), cond, cond, need_weights=False)[0]  # [B, 1+T, w]
        return x + self.mlp(self.norm_mlp(x))  # [B, 1+T, w]


class FlowMatchingActionHead(nn.Module):
    """Velocity network, flow-matching loss and Euler sampler over action chunks [B, T, Da]."""

    def __init__(
        self, cfg: ActionHeadConfig, cond_width: int, state_dim: int, action_dim: int, horizon: int
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.horizon = horizon
        self.action_dim = action_dim
        width = cfg.width
        self.cond_proj = nn.Sequential(nn.LayerNorm(cond_width), nn.Linear(cond_width, width))
        self.state_proj = nn.Linear(state_dim, width)
        self.action_in = nn.Linear(action_dim, width)
        self.time_mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.action_time_mlp = nn.Sequential(nn.Linear(2 * width, width), nn.SiLU(), nn.Linear(width, width))
        self.pos = nn.Parameter(torch.randn(1 + horizon, width) * 0.02)  # [1+T, w]
        self.blocks = nn.ModuleList([HeadBlock(width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, action_dim)

    def velocity(
        self, u_gamma: torch.Tensor, gamma: torch.Tensor, cond: torch.Tensor, state: torch.Tensor
    ) -> torch.Tensor:
        """u_gamma [B, T, Da], gamma [B], cond [B, N, H], state [B, Ds] -> v [B, T, Da] (float32)."""
        _batch, steps, _ = u_gamma.shape
        dtype = self.out.weight.dtype
        width = self.cfg.width
        tau = self.time_mlp(time_embedding(gamma, width).to(dtype))  # [B, w]
        act = self.action_in(u_gamma.to(dtype))  # [B, T, w]
        act = self.action_time_mlp(torch.cat([act, tau[:, None].expand(-1, steps, -1)], -1))  # [B, T, w]
        s0 = self.state_proj(state.to(dtype))[:, None]  # [B, 1, w]
        x = torch.cat([s0, act], 1) + self.pos[None, : 1 + steps]  # [B, 1+T, w]
        c = self.cond_proj(cond.to(dtype))  # [B, N, w]
        for block in self.blocks:
            x = block(x, c)  # [B, 1+T, w]
        return self.out(self.norm(x[:, 1:])).float()  # [B, T, Da]

    def loss(
        self,
        actions: torch.Tensor,
        action_is_pad: torch.Tensor,
        cond: torch.Tensor,
        state: torch.Tensor,
        noise: torch.Tensor | None = None,
        gamma: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """MSE(v(u_gamma), u - eps) over non-padded steps: sum of squares / (valid steps * Da), float32.

        actions [B, T, Da] (normalised), action_is_pad bool [B, T], cond [B, N, H], state [B, Ds]. With
        cfg.noise_samples = n > 1 every window is repeated n times (sample-major) and gets n (gamma, eps) draws;
        noise [B*n, T, Da] and gamma [B*n] are drawn when not given.
        """
        repeats = self.cfg.noise_samples
        if repeats > 1:  # [B, ...] -> [B*n, ...]
            actions, action_is_pad, cond, state = (
                x.repeat_interleave(repeats, 0) for x in (actions, action_is_pad, cond, state)
            )
        batch, _steps, action_dim = actions.shape
        actions = actions.float()
        if noise is None:
            noise = torch.randn(actions.shape, device=actions.device, generator=generator)  # [B, T, Da]
        if gamma is None:
            gamma = sample_gamma(batch, self.cfg.time_sampling, actions.device, generator)  # [B]
        u_gamma = interpolate(noise, actions, gamma)  # [B, T, Da]
        target = velocity_target(noise, actions)  # [B, T, Da]
        v = self.velocity(u_gamma, gamma, cond, state)  # [B, T, Da]
        valid = (~action_is_pad).float()[..., None]  # [B, T, 1]
        squared = (v - target).pow(2) * valid  # [B, T, Da]
        return squared.sum() / (valid.sum() * action_dim).clamp(min=1)

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        state: torch.Tensor,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Euler-integrate from eps [B, T, Da] at gamma = 0 to an action chunk at gamma = 1 (normalised)."""
        batch = cond.shape[0]
        if noise is None:
            shape = (batch, self.horizon, self.action_dim)
            noise = torch.randn(shape, device=cond.device, generator=generator)  # [B, T, Da]
            noise = noise * self.cfg.inference_noise_scale
        steps = num_steps or self.cfg.num_inference_steps
        return euler_integrate(
            lambda u, g: self.velocity(u, g, cond, state), noise.float(), steps
        )  # [B, T, Da]
