"""Device suite: the paper-scale numbers on one GPU (H100 / H200) in one command of at most 8 minutes.

Cases, in this order (each in a fresh process, so a crash or an out-of-memory stays in its own row and every
peak memory is that case's; when the suite's time budget is spent, the rest say so):
- `loader`: windows/s of the trainer's loader at the paper recipe's per-rank batch (paper_pretrain_droid: 32) on
  DROID-shaped data (three 180x320 JPEG views; benchmarks/bench_loader_cpu.py builds it), JPEGs decoded on the
  CPU in the main process, on the CPU in the recipe's 8 DataLoader workers, and on the GPU (nvJPEG,
  `data.decode_device=cuda`).
- `vggt`: the 1B VGGT-Omega aggregator at its real size (random init, or `--vggt-checkpoint`) in bf16: the
  aggregator forward on 16 timesteps x 3 views, and `pipeline cache-vggt` end to end (reading, preprocessing,
  encoding, writing) over the DROID-shaped dataset, eager and with `--compile` (inductor); cached frames/s and
  peak memory. Beside it the official vggt-omega code's forward on the same input when `VGGT_OMEGA_SRC` names
  a checkout of facebookresearch/vggt-omega.
- `latency`: action-chunk latency of the paper-size policy (Qwen3-VL-2B at its exact size, random init, built
  from its config offline; bf16; batch 1; `predict_action_chunk` on three 180x320 views), eager.
- `train_eager`, `train_compiled`: the paper model's training step (forward, backward, clipping, fused AdamW)
  as the trainer wraps it for paper_pretrain_droid (activation checkpointing -> torch.compile per block ->
  FSDP2 with bf16 parameters / fp32 reductions, on a 1-rank process group), on a synthetic batch of the
  recipe's batch size with a VGGT cache's tokens: samples/s, MFU (model FLOPs counted by
  torch.utils.flop_counter on one un-wrapped step, recomputation not counted, over the GPU's dense bf16 peak)
  and peak memory.
- `latency_compiled`: the latency case with every block compiled.

`--dry-run` runs every case at tiny sizes on the CPU in this process (tiny GWM-VLA, the embedded VGGT-Omega,
a few windows; compiled rows use torch.compile's "eager" backend) and writes nothing: a test runs it, so the
suite keeps working while no GPU is lent. Without a GPU and without `--dry-run` every GPU row says why it was
not measured. Each run on a device adds a dated section to docs/benchmarks.md naming the device.

    uv run python benchmarks/device_suite.py [--vggt-checkpoint ckpts/vggt_omega_1b_512.pt] [--cases loader vggt]
    VGGT_OMEGA_SRC=~/src/vggt-omega uv run python benchmarks/device_suite.py   # + the official code's row
    uv run python benchmarks/device_suite.py --dry-run                          # tiny, CPU, seconds
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from harness import REPO, machine_lines, md_table, median, write_dated_section

from common.typed_cli import parse

CASES = ("loader", "vggt", "latency", "train_eager", "train_compiled", "latency_compiled")
CaseName = Literal["loader", "vggt", "latency", "train_eager", "train_compiled", "latency_compiled"]
# dense bf16 peak FLOP/s by device name (NVIDIA datasheets); the first matching entry wins
PEAK_BF16_TFLOPS = (("H200", 989.4), ("H100 NVL", 835.0), ("H100 PCIe", 756.0), ("H100", 989.4))
# seconds a case is given at most (the suite's budget caps the sum); estimates for one H100
CASE_LIMIT_S = {
    "loader": 60,
    "vggt": 150,
    "latency": 60,
    "train_eager": 90,
    "train_compiled": 210,
    "latency_compiled": 150,
}
NOT_LENT = "not measured: no CUDA device (no GPU was lent to this run)"
DRY_NO_COMPILE = "skipped in --dry-run: no compilation (graph capture alone outlasts the dry run; tests/test_compile.py checks compiled blocks against eager)"
DROID_VIEWS, DROID_H, DROID_W = 3, 180, 320


@dataclasses.dataclass
class SuiteOptions:
    __doc__ = __doc__.splitlines()[0]
    dry_run: bool = False
    """every case at tiny sizes on the CPU, in this process, in seconds; prints, writes nothing"""
    cases: tuple[CaseName, ...] = CASES
    """cases to run, in this order"""
    vggt_checkpoint: str | None = None
    """VGGT-Omega-1B checkpoint for the vggt case (default: the real architecture, random init)"""
    vggt_resolution: int = 256
    """cache-vggt token budget side: 180x320 frames -> 192x336 px, 252 patches (the paper model's P = 256)"""
    batch_timesteps: int = 16
    """timesteps per VGGT forward (cache-vggt's default)"""
    batch_size: int | None = None
    """per-rank batch of the loader and training cases (default: the paper_pretrain_droid recipe's)"""
    steps: int = 5
    """timed training steps / VGGT forwards per row (after warm-up)"""
    calls: int = 20
    """timed predict_action_chunk calls per latency row (after 3 warm-up calls)"""
    peak_tflops: float | None = None
    """dense bf16 peak of the GPU for MFU (default: from the device name, H100 / H200)"""
    budget_s: float = 480.0
    """the suite's wall-clock budget: a case that cannot get its time limit within it is not started"""
    work: str | None = None
    """work directory (default: a temporary one, removed after)"""
    no_doc: bool = False
    """print only; do not add a section to docs/benchmarks.md"""
    case: CaseName | None = None
    """internal: run this one case in this process and write its rows to --result"""
    result: str | None = None
    """internal: the JSON file of --case"""


def parse_args() -> SuiteOptions:
    return parse(SuiteOptions, sys.argv[1:], prog="benchmarks/device_suite.py")


@dataclasses.dataclass
class Context:
    """What the cases share: options, work directory, the DROID-shaped dataset, the device."""

    opts: SuiteOptions
    work: Path
    dataset: Path
    device: torch.device

    @property
    def dry(self) -> bool:
        return self.opts.dry_run

    def batch_size(self) -> int:
        from train.recipes import paper_pretrain_droid

        if self.opts.batch_size:
            return self.opts.batch_size
        return 2 if self.dry else paper_pretrain_droid().data.batch_size

    def resolution(self) -> int:
        return 64 if self.dry else self.opts.vggt_resolution

    def backend(self) -> str:
        return "eager" if self.dry else "inductor"  # inductor's C++ build on a CPU takes minutes

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def reset_peak(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)

    def peak_gib(self) -> float | None:
        return torch.cuda.max_memory_allocated(self.device) / 2**30 if self.device.type == "cuda" else None


def row(
    case: str, setting: str, result: str, peak_gib: float | None = None, note: str = ""
) -> dict[str, Any]:
    return {"case": case, "setting": setting, "result": result, "peak_gib": peak_gib, "note": note}


def timed(fn: Callable[[], object], ctx: Context, n: int) -> list[float]:
    """Seconds of each of n calls of fn, the device synchronised around each."""
    out = []
    for _ in range(n):
        ctx.sync()
        start = time.perf_counter()
        fn()
        ctx.sync()
        out.append(time.perf_counter() - start)
    return out


def spread_ms(seconds: list[float]) -> str:
    ms = [s * 1e3 for s in seconds]
    return f"median {median(ms):,.1f} ms (min {min(ms):,.1f}, max {max(ms):,.1f}, n={len(ms)})"


# ---- loader -------------------------------------------------------------------------------------------------


def case_loader(ctx: Context) -> list[dict[str, Any]]:
    from pipeline.loader import WindowDataset, window_loader
    from train.recipes import paper_pretrain_droid

    batch = ctx.batch_size()
    workers = 1 if ctx.dry else paper_pretrain_droid().data.num_workers
    seconds, rows = (0.0 if ctx.dry else 5.0), []
    settings = [
        ("CPU decode (simplejpeg), main process", "cpu", 0),
        (f"CPU decode, {workers} workers", "cpu", workers),
    ]
    settings.append(("nvJPEG on the GPU (decode_device=cuda), main process", "cuda", 0))
    for label, decode, num_workers in settings:
        setting = f"{label}, batch {batch}"
        if not torch.cuda.is_available() and (decode == "cuda" or not ctx.dry):
            # the CPU rows too: they measure a GPU node's CPU, not whatever machine runs the suite without one
            rows.append(
                row("loader", setting, "skipped: no CUDA device (--dry-run)" if ctx.dry else NOT_LENT)
            )
            continue
        ds = WindowDataset(str(ctx.dataset), horizon=8, decode_device=decode)
        sampler = torch.utils.data.RandomSampler(
            ds, replacement=True, num_samples=10**7, generator=torch.Generator().manual_seed(0)
        )
        it = iter(window_loader(ds, sampler, batch, num_workers=num_workers))
        for _ in range(2 * max(num_workers, 1)):
            next(it)
        ctx.reset_peak()
        batches, start = 0, time.perf_counter()
        while batches < 2 or time.perf_counter() - start < seconds:
            next(it)
            batches += 1
        ctx.sync()
        rate = batches * batch / (time.perf_counter() - start)
        del it
        rows.append(
            row("loader", setting, f"{rate:,.0f} windows/s", ctx.peak_gib() if decode == "cuda" else None)
        )
    return rows


# ---- VGGT-Omega -----------------------------------------------------------------------------------------------


def vggt_model(ctx: Context):
    """(aggregator, what it is): the checkpoint's, else the 1B architecture with random init (embedded size
    with --dry-run)."""
    from model.vggt_omega.aggregator import Aggregator
    from model.vggt_omega.checkpoint import load_aggregator
    from model.vggt_omega.config import AggregatorConfig
    from model.vggt_omega.embedded import embedded_config

    if ctx.opts.vggt_checkpoint:
        return load_aggregator(ctx.opts.vggt_checkpoint, device=ctx.device), ctx.opts.vggt_checkpoint
    torch.manual_seed(0)
    config = embedded_config() if ctx.dry else AggregatorConfig()
    with torch.device(ctx.device):
        model = Aggregator(config)
    model.requires_grad_(False)
    params = sum(p.numel() for p in model.parameters())
    return (
        model.eval(),
        f"{'embedded size' if ctx.dry else '1B architecture'}, random init ({params / 1e6:,.0f} M params)",
    )


def vggt_images(ctx: Context) -> torch.Tensor:
    from model.vggt_omega.preprocess import preprocessed_shape

    height, width = preprocessed_shape(DROID_H, DROID_W, ctx.resolution())
    steps = 2 if ctx.dry else ctx.opts.batch_timesteps
    g = torch.Generator().manual_seed(0)
    return torch.rand(steps, DROID_VIEWS, 3, height, width, generator=g).to(ctx.device)  # [B, S, 3, H, W]


def cache_run(ctx: Context, encoder, name: str) -> tuple[float, float | None]:
    """(cached frames/s, peak GiB) of `pipeline cache-vggt` over a fresh copy of the dataset, with `encoder`
    injected (run_cache_vggt's encoder argument); a warm-up run on another copy first (compilation)."""
    from pipeline.cache import CacheOptions, run_cache_vggt
    from pipeline.dataset import ShardedDataset

    names = ctx.work / "random_init_vggt.txt"  # names the cache of an injected encoder (its sha256 only)
    names.write_text(f"{ctx.opts.vggt_checkpoint or 'random init, seed 0'}\n")
    frames = int(ShardedDataset(str(ctx.dataset)).lengths.sum())
    result = (0.0, None)
    for attempt in ("timed",) if ctx.dry else ("warm", "timed"):
        copy = ctx.work / f"cache_{abs(hash(name))}_{attempt}"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(ctx.dataset, copy)
        args = CacheOptions(
            dataset=str(copy),
            checkpoint=str(names),
            target_view="wrist",
            resolution=ctx.resolution(),
            batch_timesteps=ctx.opts.batch_timesteps,
            device=ctx.device.type,
            precision="bf16",
            no_progress=True,
        )
        ctx.reset_peak()
        start = time.perf_counter()
        out = run_cache_vggt(args, encoder)
        ctx.sync()
        if not out["complete"]:
            raise RuntimeError(f"cache-vggt did not complete: {out}")
        result = (frames / (time.perf_counter() - start), ctx.peak_gib())
        shutil.rmtree(copy, ignore_errors=True)
    return result


def case_vggt(ctx: Context) -> list[dict[str, Any]]:
    from model.compile import compile_blocks

    if not torch.cuda.is_available() and not ctx.dry:
        setting = "1B VGGT-Omega in bf16: aggregator forward and `pipeline cache-vggt` end to end, eager and compiled"
        return [
            row("vggt", setting, NOT_LENT, note="with VGGT_OMEGA_SRC: the official code's forward beside it")
        ]
    model, what = vggt_model(ctx)
    images = vggt_images(ctx)  # [B, S, 3, H, W]
    rows = vggt_rows(ctx, model, f"{what}, bf16, eager", images)
    label = f"{what}, bf16, compiled ({ctx.backend()})"
    if ctx.dry:
        rows.append(row("vggt", label, DRY_NO_COMPILE))
    else:
        compile_blocks(model, ctx.backend())
        rows += vggt_rows(ctx, model, label, images, warm=2)
    model.cpu()  # the official model's peak memory is its own
    rows.append(official_vggt_row(ctx, images))
    return rows


def vggt_rows(ctx: Context, model, label: str, images: torch.Tensor, warm: int = 1) -> list[dict[str, Any]]:
    """The aggregator forward (encode_timesteps, the cache's call) and `pipeline cache-vggt` end to end."""
    from model.vggt_omega.encode import encode_timesteps
    from pipeline.cache import Encoder

    steps, views, _, height, width = images.shape
    last = model.config.depth - 1
    shape = (
        f"{steps} timesteps x {views} views of {height}x{width} px (180x320 at resolution {ctx.resolution()})"
    )

    def forward() -> None:
        encode_timesteps(model, images, last, 0, torch.bfloat16)

    timed(forward, ctx, warm)
    ctx.reset_peak()
    rate = steps / median(timed(forward, ctx, 1 if ctx.dry else ctx.opts.steps))
    out = [
        row(
            "vggt",
            f"aggregator forward, {label}, {shape}",
            f"{rate:,.1f} timesteps/s ({rate * views:,.1f} images/s)",
            ctx.peak_gib(),
        )
    ]
    encoder = Encoder(lambda x, layer: encode_timesteps(model, x, layer, 0, torch.bfloat16), last + 1, 16)
    rate, peak = cache_run(ctx, encoder, label)
    out.append(
        row(
            "vggt",
            f"`pipeline cache-vggt` end to end, {label}, DROID-shaped dataset",
            f"{rate:,.1f} cached frames/s",
            peak,
        )
    )
    return out


def official_vggt_row(ctx: Context, images: torch.Tensor) -> dict[str, Any]:
    """The official vggt-omega Aggregator's forward on the same images in bf16 autocast, from VGGT_OMEGA_SRC."""
    setting = "official vggt-omega Aggregator forward, 1B architecture, random init, bf16 autocast"
    src = os.environ.get("VGGT_OMEGA_SRC")
    if not src:
        return row(
            "vggt", setting, "skipped: VGGT_OMEGA_SRC is not set (a checkout of facebookresearch/vggt-omega)"
        )
    if ctx.dry:
        return row(
            "vggt", setting, "skipped in --dry-run: the official constructor hard-codes the ViT-L backbone"
        )
    sys.path.insert(0, src)
    try:
        from vggt_omega.models.aggregator import (
            Aggregator as Official,
        )  # the official code, not this project's

        torch.manual_seed(0)
        with torch.device(ctx.device):
            official = Official()
        official.eval().requires_grad_(False)
    except Exception as e:  # any failure of foreign code is reported in its row, not raised
        return row(
            "vggt",
            setting,
            f"skipped: could not build the official Aggregator from {src}: {type(e).__name__}: {e}",
        )

    def forward() -> None:
        with torch.inference_mode(), torch.autocast(ctx.device.type, dtype=torch.bfloat16):
            official(images)

    timed(forward, ctx, 1)
    ctx.reset_peak()
    times = timed(forward, ctx, ctx.opts.steps)
    rate = images.shape[0] / median(times)
    return row(
        "vggt",
        setting,
        f"{rate:,.1f} timesteps/s ({rate * images.shape[1]:,.1f} images/s)",
        ctx.peak_gib(),
        f"from {src}",
    )


# ---- the paper model: latency and training step ---------------------------------------------------------------


def paper_model_config(ctx: Context, dtype: str):
    from model.configs import paper_config, tiny_config

    cfg = tiny_config() if ctx.dry else paper_config()
    cfg.state_dim, cfg.action_dim, cfg.dtype = 8, 8, dtype  # DROID ingest defaults (paper_pretrain_droid)
    return cfg


def stats_for(cfg) -> dict[str, Any]:
    out = {}
    for key, dim in (("observation.state", cfg.state_dim), ("action", cfg.action_dim)):
        out[key] = {"mean": [0.0] * dim, "std": [1.0] * dim, "q01": [-2.0] * dim, "q99": [2.0] * dim}
    return out


def droid_observation(seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    obs: dict[str, Any] = {
        f"observation.images.{v}": rng.integers(0, 256, (DROID_H, DROID_W, 3), dtype=np.uint8)
        for v in ("exterior_1_left", "exterior_2_left", "wrist_left")
    }
    obs["observation.state"] = rng.standard_normal(8).astype(np.float32)
    obs["task"] = "put the marker in the bowl"
    return obs


def case_latency(ctx: Context, compiled: bool) -> list[dict[str, Any]]:
    from model.compile import compile_blocks
    from model.gwm_vla import GWMVLA

    name = "latency_compiled" if compiled else "latency"
    setting = f"{'tiny' if ctx.dry else 'paper-size'} policy, bf16, batch 1, 3 views 180x320, {'compiled (' + ctx.backend() + ')' if compiled else 'eager'}"
    if not torch.cuda.is_available() and not ctx.dry:
        return [row(name, setting, NOT_LENT)]
    if compiled and ctx.dry:
        return [row(name, setting, DRY_NO_COMPILE)]
    cfg = paper_model_config(ctx, "bfloat16")
    torch.manual_seed(0)
    with torch.device(ctx.device):
        model = GWMVLA(cfg, stats_for(cfg)).eval()
    if compiled:
        compile_blocks(model, ctx.backend())
    model.reset(seed=0)
    obs = droid_observation()
    timed(lambda: model.predict_action_chunk(obs), ctx, 1 if ctx.dry else 3)
    ctx.reset_peak()
    times = timed(lambda: model.predict_action_chunk(obs), ctx, 1 if ctx.dry else ctx.opts.calls)
    steps = cfg.action_head.num_inference_steps
    return [
        row(
            name,
            setting,
            spread_ms(times),
            ctx.peak_gib(),
            f"one chunk of T={cfg.horizon}, {steps} Euler steps",
        )
    ]


def synthetic_batch(cfg, batch: int) -> dict[str, Any]:
    """A training batch as the loader gives it (CPU tensors; docs/design.md "A training window"), with a cache."""
    g = torch.Generator().manual_seed(0)
    wm, steps = cfg.world_model, cfg.horizon
    out: dict[str, Any] = {
        f"observation.images.{v}": torch.randint(
            0, 256, (batch, DROID_H, DROID_W, 3), dtype=torch.uint8, generator=g
        )
        for v in ("exterior_1_left", "exterior_2_left", "wrist_left")
    }
    out["observation.state"] = torch.randn(batch, cfg.state_dim, generator=g)
    out["action"] = torch.randn(batch, steps, cfg.action_dim, generator=g)
    out["action_is_pad"] = torch.zeros(batch, steps, dtype=torch.bool)
    out["task"] = ["put the marker in the bowl"] * batch
    out["wm.patch_tokens"] = torch.randn(
        batch, steps + 1, wm.num_patches, wm.token_dim, generator=g
    ).bfloat16()
    out["wm.register_tokens"] = torch.randn(
        batch, steps, wm.num_registers, wm.token_dim, generator=g
    ).bfloat16()
    out["wm.is_pad"] = torch.zeros(batch, steps + 1, dtype=torch.bool)
    return out


def model_flops(model, cfg, batch: int) -> float:
    """FLOPs of one training step (forward + backward) at `batch`, counted on 2 samples of the un-wrapped model
    (the world model through SDPA, whose FLOPs the counter knows; the block-causal mask counted dense)."""
    from torch.utils.flop_counter import FlopCounterMode

    attention = model.world_model.cfg.attention
    model.world_model.cfg.attention = "sdpa"
    try:
        counter = FlopCounterMode(display=False)
        with counter:
            loss, _ = model(synthetic_batch(cfg, 2))
            loss.backward()
    finally:
        model.world_model.cfg.attention = attention
        model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / 2 * batch


def peak_flops(ctx: Context) -> tuple[float | None, str]:
    if ctx.opts.peak_tflops:
        return ctx.opts.peak_tflops * 1e12, f"--peak-tflops {ctx.opts.peak_tflops:g}"
    if ctx.device.type != "cuda":
        return None, "no peak FLOP/s for a CPU"
    name = torch.cuda.get_device_name(ctx.device)
    for key, tflops in PEAK_BF16_TFLOPS:
        if key in name:
            return tflops * 1e12, f"{name}: dense bf16 peak {tflops:g} TFLOP/s"
    return None, f"no known bf16 peak for {name} (give --peak-tflops)"


@contextlib.contextmanager
def one_rank_group(ctx: Context, name: str):
    """A 1-rank process group (nccl on CUDA, gloo on CPU) so FSDP2 wraps the model as on a cluster."""
    import torch.distributed as dist

    backend = "nccl" if ctx.device.type == "cuda" else "gloo"
    store = ctx.work / f"pg_{name}_{os.getpid()}"
    dist.init_process_group(backend, init_method=f"file://{store}", rank=0, world_size=1)
    try:
        yield
    finally:
        dist.destroy_process_group()


def case_train(ctx: Context, compiled: bool) -> list[dict[str, Any]]:
    from model.gwm_vla import GWMVLA
    from train.distributed import apply_activation_checkpointing, apply_compile, apply_fsdp
    from train.optim import build_optimizer, clip_grad_norm, optimizer_step
    from train.recipes import paper_pretrain_droid

    name = "train_compiled" if compiled else "train_eager"
    recipe = paper_pretrain_droid()
    batch = ctx.batch_size()
    setting = (
        f"{'tiny' if ctx.dry else 'paper'} GWM-VLA step, FSDP2 (bf16 params, fp32 reduce) + activation "
        f"checkpointing, {'compiled (' + ctx.backend() + ')' if compiled else 'eager'}, batch {batch}"
    )
    if not torch.cuda.is_available() and not ctx.dry:
        return [row(name, setting, NOT_LENT)]
    if compiled and ctx.dry:
        return [row(name, setting, DRY_NO_COMPILE)]
    cfg = paper_model_config(ctx, "float32")  # fp32 master weights, bf16 compute through FSDP2 (the recipe)
    torch.manual_seed(0)
    with torch.device(ctx.device):
        model = GWMVLA(cfg, stats_for(cfg)).train()
    flops = model_flops(model, cfg, batch)
    params = sum(p.numel() for p in model.parameters())
    parallel = dataclasses.replace(recipe.parallel, compile=compiled, compile_backend=ctx.backend())
    with one_rank_group(ctx, name):
        apply_activation_checkpointing(model)
        apply_compile(model, parallel)
        apply_fsdp(model, parallel, ctx.device)
        optimizer = build_optimizer(model, recipe.optim)
        data = synthetic_batch(cfg, batch)

        def step() -> None:
            loss, _ = model(data)
            loss.backward()
            norm = clip_grad_norm(model, recipe.optim.grad_clip)
            optimizer_step(optimizer, (~torch.isfinite(norm)).float())
            optimizer.zero_grad(set_to_none=True)

        timed(step, ctx, 0 if ctx.dry else 2)
        ctx.reset_peak()
        times = timed(step, ctx, 1 if ctx.dry else ctx.opts.steps)
    seconds = median(times)
    peak, peak_note = peak_flops(ctx)
    mfu = f", MFU {flops / seconds / peak:.1%}" if peak else ""
    note = f"{params / 1e9:.2f} B params; {flops / 1e12:,.1f} TFLOP per step (model FLOPs); {peak_note}"
    return [
        row(
            name, setting, f"{batch / seconds:,.2f} samples/s ({spread_ms(times)}){mfu}", ctx.peak_gib(), note
        )
    ]


RUNNERS: dict[str, Callable[[Context], list[dict[str, Any]]]] = {
    "loader": case_loader,
    "vggt": case_vggt,
    "latency": lambda ctx: case_latency(ctx, compiled=False),
    "train_eager": lambda ctx: case_train(ctx, compiled=False),
    "train_compiled": lambda ctx: case_train(ctx, compiled=True),
    "latency_compiled": lambda ctx: case_latency(ctx, compiled=True),
}


# ---- the suite ------------------------------------------------------------------------------------------------


def run_in_child(ctx: Context, name: str, limit_s: float) -> list[dict[str, Any]]:
    """The case in a fresh process (`--case`), at most limit_s seconds; its failure becomes its row."""
    result = ctx.work / f"result_{name}.json"
    result.unlink(missing_ok=True)
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--case",
        name,
        "--result",
        str(result),
        "--work",
        str(ctx.work),
    ]
    cmd += sys.argv[1:]  # the suite's own options (the child ignores --work of the parent: given again above)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=limit_s, check=False)
    except subprocess.TimeoutExpired:
        return [row(name, "-", f"not measured: stopped after its {limit_s:.0f} s limit")]
    if proc.returncode != 0 or not result.exists():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return [row(name, "-", f"failed (exit {proc.returncode}): {tail[0][:300]}")]
    return json.loads(result.read_text())


def run_suite(opts: SuiteOptions) -> list[dict[str, Any]]:
    from bench_loader_cpu import make_droid_dataset

    start = time.perf_counter()
    if opts.dry_run:
        torch.set_num_threads(1)  # tiny ops: more intra-op threads only wait for each other
    work = Path(opts.work or tempfile.mkdtemp(prefix="device_suite_"))
    device = torch.device("cuda" if torch.cuda.is_available() and not opts.dry_run else "cpu")
    try:
        measured = opts.dry_run or torch.cuda.is_available()  # else every case says "not measured" at once
        dataset = (
            make_droid_dataset(work, 1 if opts.dry_run else 4, 4 if opts.dry_run else 60)
            if measured
            else work
        )
        ctx = Context(opts, work, dataset, device)
        rows: list[dict[str, Any]] = []
        for name in opts.cases:
            left = opts.budget_s - (time.perf_counter() - start)
            if opts.dry_run:
                print(f"[dry-run] {name}", flush=True)
                rows += RUNNERS[name](ctx)
            elif not torch.cuda.is_available():
                rows += RUNNERS[name](ctx)  # no device: each case returns its "not measured" rows at once
            elif left < min(CASE_LIMIT_S[name], 60):
                rows.append(
                    row(name, "-", f"not measured: the suite's {opts.budget_s:.0f} s budget was spent")
                )
            else:
                print(f"{name}: up to {min(CASE_LIMIT_S[name], left):.0f} s", flush=True)
                rows += run_in_child(ctx, name, min(CASE_LIMIT_S[name], left))
        return rows
    finally:
        if opts.work is None:
            shutil.rmtree(work, ignore_errors=True)


def table(rows: list[dict[str, Any]]) -> str:
    return md_table(
        ["case", "setting", "result", "peak GPU memory", "note"],
        [
            [
                r["case"],
                r["setting"],
                r["result"],
                "-" if r["peak_gib"] is None else f"{r['peak_gib']:.1f} GiB",
                r["note"],
            ]
            for r in rows
        ],
    )


def device_name() -> str:
    if not torch.cuda.is_available():
        return "none (no CUDA device)"
    props = torch.cuda.get_device_properties(0)
    return f"{props.name}, {props.total_memory / 2**30:.0f} GiB, CUDA {torch.version.cuda}"


def main() -> None:
    opts = parse_args()
    if opts.case:  # a child of run_in_child
        from bench_loader_cpu import make_droid_dataset

        work = Path(opts.work or tempfile.mkdtemp())
        ctx = Context(opts, work, make_droid_dataset(work, 4, 60), torch.device("cuda"))
        Path(opts.result or work / "result.json").write_text(json.dumps(RUNNERS[opts.case](ctx)))
        return
    start = time.perf_counter()
    rows = run_suite(opts)
    elapsed = time.perf_counter() - start
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    shown = " ".join(a for a in sys.argv[1:] if not a.startswith("--work")).strip()
    body = "\n".join(
        [
            f"Script: `uv run python benchmarks/device_suite.py{' ' + shown if shown else ''}` ({stamp}), {elapsed:.0f} s",
            "",
            f"- device: {device_name()}",
            *machine_lines(),
            f"- VGGT-Omega: {opts.vggt_checkpoint or 'random init'}; official code: {os.environ.get('VGGT_OMEGA_SRC') or 'not given (VGGT_OMEGA_SRC)'}",
            "",
            table(rows),
        ]
    )
    print("\n" + body)
    if not opts.dry_run and not opts.no_doc:
        write_dated_section("device_suite", "Device suite: paper-scale numbers on one GPU", body, stamp)


if __name__ == "__main__":
    sys.path.insert(0, str(REPO / "benchmarks"))
    main()
