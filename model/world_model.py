"""Block-causal latent world model F_phi and its loss L_wm.

Per step t the token group [A_t (K), r_t (17), p_t (P)] is projected to width d (one linear map per token
kind) plus a learned within-step position embedding [K+17+P, d] and a learned step embedding [T, d]. The
T groups form one sequence of T*(K+17+P) tokens. The time-causal mask lets every token of step t attend to
every token of steps <= t (bidirectional inside a step). After the blocks, the outputs at the p_t positions
are projected back to the token width D and are the prediction p_hat_{t+1}.

Teacher forcing: the inputs are always the ground-truth cached p_0..p_{T-1}; the model never consumes
its own predictions during training.

Loss (the paper's L_wm = (1/T) sum_t ||p_hat_{t+1} - p_{t+1}||_1 with this exact reduction):
    e_{b,t}  = (1 / (P*D)) * sum_{i,j} |p_hat_{b,t+1,i,j} - p_{b,t+1,i,j}|     (L1 norm / its element count)
    L_b      = (1 / T_b) * sum_{t valid} e_{b,t}                               (T_b = valid steps of sample b)
    L_wm     = mean over samples with T_b > 0 of L_b
Step t is valid when neither p_t nor p_{t+1} is padding (`wm.is_pad`). Padding only occurs at an episode's
end, so valid steps never attend to padded ones under the time-causal mask. Computed in float32.
"""

from __future__ import annotations

import typing

import torch
import torch.nn.functional as F
from torch import nn

from model.configs import WorldModelConfig

try:
    from torch.nn.attention.flex_attention import BlockMask, create_block_mask, flex_attention

    HAS_FLEX = True
except ImportError:  # torch without FlexAttention
    HAS_FLEX = False

_compiled_flex = None


def time_causal_mask(num_steps: int, tokens_per_step: int, device=None) -> torch.Tensor:
    """bool [L, L] with L = num_steps * tokens_per_step; True where query i may attend to key j."""
    step = torch.arange(num_steps * tokens_per_step, device=device) // tokens_per_step  # [L]
    return step[:, None] >= step[None, :]  # [L, L]


def time_causal_mask_mod(tokens_per_step: int):
    """FlexAttention mask_mod of the time-causal mask: query step >= key step."""

    def mask_mod(batch, head, q_idx, kv_idx):
        return q_idx // tokens_per_step >= kv_idx // tokens_per_step

    return mask_mod


def time_causal_block_mask(num_steps: int, tokens_per_step: int, device) -> BlockMask:
    """The same mask as `time_causal_mask` as a FlexAttention BlockMask (shared over batch and heads). On CUDA
    the mask is built by a compiled function (create_block_mask's `_compile`): uncompiled it materialises the
    dense [L, L] mask first, which the block mask exists to avoid; elsewhere it is built eagerly."""
    length = num_steps * tokens_per_step
    mask_mod = time_causal_mask_mod(tokens_per_step)
    compiled = torch.device(device).type == "cuda"
    return create_block_mask(
        mask_mod, B=None, H=None, Q_LEN=length, KV_LEN=length, device=device, _compile=compiled
    )


def _flex(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, block_mask) -> torch.Tensor:
    """FlexAttention, compiled on CUDA (fused kernel); eager elsewhere (unfused, and forward-only on CPU)."""
    global _compiled_flex
    if q.is_cuda:
        if _compiled_flex is None:
            _compiled_flex = torch.compile(flex_attention, dynamic=False)
        return typing.cast(torch.Tensor, _compiled_flex(q, k, v, block_mask=block_mask))
    return typing.cast(torch.Tensor, flex_attention(q, k, v, block_mask=block_mask))  # no lse / aux requested


class Attention(nn.Module):
    """Multi-head self-attention under the time-causal mask (FlexAttention or SDPA)."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, mask) -> torch.Tensor:
        batch, length, width = x.shape
        qkv = self.qkv(x).view(batch, length, 3, self.heads, width // self.heads)  # [B, L, 3, h, hd]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B, h, L, hd]
        if isinstance(mask, torch.Tensor):
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [B, h, L, hd]
        else:
            out = _flex(q, k, v, mask)  # [B, h, L, hd]
        return self.proj(out.transpose(1, 2).reshape(batch, length, width))  # [B, L, d]


class Block(nn.Module):
    """Pre-norm transformer block."""

    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        hidden = int(width * mlp_ratio)
        self.norm1 = nn.LayerNorm(width)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width)
        )

    def forward(self, x: torch.Tensor, mask) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask)  # [B, L, d]
        return x + self.mlp(self.norm2(x))  # [B, L, d]


class LatentWorldModel(nn.Module):
    """p_hat_{1..T} = F_phi(p_{0..T-1}, r_{0..T-1}, A_{0..T-1}) under the time-causal mask."""

    def __init__(self, cfg: WorldModelConfig, action_width: int, queries_per_step: int, horizon: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.horizon = horizon
        self.queries_per_step = queries_per_step
        self.tokens_per_step = queries_per_step + cfg.num_registers + cfg.num_patches
        width = cfg.width
        self.action_proj = nn.Linear(action_width, width)
        self.register_proj = nn.Linear(cfg.token_dim, width)
        self.patch_proj = nn.Linear(cfg.token_dim, width)
        self.within_step_pos = nn.Parameter(torch.randn(self.tokens_per_step, width) * 0.02)  # [S, d]
        self.step_pos = nn.Parameter(torch.randn(horizon, width) * 0.02)  # [T, d]
        self.blocks = nn.ModuleList([Block(width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, cfg.token_dim)
        self._mask_cache: dict = {}

    def backend(self, device: torch.device) -> str:
        """ "flex" or "sdpa" for tensors on `device`."""
        if self.cfg.attention == "auto":
            return "flex" if HAS_FLEX and device.type == "cuda" else "sdpa"
        if self.cfg.attention == "flex" and not HAS_FLEX:
            raise RuntimeError("WorldModelConfig.attention='flex' but this torch has no FlexAttention")
        return self.cfg.attention

    def mask(self, num_steps: int, device: torch.device):
        """The time-causal mask for `num_steps` steps in the chosen backend's form (cached)."""
        backend = self.backend(device)
        key = (backend, num_steps, str(device))
        if key not in self._mask_cache:
            if backend == "flex":
                self._mask_cache[key] = time_causal_block_mask(num_steps, self.tokens_per_step, device)
            else:
                self._mask_cache[key] = time_causal_mask(num_steps, self.tokens_per_step, device)
        return self._mask_cache[key]

    def forward(self, actions: torch.Tensor, registers: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        """actions [B, T, K, H], registers [B, T, 17, D], patches [B, T, P, D] -> p_hat [B, T, P, D]."""
        batch, steps, num_queries, _ = actions.shape
        _, _, num_patches, _token_dim = patches.shape
        if (
            steps > self.horizon
            or num_queries != self.queries_per_step
            or num_patches != self.cfg.num_patches
        ):
            raise ValueError(
                f"world model built for T<={self.horizon}, K={self.queries_per_step}, P={self.cfg.num_patches}; "
                f"got actions {tuple(actions.shape)}, patches {tuple(patches.shape)}"
            )
        dtype = self.patch_proj.weight.dtype
        tokens = torch.cat(
            [
                self.action_proj(actions.to(dtype)),  # [B, T, K, d]
                self.register_proj(registers.to(dtype)),  # [B, T, 17, d]
                self.patch_proj(patches.to(dtype)),  # [B, T, P, d]
            ],
            2,
        )  # [B, T, S, d]
        tokens = tokens + self.within_step_pos[None, None] + self.step_pos[None, :steps, None]  # [B, T, S, d]
        x = tokens.flatten(1, 2)  # [B, T*S, d]
        mask = self.mask(steps, x.device)
        for block in self.blocks:
            x = block(x, mask)  # [B, T*S, d]
        x = self.norm(x).view(batch, steps, self.tokens_per_step, -1)  # [B, T, S, d]
        patch_out = x[:, :, self.tokens_per_step - num_patches :]  # [B, T, P, d], the p_t positions
        return self.out(patch_out)  # [B, T, P, D]


def world_model_loss(pred: torch.Tensor, target: torch.Tensor, step_valid: torch.Tensor) -> torch.Tensor:
    """pred, target [B, T, P, D], step_valid bool [B, T] -> scalar L_wm (module docstring's reduction)."""
    error = (pred.float() - target.float()).abs().mean(dim=(2, 3))  # [B, T]
    valid = step_valid.float()  # [B, T]
    steps_per_sample = valid.sum(1)  # [B]
    per_sample = (error * valid).sum(1) / steps_per_sample.clamp(min=1)  # [B]
    has_steps = (steps_per_sample > 0).float()  # [B]
    return (per_sample * has_steps).sum() / has_steps.sum().clamp(min=1)


def valid_steps(is_pad: torch.Tensor) -> torch.Tensor:
    """wm.is_pad bool [B, T+1] -> bool [B, T]: step t is valid when p_t and p_{t+1} are both real."""
    return ~(is_pad[:, :-1] | is_pad[:, 1:])  # [B, T]
