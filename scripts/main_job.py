"""The README's main job, end to end, through each stage's own command line (as a user would run them):

    collect   python sim_eval/collect.py          scripted-expert demos on NEW initial states (not the 50 official)
    ingest    pipeline ingest libero               -> dataset dir; `pipeline verify` checks it
    cache     pipeline cache-vggt                  wrist-view tokens: the embedded random-init encoder, or the
                                                   official VGGT-Omega when VGGT_CHECKPOINT / --vggt-checkpoint is set
    train     torchrun --nproc_per_node=N train/pretrain.py --config main_job   (L = L_action + 0.1 L_wm)
    export    python -m train.export               -> safetensors policy dir
    eval      python sim_eval/run.py               the learned policy, noop and the scripted expert on the
                                                   OFFICIAL init states of the trained task(s)
    report    OUT/report.md + report.json: success of each, episodes, wall time of every stage; loss curve PNG

    python scripts/main_job.py [--out outputs/main_job] [--episodes 88] [--steps 4500] [--trials 20] ...

Every stage resumes (rerun the same command: finished collection attempts, ingest shards, cache shards,
training steps and evaluation episodes are kept). Stage times of every invocation are appended to
OUT/stages.jsonl; the report shows the last run of each stage.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SUITE = "libero_spatial"
# ee_ori is left out: the scripted expert never turns the hand, so in the demos the axis-angle spans ~0.01 rad
# (std 0.007) and the few-degree yaw drift of a closed-loop carry puts the normalised state 5-50 sigma out of
# distribution; with it the learned policy carried the bowl past the plate (docs/benchmarks.md)
MAIN_JOB_STATE_KEYS = "ee_pos,gripper_states,joint_states"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    env = os.environ.get
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=env("DEMO_OUT", "outputs/main_job"), help="output folder of every stage")
    p.add_argument("--suite", default=SUITE, help="LIBERO suite (default libero_spatial)")
    p.add_argument("--tasks", default=env("DEMO_TASKS", "0"), help="task ids trained together (comma list)")
    p.add_argument(
        "--episodes", type=int, default=int(env("DEMO_EPISODES", "88")), help="demos kept per task"
    )
    p.add_argument(
        "--resolution",
        type=int,
        default=int(env("DEMO_RESOLUTION", "128")),
        help="camera resolution of collection and evaluation (px)",
    )
    p.add_argument(
        "--render-quality", default=env("DEMO_RENDER_QUALITY", "fast"), choices=("standard", "fast")
    )
    p.add_argument(
        "--state-keys",
        default=env("DEMO_STATE_KEYS", MAIN_JOB_STATE_KEYS),
        help="LIBERO obs keys of the policy's state (ingest --state-keys); the default leaves out the "
        "end-effector orientation (docs/design_notes.md, 'state keys of the main job')",
    )
    p.add_argument(
        "--expert-gain",
        type=float,
        default=float(env("DEMO_EXPERT_GAIN", "12")),
        help="scripted expert's P gain (lower = smoother demos)",
    )
    p.add_argument(
        "--action-noise",
        type=float,
        default=float(env("DEMO_ACTION_NOISE", "0.3")),
        help="collection: std of the noise on the executed xyz action (DART-style; 0 = off); the "
        "policy learns the expert's own noise-free commands (ingest --action-key expert_actions)",
    )
    p.add_argument("--steps", type=int, default=int(env("DEMO_STEPS", "4500")), help="training steps")
    p.add_argument("--batch-size", type=int, default=int(env("DEMO_BATCH_SIZE", "8")), help="per-rank batch")
    p.add_argument(
        "--nproc", type=int, default=int(env("DEMO_NPROC", "2")), help="training processes (torchrun)"
    )
    p.add_argument(
        "--trials",
        default=env("DEMO_TRIALS", "20"),
        help="official init states evaluated per task: N (the first N), A-B, or 'all' (50)",
    )
    p.add_argument(
        "--baseline-trials",
        default=env("DEMO_BASELINE_TRIALS", None),
        help="init states for noop / scripted (default: the same as --trials)",
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=int(env("DEMO_EVAL_STEPS", "0")) or None,
        help="policy steps per evaluation episode (default: the suite's protocol)",
    )
    p.add_argument("--workers", type=int, default=int(env("DEMO_WORKERS", "2")), help="env workers")
    p.add_argument(
        "--cache-resolution",
        type=int,
        default=int(env("DEMO_CACHE_RESOLUTION", "64")),
        help="VGGT-Omega token budget side (patches = (R/16)^2)",
    )
    p.add_argument(
        "--vggt-checkpoint",
        default=env("VGGT_CHECKPOINT") or None,
        help="official VGGT-Omega checkpoint; unset = the embedded random-init encoder",
    )
    p.add_argument("--wm-loss-weight", type=float, default=float(env("DEMO_WM_WEIGHT", "0.1")), help="lambda")
    p.add_argument("--seed", type=int, default=int(env("DEMO_SEED", "0")), help="training seed")
    p.add_argument("--collect-seed", type=int, default=int(env("DEMO_COLLECT_SEED", "0")))
    p.add_argument(
        "--train-arg",
        action="append",
        default=[],
        metavar="--a.b=V",
        help="extra override for train/pretrain.py (repeatable)",
    )
    p.add_argument(
        "--skip-baselines", action="store_true", help="do not evaluate noop and the scripted expert"
    )
    args = p.parse_args(argv)
    args.trials = "50" if args.trials == "all" else args.trials
    args.baseline_trials = args.baseline_trials or args.trials
    args.baseline_trials = "50" if args.baseline_trials == "all" else args.baseline_trials
    return args


class Stages:
    """Runs stage commands, times them, appends to OUT/stages.jsonl; stops the job at the first failure."""

    def __init__(self, out: Path):
        self.out = out
        self.times: dict[str, float] = {}
        self.log = out / "stages.jsonl"

    def run(self, name: str, cmd: list[str], env: dict[str, str] | None = None) -> None:
        print(f"\n=== [{name}] {' '.join(shlex.quote(c) for c in cmd)}", flush=True)
        start = time.perf_counter()
        proc = subprocess.run(cmd, cwd=REPO, env={**os.environ, **(env or {})}, check=False)
        seconds = time.perf_counter() - start
        self.times[name] = seconds
        with open(self.log, "a") as f:
            f.write(
                json.dumps(
                    {
                        "stage": name,
                        "seconds": round(seconds, 1),
                        "rc": proc.returncode,
                        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                    }
                )
                + "\n"
            )
        print(f"=== [{name}] {seconds:.0f} s, exit {proc.returncode}", flush=True)
        if proc.returncode != 0:
            raise SystemExit(
                f"main job: stage {name} failed (exit {proc.returncode}); fix it and rerun to resume"
            )


def py(*args: str) -> list[str]:
    return [sys.executable, *args]


def prepare_data(args: argparse.Namespace, out: Path, stages: Stages) -> tuple[Path, Path]:
    """collect -> ingest -> verify -> cache; returns (dataset dir, cache dir)."""
    collected, dataset = out / "collected", out / "dataset"
    stages.run(
        "collect",
        py(
            "sim_eval/collect.py",
            "--suite",
            args.suite,
            "--tasks",
            args.tasks,
            "--episodes",
            str(args.episodes),
            "--resolution",
            str(args.resolution),
            "--render-quality",
            args.render_quality,
            "--workers",
            str(args.workers),
            "--seed",
            str(args.collect_seed),
            "--expert-gain",
            str(args.expert_gain),
            "--action-noise",
            str(args.action_noise),
            "--out",
            str(collected),
        ),
    )
    descriptor = dataset / "dataset.json"
    if descriptor.exists():  # a rerun: the dataset must be the one these options make
        recorded = json.loads(descriptor.read_text()).get("options", {}).get("state_keys")
        if recorded != args.state_keys:
            raise SystemExit(
                f"main job: {dataset} holds state keys {recorded!r}, this run asks for {args.state_keys!r}; "
                f"remove {dataset} and {out / 'train'} (or choose another --out) to rebuild"
            )
    else:
        stages.run(
            "ingest",
            py(
                "-m",
                "pipeline.cli",
                "ingest",
                "libero",
                str(collected),
                "--out",
                str(dataset),
                "--action-key",
                "expert_actions",
                "--state-keys",
                args.state_keys,
                "--workers",
                "1",
            ),
        )
    stages.run("verify", py("-m", "pipeline.cli", "verify", str(dataset)))
    cache_cmd = py(
        "-m",
        "pipeline.cli",
        "cache-vggt",
        str(dataset),
        "--target-view",
        "wrist",
        "--resolution",
        str(args.cache_resolution),
        "--dtype",
        "bf16",
    )
    cache_cmd += ["--checkpoint", args.vggt_checkpoint] if args.vggt_checkpoint else ["--encoder", "embedded"]
    stages.run("cache", cache_cmd)
    prefix = "vggt-omega-" if args.vggt_checkpoint else "vggt-omega-embedded-"
    caches = sorted(
        p
        for p in (dataset / "caches").iterdir()
        if (p / "cache.json").exists()
        and p.name.startswith(prefix)
        and f"-r{args.cache_resolution}-" in p.name
    )
    if args.vggt_checkpoint:
        caches = [p for p in caches if not p.name.startswith("vggt-omega-embedded-")]
    return dataset, caches[0]


def train_policy(
    args: argparse.Namespace,
    dataset: Path,
    cache: Path,
    train_dir: Path,
    stages: Stages,
    name: str = "train",
    extra: list[str] | None = None,
) -> None:
    """torchrun --nproc_per_node=N train/pretrain.py --config main_job (resumes an unfinished run)."""
    train = [
        "--config",
        "main_job",
        f"--data.roots={dataset}",
        f"--data.caches={cache}",
        f"--out_dir={train_dir}",
        f"--steps={args.steps}",
        f"--data.batch_size={args.batch_size}",
        f"--model.wm_loss_weight={args.wm_loss_weight}",
        f"--seed={args.seed}",
        *args.train_arg,
        *(extra or []),
    ]
    if args.nproc > 1:
        cmd = py(
            "-m",
            "torch.distributed.run",
            "--standalone",
            f"--nproc_per_node={args.nproc}",
            "train/pretrain.py",
            *train,
        )
    else:
        cmd = py("train/pretrain.py", *train)
    stages.run(name, cmd, env={"OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 2) // args.nproc))})


def evaluate(
    args: argparse.Namespace,
    policy: str,
    trials: str,
    out_dir: Path,
    stages: Stages,
    name: str,
    no_render: bool = False,
) -> dict[str, Any]:
    """sim_eval/run.py on the official init states of args.tasks; returns its summary.json."""
    cmd = py(
        "sim_eval/run.py",
        "--policy",
        policy,
        "--suite",
        args.suite,
        "--tasks",
        args.tasks,
        "--workers",
        str(args.workers),
        "--trials",
        trials,
        "--out",
        str(out_dir),
    )
    cmd += ["--max-steps", str(args.max_steps)] if args.max_steps else []
    cmd += (
        ["--no-render"] if no_render else []
    )  # noop / scripted need no cameras: same init states and scenes
    stages.run(name, cmd)
    return json.loads((out_dir / "summary.json").read_text())


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out)
    train_dir, policy = out / "train", out / "policy"
    started = time.perf_counter()
    dataset, cache = prepare_data(args, out, stages)
    train_policy(args, dataset, cache, train_dir, stages)
    stages.run("export", py("-m", "train.export", str(train_dir / "checkpoints"), "--out", str(policy)))
    stages.run("plot", py("-m", "train.plot", str(train_dir), "--out", str(out / "loss.png")))
    evaluate(args, f"checkpoint:{policy}", args.trials, out / "eval_policy", stages, "eval_policy")
    if not args.skip_baselines:
        for name in ("noop", "scripted"):
            evaluate(
                args, name, args.baseline_trials, out / f"eval_{name}", stages, f"eval_{name}", no_render=True
            )
    report = write_report(out, args, stages, time.perf_counter() - started)
    print("\n" + (out / "report.md").read_text(), flush=True)
    return report


def _summary(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def write_report(out: Path, args: argparse.Namespace, stages: Stages, wall: float) -> dict[str, Any]:
    rows = []
    for name in ("policy", "noop", "scripted"):
        summary = _summary(out / f"eval_{name}" / "summary.json")
        if summary is None:
            continue
        tasks = summary["conditions"].get("none", {}).get("suites", {}).get(args.suite, {}).get("tasks", {})
        rows.append(
            {
                "policy": name,
                "successes": summary["successes"],
                "episodes": summary["episodes"],
                "rate": summary["successes"] / max(1, summary["episodes"]),
                "per_task": {t: [v["successes"], v["episodes"]] for t, v in tasks.items()},
            }
        )
    collect = _summary(out / "collected" / "report.json") or {}
    cache_dir = next(
        (p for p in sorted((out / "dataset" / "caches").glob("*")) if (p / "cache.json").exists()), None
    )
    cache = json.loads((cache_dir / "cache.json").read_text()) if cache_dir else {}
    metrics = [json.loads(x) for x in (out / "train" / "metrics.jsonl").read_text().splitlines() if x.strip()]
    steps = [m for m in metrics if "loss_action" in m]
    report = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "suite": args.suite,
        "tasks": args.tasks,
        "demos_kept": collect.get("kept"),
        "collection_attempts": collect.get("attempts"),
        "encoder": cache.get("encoder"),
        "encoder_note": cache.get("encoder_note"),
        "train_steps": steps[-1]["step"] if steps else 0,
        "first_loss": {k: steps[0].get(k) for k in ("loss_action", "loss_wm")} if steps else {},
        "last_loss": {k: steps[-1].get(k) for k in ("loss_action", "loss_wm")} if steps else {},
        "results": rows,
        "stage_seconds": {k: round(v, 1) for k, v in stages.times.items()},
        "wall_seconds": round(wall, 1),
    }
    (out / "report.json").write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    lines = [
        f"# Main job: {args.suite} task(s) {args.tasks} ({report['date']})",
        "",
        f"{report['demos_kept']} scripted demos on new initial states ({report['collection_attempts']} attempts), "
        f"{args.resolution} px, render {args.render_quality}; encoder `{report['encoder']}`"
        + (f" ({report['encoder_note']})" if report["encoder_note"] else "")
        + f"; {report['train_steps']} "
        f"training steps on {args.nproc} process(es), lambda = {args.wm_loss_weight}.",
        "",
        "| policy | success | episodes | rate |",
        "|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['successes']} | {r['episodes']} | {100 * r['rate']:.0f} % |")
    if steps:
        lines += [
            "",
            f"Loss: L_action {report['first_loss']['loss_action']:.3f} -> {report['last_loss']['loss_action']:.3f}"
            + (
                f", L_wm {report['first_loss']['loss_wm']:.3f} -> {report['last_loss']['loss_wm']:.3f}"
                if report["last_loss"].get("loss_wm") is not None
                else ", L_wm off"
            )
            + f" (curve: {out / 'loss.png'})",
        ]
    lines += ["", "| stage | wall (s) |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in stages.times.items()]
    lines += [f"| **total** | **{wall:.0f}** |", ""]
    (out / "report.md").write_text("\n".join(lines))
    return report


if __name__ == "__main__":
    main()
