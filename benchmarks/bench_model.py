"""GWM-VLA model: forward+backward time and peak memory of the `tiny` config on CPU, and the world model's
attention under the time-causal mask at P = 256, T = 8 (paper K = 8, width 1024, 8 heads): FlexAttention
with a block mask vs SDPA with the boolean mask vs SDPA with an additive float mask. The paper config's
step time (batch 16, bf16) needs CUDA and is skipped without it.

Every case runs in a fresh (spawned) process. Memory is measured two ways: (1) the torch profiler's memory
timeline (`profile_memory=True`, `export_memory_timeline(device="cpu")`): the peak of tensor bytes allocated
inside one measured call over the bytes live when it started, i.e. allocator-level, exact for tensors;
(2) the increase of the process's peak RSS (`resource.getrusage` ru_maxrss) from before the first call
(warm-up included) to after the timed calls: what the OS saw, including allocator caching. tracemalloc is
not used: it only sees Python-heap allocations, not torch's tensor storage.

    uv run python benchmarks/bench_model.py [--trials 10 --attn-trials 5 --no-compile --no-write]
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from harness import fmt, machine_lines, md_table, median, write_dated_section

from common.typed_cli import parse

ATTN_STEPS, ATTN_PATCHES, ATTN_QUERIES, ATTN_REGISTERS = 8, 256, 8, 17  # T, P, K, camera+register tokens
ATTN_WIDTH, ATTN_HEADS = 1024, 8  # paper world model (model/configs.py WorldModelConfig)


@dataclasses.dataclass
class ModelBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    trials: int = 10
    """timed tiny-model steps per case after 2 warm-ups"""
    attn_trials: int = 5
    """timed attention calls per case after 1 warm-up"""
    threads: int = 1
    """torch CPU threads"""
    no_compile: bool = False
    """skip the torch.compile'd FlexAttention case (~25 s of compilation)"""
    no_write: bool = False
    """print only, leave docs/ alone"""

    @property
    def write(self) -> bool:
        return not self.no_write

    @property
    def compile(self) -> bool:
        return not self.no_compile


def parse_args() -> ModelBenchOptions:
    return parse(ModelBenchOptions, sys.argv[1:], prog="benchmarks/bench_model.py")


def rss_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux


def profiled_peak_mib(fn: Callable[[], object]) -> float:
    """Peak tensor bytes allocated during fn() above those live at its start (profiler memory timeline)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(
        activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True, with_stack=True
    ) as prof:
        fn()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "timeline.json"
        prof.export_memory_timeline(str(path), device="cpu")
        _, sizes = json.loads(path.read_text())  # times [N], bytes per category [N, C]
    total = np.asarray(sizes, dtype=np.float64).sum(axis=1)  # [N]
    return float(total.max() - total[0]) / 2**20 if len(total) else 0.0


# ---- tiny config -------------------------------------------------------------------------------------------


def tiny_stats(state_dim: int, action_dim: int) -> dict:
    """stats.json content (mean/std/q01/q99 per dimension) for the normaliser."""
    out = {}
    for key, dim in (("observation.state", state_dim), ("action", action_dim)):
        mean, std = np.linspace(-1, 1, dim), np.linspace(0.5, 2, dim)
        out[key] = {
            "mean": mean.tolist(),
            "std": std.tolist(),
            "q01": (mean - 2 * std).tolist(),
            "q99": (mean + 2 * std).tolist(),
        }
    return out


def tiny_batch(cfg, batch: int, seed: int = 0) -> dict:
    """A batch per the batch contract (model/gwm_vla.py docstring): two 64 px views, state, action chunk,
    task strings and the world-model cache keys (T+1 patch frames, T register frames)."""
    g = torch.Generator().manual_seed(seed)
    steps, size = cfg.horizon, cfg.vlm.image_size
    wm = cfg.world_model
    out = {
        f"observation.images.{view}": torch.randint(
            0, 256, (batch, size, size, 3), dtype=torch.uint8, generator=g
        )
        for view in ("agentview", "eye_in_hand")
    }  # [B, H, W, 3]
    out["observation.state"] = torch.randn(batch, cfg.state_dim, generator=g)  # [B, Ds]
    out["action"] = torch.randn(batch, steps, cfg.action_dim, generator=g)  # [B, T, Da]
    out["action_is_pad"] = torch.zeros(batch, steps, dtype=torch.bool)  # [B, T]
    out["task"] = [f"put the bowl on plate {i}" for i in range(batch)]
    out["wm.patch_tokens"] = torch.randn(
        batch, steps + 1, wm.num_patches, wm.token_dim, generator=g
    )  # [B, T+1, P, D]
    out["wm.register_tokens"] = torch.randn(
        batch, steps, wm.num_registers, wm.token_dim, generator=g
    )  # [B, T, 17, D]
    out["wm.is_pad"] = torch.zeros(batch, steps + 1, dtype=torch.bool)  # [B, T+1]
    return out


def tiny_case(batch_size: int, trials: int, threads: int) -> dict:
    """Forward, backward and forward+backward ms of the tiny model at one batch size (fresh process)."""
    from model.configs import tiny_config
    from model.gwm_vla import GWMVLA

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = tiny_config()
    model = GWMVLA(cfg, tiny_stats(cfg.state_dim, cfg.action_dim)).train()
    batch = tiny_batch(cfg, batch_size)

    def step() -> tuple[float, float]:
        model.zero_grad(set_to_none=True)
        start = time.perf_counter()
        loss, _ = model(batch)
        mid = time.perf_counter()
        loss.backward()
        return mid - start, time.perf_counter() - mid

    before = rss_kib()
    step(), step()  # warm-up
    fwd, bwd = zip(*(step() for _ in range(trials)), strict=True)
    rss = (rss_kib() - before) / 1024
    model.zero_grad(set_to_none=True)
    peak = profiled_peak_mib(lambda: model(batch)[0].backward())
    params = sum(p.numel() for p in model.parameters())
    total = [f + b for f, b in zip(fwd, bwd, strict=True)]
    return {
        "fwd_ms": median(list(fwd)) * 1e3,
        "bwd_ms": median(list(bwd)) * 1e3,
        "step_ms": median(total) * 1e3,
        "min_ms": min(total) * 1e3,
        "peak_mib": peak,
        "rss_mib": rss,
        "params": params,
    }


# ---- world-model attention ---------------------------------------------------------------------------------

ATTN_CASES = {  # name -> (backend, mask form, with backward)
    "SDPA, bool mask, fwd+bwd": ("sdpa", "bool", True),
    "SDPA, float mask, fwd+bwd": ("sdpa", "float", True),
    "SDPA, bool mask, fwd": ("sdpa", "bool", False),
    "SDPA, float mask, fwd": ("sdpa", "float", False),
    "SDPA, no mask (dense), fwd": ("sdpa", "none", False),
    "Flex eager, block mask, fwd": ("flex", "block", False),
    "Flex compiled, block mask, fwd": ("flex_compiled", "block", False),
}


def mask_bytes(mask) -> int:
    """Storage of a mask: the tensor, or every tensor field of a FlexAttention BlockMask."""
    if isinstance(mask, torch.Tensor):
        return mask.numel() * mask.element_size()
    fields = [
        getattr(mask, n, None)
        for n in (
            "kv_num_blocks",
            "kv_indices",
            "full_kv_num_blocks",
            "full_kv_indices",
            "q_num_blocks",
            "q_indices",
            "full_q_num_blocks",
            "full_q_indices",
        )
    ]
    return sum(t.numel() * t.element_size() for t in fields if isinstance(t, torch.Tensor))


def attention_case(name: str, trials: int, threads: int) -> dict:
    """One attention call [1, h, L, hd] under the time-causal mask, as the world model builds it (fresh process)."""
    import torch.nn.functional as F
    from torch.nn.attention.flex_attention import flex_attention

    from model.world_model import time_causal_block_mask, time_causal_mask

    torch.set_num_threads(threads)
    backend, form, backward = ATTN_CASES[name]
    per_step = ATTN_QUERIES + ATTN_REGISTERS + ATTN_PATCHES
    length, head_dim = ATTN_STEPS * per_step, ATTN_WIDTH // ATTN_HEADS
    g = torch.Generator().manual_seed(0)
    q, k, v = (
        torch.randn(1, ATTN_HEADS, length, head_dim, generator=g).requires_grad_(backward) for _ in range(3)
    )  # each [1, h, L, hd]
    before = rss_kib()
    start = time.perf_counter()
    if form == "block":
        mask = time_causal_block_mask(ATTN_STEPS, per_step, "cpu")
    elif form == "none":
        mask = None
    else:
        mask = time_causal_mask(ATTN_STEPS, per_step)  # bool [L, L]
        if form == "float":  # additive: 0 where allowed, -inf elsewhere
            mask = torch.zeros(length, length).masked_fill(~mask, float("-inf"))  # [L, L]
    build_ms = (time.perf_counter() - start) * 1e3
    compiled = torch.compile(flex_attention, dynamic=False) if backend == "flex_compiled" else flex_attention

    def call() -> None:
        if backend == "sdpa":
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [1, h, L, hd]
        else:
            out = compiled(q, k, v, block_mask=mask)  # [1, h, L, hd]
        if backward:
            out.sum().backward()

    start = time.perf_counter()
    call()  # warm-up (compiles the Flex kernel)
    warm_s = time.perf_counter() - start
    times = []
    for _ in range(trials):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    rss = (rss_kib() - before) / 1024
    return {
        "ms": median(times) * 1e3,
        "peak_mib": profiled_peak_mib(call),
        "rss_mib": rss,
        "mask_mib": mask_bytes(mask) / 2**20 if mask is not None else 0.0,
        "build_ms": build_ms,
        "warm_s": warm_s,
        "length": length,
    }


def paper_gpu_step(trials: int, batch_size: int = 16) -> dict:
    """Paper config on CUDA in bf16: forward + backward + AdamW step time at batch 16."""
    from model.configs import paper_config
    from model.gwm_vla import GWMVLA

    cfg = paper_config()  # dtype bfloat16
    with torch.device("cuda"):
        model = GWMVLA(cfg, tiny_stats(cfg.state_dim, cfg.action_dim)).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-5, fused=True)
    batch = tiny_batch(cfg, batch_size)

    def step() -> None:
        loss, _ = model(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        torch.cuda.synchronize()

    step()  # warm-up
    torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(trials):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    ms = median(times) * 1e3
    return {"ms": ms, "samples_s": batch_size / ms * 1e3, "gb": torch.cuda.max_memory_allocated() / 1e9}


def in_fresh_process(fn: Callable, *args) -> dict:
    with mp.get_context("spawn").Pool(1, maxtasksperchild=1) as pool:
        return pool.apply(fn, args)


def main() -> None:
    args = parse_args()
    body = "\n".join(machine_lines({"transformers": __import__("transformers").__version__})) + "\n\n"

    tiny_rows = []
    for batch_size in (2, 8):
        r = in_fresh_process(tiny_case, batch_size, args.trials, args.threads)
        print(
            f"tiny B={batch_size}: fwd {r['fwd_ms']:.1f} ms, bwd {r['bwd_ms']:.1f} ms, step {r['step_ms']:.1f} ms, "
            f"peak {r['peak_mib']:.1f} MiB (profiler), RSS +{r['rss_mib']:.0f} MiB"
        )
        tiny_rows.append(
            [
                str(batch_size),
                f"{r['params'] / 1e6:.2f} M",
                fmt(r["fwd_ms"], 1),
                fmt(r["bwd_ms"], 1),
                fmt(r["step_ms"], 1),
                fmt(r["min_ms"], 1),
                fmt(r["peak_mib"], 1),
                fmt(r["rss_mib"], 0),
            ]
        )
    body += (
        f"### `tiny` config, forward + backward on CPU ({args.threads} thread(s), fp32, median of "
        f"{args.trials} after 2 warm-ups)\n\n`model.configs.tiny_config()` (VLM + world model + action head), "
        "a synthetic batch per the batch contract: two 64 px views, state, action chunk T = 4, task strings "
        "and the world-model cache keys (P = 16, D = 32), so L = L_action + 0.1 L_wm with both branches. "
        "Forward = `model(batch)` (processor + VLM + head + world model), backward = `loss.backward()`; no "
        "optimizer. Peak (profiler) = tensor bytes allocated by one forward+backward above those live at "
        "its start (torch profiler memory timeline); RSS = increase of the process's peak RSS "
        "(`getrusage` ru_maxrss) from before the warm-ups, fresh process per case.\n\n"
    )
    body += md_table(
        [
            "batch",
            "params",
            "forward ms",
            "backward ms",
            "fwd+bwd ms",
            "min fwd+bwd ms",
            "peak MiB (profiler)",
            "RSS +MiB",
        ],
        tiny_rows,
    )
    body += (
        "\n\nGoal (issue 6): forward+backward well under a second on CPU: "
        f"{'met' if all(float(r[4].replace(',', '')) < 1000 for r in tiny_rows) else 'NOT met'}.\n"
    )

    attn = {}
    for name in ATTN_CASES:
        if name.startswith("Flex compiled") and not args.compile:
            print(f"skipped {name} (--no-compile)")
            continue
        try:
            attn[name] = in_fresh_process(attention_case, name, args.attn_trials, args.threads)
        except (
            RuntimeError
        ) as e:  # report what runs on this torch/CPU and what does not (incl. NotImplementedError)
            attn[name] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"}
            print(f"{name}: FAILED {attn[name]['error']}")
            continue
        r = attn[name]
        print(
            f"{name}: {r['ms']:.0f} ms, peak {r['peak_mib']:.1f} MiB, RSS +{r['rss_mib']:.0f} MiB, "
            f"mask {r['mask_mib']:.3f} MiB (warm-up {r['warm_s']:.1f} s)"
        )
    length = next((r["length"] for r in attn.values() if "length" in r), 0)
    rows = []
    for name, r in attn.items():
        if "error" in r:
            rows.append([name, "failed", "", "", "", r["error"]])
            continue
        rows.append(
            [
                name,
                fmt(r["ms"], 0),
                fmt(r["peak_mib"], 1),
                fmt(r["rss_mib"], 0),
                fmt(r["mask_mib"], 3),
                f"mask built in {r['build_ms']:.1f} ms; first call {r['warm_s']:.1f} s",
            ]
        )
    body += (
        f"\n### World-model attention at P = 256, T = 8 (L = {length} tokens) on CPU\n\nOne attention call "
        f"as `model/world_model.py` makes it: q, k, v [1, {ATTN_HEADS} heads, L, {ATTN_WIDTH // ATTN_HEADS}] "
        f"(paper world model: K = {ATTN_QUERIES}, width {ATTN_WIDTH}), the time-causal mask built by "
        "`time_causal_mask` (bool [L, L]; the float variant is 0 / -inf from it) or `time_causal_block_mask` "
        f"(FlexAttention BlockMask, 128 x 128 blocks). fp32, {args.threads} thread(s), median of "
        f"{args.attn_trials} after one warm-up, fresh process per case. FlexAttention on CPU runs forward "
        "only (torch raises `FlexAttention does not support backward on CPU` when inputs require grad), so "
        "block mask vs dense masks is compared on the forward; the backward rows are SDPA's. Peak = "
        "profiler memory timeline of one call (the mask itself was allocated before and is in the mask "
        "column); RSS = peak-RSS increase from before the mask was built (includes the compiler for the "
        "compiled case).\n\n"
    )
    body += md_table(["case", "ms", "peak MiB (profiler)", "RSS +MiB", "mask MiB", "notes"], rows)
    body += "\n\n" + attention_ratios(attn) + "\n"

    gpu = "\n### Paper config step time (batch 16, bf16) on CUDA\n\n"
    if torch.cuda.is_available():
        r = paper_gpu_step(args.attn_trials)
        print(
            f"paper config on CUDA, batch 16 bf16: {r['ms']:.0f} ms/step, {r['samples_s']:.1f} samples/s, "
            f"{r['gb']:.1f} GB"
        )
        gpu += (
            f"{torch.cuda.get_device_name()}: `paper_config()` (bf16 parameters), random init, synthetic "
            "batch of 16 (2 views at 224 px, P = 256, D = 2048, T = 8), forward + backward + AdamW step, "
            f"median of {args.attn_trials}.\n\n"
        )
        gpu += (
            md_table(
                ["ms/step", "samples/s", "peak GB"],
                [[fmt(r["ms"], 0), fmt(r["samples_s"], 1), fmt(r["gb"], 1)]],
            )
            + "\n"
        )
    else:
        gpu += "Skipped: no CUDA device on this machine (the script says so and moves on).\n"
        print("CUDA not available: skipped the paper-config step time (batch 16, bf16)")
    body += gpu
    print(body)
    if args.write:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        write_dated_section("model", "GWM-VLA model (tiny config, world-model attention)", body, stamp)


def attention_ratios(attn: dict) -> str:
    """Side-by-side ratios of the cases that ran."""
    ok = {n: r for n, r in attn.items() if "error" not in r}
    lines = []

    def ratio(a: str, b: str, label: str) -> None:
        if a in ok and b in ok:
            ra, rb = ok[a], ok[b]
            mem = ra["peak_mib"] / rb["peak_mib"] if rb["peak_mib"] > 0 else float("nan")
            mask = ra["mask_mib"] / rb["mask_mib"] if rb["mask_mib"] > 0 else float("nan")
            lines.append(
                f"- {label}: time x{ra['ms'] / rb['ms']:.2f}, call peak memory x{mem:.2f}, "
                f"mask storage x{mask:.4f}"
            )

    ratio(
        "Flex compiled, block mask, fwd",
        "SDPA, float mask, fwd",
        "block mask (Flex compiled) / dense float mask (SDPA), forward",
    )
    ratio(
        "Flex eager, block mask, fwd",
        "SDPA, float mask, fwd",
        "block mask (Flex eager) / dense float mask (SDPA), forward",
    )
    ratio("SDPA, bool mask, fwd", "SDPA, float mask, fwd", "SDPA bool mask / float mask, forward")
    ratio(
        "SDPA, bool mask, fwd+bwd",
        "SDPA, float mask, fwd+bwd",
        "SDPA bool mask / float mask, forward+backward",
    )
    return "Ratios (same run):\n\n" + "\n".join(lines) if lines else "No ratio: too few cases ran."


if __name__ == "__main__":
    main()
