"""VGGT-Omega encoder and token cache: forward time and peak memory per timestep (S = 2, 3 views) on CPU for
reduced configs, the full 1B model in bf16 on CUDA when a GPU is present, and cache storage per frame with
the dequantisation error of every dtype / pool, measured on aggregator outputs through the real writer/reader.

Each CPU timing case runs in a fresh (spawned) process, so the peak-RSS increase over the process's
high-water mark before the first forward is that case's forward memory. Images are the rendered robot
scenes of benchmarks/episodes.py, preprocessed as `pipeline cache-vggt` does (balanced resize).

    uv run python benchmarks/bench_vggt.py [--trials 3 --resolution 256 --no-write]
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from episodes import make_episodes
from harness import REPO, fmt, machine_lines, md_table, median, write_dated_section
from torch import nn

from common.typed_cli import parse

FIXTURE = REPO / "tests" / "artifacts" / "vggt_omega_parity_a"
DTYPES = ("fp32", "bf16", "fp16", "int8")  # fp32 is the reference (not a cache dtype)


@dataclasses.dataclass
class VggtBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    trials: int = 3
    """timed forwards per case after one warm-up"""
    resolution: int = 256
    """CPU token budget side: (R/16)^2 patches"""
    threads: int = 1
    """torch CPU threads"""
    gpu_batch: int = 8
    """timesteps per CUDA forward"""
    no_write: bool = False
    """print only, leave docs/ alone"""

    @property
    def write(self) -> bool:
        return not self.no_write


def parse_args() -> VggtBenchOptions:
    return parse(VggtBenchOptions, sys.argv[1:], prog="benchmarks/bench_vggt.py")


def configs() -> dict[str, dict]:
    """name -> AggregatorConfig keyword arguments (backbone given as a dict)."""
    mid = {
        "embed_dim": 384,
        "depth": 8,
        "num_heads": 6,
        "register_attention_block_indices": (2, 5),
        "cached_layer_indices": (7,),
        "backbone": {"embed_dim": 384, "depth": 6, "num_heads": 6},
    }
    wide = {
        "embed_dim": 1024,
        "depth": 2,
        "num_heads": 16,
        "register_attention_block_indices": (1,),
        "cached_layer_indices": (1,),
        "backbone": {"embed_dim": 1024, "depth": 2, "num_heads": 16},
    }
    out = {"mid (D 384, 8+6 blocks)": mid, "full width (D 1024, 2+2 blocks)": wide}
    if FIXTURE.exists():
        out = {"fixture A (D 64, 4+2 blocks)": {"fixture": True}, **out}
    return out


def build(kwargs: dict, seed: int = 0):
    from model.vggt_omega.aggregator import Aggregator
    from model.vggt_omega.checkpoint import load_aggregator
    from model.vggt_omega.config import AggregatorConfig, BackboneConfig
    from pipeline.schema import load_json

    if kwargs.get("fixture"):  # the reduced official model with its stored weights
        config = AggregatorConfig.from_fixture_config(load_json(FIXTURE / "config.json"))
        return load_aggregator(FIXTURE / "weights.safetensors", config)
    kwargs = dict(kwargs)
    backbone = BackboneConfig(**kwargs.pop("backbone"))
    config = AggregatorConfig(**kwargs, backbone=backbone)
    model = Aggregator(config).eval().requires_grad_(False)
    fixture_style_init(model, seed)
    return model


def fixture_style_init(model: nn.Module, seed: int) -> None:
    """The init recipe of parity fixture A (its config.json `init`): weights N(0, fan_in^-1/2), biases N(0, 0.1),
    LayerNorm 1 + N(0, 0.2) / N(0, 0.1), LayerScale U(0.1, 1), special tokens N(0, 1). The default init
    (LayerScale 1e-5) would make every block an identity and the outputs unrealistically uniform."""
    from model.vggt_omega.layers import LayerScale

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.Linear | nn.Conv2d):
                fan_in = m.weight[0].numel()
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) * fan_in**-0.5)
                if m.bias is not None:
                    m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.1)
            elif isinstance(m, nn.LayerNorm):
                m.weight.copy_(1 + torch.randn(m.weight.shape, generator=g) * 0.2)
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.1)
            elif isinstance(m, LayerScale):
                m.gamma.copy_(torch.rand(m.gamma.shape, generator=g) * 0.9 + 0.1)
        for name, p in model.named_parameters():
            if name.rsplit(".", 1)[-1] in (
                "camera_token",
                "register_token",
                "cls_token",
                "storage_tokens",
                "mask_token",
            ):
                p.copy_(torch.randn(p.shape, generator=g))


def robot_images(num_timesteps: int, views: int, resolution: int) -> torch.Tensor:
    """-> float32 [B, S, 3, H, W] of rendered scenes (wrist first, then third-person views)."""
    from model.vggt_omega.preprocess import preprocess_views

    episodes = make_episodes(2, max(num_timesteps, 8), size=128)
    names = ["eye_in_hand", "agentview"]
    per_t = []
    for t in range(num_timesteps):
        imgs = [episodes[0].images[n][t] for n in names] + [episodes[1].images["agentview"][t]]
        per_t.append(preprocess_views(imgs[:views], resolution))  # [S, 3, H, W]
    return torch.stack(per_t)  # [B, S, 3, H, W]


def forward_case(kwargs: dict, views: int, resolution: int, trials: int, threads: int) -> dict:
    """One CPU timing case in a fresh process: ms per timestep (B = 1) and the forward's peak RSS increase."""
    from model.vggt_omega.encode import encode_timesteps

    torch.set_num_threads(threads)
    model = build(kwargs)
    images = robot_images(1, views, resolution)  # [1, S, 3, H, W]
    layer = model.config.depth - 1
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB
    encode_timesteps(model, images, layer, 0)  # warm-up
    times = []
    for _ in range(trials):
        start = time.perf_counter()
        encode_timesteps(model, images, layer, 0)
        times.append(time.perf_counter() - start)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    params = sum(p.numel() for p in model.parameters())
    return {
        "ms": median(times) * 1e3,
        "peak_mib": (peak - before) / 1024,
        "params": params,
        "patches": images.shape[-2] * images.shape[-1] // 256,
    }


def cpu_forward_rows(args: VggtBenchOptions) -> list[list[str]]:
    rows = []
    ctx = mp.get_context("spawn")
    for name, kwargs in configs().items():
        for views in (2, 3):
            with ctx.Pool(1, maxtasksperchild=1) as pool:
                r = pool.apply(forward_case, (kwargs, views, args.resolution, args.trials, args.threads))
            print(f"cpu {name} S={views}: {r['ms']:.1f} ms/timestep, peak +{r['peak_mib']:.0f} MiB")
            rows.append(
                [
                    name,
                    f"{r['params'] / 1e6:.1f} M",
                    str(views),
                    str(r["patches"]),
                    fmt(r["ms"], 1),
                    fmt(1e3 / r["ms"], 2),
                    fmt(r["peak_mib"], 0),
                ]
            )
    return rows


def gpu_forward_rows(args: VggtBenchOptions) -> list[list[str]] | None:
    """The full VGGT-Omega-1B aggregator (random weights: timing and memory do not depend on them)."""
    if not torch.cuda.is_available():
        print("CUDA not available: skipped the full 1B model (256 and 512 token budgets, bf16)")
        return None
    from model.vggt_omega.aggregator import Aggregator
    from model.vggt_omega.config import AggregatorConfig
    from model.vggt_omega.encode import encode_timesteps

    with torch.device("cuda"):
        model = Aggregator(AggregatorConfig.full()).eval().requires_grad_(False)
    rows = []
    for resolution in (256, 512):
        for views in (2, 3):
            images = robot_images(args.gpu_batch, views, resolution).cuda()  # [B, S, 3, H, W]
            encode_timesteps(model, images, 23, 0, torch.bfloat16)  # warm-up
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            times = []
            for _ in range(args.trials):
                start = time.perf_counter()
                encode_timesteps(model, images, 23, 0, torch.bfloat16)
                torch.cuda.synchronize()
                times.append(time.perf_counter() - start)
            fps = args.gpu_batch / median(times)
            gb = torch.cuda.max_memory_allocated() / 1e9
            print(f"cuda 1B r{resolution} S={views}: {fps:.1f} timesteps/s, {gb:.1f} GB")
            rows.append(
                [
                    str(resolution),
                    str(views),
                    str(images.shape[-2] * images.shape[-1] // 256),
                    fmt(fps, 1),
                    fmt(fps * views, 1),
                    fmt(gb, 1),
                ]
            )
    return rows


def storage_rows(name: str, kwargs: dict, resolution: int, layer: int | None = None) -> list[list[str]]:
    """Write the target view's tokens (17 + P per frame) of 4 timesteps (S = 2) with every dtype / pool
    through TokenFileWriter, read them back with TokenFileReader, compare with the float32 outputs."""
    from model.vggt_omega.encode import encode_timesteps
    from pipeline.cache_format import TokenFileReader, TokenFileWriter, dequantize, pool_patches

    model = build(kwargs)
    images = robot_images(4, 2, resolution)  # [4, 2, 3, H, W]
    layer = model.config.depth - 1 if layer is None else layer
    patch, reg = encode_timesteps(model, images, layer, 0)  # [4, P, D], [4, 17, D]
    grid_h, grid_w = images.shape[-2] // 16, images.shape[-1] // 16
    rows = []
    for pool in (1, 2):
        pooled, _, _ = pool_patches(patch, grid_h, grid_w, pool)  # [4, P / pool^2, D]
        ref = torch.cat([reg, pooled], dim=1)  # [F, 17 + P', D] float32
        frames, tokens, dim = ref.shape
        fp32_bytes = tokens * dim * 4
        for dtype in DTYPES:
            if dtype == "fp32":
                rows.append([name, str(pool), dtype, fmt(fp32_bytes / 1024, 1), "1.000", "1.000000", "0"])
                continue
            with tempfile.TemporaryDirectory() as tmp:
                path = str(Path(tmp) / "x.tokens")
                writer = TokenFileWriter(path, dtype)
                writer.add_episode("ep", frames, pooled, reg)
                writer.close()
                reader = TokenFileReader(path)
                arrays = reader.footer["episodes"][0]["arrays"]
                payload = sum(
                    int(np.prod(a["shape"])) * np.dtype(a["dtype"]).itemsize for a in arrays.values()
                )
                got = []
                for arr in ("registers", "patch"):
                    scale = reader.frames(0, f"{arr}_scale", 0, frames) if dtype == "int8" else None
                    got.append(dequantize(reader.frames(0, arr, 0, frames), scale, dtype).float())
            out = torch.cat(got, dim=1)  # [F, 17 + P', D]
            cos = torch.nn.functional.cosine_similarity(out.reshape(-1, dim), ref.reshape(-1, dim), dim=-1)
            rel_l1 = float((out - ref).abs().sum() / ref.abs().sum())
            per_frame = payload / frames
            rows.append(
                [
                    name,
                    str(pool),
                    dtype,
                    fmt(per_frame / 1024, 1),
                    f"{per_frame / fp32_bytes:.3f}",
                    f"{float(cos.mean()):.6f} (min {float(cos.min()):.5f})",
                    f"{rel_l1:.2e}",
                ]
            )
            print(
                f"storage {name} pool {pool} {dtype}: {per_frame / 1024:.1f} KiB/frame, cos {float(cos.mean()):.6f}"
            )
    return rows


def full_model_bytes() -> list[list[str]]:
    """Arithmetic for the 1B model (D = 2048): P = 1024 at the 512 budget, 256 at 256."""
    rows = []
    for resolution in (256, 512):
        for pool in (1, 2):
            tokens = (resolution // 16 // pool) ** 2 + 17
            per = {
                "fp32": tokens * 2048 * 4,
                "bf16": tokens * 2048 * 2,
                "fp16": tokens * 2048 * 2,
                "int8": tokens * (2048 + 4),
            }
            rows.append([str(resolution), str(pool), str(tokens)] + [fmt(per[d] / 2**20, 3) for d in DTYPES])
    return rows


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    print(f"CPU forward, {args.threads} threads, budget {args.resolution}")
    cpu = cpu_forward_rows(args)
    gpu = gpu_forward_rows(args)
    storage = []
    for name, kwargs in configs().items():
        if not name.startswith("mid"):
            storage += storage_rows(name, kwargs, args.resolution)
    body = "\n".join(machine_lines()) + "\n\n"
    body += (
        f"### Forward per timestep on CPU ({args.threads} thread(s), fp32, token budget {args.resolution}, "
        f"B = 1, median of {args.trials})\n\nRandom weights in the fixture-A recipe (fixture A: its "
        "stored weights). Peak = increase of the process's peak RSS during the forwards (fresh process per "
        "case). One thread: on this shared 2-core machine 2 threads ran ~15x slower (OpenMP contention). "
        "Other jobs load the machine unevenly (load average above), so single cases are noisy: compare "
        "orders of magnitude, not the last digit.\n\n"
    )
    body += md_table(["config", "params", "S", "patches/view", "ms/timestep", "timesteps/s", "peak MiB"], cpu)
    body += "\n\n### Full 1B model on CUDA (bf16 autocast, fp32 weights)\n\n"
    if gpu is None:
        body += "Not measured: no CUDA device on this machine (the script skips it and says so).\n"
    else:
        body += md_table(["budget", "S", "patches/view", "timesteps/s", "images/s", "peak GB"], gpu) + "\n"
    body += (
        "\n### Storage per frame and dequantisation error\n\nTarget-view tokens (17 camera/register + P "
        "patch) of 4 timesteps x 2 views of rendered scenes at the last layer, written with "
        "`TokenFileWriter` and read back with `TokenFileReader` + `dequantize`; compared with the float32 "
        "outputs. fixture A = the reduced official model (2D = 128); full width = random-init 2D = 2048 "
        "aggregator (fixture-A init recipe, depth 2): real trained VGGT-Omega activations may have "
        "heavier-tailed channels, which per-token int8 scales handle worse. Cosine is per token; rel L1 = "
        "sum|y - x| / sum|x|. Payload bytes only (the JSON footer is per file, not per frame).\n\n"
    )
    body += md_table(["outputs", "pool", "dtype", "KiB/frame", "x fp32", "cosine", "rel L1"], storage)
    int8 = [r for r in storage if r[2] == "int8"]
    worst = min(float(r[5].split()[0]) for r in int8)
    body += (
        f"\n\nGoal int8 = 1/4 of fp32 bytes at cosine >= 0.999: int8 is {max(float(r[4]) for r in int8):.3f} "
        f"x fp32 at worst (the float32 per-token scale adds 1 / (2D)) with mean cosine >= {worst:.6f}: "
        f"{'met' if worst >= 0.999 else 'NOT met'} on these outputs."
    )
    body += "\n\nFor the 1B model (2D = 2048), MiB per frame by arithmetic (same formula as `--dry-run`):\n\n"
    body += md_table(["budget", "pool", "tokens"] + [f"{d} MiB" for d in DTYPES], full_model_bytes())
    print(body)
    if args.write:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        write_dated_section("vggt", "VGGT-Omega encoder and cache", body, stamp)


if __name__ == "__main__":
    main()
