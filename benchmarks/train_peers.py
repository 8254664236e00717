"""`bench_train.py --peers`: `torchrun train/pretrain.py` vs `lerobot-train` (and `accelerate launch lerobot-train`)
on the same tiny GWM-VLA and the same LeRobot-format data (bench_train.py's docstring says what is measured)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from harness import REPO, machine_lines, md_table, median, version, write_dated_section

SETTINGS = {  # name -> (trainer, processes)
    "torchrun train/pretrain.py, 1 process": ("ours", 1),
    "torchrun train/pretrain.py, 2 processes (DDP, gloo)": ("ours", 2),
    "lerobot-train, 1 process": ("lerobot", 1),
    "accelerate launch lerobot-train, 2 processes": ("lerobot", 2),
}
MIN_TRIALS = 5  # interleaved trials per setting for a result (docs/benchmarks.md)
LOG_EVERY = 5  # lerobot-train --log_freq; the first window after warm-up is dropped on both sides
LEROBOT_LINE = re.compile(r"updt_s:([\d.]+).*?data_s:([\d.]+)")
LEROBOT_BATCH = re.compile(r"Effective batch size: \d+ x (\d+)")  # per-process batch x processes
EXCEPTION_LINE = re.compile(r"^((?:[\w.]+)(?:Error|Exception): .*)$", re.MULTILINE)


class LaunchFailed(RuntimeError):
    """A trainer exited with an error; its last stderr line goes into the table."""


def cause(stderr: str) -> str:
    """The last exception line of a trainer's stderr that is not a launcher's report of its child's exit."""
    errors = [m for m in EXCEPTION_LINE.findall(stderr) if not m.startswith("subprocess.CalledProcessError")]
    lines = [line for line in stderr.splitlines() if line.strip()]
    return errors[-1] if errors else (lines[-1][:300] if lines else "no output")


def bin_path(name: str) -> str:
    """A console script of this environment (torchrun, lerobot-train, accelerate)."""
    path = Path(sys.executable).with_name(name)
    if not path.exists():
        raise SystemExit(f"{path} not found: `uv sync` installs it")
    return str(path)


def prepare(args, work: Path) -> dict[str, Path]:
    """The LeRobot dataset (LeRobot's writer) and its shards (`pipeline ingest lerobot`)."""
    from episodes import make_episodes, quiet_third_party_logs, write_lerobot

    from pipeline.cli import main as pipeline_main

    quiet_third_party_logs()
    root, ds = work / "lerobot", work / "ds"
    print(f"writing {args.episodes} episodes x {args.frames} frames (2 views, 64 px) with LeRobot's writer")
    write_lerobot(make_episodes(args.episodes, args.frames, 64), root, 64)
    if pipeline_main(["ingest", "lerobot", str(root), "--out", str(ds), "--no-progress"]) != 0:
        raise SystemExit("pipeline ingest lerobot failed")
    return {"lerobot": root, "ds": ds}


def ours_args(ds: Path, out: Path, steps: int, batch: int, workers: int) -> list[str]:
    return [
        "--config",
        "debug",
        f"--data.roots={ds}",
        f"--out_dir={out}",
        f"--steps={steps}",
        f"--data.batch_size={batch}",
        f"--data.num_workers={workers}",
        "--checkpoint.interval=100000",
        "--log.interval=1",
        "--log.progress=false",
        "--log.tensorboard=false",
    ]


def child_env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "WANDB_MODE": "disabled"}


def launch(kind: str, nproc: int, paths: dict[str, Path], out: Path, args) -> dict[str, float]:
    """One training run; -> {"samples_s", "data_share"} over its timed steps."""
    steps = args.warmup + args.steps
    if kind == "ours":
        cmd = [bin_path("torchrun"), f"--nproc_per_node={nproc}", "--master_port=0", "--rdzv_backend=c10d"]
        cmd += ["--rdzv_endpoint=localhost:0", str(REPO / "train" / "pretrain.py")]
        cmd += ours_args(paths["ds"], out, steps, args.batch_size, args.num_workers)
    else:
        from model.configs import tiny_config

        cmd = [bin_path("lerobot-train")]
        if nproc > 1:  # torchrun's launcher: `--cpu` would start one process; policy.device=cpu -> CPU DDP
            cmd = [
                bin_path("accelerate"),
                "launch",
                "--multi_gpu",
                f"--num_processes={nproc}",
                "--num_machines=1",
            ]
            cmd += ["--mixed_precision=no", "--dynamo_backend=no", "-m", "lerobot.scripts.lerobot_train"]
        cmd += [
            "--dataset.repo_id=bench/synthetic",
            f"--dataset.root={paths['lerobot']}",
            "--policy.type=gwm_vla",  # model.configs tiny = the debug recipe's model (sizes from the data): what ours trains
            "--policy.model_config=tiny",
            f"--policy.n_action_steps={tiny_config().horizon}",
            "--policy.push_to_hub=false",
            "--policy.device=cpu",
            f"--batch_size={args.batch_size}",
            f"--steps={steps}",
            f"--log_freq={LOG_EVERY}",
            f"--num_workers={args.num_workers}",
            "--save_checkpoint=false",
            "--wandb.enable=false",
            f"--output_dir={out}",
        ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=child_env(), timeout=1800, check=False)
    if proc.returncode != 0:
        print(f"{' '.join(cmd)} exited with {proc.returncode}:\n{proc.stderr[-3000:]}", file=sys.stderr)
        raise LaunchFailed(f"exit {proc.returncode}: {cause(proc.stderr)}")
    if kind == "lerobot":
        ran = LEROBOT_BATCH.search(proc.stdout + proc.stderr)
        if ran is None or int(ran.group(1)) != nproc:
            raise LaunchFailed(f"lerobot-train ran {ran.group(1) if ran else '?'} processes, not {nproc}")
    return (
        ours_figures(out, args, nproc) if kind == "ours" else lerobot_figures(proc.stdout + proc.stderr, args)
    )


def ours_figures(out: Path, args, nproc: int) -> dict[str, float]:
    from train.metrics import read_metrics

    first = args.warmup + LOG_EVERY  # the same steps LeRobot's log windows leave out
    recs = [r for r in read_metrics(out) if "step_time_s" in r and r["step"] > first]
    if not recs:
        raise RuntimeError(f"no train/pretrain.py record after step {first}: raise --steps")
    seconds = sum(r["step_time_s"] for r in recs)
    return {
        "samples_s": nproc * args.batch_size * len(recs) / seconds,
        "data_share": sum(r["data_wait_max_s"] for r in recs) / seconds,
    }


def lerobot_figures(log: str, args) -> dict[str, float]:
    windows = [(float(u), float(d)) for u, d in LEROBOT_LINE.findall(log)]
    skip = -(-(args.warmup + LOG_EVERY) // LOG_EVERY)  # windows covering the warm-up and the first one after
    timed = windows[skip:]
    if not timed:
        raise RuntimeError(
            f"no lerobot-train log window after step {args.warmup + LOG_EVERY}:\n{log[-2000:]}"
        )
    return {
        "samples_s": 0.0,
        "step_s": sum(u + d for u, d in timed) / len(timed),
        "data_s": sum(d for _, d in timed) / len(timed),
    }


def run_peers(args) -> None:
    from common.ffmpeg_libs import reexec_with_ffmpeg_libs

    reexec_with_ffmpeg_libs()  # LeRobot decodes with its default, torchcodec (FFmpeg from PyAV's wheel)
    work = Path(args.work or tempfile.mkdtemp(prefix="bench_train_peers_"))
    try:
        paths = prepare(args, work)
        results: dict[str, list[dict[str, float]]] = {name: [] for name in SETTINGS}
        failed: dict[str, str] = {}
        names = list(SETTINGS)
        for trial in range(args.trials):
            for name in names[trial % len(names) :] + names[: trial % len(names)]:
                if name in failed:
                    continue
                kind, nproc = SETTINGS[name]
                out = work / f"run_{trial}_{names.index(name)}"
                try:
                    figures = launch(kind, nproc, paths, out, args)
                except LaunchFailed as e:
                    failed[name] = str(e)
                    print(f"{name}: failed ({e}); not run again", flush=True)
                    continue
                if kind == "lerobot":  # LeRobot's own throughput: global batch / (updt_s + data_s)
                    figures = {
                        "samples_s": nproc * args.batch_size / figures["step_s"],
                        "data_share": figures["data_s"] / figures["step_s"],
                    }
                results[name].append(figures)
                print(
                    f"trial {trial + 1}/{args.trials} {name}: {figures['samples_s']:.1f} samples/s, "
                    f"data wait {100 * figures['data_share']:.1f} %",
                    flush=True,
                )
                shutil.rmtree(out, ignore_errors=True)
        report(args, results, failed)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


def report(args, results, failed: dict[str, str]) -> None:
    med = {n: median([r["samples_s"] for r in rs]) for n, rs in results.items()}
    rows = []
    for name, rs in results.items():
        rates = [r["samples_s"] for r in rs]
        kind, nproc = SETTINGS[name]
        peer = next(n for n, (k, p) in SETTINGS.items() if k == "lerobot" and p == nproc)
        if not rs:
            rows.append(
                [name, str(nproc * args.batch_size), f"failed: {failed.get(name, 'not run')}", "-", "-"]
            )
            continue
        rows.append(
            [
                name,
                str(nproc * args.batch_size),
                f"{min(rates):.1f} / **{med[name]:.1f}** / {max(rates):.1f}",
                f"{100 * median([r['data_share'] for r in rs]):.1f} %",
                f"{med[name] / med[peer]:.2f}x" if results[peer] else "-",
            ]
        )
    two = (
        med["torchrun train/pretrain.py, 2 processes (DDP, gloo)"]
        / med["accelerate launch lerobot-train, 2 processes"]
    )
    measured = two == two  # NaN when a side has no trial
    verdict = (
        f"{two:.2f}x, {'met' if two >= 1.5 else 'NOT met'}"
        if measured
        else "not measured (see the failed rows)"
    )
    if measured and args.trials < MIN_TRIALS:
        verdict = f"{two:.2f}x over {args.trials} trial(s): not a result (>= {MIN_TRIALS} trials)"
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    body = "\n".join(
        [
            f"Script: `uv run python benchmarks/bench_train.py --peers --trials {args.trials} --steps {args.steps}` ({stamp})",
            "",
            *machine_lines({"accelerate": version("accelerate")}),
            f"- data: {args.episodes} synthetic episodes x {args.frames} frames, two 64 px views, written by LeRobot's "
            "writer (mp4); ours reads them through `pipeline ingest lerobot` (JPEG shards)",
            "- model: the `debug` recipe's tiny GWM-VLA (model.configs `tiny`) from scratch on both sides (LeRobot: `--policy.type=gwm_vla "
            "--policy.model_config=tiny`), sizes from the data, action loss only (no cache); 2 LeRobot processes by "
            "`accelerate launch --multi_gpu` (CPU DDP, gloo)",
            f"- per-process batch "
            f"{args.batch_size}, {args.num_workers} DataLoader workers, {args.warmup} + {args.steps} steps, "
            f"one intra-op thread per process; figures over the steps after step {args.warmup + LOG_EVERY}",
            f"- {args.trials} interleaved trials per setting",
            "",
            md_table(
                [
                    "setting",
                    "global batch",
                    "samples/s min / median / max",
                    "data wait share",
                    "vs lerobot-train, same processes",
                ],
                rows,
            ),
            "",
            f"**Result** (goal: >= 1.5x lerobot-train at 2 processes): {verdict}.",
        ]
    )
    print("\n" + body)
    if args.write:
        write_dated_section(
            "train_peers", "Training: torchrun train/pretrain.py vs lerobot-train", body, stamp
        )
