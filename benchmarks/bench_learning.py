"""Does the main job learn? Success on ALL 50 official init states vs training steps, lambda = 0.1 vs 0 (world
model off), several seeds, and one multi-task run (several libero_spatial tasks, or `all` ten, trained together
into one policy: per-task success with Wilson intervals, the failure classes of sim_eval's analysis, and the
language checks: the policy told paraphrased instructions and told another task's instruction).

    uv run python benchmarks/bench_learning.py [--steps 3000 --eval-at 1000,2000,3000 --seeds 0,1
        --lambdas 0.1,0 --multitask 0,1,2 --episodes 40 --trials 50 --workers 2 --out outputs/bench_learning]
    uv run python benchmarks/bench_learning.py --seeds '' --multitask all --out outputs/bench_ten   # ten tasks only

The stages are the main job's own (scripts/main_job.py: collect on new initial states -> ingest -> embedded
VGGT-Omega cache -> torchrun training with the `main_job` recipe -> export -> sim_eval), so the numbers are
those of the README's command at more steps and trials. Every stage resumes: rerun the same command after an
interruption. Each finished benchmark run is stored as docs/bench_learning/<date>-<id>.json (never
overwritten); the `learning` section of docs/benchmarks.md and docs/bench_learning/curve.png are rendered from
every stored run, so earlier results stay visible. `--no-doc` prints without writing docs.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import main_job  # noqa: E402  (scripts/main_job.py)

from benchmarks.harness import REPO, Headline, machine_lines, md_table, write_section  # noqa: E402
from common.typed_cli import parse  # noqa: E402
from sim_eval.report import wilson_interval  # noqa: E402

RESULTS_DIR = REPO / "docs" / "bench_learning"


@dataclasses.dataclass
class LearningBenchOptions:
    """Does the main job learn? Success on the official init states vs training steps, lambda = 0.1 vs 0, seeds,
    and a multi-task run."""

    out: str = "outputs/bench_learning"
    """output folder of every run (resumable)"""
    task: int = 0
    """single-task runs: this libero_spatial task"""
    steps: int = 3000
    """training steps of the single-task runs"""
    eval_at: str = "1000,2000,3000"
    """checkpoint steps evaluated (the curve), comma list"""
    seeds: str = "0,1"
    """training seeds of the single-task runs, comma list ('' = no single-task runs)"""
    lambdas: str = "0.1,0"
    """world-model loss weights, comma list"""
    multitask: str = "0,1,2"
    """tasks trained together, comma list or 'all' ('' = skip the multi-task run)"""
    multitask_steps: int | None = None
    """steps of the multi-task run (default: --steps)"""
    multitask_trials: str | None = None
    """official init states per task of the multi-task run (default: --trials)"""
    language_trials: str = main_job.DEFAULT_LANGUAGE_TRIALS
    """official init states per task of the multi-task run's language checks ('0' = skip them)"""
    episodes: int = 40
    """demos per task"""
    trials: str = "50"
    """official init states per task and checkpoint"""
    workers: int = 2
    """env workers"""
    nproc: int = 2
    """training processes"""
    no_doc: bool = False
    """print only; do not write docs/bench_learning or docs/benchmarks.md"""
    eval_points: list[int] = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.eval_points = sorted(int(x) for x in self.eval_at.split(",") if x)
        if max(self.eval_points) > self.steps:
            raise ValueError(f"--eval-at {self.eval_points} goes past --steps {self.steps}")
        if not self.seeds and not self.multitask:
            raise ValueError("--seeds '' and --multitask '': nothing to run")


def parse_args(argv: list[str] | None = None) -> LearningBenchOptions:
    return parse(
        LearningBenchOptions, sys.argv[1:] if argv is None else argv, prog="benchmarks/bench_learning.py"
    )


def job_args(
    args: LearningBenchOptions,
    tasks: str,
    steps: int,
    lam: float = 0.1,
    seed: int = 0,
    trials: str | None = None,
) -> main_job.MainJobOptions:
    return main_job.parse_args(
        [
            "--language-trials",
            args.language_trials,
            "--tasks",
            tasks,
            "--episodes",
            str(args.episodes),
            "--steps",
            str(steps),
            "--trials",
            trials or args.trials,
            "--workers",
            str(args.workers),
            "--nproc",
            str(args.nproc),
            "--wm-loss-weight",
            str(lam),
            "--seed",
            str(seed),
        ]
    )


@dataclasses.dataclass
class Config:
    """One trained configuration of the benchmark."""

    name: str
    job: main_job.MainJobOptions
    data_dir: Path
    eval_at: list[int]
    points: dict[int, dict] = dataclasses.field(default_factory=dict)


def train_one(args: LearningBenchOptions, cfg: Config, stages) -> tuple[Path, Path]:
    """Train one configuration, keeping the checkpoints of its evaluation points (resumes)."""
    dataset, cache = main_job.prepare_data(cfg.job, cfg.data_dir, stages)
    gaps = [b - a for a, b in zip([0, *cfg.eval_at[:-1]], cfg.eval_at, strict=True)]
    interval = math.gcd(*gaps)
    main_job.train_policy(
        cfg.job,
        dataset,
        cache,
        Path(args.out) / cfg.name,
        stages,
        name=f"train {cfg.name}",
        extra=[f"--checkpoint.interval={interval}", "--checkpoint.keep_last=0"],
    )
    return dataset, cache


def eval_point(args: LearningBenchOptions, cfg: Config, step: int, stages) -> None:
    train_dir = Path(args.out) / cfg.name
    ckpt = train_dir / "checkpoints" / f"step_{step:08d}"
    policy = train_dir / f"policy_{step:08d}"
    stages.run(
        f"export {cfg.name}@{step}", main_job.py("-m", "train.export", str(ckpt), "--out", str(policy))
    )
    summary = main_job.evaluate(
        cfg.job,
        f"checkpoint:{policy}",
        cfg.job.trials,
        train_dir / f"eval_{step:08d}",
        stages,
        f"eval {cfg.name}@{step}",
    )
    suite = summary["conditions"]["none"]["suites"][cfg.job.suite]
    cfg.points[step] = {
        "step": step,
        "successes": summary["successes"],
        "episodes": summary["episodes"],
        "task_mean_rate": suite["success_rate"],
        "per_task": {t: [v["successes"], v["episodes"]] for t, v in suite["tasks"].items()},
        "failures": suite.get("failures"),
    }
    if step == cfg.eval_at[-1] and cfg.job.several_tasks and cfg.job.language_trials != "0":
        cfg.points[step]["language"] = language_checks(cfg, policy, train_dir / f"eval_{step:08d}", stages)


def language_checks(cfg: Config, policy: Path, eval_dir: Path, stages) -> list[dict]:
    """The main job's language checks of one multi-task policy (paraphrased / another task's instruction)."""
    rows = []
    for name, extra in main_job.LANGUAGE_CHECKS.items():
        summary = main_job.evaluate(
            cfg.job,
            f"checkpoint:{policy}",
            cfg.job.language_trials,
            eval_dir.with_name(f"{eval_dir.name}_{name.removeprefix('eval_policy_')}"),
            stages,
            f"{name.replace('eval_policy', 'eval')} {cfg.name}",
            extra=extra,
        )
        condition = main_job.PARAPHRASE if "--perturb" in extra else "none"
        suite = summary["conditions"][condition]["suites"][cfg.job.suite]
        rows.append(
            {
                "check": name.removeprefix("eval_policy_"),
                "arguments": " ".join(extra),
                "successes": suite["successes"],
                "episodes": suite["episodes"],
                "per_task": {t: [v["successes"], v["episodes"]] for t, v in suite["tasks"].items()},
                "failures": suite["failures"],
            }
        )
    return rows


def run_record(args: LearningBenchOptions, cfg: Config) -> dict:
    metrics_file = Path(args.out) / cfg.name / "metrics.jsonl"
    metrics = [json.loads(x) for x in metrics_file.read_text().splitlines() if x.strip()]
    last = [m for m in metrics if "loss_action" in m][-1]
    return {
        "name": cfg.name,
        "tasks": cfg.job.tasks,
        "lambda": cfg.job.wm_loss_weight,
        "seed": cfg.job.seed,
        "points": [cfg.points[s] for s in cfg.eval_at if s in cfg.points],
        "final_loss_action": last["loss_action"],
        "final_loss_wm": last.get("loss_wm"),
        "train_seconds": main_job.stage_totals(Path(args.out) / "stages.jsonl").get(f"train {cfg.name}"),
    }


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stages = main_job.Stages(out)
    started = time.perf_counter()
    # one result file per output folder: a resumed benchmark rewrites its own file, never another run's
    id_file = out / "bench_id.txt"
    if not id_file.exists():
        id_file.write_text(datetime.datetime.now().strftime("%Y-%m-%dT%H%M") + "\n")
    bench_id = id_file.read_text().strip()
    configs = [
        Config(
            f"task{args.task}_lambda{lam:g}_seed{seed}",
            job_args(args, str(args.task), args.steps, lam, seed),
            out / f"data_task{args.task}",
            args.eval_points,
        )
        for lam in [float(x) for x in args.lambdas.split(",") if x]
        for seed in [int(x) for x in args.seeds.split(",") if x]
    ]
    if args.multitask:
        steps = args.multitask_steps or args.steps
        configs.append(
            Config(
                f"tasks{args.multitask.replace(',', '-')}_lambda0.1_seed0",
                job_args(args, args.multitask, steps, trials=args.multitask_trials),
                out / f"data_tasks{args.multitask.replace(',', '-')}",
                [steps],
            )
        )
    noop: dict = {}

    def record(complete: bool) -> dict:
        result = {
            "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
            "complete": complete,
            "machine": machine_lines(),
            "settings": {
                k: v
                for k, v in dataclasses.asdict(args).items()
                if k not in ("no_doc", "eval_points", "out")  # no machine paths in the docs
            },
            "runs": [run_record(args, c) for c in configs if c.points],
            "noop": noop,
            "stage_seconds": main_job.stage_totals(out / "stages.jsonl"),
            "stage_cpu_seconds": main_job.stage_totals(out / "stages.jsonl", "cpu_seconds"),
            "wall_seconds": round(time.perf_counter() - started, 1),
        }
        if not args.no_doc:
            RESULTS_DIR.mkdir(parents=True, exist_ok=True)
            (RESULTS_DIR / f"{bench_id}-learning.json").write_text(
                json.dumps(result, indent=1, sort_keys=True) + "\n"
            )
            render_docs()
        return result

    # 1. every training first; 2. every run's last point, then noop; 3. the earlier points (the curve). An
    # interrupted benchmark thus has the lambda / seed comparison first, and its file holds what finished.
    for cfg in configs:
        train_one(args, cfg, stages)
    for cfg in configs:
        eval_point(args, cfg, cfg.eval_at[-1], stages)
        record(complete=False)
    single = {str(args.task)} if args.seeds and args.lambdas else set()
    noop_tasks = (
        "all" if args.multitask == "all" else ",".join(sorted(single | set(args.multitask.split(",")) - {""}))
    )
    summary = main_job.evaluate(
        job_args(args, noop_tasks, args.steps),
        "noop",
        args.trials,
        out / "eval_noop",
        stages,
        "eval noop",
        no_render=True,
    )
    noop.update(successes=summary["successes"], episodes=summary["episodes"])
    # the curve seed by seed, every lambda at each seed: an interrupted curve still compares the lambdas
    for cfg in sorted(configs, key=lambda c: c.job.seed):  # stable: lambdas keep their order within a seed
        for step in cfg.eval_at[:-1]:
            eval_point(args, cfg, step, stages)
            record(complete=False)
    result = record(complete=True)
    print(
        json.dumps(
            {
                r["name"]: [(p["step"], p["successes"], p["episodes"]) for p in r["points"]]
                for r in result["runs"]
            },
            indent=1,
        )
    )
    return result


def render_docs() -> None:
    """docs/benchmarks.md `learning` section + curve.png from every stored run (oldest first)."""
    stored = [json.loads(p.read_text()) for p in sorted(RESULTS_DIR.glob("*-learning.json"))]
    parts = []
    for res in stored:
        rows = []
        for run in res["runs"]:
            for p in run["points"]:
                per_task = ", ".join(
                    f"task {t}: {s}/{n} ({wilson_text(s, n)})" for t, (s, n) in sorted(p["per_task"].items())
                )
                rows.append(
                    [
                        run["name"],
                        run["tasks"],
                        f"{run['lambda']:g}",
                        str(run["seed"]),
                        str(p["step"]),
                        f"{p['successes']}/{p['episodes']}",
                        f"{100 * p['successes'] / max(1, p['episodes']):.0f} %",
                        per_task,
                    ]
                )
        s = res["settings"]
        parts += [
            f"### Run of {res['date']}",
            "",
            *res["machine"],
            f"- settings: {s['episodes']} demos per task (new initial states), recipe `main_job`, "
            f"{s['nproc']} training processes, evaluation on official init states `--trials {s['trials']}`"
            + (f" (multi-task run: {s['multitask_trials']} per task)" if s.get("multitask_trials") else "")
            + f", {s['workers']} env workers, {s['steps']} training steps; stages "
            f"{sum(res['stage_seconds'].values()) / 3600:.1f} h in all"
            + (
                ""
                if res.get("complete", True)
                else " — **incomplete** (interrupted; rerun the command to finish)"
            ),
            *([f"- note: {res['note']}"] if res.get("note") else []),
            "- noop on the same init states: "
            + (f"{res['noop']['successes']}/{res['noop']['episodes']}" if res["noop"] else "not run yet"),
            "- final losses (mean of the trainer's last log line): "
            + "; ".join(
                f"{r['name']} L_action {r['final_loss_action']:.3f}"
                + (f", L_wm {r['final_loss_wm']:.3f}" if r.get("final_loss_wm") is not None else "")
                + (f", train {r['train_seconds'] / 60:.0f} min" if r.get("train_seconds") else "")
                for r in res["runs"]
            ),
            "",
            md_table(
                ["run", "tasks", "lambda", "seed", "step", "success", "rate", "per task (Wilson 95 %)"], rows
            ),
            "",
            *analysis_lines(res),
            "- stage wall times (all invocations summed; CPU time of the stage's processes in brackets where "
            "recorded): "
            + ", ".join(
                f"{k} {v / 60:.0f} min"
                + (
                    f" ({res['stage_cpu_seconds'][k] / 60:.0f} CPU min)"
                    if res.get("stage_cpu_seconds")
                    else ""
                )
                for k, v in res["stage_seconds"].items()
            ),
            "",
        ]
    body = "\n".join(
        [
            "`benchmarks/bench_learning.py`: the main job (scripted demos on new initial states -> shards -> embedded "
            "VGGT-Omega cache -> 2-process training -> export -> sim_eval) evaluated on all official init states. "
            "The embedded encoder is a random-init reduced VGGT-Omega (not pretrained), so lambda = 0.1 vs 0 measures "
            "the world-model loss on random image features, not on VGGT-Omega's geometry. Every stored run is listed "
            "(docs/bench_learning/*.json), oldest first; the curve is docs/bench_learning/curve.png.",
            "",
            *parts,
        ]
    )
    write_section(
        "learning",
        "Learning: success of the main job's policy (LIBERO-Spatial, official init states)",
        body,
        headlines=headlines(stored[-1]) if stored else (),
    )
    plot_curve(stored[-1] if stored else None)


def headlines(res: dict) -> list[Headline]:
    """The table row of the newest run: the single-task runs' success at their last step, seeds summed, for
    every lambda > 0, beside lambda = 0 (the world-model loss off) when it ran."""
    totals: dict[tuple[str, float], list[int]] = {}
    step = max((p["step"] for r in res["runs"] for p in r["points"] if "," not in r["tasks"]), default=None)
    for run in res["runs"]:
        for p in run["points"]:
            if "," not in run["tasks"] and p["step"] == step:
                total = totals.setdefault((run["tasks"], run["lambda"]), [0, 0])
                total[0] += p["successes"]
                total[1] += p["episodes"]
    out = []
    for (task, lam), (s, n) in sorted(totals.items()):
        if lam > 0:
            peer = totals.get((task, 0.0))
            out.append(
                Headline(
                    f"main job policy success, task {task}, lambda = {lam:g}, {step} steps, seeds summed",
                    f"{s}/{n}",
                    f"lambda = 0: {peer[0]}/{peer[1]}" if peer else "",
                )
            )
    return out


def wilson_text(successes: int, episodes: int) -> str:
    low, high = wilson_interval(successes, episodes)
    return f"{100 * low:.0f}-{100 * high:.0f} %"


def analysis_lines(res: dict) -> list[str]:
    """Failure classes and language checks of every run's last point that has them (multi-task runs)."""
    lines = []
    for run in res["runs"]:
        last = run["points"][-1] if run["points"] else {}
        f = last.get("failures")
        if f:
            lines.append(
                f"- {run['name']} at step {last['step']}: {main_job.failure_sentence(f)}; mean of the task rates "
                f"{100 * last['task_mean_rate']:.0f} %"
            )
        for c in last.get("language", []):
            lines.append(
                f"- {run['name']} language check `{c['arguments']}`: scene's own goal {c['successes']}/"
                f"{c['episodes']}, other bowl moved in {c['failures']['other_moved']}, left on the plate in "
                f"{c['failures']['other_on_target']}; {main_job.failure_sentence(c['failures'])}"
            )
    return [*lines, ""] if lines else []


def plot_curve(result: dict | None) -> None:
    if result is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for run in result["runs"]:
        steps = [p["step"] for p in run["points"]]
        rates = [100 * p["successes"] / max(1, p["episodes"]) for p in run["points"]]
        ax.plot(steps, rates, marker="o", label=f"{run['name']}")
    ax.set_xlabel("training steps")
    ax.set_ylabel("success on official init states (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"main job learning curve ({result['date']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(RESULTS_DIR / "curve.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
