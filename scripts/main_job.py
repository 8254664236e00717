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
                                                   OFFICIAL init states of the trained task(s); with several
                                                   tasks also the policy told paraphrased instructions and
                                                   told another task's instruction (the language checks)
    report    OUT/report.md + report.json: success of each (per task, Wilson 95 % intervals), the policy's
              failure classes (language vs manipulation), wall time of every stage; loss curve PNG

    DEMO_TASKS=all python scripts/main_job.py     # one policy for all ten libero_spatial tasks

    python scripts/main_job.py [--out outputs/main_job] [--episodes 40] [--steps 1500] [--trials 20] ...

Every stage resumes (rerun the same command: finished collection attempts, ingest shards, cache shards,
training steps and evaluation episodes are kept). Stage times of every invocation are appended to
OUT/stages.jsonl; the report shows the last run of each stage.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from common.contract import (  # noqa: E402
    EMBEDDED_ENCODER,
    LIBERO_AGENTVIEW,
    LIBERO_INIT_STATES,
    LIBERO_WRIST,
    THIRD_PERSON,
    VGGT_ENCODER,
    WRIST,
    parse_cache_id,
)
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
DEFAULT_LANGUAGE_TRIALS = "10"
PARAPHRASE = "language=2"  # sim_eval's paraphrase perturbation: synonyms + a template around the instruction
# the language checks of a multi-task run: (output folder / stage name, extra sim_eval/run.py arguments)
LANGUAGE_CHECKS = {
    "eval_policy_paraphrased": ["--perturb", PARAPHRASE],
    "eval_policy_other_instruction": ["--instruction-shift", "1"],
}


@dataclasses.dataclass
class MainJobOptions:
    """The README's main job, end to end (collect -> ingest -> verify -> cache -> train -> export -> eval ->
    report). Every default can also come from the environment variable named in its help (DEMO_*)."""

    out: str = "outputs/main_job"
    """output folder of every stage (DEMO_OUT)"""
    suite: str = SUITE
    """LIBERO suite"""
    tasks: str = "0"
    """task ids trained together, comma list, or 'all' (every task of the suite) (DEMO_TASKS)"""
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
    language_trials: str = DEFAULT_LANGUAGE_TRIALS
    """several tasks: official init states per task (same forms as --trials) of the language checks, the policy
    told paraphrased instructions (sim_eval --perturb language=2) and told the next trained task's
    instruction (--instruction-shift 1); 0 = skip them; a single task skips them (DEMO_LANGUAGE_TRIALS)"""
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
        if self.tasks != "all" and not all(t.strip().isdigit() for t in self.tasks.split(",")):
            raise ValueError(f"--tasks {self.tasks!r}: expected comma-separated task ids or 'all'")
        every = str(LIBERO_INIT_STATES)
        self.trials = every if self.trials == "all" else self.trials
        self.baseline_trials = every if self.baseline_trials == "all" else self.baseline_trials
        self.language_trials = every if self.language_trials == "all" else self.language_trials

    @property
    def several_tasks(self) -> bool:
        """More than one task trained together (a policy that must read the instruction)."""
        return self.tasks == "all" or len({t.strip() for t in self.tasks.split(",")}) > 1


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
    "DEMO_LANGUAGE_TRIALS": "language_trials",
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
    """Runs stage commands, times them (wall, and the CPU time of the stage's processes: what a run costs on
    another machine, whatever else loaded this one), appends to OUT/stages.jsonl; stops the job at the first
    failure."""

    def __init__(self, out: Path):
        self.out = out
        self.times: dict[str, float] = {}
        self.log = out / "stages.jsonl"

    def run(self, name: str, cmd: list[str], env: dict[str, str] | None = None) -> None:
        print(f"\n=== [{name}] {' '.join(shlex.quote(c) for c in cmd)}", flush=True)
        start, before = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
        proc = subprocess.run(cmd, cwd=REPO, env={**os.environ, **(env or {})}, check=False)
        seconds, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_CHILDREN)
        # user + system time of the stage's processes (its workers included once they are waited for)
        cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
        self.times[name] = seconds
        with open(self.log, "a") as f:
            f.write(
                json.dumps(
                    {
                        "stage": name,
                        "seconds": round(seconds, 1),
                        "cpu_seconds": round(cpu, 1),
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
    encoder = VGGT_ENCODER if checkpoint else EMBEDDED_ENCODER
    weights = sha256_file(Path(checkpoint))[:12] if checkpoint else None

    def ours(folder: Path) -> bool:
        cid = parse_cache_id(folder.name)
        return (
            cid is not None
            and (folder / "cache.json").exists()
            and cid.encoder == encoder
            and weights in (None, cid.weights)
            and cid.resolution == args.cache_resolution
        )

    caches = sorted(p for p in (dataset / "caches").iterdir() if ours(p))
    return dataset, caches[0]


# the main job's views (camera:role:view), as pipeline ingest libero names them
ENCODER_CAMERAS = f"{LIBERO_AGENTVIEW}:{THIRD_PERSON}:agentview,{LIBERO_WRIST}:{WRIST}:eye_in_hand"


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
    extra: list[str] | None = None,
) -> dict[str, Any]:
    """sim_eval/run.py on the official init states of args.tasks (+ `extra` arguments); returns its
    summary.json."""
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
    stages.run(name, cmd + (extra or []))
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
    if args.several_tasks and args.language_trials != "0":
        for name, extra in LANGUAGE_CHECKS.items():
            evaluate(
                args, f"checkpoint:{policy}", args.language_trials, out / name, stages, name, extra=extra
            )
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


def _suite_entry(summary: dict[str, Any], condition: str, suite: str) -> dict[str, Any]:
    return summary["conditions"].get(condition, {}).get("suites", {}).get(suite, {})


def stage_totals(log: Path, key: str = "seconds") -> dict[str, float]:
    """Wall seconds (or `cpu_seconds`) of every stage over all invocations in OUT/stages.jsonl (a resumed stage:
    its runs summed; lines written before CPU time was recorded count 0)."""
    totals: dict[str, float] = {}
    for line in log.read_text().splitlines() if log.exists() else []:
        entry = json.loads(line)
        totals[entry["stage"]] = round(totals.get(entry["stage"], 0.0) + entry.get(key, 0.0), 1)
    return totals


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def write_report(out: Path, args: MainJobOptions, stages: Stages, wall: float) -> dict[str, Any]:
    rows = []
    for name in ("policy", "noop", "scripted"):
        summary = _summary(out / f"eval_{name}" / "summary.json")
        if summary is None:
            continue
        suite = _suite_entry(summary, "none", args.suite)
        tasks = suite.get("tasks", {})
        rows.append(
            {
                "policy": name,
                "successes": summary["successes"],
                "episodes": summary["episodes"],
                "rate": summary["successes"] / max(1, summary["episodes"]),
                "task_mean_rate": suite.get("success_rate"),
                "per_task": {t: [v["successes"], v["episodes"]] for t, v in tasks.items()},
                "per_task_wilson95": {t: v["wilson95"] for t, v in tasks.items() if "wilson95" in v},
                "failures": suite.get("failures"),
            }
        )
    language = []
    for name, extra in LANGUAGE_CHECKS.items():
        summary = _summary(out / name / "summary.json")
        if summary is None:
            continue
        condition = PARAPHRASE if "--perturb" in extra else "none"
        suite = _suite_entry(summary, condition, args.suite)
        language.append(
            {
                "check": name,
                "arguments": " ".join(extra),
                "successes": suite.get("successes"),
                "episodes": suite.get("episodes"),
                "task_mean_rate": suite.get("success_rate"),
                "failures": suite.get("failures"),
            }
        )
    collect = _summary(out / "collected" / "report.json") or {}
    cache_dir = next(
        (p for p in sorted((out / "dataset" / "caches").glob("*")) if (p / "cache.json").exists()), None
    )
    cache = json.loads((cache_dir / "cache.json").read_text()) if cache_dir else {}
    metrics = [json.loads(x) for x in (out / "train" / "metrics.jsonl").read_text().splitlines() if x.strip()]
    steps = [m for m in metrics if "loss_action" in m]
    totals = stage_totals(stages.log)
    report = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "suite": args.suite,
        "tasks": args.tasks,
        "demos_kept": collect.get("kept"),
        "collection_attempts": collect.get("attempts"),
        "collection_per_task": {
            t: [v["kept"], v["attempts"]] for t, v in (collect.get("tasks") or {}).items()
        },
        "encoder": cache.get("encoder"),
        "encoder_note": cache.get("encoder_note"),
        "train_steps": steps[-1]["step"] if steps else 0,
        "first_loss": {k: steps[0].get(k) for k in ("loss_action", "loss_wm")} if steps else {},
        "last_loss": {k: steps[-1].get(k) for k in ("loss_action", "loss_wm")} if steps else {},
        "results": rows,
        "language_checks": language,
        "stage_seconds": {k: round(v, 1) for k, v in stages.times.items()},
        "stage_seconds_all_runs": totals,
        "stage_cpu_seconds_all_runs": stage_totals(stages.log, "cpu_seconds"),
        "wall_seconds": round(wall, 1),
    }
    (out / "report.json").write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    (out / "report.md").write_text(report_markdown(report, args, stages.times, wall, out))
    return report


def report_markdown(
    report: dict[str, Any], args: MainJobOptions, times: dict[str, float], wall: float, out: Path
) -> str:
    rows = report["results"]
    lines = [
        f"# Main job: {args.suite} task(s) {args.tasks} ({report['date']})",
        "",
        f"{report['demos_kept']} scripted demos on new initial states ({report['collection_attempts']} attempts), "
        f"{args.resolution} px, render {args.render_quality}; encoder `{report['encoder']}`"
        + (f" ({report['encoder_note']})" if report["encoder_note"] else "")
        + f"; {report['train_steps']} "
        f"training steps on {args.nproc} process(es), lambda = {args.wm_loss_weight}.",
        "",
        "| policy | success | episodes | rate | mean of task rates |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        mean = "" if r["task_mean_rate"] is None else _pct(r["task_mean_rate"])
        lines.append(f"| {r['policy']} | {r['successes']} | {r['episodes']} | {_pct(r['rate'])} | {mean} |")
    policy = next((r for r in rows if r["policy"] == "policy"), None)
    if policy is not None and policy["per_task"]:
        lines += [
            "",
            "The learned policy per task (official init states; Wilson 95 % score intervals; demos kept / "
            "collection attempts):",
            "",
            "| task | success | rate | Wilson 95 % | demos (attempts) |",
            "|---|---|---|---|---|",
        ]
        for t, (wins, n) in policy["per_task"].items():
            low, high = policy["per_task_wilson95"].get(t, (0.0, 1.0))
            kept, attempts = report["collection_per_task"].get(t, ("?", "?"))
            lines.append(
                f"| {t} | {wins}/{n} | {_pct(wins / max(1, n))} | {100 * low:.0f}-{100 * high:.0f} % | "
                f"{kept} ({attempts}) |"
            )
    if policy is not None and policy["failures"]:
        lines += ["", "Failures of the learned policy: " + failure_sentence(policy["failures"])]
    if report["language_checks"]:
        lines += [
            "",
            "Language checks (the same policy; sim_eval/run.py with the arguments shown):",
            "",
            "| check | arguments | success (scene's own goal) | other bowl moved | other bowl on the plate | failures |",
            "|---|---|---|---|---|---|",
        ]
        for c in report["language_checks"]:
            f = c["failures"] or {}
            lines.append(
                f"| {c['check']} | `{c['arguments']}` | {c['successes']}/{c['episodes']} | "
                f"{f.get('other_moved')} | {f.get('other_on_target')} | {failure_sentence(f) if f else ''} |"
            )
    if report["train_steps"]:
        first, last = report["first_loss"], report["last_loss"]
        lines += [
            "",
            f"Loss: L_action {first['loss_action']:.3f} -> {last['loss_action']:.3f}"
            + (
                f", L_wm {first['loss_wm']:.3f} -> {last['loss_wm']:.3f}"
                if last.get("loss_wm") is not None
                else ", L_wm off"
            )
            + f" (curve: {out / 'loss.png'})",
        ]
    totals, cpu = report["stage_seconds_all_runs"], report["stage_cpu_seconds_all_runs"]
    lines += [
        "",
        "| stage | wall (s), this run | wall (s), all runs | CPU (s), all runs |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {k} | {times.get(k, 0.0):.0f} | {v:.0f} | {cpu.get(k, 0.0):.0f} |" for k, v in totals.items()
    ]
    lines += [
        f"| **total** | **{wall:.0f}** | **{sum(totals.values()):.0f}** | **{sum(cpu.values()):.0f}** |",
        "",
    ]
    return "\n".join(lines)


def failure_sentence(failures: dict[str, Any]) -> str:
    """'N failed: L language (moved the other bowl), M manipulation (...)' from a sim_eval failure count."""
    classes = failures["classes"]
    detail = ", ".join(
        f"{classes[c]} {c.replace('_', ' ')}"
        for c in ("grasped_nothing", "dropped", "placed_off_target", "timed_out")
        if classes.get(c)
    )
    extra = [f"{classes[c]} {c}" for c in ("error", "unclassified") if classes.get(c)]
    return (
        f"{failures['failed']} failed: {failures['language']} language (moved the other bowl), "
        f"{failures['manipulation']} manipulation"
        + (f" ({detail})" if detail else "")
        + (f"; {', '.join(extra)}" if extra else "")
    )


if __name__ == "__main__":
    main()
