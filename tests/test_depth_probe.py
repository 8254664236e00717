"""The frozen depth decoder of the prediction probe (model.depth_probe): it learns a synthetic depth target
that the tokens encode, and does not when they do not; block-mean downsampling of ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    """The decoder's ops are tiny: intra-op threads only contend (20x slower on a busy 2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _synthetic(n: int, seed: int):
    """Tokens whose cells' log-depths are a fixed linear function of each token (plus noise)."""
    g = torch.Generator().manual_seed(seed)
    grid, cell, dim = (2, 3), 2, 16
    mixing = torch.randn(dim, cell * cell, generator=torch.Generator().manual_seed(99)) * 0.3
    tokens = torch.randn(n, grid[0] * grid[1], dim, generator=g)  # [N, P, D]
    log_depth = tokens @ mixing  # [N, P, s*s]
    cells = log_depth.view(n, *grid, cell, cell).permute(0, 1, 3, 2, 4).reshape(n, grid[0] * cell, -1)
    return tokens, cells.exp(), grid, cell


def test_decoder_learns_a_depth_the_tokens_encode():
    from model.depth_probe import decode, depth_errors, fit_depth_decoder

    tokens, depth, grid, cell = _synthetic(512, 0)
    depth[0, 0, 0] = float("nan")  # ignored pixels do not break training
    decoder = fit_depth_decoder(tokens, depth, grid, cell, steps=300, seed=0, hidden=64)
    test_tokens, test_depth, _, _ = _synthetic(128, 1)  # held out
    got = depth_errors(decode(decoder, test_tokens), test_depth.numpy())
    assert got is not None and got["abs_rel"] < 0.05 and got["delta_1.25"] > 0.98
    # shuffled tokens carry nothing about their depth maps: the same decoder fails on them
    shuffled = depth_errors(decode(decoder, test_tokens[torch.randperm(128)]), test_depth.numpy())
    assert shuffled is not None and shuffled["abs_rel"] > 4 * got["abs_rel"]
    short = [fit_depth_decoder(tokens, depth, grid, cell, steps=20, seed=3, hidden=64) for _ in range(2)]
    assert all(torch.equal(a, b) for a, b in zip(*(d.parameters() for d in short), strict=True))  # seeded


def test_downsampling_ignores_missing_pixels():
    from model.depth_probe import downsample_depth

    depth = np.array([[1.0, 3.0, np.nan, np.nan], [1.0, 3.0, np.nan, 4.0]], np.float32)
    got = downsample_depth(depth, (1, 2))
    np.testing.assert_array_equal(got, np.float32([[2.0, 4.0]]))
    assert np.isnan(downsample_depth(np.full((2, 2), np.nan), (1, 1))).all()


def test_world_model_predictions_are_what_l_wm_scores():
    """The probe's 'pred' / 'real' tokens are the composed model's own L_wm pair: their error, reduced as the
    paper's loss (written out here), equals the loss_wm the model reports for the same batch."""
    from test_model_gwm_vla import T, make_batch, make_model

    from model.depth_probe import world_model_predictions

    model = make_model(wm_loss_weight=0.1).eval()
    batch = make_batch(batch=3, seed=5)
    batch["wm.is_pad"][2, T] = True  # sample 2's last step is padding
    got = world_model_predictions(model, batch)
    assert torch.equal(got["real"], batch["wm.patch_tokens"][:, 1:]) and torch.equal(
        got["copy"], batch["wm.patch_tokens"][:, :T]
    )
    assert got["valid"][2].tolist() == [True] * (T - 1) + [False] and got["valid"][:2].all()
    per_sample = [
        np.mean(
            [
                (got["pred"][b, t] - got["real"][b, t]).abs().mean().item()
                for t in range(T)
                if got["valid"][b, t]
            ]
        )
        for b in range(3)
    ]
    torch.manual_seed(0)
    _, metrics = model(batch)
    assert metrics["loss_wm"].item() == pytest.approx(float(np.mean(per_sample)), rel=1e-5)
