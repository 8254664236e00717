"""torch.compile of the hot paths equals eager: the world model's and the action head's blocks (forward and
gradients), the trainer's recipe switches (which blocks they compile, the losses they give) and `cache-vggt
--compile` on the VGGT-Omega aggregator (the parity fixture's reduced official model).

Backend: aot_eager (dynamo's graph capture + AOTAutograd's forward/backward graphs, run by eager ops). Inductor
would generate and build C++ kernels on this CPU: one tiny world model took ~6 min to compile here (2 shared
cores), far over a CI test's budget; benchmarks/device_suite.py compiles with inductor on a GPU and reports
its difference to eager. Tolerance (fp32): outputs within 1e-5 absolute + 1e-5 relative, gradients within
1e-5 absolute + 1e-4 relative (graph capture may reassociate a reduction; nothing else may change).
"""

from __future__ import annotations

import copy
import shutil

import pytest
import torch
from conftest import cache_vggt, ingest_libero
from train_support import StandIn, SyntheticCache, make_dataset, standin_config

from model.action_head import FlowMatchingActionHead
from model.compile import block_lists, compile_blocks
from model.configs import ActionHeadConfig, WorldModelConfig
from model.world_model import LatentWorldModel
from pipeline.cache import TokenCache
from pipeline.dataset import ShardedDataset
from train.metrics import read_metrics
from train.trainer import run

BACKEND = "aot_eager"
OUT_TOL = {"atol": 1e-5, "rtol": 1e-5}
GRAD_TOL = {"atol": 1e-5, "rtol": 1e-4}


def grads(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}


def test_world_model_blocks_compiled_equal_eager():
    torch.manual_seed(0)
    cfg = WorldModelConfig(depth=2, width=16, heads=2, token_dim=8, num_patches=4, attention="sdpa")
    eager = LatentWorldModel(cfg, action_width=6, queries_per_step=2, horizon=3)
    compiled = copy.deepcopy(eager)
    assert compile_blocks(compiled, BACKEND) == 2
    g = torch.Generator().manual_seed(1)
    actions, registers, patches = (
        torch.randn(2, 3, 2, 6, generator=g),
        torch.randn(2, 3, 17, 8, generator=g),
        torch.randn(2, 3, 4, 8, generator=g),
    )
    outs = []
    for model in (eager, compiled):
        out = model(actions, registers, patches)  # [B, T, P, D]
        (out.square().mean() + out.mean()).backward()
        outs.append(out.detach())
    torch.testing.assert_close(outs[1], outs[0], **OUT_TOL)
    a, b = grads(eager), grads(compiled)
    assert a.keys() == b.keys() and len(a) == len(list(eager.parameters()))
    for name in a:
        torch.testing.assert_close(b[name], a[name], **GRAD_TOL, msg=name)


def test_action_head_blocks_compiled_equal_eager():
    """The flow-matching loss (fixed noise and gamma) with its gradients, and the Euler sampler."""
    torch.manual_seed(0)
    head = FlowMatchingActionHead(ActionHeadConfig(depth=2, width=16, heads=2), 8, 5, 2, 4)
    compiled = copy.deepcopy(head)
    assert compile_blocks(compiled, BACKEND) == 2
    g = torch.Generator().manual_seed(2)
    actions, cond, state = (
        torch.randn(3, 4, 2, generator=g),
        torch.randn(3, 6, 8, generator=g),
        torch.randn(3, 5, generator=g),
    )
    is_pad = torch.tensor([[False] * 4, [False, False, True, True], [False] * 4])
    noise, gamma = torch.randn(3, 4, 2, generator=g), torch.rand(3, generator=g)
    losses = []
    for model in (head, compiled):
        loss = model.loss(actions, is_pad, cond, state, noise=noise, gamma=gamma)
        loss.backward()
        losses.append(loss.detach())
    torch.testing.assert_close(losses[1], losses[0], **OUT_TOL)
    a, b = grads(head), grads(compiled)
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(b[name], a[name], **GRAD_TOL, msg=name)
    start = torch.randn(3, 4, 2, generator=g)
    torch.testing.assert_close(
        compiled.sample(cond, state, noise=start), head.sample(cond, state, noise=start), **OUT_TOL
    )


def test_recipe_switches_compile_those_blocks_and_keep_the_losses(tmp_path):
    """parallel.compile_world_model / compile_action_head compile exactly those blocks; 3 training steps (world-
    model loss on) give the eager run's losses within the tolerance."""
    ds = make_dataset(tmp_path)
    models: list[StandIn] = []

    def factory(cfg, stats):
        models.append(StandIn(cfg, stats))
        return models[-1]

    base = ["--steps=3", "--checkpoint.interval=3"]
    wm = standin_config(ds, tmp_path / "eager").model.world_model
    caches = [SyntheticCache(ShardedDataset(str(ds)).lengths, wm.num_patches, wm.token_dim)]  # L_wm on
    run(standin_config(ds, tmp_path / "eager", *base), factory, caches)
    switches = [
        "--parallel.compile_world_model=true",
        "--parallel.compile_action_head=true",
        f"--parallel.compile_backend={BACKEND}",
    ]
    run(standin_config(ds, tmp_path / "compiled", *base, *switches), factory, caches)
    compiled = {
        name: [block._compiled_call_impl is not None for block in blocks]
        for name, blocks in block_lists(models[-1])
    }
    assert compiled == {
        "vlm_tower.blocks": [False] * 2,
        "action_head.blocks": [True] * 2,
        "world_model.blocks": [True],
    }
    eager_losses = [r["loss"] for r in read_metrics(tmp_path / "eager") if "loss" in r]
    compiled_losses = [r["loss"] for r in read_metrics(tmp_path / "compiled") if "loss" in r]
    assert len(eager_losses) == 3
    torch.testing.assert_close(torch.tensor(compiled_losses), torch.tensor(eager_losses), **OUT_TOL)


def test_cache_vggt_compile_gives_the_eager_tokens(tmp_path):
    """`cache-vggt --compile` on a copy of the dataset: every cached token within the tolerance of the eager
    cache's, stored fp16 (the values as computed, rounded once); the cache id is the same (not content).
    Two episodes of 4 frames, 4 timesteps per batch: one input shape, so each block kind compiles once."""

    dataset = ingest_libero(tmp_path / "ds", [4, 4])
    other = tmp_path / "compiled_ds"
    shutil.copytree(dataset, other)
    eager_dir = cache_vggt(dataset, "--batch-timesteps", "4", "--dtype", "fp16")
    compiled_dir = cache_vggt(
        other, "--batch-timesteps", "4", "--dtype", "fp16", "--compile", "--compile-backend", BACKEND
    )
    assert eager_dir.name == compiled_dir.name
    eager, compiled = (
        TokenCache(ShardedDataset(str(dataset)), eager_dir.name),
        TokenCache(ShardedDataset(str(other)), compiled_dir.name),
    )
    for episode, length in enumerate(ShardedDataset(str(dataset)).lengths):
        a, b = (
            eager.read_window(episode, 0, int(length) - 1),
            compiled.read_window(episode, 0, int(length) - 1),
        )
        for key in ("wm.patch_tokens", "wm.register_tokens"):
            # one fp16 rounding of values that agree to 1e-5 can differ by one fp16 step (2^-10 relative)
            torch.testing.assert_close(b[key].float(), a[key].float(), atol=1e-4, rtol=2**-9, msg=key)


@pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA device (FlexAttention's compiled path)"
)
def test_world_model_flex_block_mask_compiled_on_cuda_equals_sdpa():
    """On CUDA the world model's default backend is FlexAttention with a block mask built by a compiled
    function; its output equals the SDPA boolean-mask path (fp32, the kernels' own rounding)."""
    torch.manual_seed(0)
    cfg = WorldModelConfig(depth=2, width=64, heads=2, token_dim=8, num_patches=16, attention="flex")
    flex = LatentWorldModel(cfg, action_width=6, queries_per_step=2, horizon=8).cuda()
    sdpa = copy.deepcopy(flex)
    sdpa.cfg = WorldModelConfig(**{**cfg.__dict__, "attention": "sdpa"})
    g = torch.Generator(device="cuda").manual_seed(1)
    inputs = (
        torch.randn(2, 8, 2, 6, device="cuda", generator=g),
        torch.randn(2, 8, 17, 8, device="cuda", generator=g),
        torch.randn(2, 8, 16, 8, device="cuda", generator=g),
    )
    mask = flex.mask(8, torch.device("cuda"))
    assert type(mask).__name__ == "BlockMask"
    torch.testing.assert_close(flex(*inputs), sdpa(*inputs), atol=1e-4, rtol=1e-4)
