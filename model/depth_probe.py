"""Reading the world model's predictions as geometry: a small depth decoder trained (then frozen) on cached
target-view patch tokens -> ground-truth depth, applied to (a) the real next-step tokens, (b) the world
model's predicted next-step tokens and (c) the copy-last-frame baseline (the tokens of step t).

The gap between (b) and (a), and (b) vs (c), measures how much geometry the world model predicts: if (b) is no
better than (c), the prediction carries no more depth than repeating the last frame. `benchmarks/
bench_geometry_probe.py` runs it on LIBERO demos re-rendered with the simulator's depth.

The decoder is a per-patch readout (a linear probe with one hidden layer): the tokens standardised per channel
with the training set's statistics, an MLP, then each patch
token becomes the s x s log-depths of its cell (pixel shuffle). It mixes no information across patches, so it
reads what each token holds. Trained with L1 on log-depth (metric ground truth), evaluated with the probe's
AbsRel / delta < 1.25 after median scaling (`depth_errors`, which `pipeline probe` reports too).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn


class DepthDecoder(nn.Module):
    """Patch tokens [B, P, D] on a (gh, gw) grid -> depth [B, gh * s, gw * s] (metres, > 0)."""

    mean: Tensor
    std: Tensor

    def __init__(self, token_dim: int, grid: tuple[int, int], cell: int = 4, hidden: int = 256) -> None:
        super().__init__()
        self.grid, self.cell = grid, cell
        # per-channel standardisation with the training tokens' statistics (set by fit_depth_decoder)
        self.register_buffer("mean", torch.zeros(token_dim))
        self.register_buffer("std", torch.ones(token_dim))
        self.mlp = nn.Sequential(nn.Linear(token_dim, hidden), nn.GELU(), nn.Linear(hidden, cell * cell))

    def forward(self, tokens: Tensor) -> Tensor:
        batch, patches, _ = tokens.shape
        gh, gw = self.grid
        if patches != gh * gw:
            raise ValueError(f"expected {gh}x{gw} = {gh * gw} patch tokens, got {patches}")
        log_depth = self.mlp((tokens.float() - self.mean) / self.std)  # [B, P, s*s]
        cells = log_depth.view(batch, gh, gw, self.cell, self.cell)  # [B, gh, gw, s, s]
        return (
            cells.permute(0, 1, 3, 2, 4).reshape(batch, gh * self.cell, gw * self.cell).exp()
        )  # [B, H', W']


def downsample_depth(depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """[..., H, W] metres (NaN = none) -> [..., h, w], the mean of each block's valid pixels (NaN if none);
    H, W must be multiples of h, w."""
    *lead, height, width = depth.shape
    h, w = shape
    if height % h or width % w:
        raise ValueError(f"depth {height}x{width} is not a multiple of {h}x{w}")
    blocks = depth.reshape(*lead, h, height // h, w, width // w)
    finite = np.isfinite(blocks)
    count = finite.sum(axis=(-3, -1))
    total = np.where(finite, blocks, 0.0).sum(axis=(-3, -1))
    return np.where(count > 0, total / np.maximum(count, 1), np.nan).astype(np.float32)


def fit_depth_decoder(
    tokens: Tensor,
    depth: Tensor,
    grid: tuple[int, int],
    cell: int,
    steps: int = 2000,
    batch_size: int = 64,
    lr: float = 3e-3,
    seed: int = 0,
    hidden: int = 256,
) -> DepthDecoder:
    """Train a DepthDecoder on tokens [N, P, D] -> depth [N, gh * cell, gw * cell] (metres, NaN = ignored) with
    L1 on log-depth, AdamW and a cosine schedule; returns it frozen in eval mode. Deterministic for a seed."""
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    decoder = DepthDecoder(tokens.shape[-1], grid, cell, hidden)
    flat = tokens.float().reshape(-1, tokens.shape[-1])
    decoder.mean.copy_(flat.mean(0))
    decoder.std.copy_(flat.std(0).clamp(min=1e-6))
    optimizer = torch.optim.AdamW(decoder.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    target = depth.float().log()  # [N, H', W'], NaN where no depth
    valid = torch.isfinite(target)
    for _ in range(steps):
        pick = torch.randint(0, tokens.shape[0], (batch_size,), generator=generator)
        pred = decoder(tokens[pick]).log()  # [b, H', W']
        mask = valid[pick]
        loss = (pred - torch.nan_to_num(target[pick]))[mask].abs().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
    decoder.requires_grad_(False)
    return decoder.eval()


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float] | None:
    """AbsRel and delta < 1.25 of `pred` against `gt` (same shape, metres; NaN = no ground truth) after
    median scale alignment (VGGT-Omega's depth is up to scale): s = median(gt) / median(pred) over the pixels
    where both are finite and positive. None when no pixel is valid."""
    valid = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    if not valid.any():
        return None
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    p = p * (np.median(g) / np.median(p))
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "delta_1.25": float(np.mean(ratio < 1.25)),
        "pixels": int(valid.sum()),
    }


@torch.no_grad()
def decode(decoder: DepthDecoder, tokens: Tensor, batch_size: int = 256) -> np.ndarray:
    """tokens [N, P, D] -> depth float32 [N, H', W'] (numpy)."""
    parts: Iterable[Tensor] = (decoder(tokens[i : i + batch_size]) for i in range(0, len(tokens), batch_size))
    return torch.cat(list(parts)).numpy().astype(np.float32)


@torch.no_grad()
def world_model_predictions(model: Any, batch: Mapping[str, Any]) -> dict[str, Tensor]:
    """The three token sets the probe decodes, for a batch of training windows with the cache attached
    (a `model.gwm_vla.GWMVLA` in eval mode): 'pred' p_hat_{t+1..t+T} [B, T, P, D] (the world model from the
    latent actions and p_t.., r_t.., teacher-forced exactly as L_wm), 'real' p_{t+1..t+T}, 'copy' p_{t..t+T-1}
    (the copy-last-frame baseline of each next step) and 'valid' bool [B, T] (both steps real)."""
    from model.world_model import valid_steps

    latent, _ = model.encode(batch)  # [B, T, K, H]
    wm = model.world_model_targets(batch)
    if wm is None:
        raise KeyError("the batch has no world-model cache keys (wm.patch_tokens, ...): attach the cache")
    patches, registers = wm["patch_tokens"], wm["register_tokens"]  # [B, T+1, P, D], [B, T, 17, D]
    steps = latent.shape[1]
    pred = model.world_model(latent, registers, patches[:, :steps])  # [B, T, P, D]
    return {
        "pred": pred.float(),
        "real": patches[:, 1:].float(),
        "copy": patches[:, :steps].float(),
        "valid": valid_steps(wm["is_pad"].bool()),
    }
