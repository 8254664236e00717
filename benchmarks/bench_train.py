"""Training step of the `debug` recipe on CPU: time split into data wait / forward / backward / optimizer on
1 vs 2 processes (torchrun, gloo, DDP) over a tiny LIBERO-fixture dataset (tests/libero_fixtures.py written
with h5py, then `pipeline ingest libero`) with a synthetic VGGT cache, so L_wm is on as in real training.

Every launch runs the training loop itself (`train.trainer.run` with `log.phase_times=true`): its
metrics.jsonl records the data wait (max over ranks), the forward / backward / optimizer / sync split and the
step time of every step, so the benchmark measures the loop users run rather than a copy of it. The GPU
samples/s and MFU part of issue 7 needs CUDA and is skipped without it.

    uv run python benchmarks/bench_train.py [--steps 30 --rounds 3 --no-write]
    (worker, launched by the script: torchrun ... benchmarks/bench_train.py --worker SPEC.json)

`--peers`: this trainer against the one users of the plugin would pick, on the same tiny GWM-VLA (the `debug`
recipe's model, action loss only: no VGGT cache) and the same LeRobot-format data (synthetic episodes written
by LeRobot's own writer, mp4; our side reads them through `pipeline ingest lerobot`): `torchrun
train/pretrain.py` with 1 and 2 processes (gloo, DDP) vs `lerobot-train` with the plugin's policy
(`--policy.type=gwm_vla --policy.recipe=debug`: the same recipe's model, sizes from the same data, from scratch
like ours) and `accelerate launch --multi_gpu --num_processes 2 lerobot-train` (torchrun's launcher; the
policy's device cpu makes it CPU DDP over gloo; `--cpu` would start one process, so each run's "Effective
batch size" line is checked); same per-process batch, steps and DataLoader workers, one intra-op thread per
process. Each side's own records give the figures: ours metrics.jsonl (samples_per_s and data_wait_max_s over step_time_s), LeRobot its log
lines (smp/s = global batch / (updt_s + data_s), data_s the data share; both the slowest rank's); the steps
of the first log window after warm-up are dropped on both sides. >= 5 interleaved trials; goal >= 1.5x
lerobot-train at 2 processes.

    uv run python benchmarks/bench_train.py --peers [--trials 5 --steps 40 --no-write]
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

import torch
from harness import REPO, fmt, machine_lines, md_table, median, write_dated_section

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
    peers: bool = False
    """time torchrun train/pretrain.py against lerobot-train / accelerate launch lerobot-train (see above)"""
    trials: int = 5
    """--peers: interleaved launches of every setting (>= 5 for a result)"""
    episodes: int = 12
    """--peers: synthetic episodes of the LeRobot dataset"""
    frames: int = 40
    """--peers: frames per episode"""
    work: str | None = None
    """--peers: work directory (default: a temporary one, removed after)"""
    worker: str | None = None
    """internal: SPEC.json of a worker this script launches under torchrun"""
    no_write: bool = False
    """print only, leave docs/ alone"""

    @property
    def write(self) -> bool:
        return not self.no_write


def parse_args() -> TrainBenchOptions:
    return parse(TrainBenchOptions, sys.argv[1:], prog="benchmarks/bench_train.py")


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
            "--log.phase_times=true",
            "--checkpoint.interval=100000",
            "--optim.warmup_steps=2",
        ],
    )


def cache_for(cfg):
    """The tests' synthetic VGGT cache (deterministic float16 tokens per episode and frame, shaped like the debug
    model's: P = 16, D = 32): stands in for `pipeline cache-vggt` output of a tiny encoder."""
    sys.path.insert(0, str(REPO / "tests"))
    from train_support import SyntheticCache

    from pipeline.dataset import ShardedDataset

    wm = cfg.model.world_model
    return [SyntheticCache(ShardedDataset(cfg.data.roots[0]).lengths, wm.num_patches, wm.token_dim)]


def trainer_worker(spec: dict) -> None:
    """The training loop itself (train.trainer.run, log.phase_times on) on the fixture; it writes
    <out>/metrics.jsonl with the phase split of every step."""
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


PHASE_KEYS = {  # phase -> the trainer's metrics.jsonl field (log.phase_times)
    "data_wait": "data_wait_max_s",
    "forward": "forward_s",
    "backward": "backward_s",
    "optimizer": "optimizer_s",
    "sync": "sync_s",
}


def timed_records(run_dir: Path, warmup: int) -> list[dict]:
    from train.metrics import read_metrics

    return [m for m in read_metrics(run_dir) if "step_time_s" in m and m["step"] > warmup]


def summarize(run_dirs: list[Path], warmup: int) -> dict:
    """Median per phase over every timed step of every launch (the trainer's records: rank 0's clock, data
    wait the max over ranks); samples/s = samples of the timed steps / their summed step time."""
    phases = {p: [] for p in PHASES}
    throughput, step_time = [], []
    for run_dir in run_dirs:
        recs = timed_records(run_dir, warmup)
        for rec in recs:
            for p in PHASES:
                phases[p].append(rec[PHASE_KEYS[p]])
        seconds = sum(r["step_time_s"] for r in recs)
        throughput.append(sum(r["samples_per_s"] * r["step_time_s"] for r in recs) / seconds)
        step_time += [r["step_time_s"] for r in recs]
    med = {p: median(v) * 1e3 for p, v in phases.items()}
    return {
        "phase_ms": med,
        "sum_ms": sum(med.values()),
        "samples_s": median(throughput),
        "samples_s_all": throughput,
        "step_ms": median(step_time) * 1e3,
    }


SETTINGS = {  # name -> (processes, threads per process)
    "1 process, 1 thread": (1, 1),
    "2 processes (DDP, gloo), 1 thread each": (2, 1),
    "1 process, 2 threads": (1, 2),
}


def main() -> None:
    args = parse_args()
    if args.peers:
        from train_peers import run_peers

        run_peers(args)
        return
    if args.worker:
        spec = json.loads(Path(args.worker).read_text())
        trainer_worker(spec)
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
                s = summarize([out], args.warmup)
                print(
                    f"round {rnd + 1}/{args.rounds} {name}: {s['samples_s']:.1f} samples/s, "
                    f"step {s['step_ms']:.0f} ms, data wait {s['phase_ms']['data_wait']:.1f} ms"
                )
        results = {name: summarize(d, args.warmup) for name, d in dirs.items()}
    write_report(args, results)


def write_report(args, results: dict) -> None:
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
        "(gloo, DDP for N = 2; `OMP_NUM_THREADS` = threads). The phases are the trainer's own records "
        "(`train.trainer.run` with `log.phase_times=true`, metrics.jsonl): data wait = `next(loader)` (max "
        "over ranks), forward = `model(batch)`, backward = `loss.backward()` (includes DDP's gradient "
        "all-reduce), optimizer = clip + AdamW step + zero_grad + scheduler, sync = the trainer's two "
        f"per-step `all_reduce`s (on 2 ranks it also absorbs the wait for the slower rank). Medians over {args.steps} timed "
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
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        write_dated_section("train", "Training step (debug recipe, 1 vs 2 processes)", body, stamp)


if __name__ == "__main__":
    main()
