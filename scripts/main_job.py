"""The README's main job, end to end, through each stage's own command line (as a user would run them):

    collect   python sim_eval/collect.py          scripted-expert demos on NEW initial states (not the 50 official)
    ingest    pipeline ingest libero               -> dataset dir; `pipeline verify` checks it
    cache     pipeline cache-vggt                  wrist-view tokens: the embedded random-init encoder, or the
                                                   official VGGT-Omega when VGGT_CHECKPOINT / --vggt-checkpoint is set,
                                                   or with --encoder trained the embedded encoder geometry-trained
                                                   first: pipeline ingest robosuite --depth of the first
                                                   --encoder-episodes demos (images, depth, cameras) ->
                                                   torchrun train/pretrain_encoder.py --config encoder_main_job
    train     torchrun --nproc_per_node=N train/pretrain.py --config main_job   (L = L_action + 0.1 L_wm)
    export    python -m train.export               -> safetensors policy dir
    eval      python sim_eval/run.py               the learned policy, noop and the scripted expert on the
                                                   OFFICIAL init states of the trained task(s)
    report    OUT/report.md + report.json: success of each, episodes, wall time of every stage; loss curve PNG

    python scripts/main_job.py [--out outputs/main_job] [--episodes 40] [--steps 1500] [--trials 20] ...

Every stage resumes (rerun the same command: finished collection attempts, ingest shards, cache shards,
training steps and evaluation episodes are kept). Stage times of every invocation are appended to
OUT/stages.jsonl; the report shows the last run of each stage.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.exitcodes import BAD_INPUT  # noqa: E402
from common.typed_cli import POSITIVE_FLOAT, POSITIVE_INT, CliError, check_ranges, parse, ranged  # noqa: E402
from pipeline.shards import sha256_file  # noqa: E402

SUITE = "libero_spatial"
# ee_ori is left out: the scripted expert never turns the hand, so in the demos the axis-angle spans ~0.01 rad
# (std 0.007) and the few-degree yaw drift of a closed-loop carry puts the normalised state 5-50 sigma out of
# distribution; with it the learned policy carried the bowl past the plate (docs/benchmarks.md)
MAIN_JOB_STATE_KEYS = "ee_pos,gripper_states,joint_states"
DEFAULT_EPISODES, DEFAULT_STEPS = 40, 1500  # mj40 at step 1500: 17/20 (docs/benchmarks.md)
# noop never succeeds and the expert nearly always does: 10 init states show that at a third of the cost
DEFAULT_BASELINE_TRIALS = "10"


@dataclasses.dataclass
class MainJobOptions:
    """The README's main job, end to end (collect -> ingest -> verify -> cache -> train -> export -> eval ->
    report). Every default can also come from the environment variable named in its help (DEMO_*)."""

    out: str = "outputs/main_job"
    """output folder of every stage (DEMO_OUT)"""
    suite: str = SUITE
    """LIBERO suite"""
    tasks: str = "0"
    """task ids trained together, comma list (DEMO_TASKS)"""
    episodes: POSITIVE_INT = DEFAULT_EPISODES
    """demos kept per task (DEMO_EPISODES)"""
    resolution: ranged(int, 16, 2048) = 128
    """camera resolution of collection and evaluation, px (DEMO_RESOLUTION)"""
    render_quality: Literal["standard", "fast"] = "fast"
    """renderer settings of collection and evaluation (DEMO_RENDER_QUALITY)"""
    state_keys: str = MAIN_JOB_STATE_KEYS
    """LIBERO obs keys of the policy's state (ingest --state-keys); the default leaves out the end-effector
    orientation (docs/design_notes.md, 'state keys of the main job') (DEMO_STATE_KEYS)"""
    expert_gain: POSITIVE_FLOAT = 12.0
    """scripted expert's P gain, lower = smoother demos (DEMO_EXPERT_GAIN)"""
    action_noise: ranged(float, 0.0) = 0.3
    """collection: std of the noise on the executed xyz action (DART-style; 0 = off); the policy learns the
    expert's own noise-free commands (ingest --action-key expert_actions) (DEMO_ACTION_NOISE)"""
    steps: POSITIVE_INT = DEFAULT_STEPS
    """training steps (DEMO_STEPS)"""
    batch_size: POSITIVE_INT = 8
    """per-rank batch (DEMO_BATCH_SIZE)"""
    nproc: POSITIVE_INT = 2
    """training processes, torchrun (DEMO_NPROC)"""
    trials: str = "20"
    """official init states evaluated per task: N (the first N), A-B, or 'all' (50) (DEMO_TRIALS)"""
    baseline_trials: str = DEFAULT_BASELINE_TRIALS
    """official init states for noop / scripted (same forms as --trials) (DEMO_BASELINE_TRIALS)"""
    max_steps: ranged(int, 1, optional=True) = None
    """policy steps per evaluation episode; default: the suite's protocol (DEMO_EVAL_STEPS)"""
    workers: POSITIVE_INT = 2
    """env workers (DEMO_WORKERS)"""
    cache_resolution: ranged(int, 16) = 64
    """VGGT-Omega token budget side, patches = (R/16)^2 (DEMO_CACHE_RESOLUTION)"""
    vggt_checkpoint: str | None = None
    """official VGGT-Omega checkpoint; unset = the encoder of --encoder (VGGT_CHECKPOINT)"""
    encoder: Literal["embedded", "trained"] = "embedded"
    """without --vggt-checkpoint: the embedded random-init encoder, or the embedded encoder geometry-trained
    first on the collected demos re-rendered with depth and cameras (train/pretrain_encoder.py) (DEMO_ENCODER)"""
    encoder_episodes: POSITIVE_INT = 8
    """--encoder trained: the first N collected demo files re-rendered for encoder pretraining
    (DEMO_ENCODER_EPISODES)"""
    encoder_steps: POSITIVE_INT = 1500
    """--encoder trained: pretraining steps (DEMO_ENCODER_STEPS)"""
    wm_loss_weight: ranged(float, 0.0) = 0.1
    """lambda, the world-model loss weight (DEMO_WM_WEIGHT)"""
    seed: int = 0
    """training seed (DEMO_SEED)"""
    collect_seed: int = 0
    """collection seed (DEMO_COLLECT_SEED)"""
    train_arg: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="--a.b=V")] = ()
    """extra override for train/pretrain.py, written --train-arg=--a.b=V (repeatable)"""
    skip_baselines: bool = False
    """do not evaluate noop and the scripted expert"""

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.vggt_checkpoint and self.encoder == "trained":
            raise ValueError("give --vggt-checkpoint or --encoder trained, not both")
        self.trials = "50" if self.trials == "all" else self.trials
        self.baseline_trials = "50" if self.baseline_trials == "all" else self.baseline_trials


# environment variable -> field: the defaults a user (or scripts/demo.sh) sets without flags
ENV_DEFAULTS = {
    "DEMO_OUT": "out",
    "DEMO_TASKS": "tasks",
    "DEMO_EPISODES": "episodes",
    "DEMO_RESOLUTION": "resolution",
    "DEMO_RENDER_QUALITY": "render_quality",
    "DEMO_STATE_KEYS": "state_keys",
    "DEMO_EXPERT_GAIN": "expert_gain",
    "DEMO_ACTION_NOISE": "action_noise",
    "DEMO_STEPS": "steps",
    "DEMO_BATCH_SIZE": "batch_size",
    "DEMO_NPROC": "nproc",
    "DEMO_TRIALS": "trials",
    "DEMO_BASELINE_TRIALS": "baseline_trials",
    "DEMO_EVAL_STEPS": "max_steps",
    "DEMO_WORKERS": "workers",
    "DEMO_CACHE_RESOLUTION": "cache_resolution",
    "VGGT_CHECKPOINT": "vggt_checkpoint",
    "DEMO_ENCODER": "encoder",
    "DEMO_ENCODER_EPISODES": "encoder_episodes",
    "DEMO_ENCODER_STEPS": "encoder_steps",
    "DEMO_WM_WEIGHT": "wm_loss_weight",
    "DEMO_SEED": "seed",
    "DEMO_COLLECT_SEED": "collect_seed",
}


def parse_args(argv: list[str] | None = None) -> MainJobOptions:
    """The options from the command line, over defaults taken from the DEMO_* environment variables."""
    env = {var: os.environ[var] for var in ENV_DEFAULTS if os.environ.get(var)}
    flags = [f"--{ENV_DEFAULTS[var].replace('_', '-')}={value}" for var, value in env.items()]
    try:
        defaults = parse(MainJobOptions, flags, quiet=True)
    except CliError as e:
        bad = next((f"{v}={env[v]}" for v in env if f"--{ENV_DEFAULTS[v].replace('_', '-')}" in str(e)), "")
        print(f"error: environment {bad or env}: {e}", file=sys.stderr)
        raise SystemExit(BAD_INPUT) from None
    argv = sys.argv[1:] if argv is None else argv
    return parse(MainJobOptions, argv, default=defaults, prog="scripts/main_job.py")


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


def prepare_data(args: MainJobOptions, out: Path, stages: Stages) -> tuple[Path, Path]:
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
    if descriptor.exists():  # a rerun: the dataset must be the one these options and demos make
        written = json.loads(descriptor.read_text())
        recorded = written.get("options", {}).get("state_keys")
        kept = json.loads((collected / "report.json").read_text()).get("kept")
        rebuild = f"remove {dataset} and {out / 'train'} (or choose another --out) to rebuild"
        if recorded != args.state_keys:
            raise SystemExit(
                f"main job: {dataset} holds state keys {recorded!r}, this run asks for {args.state_keys!r}; "
                + rebuild
            )
        if written.get("counts", {}).get("episodes") != kept:
            raise SystemExit(
                f"main job: {dataset} holds {written.get('counts', {}).get('episodes')} episodes, the collection "
                f"in {collected} now has {kept} (--episodes changed); " + rebuild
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
    checkpoint = args.vggt_checkpoint
    if args.encoder == "trained":
        checkpoint = str(pretrain_encoder(args, out, collected, stages))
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
    cache_cmd += ["--checkpoint", checkpoint] if checkpoint else ["--encoder", "embedded"]
    stages.run("cache", cache_cmd)
    # the cache id names the encoder: embedded, or vggt-omega with the checkpoint's sha256
    prefix = f"vggt-omega-{sha256_file(Path(checkpoint))[:12]}-" if checkpoint else "vggt-omega-embedded-"
    caches = sorted(
        p
        for p in (dataset / "caches").iterdir()
        if (p / "cache.json").exists()
        and p.name.startswith(prefix)
        and f"-r{args.cache_resolution}-" in p.name
    )
    return dataset, caches[0]


ENCODER_CAMERAS = (
    "agentview:third_person:agentview,robot0_eye_in_hand:wrist:eye_in_hand"  # the main job's views
)


def pretrain_encoder(args: MainJobOptions, out: Path, collected: Path, stages: Stages) -> Path:
    """--encoder trained: the first --encoder-episodes collected demos re-rendered with the simulator's depth and
    cameras (`pipeline ingest robosuite --depth`: new initial states, never the official ones), then
    `torchrun train/pretrain_encoder.py --config encoder_main_job` on them; returns the exported encoder
    (official VGGT-Omega key layout). Both stages resume; a finished run only exports again (same bytes), so
    the cache it feeds is found again by its checkpoint's sha256."""
    files = sorted(collected.rglob("*.hdf5"))[: args.encoder_episodes]
    if len(files) < args.encoder_episodes:
        raise SystemExit(
            f"main job: --encoder-episodes {args.encoder_episodes}, but {collected} holds {len(files)} demo files"
        )
    demos, dataset, run_dir = out / "encoder_demos", out / "encoder_dataset", out / "encoder"
    if (dataset / "dataset.json").exists():  # a rerun: the dataset must hold these demos
        held = json.loads((dataset / "dataset.json").read_text()).get("counts", {}).get("episodes")
        if held != len(files):
            raise SystemExit(
                f"main job: {dataset} holds {held} episodes, --encoder-episodes asks for {len(files)}; remove "
                f"{demos}, {dataset}, {run_dir} and {out / 'train'} (or choose another --out) to rebuild"
            )
    else:
        demos.mkdir(parents=True, exist_ok=True)
        for f in files:  # the chosen files by link (the collection is left as it is)
            link = demos / f"{f.parent.name}__{f.name}"
            if not link.exists():
                link.symlink_to(f.resolve())
        ingest = ["ingest", "robosuite", str(demos), "--out", str(dataset), "--cameras", ENCODER_CAMERAS]
        ingest += ["--resolution", str(args.resolution), "--depth", "--workers", str(args.workers)]
        stages.run("encoder_data", py("-m", "pipeline.cli", *ingest))
    train = ["--config", "encoder_main_job", f"--data.roots={dataset}", f"--out_dir={run_dir}"]
    train += [f"--data.resolution={args.cache_resolution}", f"--steps={args.encoder_steps}"]
    script = "train/pretrain_encoder.py"
    cmd = (
        py("-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={args.nproc}", script, *train)
        if args.nproc > 1
        else py(script, *train)
    )
    stages.run(
        "encoder_train", cmd, env={"OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 2) // args.nproc))}
    )
    return run_dir / "encoder.safetensors"


def train_policy(
    args: MainJobOptions,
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
    args: MainJobOptions,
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


def write_report(out: Path, args: MainJobOptions, stages: Stages, wall: float) -> dict[str, Any]:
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
