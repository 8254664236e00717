"""Training step of the `debug` recipe on CPU: time split into data wait / forward / backward / optimizer on
1 vs 2 processes (torchrun, gloo, DDP) over a tiny LIBERO-fixture dataset (tests/libero_fixtures.py written
with h5py, then `pipeline ingest libero`) with a synthetic VGGT cache, so L_wm is on as in real training.

The trainer's metrics.jsonl has data wait (max over ranks) and the whole step time but not the forward /
backward / optimizer split, so the worker times the phases itself around the same calls as
`train/trainer.py` (`build_data`, `make_loader`, `parallelize`, `build_optimizer`, `clip_grad_norm`,
`all_reduce`). The real `train.trainer.run` is also launched on the same data and its metrics.jsonl is
read back as a cross-check. The GPU samples/s and MFU part of issue 7 needs CUDA and is skipped without it.

    uv run python benchmarks/bench_train.py [--steps 30 --rounds 3 --no-write]
    (worker, launched by the script: torchrun ... benchmarks/bench_train.py --worker SPEC.json)
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from harness import REPO, fmt, machine_lines, md_table, median, write_section

from common.typed_cli import parse

PHASES = ("data_wait", "forward", "backward", "optimizer", "sync")
NUM_DEMOS, DEMO_LENGTH, IMAGE_SIZE = 12, 40, 64  # fixture: 480 frames, 2 views of 64 px


@dataclasses.dataclass
class TrainBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    steps: int = 40
    """timed steps per launch after --warmup steps"""
    warmup: int = 5
    """untimed steps per launch"""
    rounds: int = 2
    """launches of the 1- and 2-process settings, interleaved (2 threads: one)"""
    batch_size: int = 4
    """per-rank batch (debug recipe default 4)"""
    num_workers: int = 0
    """DataLoader workers per rank (debug default 0)"""
    worker: str | None = None
    """internal: SPEC.json of a worker this script launches under torchrun"""
    no_write: bool = False
    """print only, leave docs/ alone"""

    @property
    def write(self) -> bool:
        return not self.no_write


def parse_args() -> TrainBenchOptions:
    return parse(TrainBenchOptions, sys.argv[1:], prog="benchmarks/bench_train.py")


class FixtureCache:
    """A WindowCache (pipeline.loader) of deterministic float16 tokens per (episode, frame), shaped like the
    debug model's cache (P = 16, D = 32); stands in for `pipeline cache-vggt` output of a tiny encoder."""

    def __init__(self, lengths, num_patches: int, dim: int, layer: int = 23) -> None:
        self.episode_lengths = np.asarray(lengths)
        self.descriptor: dict = {}  # pipeline.loader.TrainingCache: no cache.json
        self.num_patches, self.dim, self.layer = num_patches, dim, layer

    def tokens(self, ep: int, frame: int, n: int) -> np.ndarray:
        grid = np.arange(n * self.dim, dtype=np.float32).reshape(n, self.dim)
        return np.sin(0.01 * grid + 0.7 * ep + 0.3 * frame).astype(np.float16)  # [n, D]

    def read_window(self, episode_index: int, frame_index: int, horizon: int) -> dict[str, np.ndarray]:
        length = int(self.episode_lengths[episode_index])
        frames = [min(frame_index + k, length - 1) for k in range(horizon + 1)]
        return {
            "wm.patch_tokens": np.stack([self.tokens(episode_index, f, self.num_patches) for f in frames]),
            "wm.register_tokens": np.stack([self.tokens(episode_index, f, 17) for f in frames[:horizon]]),
            "wm.is_pad": np.array([frame_index + k >= length for k in range(horizon + 1)]),
        }


def make_fixture_dataset(root: Path) -> Path:
    """LIBERO processed-demo HDF5 (tests/libero_fixtures.py) -> `pipeline ingest libero` -> root/ds."""
    sys.path.insert(0, str(REPO / "tests"))
    from libero_fixtures import write_libero_file

    from pipeline.cli import main as pipeline_main

    out = root / "ds"
    write_libero_file(
        root / "src" / "a_demo.hdf5", num_demos=NUM_DEMOS, lengths=[DEMO_LENGTH] * NUM_DEMOS, size=IMAGE_SIZE
    )
    code = pipeline_main(["ingest", "libero", str(root / "src"), "--out", str(out), "--no-progress"])
    if code != 0:
        raise RuntimeError(f"pipeline ingest libero {root / 'src'} exited with {code}")
    return out


def config(spec: dict, out_dir: str):
    from train.overrides import apply_overrides
    from train.recipes import debug

    return apply_overrides(
        debug(),
        [
            f"--data.roots={spec['ds']}",
            f"--out_dir={out_dir}",
            f"--data.batch_size={spec['batch_size']}",
            f"--data.num_workers={spec['num_workers']}",
            f"--steps={spec['warmup'] + spec['steps']}",
            "--log.progress=false",
            "--log.tensorboard=false",
            "--checkpoint.interval=100000",
            "--optim.warmup_steps=2",
        ],
    )


def cache_for(cfg):
    from pipeline.dataset import ShardedDataset

    wm = cfg.model.world_model
    return [FixtureCache(ShardedDataset(cfg.data.roots[0]).lengths, wm.num_patches, wm.token_dim)]


def phase_worker(spec: dict) -> None:
    """The trainer's step (grad_accum = 1) with a clock around each phase; writes one JSON per rank."""
    from train.data import build_data, make_loader
    from train.distributed import all_reduce, barrier, init_distributed, parallelize
    from train.optim import build_optimizer, build_scheduler, clip_grad_norm
    from train.trainer import gwm_vla_factory

    cfg = config(spec, spec["out"])
    info = init_distributed("cpu")
    data = build_data(cfg.data, cfg.model, info.rank, info.world_size, cache_for(cfg))
    torch.manual_seed(cfg.seed)
    model = parallelize(gwm_vla_factory(cfg.model, data.stats), cfg.parallel, info)
    optimizer = build_optimizer(model, cfg.optim)
    scheduler = build_scheduler(optimizer, cfg.optim, cfg.steps)
    sampler = data.sampler

    def loader_iter():
        return iter(make_loader(data, cfg.data, torch.Generator().manual_seed(cfg.data.seed + sampler.epoch)))

    it = loader_iter()
    records, wall = [], 0.0
    for step in range(cfg.steps):
        if step == spec["warmup"]:
            barrier()
            wall = time.perf_counter()
        t0 = time.perf_counter()
        try:
            item = next(it)
        except StopIteration:
            sampler.set_epoch(sampler.epoch + 1)
            it = loader_iter()
            item = next(it)
        sampler.advance(cfg.data.batch_size)
        t1 = time.perf_counter()
        loss, metrics = model(item)
        t2 = time.perf_counter()
        loss.backward()  # DDP: bucketed all-reduce of the gradients overlaps this
        t3 = time.perf_counter()
        clip_grad_norm(model, cfg.optim.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        scheduler.step()
        t4 = time.perf_counter()
        all_reduce([t1 - t0, 0.0, 0.0], "max", info.device)  # the trainer's per-step reductions
        all_reduce([float(v) for v in metrics.values()], "sum", info.device)
        t5 = time.perf_counter()
        if step >= spec["warmup"]:
            records.append(dict(zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True)))
    barrier()
    wall = time.perf_counter() - wall
    out = Path(spec["out"]) / f"phases.rank{info.rank}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "records": records,
                "wall_s": wall,
                "world_size": info.world_size,
                "samples": len(records) * cfg.data.batch_size * info.world_size,
                "loss": float(loss),
            }
        )
    )


def trainer_worker(spec: dict) -> None:
    """The real training loop (train.trainer.run) on the same data; it writes <out>/metrics.jsonl."""
    from train.trainer import run

    cfg = config(spec, spec["out"])
    run(cfg, caches=cache_for(cfg))


def launch(spec: dict, nproc: int, threads: int, work: Path) -> None:
    spec_path = work / f"spec_{time.monotonic_ns()}.json"
    spec_path.write_text(json.dumps(spec))
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(REPO)}
    cmd = [
        str(torchrun),
        f"--nproc_per_node={nproc}",
        "--master_port=0",
        "--rdzv_backend=c10d",
        "--rdzv_endpoint=localhost:0",
        str(Path(__file__).resolve()),
        "--worker",
        str(spec_path),
    ]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, check=False)
    if out.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd)} exited with {out.returncode}:\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
        )


def summarize(run_dirs: list[Path]) -> dict:
    """Median per phase over every timed step of every launch (rank 0's clock; data wait: max over ranks)."""
    phases = {p: [] for p in PHASES}
    throughput, step_wall = [], []
    for run_dir in run_dirs:
        ranks = [json.loads(p.read_text()) for p in sorted(run_dir.glob("phases.rank*.json"))]
        for i, rec in enumerate(ranks[0]["records"]):
            for p in PHASES:
                phases[p].append(max(r["records"][i][p] for r in ranks) if p == "data_wait" else rec[p])
        throughput.append(ranks[0]["samples"] / ranks[0]["wall_s"])
        step_wall.append(ranks[0]["wall_s"] / len(ranks[0]["records"]))
    med = {p: median(v) * 1e3 for p, v in phases.items()}
    return {
        "phase_ms": med,
        "sum_ms": sum(med.values()),
        "samples_s": median(throughput),
        "samples_s_all": throughput,
        "step_ms": median(step_wall) * 1e3,
    }


SETTINGS = {  # name -> (processes, threads per process)
    "1 process, 1 thread": (1, 1),
    "2 processes (DDP, gloo), 1 thread each": (2, 1),
    "1 process, 2 threads": (1, 2),
}


def main() -> None:
    args = parse_args()
    if args.worker:
        spec = json.loads(Path(args.worker).read_text())
        (trainer_worker if spec["mode"] == "trainer" else phase_worker)(spec)
        return
    if torch.cuda.is_available():
        print("CUDA is present, but this script measures the CPU/gloo setting only; GPU MFU not measured")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        start = time.perf_counter()
        ds = make_fixture_dataset(work)
        print(
            f"fixture dataset {NUM_DEMOS} x {DEMO_LENGTH} frames ingested in {time.perf_counter() - start:.1f} s"
        )
        base = {
            "ds": str(ds),
            "batch_size": args.batch_size,
            "num_workers": args.num_workers,
            "warmup": args.warmup,
            "steps": args.steps,
            "mode": "phases",
        }
        dirs: dict[str, list[Path]] = {name: [] for name in SETTINGS}
        names = list(SETTINGS)
        for rnd in range(args.rounds):
            for name in names[rnd % len(names) :] + names[: rnd % len(names)]:  # rotate the order per round
                nproc, threads = SETTINGS[name]
                if threads > 1 and rnd > 0:  # the 2-thread reference runs once
                    continue
                out = work / f"phases_{sum(len(d) for d in dirs.values())}"
                launch({**base, "out": str(out)}, nproc, threads, work)
                dirs[name].append(out)
                s = summarize([out])
                print(
                    f"round {rnd + 1}/{args.rounds} {name}: {s['samples_s']:.1f} samples/s, "
                    f"step {s['step_ms']:.0f} ms, data wait {s['phase_ms']['data_wait']:.1f} ms"
                )
        results = {name: summarize(d) for name, d in dirs.items()}
        trainer = {}
        for nproc in (1, 2):
            out = work / f"trainer_{nproc}"
            launch({**base, "out": str(out), "mode": "trainer"}, nproc, 1, work)
            from train.metrics import read_metrics

            recs = [m for m in read_metrics(out) if "step_time_s" in m][args.warmup :]
            trainer[nproc] = {
                k: median([m[k] for m in recs]) for k in ("step_time_s", "data_wait_max_s", "samples_per_s")
            }
            print(f"trainer {nproc} proc: {trainer[nproc]}")
    write_report(args, results, trainer)


def write_report(args, results: dict, trainer: dict) -> None:
    rows = []
    for name, r in results.items():
        ph = r["phase_ms"]
        rows.append(
            [name, str(args.batch_size * SETTINGS[name][0])]
            + [fmt(ph[p], 1) for p in PHASES]
            + [
                fmt(r["step_ms"], 1),
                f"{100 * ph['data_wait'] / r['sum_ms']:.1f} %",
                fmt(r["samples_s"], 1),
                ", ".join(fmt(x, 1) for x in r["samples_s_all"]),
            ]
        )
    one, two = results["1 process, 1 thread"], results["2 processes (DDP, gloo), 1 thread each"]
    speedup = two["samples_s"] / one["samples_s"]
    wait_share = max(100 * r["phase_ms"]["data_wait"] / r["sum_ms"] for r in (one, two))
    body = "\n".join(machine_lines()) + "\n\n"
    body += (
        f"### `debug` recipe step split, 1 vs 2 processes (CPU, fp32, per-rank batch {args.batch_size}, "
        f"num_workers {args.num_workers})\n\nTiny GWM-VLA (`debug` = `tiny_config`, 15-d state) on a LIBERO "
        f"fixture ({NUM_DEMOS} demos x {DEMO_LENGTH} frames, two {IMAGE_SIZE} px views, written as LIBERO "
        "HDF5 by tests/libero_fixtures.py and ingested with `pipeline ingest libero`) plus a synthetic "
        "in-memory VGGT cache (P = 16, D = 32; L_wm on). Launched with `torchrun --nproc_per_node=N` "
        "(gloo, DDP for N = 2; `OMP_NUM_THREADS` = threads). Phases are timed by the benchmark around the "
        "trainer's calls: data wait = `next(loader)` (max over ranks, as the trainer logs it), forward = "
        "`model(batch)`, backward = `loss.backward()` (includes DDP's gradient all-reduce), optimizer = "
        "clip + AdamW step + zero_grad + scheduler, sync = the trainer's two per-step `all_reduce`s of "
        f"metrics (on 2 ranks it also absorbs the wait for the slower rank). Medians over {args.steps} timed "
        f"steps (after {args.warmup} warm-up) x {args.rounds} launches per setting (the 2-thread reference: "
        "one), settings interleaved; samples/s = global samples / wall time of the timed "
        "steps, median over launches (all launches listed).\n\n"
    )
    body += md_table(
        ["setting", "global batch"]
        + [f"{p.replace('_', ' ')} ms" for p in PHASES]
        + ["step ms", "data wait share", "samples/s", "samples/s per launch"],
        rows,
    )
    body += (
        f"\n\nGoals (issue 7): data wait <= 5 % of the step: {wait_share:.1f} % at worst, "
        f"{'met' if wait_share <= 5 else 'NOT met'}; 2-process throughput >= 1.6x of 1 process: "
        f"x{speedup:.2f}, {'met' if speedup >= 1.6 else 'NOT met'} (1 process with 2 threads: "
        f"x{results['1 process, 2 threads']['samples_s'] / one['samples_s']:.2f} of 1 thread). The machine "
        "is shared with other jobs (load average above), which weighs most on the 2-process case that "
        "needs both cores at once.\n"
    )
    body += (
        "\n### Cross-check: `train.trainer.run` metrics.jsonl\n\nThe real loop on the same data and cache "
        "(1 thread per process), medians of the per-step records after the warm-up steps: `step_time_s`, "
        "`data_wait_max_s` (max over ranks) and `samples_per_s`. The trainer has no forward / backward / "
        "optimizer split, hence the table above.\n\n"
    )
    body += md_table(
        ["processes", "step ms", "data wait ms", "data wait share", "samples/s"],
        [
            [
                str(n),
                fmt(t["step_time_s"] * 1e3, 1),
                fmt(t["data_wait_max_s"] * 1e3, 1),
                f"{100 * t['data_wait_max_s'] / t['step_time_s']:.1f} %",
                fmt(t["samples_per_s"], 1),
            ]
            for n, t in trainer.items()
        ],
    )
    body += (
        "\n\n### Paper config on one H100 (samples/s, MFU; bf16, FSDP2 + activation checkpointing)\n\n"
        "Skipped: no CUDA device on this machine.\n"
    )
    print(
        "CUDA not available: skipped the paper-config samples/s and MFU (one H100, bf16, FSDP2 + AC)"
        if not torch.cuda.is_available()
        else "GPU MFU case not part of this script: skipped"
    )
    print(body)
    if args.write:
        write_section("train", "Training step (debug recipe, 1 vs 2 processes)", body)


if __name__ == "__main__":
    main()
